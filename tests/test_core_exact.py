"""The compiled twins of the controller's scalar Python (gcs/core/exact.py, `_allocation_nb`,
`_guard_changes`) equal the Python they replace to the last bit: the offline log must not change by a
single rounding (the closed loop amplifies one to about 1e-6 relative within a few hundred steps)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from gcs.core import controller as C
from gcs.core.barrier import hole_barriers, smooth_max3
from gcs.core.exact import py_hypot, smooth_max3_nb
from gcs.core.sensing import fov_radius
from gcs.mission import load_mission

PAPER = Path(__file__).resolve().parents[1] / "missions" / "paper.toml"


def _rate_bounds_ref(p, cfg):
    gamma = min(cfg.cbf.limits_gain, 1.0 / cfg.dt)
    lim = cfg.limits
    z, lam = float(p[2]), float(p[3])
    low_z = C._clip(-gamma * (z - lim.z_min), lim.climb)
    high_z = C._clip(gamma * (lim.z_max - z), lim.climb)
    low_l = C._clip(-gamma * (lam - lim.focal_min), lim.zoom_rate)
    high_l = C._clip(gamma * (lim.focal_max - lam), lim.zoom_rate)
    return min(low_z, high_z), high_z, min(low_l, high_l), high_l


def _limited_ref(u, p, cfg):
    lz, hz, ll, hl = _rate_bounds_ref(p, cfg)
    a = cfg.limits.speed * math.cos(math.pi / 8)
    out = np.array(u, float)
    sp = math.hypot(out[0], out[1])
    if sp > a:
        out[:2] *= a / sp
    out[2] = min(max(out[2], lz), hz)
    out[3] = min(max(out[3], ll), hl)
    return out, np.array([lz, ll]), np.array([hz, hl])


def _allocation_ref(cfg, trio, grads, own_row, budget):
    """The numpy implementation `_allocation_nb` replaced (verbatim)."""
    r, M = cfg.model.r, cfg.cbf.M
    a_rows = np.zeros((3, 4))
    a_rows[0] = own_row
    d_all = fov_radius(trio[:, 2], trio[:, 3], r)
    for m, (o1, o2) in ((1, (0, 2)), (2, (0, 1))):
        _, g, _, ok = hole_barriers(trio[m], trio[o1:o1 + 1], trio[o2:o2 + 1], r, M)
        _, w_m = smooth_max3(float(d_all[m]), float(d_all[o1]), float(d_all[o2]))
        dd = np.array([0.0, 0.0, r / trio[m, 3], -r * trio[m, 2] / trio[m, 3] ** 2])
        a_rows[m] = g[0] + 2.0 * M * (1.0 - w_m) * dd
    inv = 1.0 / cfg.metric
    d = np.zeros(3)
    cap = np.zeros(3)
    a_in = cfg.limits.speed * math.cos(math.pi / 8)
    for m in range(3):
        u, lo, hi = _limited_ref(cfg.nominal(grads[m]), trio[m], cfg)
        am = a_rows[m]
        d[m] = float(am @ u)
        cap[m] = (math.hypot(am[0], am[1]) * a_in + max(am[2] * lo[0], am[2] * hi[0])
                  + max(am[3] * lo[1], am[3] * hi[1]))
    q = np.einsum("ij,j,ij->i", a_rows, inv, a_rows)
    if not (np.all(np.isfinite(d)) and q.sum() > 0):
        return np.full(3, -budget / 3.0), np.zeros(3)
    surplus = float(d.sum() + budget)
    if surplus >= 0:
        return d - surplus * q / q.sum(), np.zeros(3)
    need = -surplus
    extra = np.zeros(3)
    room = np.maximum(0.9 * (cap - d), 0.0)
    free = np.ones(3, dtype=bool)
    for _ in range(3):
        if need <= 0 or not free.any():
            break
        w = np.where(free, q, 0.0)
        if w.sum() <= 0:
            break
        add = need * w / w.sum()
        over = free & (extra + add > room)
        if not over.any():
            extra += add
            need = 0.0
            break
        need -= float(np.sum(room[over] - extra[over]))
        extra[over] = room[over]
        free &= ~over
    if need > 0:
        extra += need * q / q.sum()
    lam = np.where(q > 0, extra / np.where(q > 0, q, 1.0), 0.0)
    return d + extra, lam


def _barrier_at_ref(p_i, partners, cfg):
    r, M = cfg.model.r, cfg.cbf.M
    if len(partners) == 1:
        return float(C.gaps(p_i, partners, r)[0])
    pj, pk = partners[0:1], partners[1:2]
    h, _, _, ok = hole_barriers(p_i, pj, pk, r, M)
    if not ok[0]:
        return -math.inf
    di = float(fov_radius(p_i[2], p_i[3], r))
    dmax, _ = smooth_max3(di, float(fov_radius(pj[0, 2], pj[0, 3], r)), float(fov_radius(pk[0, 2], pk[0, 3], r)))
    return float(h[0]) + 2.0 * M * (di - dmax)


@pytest.fixture(scope="module")
def cfg():
    return load_mission(PAPER).controller_config()


def _trio(rng):
    c = rng.uniform(-3, 3, (3, 2))
    z = rng.uniform(1.5, 8.0, 3)
    lam = rng.uniform(2.8, 12.0, 3)
    return np.column_stack([c, z, lam])


def test_py_hypot_is_math_hypot_bit_for_bit():
    rng = np.random.default_rng(5)
    xy = rng.standard_normal((100_000, 2)) * 10.0 ** rng.uniform(-8, 4, (100_000, 2))
    assert all(py_hypot(a, b) == math.hypot(a, b) for a, b in xy.tolist())
    for a, b in ((0.0, 0.0), (-0.0, 2.0), (3.0, 4.0), (1e-310, 3e-311), (math.inf, 1.0)):
        assert py_hypot(a, b) == math.hypot(a, b)
    assert math.isnan(py_hypot(math.nan, 1.0))


def test_smooth_max3_twin():
    rng = np.random.default_rng(6)
    for a, b, c in rng.uniform(0.5, 3.0, (20_000, 3)).tolist():
        assert smooth_max3_nb(a, b, c, 0.02) == smooth_max3(a, b, c)
        assert smooth_max3_nb(a, a, c, 0.02) == smooth_max3(a, a, c)


def test_compiled_allocation_is_the_numpy_one_bit_for_bit(cfg):
    rng = np.random.default_rng(7)
    for _ in range(4000):
        trio = _trio(rng)
        grads = rng.standard_normal((3, 4)) * 10.0 ** rng.uniform(0, 4, (3, 1))
        row = rng.standard_normal(4)
        budget = float(rng.uniform(0, 5) * rng.choice([1e-3, 1.0, 10.0]))
        b0, l0 = _allocation_ref(cfg, trio, grads, row, budget)
        b1, l1 = C._allocation(cfg, trio, grads, row, budget)
        assert np.array_equal(b0, b1) and np.array_equal(l0, l1)


def test_compiled_guard_changes_are_the_python_ones_bit_for_bit(cfg):
    rng = np.random.default_rng(8)
    par = cfg.kernel_params
    for _ in range(2000):
        trio = _trio(rng)
        p_i = trio[0]
        u = rng.uniform(-1, 1, 4)
        kinds = np.array([2, 1], dtype=np.int64)
        partners = np.zeros((2, 2, 4))
        partners[0] = trio[1:]
        partners[1, 0] = trio[1]
        values = rng.standard_normal(2)
        got = C._guard_changes(p_i, u, kinds, partners, values, par)
        p_next = p_i + cfg.dt * u
        want = np.array([_barrier_at_ref(p_next, trio[1:], cfg) - values[0],
                         _barrier_at_ref(p_next, trio[1:2], cfg) - values[1]]) / cfg.dt
        assert np.array_equal(got, want)
