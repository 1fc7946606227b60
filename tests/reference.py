"""Numpy references of the core, kept readable as the independent expectations the tests hold the compiled
product path to: f and df/dp_i (eq. 2 and the appendix) on a block of cells, eq. (13) on an agent's window,
and the hole barrier h_ijk (eqs. 22-24) with its gradient, one triangle at a time.

None of this runs in the product; `gcs.core` computes the same numbers with compiled loops.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from gcs.core.coverage import agent_window
from gcs.core.grid import Grid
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
