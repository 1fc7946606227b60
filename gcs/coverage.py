"""The locational cost H = H_C - H_O (eqs. 5-7) and each agent's gradient dH/dp_i (eq. 13).

All integrals are sums over the grid cells of Q; each agent touches only the cells its field of view
can reach. Pointwise the integrand of H is (2 max_i f_i - sum_i f_i) phi: H_C counts the best camera,
H_O the others that see the point too.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from gcs import kernels
from gcs.grid import Grid
from gcs.sensing import SensingModel, fov_radius, integrate_gradient, sensing, sensing_terms


class Cost(NamedTuple):
    """H = H_C - H_O [importance units]: coverage quality minus overlap loss."""

    H: float
    H_C: float
    H_O: float


def coverage_cost(states: np.ndarray, grid: Grid, model: SensingModel) -> Cost:
    """H, H_C and H_O of a team. states: (n, 4) rows (x, y, z, lambda)."""
    best = np.zeros(grid.shape)
    total = np.zeros(grid.shape)
    for p in np.asarray(states, dtype=float):
        sy, sx = grid.window(p[0], p[1], float(fov_radius(p[2], p[3], model.r)))
        if sy.start == sy.stop or sx.start == sx.stop:
            continue
        f = kernels.field(*(float(v) for v in p), model.r, model.kappa, model.R, model.sigma, grid.x[sx], grid.y[sy])
        np.maximum(best[sy, sx], f, out=best[sy, sx])
        total[sy, sx] += f
    h_c = float(np.vdot(grid.weight, best))
    h_o = float(np.vdot(grid.weight, total - best))
    return Cost(h_c - h_o, h_c, h_o)


class LocalCoverage(NamedTuple):
    """What agent i learns about coverage from its own state and its neighbours' states.

    grad: (4,) dH/dp_i, eq. (13), before any gain or barrier.
    conic_neighbours: indices into `others` of the agents whose conic Voronoi cells (4) touch V_i
    (cells 8-adjacent on the grid), sorted.
    """

    grad: np.ndarray
    conic_neighbours: tuple[int, ...]


def _overlap(a: slice, b: slice) -> slice:
    return slice(max(a.start, b.start), max(min(a.stop, b.stop), max(a.start, b.start)))


class FieldCache:
    """f of agents on their own windows, memoised by exact state.

    f is a pure function of an agent's state and the grid, so a team stepped in one process computes
    each agent's field once and lets its neighbours read it; a lone agent fills it for itself. Use a
    fresh cache per control step.
    """

    def __init__(self, grid: Grid, model: SensingModel):
        self.grid, self.model = grid, model
        self._fields: dict[tuple[float, ...], tuple[slice, slice, np.ndarray]] = {}

    def window(self, p: np.ndarray) -> tuple[slice, slice]:
        """Cells of the agent's field of view, with one cell of padding (for adjacency at the rim)."""
        return self.grid.window(p[0], p[1], float(fov_radius(p[2], p[3], self.model.r)) + self.grid.res)

    def field(self, p: np.ndarray) -> tuple[slice, slice, np.ndarray]:
        """f of the agent in state p (4,) on its window: (rows, cols, f (ny, nx))."""
        key = (float(p[0]), float(p[1]), float(p[2]), float(p[3]))
        hit = self._fields.get(key)
        if hit is None:
            sy, sx = self.window(p)
            m = self.model
            hit = (sy, sx, kernels.field(*key, m.r, m.kappa, m.R, m.sigma, self.grid.x[sx], self.grid.y[sy]))
            self._fields[key] = hit
        return hit


def local_coverage(p_i: np.ndarray, others: np.ndarray, grid: Grid, model: SensingModel,
                   cache: FieldCache | None = None) -> LocalCoverage:
    """Agent i's gradient of H and its conic-Voronoi neighbours, from its own state p_i (4,) and the
    states of the other agents it knows of, others (m, 4).

    Only agents whose field of view reaches i's own can change the result; passing more is harmless.
    """
    p_i = np.asarray(p_i, dtype=float)
    others = np.asarray(others, dtype=float).reshape(-1, 4)
    if cache is None:
        cache = FieldCache(grid, model)
    sy, sx, f_own = cache.field(p_i)
    ny, nx = sy.stop - sy.start, sx.stop - sx.start
    if ny == 0 or nx == 0:
        return LocalCoverage(np.zeros(4), ())
    best_other = np.zeros((ny, nx))
    owner = np.full((ny, nx), -1, dtype=np.int64)
    for k, p in enumerate(others):
        wy, wx, f = cache.field(p)
        oy, ox = _overlap(sy, wy), _overlap(sx, wx)
        if oy.start == oy.stop or ox.start == ox.stop:
            continue
        kernels.merge_best(best_other, owner, f, oy.start - sy.start, ox.start - sx.start,
                           oy.start - wy.start, ox.start - wx.start, oy.stop - oy.start, ox.stop - ox.start, k)
    # eq. (13): + on V_i (i sees q best), - on V_bar_i (i sees q, another sees it better).
    mine = np.empty((ny, nx), dtype=np.bool_)
    grad = kernels.gradient(*(float(v) for v in p_i), model.r, model.kappa, model.R, model.sigma,
                            grid.x[sx], grid.y[sy], grid.weight[sy, sx], f_own, best_other, mine)
    # Conic Voronoi neighbours: agents owning a cell of Q 8-adjacent to a cell of V_i.
    near = np.flatnonzero(kernels.touching(mine, owner, grid.inside[sy, sx], len(others)))
    return LocalCoverage(grad, tuple(int(k) for k in near))


def team_windows(states: np.ndarray, grid: Grid, model: SensingModel) -> np.ndarray:
    """(n, 4) int rows (j0, j1, i0, i1): each agent's window, exactly as FieldCache.window computes it."""
    win = np.zeros((len(states), 4), dtype=np.int64)
    for a, p in enumerate(np.asarray(states, float)):
        sy, sx = grid.window(p[0], p[1], float(fov_radius(p[2], p[3], model.r)) + grid.res)
        win[a] = (sy.start, sy.stop, sx.start, sx.stop)
    return win


def team_local_coverage(states: np.ndarray, neighbours: list[np.ndarray], grid: Grid,
                        model: SensingModel) -> list[LocalCoverage]:
    """`local_coverage` for every agent of a team at once: agent a from the agents neighbours[a] (indices
    into states, in the order its controller lists them). The same numbers (bit for bit), computed for the
    whole team in one compiled pass; the offline simulator's fast path."""
    states = np.ascontiguousarray(states, dtype=float)
    n = len(states)
    win = team_windows(states, grid, model)
    sizes = (win[:, 1] - win[:, 0]).clip(0) * (win[:, 3] - win[:, 2]).clip(0)
    off = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
    m = model
    flat = kernels.team_fields(states, m.r, m.kappa, m.R, m.sigma, grid.x, grid.y, win, off, int(sizes.sum()))
    ptr = np.zeros(n + 1, dtype=np.int64)
    ptr[1:] = np.cumsum([len(nb) for nb in neighbours])
    idx = np.concatenate([np.asarray(nb, dtype=np.int64) for nb in neighbours]) if ptr[-1] else np.zeros(0, np.int64)
    grads, touch = kernels.team_gradients(states, m.r, m.kappa, m.R, m.sigma, grid.x, grid.y, grid.weight,
                                          grid.inside, win, off, flat, ptr, idx)
    return [LocalCoverage(grads[a], tuple(int(k) for k in np.flatnonzero(touch[ptr[a]:ptr[a + 1]])))
            for a in range(n)]


def local_gradient_reference(p_i: np.ndarray, others: np.ndarray, grid: Grid, model: SensingModel) -> np.ndarray:
    """dH/dp_i (4,) by eq. (13) with the numpy reference of f and df (sensing_terms), on i's window:
    what `local_coverage` computes with compiled loops, kept readable for tests and reviews."""
    p_i = np.asarray(p_i, dtype=float)
    sy, sx = grid.window(p_i[0], p_i[1], float(fov_radius(p_i[2], p_i[3], model.r)) + grid.res)
    t = sensing_terms(p_i, grid.x[sx], grid.y[sy], model)
    best_other = np.zeros_like(t.f)
    for p in np.asarray(others, dtype=float).reshape(-1, 4):
        np.maximum(best_other, sensing(p, grid.x[sx], grid.y[sy], model), out=best_other)
    weight = grid.weight[sy, sx]
    seen = t.f > 0
    signed = np.where(seen & (t.f >= best_other), weight, np.where(seen, -weight, 0.0))
    return integrate_gradient(t, signed)


def coverage_gradients(states: np.ndarray, grid: Grid, model: SensingModel) -> np.ndarray:
    """dH/dp_i of every agent, shape (n, 4), each computed from the others' states."""
    states = np.asarray(states, dtype=float)
    idx = np.arange(len(states))
    return np.array([local_coverage(states[i], states[idx != i], grid, model).grad for i in idx])
