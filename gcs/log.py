"""The mission log: a directory with `mission.jsonl` (header, one line per control step, events).

Schema 1, line by line (flushed after every line, so a crash loses at most the line being written):
- {"type": "header", "schema": 1, "mission": <resolved mission>, "source": ..., "cbf": bool}
- {"type": "step", "t", "agents": [{id, x, y, z, focal_length, active}], "grad", "u_nom", "u",
   "H", "H_C", "H_O", "holes", "h_min"}      per-agent lists in the order of "agents"; world frame
- {"type": "event", "t", "kind", "agent" (or null), "message", ...}
Non-finite numbers are written as null (JSON has no NaN).
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import orjson

LOG_SCHEMA = 1
LOG_FILE = "mission.jsonl"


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
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.path = self.directory / LOG_FILE
        self._fh: TextIO | None = self.path.open("w", encoding="utf-8")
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
    """The records of a mission log file or directory; a truncated last line (a crash) is skipped."""
    p = Path(path)
    if p.is_dir():
        p = p / LOG_FILE
    with p.open(encoding="utf-8") as fh:
        lines = fh.readlines()
    for k, line in enumerate(lines):
        try:
            yield json.loads(line)
        except json.JSONDecodeError:
            if k == len(lines) - 1:
                return
            raise ValueError(f"{p}:{k + 1}: not a JSON line") from None


def _num(v: Any) -> float:
    return math.nan if v is None else float(v)


def read_log(path: str | Path) -> MissionLog:
    """Read a mission log directory (or its mission.jsonl) into arrays."""
    records = iter_records(path)
    header = next(records, None)
    if not header or header.get("type") != "header":
        raise ValueError(f"{path}: no header line")
    if header.get("schema") != LOG_SCHEMA:
        raise ValueError(f"{path}: log schema {header.get('schema')!r}, this reader knows {LOG_SCHEMA}")
    steps: list[dict[str, Any]] = []
    events: list[dict[str, Any]] = []
    for rec in records:
        (steps if rec.get("type") == "step" else events).append(rec)
    if not steps:
        raise ValueError(f"{path}: no step lines")
    ids = np.array([a["id"] for a in steps[0]["agents"]])
    n = len(ids)

    def per_agent(key: str) -> np.ndarray:
        return np.array([[[_num(v) for v in row] for row in s[key]] for s in steps]).reshape(len(steps), n, 4)

    states = np.array([[[a["x"], a["y"], a["z"], a["focal_length"]] for a in s["agents"]] for s in steps])
    return MissionLog(
        header=header, t=np.array([s["t"] for s in steps]), ids=ids, states=states,
        active=np.array([[a["active"] for a in s["agents"]] for s in steps]),
        grad=per_agent("grad"), u_nom=per_agent("u_nom"), u=per_agent("u"),
        H=np.array([s["H"] for s in steps]), H_C=np.array([s["H_C"] for s in steps]),
        H_O=np.array([s["H_O"] for s in steps]), holes=np.array([s["holes"] for s in steps]),
        h_min=np.array([_num(s["h_min"]) for s in steps]), events=events,
        path=Path(path),
    )
