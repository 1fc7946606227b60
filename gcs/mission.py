"""The mission file (TOML): load, validate, fill defaults, and give it back as the resolved dict.

A mission describes the area, the density, the sensing model, the barrier, the limits and the agents.
Every mistake raises `MissionError` naming the key and the bad value; nothing is half-loaded.
The resolved form (`Mission.to_dict()`) has the file's keys with every default filled in: it is what
the mission log's header carries, and `load_mission(that_dict)` gives the same mission back.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from gcs.core.controller import BarrierSettings, ControllerConfig, Gains, Limits
from gcs.core.grid import Grid, make_grid
from gcs.core.sensing import SensingModel, fov_radius
from protocol.zenoh_keys import chunk

SCHEMA = 1


class MissionError(ValueError):
    """A mission file or dict that cannot be flown; the message names the key and the value."""


@dataclass(frozen=True)
class Gaussian:
    """One bump of the density: `weight * exp(-(q - mean)^T cov^-1 (q - mean) / 2)`."""

    weight: float
    mean: tuple[float, float]
    cov: tuple[tuple[float, float], tuple[float, float]]


@dataclass(frozen=True)
class Agent:
    """Initial state of one agent. position: world frame (x east, y north, z up) [m]."""

    id: int
    position: tuple[float, float, float]
    focal_length: float
    mavlink: str | None = None


@dataclass(frozen=True)
class Mission:
    """A validated mission. Units: metres, seconds, focal length in the lens unit of `r` (mm).

    The sections the controller reads are the core's own settings objects, one field per file key:
    sensing [sensing], cbf [cbf], limits [limits], controller [controller]."""

    name: str
    dt: float
    duration: float
    polygon: np.ndarray = field(repr=False)  # (V, 2) [m], counter-clockwise, convex
    resolution: float
    density_base: float
    gaussians: tuple[Gaussian, ...]
    sensing: SensingModel
    cbf: BarrierSettings
    limits: Limits
    agents: tuple[Agent, ...]
    controller: Gains = field(default_factory=Gains)
    extra: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    @property
    def n(self) -> int:
        return len(self.agents)

    @property
    def ids(self) -> np.ndarray:
        """Agent ids in file order, shape (n,)."""
        return np.array([a.id for a in self.agents], dtype=int)

    def initial_states(self) -> np.ndarray:
        """States p_i = (x, y, z, lambda) of all agents, shape (n, 4) [m, m, m, lens unit]."""
        return np.array([[*a.position, a.focal_length] for a in self.agents], dtype=float)

    def grid(self, resolution: float | None = None) -> Grid:
        """The grid of Q with the density, at the mission's resolution unless another is given."""
        gaussians = [(g.weight, np.array(g.mean), np.array(g.cov)) for g in self.gaussians]
        return make_grid(self.polygon, resolution or self.resolution, self.density_base, gaussians)

    def controller_config(self, cbf: bool | None = None) -> ControllerConfig:
        """The core's controller configuration; cbf overrides [cbf] enabled."""
        barrier = self.cbf if cbf is None else replace(self.cbf, enabled=bool(cbf))
        return ControllerConfig(model=self.sensing, dt=self.dt, gains=self.controller, cbf=barrier,
                                limits=self.limits, fence=self.polygon if self.limits.geofence else None)

    def with_section(self, section: str, **values: Any) -> Mission:
        """A copy with keys of one section changed (names as in the file), validated again."""
        d = self.to_dict()
        if section not in d or not isinstance(d[section], dict):
            raise MissionError(f"{section}: not a section with keys")
        d[section].update(values)
        return load_mission(d)

    def to_dict(self) -> dict[str, Any]:
        """The resolved mission: the file's keys, defaults filled in (JSON- and TOML-serialisable)."""
        d: dict[str, Any] = {
            "mission": {"name": self.name, "dt": self.dt, "duration": self.duration},
            "domain": {"polygon": self.polygon.tolist(), "resolution": self.resolution},
            "density": {
                "base": self.density_base,
                "gaussian": [
                    {"weight": g.weight, "mean": list(g.mean), "cov": [list(row) for row in g.cov]}
                    for g in self.gaussians
                ],
            },
            "sensing": asdict(self.sensing),
            "cbf": asdict(self.cbf),
            "limits": asdict(self.limits),
            "controller": asdict(self.controller),
            "agents": [],
        }
        for a in self.agents:
            entry: dict[str, Any] = {"id": a.id, "position": list(a.position), "focal_length": a.focal_length}
            if a.mavlink is not None:
                entry["mavlink"] = a.mavlink
            d["agents"].append(entry)
        for section, values in self.extra.items():
            d[section] = values
        return d


# Each section: key -> (kind, default). A default of REQUIRED means the key must be given.
REQUIRED = object()
_SECTIONS: dict[str, dict[str, tuple[str, Any]]] = {
    "mission": {"name": ("str", REQUIRED), "dt": ("pos", REQUIRED), "duration": ("pos", REQUIRED)},
    "domain": {"polygon": ("polygon", REQUIRED), "resolution": ("pos", REQUIRED)},
    "density": {"base": ("nonneg", REQUIRED), "gaussian": ("gaussians", [])},
    "sensing": {"r": ("pos", REQUIRED), "kappa": ("pos", REQUIRED), "R": ("pos", REQUIRED),
                "sigma": ("pos", REQUIRED)},
    "cbf": {"enabled": ("bool", REQUIRED), "M": ("pos", REQUIRED), "w_lambda": ("pos", REQUIRED),
            "alpha_gain": ("pos", 1.0), "limits_gain": ("pos", 1.0)},
    "limits": {"speed": ("pos", REQUIRED), "climb": ("pos", REQUIRED), "zoom_rate": ("pos", REQUIRED),
               "z_min": ("pos", REQUIRED), "z_max": ("pos", REQUIRED), "focal_min": ("pos", REQUIRED),
               "focal_max": ("pos", REQUIRED), "min_separation": ("nonneg", 0.0),
               "geofence": ("bool", True)},
    # Gradient-to-velocity gains: u_nom = gain * dH/d(x, y, z), zoom_gain * dH/dlambda.
    "controller": {"gain": ("pos", 1e-3), "zoom_gain": ("pos", 1e-3)},
}
_AGENT_KEYS: dict[str, tuple[str, Any]] = {
    "id": ("int", REQUIRED),
    "position": ("vec3", REQUIRED),
    "focal_length": ("pos", REQUIRED),
    "mavlink": ("str", None),
}
# Sections other parts of the product own (vehicle links, zenoh); passed through untouched here.
_PASSTHROUGH = {"network", "vehicles"}


def key_error(key: str, value: Any, why: str) -> MissionError:
    return MissionError(f"{key} = {value!r}: {why}")


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def check_value(kind: str, key: str, v: Any) -> Any:
    if kind == "str":
        if not isinstance(v, str) or not v:
            raise key_error(key, v, "expected a non-empty string")
        return v
    if kind == "bool":
        if not isinstance(v, bool):
            raise key_error(key, v, "expected true or false")
        return v
    if kind == "int":
        if not isinstance(v, int) or isinstance(v, bool) or v < 0:
            raise key_error(key, v, "expected a non-negative integer")
        return v
    if kind in ("pos", "nonneg", "num"):
        if not _is_number(v) or not math.isfinite(v):
            raise key_error(key, v, "expected a finite number")
        if kind == "pos" and v <= 0:
            raise key_error(key, v, "must be positive")
        if kind == "nonneg" and v < 0:
            raise key_error(key, v, "must not be negative")
        return float(v)
    if kind == "vec2" or kind == "vec3":
        size = int(kind[-1])
        if not isinstance(v, list | tuple) or len(v) != size or not all(_is_number(c) for c in v):
            raise key_error(key, v, f"expected a list of {size} numbers")
        if not all(math.isfinite(c) for c in v):
            raise key_error(key, v, "expected finite numbers")
        return tuple(float(c) for c in v)
    if kind == "polygon":
        return _check_polygon(key, v)
    if kind == "gaussians":
        return _check_gaussians(key, v)
    raise AssertionError(kind)


def _check_polygon(key: str, v: Any) -> np.ndarray:
    if not isinstance(v, list | tuple) or len(v) < 3:
        raise key_error(key, v, "expected a list of at least 3 [x, y] vertices")
    pts = np.array([check_value("vec2", f"{key}[{k}]", p) for k, p in enumerate(v)], dtype=float)
    e = np.roll(pts, -1, axis=0) - pts
    cross = e[:, 0] * np.roll(e[:, 1], -1) - e[:, 1] * np.roll(e[:, 0], -1)
    scale = float(np.max(np.abs(e))) ** 2
    if np.any(np.linalg.norm(e, axis=1) == 0):
        raise key_error(key, v, "has repeated consecutive vertices")
    if np.all(cross >= -1e-12 * scale):
        ccw = pts
    elif np.all(cross <= 1e-12 * scale):
        ccw = pts[::-1].copy()
    else:
        raise key_error(key, v, "is not convex (the mission space must be a convex polygon)")
    area = 0.5 * float(np.sum(ccw[:, 0] * np.roll(ccw[:, 1], -1) - np.roll(ccw[:, 0], -1) * ccw[:, 1]))
    if area <= 0:
        raise key_error(key, v, "has no area")
    return ccw


def _check_gaussians(key: str, v: Any) -> tuple[Gaussian, ...]:
    if not isinstance(v, list):
        raise key_error(key, v, "expected an array of tables [[density.gaussian]]")
    out = []
    for k, g in enumerate(v):
        where = f"{key}[{k}]"
        if not isinstance(g, dict):
            raise key_error(where, g, "expected a table with weight, mean, cov")
        unknown = set(g) - {"weight", "mean", "cov"}
        if unknown:
            raise key_error(f"{where}.{sorted(unknown)[0]}", g[sorted(unknown)[0]], "unknown key")
        for must in ("weight", "mean", "cov"):
            if must not in g:
                raise MissionError(f"{where}.{must}: missing")
        weight = check_value("num", f"{where}.weight", g["weight"])
        mean = check_value("vec2", f"{where}.mean", g["mean"])
        cov_raw = g["cov"]
        if not isinstance(cov_raw, list) or len(cov_raw) != 2:
            raise key_error(f"{where}.cov", cov_raw, "expected [[a, b], [b, c]]")
        cov = tuple(check_value("vec2", f"{where}.cov[{r}]", row) for r, row in enumerate(cov_raw))
        c = np.array(cov)
        if not np.allclose(c, c.T, rtol=1e-9, atol=1e-12):
            raise key_error(f"{where}.cov", cov_raw, "must be symmetric")
        if np.any(np.linalg.eigvalsh(c) <= 0):
            raise key_error(f"{where}.cov", cov_raw, "must be positive definite")
        out.append(Gaussian(weight, mean, cov))  # type: ignore[arg-type]
    return tuple(out)


def check_table(given: Any, spec: dict[str, tuple[str, Any]], where: str) -> dict[str, Any]:
    """Check one table against its spec (key -> (kind, default)); defaults fill what is not given."""
    if not isinstance(given, dict):
        raise key_error(where, given, "expected a table")
    for k in given:
        if k not in spec:
            raise key_error(f"{where}.{k}", given[k], f"unknown key (known: {', '.join(spec)})")
    out = {}
    for k, (kind, default) in spec.items():
        if k in given:
            out[k] = check_value(kind, f"{where}.{k}", given[k])
        elif default is REQUIRED:
            raise MissionError(f"{where}.{k}: missing (required)")
        elif default is None or kind == "gaussians":
            out[k] = () if kind == "gaussians" else None
        else:
            out[k] = check_value(kind, f"{where}.{k}", default)
    return out


def _section(raw: dict[str, Any], name: str) -> dict[str, Any]:
    return check_table(raw.get(name, {}), _SECTIONS[name], name)


def _point_in_polygon(p: tuple[float, float], ccw: np.ndarray) -> bool:
    e = np.roll(ccw, -1, axis=0) - ccw
    rel = np.asarray(p) - ccw
    return bool(np.all(e[:, 0] * rel[:, 1] - e[:, 1] * rel[:, 0] >= -1e-9))


def load_mission(source: str | Path | dict[str, Any]) -> Mission:
    """Load and validate a mission from a TOML file path or from a dict of the same shape.

    Raises MissionError (a ValueError) naming the key and the bad value.
    """
    if isinstance(source, dict):
        raw = source
    else:
        path = Path(source)
        try:
            with path.open("rb") as fh:
                raw = tomllib.load(fh)
        except FileNotFoundError as exc:
            raise MissionError(f"{path}: no such mission file") from exc
        except tomllib.TOMLDecodeError as exc:
            raise MissionError(f"{path}: not valid TOML: {exc}") from exc
    if not isinstance(raw, dict):
        raise MissionError(f"mission: expected a table, got {type(raw).__name__}")
    known = set(_SECTIONS) | {"agents"} | _PASSTHROUGH
    for section in raw:
        if section not in known:
            raise key_error(section, raw[section], f"unknown section (known: {', '.join(sorted(known))})")
    s = {name: _section(raw, name) for name in _SECTIONS}
    name = s["mission"]["name"]
    try:
        if name == "*":
            raise ValueError("'*' is a wildcard")
        chunk(name, "mission name")
    except ValueError:
        raise key_error("mission.name", name, "must be one zenoh key chunk: letters, digits, '_', '.', '-'") from None
    lim = s["limits"]
    if lim["z_min"] >= lim["z_max"]:
        raise key_error("limits.z_min", lim["z_min"], f"must be below limits.z_max = {lim['z_max']}")
    if lim["focal_min"] >= lim["focal_max"]:
        raise key_error("limits.focal_min", lim["focal_min"], f"must be below limits.focal_max = {lim['focal_max']}")
    if s["mission"]["dt"] > s["mission"]["duration"]:
        raise key_error("mission.dt", s["mission"]["dt"], "is longer than mission.duration")
    poly = s["domain"]["polygon"]
    span = float(np.max(np.ptp(poly, axis=0)))
    if s["domain"]["resolution"] > span / 4:
        raise key_error("domain.resolution", s["domain"]["resolution"], f"too coarse for a domain {span:g} m wide")
    agents_raw = raw.get("agents")
    if not isinstance(agents_raw, list) or not agents_raw:
        raise key_error("agents", agents_raw, "expected at least one [[agents]] table")
    agents: list[Agent] = []
    for k, a in enumerate(agents_raw):
        where = f"agents[{k}]"
        vals = check_table(a, _AGENT_KEYS, where)
        x, y, z = vals["position"]
        if not lim["z_min"] <= z <= lim["z_max"]:
            raise key_error(f"{where}.position", list(vals["position"]),
                        f"altitude outside limits [z_min, z_max] = [{lim['z_min']}, {lim['z_max']}]")
        if not lim["focal_min"] <= vals["focal_length"] <= lim["focal_max"]:
            raise key_error(f"{where}.focal_length", vals["focal_length"],
                        f"outside limits [focal_min, focal_max] = [{lim['focal_min']}, {lim['focal_max']}]")
        if not _point_in_polygon((x, y), poly):
            raise key_error(f"{where}.position", list(vals["position"]), "is outside domain.polygon")
        agents.append(Agent(**vals))
    ids = [a.id for a in agents]
    if len(set(ids)) != len(ids):
        dup = next(i for i in ids if ids.count(i) > 1)
        raise key_error("agents.id", dup, "appears more than once")
    if lim["min_separation"] > 0:
        p = np.array([a.position for a in agents])
        dist = np.linalg.norm(p[:, None] - p[None], axis=2) + np.eye(len(p)) * 1e9
        i, j = np.unravel_index(np.argmin(dist), dist.shape)
        if dist[i, j] < lim["min_separation"]:
            raise key_error("limits.min_separation", lim["min_separation"],
                        f"agents {ids[i]} and {ids[j]} start {dist[i, j]:.3g} m apart")
    cbf = s["cbf"]
    delta_min = min(fov_radius(a.position[2], a.focal_length, s["sensing"]["r"]) for a in agents)
    if cbf["enabled"] and cbf["M"] >= delta_min:
        raise key_error("cbf.M", cbf["M"], f"must be below the smallest field-of-view radius ({delta_min:.3g} m)")
    extra = {k: raw[k] for k in _PASSTHROUGH if k in raw}
    return Mission(
        name=s["mission"]["name"], dt=s["mission"]["dt"], duration=s["mission"]["duration"],
        polygon=poly, resolution=s["domain"]["resolution"],
        density_base=s["density"]["base"], gaussians=s["density"]["gaussian"],
        sensing=SensingModel(**s["sensing"]), cbf=BarrierSettings(**cbf), limits=Limits(**lim),
        controller=Gains(**s["controller"]),
        agents=tuple(agents), extra=extra,
    )
