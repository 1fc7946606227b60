"""The core's accuracy contract (issue 19): the compiled kernels against the formulas evaluated in plain
double arithmetic, on the mission's own grid.

- Cell terms: at every cell of an agent's disk, f (eq. 2) and each of its four partial derivatives in
  p_i = (x, y, z, lambda) (the paper's appendix, q_z = 0) within 1e-8 of that agent's largest |value| of
  the same term over its disk.
- Sums: H (eqs. 5-7: the sum over cells of weight * (2 max_i f_i - sum_i f_i)) and each agent's gradient
  dH/dp_i (eq. 13: + weight df_i/dp_i where i sees the cell best, - where another sees it better) within
  1e-8 relative of the same sums taken with math.fsum (exactly rounded) over a numpy evaluation of the
  formulas, cell by cell. A gradient component is compared relative to max(|its sum|, 1e-6 * the sum
  of its terms' magnitudes): a component that cancels to nearly 0 by symmetry has no relative digits.

The reference arithmetic below is plain numpy and math, written from the formulas (derivation in the
comments), independent of gcs; gcs gives only the inputs (the grid, the states) and the values tested.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from numba import njit

from gcs.core.coverage import (
    agent_window,
    cell_terms,
    coverage_cost,
    coverage_gradients,
    lens_terms,
    team_local_coverage,
)
from gcs.core.sensing import field
from gcs.mission import load_mission

pytestmark = pytest.mark.fast

PAPER = Path(__file__).resolve().parents[1] / "missions" / "paper.toml"
CELL_TOL = 1e-8  # of the agent's largest |term| over its disk
SUM_TOL = 1e-8  # relative


def ref_terms(p: np.ndarray, qx: np.ndarray, qy: np.ndarray, r: float, kappa: float, R: float, sigma: float
              ) -> tuple[np.ndarray, np.ndarray]:
    """f (ny, nx) and df/dp (4, ny, nx) on the block qy x qx, numpy float64, 0 outside the field of view.

    With dx = qx - x, dy = qy - y, d = sqrt(dx^2 + dy^2 + z^2), B = lam / sqrt(lam^2 + r^2):
      f_pers = (z/d - B) / (1 - B),  f_res = B^kappa g,  g = exp(-(d - R)^2 / (2 sigma^2)),  f = f_pers f_res.
    d d/dx = -dx/d, d d/dy = -dy/d, d d/dz = z/d; dB/dlam = r^2 / (lam^2 + r^2)^(3/2) =: B'.
      d f_pers/dx = z dx / (d^3 (1 - B)),          d f_res/dx = f_res (d - R) dx / (d sigma^2)   (y alike)
      d f_pers/dz = (1/d - z^2/d^3) / (1 - B),     d f_res/dz = -f_res (d - R) z / (d sigma^2)
      d f_pers/dlam = B' (z/d - 1) / (1 - B)^2,    d f_res/dlam = kappa B^(kappa-1) B' g
    and df = f_res d f_pers + f_pers d f_res."""
    x, y, z, lam = (float(v) for v in p)
    X, Y = np.meshgrid(qx, qy)
    dx, dy = X - x, Y - y
    d = np.sqrt(dx * dx + dy * dy + z * z)
    B = lam / math.sqrt(lam * lam + r * r)
    dB = r * r / (lam * lam + r * r) ** 1.5
    g = np.exp(-((d - R) ** 2) / (2.0 * sigma * sigma))
    f_pers = (z / d - B) / (1.0 - B)
    f_res = B**kappa * g
    inside = dx * dx + dy * dy <= (r * z / lam) ** 2
    f = np.where(inside, f_pers * f_res, 0.0)
    C = f_res * (d - R) / (d * sigma * sigma)
    grads = np.stack([
        z * dx / (d**3 * (1.0 - B)) * f_res + f_pers * C * dx,
        z * dy / (d**3 * (1.0 - B)) * f_res + f_pers * C * dy,
        (1.0 / d - z * z / d**3) / (1.0 - B) * f_res - f_pers * C * z,
        dB * (z / d - 1.0) / (1.0 - B) ** 2 * f_res + f_pers * kappa * B ** (kappa - 1.0) * dB * g,
    ])
    return f, np.where(inside, grads, 0.0)


@njit(cache=True, fastmath=True, error_model="numpy")
def _kernel_terms(x: float, y: float, z: float, lam: float, r: float, kappa: float, R: float, sigma: float,
                  qx: np.ndarray, qy: np.ndarray, f: np.ndarray) -> np.ndarray:
    """df/dp (4, ny, nx) as the gradient pass computes it cell by cell (`cell_terms` on `field`'s f)."""
    ny, nx = f.shape
    out = np.zeros((4, ny, nx))
    B, inv_one_b, inv_Bk, inv_s2, dpers_lam, dres_lam = lens_terms(z, lam, r, kappa, sigma)
    for j in range(ny):
        dy = qy[j] - y
        for i in range(nx):
            if f[j, i] > 0.0:
                dx = qx[i] - x
                k_xy, k_z, k_l = cell_terms(dx, dy, z, f[j, i], R, B, inv_one_b, inv_Bk, inv_s2, dpers_lam,
                                            dres_lam)
                out[0, j, i], out[1, j, i], out[2, j, i], out[3, j, i] = k_xy * dx, k_xy * dy, k_z, k_l
    return out


def _states(seed: int) -> tuple[object, np.ndarray]:
    """The paper mission and its start (seed 0), or the start moved by a few tens of cm, zoomed (seeds > 0)."""
    m = load_mission(PAPER)
    s = m.initial_states().astype(float)
    if seed:
        rng = np.random.default_rng(seed)
        s[:, :2] += rng.uniform(-0.5, 0.5, (len(s), 2))
        s[:, 2] *= rng.uniform(0.9, 1.1, len(s))
        s[:, 3] *= rng.uniform(0.9, 1.2, len(s))
    return m, s


def test_the_reference_gradient_is_the_derivative_of_the_reference_f():
    """The reference's partial derivatives against central differences of its own f (so that the
    contract below holds the kernel to the derivative, not to a shared slip)."""
    m, s = _states(0)
    mod = m.controller_config().model
    qx, qy = np.linspace(-2.5, 2.5, 11) + s[0, 0], np.linspace(-2.5, 2.5, 9) + s[0, 1]
    f, g = ref_terms(s[0], qx, qy, mod.r, mod.kappa, mod.R, mod.sigma)
    for c, h in enumerate((1e-6, 1e-6, 1e-6, 1e-5)):
        e = np.zeros(4)
        e[c] = h
        fp = ref_terms(s[0] + e, qx, qy, mod.r, mod.kappa, mod.R, mod.sigma)[0]
        fm = ref_terms(s[0] - e, qx, qy, mod.r, mod.kappa, mod.R, mod.sigma)[0]
        both = (fp > 0) & (fm > 0) & (f > 0)  # away from the rim (f is only C0 there)
        np.testing.assert_allclose(((fp - fm) / (2 * h))[both], g[c][both], rtol=1e-5,
                                   atol=1e-6 * np.abs(g[c]).max())


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_cell_terms_within_1e8_of_the_agents_largest(seed):
    m, s = _states(seed)
    grid, mod = m.grid(), m.controller_config().model
    worst = 0.0
    for p in s:
        sy, sx = agent_window(grid, p, mod.r)
        qx, qy = grid.x[sx], grid.y[sy]
        f_ref, g_ref = ref_terms(p, qx, qy, mod.r, mod.kappa, mod.R, mod.sigma)
        f = field(*(float(v) for v in p), mod.r, mod.kappa, mod.R, mod.sigma, qx, qy)
        err = np.abs(f - f_ref).max() / f_ref.max()
        assert err <= CELL_TOL, f"f: {err:.2e} of its largest"
        g = _kernel_terms(*(float(v) for v in p), mod.r, mod.kappa, mod.R, mod.sigma, qx, qy, f)
        for c in range(4):
            e = np.abs(g[c] - g_ref[c]).max() / np.abs(g_ref[c]).max()
            assert e <= CELL_TOL, f"df/dp[{c}]: {e:.2e} of its largest"
            worst = max(worst, e)
        worst = max(worst, err)
    print(f"worst cell term error: {worst:.2e} of the agent's largest")


def _ref_sums(states: np.ndarray, grid, mod) -> tuple[float, np.ndarray]:
    """H and dH/dp_i (n, 4) by math.fsum over the grid's cells of the reference's terms."""
    n = len(states)
    F = np.zeros((n, *grid.shape))
    G = np.zeros((n, 4, *grid.shape))
    for a, p in enumerate(states):
        F[a], G[a] = ref_terms(p, grid.x, grid.y, mod.r, mod.kappa, mod.R, mod.sigma)
    w = grid.weight
    H = math.fsum((w * (2.0 * F.max(axis=0) - F.sum(axis=0))).ravel())
    grads = np.zeros((n, 4))
    scale = np.zeros((n, 4))
    for a in range(n):
        others = np.delete(F, a, axis=0).max(axis=0) if n > 1 else np.zeros(grid.shape)
        seen = F[a] > 0
        sign = np.where(seen & (F[a] >= others), 1.0, np.where(seen, -1.0, 0.0))
        for c in range(4):
            terms = (sign * w * G[a, c]).ravel()
            grads[a, c] = math.fsum(terms)
            scale[a, c] = math.fsum(np.abs(terms))
    return H, np.stack([grads, scale])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_H_and_gradient_sums_within_1e8_relative(seed):
    m, s = _states(seed)
    grid, mod = m.grid(), m.controller_config().model
    H_ref, (g_ref, scale) = _ref_sums(s, grid, mod)
    # H: from scratch, and from the fields the team pass left (the simulator's path).
    H = coverage_cost(s, grid, mod).H
    assert abs(H - H_ref) <= SUM_TOL * abs(H_ref), (H, H_ref)
    nb = [np.array([b for b in range(len(s)) if b != a]) for a in range(len(s))]
    team = team_local_coverage(s, nb, grid, mod)
    H_team = coverage_cost(s, grid, mod).H
    assert abs(H_team - H_ref) <= SUM_TOL * abs(H_ref), (H_team, H_ref)
    # The gradients: the team pass and the per-agent one.
    denom = np.maximum(np.abs(g_ref), 1e-6 * scale)
    for got in (np.array([lc.grad for lc in team]), coverage_gradients(s, grid, mod)):
        rel = np.abs(got - g_ref) / denom
        assert rel.max() <= SUM_TOL, rel
    print(f"H {H:.6f} vs {H_ref:.6f}: {abs(H - H_ref) / abs(H_ref):.2e}; gradient sums: "
          f"{(np.abs(got - g_ref) / denom).max():.2e}")
