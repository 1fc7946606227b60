"""One agent's controller: from its own state and what it knows of its neighbours to u_i.

Two steps per control period, as a distributed team runs them:
1. `perceive`: from the neighbours' states, the coverage gradient dH/dp_i (eq. 13), agent i's edges in
   G (the neighbour data it publishes), the regular triangles around i and the "pockets": the power-
   diagram neighbours whose field of view does not meet i's yet, but whose meeting would close a loop.
2. `decide`: the hole guards around i (every filled regular triangle, every pocket about to be sealed),
   their barriers, and the filter QP (eq. 21) with the limits, giving u_i = (vx, vy, vz, dlambda/dt).

Nominal input, in the QP's metric: u_nom = W^-1 K dH/dp_i with W = diag(1, 1, 1, w_lambda) (the paper's
weight, converted to the lens unit) and K = diag(gain, gain, gain, zoom_gain); the QP minimises
(u - u_nom)^T W K^-1 (u - u_nom). Then W K^-1 u_nom = dH/dp_i: the filter is a projection in the metric
the nominal law is the gradient of, so the filtered input climbs H whenever u = 0 is allowed (see "The
hole guarantee" in docs/design.md).

The hole guards, each a soft row of the QP (a slack with an exact L1 penalty; the limits are hard):
- a filled regular triangle T = {i, j, k} (its radical centre inside the three fields of view) carries
  the barrier B_T = h_ijk + 2 M (Delta_i - smax(Delta_i, Delta_j, Delta_k)) <= min(h_ijk, h_jki, h_kij),
  the same function for its three members. Each member holds a share b_i of the discrete-time decrease
  budget: grad_i B_T . u_i >= b_i with sum b = -alpha(B_T - level_T), so that the three together keep
  B_T(k+1) >= B_T(k) - dt alpha(B_T(k) - level_T) to first order although all three move in the same
  step (Assumption 1 is not needed). Without the neighbours' gradients the shares are thirds; with them
  (`nbr_grads`) they are the triangle's joint filter's (`_allocation`): a member may decrease B_T faster
  while the others make up for it, by at most TRADE_CAP (B_T - level_T) per step, the third staying the
  guarantee and the rest a request priced at the joint filter's multiplier (met as far as it is
  worth). level_T is 0, or below 0 for a triangle that entered the filled set inside the margin (it
  ratchets up to 0). With a declared bound eps on the position estimates' error ([cbf] state_error), the
  budget is alpha(B_T - m_T - level_T), m_T >= |B_T(estimate) - B_T(truth)| (`robust_margin`), so that
  the truth's B_T stays above the level while the estimate's stays above m_T (docs/design.md, "Bounded
  state error").
- a pocket: a power-diagram edge {i, k} crossing the segment of centres, with the two fields of view
  apart by less than a few steps' worth of closing: g = |c_i - c_k| - Delta_i - Delta_k >= POCKET_GAP,
  each of the two taking half: grad_i g . u_i >= -alpha_g(g - POCKET_GAP) / 2.
Over the step, each guard is then evaluated exactly where the answer takes this agent (the partners
where they are): a row that overestimated the change is replaced by its secant and the QP solved once
more, and if a guard would still fall by more than its share the input is backed off towards holding.
Per-agent memory (`GuardMemory`, optional) keeps what was guarded at the last step, so that a guard
persists while its barrier dips below 0 (the triangles a flip of the triangulation creates are filled
as the old ones were, and are guarded from the step they appear).

Class-K functions (discrete time): alpha(h) = min(alpha_gain h^3, h / (2 dt)) for h >= 0, the paper's
h^3 capped so that one step spends at most half the margin; alpha(h) = h / dt for h < 0, a pull back to 0
in one step. alpha_g(g) = g / (2 dt) for g >= 0, g / dt below.
Altitude, focal length and geofence are hard linear barriers with gain min(limits_gain, 1/dt), forward
invariant in discrete time; outside the geofence their demand is capped to what the speed limit allows
(towards the nearest point of Q). Separation rows are soft, with a higher penalty than the holes.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from functools import cached_property, lru_cache
from typing import NamedTuple

import numpy as np
from numba import njit

from gcs.core.barrier import robust_margin, shared_barriers
from gcs.core.coverage import FieldCache, LocalCoverage, local_coverage
from gcs.core.grid import Grid
from gcs.core.neighbours import _TOL, _power_spans, _power_vertices, tie_break
from gcs.core.qp import _F_DONE, FilterQP, _front, _matvec
from gcs.core.sensing import SensingModel, fov_radius

# Metres per lens unit: mission files give focal lengths (and r) in millimetres. The paper's w_lambda is
# per (m/s)^2 of focal-length rate; in the lens unit it is w_lambda * LENS_UNIT^2 per (mm/s)^2.
LENS_UNIT = 1e-3
MAX_SOFT_ROWS = 32  # hole guards (triangles, pockets) and separation rows per agent
MAX_SEPARATION_ROWS = 8
# Penalty tiers of the soft rows (see gcs.core.qp): separation gives way last, then the hole guards.
TIER_HOLE = 1.0
TIER_SEPARATION = 10.0
TIER_TRADE = 0.1  # what a member is asked for beyond its third of a triangle's budget (a priced request)
# A triangle's members may trade decrease budget (one decreasing B faster, the others making up for it)
# by at most TRADE_CAP (B - level) per step, so that B stays above its level even if the trade fails.
TRADE_CAP = 0.25
ENTRY_BAND = 0.05  # [m^2] how far below its entry value a triangle that entered inside the margin may go
STATELESS_BAND = 0.1  # [m^2] without memory: a filled triangle is guarded when B_T >= -STATELESS_BAND
POCKET_STEPS = 3.0  # a pocket is guarded once its gap is within this many steps of closing at full rates
POCKET_BASE = 0.05  # [m] ... plus this
POCKET_GAP = 0.02  # [m] how far apart a guarded pocket's two fields of view stay
# The compiled kernels' parameters, one float64 array (`ControllerConfig.kernel_params`), by index
# (P_METRIC: 4 entries).
P_R, P_M, P_GAIN, P_METRIC, P_GAMMA, P_CLIMB, P_ZOOM, P_ZMIN, P_ZMAX, P_FMIN, P_FMAX, P_AIN, P_DT = (
    0, 1, 2, 3, 7, 8, 9, 10, 11, 12, 13, 14, 15)
P_ALPHA, P_SPEED, P_EPS = 16, 17, 18
N_PARAMS = 19
_OCTAGON = np.array([[math.cos(a), math.sin(a)] for a in np.arange(4) * math.pi / 4])


@dataclass(frozen=True)
class Gains:
    """Gradient-to-input gains K = diag(gain, gain, gain, zoom_gain) (the mission file's [controller]):
    u_nom = W^-1 K dH/dp_i, W = diag(1, 1, 1, w_lambda in the lens unit)."""

    gain: float = 1e-3
    zoom_gain: float = 1e-3


@dataclass(frozen=True)
class BarrierSettings:
    """The hole barriers and the filter QP (the mission file's [cbf]): enabled; M: margin [m]; w_lambda:
    the weight of dlambda/dt in W, in the paper's unit (focal length in metres: per (m/s)^2; the QP uses
    `w_lens` = w_lambda * LENS_UNIT^2 per (lens unit/s)^2); alpha_gain: gain of alpha(h) = h^3;
    limits_gain: gain of the limit barriers; state_error: the bound eps [m] of every agent's position
    error on each axis (0: states exact), from which each triangle's robust margin comes
    (`gcs.core.barrier.robust_margin`)."""

    enabled: bool
    M: float
    w_lambda: float
    alpha_gain: float = 1.0
    limits_gain: float = 1.0
    state_error: float = 0.0

    @property
    def w_lens(self) -> float:
        """w_lambda per (lens unit/s)^2 (1e5 per (m/s)^2 is 0.1 per (mm/s)^2)."""
        return self.w_lambda * LENS_UNIT**2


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
class GuardMemory:
    """One agent's hole guards at its last step (its own memory: a distributed agent knows only its own).

    triangles: the guarded triangles, {own id, j, k} -> level (<= 0: the least B_T allowed); pairs: the
    guarded pockets {own id, k}. A guard stays while its triangle (edge) is in the regular triangulation,
    whatever its barrier's value; new ones are added as they qualify."""

    triangles: Mapping[frozenset[int], float] = field(default_factory=dict)
    pairs: frozenset[frozenset[int]] = frozenset()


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
        """Hard rows of the QP: speed octagon (4), vz, dlambda/dt, geofence edges."""
        fence = 0 if self.fence is None else len(self.fence)
        return len(_OCTAGON) + 2 + fence

    @property
    def soft_rows(self) -> int:
        return MAX_SOFT_ROWS

    @cached_property
    def metric(self) -> np.ndarray:
        """(4,) the QP's metric W K^-1, scaled so that its position entries are 1."""
        g = self.gains
        return np.array([1.0, 1.0, 1.0, self.cbf.w_lens * g.gain / g.zoom_gain])

    def nominal(self, grad: np.ndarray) -> np.ndarray:
        """u_nom = W^-1 K dH/dp_i: (gain g_xyz, zoom_gain / w_lens g_lambda)."""
        g = np.asarray(grad, float)
        u: np.ndarray = self.gains.gain * g / self.metric
        return u

    @cached_property
    def static_rows(self) -> np.ndarray:
        """The limit rows that do not change: speed octagon (4), vz, dlambda/dt, geofence edges."""
        rows = [np.hstack([_OCTAGON, np.zeros((4, 2))]), np.eye(4)[2:4]]
        if self.fence is not None:
            e = np.roll(self.fence, -1, axis=0) - self.fence
            n_in = np.stack([-e[:, 1], e[:, 0]], axis=1) / np.hypot(e[:, 0], e[:, 1])[:, None]
            rows.append(np.hstack([n_in, np.zeros((len(e), 2))]))
        return np.vstack(rows)

    @cached_property
    def fence_normals(self) -> np.ndarray:
        """(V, 2) the geofence edges' inward unit normals (the static rows' first two columns), (0, 2)
        without a geofence."""
        out: np.ndarray = np.ascontiguousarray(self.static_rows[6:, :2])
        return out

    @cached_property
    def fence_points(self) -> np.ndarray:
        """(V, 2) the geofence's vertices as the compiled kernels take them, (0, 2) without a geofence."""
        out: np.ndarray = np.ascontiguousarray(self.fence if self.fence is not None else np.zeros((0, 2)),
                                               dtype=float)
        return out

    @cached_property
    def kernel_params(self) -> np.ndarray:
        """(N_PARAMS,) what the compiled kernels need, indexed by the P_* constants."""
        par = np.zeros(N_PARAMS)
        lim = self.limits
        par[P_R], par[P_M], par[P_GAIN] = self.model.r, self.cbf.M, self.gains.gain
        par[P_METRIC:P_METRIC + 4] = self.metric
        par[P_GAMMA] = min(self.cbf.limits_gain, 1.0 / self.dt)
        par[P_CLIMB], par[P_ZOOM] = lim.climb, lim.zoom_rate
        par[P_ZMIN], par[P_ZMAX], par[P_FMIN], par[P_FMAX] = lim.z_min, lim.z_max, lim.focal_min, lim.focal_max
        par[P_AIN] = lim.speed * math.cos(math.pi / 8)
        par[P_DT], par[P_ALPHA] = self.dt, self.cbf.alpha_gain
        par[P_SPEED] = lim.speed
        par[P_EPS] = self.cbf.state_error
        par.flags.writeable = False
        return par

    def make_qp(self) -> FilterQP:
        """A filter QP sized for this configuration (one per agent, reused every step)."""
        return FilterQP(self.rows, self.metric, soft_rows=self.soft_rows)

    def alpha(self, h: float) -> float:
        """Extended class-K function of the hole barriers (`class_k`, see the module docstring)."""
        return float(class_k(float(h), self.cbf.alpha_gain, self.dt))


class Perception(NamedTuple):
    """grad: (4,) dH/dp_i; edges: ids j with (i, j) in G (agent i's neighbour data);
    triangles: id pairs (j, k), j < k, with (i, j, k) a triangle of the regular triangulation;
    pockets: ids k whose power-diagram edge with i crosses the segment of centres (the candidates for a
    pocket guard: `decide` guards those whose fields of view are apart by less than the pocket band)."""

    grad: np.ndarray
    edges: frozenset[int]
    triangles: tuple[tuple[int, int], ...]
    pockets: tuple[int, ...] = ()


class Decision(NamedTuple):
    """u_nom, u: (4,) nominal and filtered input; barriers: (j, k, h_ijk) per guarded triangle around i;
    status: "solved" or "fallback: ..."; h_min: least h_ijk of the guarded triangles (None without);
    slack: the largest relaxation of a guard [m^2/s for triangles, m/s for pockets] (0 when all hold);
    memory: the guards to pass to the next step; pockets: (k, gap [m]) per guarded pocket;
    entering: (j, k, h_ijk, level) per guarded triangle still below the margin (level < 0: it became
    filled inside the margin and is held above its level; not counted in h_min);
    hold_ok: u = 0 satisfies every row of the QP that gave u (then grad . u >= 0: the filtered input
    climbs H to first order, see "The hole guarantee" in docs/design.md)."""

    u_nom: np.ndarray
    u: np.ndarray
    barriers: tuple[tuple[int, int, float], ...]
    status: str
    h_min: float | None
    slack: float = 0.0
    memory: GuardMemory | None = None
    pockets: tuple[tuple[int, float], ...] = ()
    entering: tuple[tuple[int, int, float, float], ...] = ()
    hold_ok: bool = True


class GuardInputs(NamedTuple):
    """One step's hole-guard inputs to the compiled decision, as arrays (`decide` builds them): per
    triangle t, tri_idx (T, 2) its two partners' indices into the neighbours' states, mem_kind (T,) 0 no
    memory / 1 remembered at level mem_old (T,) / 2 not remembered, grads3 (T, 3, 4) the members' gradients
    (this agent first), used where shared (T,); per pocket candidate q, pk_idx (P,) its index and pk_mem
    (P,) whether it was guarded at the last step; sep_A (S, 4), sep_lo (S,): the separation rows."""

    tri_idx: np.ndarray
    mem_kind: np.ndarray
    mem_old: np.ndarray
    grads3: np.ndarray
    shared: np.ndarray
    pk_idx: np.ndarray
    pk_mem: np.ndarray
    sep_A: np.ndarray
    sep_lo: np.ndarray


class FilterSetup(NamedTuple):
    """What the compiled decision needs of the configuration and the agent's filter, fixed for a flight:
    the geofence (V, 2) and its inward normals (V, 2) ((0, 2) without one), the static hard rows, the
    kernel parameters (`ControllerConfig.kernel_params`), whether the hole barrier is on, the soft-row
    capacity, and the filter's sqrt(W) (4,), hard-row capacity and OSQP's infinity (`FilterQP`)."""

    fence: np.ndarray
    n_in: np.ndarray
    static_rows: np.ndarray
    par: np.ndarray
    enabled: bool
    max_soft: int
    sqrtw: np.ndarray
    max_hard: int
    infty: float


def reaching(p_i: np.ndarray, nbr_states: np.ndarray, r: float) -> np.ndarray:
    """(m,) bool: the neighbour's field of view overlaps agent i's (only those can change its coverage)."""
    reach = fov_radius(nbr_states[:, 2], nbr_states[:, 3], r) + fov_radius(p_i[2], p_i[3], r)
    out: np.ndarray = np.linalg.norm(nbr_states[:, :2] - p_i[:2], axis=1) < reach
    return out


def gaps(p_i: np.ndarray, nbr_states: np.ndarray, r: float) -> np.ndarray:
    """(m,) |c_i - c_k| - Delta_i - Delta_k [m]: negative when the fields of view overlap."""
    s = np.asarray(nbr_states, float).reshape(-1, 4)
    gap: np.ndarray = (np.linalg.norm(s[:, :2] - p_i[:2], axis=1) - fov_radius(s[:, 2], s[:, 3], r)
                       - fov_radius(p_i[2], p_i[3], r))
    return gap


@njit(cache=True)
def _perceive_nb(p_i: np.ndarray, nbr: np.ndarray, tie_own: float, tie: np.ndarray, par: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """`perceive`'s geometry (as `reaching`, `gaps`, `_pocket_gaps_nb`, and gcs.core.neighbours'
    `power_edges`, `fov_overlap`, `regular_triangles` and `critical_power_edges`): from agent i's state and
    its neighbours' (m, 4) with their tie-break weights, (reach (m,), near (m,): the neighbours the
    triangulation uses, local index b = 1 + position among near; edge0 (q,): the b with a power edge
    (0, b), ascending; overlap0 (q,) whether those fields of view overlap i's; crit0 (q,) whether that
    edge crosses the segment of centres; tris (t, 2): (b, c), b < c, of the regular triangles (0, b, c))."""
    r = par[P_R]
    m = nbr.shape[0]
    di = r * p_i[2] / p_i[3]
    gap, band = _pocket_gaps_nb(p_i, nbr, par)
    reach = np.zeros(m, dtype=np.bool_)
    near = np.zeros(m, dtype=np.bool_)
    cnt = 1
    for k in range(m):
        dx, dy = nbr[k, 0] - p_i[0], nbr[k, 1] - p_i[1]
        reach[k] = math.sqrt(dx * dx + dy * dy) < r * nbr[k, 2] / nbr[k, 3] + di
        near[k] = reach[k] or gap[k] < 2.0 * band[k]
        if near[k]:
            cnt += 1
    c = np.empty((cnt, 2))
    rad = np.empty(cnt)
    w = np.empty(cnt)
    c[0, 0], c[0, 1], rad[0] = p_i[0], p_i[1], di
    w[0] = di * di + tie_own
    q = 1
    for k in range(m):
        if near[k]:
            c[q, 0], c[q, 1] = nbr[k, 0], nbr[k, 1]
            rad[q] = r * nbr[k, 2] / nbr[k, 3]
            w[q] = rad[q] * rad[q] + tie[k]
            q += 1
    npairs = cnt * (cnt - 1) // 2
    pairs = np.empty((npairs, 2), dtype=np.int64)
    e = 0
    for a in range(cnt):
        for b in range(a + 1, cnt):
            pairs[e, 0], pairs[e, 1] = a, b
            e += 1
    spans = _power_spans(c, w, pairs, _TOL)
    adj = np.zeros((cnt, cnt), dtype=np.bool_)
    for e in range(npairs):
        if spans[e, 0] > 0:
            adj[pairs[e, 0], pairs[e, 1]] = True
            adj[pairs[e, 1], pairs[e, 0]] = True
    nq = 0
    for b in range(1, cnt):
        if adj[0, b]:
            nq += 1
    edge0 = np.empty(nq, dtype=np.int64)
    overlap0 = np.zeros(nq, dtype=np.bool_)
    crit0 = np.zeros(nq, dtype=np.bool_)
    q = 0
    for b in range(1, cnt):
        if adj[0, b]:
            edge0[q] = b
            dx, dy = c[0, 0] - c[b, 0], c[0, 1] - c[b, 1]
            overlap0[q] = math.sqrt(dx * dx + dy * dy) < rad[0] + rad[b]
            sp = spans[b - 1]  # the pair (0, b) is row b - 1
            crit0[q] = sp[1] < sp[3] and sp[3] < sp[2]
            q += 1
    ntri = 0
    for x in range(nq):
        for y in range(x + 1, nq):
            if adj[edge0[x], edge0[y]]:
                ntri += 1
    cand = np.empty((ntri, 3), dtype=np.int64)
    t = 0
    for x in range(nq):
        for y in range(x + 1, nq):
            if adj[edge0[x], edge0[y]]:
                cand[t, 0], cand[t, 1], cand[t, 2] = 0, edge0[x], edge0[y]
                t += 1
    ok = _power_vertices(c, w, cand)
    nt = 0
    for t in range(ntri):
        if ok[t]:
            nt += 1
    tris = np.empty((nt, 2), dtype=np.int64)
    q = 0
    for t in range(ntri):
        if ok[t]:
            tris[q, 0], tris[q, 1] = cand[t, 1], cand[t, 2]
            q += 1
    return reach, near, edge0, overlap0, crit0, tris


@lru_cache(maxsize=1024)
def _ties_of(key: bytes) -> np.ndarray:
    out: np.ndarray = tie_break(np.frombuffer(key, dtype=np.int64))
    out.flags.writeable = False
    return out


def _ties(own_id: int, nbr_ids: np.ndarray) -> np.ndarray:
    """`tie_break` of (own_id, *nbr_ids): an agent hears the same ids step after step (elementwise, so
    the same values as computed afresh)."""
    return _ties_of(np.concatenate([[own_id], nbr_ids]).astype(np.int64).tobytes())


def perceive(own_id: int, p_i: np.ndarray, nbr_ids: np.ndarray, nbr_states: np.ndarray, grid: Grid,
             cfg: ControllerConfig, cache: FieldCache | None = None,
             coverage: LocalCoverage | None = None) -> Perception:
    """Agent i's gradient, G-edges, regular triangles and pocket candidates from the agents it hears of.

    nbr_ids: (m,) ids; nbr_states: (m, 4). The coverage uses the agents whose field of view overlaps i's;
    the triangulation also those within the pocket band of it (their power cells can border i's).
    cache: fields already computed this step (see FieldCache); results do not depend on it.
    coverage: `local_coverage` of i over the neighbours that reach it (in order), if already computed.
    """
    p_i = np.ascontiguousarray(p_i, dtype=float)
    nbr_ids = np.asarray(nbr_ids, dtype=int).reshape(-1)
    nbr_states = np.ascontiguousarray(nbr_states, dtype=float).reshape(-1, 4)
    ties = _ties(own_id, nbr_ids)
    reach, near, edge0, overlap0, crit0, tri_bc = _perceive_nb(p_i, nbr_states, float(ties[0]), ties[1:],
                                                               cfg.kernel_params)
    lc = coverage if coverage is not None else local_coverage(p_i, nbr_states[reach], grid, cfg.model, cache)
    all_ids = np.concatenate([[own_id], nbr_ids[near]]).tolist()
    conic = {int(k) for k in nbr_ids[reach][list(lc.conic_neighbours)]}
    nb = [all_ids[b] for b in edge0.tolist()]
    edges = frozenset(j for j, ov in zip(nb, overlap0.tolist(), strict=True) if ov and j in conic)
    tris = tuple(sorted(tuple(sorted((all_ids[b], all_ids[c]))) for b, c in tri_bc.tolist()))
    pockets = tuple(sorted(j for j, cr in zip(nb, crit0.tolist(), strict=True) if cr))
    return Perception(lc.grad, edges, tris, pockets)


@njit(cache=True)
def _rate_limits(z: float, lam: float, par: np.ndarray) -> tuple[float, float, float, float]:
    """The bounds (lo_z, hi_z, lo_l, hi_l) of vz [m/s] and dlambda/dt [lens unit/s] in a state of altitude z
    and focal length lam: the climb and zoom rates, and the altitude and focal ranges as linear barriers
    of gain gamma (outside a range, its bound is the rate towards it, at most the rate limit)."""
    gamma, climb, zoom = par[P_GAMMA], par[P_CLIMB], par[P_ZOOM]
    low_z = min(max(-gamma * (z - par[P_ZMIN]), -climb), climb)
    high_z = min(max(gamma * (par[P_ZMAX] - z), -climb), climb)
    low_l = min(max(-gamma * (lam - par[P_FMIN]), -zoom), zoom)
    high_l = min(max(gamma * (par[P_FMAX] - lam), -zoom), zoom)
    return min(low_z, high_z), high_z, min(low_l, high_l), high_l


@njit(cache=True)
def _nominal(grad: np.ndarray, par: np.ndarray) -> np.ndarray:
    """u_nom = W^-1 K dH/dp_i (4,) (`ControllerConfig.nominal`)."""
    u = np.empty(4)
    for c in range(4):
        u[c] = par[P_GAIN] * grad[c] / par[P_METRIC + c]
    return u


@njit(cache=True)
def _nearest_in_polygon(px: float, py: float, ccw: np.ndarray) -> tuple[float, float]:
    """The point of the convex ccw polygon (V, 2) nearest (px, py) (the point itself when inside)."""
    V = ccw.shape[0]
    inside = True
    for v in range(V):
        w = (v + 1) % V
        ex, ey = ccw[w, 0] - ccw[v, 0], ccw[w, 1] - ccw[v, 1]
        if ex * (py - ccw[v, 1]) - ey * (px - ccw[v, 0]) < 0:
            inside = False
    if inside:
        return px, py
    best, bx, by = math.inf, px, py
    for v in range(V):
        w = (v + 1) % V
        ex, ey = ccw[w, 0] - ccw[v, 0], ccw[w, 1] - ccw[v, 1]
        t = min(max(((px - ccw[v, 0]) * ex + (py - ccw[v, 1]) * ey) / (ex * ex + ey * ey), 0.0), 1.0)
        fx, fy = ccw[v, 0] + t * ex, ccw[v, 1] + t * ey
        dist = math.hypot(fx - px, fy - py)
        if dist < best:
            best, bx, by = dist, fx, fy
    return bx, by


@njit(cache=True)
def _limit_bounds(p_i: np.ndarray, fence: np.ndarray, n_in: np.ndarray, par: np.ndarray
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The bounds lo, hi (6 + V,) of the hard rows (`ControllerConfig.static_rows`: the speed octagon, vz,
    dlambda/dt, the geofence's V edges) and an input `safe` (4,) that satisfies all of them.
    fence: (V, 2) ccw, or (0, 2) without a geofence; n_in its inward unit normals.

    They are jointly feasible in every state: inside the envelope u = 0 satisfies them; outside the
    altitude or focal range the vz / dlambda bounds become the climb / zoom rate towards it (`_rate_limits`);
    outside the geofence each edge's demand is capped by what u_f (towards the nearest point of Q, at
    most the speed octagon's inscribed radius) gives along it, and `safe` holds u_f."""
    gamma, a = par[P_GAMMA], par[P_AIN]
    lz, hz, ll, hl = _rate_limits(p_i[2], p_i[3], par)
    V = fence.shape[0]
    lo = np.empty(6 + V)
    hi = np.empty(6 + V)
    lo[:4] = -a
    hi[:4] = a
    lo[4], hi[4], lo[5], hi[5] = lz, hz, ll, hl
    outside = False
    for v in range(V):
        d = -gamma * (n_in[v, 0] * (p_i[0] - fence[v, 0]) + n_in[v, 1] * (p_i[1] - fence[v, 1]))
        lo[6 + v], hi[6 + v] = d, np.inf
        outside = outside or d > 0
    ufx, ufy = 0.0, 0.0
    if outside:  # outside Q: head for its nearest point, no faster than the octagon allows
        nx, ny = _nearest_in_polygon(p_i[0], p_i[1], fence)
        ex, ey = nx - p_i[0], ny - p_i[1]
        dist = math.hypot(ex, ey)
        if dist > 0:
            f = min(gamma, a / dist)
            ufx, ufy = ex * f, ey * f
        for v in range(V):
            lo[6 + v] = min(lo[6 + v], n_in[v, 0] * ufx + n_in[v, 1] * ufy)
    safe = np.array([ufx, ufy, min(max(0.0, lz), hz), min(max(0.0, ll), hl)])
    return lo, hi, safe


@njit(cache=True)
def _pocket_gaps_nb(p_i: np.ndarray, ps: np.ndarray, par: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For agent i and agents ps (m, 4): the gaps |c_i - c_k| - Delta_i - Delta_k (m,) [m] (`gaps`) and the
    pocket band (m,) [m]: the gap below which a pocket is guarded, POCKET_STEPS steps of the fastest
    closing at the limits (each edge of a field of view moves at most speed + r / lambda climb +
    r z / lambda^2 zoom_rate) plus POCKET_BASE."""
    r, dt = par[P_R], par[P_DT]
    speed, climb, zoom = par[P_SPEED], par[P_CLIMB], par[P_ZOOM]
    m = ps.shape[0]
    gap = np.empty(m)
    band = np.empty(m)
    di = r * p_i[2] / p_i[3]
    rate_i = speed + r / p_i[3] * climb + r * p_i[2] / (p_i[3] * p_i[3]) * zoom
    for k in range(m):
        dx, dy = ps[k, 0] - p_i[0], ps[k, 1] - p_i[1]
        gap[k] = math.sqrt(dx * dx + dy * dy) - r * ps[k, 2] / ps[k, 3] - di
        rate = speed + r / ps[k, 3] * climb + r * ps[k, 2] / (ps[k, 3] * ps[k, 3]) * zoom
        band[k] = POCKET_STEPS * dt * (rate_i + rate) + POCKET_BASE
    return gap, band


def _separation_rows(p_i: np.ndarray, nbr_states: np.ndarray, cfg: ControllerConfig
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Soft rows 2 (p_i - p_j) . u >= -gamma (|p_i - p_j|^2 - min_separation^2) for the nearest agents."""
    if not (cfg.limits.min_separation > 0 and len(nbr_states)):
        return np.zeros((0, 4)), np.zeros(0)
    gamma = min(cfg.cbf.limits_gain, 1.0 / cfg.dt)
    diff = p_i[:3] - nbr_states[:, :3]
    dist2 = np.sum(diff * diff, axis=1)
    near = np.argsort(dist2)[:MAX_SEPARATION_ROWS]
    return (np.hstack([2.0 * diff[near], np.zeros((len(near), 1))]),
            -gamma * (dist2[near] - cfg.limits.min_separation**2))


def _allocation(cfg: ControllerConfig, trio: np.ndarray, grads: np.ndarray, own_row: np.ndarray,
                budget: float) -> tuple[np.ndarray, np.ndarray]:
    """The shares b (3,) of a triangle's decrease budget, sum(b) = -budget: member m keeps
    grad_m B_T . u_m >= b[m]; and the price lam (3,) of each member's extra (the joint filter's multiplier
    of the triangle's row, per member: what the extra is worth, 0 when nobody is asked for one).
    trio: (3, 4) states (this agent first), grads: (3, 4) their dH/dp.

    The triangle's joint filter, min sum_m |u_m - u_nom_m|^2_W s.t. sum_m a_m . u_m >= -budget
    (a_m = grad_m B_T), has u_m = u_nom_m + lam W^-1 a_m: member m contributes
    d_m + lam q_m (d_m = a_m . u_nom_m, q_m = |a_m|^2 in W^-1), i.e. b_m = d_m - q_m / sum(q) (sum(d) + budget),
    and each member's own filter with that row gives exactly the joint answer. u_nom_m is clipped to the
    member's input limits first, and the extra a member is asked for is capped at 90 % of what its
    limits allow (the rest goes to the others, as far as theirs allow). Every member computes the same
    shares from the same states and gradients."""
    return _allocation_nb(np.ascontiguousarray(trio, dtype=float), np.ascontiguousarray(grads, dtype=float),
                          np.ascontiguousarray(own_row, dtype=float), float(budget), cfg.kernel_params)


@njit(cache=True)
def _limited_nb(g: np.ndarray, p: np.ndarray, par: np.ndarray) -> tuple[np.ndarray, float, float, float, float]:
    """The nominal input of gradient g (4,) in state p (4,) clipped to the input limits (horizontal speed
    to the octagon's inscribed circle, vz and dlambda/dt to `_rate_limits`), and (lo_z, lo_l, hi_z, hi_l)."""
    lz, hz, ll, hl = _rate_limits(p[2], p[3], par)
    out = _nominal(g, par)
    a = par[P_AIN]
    sp = math.hypot(out[0], out[1])
    if sp > a:
        out[0] *= a / sp
        out[1] *= a / sp
    out[2] = min(max(out[2], lz), hz)
    out[3] = min(max(out[3], ll), hl)
    return out, lz, ll, hz, hl


@njit(cache=True)
def _allocation_nb(trio: np.ndarray, grads: np.ndarray, own_row: np.ndarray, budget: float,
                   par: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`_allocation` compiled (the members' rows are their `shared_barriers` gradients)."""
    r, M = par[P_R], par[P_M]
    a_rows = np.zeros((3, 4))
    a_rows[0] = own_row
    for m in (1, 2):
        o1, o2 = (0, 2) if m == 1 else (0, 1)
        _, g, _, _, _ = shared_barriers(trio[m], trio[o1:o1 + 1], trio[o2:o2 + 1], r, M)
        a_rows[m] = g[0]
    d = np.zeros(3)
    cap = np.zeros(3)
    q = np.zeros(3)
    a_in = par[P_AIN]
    finite = True
    for m in range(3):
        u, lo0, lo1, hi0, hi1 = _limited_nb(grads[m], trio[m], par)
        am = a_rows[m]
        for c in range(4):
            d[m] += am[c] * u[c]
            q[m] += am[c] * am[c] / par[P_METRIC + c]
        finite = finite and math.isfinite(d[m])
        cap[m] = math.hypot(am[0], am[1]) * a_in + max(am[2] * lo0, am[2] * hi0) + max(am[3] * lo1, am[3] * hi1)
    qs = q.sum()
    if not (finite and qs > 0):
        return np.full(3, -budget / 3.0), np.zeros(3)
    surplus = d.sum() + budget
    if surplus >= 0:
        return d - surplus * q / qs, np.zeros(3)
    need = -surplus
    extra = np.zeros(3)
    room = np.empty(3)
    for m in range(3):
        x = 0.9 * (cap[m] - d[m])
        room[m] = x if (x >= 0.0 or math.isnan(x)) else 0.0
    free = np.ones(3, dtype=np.bool_)
    for _ in range(3):
        if need <= 0 or not free.any():
            break
        w = np.where(free, q, 0.0)
        ws = w.sum()
        if ws <= 0:
            break
        add = need * w / ws
        over = free & (extra + add > room)
        if not over.any():
            extra += add
            need = 0.0
            break
        for m in range(3):
            if over[m]:
                need -= room[m] - extra[m]
                extra[m] = room[m]
                free[m] = False
    if need > 0:
        extra += need * q / qs
    lam_out = np.zeros(3)
    for m in range(3):
        if q[m] > 0:
            lam_out[m] = extra[m] / q[m]
    return d + extra, lam_out


@njit(cache=True)
def class_k(h: float, gain: float, dt: float) -> float:
    """The hole barriers' extended class-K function in discrete time: min(gain h^3, h / (2 dt)) for
    h >= 0 (the paper's h^3, capped so that one step spends at most half the margin), h / dt below 0."""
    if h >= 0:
        return min(gain * h * h * h, h / (2.0 * dt))
    return h / dt


@njit(cache=True)
def _triangle_guards(p_i: np.ndarray, pj: np.ndarray, pk: np.ndarray, mem_kind: np.ndarray, mem_old: np.ndarray,
                     grads3: np.ndarray, shared: np.ndarray, par: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """`decide`'s triangle guards: for the triangles (i, pj[t], pk[t]), whether each is guarded (its level,
    NaN if not) and h_ijk; and the guards, in order (each guarded triangle's request, if it has one, then
    its own share): rows (G, 4), columns (G, 6) lo, value (B_T - level), B_T, kind 2, tier, price, and
    partners (G, 2, 4). mem_kind[t]: 0 no memory (stateless rule), 1 in memory at level mem_old[t], 2 not
    in memory; grads3[t]: (3, 4) the members' gradients (this agent first), used where shared[t]."""
    T = pj.shape[0]
    r, M, dt = par[P_R], par[P_M], par[P_DT]
    level = np.full(T, np.nan)
    B_out = np.zeros(T)
    h_out = np.zeros(T)
    lo_main = np.zeros(T)
    lo_req = np.zeros(T)
    price = np.zeros(T)
    B_all, rows, hs, power, ok = shared_barriers(p_i, pj, pk, r, M)
    trio = np.empty((3, 4))
    for t in range(T):
        if not ok[t]:
            continue  # collinear centres: no radical centre (Assumption 2)
        B = B_all[t]
        if mem_kind[t] == 0:
            if not (power[t] < 0 and B >= -STATELESS_BAND):
                continue
            lv = 0.0
        elif mem_kind[t] == 1:
            lv = 0.0 if B >= 0 else min(max(mem_old[t], B - ENTRY_BAND), 0.0)
        else:
            if not power[t] < 0:
                continue
            lv = 0.0 if B >= 0 else B - ENTRY_BAND
        level[t], B_out[t], h_out[t] = lv, B, hs[t]
        e = B - lv
        if par[P_EPS] > 0:  # bounded state error: B_T(truth) >= B_T(estimate) - margin
            mg = robust_margin(p_i, pj[t], pk[t], r, M, par[P_EPS])
            # collinear centres within the error box: no bound; B_T may not fall (or rises to its level)
            e = e - mg if math.isfinite(mg) else min(e, 0.0)
        budget = class_k(e, par[P_ALPHA], dt)
        share = -budget / 3.0
        if shared[t]:
            trio[0], trio[1], trio[2] = p_i, pj[t], pk[t]
            alloc, lam = _allocation_nb(trio, grads3[t], rows[t].copy(), budget, par)
            trade = alloc - share
            sold = np.maximum(-trade, 0.0).sum()
            cap = TRADE_CAP * max(e, 0.0) / dt
            if sold > cap:
                trade *= cap / sold
            if trade[0] > 0 and lam[0] > 0:
                lo_req[t], price[t] = share + trade[0], lam[0]
            elif trade[0] < 0:
                share += trade[0]
        lo_main[t] = share
    # The guards in `decide`'s order: each guarded triangle's request (if any) just before its own row.
    G = 0
    for t in range(T):
        if not math.isnan(level[t]):
            G += 2 if price[t] > 0 else 1
    g_rows = np.empty((G, 4))
    g_cols = np.empty((G, 6))  # lo, value, barrier, kind (2: triangle), tier, price
    g_part = np.empty((G, 2, 4))
    g = 0
    for t in range(T):
        if math.isnan(level[t]):
            continue
        for req in (True, False):
            if req and not price[t] > 0:
                continue
            g_rows[g] = rows[t]
            g_cols[g, 0] = lo_req[t] if req else lo_main[t]
            g_cols[g, 1] = B_out[t] - level[t]
            g_cols[g, 2] = B_out[t]
            g_cols[g, 3] = 2.0
            g_cols[g, 4] = TIER_TRADE if req else TIER_HOLE
            g_cols[g, 5] = price[t] if req else 0.0
            g_part[g, 0] = pj[t]
            g_part[g, 1] = pk[t]
            g += 1
    return level, h_out, g_rows, g_cols, g_part


@njit(cache=True)
def _guard_changes(p_i: np.ndarray, u: np.ndarray, kinds: np.ndarray, partners: np.ndarray,
                   barriers: np.ndarray, par: np.ndarray) -> np.ndarray:
    """(G,) (the guard's barrier with agent i at p_i + dt u, its partners where they are, minus its value
    now, barriers[g]) / dt for every guard.
    kinds: (G,) 1 for a pocket (partner partners[g, 0]), 2 for a triangle (partners[g, 0:2])."""
    dt, r, M = par[P_DT], par[P_R], par[P_M]
    p = p_i + dt * u
    out = np.empty(kinds.size)
    for g in range(kinds.size):
        if kinds[g] == 1:
            q = partners[g, 0]
            dx, dy = q[0] - p[0], q[1] - p[1]
            val = math.sqrt(dx * dx + dy * dy) - r * q[2] / q[3] - r * p[2] / p[3]
        else:
            B, _, _, _, ok = shared_barriers(p, partners[g, 0:1], partners[g, 1:2], r, M)
            val = B[0] if ok[0] else -math.inf
        out[g] = (val - barriers[g]) / dt
    return out


@njit(cache=True)
def _decide_rows(p_i: np.ndarray, grad: np.ndarray, nbr: np.ndarray, gi: GuardInputs, lim_A: np.ndarray,
                 lim_lo: np.ndarray, lim_hi: np.ndarray, par: np.ndarray, enabled: bool, max_soft: int
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                            np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                            np.ndarray, bool]:
    """`decide` from its inputs as arrays to the filter QP's problem, compiled: u_nom (4,); per triangle
    (i, nbr[tri_idx[t, 0]], nbr[tri_idx[t, 1]]) its level (NaN if not guarded) and h_ijk; per pocket
    candidate nbr[pk_idx[q]] (pk_mem[q]: guarded at the last step) whether it is guarded and its gap; the
    QP's rows A, lo, hi, tiers, prices (the limits, the separation rows, then the guards when the barrier
    is enabled: each triangle's request before its own row, then the pockets, at most max_soft soft rows
    with the separation rows, those closest to their boundary kept); the guards' lower bounds, kinds,
    partners (G, 2, 4), values (barrier minus level) and whether each is owed (not a request); and
    whether u = 0 satisfies every row."""
    tri_idx, mem_kind, mem_old, grads3, shared, pk_idx, pk_mem, sep_A, sep_lo = gi
    u_nom = _nominal(grad, par)
    T = tri_idx.shape[0]
    pj = np.empty((T, 4))
    pk = np.empty((T, 4))
    for t in range(T):
        pj[t] = nbr[tri_idx[t, 0]]
        pk[t] = nbr[tri_idx[t, 1]]
    levels, h_t, rows_t, cols_t, part_t = _triangle_guards(p_i, pj, pk, mem_kind, mem_old, grads3, shared, par)
    P = pk_idx.size
    ps = np.empty((P, 4))
    for q in range(P):
        ps[q] = nbr[pk_idx[q]]
    gap, band = _pocket_gaps_nb(p_i, ps, par)
    chosen = np.zeros(P, dtype=np.bool_)
    for q in range(P):
        kept = pk_mem[q] and gap[q] < 2.0 * band[q]
        chosen[q] = kept or (0.0 <= gap[q] and gap[q] < band[q])
    Gt = rows_t.shape[0]
    G = Gt + int(chosen.sum())
    g_A = np.empty((G, 4))
    cols = np.empty((G, 6))  # lo, value, barrier, kind, tier, price
    part = np.zeros((G, 2, 4))
    g_A[:Gt] = rows_t
    cols[:Gt] = cols_t
    part[:Gt] = part_t
    r, dt = par[P_R], par[P_DT]
    d2 = r / p_i[3]  # dDelta_i / dp_i = (0, 0, d2, d3)
    d3 = -r * p_i[2] / (p_i[3] * p_i[3])
    g = Gt
    for q in range(P):
        if not chosen[q]:
            continue
        dx, dy = p_i[0] - ps[q, 0], p_i[1] - ps[q, 1]
        dist = math.hypot(dx, dy)
        g_A[g, 0], g_A[g, 1], g_A[g, 2], g_A[g, 3] = dx / dist, dy / dist, -d2, -d3
        gm = gap[q] - POCKET_GAP  # the barrier: the two fields of view stay POCKET_GAP apart
        alpha = gm / (2.0 * dt) if gm >= 0 else gm / dt
        cols[g, 0], cols[g, 1], cols[g, 2] = -alpha / 2.0, gm, gap[q]
        cols[g, 3], cols[g, 4], cols[g, 5] = 1.0, TIER_HOLE, 0.0
        part[g, 0] = ps[q]
        g += 1
    nl, nsep = lim_lo.size, sep_lo.size
    if not enabled:
        G = 0
    room = max_soft - nsep
    keep = np.arange(G)
    if G > room:  # the guards closest to their boundary (least value; ties: higher tier first, in order)
        by_tier = np.argsort(-cols[:, 4], kind="mergesort")
        keep = by_tier[np.argsort(cols[by_tier, 1], kind="mergesort")][:room]
        G = room
    K = nl + nsep + G
    A = np.empty((K, 4))
    lo = np.empty(K)
    hi = np.empty(K)
    tiers = np.zeros(K)
    prices = np.zeros(K)
    A[:nl] = lim_A
    lo[:nl], hi[:nl] = lim_lo, lim_hi
    A[nl:nl + nsep] = sep_A
    lo[nl:nl + nsep] = sep_lo
    hi[nl:nl + nsep] = np.inf
    tiers[nl:nl + nsep] = TIER_SEPARATION
    first = nl + nsep
    g_lo = np.empty(G)
    kinds = np.empty(G, dtype=np.int64)
    partners = np.empty((G, 2, 4))
    values = np.empty(G)
    owed = np.empty(G, dtype=np.bool_)
    for e in range(G):
        src = keep[e]
        A[first + e] = g_A[src]
        lo[first + e], hi[first + e] = cols[src, 0], np.inf
        tiers[first + e], prices[first + e] = cols[src, 4], cols[src, 5]
        g_lo[e], kinds[e], values[e] = cols[src, 0], np.int64(cols[src, 3]), cols[src, 2]
        partners[e] = part[src]
        owed[e] = cols[src, 4] != TIER_TRADE
    hold_ok = True
    for e in range(K):
        hold_ok = hold_ok and lo[e] <= 0.0 and hi[e] >= 0.0
    return (u_nom, levels, h_t, chosen, gap, A, lo, hi, tiers, prices, g_lo, kinds, partners, values, owed,
            hold_ok)


@njit(cache=True)
def _secant_rows(p_i: np.ndarray, u: np.ndarray, A: np.ndarray, first: int, g_lo: np.ndarray, kinds: np.ndarray,
                 partners: np.ndarray, values: np.ndarray, par: np.ndarray) -> tuple[bool, np.ndarray]:
    """Sampled data: each guard row is the first-order change of its barrier over the step. Where the
    exact change at u (`_guard_changes`, partners where they are) would take a row below its bound, the
    row is replaced by the secant through u = 0 and u (exact at both, so holding still stays allowed):
    (any replaced, the rows A with those replaced)."""
    uu = u @ u
    pred = _matvec(np.ascontiguousarray(A[first:]), u)
    G = g_lo.size
    err = np.zeros(G)
    if uu > 1e-18:
        err = _guard_changes(p_i, u, kinds, partners, values, par) - pred
    A2 = A
    replaced = False
    for g in range(G):
        if (math.isfinite(err[g]) and err[g] < -1e-9 * (1.0 + abs(g_lo[g]))
                and pred[g] + err[g] < g_lo[g] + 1e-9):
            if not replaced:
                A2 = A.copy()
                replaced = True
            f = err[g] / uu
            for c in range(4):
                A2[first + g, c] += f * u[c]
    return replaced, A2


@njit(cache=True)
def _held_back(p_i: np.ndarray, u: np.ndarray, safe: np.ndarray, kinds: np.ndarray, partners: np.ndarray,
               values: np.ndarray, g_lo: np.ndarray, owed: np.ndarray, par: np.ndarray) -> tuple[bool, np.ndarray]:
    """If some owed guard would still fall by more than its share at u (exactly, `_guard_changes`), u
    backed off towards `safe` (u = 0 inside the envelope, where the change is exactly 0): (moved, u)."""
    G = g_lo.size
    floor = np.empty(G)
    for g in range(G):
        floor[g] = min(g_lo[g], 0.0) - 1e-9 * (1.0 + abs(g_lo[g]))
    for tau in (1.0, 0.5, 0.25, 0.125, 0.0):
        cand = u if tau == 1.0 else safe + tau * (u - safe)
        if tau == 0.0:
            return True, cand
        ch = _guard_changes(p_i, cand, kinds, partners, values, par)
        holds = True
        for g in range(G):
            holds = holds and (not owed[g] or not math.isfinite(ch[g]) or ch[g] >= floor[g])
        if holds:
            return tau != 1.0, cand
    return True, safe


# `_decide_nb`'s outcomes: the decision made (its numbers packed); a solve s that `_front` does not settle
# alone, its problem packed (`_packed_problem`) for `FilterQP.solve`.
_D_DONE, _D_SOLVE = 0, 1


@njit(cache=True)
def _packed_problem(A: np.ndarray, lo: np.ndarray, hi: np.ndarray, tiers: np.ndarray, prices: np.ndarray,
                    u_nom: np.ndarray, safe: np.ndarray) -> np.ndarray:
    """One flat array: A (K, 4) row by row, lo, hi, tiers, prices (K,), u_nom, safe (4,) (`_unpacked`)."""
    K = lo.size
    out = np.empty(8 * K + 8)
    out[:4 * K] = A.ravel()
    out[4 * K:5 * K] = lo
    out[5 * K:6 * K] = hi
    out[6 * K:7 * K] = tiers
    out[7 * K:8 * K] = prices
    out[8 * K:8 * K + 4] = u_nom
    out[8 * K + 4:] = safe
    return out


def _unpacked(K: int, vec: np.ndarray) -> tuple[np.ndarray, ...]:
    """`_packed_problem`'s arrays back: A, lo, hi, tiers, prices, u_nom, safe."""
    return (vec[:4 * K].reshape(K, 4), vec[4 * K:5 * K], vec[5 * K:6 * K], vec[6 * K:7 * K], vec[7 * K:8 * K],
            vec[8 * K:8 * K + 4], vec[8 * K + 4:])


# `_decide_nb`'s `given[s]` (solve s: 0 the first, 1 the secant one): [0] 0 not solved yet, 1 solved,
# 2 the filter's fallback; [1:5] the answer u; [5:5 + K] its slack per row.
_G_NONE, _G_SOLVED, _G_FALLBACK = 0.0, 1.0, 2.0


@njit(cache=True)
def _decide_nb(p_i: np.ndarray, grad: np.ndarray, nbr: np.ndarray, gi: GuardInputs, fs: FilterSetup,
               given: np.ndarray) -> tuple[int, int, int, np.ndarray]:
    """`decide` from its inputs as arrays: the limit rows (`_limit_bounds`), the guards and the QP's
    problem (`_decide_rows`), the filter, the secant rows and their solve (`_secant_rows`), `_held_back`.

    Each solve is `_front` (the answers found without OSQP); when that does not settle it and given[s] has
    no answer, the call returns (_D_SOLVE, s, K, the problem packed) and the caller solves it with
    `FilterQP.solve`, stores the answer in given[s] and calls again (the same inputs give the same numbers
    up to there). Otherwise (_D_DONE, -, -, out): out = u_nom (4), u (4), the owed guards' largest slack,
    hold_ok, levels (T), h_t (T), chosen (P), gap (P). When the first solve is the filter's fallback, u is
    its answer (`safe`) and the secant rows and the back-off are skipped; when the secant solve is, the
    first answer stands."""
    par = fs.par
    lim_lo, lim_hi, safe = _limit_bounds(p_i, fs.fence, fs.n_in, par)
    (u_nom, levels, h_t, chosen, gap, A, lo, hi, tiers, prices, g_lo, kinds, partners, values, owed,
     hold_ok) = _decide_rows(p_i, grad, nbr, gi, fs.static_rows, lim_lo, lim_hi, par, fs.enabled, fs.max_soft)
    first = lim_lo.size + gi.sep_lo.size
    K = lo.size
    u = safe
    slack = np.zeros(K)
    solved = False
    rows = A
    for s in range(2):
        if given[s, 0] != _G_NONE:
            if given[s, 0] != _G_SOLVED:
                break  # the filter's fallback: the first's is the decision (u = safe), the secant's is not
            u_s, slack_s = given[s, 1:5].copy(), given[s, 5:5 + K].copy()
        else:
            code, u_s, slack_s, _ = _front(rows, lo, hi, u_nom, tiers, prices, fs.sqrtw, fs.max_hard, fs.max_soft,
                                           fs.infty)
            if code != _F_DONE:
                return _D_SOLVE, s, K, _packed_problem(rows, lo, hi, tiers, prices, u_nom, safe)
        u, slack, solved = u_s, slack_s, True
        if s == 1 or g_lo.size == 0:
            break
        # Sampled data: the secant rows where the first order overestimated a barrier's change (`decide`).
        replaced, A2 = _secant_rows(p_i, u, A, first, g_lo, kinds, partners, values, par)
        if not replaced:
            break
        rows = A2
    if solved and g_lo.size:
        moved, u_b = _held_back(p_i, u, safe, kinds, partners, values, g_lo, owed, par)
        if moved:
            u = u_b
    T, P = levels.size, gap.size
    out = np.empty(10 + 2 * T + 2 * P)
    out[:4] = u_nom
    out[4:8] = u
    worst = 0.0
    for e in range(g_lo.size):
        if owed[e]:
            worst = max(worst, slack[first + e])
    out[8] = worst
    out[9] = 1.0 if hold_ok else 0.0
    out[10:10 + T] = levels
    out[10 + T:10 + 2 * T] = h_t
    for q in range(P):
        out[10 + 2 * T + q] = 1.0 if chosen[q] else 0.0
    out[10 + 2 * T + P:] = gap
    return _D_DONE, 0, 0, out


def decide(own_id: int, p_i: np.ndarray, perception: Perception, nbr_ids: np.ndarray,
           nbr_states: np.ndarray, nbr_edges: Mapping[int, frozenset[int]], cfg: ControllerConfig,
           qp: FilterQP, memory: GuardMemory | None = None,
           nbr_grads: Mapping[int, np.ndarray] | None = None) -> Decision:
    """Agent i's filtered input from its perception and its neighbours' states.

    The guards come from the states alone (every member of a triangle computes the same), so
    nbr_edges (the neighbours' published G-edges) is accepted for compatibility and not needed.
    memory: the `Decision.memory` of this agent's previous step (None: no memory; a filled triangle is
    then guarded when its barrier is at least -STATELESS_BAND).
    nbr_grads: the neighbours' gradients dH/dp_j of this step (published with their edges), id -> (4,);
    with them a triangle's decrease budget is shared as the triangle's joint filter would (`_allocation`),
    without them (None, or a member missing) each member takes a third.
    """
    del nbr_edges
    p_i = np.ascontiguousarray(p_i, dtype=float).reshape(4)
    nbr_ids = np.asarray(nbr_ids, dtype=int).reshape(-1)
    nbr_states = np.ascontiguousarray(nbr_states, dtype=float).reshape(-1, 4)
    where = {j: k for k, j in enumerate(nbr_ids.tolist())}
    # The guards' inputs as arrays (the triangles and pockets this agent can see, what it remembers of
    # them, the members' gradients), then the rest in one compiled call (`_decide_nb`).
    remembered = memory.triangles if memory is not None else None
    tris: list[tuple[int, int]] = []
    keys: list[frozenset[int]] = []
    pairs: list[tuple[int, int]] = []
    kind: list[int] = []
    old: list[float] = []
    trio: list[tuple[np.ndarray, np.ndarray, np.ndarray] | None] = []
    for j, k in perception.triangles:
        a, b = where.get(j), where.get(k)
        if a is None or b is None:
            continue
        key = frozenset((own_id, j, k))
        tris.append((j, k))
        keys.append(key)
        pairs.append((a, b))
        level = None if remembered is None else remembered.get(key)
        kind.append(0 if remembered is None else 2 if level is None else 1)
        old.append(0.0 if level is None else level)
        trio.append((perception.grad, nbr_grads[j], nbr_grads[k])
                    if nbr_grads is not None and j in nbr_grads and k in nbr_grads else None)
    T = len(tris)
    tri_idx = np.array(pairs, dtype=np.int64).reshape(T, 2)
    mem_kind, mem_old = np.array(kind, dtype=np.int64), np.array(old, dtype=float)
    shared = np.array([g is not None for g in trio], dtype=np.bool_)
    grads3 = np.zeros((T, 3, 4))
    for t, g in enumerate(trio):
        if g is not None:
            grads3[t] = g
    pk_ids = [k for k in perception.pockets if k in where]
    pk_idx = np.array([where[k] for k in pk_ids], dtype=np.int64)
    pk_mem = np.array([memory is not None and frozenset((own_id, k)) in memory.pairs for k in pk_ids],
                      dtype=np.bool_)
    sep_A, sep_lo = _separation_rows(p_i, nbr_states, cfg)
    gi = GuardInputs(tri_idx, mem_kind, mem_old, grads3, shared, pk_idx, pk_mem,
                     np.ascontiguousarray(sep_A, dtype=float), np.ascontiguousarray(sep_lo, dtype=float))
    fs = FilterSetup(cfg.fence_points, cfg.fence_normals, cfg.static_rows, cfg.kernel_params, cfg.cbf.enabled,
                     MAX_SOFT_ROWS, qp.scale, qp.rows, qp.infty)
    grad = np.ascontiguousarray(perception.grad, dtype=float)
    # The filter's answers to the solves `_front` did not settle, in the order they were needed.
    given = np.zeros((2, 5))
    status = "solved"
    while True:
        code, s, K, out = _decide_nb(p_i, grad, nbr_states, gi, fs, given)
        if code == _D_DONE:
            break
        A, lo, hi, tiers, prices, u_nom, safe = _unpacked(K, out)
        res = qp.solve(u_nom, A, lo, hi, safe, soft=tiers, price=prices)
        if given.shape[1] != 5 + K:
            given = np.zeros((2, 5 + K))
        ok = res.status == "solved"
        given[s, 0] = _G_SOLVED if ok else _G_FALLBACK
        given[s, 1:5] = res.u
        if res.slack is not None:
            given[s, 5:] = res.slack
        if s == 0 and not ok:
            status = res.status
    vals = out.tolist()
    P = len(pk_ids)
    return _decision(own_id, tris, keys, pk_ids, out[:4], out[4:8], status, vals[8], vals[10:10 + T],
                     vals[10 + T:10 + 2 * T], [v > 0.5 for v in vals[10 + 2 * T:10 + 2 * T + P]],
                     vals[10 + 2 * T + P:], vals[9] > 0.5)


def _decision(own_id: int, tris: list[tuple[int, int]], keys: list[frozenset[int]], pk_ids: list[int],
              u_nom: np.ndarray, u: np.ndarray, status: str, slack: float, levels: list[float], h_t: list[float],
              chosen: list[bool], gap: list[float], hold_ok: bool) -> Decision:
    """The `Decision` from the numbers: the guarded triangles (level not NaN) and pockets, the memory."""
    barriers: list[tuple[int, int, float]] = []
    mem_tris: dict[frozenset[int], float] = {}
    h_min: float | None = None
    entering: list[tuple[int, int, float, float]] = []
    for t, lv in enumerate(levels):
        if lv != lv:  # NaN: not guarded
            continue
        j, k = tris[t]
        h = h_t[t]
        mem_tris[keys[t]] = lv
        barriers.append((j, k, h))
        if lv == 0.0:
            h_min = h if h_min is None else min(h_min, h)
        elif lv < 0.0:
            entering.append((j, k, h, lv))
    pockets = tuple((k, gap[q]) for q, k in enumerate(pk_ids) if chosen[q])
    mem_pairs = frozenset(frozenset((own_id, k)) for k, _ in pockets)
    return Decision(u_nom, u, tuple(barriers), status, h_min, slack, GuardMemory(mem_tris, mem_pairs), pockets,
                    entering=tuple(entering), hold_ok=hold_ok)
