"""Numpy references of the core, kept readable as the independent expectations the tests hold the compiled
product path to: f and df/dp_i (eq. 2 and the appendix) on a block of cells, eq. (13) on an agent's window,
and the hole barrier h_ijk (eqs. 22-24) with its gradient, one triangle at a time.

None of this runs in the product; `gcs.core` computes the same numbers with compiled loops.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from gcs.core.coverage import agent_window
from gcs.core.grid import Grid
from gcs.core.holes import ANG_TOL, AREA_TOL, LEN_TOL, TWO_PI, ExactHoles
from gcs.core.sensing import SensingModel

# ---- sensing, eq. (2) and the appendix -------------------------------------------------------------------


class SensingTerms(NamedTuple):
    """f on a block of cells and the pieces of its gradient.

    f: (ny, nx); dx: (nx,) = qx - x_i; dy: (ny,) = qy - y_i. The gradient is
    df/dx_i = k_xy * dx, df/dy_i = k_xy * dy, df/dz_i = k_z, df/dlambda_i = k_lam (each (ny, nx));
    k_* are None when the gradient was not asked for. All are 0 outside the field of view.
    """

    f: np.ndarray
    dx: np.ndarray
    dy: np.ndarray
    k_xy: np.ndarray | None
    k_z: np.ndarray | None
    k_lam: np.ndarray | None


def sensing_terms(p: np.ndarray, qx: np.ndarray, qy: np.ndarray, model: SensingModel,
                  gradient: bool = True) -> SensingTerms:
    """f(p_i, q) on the grid block qx (nx,) x qy (ny,) [m], and optionally its gradient pieces.

    f = f_pers * f_res inside the field of view, 0 outside, with B = lambda / sqrt(lambda^2 + r^2),
    f_pers = (z/d - B) / (1 - B), f_res = B^kappa exp(-(d - R)^2 / (2 sigma^2)), d = |q - p_i|.
    """
    x, y, z, lam = (float(v) for v in p)
    r, kappa, R, sigma = model.r, model.kappa, model.R, model.sigma
    dx = np.asarray(qx, dtype=float) - x
    dy = np.asarray(qy, dtype=float) - y
    rho2 = dy[:, None] ** 2 + dx[None, :] ** 2
    d2 = rho2 + z * z
    d = np.sqrt(d2)
    s = np.hypot(lam, r)
    B = lam / s
    delta2 = (r * z / lam) ** 2
    fov = rho2 <= delta2
    inv_d = 1.0 / d
    zd = z * inv_d
    one_minus_B = 1.0 - B
    f_pers = np.where(fov, (zd - B) / one_minus_B, 0.0)
    g = np.exp(-((d - R) ** 2) / (2.0 * sigma * sigma))
    Bk = B**kappa
    f_res = Bk * g
    f = f_pers * f_res
    if not gradient:
        return SensingTerms(f, dx, dy, None, None, None)
    inv_d3 = inv_d * inv_d * inv_d
    # d f_pers / d x_i = A (qx - x_i) with A = z / ((1 - B) d^3); d f_res / d x_i = C (qx - x_i)
    # with C = B^kappa g (d - R) / (sigma^2 d). Both vanish outside the FOV through the mask.
    A = np.where(fov, z * inv_d3 / one_minus_B, 0.0)
    C = f_res * (d - R) * inv_d / (sigma * sigma)
    k_xy = A * f_res + f_pers * C
    dpers_dz = np.where(fov, (inv_d - z * z * inv_d3) / one_minus_B, 0.0)
    k_z = dpers_dz * f_res - f_pers * C * z
    # dB/dlambda = r^2 / s^3; d f_pers/dB = (z/d - 1) / (1 - B)^2; d f_res/dB = kappa B^(kappa-1) g.
    dB = r * r / (s * s * s)
    dpers_dlam = np.where(fov, (zd - 1.0) * dB / (one_minus_B * one_minus_B), 0.0)
    dres_dlam = kappa * B ** (kappa - 1.0) * dB * g
    k_lam = dpers_dlam * f_res + f_pers * dres_dlam
    return SensingTerms(f, dx, dy, k_xy, k_z, k_lam)


def sensing(p: np.ndarray, qx: np.ndarray, qy: np.ndarray, model: SensingModel) -> np.ndarray:
    """f(p_i, q) on the block qx (nx,) x qy (ny,), shape (ny, nx), values in [0, 1]."""
    return sensing_terms(p, qx, qy, model, gradient=False).f


def sensing_gradient(p: np.ndarray, qx: np.ndarray, qy: np.ndarray, model: SensingModel) -> np.ndarray:
    """df/dp_i on the block, shape (4, ny, nx): d/dx_i, d/dy_i, d/dz_i, d/dlambda_i."""
    t = sensing_terms(p, qx, qy, model)
    assert t.k_xy is not None and t.k_z is not None and t.k_lam is not None
    return np.stack([t.k_xy * t.dx[None, :], t.k_xy * t.dy[:, None], t.k_z, t.k_lam])


def integrate_gradient(t: SensingTerms, weight: np.ndarray) -> np.ndarray:
    """sum over cells of weight * df/dp_i, shape (4,). weight: (ny, nx), e.g. +-phi * cell area."""
    assert t.k_xy is not None and t.k_z is not None and t.k_lam is not None
    wk = weight * t.k_xy
    return np.array([wk.sum(axis=0) @ t.dx, wk.sum(axis=1) @ t.dy,
                     np.vdot(weight, t.k_z), np.vdot(weight, t.k_lam)])


# ---- eq. (13) on an agent's window ----------------------------------------------------------------------


def local_gradient_reference(p_i: np.ndarray, others: np.ndarray, grid: Grid, model: SensingModel) -> np.ndarray:
    """dH/dp_i (4,) by eq. (13) with the numpy reference of f and df (sensing_terms), on i's window:
    what `gcs.core.coverage.local_coverage` computes with compiled loops, kept readable for tests and reviews."""
    p_i = np.asarray(p_i, dtype=float)
    sy, sx = agent_window(grid, p_i, model.r)
    t = sensing_terms(p_i, grid.x[sx], grid.y[sy], model)
    best_other = np.zeros_like(t.f)
    for p in np.asarray(others, dtype=float).reshape(-1, 4):
        np.maximum(best_other, sensing(p, grid.x[sx], grid.y[sy], model), out=best_other)
    weight = grid.weight[sy, sx]
    seen = t.f > 0
    signed = np.where(seen & (t.f >= best_other), weight, np.where(seen, -weight, 0.0))
    return integrate_gradient(t, signed)


# ---- the hole barrier, eqs. (22)-(24) ---------------------------------------------------------------------


def power(point: np.ndarray, centre: np.ndarray, radius: np.ndarray | float) -> np.ndarray:
    """Power of `point` (..., 2) with respect to the circle (centre (..., 2), radius): |P - c|^2 - rad^2."""
    diff = np.asarray(point) - np.asarray(centre)
    return np.sum(diff * diff, axis=-1) - np.asarray(radius) ** 2


def radical_axis(ci: np.ndarray, di: float, cj: np.ndarray, dj: float) -> tuple[float, float, float]:
    """(A_ij, B_ij, C_ij) of the radical axis A x + B y + C = 0 of circles (ci, di) and (cj, dj), eq. (22)
    with the corrected C_ij (radii squared)."""
    return (2.0 * (cj[0] - ci[0]), 2.0 * (cj[1] - ci[1]),
            ci[0] ** 2 - cj[0] ** 2 + ci[1] ** 2 - cj[1] ** 2 - di**2 + dj**2)


def radical_center(p_i: np.ndarray, p_j: np.ndarray, p_k: np.ndarray, r: float) -> np.ndarray:
    """v_ijk (2,) [m]: the point with equal power to the three fields of view, eq. (23).

    Raises ValueError when two centres coincide or the three are collinear (Assumption 2 fails).
    """
    v, _ = _center_and_jacobian(np.asarray(p_i, float), np.asarray(p_j, float), np.asarray(p_k, float), r)
    return v


def _center_and_jacobian(p_i: np.ndarray, p_j: np.ndarray, p_k: np.ndarray,
                         r: float) -> tuple[np.ndarray, np.ndarray]:
    """v_ijk (2,) and dv/dp_i (2, 4), from M v = -c with M = [[A_ij, B_ij], [A_ik, B_ik]]."""
    di, dj, dk = (r * p[2] / p[3] for p in (p_i, p_j, p_k))
    a_ij, b_ij, c_ij = radical_axis(p_i, di, p_j, dj)
    a_ik, b_ik, c_ik = radical_axis(p_i, di, p_k, dk)
    det = a_ij * b_ik - b_ij * a_ik
    scale = max(abs(a_ij), abs(b_ij), abs(a_ik), abs(b_ik), 1e-300) ** 2
    if abs(det) <= 1e-12 * scale:
        raise ValueError("radical centre undefined: the three field-of-view centres are collinear or coincide")
    v = np.array([(b_ij * c_ik - c_ij * b_ik) / det, (c_ij * a_ik - a_ij * c_ik) / det])
    # Differentiate M v = -c in p_i, M = [[A_ij, B_ij], [A_ik, B_ik]]: dM v + M dv = -dc, so
    # dv = -M^-1 (dc + dM v). Both rows of dc + dM v are the same: C_ij and C_ik depend on p_i alike,
    # and dA/dx_i = dB/dy_i = -2 in both rows.
    x, y, z, lam = p_i
    row = np.array([2 * x - 2 * v[0], 2 * y - 2 * v[1], -2 * di * r / lam, 2 * di * r * z / lam**2])
    inv_col = np.array([b_ik - b_ij, a_ij - a_ik]) / det  # M^-1 @ [1, 1]
    dv = -np.outer(inv_col, row)
    return v, dv


class Barrier(NamedTuple):
    """h_ijk [m^2] and its gradient dh/dp_i (4,) [m^2 per unit of (x, y, z, lambda)]; v: radical centre."""

    h: float
    grad: np.ndarray
    v: np.ndarray


def h_ijk(p_i: np.ndarray, p_j: np.ndarray, p_k: np.ndarray, r: float, M: float) -> Barrier:
    """h_ijk = (Delta_i - M)^2 - |v_ijk - c_i|^2, eq. (24), and its analytic gradient in p_i.

    Positive when the radical centre lies more than M inside agent i's field of view.
    """
    p_i, p_j, p_k = (np.asarray(p, float) for p in (p_i, p_j, p_k))
    v, dv = _center_and_jacobian(p_i, p_j, p_k, r)
    delta = r * p_i[2] / p_i[3]
    ddelta = np.array([0.0, 0.0, r / p_i[3], -r * p_i[2] / p_i[3] ** 2])
    rel = v - p_i[:2]
    drel = dv - np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])
    h = (delta - M) ** 2 - float(rel @ rel)
    grad = 2.0 * (delta - M) * ddelta - 2.0 * rel @ drel
    return Barrier(float(h), grad, v)


# ---- the exact hole detector (Definition 1), numpy ---------------------------------------------------------
# `gcs.core.holes.exact_holes` before it was compiled with numba, kept as the expectation the compiled one is
# held to, bit for bit (tests/test_core_holes.py). The algorithm and its tolerances are described in the
# docstring of gcs/core/holes.py.


def _no_holes() -> ExactHoles:
    return ExactHoles(0, 0.0, (), np.zeros((0, 2)))


def _exposed_arcs(c: np.ndarray, r: np.ndarray, tol: float) -> tuple[list[int], list[float], list[float],
                                                                      list[int], list[int]]:
    """The boundary of the union of the disks (c, r) as arcs (circle, theta0, theta1 > theta0, exits,
    enters): the arc starts where its circle leaves disk `exits` and ends where it enters disk `enters`
    (-1 for a whole circle). Disks inside others must have been removed."""
    n = r.size
    dx = c[None, :, 0] - c[:, None, 0]
    dy = c[None, :, 1] - c[:, None, 1]
    d = np.hypot(dx, dy)
    rsum = r[:, None] + r[None, :]
    meet = d <= rsum + tol
    np.fill_diagonal(meet, False)
    ii, jj = np.nonzero(meet)
    dd = d[ii, jj]
    ri, rj = r[ii], r[jj]
    # Half-chord by Heron's formula with the differences formed directly (stable near tangency); a pair
    # apart by at most the tolerance gets a covered interval of length 0 (h = 0, a = r_i > 0): a tangency.
    gap = np.maximum(rsum[ii, jj] - dd, 0.0)
    prod = (dd + ri + rj) * gap * (dd - ri + rj) * (dd + ri - rj)
    h = np.sqrt(np.maximum(prod, 0.0)) / (2.0 * dd)
    a = (dd * dd + ri * ri - rj * rj) / (2.0 * dd)
    alpha = np.arctan2(h, a)
    theta = np.arctan2(dy[ii, jj], dx[ii, jj])
    start = np.mod(theta - alpha, TWO_PI)
    end = start + 2.0 * alpha

    circ: list[int] = []
    th0: list[float] = []
    th1: list[float] = []
    exits: list[int] = []
    enters: list[int] = []
    order = np.lexsort((start, ii))
    bounds = np.searchsorted(ii[order], np.arange(n + 1))
    s_all, e_all, j_all = start[order].tolist(), end[order].tolist(), jj[order].tolist()
    for i in range(n):
        lo, hi = int(bounds[i]), int(bounds[i + 1])
        if lo == hi:
            circ.append(i)
            th0.append(0.0)
            th1.append(TWO_PI)
            exits.append(-1)
            enters.append(-1)
            continue
        # Covered intervals merged: [from, to], the disk entered at `from`, the disk left at `to`.
        lo_a: list[float] = []
        hi_a: list[float] = []
        into: list[int] = []
        out: list[int] = []
        for k in range(lo, hi):
            s, e, j = s_all[k], e_all[k], j_all[k]
            if lo_a and s <= hi_a[-1] + ANG_TOL:
                if e > hi_a[-1]:
                    hi_a[-1], out[-1] = e, j
            else:
                lo_a.append(s)
                hi_a.append(e)
                into.append(j)
                out.append(j)
        # Close the circle: the last interval may run past 2 pi over the first ones.
        while len(lo_a) > 1 and hi_a[-1] >= lo_a[0] + TWO_PI - ANG_TOL:
            e, j = hi_a.pop(0) + TWO_PI, out.pop(0)
            lo_a.pop(0)
            into.pop(0)
            if e > hi_a[-1]:
                hi_a[-1], out[-1] = e, j
        if hi_a[-1] - lo_a[-1] >= TWO_PI - ANG_TOL:
            continue  # the whole circle is covered by the other disks
        m = len(lo_a)
        for k in range(m):
            circ.append(i)
            th0.append(hi_a[k])
            th1.append(lo_a[(k + 1) % m] + (TWO_PI if k == m - 1 else 0.0))
            exits.append(out[k])
            enters.append(into[(k + 1) % m])
    return circ, th0, th1, exits, enters


def _chain(circ: list[int], exits: list[int], enters: list[int], p_start: np.ndarray,
           p_end: np.ndarray) -> np.ndarray:
    """next[a]: the arc that follows arc a on the boundary of the union."""
    count = len(circ)
    nxt = np.full(count, -1, dtype=np.int64)
    starts = {(circ[a], exits[a]): a for a in range(count) if exits[a] >= 0}
    used = np.zeros(count, dtype=bool)
    for a in range(count):
        if enters[a] < 0:
            nxt[a] = a
            used[a] = True
            continue
        b = starts.get((enters[a], circ[a]))
        if b is not None and not used[b]:
            nxt[a] = b
            used[b] = True
    loose = np.flatnonzero(nxt < 0)
    if loose.size:  # degenerate vertices (within the tolerances): join the nearest free starts
        free = np.flatnonzero(~used)
        dist = np.linalg.norm(p_end[loose][:, None, :] - p_start[free][None, :, :], axis=2)
        for _ in range(loose.size):
            ka, kb = np.unravel_index(int(np.argmin(dist)), dist.shape)
            nxt[loose[ka]] = free[kb]
            dist[ka, :] = np.inf
            dist[:, kb] = np.inf
    return nxt


def _winding(px: float, py: float, arcs: np.ndarray, c: np.ndarray, r: np.ndarray) -> int:
    """Winding number about (px, py) of the closed chain of arcs (rows circle, theta0, theta1)."""
    i = arcs[:, 0].astype(np.int64)
    t0, t1 = arcs[:, 1], arcs[:, 2]
    cx, cy, rr = c[i, 0], c[i, 1], r[i]
    a0 = np.arctan2(cy + rr * np.sin(t0) - py, cx + rr * np.cos(t0) - px)
    a1 = np.arctan2(cy + rr * np.sin(t1) - py, cx + rr * np.cos(t1) - px)
    inside = np.hypot(px - cx, py - cy) < rr
    # Seen from inside its disk, the direction to a point running ccw on the circle turns ccw,
    # monotonically, by 2 pi per turn; from outside it swings by less than pi.
    turn = np.where(inside, np.mod(a1 - a0, TWO_PI), np.mod(a1 - a0 + math.pi, TWO_PI) - math.pi)
    turn = np.where(t1 - t0 >= TWO_PI - ANG_TOL, np.where(inside, TWO_PI, 0.0), turn)
    return round(float(turn.sum()) / TWO_PI)


def exact_holes_reference(centres: np.ndarray, radii: np.ndarray, polygon: np.ndarray) -> ExactHoles:
    """`gcs.core.holes.exact_holes` as it was in numpy (before it was compiled), unchanged: holes of the
    union of the closed disks (centres (n, 2) [m], radii (n,) [m]) in the convex polygon Q (V, 2) [m] (either
    orientation), after Definition 1. Disks with a radius <= 0 are ignored; non-finite input raises
    ValueError."""
    c = np.asarray(centres, float).reshape(-1, 2)
    r = np.asarray(radii, float).reshape(-1)
    poly = np.asarray(polygon, float).reshape(-1, 2)
    if c.shape[0] != r.size:
        raise ValueError(f"{c.shape[0]} centres but {r.size} radii")
    if not (np.all(np.isfinite(c)) and np.all(np.isfinite(r)) and np.all(np.isfinite(poly))):
        raise ValueError("centres, radii and polygon must be finite")
    if poly.shape[0] < 3:
        raise ValueError("the polygon needs at least 3 vertices")
    keep = r > 0
    c, r = c[keep], r[keep]
    if r.size < 3:
        return _no_holes()  # a hole needs a cycle of at least three disks
    origin = c.mean(axis=0)
    c = c - origin
    poly = poly - origin
    scale = max(float(np.abs(c).max()), float(r.max()), float(np.abs(poly).max()))
    tol = LEN_TOL * scale
    area_tol = AREA_TOL * scale * scale

    # Drop the disks inside another one (of coincident disks, keep the first).
    d = np.hypot(c[:, None, 0] - c[None, :, 0], c[:, None, 1] - c[None, :, 1])
    inside = d + r[:, None] <= r[None, :] + tol
    np.fill_diagonal(inside, False)
    idx = np.arange(r.size)
    drop = np.any(inside & (~inside.T | (idx[None, :] < idx[:, None])), axis=1)
    c, r = c[~drop], r[~drop]
    if r.size < 3:
        return _no_holes()

    circ, th0, th1, exits, enters = _exposed_arcs(c, r, tol)
    if not circ:
        return _no_holes()
    ci = np.asarray(circ, dtype=np.int64)
    t0, t1 = np.asarray(th0), np.asarray(th1)
    cx, cy, rr = c[ci, 0], c[ci, 1], r[ci]
    s0, k0, s1, k1 = np.sin(t0), np.cos(t0), np.sin(t1), np.cos(t1)
    p_start = np.column_stack([cx + rr * k0, cy + rr * s0])
    p_end = np.column_stack([cx + rr * k1, cy + rr * s1])
    nxt = _chain(circ, exits, enters, p_start, p_end)

    # Least signed distance of each arc to Q's edge lines (positive inside Q).
    ccw = poly if _signed_area(poly) > 0 else poly[::-1]
    edge = np.roll(ccw, -1, axis=0) - ccw
    normal = np.column_stack([-edge[:, 1], edge[:, 0]]) / np.hypot(edge[:, 0], edge[:, 1])[:, None]
    offset = np.einsum("ij,ij->i", normal, ccw)
    tn = np.arctan2(normal[:, 1], normal[:, 0])
    centre_dist = cx[:, None] * normal[None, :, 0] + cy[:, None] * normal[None, :, 1] - offset[None, :]
    reach = np.mod(tn[None, :] + math.pi - t0[:, None], TWO_PI) <= (t1 - t0)[:, None]
    least_cos = np.where(reach, -1.0, np.minimum(np.cos(t0[:, None] - tn[None, :]), np.cos(t1[:, None] - tn[None, :])))
    arc_clear = np.min(centre_dist + rr[:, None] * least_cos, axis=1) > tol

    # The cycles: cycle_of[a] for every arc; `order` lists the arcs cycle by cycle from `first`.
    cycle_of = np.full(ci.size, -1, dtype=np.int64)
    n_cyc = 0
    for a0 in range(ci.size):
        if cycle_of[a0] >= 0:
            continue
        a = a0
        while cycle_of[a] < 0:
            cycle_of[a] = n_cyc
            a = int(nxt[a])
        n_cyc += 1
    order = np.argsort(cycle_of, kind="stable")
    first = np.searchsorted(cycle_of[order], np.arange(n_cyc))
    stop = np.append(first[1:], ci.size)
    # Green's theorem: 1/2 closed integral of (x - o) x dx, per arc plus the chord (normally of length 0)
    # from its end to the next arc's start, about an origin o on each cycle (its first arc's start),
    # so that a small cycle's area is as accurate as its size allows.
    # sin t1 - sin t0 and cos t1 - cos t0 as products, exact relative to a short arc's angle.
    o = p_start[order[first]][cycle_of]
    ox, oy = cx - o[:, 0], cy - o[:, 1]
    half = np.sin(0.5 * (t1 - t0))
    mid = 0.5 * (t0 + t1)
    arc_area = 0.5 * (2.0 * rr * half * (ox * np.cos(mid) + oy * np.sin(mid)) + rr * rr * (t1 - t0))
    e, q = p_end - o, p_start[nxt] - o
    arc_area += 0.5 * (e[:, 0] * q[:, 1] - e[:, 1] * q[:, 0])
    areas = np.add.reduceat(arc_area[order], first)
    clear = np.logical_and.reduceat(arc_clear[order], first)
    holes = np.flatnonzero((areas < -area_tol) & clear)
    if not holes.size:
        return _no_holes()

    # Islands: the counter-clockwise cycles inside a hole, each subtracted from its innermost hole.
    # A cycle's probe is the middle of its longest arc; a box around its circles filters the winding tests.
    span = (t1 - t0) * rr
    by_span = np.lexsort((span, cycle_of))
    longest = by_span[stop - 1]  # the last, longest, arc of each cycle
    tm = 0.5 * (t0[longest] + t1[longest])
    probe = np.column_stack([cx[longest] + rr[longest] * np.cos(tm), cy[longest] + rr[longest] * np.sin(tm)])
    box = np.column_stack([np.minimum.reduceat((cx - rr)[order], first), np.maximum.reduceat((cx + rr)[order], first),
                           np.minimum.reduceat((cy - rr)[order], first), np.maximum.reduceat((cy + rr)[order], first)])
    box = box[holes]
    in_box = ((probe[:, None, 0] > box[None, :, 0]) & (probe[:, None, 0] < box[None, :, 1])
              & (probe[:, None, 1] > box[None, :, 2]) & (probe[:, None, 1] < box[None, :, 3]))
    table = np.column_stack([ci, t0, t1]).astype(float)[order]

    def encloses(h: int, k: int) -> bool:
        """Hole number h (in `holes`) encloses cycle k."""
        g = holes[h]
        return bool(in_box[k, h]) and _winding(probe[k, 0], probe[k, 1], table[first[g]:stop[g]], c, r) != 0

    hole_area = -areas[holes]
    for k in np.flatnonzero(areas > area_tol).tolist():
        around = [h for h in np.flatnonzero(in_box[k]).tolist() if encloses(h, k)]
        if len(around) > 1:  # nested holes: the innermost is enclosed by all the others
            around = [max(around, key=lambda h: sum(encloses(g, int(holes[h])) for g in around if g != h))]
        if around:
            hole_area[around[0]] -= areas[k]

    keep = hole_area > area_tol
    if not np.any(keep):
        return _no_holes()
    rank = np.argsort(-hole_area[keep], kind="stable")
    sizes = hole_area[keep][rank]
    points = _points_in_holes(longest[holes[keep][rank]], ci, t0, t1, c, r) + origin
    return ExactHoles(int(sizes.size), float(sizes.sum()), tuple(float(v) for v in sizes), points)


def _signed_area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _points_in_holes(arcs: np.ndarray, ci: np.ndarray, t0: np.ndarray, t1: np.ndarray, c: np.ndarray,
                     r: np.ndarray) -> np.ndarray:
    """(len(arcs), 2): for each arc of a hole's boundary a point of that hole, just outside the arc's
    middle on a radial segment that no other disk reaches (the step halves until none does)."""
    i = ci[arcs]
    tm = 0.5 * (t0[arcs] + t1[arcs])
    u = np.column_stack([np.cos(tm), np.sin(tm)])
    foot = c[i] + r[i, None] * u
    step = 0.01 * r[i]
    points: np.ndarray = foot.copy()
    todo = np.arange(arcs.size)
    for _ in range(60):
        if not todo.size:
            break
        rel = c[None, :, :] - foot[todo, None, :]
        s = np.clip(np.einsum("hkd,hd->hk", rel, u[todo]), 0.0, step[todo, None])
        near = np.hypot(rel[..., 0] - s * u[todo, None, 0], rel[..., 1] - s * u[todo, None, 1])
        near[np.arange(todo.size), i[todo]] = np.inf
        ok = np.all(near > r[None, :], axis=1)
        points[todo[ok]] = foot[todo[ok]] + step[todo[ok], None] * u[todo[ok]]
        todo = todo[~ok]
        step[todo] *= 0.5
    return points
