"""Read what the simulator needs from a mission TOML: start positions, lens, limits, client ports.

Only these keys are read (the supervisor owns the full schema): `[mission] name`, `[sensing] r`,
`[limits] focal_min, focal_max, zoom_rate, speed, climb`, `[[agents]] id, position, focal_length,
mavlink`. Vehicles start on the ground below their agent's position (world ENU, z = 0).
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from protocol.camera import LensRange

__all__ = ["MissionError", "SimMission", "default_mission", "load_mission"]


class MissionError(ValueError):
    """A mission file the simulator cannot use; the message names the key and the bad value."""


@dataclass
class SimMission:
    """The simulator's view of a mission. Arrays have one row per vehicle, in the mission's agent order.

    starts: shape=(N, 3) [m] world ENU, on the ground (z = 0); focal: shape=(N,) [mm] initial focal length.
    client_ports[i]: where vehicle i's offboard client listens (None: base port + i).
    """

    name: str
    agent_ids: list[int | str]
    starts: np.ndarray
    focal: np.ndarray
    lens: LensRange
    zoom_rate: float  # [mm/s]
    r_mm: float  # image-plane radius = sensor half diagonal [mm]
    speed: float | None = None  # [m/s] the controller's horizontal limit, if given
    climb: float | None = None  # [m/s] the controller's vertical limit, if given
    client_ports: list[int | None] = field(default_factory=list)

    @property
    def n(self) -> int:
        return len(self.agent_ids)


def default_mission(n: int, spacing: float = 3.0) -> SimMission:
    """N vehicles in a row along world x (east), `spacing` [m] apart, with a 4-40 mm lens."""
    if n < 1 or n > 254:
        raise MissionError(f"vehicles must be within 1..254, got {n}")
    starts = np.zeros((n, 3))
    starts[:, 0] = spacing * np.arange(n)
    return SimMission(name="default", agent_ids=[i + 1 for i in range(n)], starts=starts,
                      focal=np.full(n, 4.0), lens=LensRange(4.0, 40.0), zoom_rate=10.0, r_mm=4.0,
                      client_ports=[None] * n)


def _num(table: dict, key: str, where: str, *, positive: bool = False, default: float | None = None) -> float:
    if key not in table:
        if default is not None:
            return default
        raise MissionError(f"{where}.{key} is missing")
    v = table[key]
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise MissionError(f"{where}.{key} must be a finite number, got {v!r}")
    if positive and v <= 0:
        raise MissionError(f"{where}.{key} must be > 0, got {v!r}")
    return float(v)


_NAME = re.compile(r"^[A-Za-z0-9_.\-]+$")
_UDPIN = re.compile(r"^udpin:(?://)?(127\.0\.0\.1|localhost|0\.0\.0\.0):(\d+)$")


def _client_port(url: object, where: str) -> int:
    if not isinstance(url, str):
        raise MissionError(f"{where} must be a string like 'udpin:127.0.0.1:14540', got {url!r}")
    m = _UDPIN.match(url.strip())
    if not m:
        raise MissionError(f"{where} = {url!r}: the simulator serves loopback only and needs "
                           "'udpin:127.0.0.1:PORT' (the client listens on PORT)")
    port = int(m.group(2))
    if not 1 <= port <= 65535:
        raise MissionError(f"{where} = {url!r}: port outside 1..65535")
    return port


def load_mission(path: str | Path) -> SimMission:
    """Parse the mission file at `path`. Raises MissionError naming the key on any problem."""
    try:
        with open(path, "rb") as f:
            doc = tomllib.load(f)
    except OSError as e:
        raise MissionError(f"cannot read mission file {path}: {e}") from None
    except tomllib.TOMLDecodeError as e:
        raise MissionError(f"mission file {path} is not valid TOML: {e}") from None
    name = doc.get("mission", {}).get("name", Path(path).stem)
    if not isinstance(name, str) or not re.match(r"^[A-Za-z0-9_.\-]+$", name):
        raise MissionError(f"mission.name must match [A-Za-z0-9_.-]+ (it is a zenoh key chunk), got {name!r}")
    sensing = doc.get("sensing", {})
    limits = doc.get("limits", {})
    r = _num(sensing, "r", "sensing", positive=True)
    fmin = _num(limits, "focal_min", "limits", positive=True)
    fmax = _num(limits, "focal_max", "limits", positive=True)
    try:
        lens = LensRange(fmin, fmax)
    except ValueError as e:
        raise MissionError(f"limits.focal_min/focal_max: {e}") from None
    zoom_rate = _num(limits, "zoom_rate", "limits", positive=True)
    speed = _num(limits, "speed", "limits", positive=True) if "speed" in limits else None
    climb = _num(limits, "climb", "limits", positive=True) if "climb" in limits else None
    agents = doc.get("agents")
    if not isinstance(agents, list) or not agents:
        raise MissionError("agents: at least one [[agents]] table is needed")
    if len(agents) > 254:
        raise MissionError(f"agents: at most 254 vehicles, got {len(agents)}")
    ids: list[int | str] = []
    starts, focal, ports = [], [], []
    for k, a in enumerate(agents):
        where = f"agents[{k}]"
        if not isinstance(a, dict):
            raise MissionError(f"{where} must be a table")
        aid = a.get("id", k + 1)
        if isinstance(aid, bool) or not isinstance(aid, int | str) or not _NAME.match(str(aid)):
            raise MissionError(f"{where}.id must be an integer or a name, got {aid!r}")
        if aid in ids:
            raise MissionError(f"{where}.id = {aid!r} is used twice")
        ids.append(aid)
        pos = a.get("position")
        if (not isinstance(pos, list) or len(pos) != 3
                or any(isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x)
                       for x in pos)):
            raise MissionError(f"{where}.position must be [x, y, z] finite numbers (m), got {pos!r}")
        starts.append([float(pos[0]), float(pos[1]), 0.0])
        f0 = _num(a, "focal_length", where, positive=True, default=fmin)
        if not fmin <= f0 <= fmax:
            raise MissionError(f"{where}.focal_length = {f0} is outside [focal_min, focal_max] = "
                               f"[{fmin}, {fmax}]")
        focal.append(f0)
        ports.append(_client_port(a["mavlink"], f"{where}.mavlink") if "mavlink" in a else None)
    return SimMission(name=name, agent_ids=ids, starts=np.array(starts), focal=np.array(focal), lens=lens,
                      zoom_rate=zoom_rate, r_mm=r, speed=speed, climb=climb, client_ports=ports)
