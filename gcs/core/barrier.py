"""The hole barrier h_ijk of eq. (24): keep the radical centre of three fields of view inside agent i's.

Frames: ground plane of the world frame, metres. States p = (x, y, z, lambda).
The paper's C_ij (eq. 22) is misprinted; here it is the one that gives equal power on the radical axis:
    C_ij = x_i^2 - x_j^2 + y_i^2 - y_j^2 - Delta_i^2 + Delta_j^2,   Delta = r z / lambda.
One radical-centre solver (`power_center`, eq. 23 by Cramer's rule) serves the barrier and the power
diagram's vertices (gcs.core.neighbours).
The barrier the controller enforces is the triangle's shared one, B_T (`shared_barriers`): the same
function for the three members and below each member's h_ijk (docs/design.md, "The hole guarantee").
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

from gcs.core.sensing import fov_radius


@njit(cache=True)
def power_center(ax: float, ay: float, wa: float, bx: float, by: float, wb: float, kx: float, ky: float,
                 wk: float) -> tuple[bool, float, float, float, float]:
    """The point v of equal power |v - c|^2 - w to three circles (centre, weight w = radius^2 [m^2]).

    Returns (ok, vx, vy, ix, iy); ok is False when the centres are collinear or coincide. With
    M = [[A_ab, B_ab], [A_ak, B_ak]] the radical axes' normals (eq. 22) and M v = -C (eq. 23),
    (ix, iy) = M^-1 [1, 1]: what dv/dp_a needs, since C_ab and C_ak depend on circle a alike."""
    sq = ax * ax + ay * ay - wa
    a_ij, b_ij = 2.0 * (bx - ax), 2.0 * (by - ay)
    c_ij = sq - bx**2 - by**2 + wb
    a_ik, b_ik = 2.0 * (kx - ax), 2.0 * (ky - ay)
    c_ik = sq - kx**2 - ky**2 + wk
    det = a_ij * b_ik - b_ij * a_ik
    scale = max(abs(a_ij), abs(b_ij), abs(a_ik), abs(b_ik), 1e-300) ** 2
    if abs(det) <= 1e-12 * scale:
        return False, math.nan, math.nan, math.nan, math.nan
    vx = (b_ij * c_ik - c_ij * b_ik) / det
    vy = (c_ij * a_ik - a_ij * c_ik) / det
    return True, vx, vy, (b_ik - b_ij) / det, (a_ij - a_ik) / det


@njit(cache=True)
def hole_barriers(p_i: np.ndarray, pj: np.ndarray, pk: np.ndarray, r: float, M: float
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """h_ijk (T,) [m^2], dh/dp_i (T, 4), radical centres v (T, 2) [m] for the triangles (i, pj[t], pk[t]);
    ok (T,) False where the centres are collinear (no radical centre). p_i (4,), pj and pk (T, 4).

    h_ijk = (Delta_i - M)^2 - |v_ijk - c_i|^2, positive when the radical centre lies more than M inside
    agent i's field of view."""
    T = pj.shape[0]
    h = np.zeros(T)
    grad = np.zeros((T, 4))
    v = np.full((T, 2), np.nan)
    ok = np.zeros(T, dtype=np.bool_)
    x, y, z, lam = p_i[0], p_i[1], p_i[2], p_i[3]
    di = fov_radius(z, lam, r)
    for t in range(T):
        dj = fov_radius(pj[t, 2], pj[t, 3], r)
        dk = fov_radius(pk[t, 2], pk[t, 3], r)
        good, vx, vy, ix, iy = power_center(x, y, di * di, pj[t, 0], pj[t, 1], dj * dj, pk[t, 0], pk[t, 1], dk * dk)
        if not good:
            continue
        # dv/dp_i = -M^-1 [1, 1]^T row, row = d(C + A vx + B vy)/dp_i (the same for both axes).
        row0 = 2.0 * x - 2.0 * vx
        row1 = 2.0 * y - 2.0 * vy
        row2 = -2.0 * di * r / lam
        row3 = 2.0 * di * r * z / (lam * lam)
        rx, ry = vx - x, vy - y
        m = di - M
        h[t] = m * m - (rx * rx + ry * ry)
        # dh = 2 (Delta - M) dDelta - 2 rel . (dv - dc_i)
        s = rx * ix + ry * iy  # rel . M^-1 [1, 1]
        grad[t, 0] = 2.0 * s * row0 + 2.0 * rx
        grad[t, 1] = 2.0 * s * row1 + 2.0 * ry
        grad[t, 2] = 2.0 * m * (r / lam) + 2.0 * s * row2
        grad[t, 3] = 2.0 * m * (-r * z / (lam * lam)) + 2.0 * s * row3
        v[t, 0], v[t, 1] = vx, vy
        ok[t] = True
    return h, grad, v, ok


class Barrier(NamedTuple):
    """h_ijk [m^2] and its gradient dh/dp_i (4,) [m^2 per unit of (x, y, z, lambda)]; v: radical centre."""

    h: float
    grad: np.ndarray
    v: np.ndarray


def h_ijk(p_i: np.ndarray, p_j: np.ndarray, p_k: np.ndarray, r: float, M: float) -> Barrier:
    """h_ijk = (Delta_i - M)^2 - |v_ijk - c_i|^2, eq. (24), and its analytic gradient in p_i.

    Raises ValueError when the centres are collinear or coincide (Assumption 2 fails)."""
    h, grad, v, ok = hole_barriers(np.asarray(p_i, float).reshape(4), np.asarray(p_j, float).reshape(1, 4),
                                   np.asarray(p_k, float).reshape(1, 4), float(r), float(M))
    if not ok[0]:
        raise ValueError("radical centre undefined: the three field-of-view centres are collinear or coincide")
    return Barrier(float(h[0]), grad[0], v[0])


def radical_center(p_i: np.ndarray, p_j: np.ndarray, p_k: np.ndarray, r: float) -> np.ndarray:
    """v_ijk (2,) [m]: the point with equal power to the three fields of view, eq. (23).

    Raises ValueError when two centres coincide or the three are collinear (Assumption 2 fails)."""
    return h_ijk(p_i, p_j, p_k, r, 0.0).v


SMOOTH_MAX = 0.02  # [m] temperature of the smooth maximum of the three radii in the shared barrier


@njit(cache=True)
def smooth_max3(a: float, b: float, c: float) -> tuple[float, float]:
    """The smooth maximum tau log(e^(a/tau) + e^(b/tau) + e^(c/tau)), tau = SMOOTH_MAX [m] (between
    max(a, b, c) and that + tau log 3), and the first one's weight (its softmax share, d smax / d a)."""
    top = max(a, b, c)
    ea = math.exp((a - top) / SMOOTH_MAX)
    eb = math.exp((b - top) / SMOOTH_MAX)
    ec = math.exp((c - top) / SMOOTH_MAX)
    s = ea + eb + ec
    return top + SMOOTH_MAX * math.log(s), ea / s


@njit(cache=True)
def shared_barriers(p_i: np.ndarray, pj: np.ndarray, pk: np.ndarray, r: float, M: float
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The barrier the controller enforces for the triangles (i, pj[t], pk[t]), seen from agent i:
    B_T (T,) [m^2], dB_T/dp_i (T, 4), h_ijk (T,) [m^2], the power of the radical centre (T,) [m^2] (< 0:
    the three fields of view share it, the triangle is filled) and ok (T,) (False: collinear centres,
    no radical centre; the other outputs are 0 there). p_i (4,), pj and pk (T, 4).

    B_T = h_ijk + 2 M (Delta_i - smax(Delta_i, Delta_j, Delta_k)). With pi the power of the radical
    centre (the same for the three circles), h_ijk = -pi - 2 M Delta_i + M^2, so B_T = -pi - 2 M smax(Delta)
    + M^2 is the same function for the three members, and B_T <= min(h_ijk, h_jki, h_kij): B_T >= 0 keeps
    every member's paper barrier (eq. 24) >= 0."""
    T = pj.shape[0]
    h, grad, v, ok = hole_barriers(p_i, pj, pk, r, M)
    B = np.zeros(T)
    power = np.zeros(T)
    lam = p_i[3]
    di = fov_radius(p_i[2], lam, r)
    d2, d3 = r / lam, -r * p_i[2] / (lam * lam)  # dDelta_i / dp_i = (0, 0, d2, d3)
    for t in range(T):
        if not ok[t]:
            h[t] = 0.0
            continue
        rx, ry = v[t, 0] - p_i[0], v[t, 1] - p_i[1]
        power[t] = rx * rx + ry * ry - di * di
        dmax, w_i = smooth_max3(di, fov_radius(pj[t, 2], pj[t, 3], r), fov_radius(pk[t, 2], pk[t, 3], r))
        B[t] = h[t] + 2.0 * M * (di - dmax)
        coef = 2.0 * M * (1.0 - w_i)
        grad[t, 2] += coef * d2
        grad[t, 3] += coef * d3
    return B, grad, h, power, ok


class SharedBarrier(NamedTuple):
    """B: the triangle's barrier [m^2]; grad: dB/dp_i (4,); h: agent i's own h_ijk; power: the power of the
    radical centre (< 0: the three fields of view share it, the triangle is filled)."""

    B: float
    grad: np.ndarray
    h: float
    power: float


def shared_barrier(p_i: np.ndarray, p_j: np.ndarray, p_k: np.ndarray, r: float, M: float) -> SharedBarrier:
    """`shared_barriers` of one triangle (i, j, k), states (4,) each.

    Raises ValueError when the centres are collinear (Assumption 2 fails)."""
    B, grad, h, power, ok = shared_barriers(np.ascontiguousarray(p_i, dtype=float).reshape(4),
                                            np.ascontiguousarray(p_j, dtype=float).reshape(1, 4),
                                            np.ascontiguousarray(p_k, dtype=float).reshape(1, 4), float(r), float(M))
    if not ok[0]:
        raise ValueError("radical centre undefined: the three field-of-view centres are collinear or coincide")
    return SharedBarrier(float(B[0]), grad[0], float(h[0]), float(power[0]))


SECOND_ORDER_FACTOR = 2.0  # the robust margin's second-order term, counted this many times (`robust_margin`)


@njit(cache=True)
def _position_norm1(g: np.ndarray) -> float:
    """|g_x| + |g_y| + |g_z| of a gradient (4,): the first-order change per metre of box error."""
    return float(abs(g[0]) + abs(g[1]) + abs(g[2]))


@njit(cache=True)
def _trio_gradients(trio: np.ndarray, r: float, M: float) -> tuple[float, np.ndarray, bool]:
    """B_T of the triangle trio (3, 4) and dB_T/dp_m (3, 4) of its three members (ok False if collinear)."""
    grads = np.zeros((3, 4))
    B0 = 0.0
    for m in range(3):
        o1, o2 = (1, 2) if m == 0 else (0, 2) if m == 1 else (0, 1)
        B, g, _, _, ok = shared_barriers(trio[m], trio[o1:o1 + 1], trio[o2:o2 + 1], r, M)
        if not ok[0]:
            return 0.0, grads, False
        grads[m] = g[0]
        if m == 0:
            B0 = B[0]
    return B0, grads, True


@njit(cache=True)
def robust_margin(p_i: np.ndarray, p_j: np.ndarray, p_k: np.ndarray, r: float, M: float, eps: float) -> float:
    """A bound m [m^2] of |B_T(p_hat) - B_T(p)| when each member's position estimate is off by at most eps [m]
    on each axis (x, y, z; the focal length known exactly): the triangle's barrier is enforced as
    B_T - m, so that B_T(p) >= 0 whenever B_T(p_hat) >= m. p_i, p_j, p_k (4,) the estimates.

    Second-order Taylor bound over the box |d| <= eps (9 position coordinates of the three members):
        |B_T(p + d) - B_T(p)| <= eps sum_a |g_a| + eps^2 / 2 sum_ab |H_ab|,
    g = dB_T/dpos (analytic), H its Hessian by central differences of g at step eps (the secant
    curvature over the box, which also takes in most of the third-order term); the second-order term is
    counted twice (SECOND_ORDER_FACTOR) for the rest. `docs/design.md`, "Bounded state error". Returns 0
    when eps is 0, inf when the estimates' centres are collinear."""
    if not eps > 0:
        return 0.0
    trio = np.empty((3, 4))
    trio[0], trio[1], trio[2] = p_i, p_j, p_k
    _, g0, ok = _trio_gradients(trio, r, M)
    if not ok:
        return math.inf
    first = 0.0
    for m in range(3):
        first += _position_norm1(g0[m])
    second = 0.0
    for m in range(3):
        for c in range(3):
            up, down = trio.copy(), trio.copy()
            up[m, c] += eps
            down[m, c] -= eps
            _, gu, oku = _trio_gradients(up, r, M)
            _, gd, okd = _trio_gradients(down, r, M)
            if not (oku and okd):
                return math.inf
            for n in range(3):
                for e in range(3):
                    second += abs(gu[n, e] - gd[n, e]) / (2.0 * eps)
    return eps * first + SECOND_ORDER_FACTOR * 0.5 * eps * eps * second
