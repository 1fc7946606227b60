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
    """f(p, q) on the block qy (ny,) x qx (nx,), shape (ny, nx); eq. (2), 0 outside the FOV."""
    ny, nx = qy.size, qx.size
    out = np.zeros((ny, nx))
    s = math.sqrt(lam * lam + r * r)
    B = lam / s
    Bk = B**kappa
    one_b = 1.0 - B
    delta2 = (r * z / lam) ** 2
    two_s2 = 2.0 * sigma * sigma
    for j in range(ny):
        dy = qy[j] - y
        for i in range(nx):
            dx = qx[i] - x
            rho2 = dx * dx + dy * dy
            if rho2 > delta2:
                continue
            # The same operations in the same order as in `gradient`, so that two agents with equal
            # fields tie exactly (both count the cell as theirs) instead of by rounding.
            d = math.sqrt(rho2 + z * z)
            inv_d = 1.0 / d
            f_pers = (z * inv_d - B) / one_b
            f_res = Bk * math.exp(-((d - R) ** 2) / two_s2)
            out[j, i] = f_pers * f_res
    return out


@njit(cache=True)
def gradient(x: float, y: float, z: float, lam: float, r: float, kappa: float, R: float, sigma: float,
             qx: np.ndarray, qy: np.ndarray, weight: np.ndarray, best_other: np.ndarray,
             mine: np.ndarray) -> np.ndarray:
    """Eq. (13) on a window: sum of +-weight * df/dp over the cells agent p sees, + where its f is at
    least best_other, - where another agent sees the cell better. Returns (4,); fills mine (ny, nx) with
    the cells of V_i (f > 0 and f >= best_other)."""
    ny, nx = qy.size, qx.size
    s = math.sqrt(lam * lam + r * r)
    B = lam / s
    one_b = 1.0 - B
    Bk = B**kappa
    Bk1 = B ** (kappa - 1.0)
    dB = r * r / (s * s * s)
    delta2 = (r * z / lam) ** 2
    inv_s2 = 1.0 / (sigma * sigma)
    two_s2 = 2.0 * sigma * sigma
    gx = 0.0
    gy = 0.0
    gz = 0.0
    gl = 0.0
    for j in range(ny):
        dy = qy[j] - y
        for i in range(nx):
            mine[j, i] = False
            dx = qx[i] - x
            rho2 = dx * dx + dy * dy
            if rho2 > delta2:
                continue
            d = math.sqrt(rho2 + z * z)
            inv_d = 1.0 / d
            zd = z * inv_d
            f_pers = (zd - B) / one_b
            g = math.exp(-((d - R) ** 2) / two_s2)
            f_res = Bk * g
            f = f_pers * f_res
            if f <= 0.0:
                continue
            w = weight[j, i]
            if f >= best_other[j, i]:
                mine[j, i] = True
            else:
                w = -w
            inv_d3 = inv_d * inv_d * inv_d
            A = z * inv_d3 / one_b
            C = f_res * (d - R) * inv_d * inv_s2
            k_xy = A * f_res + f_pers * C
            k_z = (inv_d - z * z * inv_d3) / one_b * f_res - f_pers * C * z
            k_l = (zd - 1.0) * dB / (one_b * one_b) * f_res + f_pers * kappa * Bk1 * dB * g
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
