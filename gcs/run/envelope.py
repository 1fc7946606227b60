"""The supervisor's safety envelope: the last line of defence between the controllers and the vehicles.

Pure functions on numbers (no I/O, no clock), independent of the controllers, so that whatever a
controller (or an impostor on its zenoh key) commands, a vehicle is never commanded outside the
mission's limits:

- `clamp_command(u, focal, env, position)`: a command u = (vx, vy, vz [m/s, world ENU], dlambda/dt
  [lens unit/s]) clamped to `[limits]` (horizontal speed, climb, zoom rate), the zoom target
  focal + dlambda/dt dt to the lens range; with the vehicle's own position, the velocity that would carry
  it further out of the altitude range or the geofence is reduced (`BRAKE_GAIN` x the distance left
  to the boundary, nothing at or beyond it). Non-finite input is refused (None).
- `check_state(position, env)`: None inside the envelope (altitude range and geofence, each widened by
  `margin`), else the reason. The supervisor holds a vehicle outside it.
- Separation (`env.separation` [m], `[vehicles] separation`, 0 = off): with the other vehicles' world
  positions (`clamp_command(..., others=...)`, shape=(k, 3) [m]), the velocity closing on any of them is
  limited to SEPARATION_GAIN x the distance left above the separation distance (3-D, nothing at or
  within it); the cut is reported in `Clamped.separation` (the other's index, the distance, the closing
  speed commanded), for which the supervisor holds the vehicle. `separation_breach(position, others,
  env)`: the nearest other vehicle closer than the separation distance, if any (the last resort: the
  supervisor holds a vehicle found there). The controller's own separation barrier (`[limits]
  min_separation`, the QP's soft rows) stays: this is the supervisor's, whatever the controller commands.

The brake is looser than the controller's own barriers (limits_gain 1/s in the paper's mission): a
correct controller is never braked, only a wrong one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gcs.core.controller import Limits

__all__ = ["BRAKE_GAIN", "SEPARATION_GAIN", "Clamped", "Envelope", "SeparationCut", "check_state", "clamp_command",
           "fence_distance", "separation_breach"]

BRAKE_GAIN = 4.0  # [1/s] outward velocity allowed per metre left to the envelope's boundary
# [1/s] closing velocity allowed per metre left above the separation distance: at the speed limit v the cut
# starts v / SEPARATION_GAIN above it (1 m at 1 m/s), room enough for a held vehicle to stop before it
SEPARATION_GAIN = 1.0
_TOL = 1e-6  # relative excess below which a clamp is numerical noise (the QP's tolerance), not reported


@dataclass(frozen=True)
class Envelope:
    """What the supervisor enforces: the mission's limits, its geofence (the domain polygon, ccw, which
    the fields of view's centres, i.e. the vehicles' x, y, stay in), the margin [m] beyond which a
    vehicle's own state is out, and the control period dt [s]."""

    limits: Limits
    polygon: np.ndarray
    margin: float
    dt: float
    separation: float = 0.0  # [m] no two vehicles closer than this (0: off)

    def __post_init__(self) -> None:
        # The polygon's edge lines as plain floats (a0, a1, n0, n1: a point on the line and the outward unit
        # normal), for the quick tests that skip the exact computations when nothing is near a boundary:
        # as given (what `_brake` walks), and counter-clockwise (what `fence_distance` walks).
        poly = np.asarray(self.polygon, dtype=float).reshape(-1, 2)
        ccw = poly[::-1] if _signed_area(poly) < 0 else poly
        object.__setattr__(self, "_lines", _lines(poly))
        object.__setattr__(self, "_fence_lines", _lines(ccw))

    @classmethod
    def of(cls, limits: Limits, polygon: np.ndarray, margin: float, dt: float, separation: float = 0.0) -> Envelope:
        poly = np.asarray(polygon, dtype=float).reshape(-1, 2)
        if _signed_area(poly) < 0:
            poly = poly[::-1].copy()
        return cls(limits, poly, float(margin), float(dt), float(separation))


@dataclass(frozen=True)
class SeparationCut:
    """The separation brake acted: the command closed on `other` (its index in `others`) at `closing` [m/s]
    at `distance` [m] (3-D), more than SEPARATION_GAIN x (distance - separation) allows."""

    other: int
    distance: float
    closing: float


@dataclass(frozen=True)
class Clamped:
    """A command after the envelope: velocity (3,) world ENU [m/s], zoom rate, the zoom target focal
    length, and what was changed (empty: the command was within the limits); `braked`: those of the
    notes that say the brake at the altitude range or the geofence acted (empty: it did not)."""

    velocity: np.ndarray
    zoom_rate: float
    focal: float
    notes: tuple[str, ...]
    braked: tuple[str, ...] = ()
    separation: SeparationCut | None = None  # the separation brake acted (the nearest such other vehicle)

    @property
    def u(self) -> np.ndarray:
        return np.array([*self.velocity, self.zoom_rate])


def _signed_area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def _edges(poly: np.ndarray):
    """(start point, unit direction, outward unit normal, length) of each edge of a ccw polygon."""
    for a, b in zip(poly, np.roll(poly, -1, axis=0), strict=True):
        d = b - a
        n = float(np.hypot(*d))
        if n <= 0:
            continue
        d = d / n
        yield a, d, np.array([d[1], -d[0]]), n


def _lines(poly: np.ndarray) -> tuple[tuple[float, float, float, float], ...]:
    return tuple((float(a[0]), float(a[1]), float(nrm[0]), float(nrm[1])) for a, _d, nrm, _n in _edges(poly))


# How far inside (or below) a threshold a quick test in plain floats must be to stand for the exact test
# in numpy (which may round differently in the last bits): far more than any rounding, far less than any
# distance that matters.
_QUICK_MARGIN = 1e-9


def _surely_inside(x: float, y: float, lines: tuple[tuple[float, float, float, float], ...]) -> bool:
    """Whether (x, y) is inside every edge line by more than _QUICK_MARGIN (then `fence_distance` > 0)."""
    for a0, a1, n0, n1 in lines:
        if (x - a0) * n0 + (y - a1) * n1 >= -_QUICK_MARGIN:
            return False
    return True


def fence_distance(xy, polygon: np.ndarray) -> float:
    """Signed distance [m] from a point to the boundary of a convex polygon: > 0 inside, < 0 outside."""
    p = np.asarray(xy, dtype=float)[:2]
    poly = np.asarray(polygon, dtype=float)
    if _signed_area(poly) < 0:
        poly = poly[::-1]
    inside = True
    best = math.inf
    for a, d, nrm, length in _edges(poly):
        rel = p - a
        if float(rel @ nrm) > 0:
            inside = False
        s = min(max(float(rel @ d), 0.0), length)
        best = min(best, float(np.hypot(*(rel - s * d))))
    return best if inside else -best


def check_state(position, env: Envelope) -> str | None:
    """None if the vehicle's world position (x, y, z) is inside the envelope widened by env.margin, else
    the reason (altitude or geofence, with the numbers)."""
    p = np.asarray(position, dtype=float)
    if p.shape != (3,):
        return f"position {p.tolist()} is not 3 finite numbers"
    x, y, z = p.tolist()
    if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
        return f"position {p.tolist()} is not 3 finite numbers"
    m = env.margin
    if z < env.limits.z_min - m:
        return f"altitude {z:.2f} m below z_min {env.limits.z_min:g} m - margin {m:g} m"
    if z > env.limits.z_max + m:
        return f"altitude {z:.2f} m above z_max {env.limits.z_max:g} m + margin {m:g} m"
    if m >= 0 and _surely_inside(x, y, env._fence_lines):  # type: ignore[attr-defined]
        return None  # inside the geofence itself: fence_distance > 0 >= -margin
    d = fence_distance(p[:2], env.polygon)
    if d < -m:
        return f"({p[0]:.2f}, {p[1]:.2f}) is {-d:.2f} m outside the geofence (margin {m:g} m)"
    return None


def _brake_idle(v: np.ndarray, position: np.ndarray, env: Envelope) -> bool:
    """Whether `_brake` would surely change nothing: the vertical velocity within its room and, at every
    edge, the outward velocity below what the room there allows by more than _QUICK_MARGIN (the exact
    test is `out > allowed + 1e-12`)."""
    vx, vy, vz = v.tolist()
    x, y, z = position.tolist()
    lim = env.limits
    if vz > BRAKE_GAIN * max(lim.z_max - z, 0.0) or -vz > BRAKE_GAIN * max(z - lim.z_min, 0.0):
        return False
    for a0, a1, n0, n1 in env._lines:  # type: ignore[attr-defined]
        room = -((x - a0) * n0 + (y - a1) * n1)
        if vx * n0 + vy * n1 > BRAKE_GAIN * max(room, 0.0) - _QUICK_MARGIN:
            return False
    return True


def _brake(v: np.ndarray, position: np.ndarray, env: Envelope, notes: list[str]) -> np.ndarray:
    """Outward velocity limited to BRAKE_GAIN x the distance left to the boundary (0 at or beyond it)."""
    v = v.copy()
    z = float(position[2])
    up_room, down_room = env.limits.z_max - z, z - env.limits.z_min
    if v[2] > BRAKE_GAIN * max(up_room, 0.0):
        notes.append(f"climb {v[2]:.2f} m/s braked at z = {z:.2f} m (z_max {env.limits.z_max:g} m)")
        v[2] = BRAKE_GAIN * max(up_room, 0.0)
    elif -v[2] > BRAKE_GAIN * max(down_room, 0.0):
        notes.append(f"descent {-v[2]:.2f} m/s braked at z = {z:.2f} m (z_min {env.limits.z_min:g} m)")
        v[2] = -BRAKE_GAIN * max(down_room, 0.0)
    xy = position[:2]
    h = v[:2].copy()
    for _ in range(3):  # at a corner, removing one edge's outward part can leave some for the other
        changed = False
        for a, _d, nrm, _len in _edges(env.polygon):
            room = -float((xy - a) @ nrm)  # distance inside this edge's line (negative beyond it)
            out = float(h @ nrm)
            allowed = BRAKE_GAIN * max(room, 0.0)
            if out > allowed + 1e-12:
                h = h - (out - allowed) * nrm
                changed = True
        if not changed:
            break
    else:
        h = np.zeros(2)  # should not happen on a convex polygon; stop rather than push out
    if not np.allclose(h, v[:2], atol=1e-9):
        notes.append(f"horizontal ({v[0]:.2f}, {v[1]:.2f}) m/s braked to ({h[0]:.2f}, {h[1]:.2f}) at "
                     f"({xy[0]:.2f}, {xy[1]:.2f}) (geofence)")
        v[:2] = h
    return v


def separation_breach(position, others, env: Envelope) -> tuple[int, float] | None:
    """(index in others, distance [m]) of the nearest other vehicle closer than env.separation to the
    vehicle at `position` (world x, y, z [m]); others: shape=(k, 3) world positions [m]; None if there is
    none (or separation is off)."""
    if env.separation <= 0 or others is None:
        return None
    o = np.asarray(others, dtype=float).reshape(-1, 3)
    if not len(o):
        return None
    d = np.linalg.norm(o - np.asarray(position, dtype=float)[None, :3], axis=1)
    d[~np.isfinite(d)] = math.inf
    k = int(np.argmin(d))
    return (k, float(d[k])) if d[k] < env.separation else None


def _separate(v: np.ndarray, position: np.ndarray, others, env: Envelope, notes: list[str]
              ) -> tuple[np.ndarray, SeparationCut | None]:
    """The velocity closing on each other vehicle limited to SEPARATION_GAIN x (distance - separation), 0 at
    or within it; the cut of the nearest vehicle it acted for."""
    o = np.asarray(others, dtype=float).reshape(-1, 3)
    if env.separation <= 0 or not len(o):
        return v, None
    rel = o - position[None, :]
    d = np.linalg.norm(rel, axis=1)
    band = env.separation + float(np.linalg.norm(v)) / SEPARATION_GAIN
    near = np.flatnonzero(np.isfinite(d) & (d < band) & (d > 0))
    if not len(near):
        return v, None
    v = v.copy()
    cut: SeparationCut | None = None
    for _ in range(3):  # removing the closing part toward one can add some toward another
        changed = False
        for k in near[np.argsort(d[near])].tolist():
            unit = rel[k] / d[k]
            closing = float(v @ unit)
            allowed = SEPARATION_GAIN * max(float(d[k]) - env.separation, 0.0)
            if closing > allowed + 1e-12:
                if cut is None or d[k] < cut.distance:
                    cut = SeparationCut(k, float(d[k]), closing)
                v = v - (closing - allowed) * unit
                changed = True
        if not changed:
            break
    else:
        v = np.zeros(3)  # several vehicles all around: stop rather than close on one
    if cut is not None:
        notes.append(f"closing {cut.closing:.2f} m/s on a vehicle {cut.distance:.2f} m away braked (separation "
                     f"{env.separation:g} m)")
    return v, cut


def clamp_command(u, focal: float, env: Envelope, position=None, others=None) -> Clamped | None:
    """u = (vx, vy, vz, dlambda/dt) -> the command the vehicle may get; focal: the focal length last
    commanded (where the zoom target starts); position: the vehicle's world (x, y, z) for the brake, or
    None; others: the other vehicles' world positions, shape=(k, 3) [m], for the separation brake (None:
    none). None (refused) if u or focal are not finite."""
    uu = np.asarray(u, dtype=float)
    if uu.shape != (4,) or not all(map(math.isfinite, uu.tolist())) or not math.isfinite(focal):
        return None
    notes: list[str] = []
    cut: SeparationCut | None = None
    v = uu[:3].copy()
    h = float(np.hypot(v[0], v[1]))
    if h > env.limits.speed:
        if h > env.limits.speed * (1 + _TOL):
            notes.append(f"horizontal speed {h:.3g} m/s > speed {env.limits.speed:g} m/s")
        v[:2] *= env.limits.speed / h
    if abs(v[2]) > env.limits.climb:
        if abs(v[2]) > env.limits.climb * (1 + _TOL):
            notes.append(f"vertical speed {v[2]:.3g} m/s beyond climb {env.limits.climb:g} m/s")
        v[2] = math.copysign(env.limits.climb, v[2])
    rate = float(uu[3])
    if abs(rate) > env.limits.zoom_rate:
        if abs(rate) > env.limits.zoom_rate * (1 + _TOL):
            notes.append(f"zoom rate {rate:.3g} beyond zoom_rate {env.limits.zoom_rate:g}")
        rate = math.copysign(env.limits.zoom_rate, rate)
    before = len(notes)
    if position is not None:
        p = np.asarray(position, dtype=float)
        finite = p.shape == (3,) and all(map(math.isfinite, p.tolist()))
        if finite and not _brake_idle(v, p, env):
            v = _brake(v, p, env, notes)
        if finite and others is not None and env.separation > 0:
            v, cut = _separate(v, p, others, env, notes)  # (rows with a non-finite position are passed over)
            if cut is not None:  # (what the separation brake left never leaves the fence: it only slows)
                v = _brake(v, p, env, notes) if not _brake_idle(v, p, env) else v
    braked = tuple(notes[before:])
    target = focal + rate * env.dt
    lo, hi = env.limits.focal_min, env.limits.focal_max
    if target < lo or target > hi:  # the lens range is a hard limit
        if target < lo - _TOL * (hi - lo) or target > hi + _TOL * (hi - lo):
            notes.append(f"focal length {target:.3g} outside the lens range [{lo:g}, {hi:g}]")
        target = min(max(target, lo), hi)
        rate = (target - focal) / env.dt if env.dt > 0 else 0.0
    return Clamped(v, float(rate), float(target), tuple(notes), braked, cut)
