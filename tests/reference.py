"""Numpy references of the core, kept readable as the independent expectations the tests hold the compiled
product path to: the grid of Q (cell centres, density, weights) from the polygon, f and df/dp_i (eq. 2 and
the appendix) on a block of cells, eq. (13) over the whole grid, the hole barrier h_ijk (eqs. 22-24) with
its gradient, one triangle at a time, and the holes of Definition 1 (the nerve of the disks and a fine
raster, with tolerances of their own).

None of this runs in the product, and none of it calls the product: from `gcs` it takes only the plain
records `Grid` and `SensingModel` (frozen dataclasses of arrays and floats). No window, tolerance or
grid of the product is used, so a change of the product's arithmetic shows as a difference.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from scipy import ndimage

from gcs.core.grid import Grid
from gcs.core.sensing import SensingModel

# ---- the grid of Q, eq. (26) -----------------------------------------------------------------------------


def grid_reference(polygon: np.ndarray, res: float, base: float,
                   gaussians: list[tuple[float, np.ndarray, np.ndarray]]) -> Grid:
    """The cells of side `res` [m] tiling Q's bounding box from its lower-left corner, as the plain `Grid`
    record: enough columns and rows that the last cell reaches the box's far side (k cells cover a side of
    length L when k res >= L; a side that is a whole number of cells gets exactly that number); a cell
    belongs to Q when its centre lies in the closed convex polygon (either orientation); phi = base +
    sum K exp(-d^T Sigma^-1 d / 2) by solving Sigma y = d; weight = phi res^2 in Q, 0 outside."""
    poly = np.asarray(polygon, dtype=float).reshape(-1, 2)
    x_lo, y_lo = poly[:, 0].min(), poly[:, 1].min()
    width, height = poly[:, 0].max() - x_lo, poly[:, 1].max() - y_lo

    def cells(length: float) -> int:
        k = max(1, round(length / res))
        while k * res < length * (1 - 1e-12):
            k += 1
        while k > 1 and (k - 1) * res >= length * (1 - 1e-12):
            k -= 1
        return k

    x = x_lo + res * (0.5 + np.arange(cells(width)))
    y = y_lo + res * (0.5 + np.arange(cells(height)))
    X, Y = np.meshgrid(x, y)
    inside = signed_distance_to_polygon(X, Y, poly) >= -1e-12 * max(width, height)
    phi = np.full(X.shape, float(base))
    for k, mu, cov in gaussians:
        d = np.stack([X - mu[0], Y - mu[1]], axis=-1)
        y_ = np.linalg.solve(np.asarray(cov, float), d.reshape(-1, 2).T).T.reshape(d.shape)
        phi = phi + k * np.exp(-0.5 * np.sum(d * y_, axis=-1))
    weight = np.where(inside, phi * res * res, 0.0)
    return Grid(x=x, y=y, res=float(res), inside=inside, phi=phi, weight=weight)


def signed_distance_to_polygon(X: np.ndarray, Y: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Least signed distance [m] of the points (X, Y) to the edge lines of the convex polygon (V, 2),
    positive inside, either orientation; an edge of length 0 is skipped."""
    poly = np.asarray(polygon, dtype=float).reshape(-1, 2)
    x, y = poly[:, 0], poly[:, 1]
    orient = 1.0 if np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y) > 0 else -1.0
    out = np.full(np.broadcast(X, Y).shape, np.inf)
    for a, b in zip(poly, np.roll(poly, -1, axis=0), strict=True):
        e = b - a
        n = math.hypot(e[0], e[1])
        if n == 0.0:
            continue
        out = np.minimum(out, orient * (e[0] * (Y - a[1]) - e[1] * (X - a[0])) / n)
    return out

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
    """dH/dp_i (4,) by eq. (13) with the numpy reference of f and df (sensing_terms), over every cell of the
    grid (no window: f and df vanish outside the field of view by their own mask): what
    `gcs.core.coverage.local_coverage` computes on i's window with compiled loops."""
    p_i = np.asarray(p_i, dtype=float)
    t = sensing_terms(p_i, grid.x, grid.y, model)
    best_other = np.zeros_like(t.f)
    for p in np.asarray(others, dtype=float).reshape(-1, 4):
        np.maximum(best_other, sensing(p, grid.x, grid.y, model), out=best_other)
    weight = grid.weight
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


# ---- the holes of Definition 1 -----------------------------------------------------------------------------
# Two methods that share nothing with gcs/core/holes.py (which walks the arcs of the union's boundary):
# - the nerve of the closed disks (Cech complex: a vertex per disk, an edge per pair that meets, a triangle
#   per triple with a common point). By the nerve theorem the union has its homotopy type, so its first
#   Betti number (over GF(2)) is the number of bounded components of the plane outside the union: exact,
#   up to the decisions "these two (three) disks meet", each made with a margin of its own;
# - a fine raster of pixel centres h apart, uncovered pixels joined 4-wise, for where the holes lie (in Q,
#   or cut by its edges) and their areas, trusted only when its count of bounded components is the nerve's.
# A configuration within the margins of either is `Undecided`: the tests skip it and count what they compared.

TOUCH = 1e-13  # relative to the scene size: two (three) disks closer than this meet (rounding of tangency)
APART = 1e-8  # relative to the scene size: disks apart by more than this are apart; between: Undecided


class Undecided(ValueError):
    """The configuration lies within the reference's margins: it cannot tell the answer."""


class HolesReference(NamedTuple):
    """count: holes of Definition 1; areas: each hole's area [m^2] on the raster (largest first) and
    area_tol: each one's bound (pixels on its rim times h^2), both None when the nerve alone decided (every
    disk well inside Q, so that every bounded gap is in Q); label, h, x0, y0: the raster's labels of the
    holes (0 elsewhere) and its pixel size and first pixel centre, or None."""

    count: int
    areas: tuple[float, ...] | None
    area_tol: tuple[float, ...] | None
    label: np.ndarray | None
    h: float
    x0: float
    y0: float


def _decide(value: float, scale: float) -> bool:
    """value <= 0 (they meet) with the margins TOUCH and APART; Undecided between."""
    if value <= TOUCH * scale:
        return True
    if value > APART * scale:
        return False
    raise Undecided(f"a gap of {value:.3g} m at scene size {scale:.3g} m")


def _triple_depth(c: np.ndarray, r: np.ndarray) -> float:
    """min over candidate points p of max_i (|p - c_i| - r_i), for three disks: <= 0 when they share a
    point. The candidates are the centres, the crossings of each two circles and, for two circles that do
    not cross, the points of each on the line of their centres (where the shared region is born)."""
    cand = [c[0], c[1], c[2]]
    for a, b in ((0, 1), (0, 2), (1, 2)):
        d = c[b] - c[a]
        dist = math.hypot(d[0], d[1])
        if dist == 0.0:
            continue
        u = d / dist
        along = (dist * dist + r[a] ** 2 - r[b] ** 2) / (2.0 * dist)
        half2 = r[a] ** 2 - along * along
        if half2 >= 0.0:
            w = math.sqrt(half2) * np.array([-u[1], u[0]])
            cand += [c[a] + along * u + w, c[a] + along * u - w]
        cand += [c[a] + r[a] * u, c[a] - r[a] * u, c[b] - r[b] * u, c[b] + r[b] * u]
    p = np.array(cand)
    gaps = np.hypot(p[:, None, 0] - c[None, :, 0], p[:, None, 1] - c[None, :, 1]) - r[None, :]
    return float(gaps.max(axis=1).min())


def nerve_betti1(centres: np.ndarray, radii: np.ndarray) -> int:
    """The number of bounded components of the plane outside the union of the closed disks (centres (n, 2),
    radii (n,) [m]; radii <= 0 ignored): b1 of the nerve, E - V + C - rank(boundary of the triangles)."""
    c = np.asarray(centres, float).reshape(-1, 2)
    r = np.asarray(radii, float).reshape(-1)
    keep = r > 0
    c, r = c[keep], r[keep]
    n = r.size
    if n < 3:
        return 0
    scale = float(np.abs(c).max() + r.max())
    d = np.hypot(c[:, None, 0] - c[None, :, 0], c[:, None, 1] - c[None, :, 1])
    edge: dict[tuple[int, int], int] = {}
    adj: list[set[int]] = [set() for _ in range(n)]
    for i in range(n):
        for j in range(i + 1, n):
            if d[i, j] - r[i] - r[j] > APART * scale:
                continue
            if _decide(d[i, j] - r[i] - r[j], scale):
                edge[(i, j)] = len(edge)
                adj[i].add(j)
                adj[j].add(i)
    # Components of the graph (union-find).
    parent = list(range(n))

    def root(a: int) -> int:
        while parent[a] != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    for i, j in edge:
        parent[root(i)] = root(j)
    components = len({root(i) for i in range(n)})
    # Triangles: rows of GF(2) bits over the edges, reduced to find the rank.
    pivots: dict[int, int] = {}
    for (i, j), e_ij in edge.items():
        for k in adj[i] & adj[j]:
            if k <= j:
                continue
            if not _decide(_triple_depth(c[[i, j, k]], r[[i, j, k]]), scale):
                continue
            row = (1 << e_ij) | (1 << edge[(i, k)]) | (1 << edge[(j, k)])
            while row:
                top = row.bit_length() - 1
                if top not in pivots:
                    pivots[top] = row
                    break
                row ^= pivots[top]
    return len(edge) - n + components - len(pivots)


def holes_reference(centres: np.ndarray, radii: np.ndarray, polygon: np.ndarray,
                    pixels: float = 4e5) -> HolesReference:
    """The holes of Definition 1 of the union of the closed disks (centres (n, 2), radii (n,) [m], radii
    <= 0 ignored) in the convex polygon Q (V, 2) [m], either orientation: the bounded gaps of the union that
    lie in Q and do not reach its edges. Raises Undecided where the margins cannot tell (module comment).

    When every disk lies inside Q by more than the margin, every bounded gap does too (it lies in the
    convex hull of the disks): the nerve's count is the answer. Otherwise a raster of about `pixels` pixels
    over the disks and Q finds the gaps: those off the raster's border are the bounded ones (their number
    must be the nerve's, and each must have 30 pixels or more); a hole is one whose pixels all lie inside
    Q by more than 2 h; one with a pixel outside Q by more than h is cut by Q's edge; any other is
    Undecided. h = sqrt(box area / pixels)."""
    c = np.asarray(centres, float).reshape(-1, 2)
    r = np.asarray(radii, float).reshape(-1)
    poly = np.asarray(polygon, float).reshape(-1, 2)
    keep = r > 0
    c, r = c[keep], r[keep]
    betti = nerve_betti1(c, r)
    if r.size == 0:
        return HolesReference(0, None, None, None, 0.0, 0.0, 0.0)
    scale = float(max(np.abs(c).max() + r.max(), np.abs(poly).max()))
    clearance = signed_distance_to_polygon(c[:, 0], c[:, 1], poly) - r
    if np.all(clearance > APART * scale):
        return HolesReference(betti, None, None, None, 0.0, 0.0, 0.0)
    lo = np.minimum((c - r[:, None]).min(axis=0), poly.min(axis=0))
    hi = np.maximum((c + r[:, None]).max(axis=0), poly.max(axis=0))
    h = math.sqrt(float(np.prod(hi - lo)) / pixels)
    lo, hi = lo - 2 * h, hi + 2 * h
    x = np.arange(lo[0], hi[0], h)
    y = np.arange(lo[1], hi[1], h)
    covered = np.zeros((y.size, x.size), dtype=bool)
    for (cx, cy), rad in zip(c, r, strict=True):
        i0, i1 = np.searchsorted(x, [cx - rad, cx + rad])
        j0, j1 = np.searchsorted(y, [cy - rad, cy + rad])
        X, Y = np.meshgrid(x[i0:i1], y[j0:j1])
        covered[j0:j1, i0:i1] |= (X - cx) ** 2 + (Y - cy) ** 2 <= rad * rad
    label, n_gaps = ndimage.label(~covered)  # 4-connected gaps: the covered set joins 8-wise
    border = set(np.unique(np.concatenate([label[0], label[-1], label[:, 0], label[:, -1]])).tolist())
    bounded = [k for k in range(1, n_gaps + 1) if k not in border]
    if len(bounded) != betti:
        raise Undecided(f"the raster (h = {h:.3g} m) sees {len(bounded)} bounded gaps, the nerve {betti}")
    X, Y = np.meshgrid(x, y)
    dist = signed_distance_to_polygon(X, Y, poly)
    least = np.full(n_gaps + 1, np.inf)
    np.minimum.at(least, label[~covered], dist[~covered])
    size = np.bincount(label.ravel(), minlength=n_gaps + 1)
    rim = ~covered & ndimage.binary_dilation(covered)
    rim_px = np.bincount(label[rim], minlength=n_gaps + 1)
    holes = []
    for k in bounded:
        if size[k] < 30:
            raise Undecided(f"a gap of {size[k]} pixels: the raster cannot tell it from a pinch")
        if least[k] > 2 * h:
            holes.append(k)
        elif least[k] >= -h:
            raise Undecided(f"a gap within {2 * h:.3g} m of Q's edge")
    holes.sort(key=lambda k: -size[k])
    out = np.zeros_like(label)
    for rank, k in enumerate(holes, start=1):
        out[label == k] = rank
    return HolesReference(len(holes), tuple(float(size[k] * h * h) for k in holes),
                          tuple(float((2 * rim_px[k] + 4) * h * h) for k in holes), out, h, float(x[0]),
                          float(y[0]))


# ---- the cost, eqs. (5)-(7) -----------------------------------------------------------------------------


def coverage_cost_reference(states: np.ndarray, grid: Grid, model: SensingModel) -> tuple[float, float]:
    """(H_C, H_O) of a team (states (n, 4)) over every cell of the grid: H_C the integral of the best f,
    H_O of the sum of the others' (eqs. 5-7), with the numpy f above."""
    s = np.asarray(states, dtype=float).reshape(-1, 4)
    if not s.shape[0]:
        return 0.0, 0.0
    F = np.stack([sensing(p, grid.x, grid.y, model) for p in s])
    best = F.max(axis=0)
    return float(np.sum(best * grid.weight)), float(np.sum((F.sum(axis=0) - best) * grid.weight))
