"""The hole barrier h_ijk of eq. (24): keep the radical centre of three fields of view inside agent i's.

Frames: ground plane of the world frame, metres. States p = (x, y, z, lambda).
The paper's C_ij (eq. 22) is misprinted; here it is the one that gives equal power on the radical axis:
    C_ij = x_i^2 - x_j^2 + y_i^2 - y_j^2 - Delta_i^2 + Delta_j^2,   Delta = r z / lambda.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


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
