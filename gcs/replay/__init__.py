"""`gcs replay`: what a recorded mission can be used for again.

LOG is a run directory (what `gcs simulate --log` and `gcs run` write) or its `mission.jsonl` or
`mission.tlog`. Four modes, one module each:

- `stream`: the flight's tlog re-sent as MAVLink at its recorded pace (or K times faster), every vehicle
  with its own system id, so a ground station watches a past flight as if live;
- `rerun`: open loop, the controllers of this build fed every logged step's states in order and compared
  with the logged commands (a controller change checked against a real flight before flying it);
- `resim`: closed loop, the log's own mission flown again from its logged start (offline, or on
  agent-sim through `gcs run --sim`), with overrides, into a new log;
- `zenoh_replay`: the logged states and zoom published on the mission's zenoh keys at the recorded pace,
  for a `gcs agent` or a dashboard to be tested against a recorded mission.

`load_source(path)` is how `gcs simulate` and `gcs run` accept a run directory (or its mission.jsonl) in
place of a mission file: the log header's resolved mission.
"""

from __future__ import annotations

import os
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from gcs.log import LOG_FILE, TLOG_FILE, claim_log_dir, log_member
from gcs.log import read_header as _read_header
from gcs.mission import Mission, MissionError, load_mission

__all__ = ["MAX_GAP", "LogSource", "apply_sets", "load_source", "locate", "parse_sets", "read_header", "refuse_gaps"]


@dataclass(frozen=True)
class LogSource:
    """Where a recorded mission's files are: its directory, mission log and tlog (None where absent)."""

    directory: Path
    jsonl: Path | None
    tlog: Path | None

    def need_jsonl(self) -> Path:
        if self.jsonl is None:
            raise MissionError(f"{self.directory}: no mission log ({LOG_FILE}) there")
        return self.jsonl

    def need_tlog(self) -> Path:
        if self.tlog is None:
            raise MissionError(f"{self.directory}: no MAVLink log ({TLOG_FILE}) there: only `gcs run` writes one")
        return self.tlog


def _is_json_log(p: Path) -> bool:
    """A mission log rather than a TOML file: named *.jsonl, or its first non-blank byte opens a JSON object
    (no TOML document starts with '{')."""
    if p.suffix == ".jsonl":
        return True
    try:
        with p.open("rb") as fh:
            head = fh.read(256).lstrip()
    except OSError:
        return False
    return head.startswith(b"{")


def locate(path: str | Path) -> LogSource:
    """The files of a recorded mission from LOG: a run directory, its mission.jsonl or its mission.tlog.
    The tlog is the header's `tlog`, a bare name in the same directory (never a path); files found in
    the directory are never symbolic links."""
    p = Path(path)
    if p.is_dir():
        jsonl_path = log_member(p, LOG_FILE)
        jsonl = jsonl_path if jsonl_path.is_file() else None
        name = TLOG_FILE
        if jsonl is not None:
            header = read_header(jsonl)
            name = str(header.get("tlog") or TLOG_FILE)
        tlog_path = log_member(p, name)
        tlog = tlog_path if tlog_path.is_file() else None
        if jsonl is None and tlog is None:
            raise MissionError(f"{p}: no mission log ({LOG_FILE}) or MAVLink log ({TLOG_FILE}) in this directory")
        return LogSource(p, jsonl, tlog)
    if not p.exists():
        raise MissionError(f"{p}: no such run directory or log file")
    if not p.is_file():
        raise MissionError(f"{p}: not a run directory or a log file")
    if p.suffix == ".tlog":
        jsonl = log_member(p.parent, LOG_FILE)
        return LogSource(p.parent, jsonl if jsonl.is_file() else None, p)
    name = str(read_header(p).get("tlog") or TLOG_FILE) if _is_json_log(p) else TLOG_FILE
    tlog = log_member(p.parent, name)
    return LogSource(p.parent, p, tlog if tlog.is_file() else None)


def read_header(jsonl: str | Path) -> dict[str, Any]:
    """The header line of a mission log (read alone, at most MAX_LINE_BYTES, checked against the schema:
    gcs.log.read_header). MissionError if there is none."""
    return _read_header(jsonl)


def mission_of_log(jsonl: str | Path) -> Mission:
    """The resolved mission in a log's header, through the mission loader's checks."""
    header = read_header(jsonl)
    try:
        return load_mission(header["mission"])
    except MissionError as exc:
        raise MissionError(f"{jsonl}: the header's mission: {exc}") from exc


def load_source(path: str | Path) -> Mission:
    """The mission of `gcs simulate SOURCE` / `gcs run SOURCE`: a mission file (TOML), or a run directory
    or its mission.jsonl (the header's resolved mission; the tlog of a run directory names it too)."""
    p = Path(path)
    if p.is_dir():
        if not (p / LOG_FILE).is_file():
            raise MissionError(f"{p}: is a directory without a mission log ({LOG_FILE}): give a mission file "
                               "(TOML) or a run directory")
        return mission_of_log(p / LOG_FILE)
    if p.is_file() and p.suffix == ".tlog":
        return mission_of_log(locate(p).need_jsonl())
    if p.is_file() and _is_json_log(p):
        return mission_of_log(p)
    return load_mission(p)


MAX_GAP = 600.0  # [s of the recording] the longest silence a replay waits through (10 phase timeouts)


def refuse_gaps(times: Any, where: str, what: str = "record", hint: str = "") -> None:
    """MissionError when consecutive times [s] (a tlog's stamps, a log's step times) jump forward by more
    than MAX_GAP: a paced replay would wait that long in silence (a stamp 1e15 us on: 31 years)."""
    prev = None
    for k, t in enumerate(times):
        if prev is not None and t - prev > MAX_GAP:
            raise MissionError(f"{where}: {what} {k + 1} is stamped {t - prev:.6g} s after {what} {k}, more than "
                               f"{MAX_GAP:g} s: a replay at the recorded pace would wait that long; nothing sent"
                               + hint)
        prev = t


def same_directory(a: str | Path, b: str | Path) -> bool:
    """Whether two paths name the same directory (a log about to be overwritten by its own replay)."""
    pa, pb = Path(a), Path(b)
    try:
        return pa.exists() and pb.exists() and os.path.samefile(pa, pb)
    except OSError:
        return False


def refuse_overwrite(source: str | Path, log_dir: str | Path | None) -> None:
    """MissionError when `log_dir` is the run directory `source` is read from (its log would be replaced),
    or a directory a log may not be written in (`gcs.log.claim_log_dir`: not empty and not a log of
    ours, or a file of the log a symbolic link); checked before anything starts."""
    if log_dir is None:
        return
    p = Path(source)
    src_dir = p if p.is_dir() else p.parent
    if (src_dir / LOG_FILE).is_file() and same_directory(src_dir, log_dir):
        raise MissionError(f"--log {log_dir}: is the run directory the mission comes from; its log would be "
                           "overwritten: give another --log")
    claim_log_dir(log_dir)


def _value(text: str) -> Any:
    """A --set value as TOML reads it (0.3, 1e-4, true, [1, 2], "x"), else the bare text as a string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def parse_sets(items: list[str] | None) -> dict[str, dict[str, Any]]:
    """`--set SECTION.KEY=VALUE` items -> {section: {key: value}}. MissionError for a malformed item."""
    out: dict[str, dict[str, Any]] = {}
    for item in items or []:
        name, sep, text = item.partition("=")
        section, dot, key = name.strip().partition(".")
        if not sep or not dot or not section or not key or "." in key:
            raise MissionError(f"--set {item!r}: expected SECTION.KEY=VALUE, e.g. cbf.M=0.3")
        if section == "agents":
            raise MissionError(f"--set {item!r}: agents are not set this way (edit the mission file)")
        out.setdefault(section, {})[key] = _value(text.strip())
    return out


def apply_sets(mission: Mission, sets: dict[str, dict[str, Any]]) -> Mission:
    """A validated copy of `mission` with the --set values (the loader's checks, key named on error)."""
    if not sets:
        return mission
    d = mission.to_dict()
    for section, values in sets.items():
        if section not in d:
            d[section] = {}
        if not isinstance(d[section], dict):
            raise MissionError(f"--set {section}.*: {section} is not a section with keys")
        d[section].update(values)
    return load_mission(d)


def describe_sets(sets: dict[str, dict[str, Any]]) -> list[str]:
    return [f"{s}.{k}={v!r}" for s, kv in sets.items() for k, v in kv.items()]
