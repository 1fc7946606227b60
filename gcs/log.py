"""The mission log: a directory with `mission.jsonl` (header, one line per control step, events).

Schema 1, line by line (flushed after every line, so a crash loses at most the line being written):
- {"type": "header", "schema": 1, "mission": <resolved mission>, "source": ..., "cbf": bool}
- {"type": "step", "t", "agents": [{id, x, y, z, focal_length, active}], "grad", "u_nom", "u",
   "H", "H_C", "H_O", "holes", "h_min"}      per-agent lists in the order of "agents"; world frame
- {"type": "event", "t", "kind", "agent" (or null), "message", ...}
Non-finite numbers are written as null (JSON has no NaN).

A log's files are data, never paths: a writer makes or takes only an empty directory or a log of ours
(`claim_log_dir`) and opens each file without following a symbolic link (`open_log_file`); the header's
`tlog` is a bare name in the same directory. A reader takes lines of at most MAX_LINE_BYTES, each
checked against the schema above (types, finite numbers, integers within range, one agent list for
every step): a LogError names the file, the line and the key.
"""

from __future__ import annotations

import errno
import json
import math
import os
import stat
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, NamedTuple, TextIO

import numpy as np
import orjson

from gcs.mission import MAX_AGENTS, MissionError, load_mission

LOG_SCHEMA = 1
LOG_FILE = "mission.jsonl"
TLOG_FILE = "mission.tlog"
# What a run writes in its log directory (mission log, MAVLink log, the simulator's stderr and mission, a
# run's throw-away agents' credentials, the header rewrite of a resim), each a regular file of its own.
LOG_NAMES = (LOG_FILE, TLOG_FILE, "agent-sim.log", "sim-mission.toml", "zenoh-credentials", LOG_FILE + ".tmp")
MAX_LINE_BYTES = 4 << 20  # a step line of 254 agents is about 150 kB, a header of 254 agents about 40 kB
MAX_TEXT = 1 << 16  # characters of a label, a source or an event's message
_HEADER_START = b'{"type":"header"'  # how every header this product writes begins


class LogError(MissionError):
    """A log directory or file that cannot be used: not one of ours, a symbolic link, a line that breaks
    the schema. The message names the file (and the line and key)."""


# --- the log directory: files are data inside it, never paths out of it ---------------------------------
def log_member(directory: str | Path, name: str) -> Path:
    """directory/name, to be read: LogError if it is a symbolic link (a log's files are its own)."""
    p = Path(directory) / name
    if p.is_symlink():
        raise LogError(f"{p}: is a symbolic link; a log's files are read only from inside its directory")
    return p


def open_for_reading(path: str | Path, what: str = "log") -> IO[bytes]:
    """A log file opened to be read, in binary: LogError if it is not a regular file (a pipe or a device
    would block the reader forever) or cannot be opened."""
    p = Path(path)
    try:
        fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError as exc:
        raise LogError(f"{p}: cannot read the {what}: {exc.strerror or exc}") from None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise LogError(f"{p}: not a regular file (a directory, pipe, socket or device), not a {what}")
        os.set_blocking(fd, True)
    except BaseException:
        os.close(fd)
        raise
    return os.fdopen(fd, "rb")


def _is_our_log(d: Path) -> bool:
    """Whether d holds a mission log this product wrote: its mission.jsonl empty or opening with a header."""
    try:
        fd = os.open(d / LOG_FILE, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError:
        return False
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            return False
        head = os.read(fd, len(_HEADER_START))
    finally:
        os.close(fd)
    return head in (b"", _HEADER_START)


def claim_log_dir(directory: str | Path) -> Path:
    """The directory a command writes its log in, made if missing. It must be empty or a mission log of
    ours (its mission.jsonl opens with a header line), and every file of LOG_NAMES in it a regular file
    with one link (a symbolic link would have what it points to overwritten). LogError naming the
    directory or the file otherwise, before anything is written."""
    d = Path(directory)
    if d.exists() and not d.is_dir():
        raise LogError(f"{d}: exists and is not a directory (a mission log is a directory)")
    try:
        d.mkdir(parents=True, exist_ok=True)
        names = os.listdir(d)
    except OSError as exc:
        raise LogError(f"{d}: cannot make or list the log directory: {exc.strerror or exc}") from None
    for name in LOG_NAMES:
        p = d / name
        try:
            st = os.lstat(p)
        except FileNotFoundError:
            continue
        except OSError as exc:
            raise LogError(f"{p}: cannot check it: {exc.strerror or exc}") from None
        _check_writable(p, st)
    if names and not _is_our_log(d):
        raise LogError(f"{d}: not empty and not a mission log (no {LOG_FILE} of ours in it): nothing written; "
                       "give a new or empty directory, or one of this product's run directories")
    return d


def _check_writable(p: Path, st: os.stat_result) -> None:
    if stat.S_ISLNK(st.st_mode):
        raise LogError(f"{p}: is a symbolic link: not written through (what it points to would be overwritten); "
                       "remove it or give another directory")
    if not stat.S_ISREG(st.st_mode):
        raise LogError(f"{p}: not a regular file (a directory, device, pipe or socket): not written")
    if st.st_nlink > 1:
        raise LogError(f"{p}: has {st.st_nlink} hard links: not written (the other names would change too)")


def open_log_file(path: str | Path, binary: bool = False, buffering: int = -1) -> IO[Any]:
    """`path` opened for writing from its start, never through a symbolic link (O_NOFOLLOW), never a
    file with other hard links, a pipe or a device: LogError naming it."""
    p = Path(path)
    flags = os.O_WRONLY | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC
    try:
        fd = os.open(p, flags, 0o644)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise LogError(f"{p}: is a symbolic link: not written through (what it points to would be "
                           "overwritten); remove it or give another directory") from None
        raise LogError(f"{p}: cannot write it: {exc.strerror or exc}") from None
    try:
        _check_writable(p, os.fstat(fd))
        os.ftruncate(fd, 0)
        os.set_blocking(fd, True)
    except BaseException:
        os.close(fd)
        raise
    if binary:
        return os.fdopen(fd, "wb", buffering=buffering)
    return os.fdopen(fd, "w", encoding="utf-8", buffering=buffering)


def _clean(value: Any) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, np.ndarray):
        return _clean(value.tolist())
    if isinstance(value, np.generic):
        return _clean(value.item())
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    return value


class MissionLogWriter:
    """Writes `DIR/mission.jsonl` line by line. Use as a context manager."""

    def __init__(self, directory: str | Path, mission: dict[str, Any], **header: Any):
        self.directory = claim_log_dir(directory)
        self.path = self.directory / LOG_FILE
        self._fh: TextIO | None = open_log_file(self.path)  # type: ignore[assignment]
        self._write({"type": "header", "schema": LOG_SCHEMA, "mission": mission, **header})

    def _write(self, record: dict[str, Any]) -> None:
        if self._fh is None:
            raise ValueError("mission log is closed")
        try:  # plain JSON types (a step line): orjson writes NaN and inf as null, as _clean does
            line = orjson.dumps(record).decode("utf-8")
        except TypeError:  # numpy scalars or arrays, integer keys, integers beyond 64 bits somewhere
            line = json.dumps(_clean(record), allow_nan=False, separators=(",", ":"))
        self._fh.write(line + "\n")
        self._fh.flush()

    def step(self, t: float, ids: np.ndarray, states: np.ndarray, active: np.ndarray, grad: np.ndarray,
             u_nom: np.ndarray, u: np.ndarray, H: float, H_C: float, H_O: float, holes: int,
             h_min: float | None, **extra: Any) -> None:
        """One control step. states, grad, u_nom, u: (n, 4) in the order of ids (n,)."""
        agents = [{"id": int(i), "x": float(s[0]), "y": float(s[1]), "z": float(s[2]),
                   "focal_length": float(s[3]), "active": bool(a)}
                  for i, s, a in zip(np.asarray(ids).tolist(), np.asarray(states).tolist(), np.asarray(active).tolist(),
                                     strict=True)]
        grad, u_nom, u = (x.tolist() if isinstance(x, np.ndarray) else x for x in (grad, u_nom, u))
        self._write({"type": "step", "t": float(t), "agents": agents, "grad": grad, "u_nom": u_nom, "u": u,
                     "H": float(H), "H_C": float(H_C), "H_O": float(H_O), "holes": int(holes),
                     "h_min": None if h_min is None else float(h_min), **extra})

    def event(self, t: float, kind: str, message: str, agent: int | None = None, **extra: Any) -> None:
        self._write({"type": "event", "t": float(t), "kind": kind, "agent": agent, "message": message,
                     **extra})

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None

    def __enter__(self) -> MissionLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class MissionLog:
    """A mission log: what `read_log` reads back and what `simulate` returns (one per-step record type).
    Arrays are per step, agents in the order of the first step line.

    t: (T,) [s]; ids: (n,); states: (T, n, 4) (x, y, z, lambda); active: (T, n); grad, u_nom, u:
    (T, n, 4); H, H_C, H_O: (T,); holes: (T,); h_min: (T,) NaN where the step had no triangle.
    """

    header: dict[str, Any]
    t: np.ndarray
    ids: np.ndarray
    states: np.ndarray
    active: np.ndarray
    grad: np.ndarray
    u_nom: np.ndarray
    u: np.ndarray
    H: np.ndarray
    H_C: np.ndarray
    H_O: np.ndarray
    holes: np.ndarray
    h_min: np.ndarray
    events: list[dict[str, Any]] = field(default_factory=list)
    path: Path | None = None

    @property
    def mission(self) -> dict[str, Any]:
        return self.header["mission"]

    @property
    def label(self) -> str:
        return str(self.header.get("label") or self.mission["mission"]["name"])

    @property
    def cbf(self) -> bool:
        """Whether the barrier was on (the header's flag, else the mission's [cbf] enabled)."""
        return bool(self.header.get("cbf", self.mission["cbf"]["enabled"]))

    @property
    def fallbacks(self) -> int:
        """Number of QP fallbacks (events of kind qp_fallback)."""
        return sum(1 for e in self.events if e.get("kind") == "qp_fallback")

    def summary(self) -> dict[str, Any]:
        """Initial and final H, steps with holes, least h, QP fallbacks."""
        h = self.h_min[np.isfinite(self.h_min)]
        return {"mission": self.mission["mission"]["name"], "cbf": self.cbf, "steps": int(self.t.size),
                "duration": float(self.t[-1]) if self.t.size else 0.0,
                "H_initial": float(self.H[0]), "H_final": float(self.H[-1]), "H_max": float(self.H.max()),
                "steps_with_holes": int(np.count_nonzero(self.holes)), "max_holes": int(self.holes.max()),
                "first_hole_t": float(self.t[np.argmax(self.holes > 0)]) if self.holes.any() else None,
                "h_min": float(h.min()) if h.size else None, "qp_fallbacks": self.fallbacks}


def iter_records(path: str | Path) -> Iterator[dict[str, Any]]:
    """The records of a mission log file or directory, each a JSON object of at most MAX_LINE_BYTES;
    a truncated last line (a crash) is skipped. Anything else that is not a record is a LogError naming
    the file and the line. Not checked against the schema here: `read_log` and `read_header` do."""
    p = Path(path)
    if p.is_dir():
        p = log_member(p, LOG_FILE)
    with open_for_reading(p, "mission log") as fh:
        k = 0
        while True:
            line = fh.readline(MAX_LINE_BYTES + 1)
            if not line:
                return
            k += 1
            if len(line) > MAX_LINE_BYTES:
                raise LogError(f"{p}:{k}: a line of more than {MAX_LINE_BYTES} bytes; a mission log's lines are "
                               "at most that (a step of 254 agents is about 150 kB)")
            try:
                rec = orjson.loads(line)
            except orjson.JSONDecodeError as exc:
                if not line.endswith(b"\n") and not fh.read(1):
                    return  # the last line, cut by a crash
                rec = _lenient(line)  # 1e400 or NaN: read, so that the schema check names the key
                if rec is None:
                    raise LogError(f"{p}:{k}: not a JSON line ({exc})") from None
            if not isinstance(rec, dict):
                raise LogError(f"{p}:{k}: a JSON {type(rec).__name__}, not a record (an object with a \"type\")")
            yield rec


def _lenient(line: bytes) -> Any:
    """The line as Python's json reads it (NaN, Infinity, 1e400 as floats, which the schema then refuses
    by key), or None if that fails too."""
    try:
        return json.loads(line)
    except (ValueError, RecursionError):
        return None


# --- the schema, line by line --------------------------------------------------------------------------------
_NUM = "a number"


def _bad(where: str, key: str, value: Any, why: str) -> LogError:
    text = repr(value)
    if len(text) > 80:
        text = f"{text[:60]}... ({len(text)} characters)"
    return LogError(f"{where}: {key} = {text}: {why}")


def _number(where: str, key: str, v: Any, *, null: bool = False) -> float:
    """v as a float: a JSON number (orjson has refused NaN, infinities and 1e400 already), or null (NaN)
    where the writer writes a non-finite value as null."""
    if v is None and null:
        return math.nan
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise _bad(where, key, v, f"expected {_NUM}{' or null' if null else ''}")
    f = float(v)
    if not math.isfinite(f):
        raise _bad(where, key, v, "expected a finite number")
    return f


def _integer(where: str, key: str, v: Any, lo: int, hi: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise _bad(where, key, v, f"expected an integer within {lo}..{hi}")
    return v


def _string(where: str, key: str, v: Any, limit: int = MAX_TEXT) -> str:
    if not isinstance(v, str) or len(v) > limit:
        raise _bad(where, key, v, f"expected a string of at most {limit} characters")
    return v


def tlog_name(where: str, v: Any) -> str:
    """The header's `tlog`: a bare file name inside the log's own directory (never a path)."""
    if (not isinstance(v, str) or not v or len(v) > 255 or v in (".", "..") or "/" in v or "\\" in v
            or "\0" in v or v != v.strip() or not v.endswith(".tlog")):
        raise _bad(where, "tlog", v, "expected the bare name of a .tlog file in the log's own directory "
                   "(no path)")
    return v


def check_header(rec: Any, where: str) -> dict[str, Any]:
    """The header line, checked: type, schema, the resolved mission (a table; the mission loader checks
    its keys), and the optional tlog, label, source and cbf."""
    if not isinstance(rec, dict) or rec.get("type") != "header":
        raise LogError(f"{where}: not a mission log (its first line is not a header)")
    schema = rec.get("schema")
    if isinstance(schema, bool) or schema != LOG_SCHEMA:
        raise LogError(f"{where}: log schema {schema!r}, this build reads schema {LOG_SCHEMA}")
    if not isinstance(rec.get("mission"), dict):
        raise _bad(where, "mission", rec.get("mission"), "expected the resolved mission (a table)")
    if rec.get("tlog") is not None:
        tlog_name(where, rec["tlog"])
    for key in ("label", "source"):
        if rec.get(key) is not None:
            _string(where, key, rec[key])
    if "cbf" in rec and not isinstance(rec["cbf"], bool):
        raise _bad(where, "cbf", rec["cbf"], "expected true or false")
    return rec


def _per_agent(where: str, key: str, v: Any, n: int) -> list[list[float]]:
    if not isinstance(v, list) or len(v) != n:
        raise _bad(where, key, v, f"expected a list of {n} per-agent lists (one per agent of the line)")
    out = []
    for a, row in enumerate(v):
        if not isinstance(row, list) or len(row) != 4:
            raise _bad(where, f"{key}[{a}]", row, "expected 4 numbers (vx, vy, vz, zoom)")
        out.append([_number(where, f"{key}[{a}][{c}]", x, null=True) for c, x in enumerate(row)])
    return out


class _Step(NamedTuple):
    t: float
    ids: list[int]
    states: list[list[float]]
    active: list[bool]
    grad: list[list[float]]
    u_nom: list[list[float]]
    u: list[list[float]]
    H: float
    H_C: float
    H_O: float
    holes: int
    h_min: float


def check_step(rec: dict[str, Any], where: str) -> _Step:
    """A step line, checked key by key against the schema (values as the arrays of MissionLog take them)."""
    t = _number(where, "t", rec.get("t"))
    agents = rec.get("agents")
    if not isinstance(agents, list) or not 1 <= len(agents) <= MAX_AGENTS:
        raise _bad(where, "agents", agents, f"expected a list of 1..{MAX_AGENTS} agents {{id, x, y, z, "
                   "focal_length, active}")
    ids, states, active = [], [], []
    for a, ag in enumerate(agents):
        if not isinstance(ag, dict):
            raise _bad(where, f"agents[{a}]", ag, "expected {id, x, y, z, focal_length, active}")
        ids.append(_integer(where, f"agents[{a}].id", ag.get("id"), 0, 65535))
        states.append([_number(where, f"agents[{a}].{k}", ag.get(k), null=True)
                       for k in ("x", "y", "z", "focal_length")])
        act = ag.get("active")
        if not isinstance(act, bool):
            raise _bad(where, f"agents[{a}].active", act, "expected true or false")
        active.append(act)
    n = len(agents)
    return _Step(t, ids, states, active, _per_agent(where, "grad", rec.get("grad"), n),
                 _per_agent(where, "u_nom", rec.get("u_nom"), n), _per_agent(where, "u", rec.get("u"), n),
                 _number(where, "H", rec.get("H"), null=True), _number(where, "H_C", rec.get("H_C"), null=True),
                 _number(where, "H_O", rec.get("H_O"), null=True),
                 _integer(where, "holes", rec.get("holes"), 0, 1 << 31),
                 _number(where, "h_min", rec.get("h_min"), null=True))


def check_event(rec: dict[str, Any], where: str) -> dict[str, Any]:
    """An event line: t (a number or null), kind and message (strings), agent (an id or null); the
    optional step_t (a number or null) and u (4 numbers or nulls) its readers use."""
    if rec.get("t") is not None:
        _number(where, "t", rec["t"])
    _string(where, "kind", rec.get("kind"), 64)
    _string(where, "message", rec.get("message", ""))
    if rec.get("agent") is not None:
        _integer(where, "agent", rec["agent"], 0, 65535)
    if rec.get("step_t") is not None:
        _number(where, "step_t", rec["step_t"])
    if rec.get("u") is not None:
        _per_agent(where, "u", [rec["u"]], 1)
    return rec


def read_header(path: str | Path) -> dict[str, Any]:
    """The header line of a mission log (read alone, checked; not the whole file). LogError if none."""
    p = Path(path)
    where = f"{p / LOG_FILE if p.is_dir() else p}:1"
    first = next(iter_records(p), None)
    if first is None:
        raise LogError(f"{where}: not a mission log (no header line)")
    return check_header(first, where)


def read_log(path: str | Path) -> MissionLog:
    """Read a mission log directory (or its mission.jsonl) into arrays; every line checked against the
    schema (LogError naming the file, the line and the key)."""
    p = Path(path)
    name = p / LOG_FILE if p.is_dir() else p
    records = iter_records(p)
    first = next(records, None)
    if first is None:
        raise LogError(f"{name}: not a mission log (no header line)")
    header = check_header(first, f"{name}:1")
    try:  # the resolved mission, through the mission loader's checks (what every reader of it relies on)
        load_mission(header["mission"])
    except MissionError as exc:
        raise LogError(f"{name}:1: the header's mission: {exc}") from None
    steps: list[_Step] = []
    events: list[dict[str, Any]] = []
    for k, rec in enumerate(records, 2):
        where = f"{name}:{k}"
        kind = rec.get("type")
        if kind == "step":
            s = check_step(rec, where)
            if steps and s.ids != steps[0].ids:
                raise _bad(where, "agents", s.ids, f"ids differ from the first step's {steps[0].ids}")
            steps.append(s)
        elif kind == "event":
            events.append(check_event(rec, where))
        else:
            raise _bad(where, "type", kind, "expected \"step\" or \"event\" (the header is the first line only)")
    if not steps:
        raise LogError(f"{name}: no step lines")
    return MissionLog(
        header=header, t=np.array([s.t for s in steps]), ids=np.array(steps[0].ids),
        states=np.array([s.states for s in steps]), active=np.array([s.active for s in steps]),
        grad=np.array([s.grad for s in steps]), u_nom=np.array([s.u_nom for s in steps]),
        u=np.array([s.u for s in steps]), H=np.array([s.H for s in steps]), H_C=np.array([s.H_C for s in steps]),
        H_O=np.array([s.H_O for s in steps]), holes=np.array([s.holes for s in steps]),
        h_min=np.array([s.h_min for s in steps]), events=events, path=Path(path),
    )
