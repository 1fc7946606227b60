"""The sensing performance function f of eq. (2) and its gradient in p_i (the paper's appendix).

State p_i = (x, y, z, lambda): position [m, world frame, z up] and focal length [lens unit of r].
Ground points q = (qx, qy, 0). Field of view: the disk of radius Delta = r z / lambda under the camera.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np


@dataclass(frozen=True)
class SensingModel:
    """r: image-plane radius [lens unit]; kappa: resolution exponent; R: preferred range [m];
    sigma: range tolerance [m]."""

    r: float
    kappa: float
    R: float
    sigma: float


def fov_radius(z: np.ndarray | float, lam: np.ndarray | float, r: float) -> np.ndarray:
    """Delta = r z / lambda: radius of the field of view on the ground [m]."""
    return r * np.asarray(z, dtype=float) / np.asarray(lam, dtype=float)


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
