"""Compiled loops over grid cells for the hot path: f on a window, and eq. (13) on a window.

They compute exactly what `gcs.sensing.sensing_terms` and `integrate_gradient` compute with numpy (the
readable reference, which the tests hold these to), in one pass over the cells and without temporaries.
Compiled by numba on first use and cached on disk.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True)
def field(x: float, y: float, z: float, lam: float, r: float, kappa: float, R: float, sigma: float,
          qx: np.ndarray, qy: np.ndarray) -> np.ndarray:
    """f(p, q) on the block qy (ny,) x qx (nx,), shape (ny, nx); eq. (2), 0 outside the FOV.

    Every field the controllers compare comes from here (an agent's own and its neighbours'), so two
    agents with equal fields tie exactly (both count the cell as theirs) instead of by rounding."""
    ny, nx = qy.size, qx.size
    out = np.zeros((ny, nx))
    s = math.sqrt(lam * lam + r * r)
    B = lam / s
    Bk = B**kappa
    inv_one_b = 1.0 / (1.0 - B)
    delta2 = (r * z / lam) ** 2
    inv_two_s2 = 1.0 / (2.0 * sigma * sigma)
    z2 = z * z
    for j in range(ny):
        dy = qy[j] - y
        dy2 = dy * dy
        if dy2 > delta2:
            continue
        for i in range(nx):
            dx = qx[i] - x
            rho2 = dx * dx + dy2
            if rho2 > delta2:
                continue
            d = math.sqrt(rho2 + z2)
            e = d - R
            out[j, i] = (z / d - B) * inv_one_b * (Bk * math.exp(-(e * e) * inv_two_s2))
    return out


@njit(cache=True, fastmath=True)
def gradient(x: float, y: float, z: float, lam: float, r: float, kappa: float, R: float, sigma: float,
             qx: np.ndarray, qy: np.ndarray, weight: np.ndarray, f_own: np.ndarray, best_other: np.ndarray,
             mine: np.ndarray) -> np.ndarray:
    """Eq. (13) on a window: sum of +-weight * df/dp over the cells agent p sees, + where its f is at
    least best_other, - where another agent sees the cell better. Returns (4,); fills mine (ny, nx) with
    the cells of V_i (f > 0 and f >= best_other).

    f_own is the agent's own field on the window, from `field`: the cells are assigned by comparing values
    that all come from `field`, so equal fields tie exactly, and this loop may be compiled with fastmath.
    """
    ny, nx = qy.size, qx.size
    s = math.sqrt(lam * lam + r * r)
    B = lam / s
    inv_one_b = 1.0 / (1.0 - B)
    Bk = B**kappa
    Bk1 = B ** (kappa - 1.0)
    dB = r * r / (s * s * s)
    dpers_lam = dB * inv_one_b * inv_one_b
    dres_lam = kappa * Bk1 * dB
    inv_s2 = 1.0 / (sigma * sigma)
    inv_Bk = 1.0 / Bk
    gx = 0.0
    gy = 0.0
    gz = 0.0
    gl = 0.0
    for j in range(ny):
        dy = qy[j] - y
        for i in range(nx):
            f = f_own[j, i]
            if f <= 0.0:
                mine[j, i] = False
                continue
            w = weight[j, i]
            if f >= best_other[j, i]:
                mine[j, i] = True
            else:
                mine[j, i] = False
                w = -w
            dx = qx[i] - x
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
def merge_best(best: np.ndarray, owner: np.ndarray, f: np.ndarray, by: int, bx: int, fy: int, fx: int,
               h: int, w: int, k: int) -> None:
    """best[by:by+h, bx:bx+w] = max(best, f[fy:fy+h, fx:fx+w]), owner = k where f is strictly larger."""
    for j in range(h):
        for i in range(w):
            v = f[fy + j, fx + i]
            if v > best[by + j, bx + i]:
                best[by + j, bx + i] = v
                owner[by + j, bx + i] = k


@njit(cache=True)
def touching(mine: np.ndarray, owner: np.ndarray, inside: np.ndarray, count: int) -> np.ndarray:
    """(count,) bool: agent k owns a cell of Q that is 8-adjacent to a cell of `mine` (ny, nx)."""
    ny, nx = mine.shape
    out = np.zeros(count, dtype=np.bool_)
    for j in range(ny):
        for i in range(nx):
            k = owner[j, i]
            if k < 0 or mine[j, i] or not inside[j, i]:
                continue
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
def power_edges(c: np.ndarray, w: np.ndarray, pairs: np.ndarray, tol: float) -> np.ndarray:
    """(P,) bool: the power cells of pairs[p] = (a, b) share a segment longer than tol.

    Along the radical axis P(t) = P0 + t d of a and b, every other circle k needs
    pow_k - pow_a = alpha_k t + beta_k >= 0; the feasible t form an interval [lo, hi].
    """
    m = c.shape[0]
    out = np.zeros(pairs.shape[0], dtype=np.bool_)
    for p in range(pairs.shape[0]):
        a, b = pairs[p, 0], pairs[p, 1]
        nx, ny = c[b, 0] - c[a, 0], c[b, 1] - c[a, 1]
        nn = nx * nx + ny * ny
        if nn == 0.0:
            continue
        sqa = c[a, 0] ** 2 + c[a, 1] ** 2
        rhs = c[b, 0] ** 2 + c[b, 1] ** 2 - sqa - w[b] + w[a]
        p0x, p0y = nx * rhs / (2.0 * nn), ny * rhs / (2.0 * nn)
        inv = 1.0 / math.sqrt(nn)
        dx, dy = -ny * inv, nx * inv
        lo, hi = -np.inf, np.inf
        ok = True
        for k in range(m):
            if k == a or k == b:
                continue
            ex, ey = c[k, 0] - c[a, 0], c[k, 1] - c[a, 1]
            alpha = -2.0 * (dx * ex + dy * ey)
            beta = -2.0 * (p0x * ex + p0y * ey) + (c[k, 0] ** 2 + c[k, 1] ** 2 - sqa) - w[k] + w[a]
            if abs(alpha) <= 1e-15:
                if beta < -tol * (1.0 + abs(beta)):
                    ok = False
                    break
                continue
            t = -beta / alpha
            if alpha > 0:
                lo = max(lo, t)
            else:
                hi = min(hi, t)
            if hi - lo <= tol:
                ok = False
                break
        out[p] = ok and hi - lo > tol
    return out


@njit(cache=True)
def power_vertices(c: np.ndarray, w: np.ndarray, tris: np.ndarray) -> np.ndarray:
    """(T,) bool: the radical centre of tris[t] = (a, b, k) exists (centres not collinear) and no other
    circle has a smaller power there (it is a vertex of the power diagram)."""
    m = c.shape[0]
    out = np.zeros(tris.shape[0], dtype=np.bool_)
    for t in range(tris.shape[0]):
        a, b, k = tris[t, 0], tris[t, 1], tris[t, 2]
        m1x, m1y = 2.0 * (c[b, 0] - c[a, 0]), 2.0 * (c[b, 1] - c[a, 1])
        m2x, m2y = 2.0 * (c[k, 0] - c[a, 0]), 2.0 * (c[k, 1] - c[a, 1])
        det = m1x * m2y - m1y * m2x
        scale = max(abs(m1x), abs(m1y), abs(m2x), abs(m2y)) ** 2
        if abs(det) <= 1e-12 * scale:
            continue
        sqa = c[a, 0] ** 2 + c[a, 1] ** 2
        rb = c[b, 0] ** 2 + c[b, 1] ** 2 - sqa - w[b] + w[a]
        rk = c[k, 0] ** 2 + c[k, 1] ** 2 - sqa - w[k] + w[a]
        vx = (rb * m2y - m1y * rk) / det
        vy = (m1x * rk - rb * m2x) / det
        pa = (c[a, 0] - vx) ** 2 + (c[a, 1] - vy) ** 2 - w[a]
        limit = pa - 1e-9 * (1.0 + abs(pa))
        ok = True
        for q in range(m):
            if (c[q, 0] - vx) ** 2 + (c[q, 1] - vy) ** 2 - w[q] < limit:
                ok = False
                break
        out[t] = ok
    return out


@njit(cache=True)
def hole_barriers(p_i: np.ndarray, pj: np.ndarray, pk: np.ndarray, r: float, M: float
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """h_ijk (T,) and dh/dp_i (T, 4) for triangles (i, pj[t], pk[t]); ok (T,) False where the centres
    are collinear (no radical centre). What `gcs.barrier.h_ijk` computes, one triangle at a time."""
    T = pj.shape[0]
    h = np.zeros(T)
    grad = np.zeros((T, 4))
    ok = np.zeros(T, dtype=np.bool_)
    x, y, z, lam = p_i[0], p_i[1], p_i[2], p_i[3]
    di = r * z / lam
    for t in range(T):
        dj = r * pj[t, 2] / pj[t, 3]
        dk = r * pk[t, 2] / pk[t, 3]
        sq = x * x + y * y - di * di
        a_ij, b_ij = 2.0 * (pj[t, 0] - x), 2.0 * (pj[t, 1] - y)
        c_ij = sq - pj[t, 0] ** 2 - pj[t, 1] ** 2 + dj * dj
        a_ik, b_ik = 2.0 * (pk[t, 0] - x), 2.0 * (pk[t, 1] - y)
        c_ik = sq - pk[t, 0] ** 2 - pk[t, 1] ** 2 + dk * dk
        det = a_ij * b_ik - b_ij * a_ik
        scale = max(abs(a_ij), abs(b_ij), abs(a_ik), abs(b_ik), 1e-300) ** 2
        if abs(det) <= 1e-12 * scale:
            continue
        vx = (b_ij * c_ik - c_ij * b_ik) / det
        vy = (c_ij * a_ik - a_ij * c_ik) / det
        # dv/dp_i = -M^-1 [1, 1]^T row, row = d(C + A vx + B vy)/dp_i (the same for both axes).
        row0 = 2.0 * x - 2.0 * vx
        row1 = 2.0 * y - 2.0 * vy
        row2 = -2.0 * di * r / lam
        row3 = 2.0 * di * r * z / (lam * lam)
        ix = (b_ik - b_ij) / det
        iy = (a_ij - a_ik) / det
        rx, ry = vx - x, vy - y
        m = di - M
        h[t] = m * m - (rx * rx + ry * ry)
        # dh = 2 (Delta - M) dDelta - 2 rel . (dv - dc_i)
        s = rx * ix + ry * iy  # rel . M^-1 [1, 1]
        grad[t, 0] = 2.0 * s * row0 + 2.0 * rx
        grad[t, 1] = 2.0 * s * row1 + 2.0 * ry
        grad[t, 2] = 2.0 * m * (r / lam) + 2.0 * s * row2
        grad[t, 3] = 2.0 * m * (-r * z / (lam * lam)) + 2.0 * s * row3
        ok[t] = True
    return h, grad, ok


@njit(cache=True)
def refine(v0: np.ndarray, A: np.ndarray, lo: np.ndarray, hi: np.ndarray, v: np.ndarray, tol: float
           ) -> tuple[bool, np.ndarray]:
    """Exact minimiser of |v - v0|^2 over lo <= A v <= hi, guessed from an approximate one `v`: project v0
    onto the rows active at v (within tol); (True, point) if that point satisfies the KKT conditions."""
    k = A.shape[0]
    Av = A @ v
    at_lo = Av - lo <= tol
    at_hi = hi - Av <= tol
    act = np.flatnonzero(at_lo | at_hi)
    cand = v0.copy()
    if act.size:
        As = A[act]
        bs = np.where(at_lo[act], lo[act], hi[act])
        mu = np.linalg.lstsq(As @ As.T, As @ v0 - bs)[0]
        cand = v0 - As.T @ mu
        big = 1.0 + np.max(np.abs(mu))
        for q in range(act.size):
            r = act[q]
            if at_lo[r] and at_hi[r]:
                continue  # an equality row's multiplier may have either sign
            # Lower-bound rows need mu <= 0, upper-bound rows mu >= 0 (v = v0 + A^T y, y >= 0 on lower).
            if (-mu[q] if at_lo[r] else mu[q]) < -1e-9 * big:
                return False, cand
    Ac = A @ cand
    limit = 1e-10 if act.size else 1e-12
    for r in range(k):
        if lo[r] - Ac[r] > limit or Ac[r] - hi[r] > limit:
            return False, cand
    return True, cand


@njit(cache=True)
def team_fields(states: np.ndarray, r: float, kappa: float, R: float, sigma: float, gx: np.ndarray,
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
def team_gradients(states: np.ndarray, r: float, kappa: float, R: float, sigma: float, gx: np.ndarray,
                   gy: np.ndarray, weight: np.ndarray, inside: np.ndarray, win: np.ndarray, off: np.ndarray,
                   flat: np.ndarray, nbr_ptr: np.ndarray, nbr_idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """What `gcs.coverage.local_coverage` computes, for every agent a from the fields of its neighbours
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
            merge_best(best, owner, fq, oj0 - j0, oi0 - i0, oj0 - qj0, oi0 - qi0, oj1 - oj0, oi1 - oi0,
                       e - nbr_ptr[a])
        mine = np.empty((h, w), dtype=np.bool_)
        g = gradient(states[a, 0], states[a, 1], states[a, 2], states[a, 3], r, kappa, R, sigma, gx[i0:i1],
                     gy[j0:j1], weight[j0:j1, i0:i1], f_own, best, mine)
        for c in range(4):
            grads[a, c] = g[c]
        t = touching(mine, owner, inside[j0:j1, i0:i1], nbr_ptr[a + 1] - nbr_ptr[a])
        for e in range(nbr_ptr[a + 1] - nbr_ptr[a]):
            touch[nbr_ptr[a] + e] = t[e]
    return grads, touch
