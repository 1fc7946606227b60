"""`gcs replay LOG --resim`: closed loop. The log's own mission flown again from its logged start (each
agent's position and focal length at the first step line), with overrides, into a new mission log:
offline (`gcs simulate`'s simulator) or, with `--sim`, on agent-sim through the supervisor (`gcs run
--sim`, lockstep). `gcs plot OLD NEW` then draws both on Fig. 3.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from gcs.log import LOG_FILE, MAX_LINE_BYTES, MissionLog, log_member, open_log_file, read_header
from gcs.mission import Mission, MissionError, load_mission


def from_logged_start(mission: Mission, log: MissionLog) -> Mission:
    """`mission` with every agent starting where the log's first step has it (x, y, z, focal length)."""
    d = mission.to_dict()
    first = {int(i): log.states[0, a] for a, i in enumerate(log.ids.tolist())}
    for entry in d["agents"]:
        s = first.get(int(entry["id"]))
        if s is None or not np.all(np.isfinite(s)):
            continue
        entry["position"] = [float(s[0]), float(s[1]), float(s[2])]
        entry["focal_length"] = float(s[3])
    try:
        return load_mission(d)
    except MissionError as exc:
        raise MissionError(f"the logged start does not load as a mission start: {exc}") from exc


def annotate(log_dir: str | Path, **extra: Any) -> None:
    """Add keys to the header line of the mission log in `log_dir` (rewritten atomically: a new file
    beside it, never through a symbolic link, renamed over it)."""
    path = log_member(log_dir, LOG_FILE)
    header = dict(read_header(path))
    header.update(extra)
    tmp = Path(log_dir) / (LOG_FILE + ".tmp")
    with path.open("rb") as src, open_log_file(tmp, binary=True) as out:
        src.readline(MAX_LINE_BYTES + 1)  # the old header (read_header checked it)
        out.write(json.dumps(header, allow_nan=False, separators=(",", ":")).encode("utf-8") + b"\n")
        shutil.copyfileobj(src, out)
    os.replace(tmp, path)


def resim_offline(mission: Mission, log_dir: str | Path, progress: Any = None) -> MissionLog:
    from gcs.simulate import simulate

    return simulate(mission, log_dir=log_dir, progress=progress)


def resim_flight(mission: Mission, log_dir: str | Path, *, progress: Any = None, say: Any = print) -> Any:
    """Fly `mission` with `gcs run --sim` (lockstep), as `gcs run MISSION --sim --log DIR` does; returns
    the run's summary (its exit code in it)."""
    from gcs.run import MissionRunner, RunOptions

    opts = RunOptions(sim=True, lockstep=True, log_dir=Path(log_dir), progress=progress)
    return MissionRunner(mission, opts, say=say).run()
