"""One agent's controller: from its own state and what it knows of its neighbours to u_i.

Two steps per control period, as a distributed team runs them:
1. `perceive`: from the neighbours' states, the coverage gradient dH/dp_i (eq. 13), agent i's edges in
   G and the regular triangles around i. The edges are the neighbour data the agent publishes.
2. `decide`: with the neighbours' published edges, the triangles of G around i, their barriers h_ijk,
   and the filter QP (eq. 21) with the limits, giving u_i = (vx, vy, vz, dlambda/dt).

Nominal input: u_nom = K dH/dp_i with K = diag(gain, gain, gain, zoom_gain) (the paper leaves the gain
implicit). Class-K function of the hole barriers: for h >= 0, alpha(h) = min(alpha_gain h^3, h / dt),
the paper's h^3 capped so that one step of length dt cannot spend more than the whole margin h; for
h < 0 (neighbours moved in the same step, Assumption 1), alpha(h) = limits_gain h, a linear pull back
that h^3 (vanishingly weak near 0) would not give.
Altitude, focal length, geofence and separation are linear barriers with gain min(limits_gain, 1/dt),
which keeps them forward invariant in discrete time.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property
from typing import NamedTuple

import numpy as np

from gcs.core.barrier import hole_barriers
from gcs.core.coverage import FieldCache, LocalCoverage, local_coverage
from gcs.core.grid import Grid
from gcs.core.neighbours import fov_overlap, power_edges, regular_triangles
from gcs.core.qp import FilterQP
from gcs.core.sensing import SensingModel, fov_radius

MAX_HOLE_ROWS = 24
MAX_SEPARATION_ROWS = 8
_OCTAGON = np.array([[math.cos(a), math.sin(a)] for a in np.arange(4) * math.pi / 4])


@dataclass(frozen=True)
class Gains:
    """Gradient-to-input gains of the nominal law u_nom = K dH/dp_i, K = diag(gain, gain, gain, zoom_gain)
    (the mission file's [controller])."""

    gain: float = 1e-3
    zoom_gain: float = 1e-3


@dataclass(frozen=True)
class BarrierSettings:
    """The hole barriers and the filter QP (the mission file's [cbf]): enabled; M: margin [m]; w_lambda:
    QP weight of dlambda/dt; alpha_gain: gain of alpha(h); limits_gain: gain of the limit barriers."""

    enabled: bool
    M: float
    w_lambda: float
    alpha_gain: float = 1.0
    limits_gain: float = 1.0


@dataclass(frozen=True)
class Limits:
    """What the QP keeps every input and state within (the mission file's [limits]): speed, climb [m/s],
    zoom_rate [lens unit/s], z_min, z_max [m], focal_min, focal_max [lens unit], min_separation [m] (0 =
    off), geofence (FOV centres stay in Q)."""

    speed: float
    climb: float
    zoom_rate: float
    z_min: float
    z_max: float
    focal_min: float
    focal_max: float
    min_separation: float = 0.0
    geofence: bool = True


@dataclass(frozen=True)
class ControllerConfig:
    """Everything an agent's controller needs. fence: (V, 2) ccw polygon the FOV centres stay in, or
    None; dt: control period [s]."""

    model: SensingModel
    dt: float
    gains: Gains
    cbf: BarrierSettings
    limits: Limits
    fence: np.ndarray | None

    @property
    def rows(self) -> int:
        fence = 0 if self.fence is None else len(self.fence)
        sep = MAX_SEPARATION_ROWS if self.limits.min_separation > 0 else 0
        return MAX_HOLE_ROWS + len(_OCTAGON) + 2 + fence + sep

    @cached_property
    def static_rows(self) -> np.ndarray:
        """The limit rows that do not change: speed octagon (4), vz, dlambda/dt, geofence edges."""
        rows = [np.hstack([_OCTAGON, np.zeros((4, 2))]), np.eye(4)[2:4]]
        if self.fence is not None:
            e = np.roll(self.fence, -1, axis=0) - self.fence
            n_in = np.stack([-e[:, 1], e[:, 0]], axis=1) / np.hypot(e[:, 0], e[:, 1])[:, None]
            rows.append(np.hstack([n_in, np.zeros((len(e), 2))]))
        return np.vstack(rows)

    def make_qp(self) -> FilterQP:
        """A filter QP sized for this configuration (one per agent, reused every step)."""
        return FilterQP(self.rows, self.cbf.w_lambda)

    def alpha(self, h: float) -> float:
        """Extended class-K function of the hole barriers."""
        if h >= 0:
            return min(self.cbf.alpha_gain * h**3, h / self.dt)
        return min(self.cbf.alpha_gain * h**3, min(self.cbf.limits_gain, 1.0 / self.dt) * h)


class Perception(NamedTuple):
    """grad: (4,) dH/dp_i; edges: ids j with (i, j) in G (agent i's neighbour data);
    triangles: id pairs (j, k), j < k, with (i, j, k) a triangle of the regular triangulation."""

    grad: np.ndarray
    edges: frozenset[int]
    triangles: tuple[tuple[int, int], ...]


class Decision(NamedTuple):
    """u_nom, u: (4,) nominal and filtered input; barriers: (j, k, h_ijk) per triangle of G around i;
    status: "solved" or "fallback: ..."; h_min: least h_ijk (None without triangles)."""

    u_nom: np.ndarray
    u: np.ndarray
    barriers: tuple[tuple[int, int, float], ...]
    status: str
    h_min: float | None


def reaching(p_i: np.ndarray, nbr_states: np.ndarray, r: float) -> np.ndarray:
    """(m,) bool: the neighbour's field of view overlaps agent i's (only those can change its controller)."""
    reach = fov_radius(nbr_states[:, 2], nbr_states[:, 3], r) + fov_radius(p_i[2], p_i[3], r)
    return np.linalg.norm(nbr_states[:, :2] - p_i[:2], axis=1) < reach


def perceive(own_id: int, p_i: np.ndarray, nbr_ids: np.ndarray, nbr_states: np.ndarray, grid: Grid,
             cfg: ControllerConfig, cache: FieldCache | None = None,
             coverage: LocalCoverage | None = None) -> Perception:
    """Agent i's gradient, G-edges and regular triangles from the states of the agents it hears of.

    nbr_ids: (m,) ids; nbr_states: (m, 4). Agents whose field of view does not overlap i's are ignored.
    cache: fields already computed this step (see FieldCache); results do not depend on it.
    coverage: `local_coverage` of i over the neighbours that reach it (in order), if already computed.
    """
    p_i = np.asarray(p_i, float)
    nbr_ids = np.asarray(nbr_ids, dtype=int).reshape(-1)
    nbr_states = np.asarray(nbr_states, float).reshape(-1, 4)
    r = cfg.model.r
    reach = reaching(p_i, nbr_states, r)
    ids, states = nbr_ids[reach], nbr_states[reach]
    lc = coverage if coverage is not None else local_coverage(p_i, states, grid, cfg.model, cache)
    centres = np.vstack([p_i[:2], states[:, :2]])
    radii = np.concatenate([[fov_radius(p_i[2], p_i[3], r)], fov_radius(states[:, 2], states[:, 3], r)])
    all_ids = np.concatenate([[own_id], ids])
    pe = power_edges(centres, radii, all_ids)
    overlap = fov_overlap(centres, radii)
    conic = set(lc.conic_neighbours)
    edges = frozenset(int(ids[b - 1]) for a, b in pe if a == 0 and overlap[0, b] and (b - 1) in conic)
    tris = tuple(sorted(tuple(sorted((int(all_ids[b]), int(all_ids[c])))) for a, b, c
                        in regular_triangles(centres, radii, all_ids, pe) if a == 0))
    return Perception(lc.grad, edges, tris)  # type: ignore[arg-type]


def _clip(x: float, bound: float) -> float:
    return min(max(x, -bound), bound)


def _limit_rows(p_i: np.ndarray, nbr_states: np.ndarray, cfg: ControllerConfig
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rows A (k, 4) and bounds lo, hi (k,) of the speed, climb, zoom, altitude, focal-length, geofence
    and separation limits. Row 4 is vz, row 5 dlambda/dt."""
    gamma = min(cfg.cbf.limits_gain, 1.0 / cfg.dt)
    A = [cfg.static_rows]
    a = cfg.limits.speed * math.cos(math.pi / 8)  # octagon inscribed in the speed circle
    z, lam = float(p_i[2]), float(p_i[3])
    low_z = _clip(-gamma * (z - cfg.limits.z_min), cfg.limits.climb)
    high_z = _clip(gamma * (cfg.limits.z_max - z), cfg.limits.climb)
    low_l = _clip(-gamma * (lam - cfg.limits.focal_min), cfg.limits.zoom_rate)
    high_l = _clip(gamma * (cfg.limits.focal_max - lam), cfg.limits.zoom_rate)
    lo = [np.array([-a, -a, -a, -a, min(low_z, high_z), min(low_l, high_l)])]
    hi = [np.array([a, a, a, a, high_z, high_l])]
    if cfg.fence is not None:
        n_in = cfg.static_rows[6:, :2]
        lo.append(-gamma * np.einsum("ij,ij->i", n_in, p_i[:2] - cfg.fence))
        hi.append(np.full(len(cfg.fence), math.inf))
    if cfg.limits.min_separation > 0 and len(nbr_states):
        diff = p_i[:3] - nbr_states[:, :3]
        dist2 = np.sum(diff * diff, axis=1)
        near = np.argsort(dist2)[:MAX_SEPARATION_ROWS]
        A.append(np.hstack([2.0 * diff[near], np.zeros((len(near), 1))]))
        lo.append(-gamma * (dist2[near] - cfg.limits.min_separation**2))
        hi.append(np.full(len(near), math.inf))
    return np.vstack(A), np.concatenate(lo), np.concatenate(hi)


def decide(own_id: int, p_i: np.ndarray, perception: Perception, nbr_ids: np.ndarray,
           nbr_states: np.ndarray, nbr_edges: Mapping[int, frozenset[int]], cfg: ControllerConfig,
           qp: FilterQP) -> Decision:
    """Agent i's filtered input from its perception, its neighbours' states and their published edges.

    A triangle (i, j, k) carries a barrier when all three of its edges are in G: (i, j) and (i, k) from
    i's own edges, (j, k) from j's and k's published edges.
    """
    p_i = np.asarray(p_i, float)
    nbr_ids = np.asarray(nbr_ids, dtype=int).reshape(-1)
    nbr_states = np.asarray(nbr_states, float).reshape(-1, 4)
    where = {j: k for k, j in enumerate(nbr_ids.tolist())}
    by_id = {j: nbr_states[where[j]] for jk in perception.triangles for j in jk if j in where}
    g = perception.grad
    u_nom = np.array([cfg.gains.gain * g[0], cfg.gains.gain * g[1], cfg.gains.gain * g[2], cfg.gains.zoom_gain * g[3]])
    barriers: list[tuple[int, int, float]] = []
    rows: list[np.ndarray] = []
    lo: list[float] = []
    hi: list[float] = []
    e = perception.edges
    tris = [(j, k) for j, k in perception.triangles
            if j in e and k in e and k in nbr_edges.get(j, ()) and j in nbr_edges.get(k, ())
            and j in by_id and k in by_id]
    if tris:
        pj = np.array([by_id[j] for j, _ in tris])
        pk = np.array([by_id[k] for _, k in tris])
        hs, grads, _, ok = hole_barriers(p_i, pj, pk, cfg.model.r, cfg.cbf.M)
        for (j, k), h, gh, good in zip(tris, hs, grads, ok, strict=True):
            if not good:
                continue  # collinear centres: no radical centre, no triangle (Assumption 2)
            barriers.append((j, k, float(h)))
            if cfg.cbf.enabled and len(barriers) <= MAX_HOLE_ROWS:
                rows.append(gh)
                lo.append(-cfg.alpha(float(h)))
                hi.append(math.inf)
    lim_A, lim_lo, lim_hi = _limit_rows(p_i, nbr_states, cfg)
    A = np.vstack([lim_A, *rows]) if rows else lim_A
    lo_a, hi_a = np.concatenate([lim_lo, lo]), np.concatenate([lim_hi, hi])
    # Hold: no horizontal motion, altitude and zoom as close to still as their limit rows allow.
    safe = np.array([0.0, 0.0, min(max(0.0, lo_a[4]), hi_a[4]), min(max(0.0, lo_a[5]), hi_a[5])])
    result = qp.solve(u_nom, A, lo_a, hi_a, safe)
    h_min = min((h for _, _, h in barriers), default=None)
    return Decision(u_nom, result.u, tuple(barriers), result.status, h_min)
