"""The mission file (TOML): load, validate, fill defaults, and give it back as the resolved dict.

A mission describes the area, the density, the sensing model, the barrier, the limits and the agents.
Every mistake raises `MissionError` naming the key and the bad value; nothing is half-loaded.
The resolved form (`Mission.to_dict()`) has the file's keys with every default filled in: it is what
the mission log's header carries, and `load_mission(that_dict)` gives the same mission back.

Bad input never gets past the loader (`gcs simulate`, `gcs run`, `gcs check`, `gcs agent`, `gcs replay`
and `gcs plot` all load through here; the [network] and [vehicles] sections are checked by their
reader, gcs.run.settings, for every command): a path that is not a regular file, an unreadable or
non-UTF-8 file, a file larger than `MAX_FILE_BYTES`, text that is not TOML, an integer of more digits
than Python converts (4300), a section or key of the wrong type, NaN, an infinity or an integer too
large for a float all raise MissionError naming the key. Every number also has a physical bound
(`BOUNDS`, inclusive; where no infinity makes sense):

    mission.dt                      1e-3 .. 10 s        (1 kHz is beyond any MAVLink offboard stream)
    mission.duration                dt .. 86400 s (24 h), and at most MAX_STEPS = 10 million steps
    domain.polygon                  |x|, |y| <= 1e5 m, at most 100 vertices (one QP row per geofence edge)
    domain.resolution               > 0, at most a quarter of the domain, and within the memory budget
    density.base, gaussian weight   |value| <= 1e6; mean |x|, |y| <= 1e5 m; cov eigenvalues 1e-6 .. 1e12 m^2;
                                    at most 100 Gaussians
    sensing.r                       0 .. 1e3 lens units;  kappa 0 .. 100;  R 0 .. 1e4 m;  sigma 1e-3 .. 1e4 m
    cbf.M                           0 .. 1e4 m;  w_lambda 1e-6 .. 1e9;  alpha_gain 0 .. 1e6;  limits_gain 0 .. 1e3
    cbf.state_error                 0 .. 100 m (0 included: exact states)
    limits.speed / climb            0 .. 30 m/s / 0 .. 10 m/s (a multicopter; PX4's own caps are lower)
    limits.zoom_rate                0 .. 1e3 lens units/s
    limits.z_min, z_max             0 .. 1e4 m
    limits.focal_min, focal_max     0 .. 1e4 lens units, and 1e-3 r .. 1e3 r (a field of view between
                                    0.06 and 179.9 degrees wide, so the sensing model stays finite)
    limits.min_separation           0 .. 1e4 m
    controller.gain, zoom_gain      0 .. 1e3 (so gain * |dH/dp| stays finite for any density above)
    agents                          1 .. 254 (MAVLink system ids 1..254 on one network)
    agents.id                       0 .. 65535;  mission.name at most 64 characters, agents.mavlink 256
    agents.mavlink                  a link protocol.links parses (MAVSDK, pymavlink, MAVProxy); one baud a device

(0 .. X means a positive number up to X.) Memory budget (`MEMORY_BUDGET`, 2 GiB): the grid's cells (the
bounding box of the polygon at the resolution) times `BYTES_PER_CELL` (64: the grid keeps 17 bytes a cell,
and the widest pass over it, the cost and hole count, about 32 more), plus 8 bytes a cell of every
agent's widest possible field of view (r z_max / focal_min); and, separately, the per-step history the
offline simulator keeps (`BYTES_PER_STEP_AGENT` * agents + 48 bytes a step). The error says how many
cells and what resolution (or duration) fits.
"""

from __future__ import annotations

import math
import re
import stat
import tomllib
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from gcs.core.controller import BarrierSettings, ControllerConfig, Gains, Limits
from gcs.core.grid import Grid, make_grid
from gcs.core.sensing import SensingModel, fov_radius
from protocol.links import Link, LinkSyntaxError, parse_link
from protocol.zenoh_keys import chunk

SCHEMA = 1

MAX_FILE_BYTES = 1 << 20  # a mission file of 254 agents is about 30 kB
MAX_STEPS = 10_000_000
MAX_AGENTS = 254
MAX_VERTICES = 100
MAX_GAUSSIANS = 100
MEMORY_BUDGET = 2 << 30  # bytes
BYTES_PER_CELL = 64
BYTES_PER_FIELD_CELL = 8
BYTES_PER_STEP_AGENT = 129  # the simulator's states, grad, u_nom, u (4 float64 each) and active flag
COORD_MAX = 1e5  # [m]
FOV_RATIO = 1e3  # focal length / image-plane radius within [1 / FOV_RATIO, FOV_RATIO]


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
    """A validated mission. Units: metres, seconds, focal length in the lens unit of `r` (mm); cbf.w_lambda
    in the paper's unit (per (m/s)^2 of focal-length rate, focal length in metres).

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
    # cbf.w_lambda is the paper's weight of dlambda/dt in the QP's W, for a focal length in metres (per
    # (m/s)^2); the file's focal lengths are in mm, so the controller uses w_lambda * 1e-6 per (mm/s)^2
    # (BarrierSettings.w_lens): the paper's 1e5 is 0.1 per (mm/s)^2.
    "cbf": {"enabled": ("bool", REQUIRED), "M": ("pos", REQUIRED), "w_lambda": ("pos", REQUIRED),
            "alpha_gain": ("pos", 1.0), "limits_gain": ("pos", 1.0), "state_error": ("nonneg", 0.0)},
    "limits": {"speed": ("pos", REQUIRED), "climb": ("pos", REQUIRED), "zoom_rate": ("pos", REQUIRED),
               "z_min": ("pos", REQUIRED), "z_max": ("pos", REQUIRED), "focal_min": ("pos", REQUIRED),
               "focal_max": ("pos", REQUIRED), "min_separation": ("nonneg", 0.0),
               "geofence": ("bool", True)},
    # Gradient-to-velocity gains K, in the QP's metric: u_nom = W^-1 K dH/dp, i.e. gain * dH/d(x, y, z)
    # and zoom_gain / (w_lambda * 1e-6) * dH/dlambda [mm/s] (gcs.core.controller).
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

# Physical bounds of the numbers (inclusive): key -> (lowest, highest, unit, why). `pos` kinds must also be
# > 0. Agents' keys are under "agents.<key>". Documented in the module docstring and the README.
BOUNDS: dict[str, tuple[float, float, str, str]] = {
    "mission.dt": (1e-3, 10.0, "s", "control period between 1 ms and 10 s"),
    "mission.duration": (0.0, 86400.0, "s", "at most 24 h"),
    "domain.resolution": (0.0, COORD_MAX, "m", "grid cell"),
    "density.base": (0.0, 1e6, "", "density values up to 1e6"),
    "sensing.r": (0.0, 1e3, "lens units", "image-plane radius"),
    "sensing.kappa": (0.0, 100.0, "", "resolution exponent"),
    "sensing.R": (0.0, 1e4, "m", "preferred range"),
    "sensing.sigma": (1e-3, 1e4, "m", "range tolerance"),
    "cbf.M": (0.0, 1e4, "m", "margin"),
    "cbf.w_lambda": (1e-6, 1e9, "", "QP weight of the zoom, the QP scales by its square root"),
    "cbf.alpha_gain": (0.0, 1e6, "1/(s m^4)", "alpha(h) is capped at h / dt anyway"),
    "cbf.limits_gain": (0.0, 1e3, "1/s", "capped at 1 / dt <= 1000 anyway"),
    "cbf.state_error": (0.0, 100.0, "m", "bound of the position estimates' error per axis"),
    "limits.speed": (0.0, 30.0, "m/s", "a multicopter's horizontal speed"),
    "limits.climb": (0.0, 10.0, "m/s", "a multicopter's vertical speed"),
    "limits.zoom_rate": (0.0, 1e3, "lens units/s", "focal-length rate"),
    "limits.z_min": (0.0, 1e4, "m", "altitude"),
    "limits.z_max": (0.0, 1e4, "m", "altitude"),
    "limits.focal_min": (0.0, 1e4, "lens units", "focal length"),
    "limits.focal_max": (0.0, 1e4, "lens units", "focal length"),
    "limits.min_separation": (0.0, 1e4, "m", "distance between agents"),
    "controller.gain": (0.0, 1e3, "(m/s) per unit of dH/dp", "so that gain * |dH/dp| stays finite"),
    "controller.zoom_gain": (0.0, 1e3, "(lens units/s) per unit of dH/dlambda",
                             "so that zoom_gain * |dH/dlambda| stays finite"),
    "agents.id": (0, 65535, "", "a 16-bit agent id"),
    "agents.focal_length": (0.0, 1e4, "lens units", "focal length"),
}
# Longest strings.
_MAX_LEN = {"mission.name": 64, "agents.mavlink": 256}


def _bounded(key: str, v: Any, bound: str | None = None) -> Any:
    """v, if within BOUNDS[bound or key] (and _MAX_LEN for strings); else a MissionError naming key."""
    name = bound or key
    if isinstance(v, str):
        if len(v) > _MAX_LEN.get(name, len(v)):
            raise key_error(key, v, f"longer than {_MAX_LEN[name]} characters")
        return v
    if name not in BOUNDS or v is None or isinstance(v, bool):
        return v
    lo, hi, unit, why = BOUNDS[name]
    unit = f" {unit}" if unit else ""
    if v < lo:
        raise key_error(key, v, f"must be at least {lo:g}{unit} ({why})")
    if v > hi:
        raise key_error(key, v, f"must be at most {hi:g}{unit} ({why})")
    return v


def _short_repr(value: Any, limit: int = 120) -> str:
    text = repr(value)
    return text if len(text) <= limit else f"{text[:limit - 20]}... ({len(text)} characters)"


def key_error(key: str, value: Any, why: str) -> MissionError:
    return MissionError(f"{key} = {_short_repr(value)}: {why}")


def _is_number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def _finite(v: Any) -> float | None:
    """v as a finite float, or None (not a number, NaN, infinite, or an integer too large for a float)."""
    if not _is_number(v):
        return None
    try:
        f = float(v)
    except OverflowError:
        return None
    return f if math.isfinite(f) else None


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
        f = _finite(v)
        if f is None:
            raise key_error(key, v, "expected a finite number")
        if kind == "pos" and f <= 0:
            raise key_error(key, v, "must be positive")
        if kind == "nonneg" and f < 0:
            raise key_error(key, v, "must not be negative")
        return f + 0.0  # -0.0 -> 0.0
    if kind == "vec2" or kind == "vec3":
        size = int(kind[-1])
        if not isinstance(v, list | tuple) or len(v) != size or not all(_is_number(c) for c in v):
            raise key_error(key, v, f"expected a list of {size} numbers")
        coords = [_finite(c) for c in v]
        if any(c is None for c in coords):
            raise key_error(key, v, "expected finite numbers")
        return tuple(c + 0.0 for c in coords)  # type: ignore[operator]
    if kind == "polygon":
        return _check_polygon(key, v)
    if kind == "gaussians":
        return _check_gaussians(key, v)
    raise AssertionError(kind)


def _check_coords(key: str, v: Any) -> tuple[float, ...]:
    """A ground point [x, y] [m] within |x|, |y| <= COORD_MAX."""
    pt = check_value("vec2", key, v)
    if max(abs(c) for c in pt) > COORD_MAX:
        raise key_error(key, v, f"coordinates must be within +-{COORD_MAX:g} m")
    return pt  # type: ignore[no-any-return]


def _check_polygon(key: str, v: Any) -> np.ndarray:
    if not isinstance(v, list | tuple) or len(v) < 3:
        raise key_error(key, v, "expected a list of at least 3 [x, y] vertices")
    if len(v) > MAX_VERTICES:
        raise key_error(key, v, f"has {len(v)} vertices, at most {MAX_VERTICES} (one QP row per geofence edge)")
    pts = np.array([_check_coords(f"{key}[{k}]", p) for k, p in enumerate(v)], dtype=float)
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
    if len(v) > MAX_GAUSSIANS:
        raise key_error(key, f"{len(v)} tables", f"at most {MAX_GAUSSIANS} (each is a pass over the grid)")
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
        if abs(weight) > 1e6:
            raise key_error(f"{where}.weight", g["weight"], "must be within +-1e6 (density values up to 1e6)")
        mean = _check_coords(f"{where}.mean", g["mean"])
        cov_raw = g["cov"]
        if not isinstance(cov_raw, list) or len(cov_raw) != 2:
            raise key_error(f"{where}.cov", cov_raw, "expected [[a, b], [b, c]]")
        cov = tuple(check_value("vec2", f"{where}.cov[{r}]", row) for r, row in enumerate(cov_raw))
        c = np.array(cov)
        if not np.allclose(c, c.T, rtol=1e-9, atol=1e-12):
            raise key_error(f"{where}.cov", cov_raw, "must be symmetric")
        if not np.all(np.abs(c) <= 1e12):
            raise key_error(f"{where}.cov", cov_raw, "entries must be within +-1e12 m^2")
        eig = np.linalg.eigvalsh(c)
        if np.any(eig <= 0):
            raise key_error(f"{where}.cov", cov_raw, "must be positive definite")
        if np.any(eig < 1e-6):
            raise key_error(f"{where}.cov", cov_raw, f"eigenvalue {eig.min():.3g} below 1e-6 m^2 (a bump under 1 mm)")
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
    base = re.sub(r"\[\d+\]$", "", where)  # agents[3] -> agents, for BOUNDS
    for k, (kind, default) in spec.items():
        if k in given:
            out[k] = _bounded(f"{where}.{k}", check_value(kind, f"{where}.{k}", given[k]), f"{base}.{k}")
        elif default is REQUIRED:
            raise MissionError(f"{where}.{k}: missing (required)")
        elif default is None or kind == "gaussians":
            out[k] = () if kind == "gaussians" else None
        else:
            out[k] = _bounded(f"{where}.{k}", check_value(kind, f"{where}.{k}", default), f"{base}.{k}")
    return out


def _section(raw: dict[str, Any], name: str) -> dict[str, Any]:
    return check_table(raw.get(name, {}), _SECTIONS[name], name)


def _point_in_polygon(p: tuple[float, float], ccw: np.ndarray) -> bool:
    e = np.roll(ccw, -1, axis=0) - ccw
    rel = np.asarray(p) - ccw
    return bool(np.all(e[:, 0] * rel[:, 1] - e[:, 1] * rel[:, 0] >= -1e-9))


def _read_toml(path: Path) -> dict[str, Any]:
    """The TOML table of a mission file; MissionError for anything that is not a readable UTF-8 TOML file."""
    try:
        st = path.stat()
    except FileNotFoundError as exc:
        raise MissionError(f"{path}: no such mission file") from exc
    except (OSError, ValueError) as exc:  # ValueError: a NUL byte in the path
        raise MissionError(f"{path}: cannot read the mission file: {getattr(exc, 'strerror', None) or exc}") from exc
    if stat.S_ISDIR(st.st_mode):
        raise MissionError(f"{path}: is a directory, not a mission file")
    if not stat.S_ISREG(st.st_mode):
        raise MissionError(f"{path}: not a regular file (a device, pipe or socket), not a mission file")
    if st.st_size > MAX_FILE_BYTES:
        raise MissionError(f"{path}: {st.st_size} bytes, a mission file is at most {MAX_FILE_BYTES} bytes")
    try:
        with path.open("rb") as fh:
            data = fh.read(MAX_FILE_BYTES + 1)
    except OSError as exc:
        raise MissionError(f"{path}: cannot read the mission file: {exc.strerror or exc}") from exc
    if len(data) > MAX_FILE_BYTES:
        raise MissionError(f"{path}: more than {MAX_FILE_BYTES} bytes, a mission file is at most that")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise MissionError(f"{path}: not UTF-8 text (byte 0x{data[exc.start]:02x} at offset {exc.start}); "
                           "a mission file is TOML, which is UTF-8") from exc
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise MissionError(f"{path}: not valid TOML: {exc}") from exc
    except RecursionError as exc:
        raise MissionError(f"{path}: not valid TOML: arrays or tables nested too deeply") from exc
    except ValueError as exc:  # Python's limit on the digits of an integer (4300), met inside tomllib
        raise MissionError(f"{path}: {_long_integer(text)}: far beyond any key's range") from exc


def _long_integer(text: str) -> str:
    """Where the integer too long to convert is: its line and key (for the error of `_read_toml`)."""
    table = ""
    for n, line in enumerate(text.splitlines(), 1):
        head = re.match(r"\s*\[\[?\s*([A-Za-z0-9_.\- ]+?)\s*\]\]?\s*(#.*)?$", line)
        if head:
            table = head.group(1) + "."
        digits = re.search(r"[0-9_]{1000,}", line)
        if digits:
            before = line[:digits.start()]
            key = table + before.partition("=")[0].strip() if "=" in before else "a value"
            return f"line {n}: {key} = an integer of {len(digits.group().replace('_', ''))} digits"
    return "an integer of too many digits"


def _grid_bytes(poly: np.ndarray, res: float, n: int, delta_max: float) -> tuple[float, float]:
    """(cells, bytes) of the grid of poly at res: BYTES_PER_CELL a cell of the bounding box, plus
    BYTES_PER_FIELD_CELL a cell of each of the n agents' widest field-of-view windows (radius delta_max)."""
    w, h = (float(v) for v in np.ptp(poly, axis=0))
    nx, ny = max(math.ceil(w / res), 1), max(math.ceil(h / res), 1)
    side = 2 * delta_max / res + 3
    window = min(nx, side) * min(ny, side)
    return float(nx) * ny, float(nx) * ny * BYTES_PER_CELL + n * window * BYTES_PER_FIELD_CELL


def _gib(b: float) -> str:
    return f"{b / (1 << 30):.3g} GiB"


def _round_up(x: float) -> float:
    """x rounded up to two significant digits."""
    e = 10.0 ** (math.floor(math.log10(x)) - 1)
    return math.ceil(x / e - 1e-9) * e


def _check_memory(s: dict[str, dict[str, Any]], n: int, steps: int) -> None:
    """The grid and the simulator's per-step history each within MEMORY_BUDGET (see the module docstring)."""
    poly, res, lim = s["domain"]["polygon"], s["domain"]["resolution"], s["limits"]
    delta_max = s["sensing"]["r"] * lim["z_max"] / lim["focal_min"]
    cells, need = _grid_bytes(poly, res, n, delta_max)
    if need > MEMORY_BUDGET:
        lo, hi = res, float(np.max(np.ptp(poly, axis=0))) / 4  # hi fits: at most 16 cells
        for _ in range(200):
            mid = math.sqrt(lo * hi)
            lo, hi = (mid, hi) if _grid_bytes(poly, mid, n, delta_max)[1] > MEMORY_BUDGET else (lo, mid)
        fit = _round_up(hi)
        raise key_error("domain.resolution", res, f"the grid would have {cells:.3g} cells and need about "
                        f"{_gib(need)} ({BYTES_PER_CELL} bytes a cell, {BYTES_PER_FIELD_CELL} a cell of each of "
                        f"{n} fields of view), more than the {_gib(MEMORY_BUDGET)} memory budget; a resolution "
                        f"of {fit:.2g} m or coarser fits")
    per_step = BYTES_PER_STEP_AGENT * n + 48
    if steps * per_step > MEMORY_BUDGET:
        dt = s["mission"]["dt"]
        fit = (MEMORY_BUDGET // per_step - 1) * dt
        raise key_error("mission.duration", s["mission"]["duration"], f"{steps} steps of {n} agents keep about "
                        f"{_gib(steps * per_step)} of per-step history, more than the {_gib(MEMORY_BUDGET)} "
                        f"memory budget; a duration of {fit:.6g} s or less fits at mission.dt = {dt:g} s")


def load_mission(source: str | Path | dict[str, Any]) -> Mission:
    """Load and validate a mission from a TOML file path or from a dict of the same shape.

    Raises MissionError (a ValueError) naming the key and the bad value.
    """
    if isinstance(source, dict):
        raw = source
    elif isinstance(source, str | Path):
        raw = _read_toml(Path(source))
    else:
        raise MissionError(f"mission: expected a file path or a dict, got {type(source).__name__}")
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
    dt, duration = s["mission"]["dt"], s["mission"]["duration"]
    steps = int(round(duration / dt)) + 1  # as the simulator and the runner count them
    if steps > MAX_STEPS:
        raise key_error("mission.duration", duration, f"{steps} steps of mission.dt = {dt:g} s, at most "
                        f"{MAX_STEPS} (duration <= {MAX_STEPS - 1} * dt = {(MAX_STEPS - 1) * dt:g} s)")
    r = s["sensing"]["r"]
    if lim["focal_max"] > FOV_RATIO * r:
        raise key_error("limits.focal_max", lim["focal_max"], f"must be at most {FOV_RATIO:g} * sensing.r = "
                        f"{FOV_RATIO * r:g} (a field of view narrower than 0.06 degrees)")
    if lim["focal_min"] < r / FOV_RATIO:
        raise key_error("limits.focal_min", lim["focal_min"], f"must be at least sensing.r / {FOV_RATIO:g} = "
                        f"{r / FOV_RATIO:g} (a field of view wider than 179.9 degrees)")
    poly = s["domain"]["polygon"]
    span = float(np.max(np.ptp(poly, axis=0)))
    if s["domain"]["resolution"] > span / 4:
        raise key_error("domain.resolution", s["domain"]["resolution"], f"too coarse for a domain {span:g} m wide")
    agents_raw = raw.get("agents")
    if not isinstance(agents_raw, list) or not agents_raw:
        raise key_error("agents", agents_raw, "expected at least one [[agents]] table")
    if len(agents_raw) > MAX_AGENTS:
        raise key_error("agents", f"{len(agents_raw)} tables", f"at most {MAX_AGENTS} agents (MAVLink system ids "
                        f"1..{MAX_AGENTS} on one network)")
    agents: list[Agent] = []
    radios: dict[str, tuple[str, Link]] = {}  # link key -> (first agent on it, its link)
    for k, a in enumerate(agents_raw):
        where = f"agents[{k}]"
        vals = check_table(a, _AGENT_KEYS, where)
        if vals["mavlink"] is not None:  # every form of protocol.links, checked here; opened by gcs run / check
            try:
                link = parse_link(vals["mavlink"])
            except LinkSyntaxError as exc:
                raise key_error(f"{where}.mavlink", vals["mavlink"], exc.why) from None
            first, seen = radios.setdefault(link.key, (where, link))
            if seen.baud != link.baud:
                raise key_error(f"{where}.mavlink", vals["mavlink"], f"{link.device} at {link.baud} baud, but "
                                f"{first}.mavlink has the same device at {seen.baud} baud")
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
    _check_memory(s, len(agents), steps)
    cbf = s["cbf"]
    delta_min = min(fov_radius(a.position[2], a.focal_length, s["sensing"]["r"]) for a in agents)
    if cbf["enabled"] and cbf["M"] >= delta_min:
        raise key_error("cbf.M", cbf["M"], f"must be below the smallest field-of-view radius ({delta_min:.3g} m)")
    extra = {k: raw[k] for k in _PASSTHROUGH if k in raw}
    mission = Mission(
        name=s["mission"]["name"], dt=s["mission"]["dt"], duration=s["mission"]["duration"],
        polygon=poly, resolution=s["domain"]["resolution"],
        density_base=s["density"]["base"], gaussians=s["density"]["gaussian"],
        sensing=SensingModel(**s["sensing"]), cbf=BarrierSettings(**cbf), limits=Limits(**lim),
        controller=Gains(**s["controller"]),
        agents=tuple(agents), extra=extra,
    )
    # [network] and [vehicles] are read by gcs run and gcs agent, but checked here, by their own reader,
    # for every command: a file `gcs run` refuses is refused by `gcs simulate` and `gcs check` too.
    from gcs.run.settings import run_settings

    run_settings(mission)
    return mission
