"""The sensing performance function f of eq. (2): the camera model, f on a block of ground cells, and
the field of view's radius.

State p_i = (x, y, z, lambda): position [m, world frame, z up] and focal length [lens unit of r].
Ground points q = (qx, qy, 0). Field of view: the disk of radius Delta = r z / lambda under the camera.
f's gradient in p_i (the paper's appendix) is evaluated cell by cell inside eq. (13)'s pass, in
`gcs.core.coverage`; the numpy reference of both lives in tests/reference.py.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit


@dataclass(frozen=True)
class SensingModel:
    """r: image-plane radius [lens unit]; kappa: resolution exponent; R: preferred range [m];
    sigma: range tolerance [m]."""

    r: float
    kappa: float
    R: float
    sigma: float


@njit(cache=True)
def fov_radius(z, lam, r):  # type: ignore[no-untyped-def]
    """Delta = r z / lambda: radius of the field of view on the ground [m]. Scalars or arrays of z
    [m] and lambda [lens unit]; compiled, so that the kernels and Python code share one definition."""
    return r * z / lam


@njit(cache=True)
def field(x: float, y: float, z: float, lam: float, r: float, kappa: float, R: float, sigma: float,
          qx: np.ndarray, qy: np.ndarray) -> np.ndarray:
    """f(p, q) on the block qy (ny,) x qx (nx,), shape (ny, nx); eq. (2), 0 outside the FOV.

    f = f_pers * f_res inside the field of view, with B = lambda / sqrt(lambda^2 + r^2),
    f_pers = (z/d - B) / (1 - B), f_res = B^kappa exp(-(d - R)^2 / (2 sigma^2)), d = |q - p_i|.
    Every field the controllers compare comes from here (an agent's own and its neighbours'), so two
    agents with equal fields tie exactly (both count the cell as theirs) instead of by rounding."""
    ny, nx = qy.size, qx.size
    out = np.zeros((ny, nx))
    s = math.sqrt(lam * lam + r * r)
    B = lam / s
    Bk = B**kappa
    inv_one_b = 1.0 / (1.0 - B)
    delta2 = fov_radius(z, lam, r) ** 2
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


def sensing(p: np.ndarray, qx: np.ndarray, qy: np.ndarray, model: SensingModel) -> np.ndarray:
    """f(p_i, q) on the block qx (nx,) x qy (ny,) [m], shape (ny, nx), values in [0, 1]."""
    x, y, z, lam = (float(v) for v in p)
    return field(x, y, z, lam, model.r, model.kappa, model.R, model.sigma,
                 np.ascontiguousarray(qx, dtype=float), np.ascontiguousarray(qy, dtype=float))
