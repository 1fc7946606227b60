"""`gcs replay LOG --resim`: closed loop. The log's own mission flown again from its logged start (each
agent's position and focal length at the first step line), with overrides, into a new mission log:
offline (`gcs simulate`'s simulator) or, with `--sim`, on agent-sim through the supervisor (`gcs run
--sim`, lockstep). `gcs plot OLD NEW` then draws both on Fig. 3.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from gcs.log import LOG_FILE, MissionLog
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
    """Add keys to the header line of the mission log in `log_dir` (rewritten atomically)."""
    path = Path(log_dir) / LOG_FILE
    lines = path.read_text(encoding="utf-8").splitlines(keepends=True)
    if not lines:
        return
    header = json.loads(lines[0])
    header.update(extra)
    lines[0] = json.dumps(header, allow_nan=False, separators=(",", ":")) + "\n"
    tmp = path.with_suffix(".jsonl.tmp")
    tmp.write_text("".join(lines), encoding="utf-8")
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
