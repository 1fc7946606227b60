"""The locational cost H = H_C - H_O (eqs. 5-7) and each agent's gradient dH/dp_i (eq. 13).

All integrals are sums over the grid cells of Q; each agent touches only the cells its field of view
can reach. Pointwise the integrand of H is (2 max_i f_i - sum_i f_i) phi: H_C counts the best camera,
H_O the others that see the point too.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from gcs.core.grid import Grid
from gcs.core.sensing import SensingModel, field, fov_radius

# Compiled passes over grid cells. eq. (13) on one window, then the team's passes built on it.

@njit(cache=True, error_model="numpy", inline="always")
def lens_terms(z: float, lam: float, r: float, kappa: float, sigma: float
               ) -> tuple[float, float, float, float, float, float]:
    """The per-agent constants of eq. (13)'s cell terms (`cell_terms`): B, 1 / (1 - B), 1 / B^kappa,
    1 / sigma^2, and d f_pers / d lambda and d B^kappa / d lambda without their per-cell factors."""
    s = math.sqrt(lam * lam + r * r)
    B = lam / s
    inv_one_b = 1.0 / (1.0 - B)
    Bk = B**kappa
    Bk1 = B ** (kappa - 1.0)
    dB = r * r / (s * s * s)
    return B, inv_one_b, 1.0 / Bk, 1.0 / (sigma * sigma), dB * inv_one_b * inv_one_b, kappa * Bk1 * dB


@njit(cache=True, error_model="numpy", inline="always")
def cell_terms(dx: float, dy: float, z: float, f: float, R: float, B: float, inv_one_b: float, inv_Bk: float,
               inv_s2: float, dpers_lam: float, dres_lam: float) -> tuple[float, float, float]:
    """df/dp at one cell (dx, dy) from the agent where its field is f > 0, as (k_xy, k_z, k_l): df/dx =
    k_xy dx, df/dy = k_xy dy, df/dz = k_z, df/dlambda = k_l (the paper's appendix). Shared by the pass and
    the benchmark's ceiling kernels, so that both do the same arithmetic."""
    d = math.sqrt(dx * dx + dy * dy + z * z)
    inv_d = 1.0 / d
    zd = z * inv_d
    f_pers = (zd - B) * inv_one_b
    # f = f_pers B^kappa g with f > 0 here, so f_pers > 0: recover g without a second exp.
    f_res = f / f_pers
    g = f_res * inv_Bk
    inv_d3 = inv_d * inv_d * inv_d
    C = f_res * (d - R) * inv_d * inv_s2
    k_xy = z * inv_d3 * inv_one_b * f_res + f_pers * C
    k_z = (inv_d - z * z * inv_d3) * inv_one_b * f_res - f_pers * C * z
    k_l = (zd - 1.0) * dpers_lam * f_res + f_pers * dres_lam * g
    return k_xy, k_z, k_l


@njit(cache=True, error_model="numpy")
def gradient_pass(x: float, y: float, z: float, lam: float, r: float, kappa: float, R: float, sigma: float,
                  qx: np.ndarray, qy: np.ndarray, weight: np.ndarray, f_own: np.ndarray, best_other: np.ndarray,
                  mine: np.ndarray) -> np.ndarray:
    """Eq. (13) on a window: sum of +-weight * df/dp over the cells agent p sees, + where its f is at
    least best_other, - where another agent sees the cell better. Returns (4,); fills mine (ny, nx) with
    the cells of V_i (f > 0 and f >= best_other).

    f_own is the agent's own field on the window, from `field`: the cells are assigned by comparing values
    that all come from `field`, so equal fields tie exactly. Not fastmath (see `sensing.field`: a run
    after a cold compile would sum in another order than one from the cache).
    Each row's chord of the disk (as `field` finds it) in one branch-free loop (selects, vectorised).
    """
    ny, nx = qy.size, qx.size
    B, inv_one_b, inv_Bk, inv_s2, dpers_lam, dres_lam = lens_terms(z, lam, r, kappa, sigma)
    delta2 = fov_radius(z, lam, r) ** 2
    ascending = True
    for i in range(1, nx):
        ascending = ascending and qx[i - 1] <= qx[i]
    wbuf = np.empty(nx)
    gx = 0.0
    gy = 0.0
    gz = 0.0
    gl = 0.0
    for j in range(ny):
        dy = qy[j] - y
        dy2 = dy * dy
        for i in range(nx):
            mine[j, i] = False
        if dy2 > delta2:
            continue
        i0, i1 = 0, nx
        if ascending:
            w_half = math.sqrt(delta2 - dy2)
            i0 = max(int(np.searchsorted(qx, x - w_half)) - 1, 0)
            i1 = min(int(np.searchsorted(qx, x + w_half)) + 1, nx)
        frow, brow, mrow = f_own[j], best_other[j], mine[j]
        for i in range(i0, i1):  # the weights' row, contiguous (a window of the grid's is not)
            wbuf[i] = weight[j, i]
        for i in range(i0, i1):
            f = frow[i]
            seen = f > 0.0
            own = seen & (f >= brow[i])
            mrow[i] = own
            w = wbuf[i] if own else -wbuf[i]
            dx = qx[i] - x
            k_xy, k_z, k_l = cell_terms(dx, dy, z, f if seen else 1.0, R, B, inv_one_b, inv_Bk, inv_s2, dpers_lam,
                                        dres_lam)
            w = w if seen else 0.0
            gx += w * k_xy * dx
            gy += w * k_xy * dy
            gz += w * k_z
            gl += w * k_l
    out = np.empty(4)
    out[0] = gx
    out[1] = gy
    out[2] = gz
    out[3] = gl
    return out


@njit(cache=True)
def _merge_best(best: np.ndarray, owner: np.ndarray, f: np.ndarray, by: int, bx: int, fy: int, fx: int,
               h: int, w: int, k: int) -> None:
    """best[by:by+h, bx:bx+w] = max(best, f[fy:fy+h, fx:fx+w]), owner = k where f is strictly larger."""
    for j in range(h):
        for i in range(w):
            v = f[fy + j, fx + i]
            if v > best[by + j, bx + i]:
                best[by + j, bx + i] = v
                owner[by + j, bx + i] = k


@njit(cache=True)
def _touching(mine: np.ndarray, owner: np.ndarray, inside: np.ndarray, count: int) -> np.ndarray:
    """(count,) bool: agent k owns a cell of Q that is 8-adjacent to a cell of `mine` (ny, nx)."""
    ny, nx = mine.shape
    out = np.zeros(count, dtype=np.bool_)
    for j in range(ny):
        for i in range(nx):
            k = owner[j, i]
            if k < 0 or mine[j, i] or out[k] or not inside[j, i]:
                continue  # (a neighbour found touching once needs no more of its cells)
            for dj in range(-1, 2):
                jj = j + dj
                if jj < 0 or jj >= ny:
                    continue
                for di in range(-1, 2):
                    ii = i + di
                    if 0 <= ii < nx and mine[jj, ii]:
                        out[k] = True
    return out


@njit(cache=True)
def _team_fields(states: np.ndarray, r: float, kappa: float, R: float, sigma: float, gx: np.ndarray,
                gy: np.ndarray, win: np.ndarray, off: np.ndarray, total: int) -> np.ndarray:
    """The fields of a whole team, each on its own window win[a] = (j0, j1, i0, i1), stored flat at
    off[a]."""
    out = np.zeros(total)
    for a in range(states.shape[0]):
        j0, j1, i0, i1 = win[a, 0], win[a, 1], win[a, 2], win[a, 3]
        if j1 <= j0 or i1 <= i0:
            continue
        block = field(states[a, 0], states[a, 1], states[a, 2], states[a, 3], r, kappa, R, sigma,
                      gx[i0:i1], gy[j0:j1])
        out[off[a]:off[a] + (j1 - j0) * (i1 - i0)] = block.ravel()
    return out


@njit(cache=True)
def _team_gradients(states: np.ndarray, r: float, kappa: float, R: float, sigma: float, gx: np.ndarray,
                   gy: np.ndarray, weight: np.ndarray, inside: np.ndarray, win: np.ndarray, off: np.ndarray,
                   flat: np.ndarray, nbr_ptr: np.ndarray, nbr_idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """What `local_coverage` computes, for every agent a from the fields of its neighbours
    nbr_idx[nbr_ptr[a]:nbr_ptr[a + 1]] (in that order): gradients (n, 4) and, aligned with nbr_idx,
    whether that neighbour's conic Voronoi cell touches a's. One compiled pass instead of a Python loop of
    small kernel calls: the per-call overhead, not the arithmetic, dominated with many agents."""
    n = states.shape[0]
    grads = np.zeros((n, 4))
    touch = np.zeros(nbr_idx.size, dtype=np.bool_)
    for a in range(n):
        j0, j1, i0, i1 = win[a, 0], win[a, 1], win[a, 2], win[a, 3]
        h, w = j1 - j0, i1 - i0
        if h <= 0 or w <= 0:
            continue
        f_own = flat[off[a]:off[a] + h * w].reshape(h, w)
        best = np.zeros((h, w))
        owner = np.full((h, w), -1, dtype=np.int64)
        for e in range(nbr_ptr[a], nbr_ptr[a + 1]):
            q = nbr_idx[e]
            qj0, qj1, qi0, qi1 = win[q, 0], win[q, 1], win[q, 2], win[q, 3]
            oj0, oj1 = max(j0, qj0), min(j1, qj1)
            oi0, oi1 = max(i0, qi0), min(i1, qi1)
            if oj1 <= oj0 or oi1 <= oi0:
                continue
            fq = flat[off[q]:off[q] + (qj1 - qj0) * (qi1 - qi0)].reshape(qj1 - qj0, qi1 - qi0)
            _merge_best(best, owner, fq, oj0 - j0, oi0 - i0, oj0 - qj0, oi0 - qi0, oj1 - oj0, oi1 - oi0,
                       e - nbr_ptr[a])
        mine = np.empty((h, w), dtype=np.bool_)
        g = gradient_pass(states[a, 0], states[a, 1], states[a, 2], states[a, 3], r, kappa, R, sigma, gx[i0:i1],
                     gy[j0:j1], weight[j0:j1, i0:i1], f_own, best, mine)
        for c in range(4):
            grads[a, c] = g[c]
        t = _touching(mine, owner, inside[j0:j1, i0:i1], nbr_ptr[a + 1] - nbr_ptr[a])
        for e in range(nbr_ptr[a + 1] - nbr_ptr[a]):
            touch[nbr_ptr[a] + e] = t[e]
    return grads, touch


class Cost(NamedTuple):
    """H = H_C - H_O [importance units]: coverage quality minus overlap loss."""

    H: float
    H_C: float
    H_O: float


@njit(cache=True)
def _cost_sums(weight: np.ndarray, win: np.ndarray, off: np.ndarray, flat: np.ndarray) -> tuple[float, float]:
    """(H_C, H_O) = (sum weight * best, sum weight * (total - best)) over the grid's cells of a team's fields
    on their windows (win[a] = (j0, j1, i0, i1), stored flat at off[a]; best and total: the largest and the
    sum of the fields at a cell), row by row in a fixed order (so H does not depend on threads), the cells
    no window covers skipped (they add 0). A row is cut where a window starts or ends, so that
    in each piece the same agents cover every cell: the cell's best and sum stay in registers (stores to
    a row buffer and loads of the fields behind them stalled the former loop by 2-3x, as the buffers'
    addresses fell)."""
    ny, nx = weight.shape
    n = win.shape[0]
    act = np.empty(n, dtype=np.int64)
    cuts = np.empty(2 * n, dtype=np.int64)
    base = np.empty(n, dtype=np.int64)
    h_c = 0.0
    h_o = 0.0
    for j in range(ny):
        m = 0
        for a in range(n):
            if win[a, 0] <= j < win[a, 1] and win[a, 2] < win[a, 3]:
                act[m] = a
                m += 1
        if m == 0:
            continue
        nc = 0
        for q in range(m):  # the window edges in this row, sorted (by insertion: a handful)
            for e in (win[act[q], 2], win[act[q], 3]):
                k = nc
                while k > 0 and cuts[k - 1] > e:
                    cuts[k] = cuts[k - 1]
                    k -= 1
                cuts[k] = e
                nc += 1
        r_c = 0.0
        r_o = 0.0
        for c in range(2 * m - 1):
            c0, c1 = cuts[c], cuts[c + 1]
            if c1 <= c0:
                continue
            k = 0
            for q in range(m):  # the agents covering [c0, c1), in order
                a = act[q]
                if win[a, 2] <= c0 and c1 <= win[a, 3]:
                    base[k] = off[a] + (j - win[a, 0]) * (win[a, 3] - win[a, 2]) - win[a, 2]
                    k += 1
            if k == 0:
                continue
            for i in range(c0, c1):
                b = 0.0
                t = 0.0
                for q in range(k):
                    v = flat[base[q] + i]
                    b = v if v > b else b
                    t += v
                w = weight[j, i]
                r_c += w * b
                r_o += w * (t - b)
        h_c += r_c
        h_o += r_o
    return h_c, h_o


class _Fields(NamedTuple):
    grid: Grid
    model: SensingModel
    states: np.ndarray
    win: np.ndarray
    off: np.ndarray
    flat: np.ndarray


# The fields of the last team pass (`team_local_coverage`), one entry: `coverage_cost` of the same states
# on the same grid reads them instead of computing them again (the offline simulator's log figures).
_last_fields: list[_Fields] = []


def _fields_of(states: np.ndarray, grid: Grid, model: SensingModel) -> _Fields:
    """The fields of a team (n, 4), each on its own window (`team_windows`), laid out flat."""
    win = team_windows(states, grid, model)
    sizes = (win[:, 1] - win[:, 0]).clip(0) * (win[:, 3] - win[:, 2]).clip(0)
    off = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64)
    m = model
    flat = _team_fields(states, m.r, m.kappa, m.R, m.sigma, grid.x, grid.y, win, off, int(sizes.sum()))
    return _Fields(grid, model, states.copy(), win, off, flat)


def coverage_cost(states: np.ndarray, grid: Grid, model: SensingModel) -> Cost:
    """H, H_C and H_O of a team. states: (n, 4) rows (x, y, z, lambda). The fields are those of the last
    team pass when it evaluated the same states on the same grid (the offline simulator's log figures),
    else computed here."""
    states = np.ascontiguousarray(states, dtype=float).reshape(-1, 4)
    memo = _last_fields[0] if _last_fields else None
    if not (memo is not None and memo.grid is grid and memo.model == model and memo.states.shape == states.shape
            and np.array_equal(memo.states, states)):
        memo = _fields_of(states, grid, model)
    h_c, h_o = _cost_sums(grid.weight, memo.win, memo.off, memo.flat)
    return Cost(h_c - h_o, h_c, h_o)


class LocalCoverage(NamedTuple):
    """What agent i learns about coverage from its own state and its neighbours' states.

    grad: (4,) dH/dp_i, eq. (13), before any gain or barrier.
    conic_neighbours: indices into `others` of the agents whose conic Voronoi cells (4) touch V_i
    (cells 8-adjacent on the grid), sorted.
    """

    grad: np.ndarray
    conic_neighbours: tuple[int, ...]


def agent_window(grid: Grid, p: np.ndarray, r: float) -> tuple[slice, slice]:
    """Cells of an agent's field of view (state p (4,)), with one cell of padding for adjacency at the
    rim: the window on which its field, gradient and conic-Voronoi cell are computed."""
    return grid.window(p[0], p[1], float(fov_radius(p[2], p[3], r)) + grid.res)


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
        return agent_window(self.grid, p, self.model.r)

    def field(self, p: np.ndarray) -> tuple[slice, slice, np.ndarray]:
        """f of the agent in state p (4,) on its window: (rows, cols, f (ny, nx))."""
        key = (float(p[0]), float(p[1]), float(p[2]), float(p[3]))
        hit = self._fields.get(key)
        if hit is None:  # the team pass's kernel for one agent (the same compiled code, the same numbers)
            st = np.array([key])
            win = team_windows(st, self.grid, self.model)
            j0, j1, i0, i1 = (int(v) for v in win[0])
            h, w = max(j1 - j0, 0), max(i1 - i0, 0)
            m = self.model
            flat = _team_fields(st, m.r, m.kappa, m.R, m.sigma, self.grid.x, self.grid.y, win,
                                np.zeros(1, dtype=np.int64), h * w)
            hit = (slice(j0, j1), slice(i0, i1), flat.reshape(h, w))
            self._fields[key] = hit
        return hit


def local_coverage(p_i: np.ndarray, others: np.ndarray, grid: Grid, model: SensingModel,
                   cache: FieldCache | None = None) -> LocalCoverage:
    """Agent i's gradient of H and its conic-Voronoi neighbours, from its own state p_i (4,) and the
    states of the other agents it knows of, others (m, 4).

    Only agents whose field of view reaches i's own can change the result; passing more is harmless.
    """
    p_i = np.ascontiguousarray(p_i, dtype=float).reshape(4)
    others = np.ascontiguousarray(others, dtype=float).reshape(-1, 4)
    if cache is None:
        cache = FieldCache(grid, model)
    # The team pass (`_team_gradients`) for agent i alone, on the fields of i and its neighbours: the same
    # compiled code as the whole team's, so the same numbers.
    blocks = [cache.field(p) for p in (p_i, *others)]
    win = np.array([[b[0].start, b[0].stop, b[1].start, b[1].stop] for b in blocks], dtype=np.int64)
    off = np.concatenate([[0], np.cumsum([b[2].size for b in blocks])[:-1]]).astype(np.int64)
    flat = np.concatenate([b[2].ravel() for b in blocks])
    m = len(others)
    grads, touch = _team_gradients(p_i[None], model.r, model.kappa, model.R, model.sigma, grid.x, grid.y,
                                   grid.weight, grid.inside, win, off, flat, np.array([0, m], dtype=np.int64),
                                   np.arange(1, m + 1, dtype=np.int64))
    return LocalCoverage(grads[0], tuple(int(k) for k in np.flatnonzero(touch)))


def team_windows(states: np.ndarray, grid: Grid, model: SensingModel) -> np.ndarray:
    """(n, 4) int rows (j0, j1, i0, i1): each agent's `agent_window`."""
    states = np.ascontiguousarray(states, dtype=float).reshape(-1, 4)
    ok, win = _team_windows(states, model.r, float(grid.x[0]), float(grid.y[0]), grid.res, grid.x.size,
                            grid.y.size)
    if not ok:  # the windows bound the compiled passes' indices: never from a NaN or an infinite radius
        raise ValueError(f"team_windows: a state or field-of-view radius is not finite: {states.tolist()}"[:500])
    return win


@njit(cache=True)
def _team_windows(states: np.ndarray, r: float, x0: float, y0: float, res: float, nx: int, ny: int
                  ) -> tuple[bool, np.ndarray]:
    """`team_windows` compiled: `Grid.window` of each agent's field of view plus a cell (the same
    arithmetic); (False, -) if a centre or a radius is not finite."""
    n = states.shape[0]
    win = np.zeros((n, 4), dtype=np.int64)
    for a in range(n):
        cx, cy = states[a, 0], states[a, 1]
        radius = r * states[a, 2] / states[a, 3] + res
        if not (math.isfinite(cx) and math.isfinite(cy) and math.isfinite(radius)):
            return False, win
        i0 = max(int(np.floor((cx - radius - x0) / res)), 0)
        i1 = min(int(np.ceil((cx + radius - x0) / res)) + 1, nx)
        j0 = max(int(np.floor((cy - radius - y0) / res)), 0)
        j1 = min(int(np.ceil((cy + radius - y0) / res)) + 1, ny)
        win[a, 0], win[a, 1], win[a, 2], win[a, 3] = j0, max(j1, j0), i0, max(i1, i0)
    return True, win


def team_local_coverage(states: np.ndarray, neighbours: list[np.ndarray], grid: Grid,
                        model: SensingModel) -> list[LocalCoverage]:
    """`local_coverage` for every agent of a team at once: agent a from the agents neighbours[a] (indices
    into states, in the order its controller lists them), computed for the whole team in one compiled
    pass; the offline simulator's fast path."""
    states = np.ascontiguousarray(states, dtype=float).reshape(-1, 4)
    n = len(states)
    fields = _fields_of(states, grid, model)
    _last_fields[:] = [fields]
    win, off, flat, m = fields.win, fields.off, fields.flat, model
    ptr = np.zeros(n + 1, dtype=np.int64)
    ptr[1:] = np.cumsum([len(nb) for nb in neighbours])
    idx = np.concatenate([np.asarray(nb, dtype=np.int64) for nb in neighbours]) if ptr[-1] else np.zeros(0, np.int64)
    grads, touch = _team_gradients(states, m.r, m.kappa, m.R, m.sigma, grid.x, grid.y, grid.weight,
                                          grid.inside, win, off, flat, ptr, idx)
    touched, bounds = touch.tolist(), ptr.tolist()
    return [LocalCoverage(grads[a], tuple(k for k, hit in enumerate(touched[bounds[a]:bounds[a + 1]]) if hit))
            for a in range(n)]


def coverage_gradients(states: np.ndarray, grid: Grid, model: SensingModel) -> np.ndarray:
    """dH/dp_i of every agent, shape (n, 4), each computed from the others' states."""
    states = np.asarray(states, dtype=float)
    idx = np.arange(len(states))
    return np.array([local_coverage(states[i], states[idx != i], grid, model).grad for i in idx])
