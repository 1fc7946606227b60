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
from llvmlite import ir
from numba import njit, types
from numba.extending import intrinsic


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


@intrinsic
def _as_float(typingctx, bits):  # type: ignore[no-untyped-def]
    """The float64 whose IEEE bits are the int64 `bits` (a register move, vectorisable)."""
    sig = types.float64(types.int64)

    def codegen(context, builder, signature, args):  # type: ignore[no-untyped-def]
        return builder.bitcast(args[0], ir.DoubleType())

    return sig, codegen


_LOG2E = 1.4426950408889634
_LN2_HI = 0.6931471803691238  # ln 2 in two parts (Cody and Waite): the high part exact in 32 bits
_LN2_LO = 1.9082149292705877e-10
# 1 / k! for k = 2 .. 13: e^r of |r| <= ln 2 / 2 by Taylor to degree 13 (remainder < 5e-18 relative).
_C2, _C3, _C4, _C5, _C6, _C7 = 1 / 2, 1 / 6, 1 / 24, 1 / 120, 1 / 720, 1 / 5040
_C8, _C9, _C10, _C11, _C12, _C13 = 1 / 40320, 1 / 362880, 1 / 3628800, 1 / 39916800, 1 / 479001600, 1 / 6227020800


@njit(cache=True, error_model="numpy", inline="always")
def exp_neg(t: float) -> float:
    """e^t for t <= 0 (t below -708 is taken as -708: e^-708 = 3e-308), written out so that a loop
    calling it vectorises (the C library's exp is a call per element): t = k ln 2 + r, |r| <= ln 2 / 2,
    e^r by its Taylor polynomial of degree 13, 2^k from its IEEE bits. Relative error a few 1e-16
    (below 1e-13 relative for every t)."""
    t = max(t, -708.0)
    k = np.floor(t * _LOG2E + 0.5)
    r = (t - k * _LN2_HI) - k * _LN2_LO
    p = _C12 + r * _C13
    p = _C11 + r * p
    p = _C10 + r * p
    p = _C9 + r * p
    p = _C8 + r * p
    p = _C7 + r * p
    p = _C6 + r * p
    p = _C5 + r * p
    p = _C4 + r * p
    p = _C3 + r * p
    p = _C2 + r * p
    p = 1.0 + r * (1.0 + r * p)
    two_k: float = _as_float((np.int64(k) + 1023) << 52)  # type: ignore[call-arg]
    return p * two_k


@njit(cache=True, error_model="numpy")
def field(x: float, y: float, z: float, lam: float, r: float, kappa: float, R: float, sigma: float,
          qx: np.ndarray, qy: np.ndarray) -> np.ndarray:
    """f(p, q) on the block qy (ny,) x qx (nx,), shape (ny, nx); eq. (2), 0 outside the FOV.

    f = f_pers * f_res inside the field of view, with B = lambda / sqrt(lambda^2 + r^2),
    f_pers = (z/d - B) / (1 - B), f_res = B^kappa exp(-(d - R)^2 / (2 sigma^2)), d = |q - p_i|.
    Every field the controllers compare comes from here (an agent's own and its neighbours'), so two
    agents with equal fields tie exactly (both count the cell as theirs) instead of by rounding.
    Compiled with `exp_neg` and error_model='numpy' (no divide-by-zero branch), not fastmath (its
    reductions' order depends on whether the caller was compiled here or loaded from the cache: a first
    run would log other numbers than the next): each row's cells in the disk (found by bisection when qx
    is ascending, as a grid's is) in one loop; accuracy: tests/test_core_accuracy.py."""
    ny, nx = qy.size, qx.size
    out = np.zeros((ny, nx))
    s = math.sqrt(lam * lam + r * r)
    B = lam / s
    Bk = B**kappa
    scale = Bk / (1.0 - B)
    delta2 = fov_radius(z, lam, r) ** 2
    c = -1.0 / (2.0 * sigma * sigma)
    z2 = z * z
    ascending = True
    for i in range(1, nx):
        ascending = ascending and qx[i - 1] <= qx[i]
    for j in range(ny):
        dy = qy[j] - y
        dy2 = dy * dy
        if dy2 > delta2:
            continue
        i0, i1 = 0, nx
        if ascending:  # the row's chord, a cell wider on each side (the select below decides)
            w = math.sqrt(delta2 - dy2)
            i0 = max(int(np.searchsorted(qx, x - w)) - 1, 0)
            i1 = min(int(np.searchsorted(qx, x + w)) + 1, nx)
        row = out[j]
        for i in range(i0, i1):
            dx = qx[i] - x
            rho2 = dx * dx + dy2
            d = math.sqrt(rho2 + z2)
            e = d - R
            v = (z / d - B) * scale * exp_neg(c * (e * e))
            row[i] = v if rho2 <= delta2 else 0.0
    return out


def sensing(p: np.ndarray, qx: np.ndarray, qy: np.ndarray, model: SensingModel) -> np.ndarray:
    """f(p_i, q) on the block qx (nx,) x qy (ny,) [m], shape (ny, nx), values in [0, 1]."""
    x, y, z, lam = (float(v) for v in p)
    return field(x, y, z, lam, model.r, model.kappa, model.R, model.sigma,
                 np.ascontiguousarray(qx, dtype=float), np.ascontiguousarray(qy, dtype=float))
