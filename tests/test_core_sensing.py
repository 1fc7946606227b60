"""Sensing function f of eq. (2): range, closed-form values, continuity, gradient, numba kernels."""

from __future__ import annotations

import numpy as np
import pytest

from gcs.core.coverage import gradient_pass
from gcs.core.sensing import SensingModel, field, fov_radius
from tests.core_cases import PAPER_MODEL, f_paper
from tests.reference import integrate_gradient, sensing, sensing_gradient, sensing_terms

MODEL = PAPER_MODEL
# A softer model (wide range tolerance) so that f is far from 0 over most of the FOV.
SOFT = SensingModel(r=3.0, kappa=2.0, R=2.5, sigma=1.0)


def _random_state(rng: np.random.Generator) -> np.ndarray:
    return np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(1.5, 4.0), rng.uniform(3.0, 9.0)])


def test_fov_radius_closed_form():
    # Delta = r z / lambda: r = 4 mm, z = 3 m, lambda = 6 mm -> 2 m.
    assert fov_radius(3.0, 6.0, 4.0) == pytest.approx(2.0, rel=1e-15)
    np.testing.assert_allclose(fov_radius(np.array([1.0, 2.0]), np.array([4.0, 2.0]), 2.0), [0.5, 2.0])


@pytest.mark.parametrize("model", [MODEL, SOFT])
def test_f_in_unit_interval_and_zero_outside_fov(model):
    rng = np.random.default_rng(1)
    qx = np.linspace(-6, 6, 121)
    qy = np.linspace(-5, 5, 101)
    X, Y = np.meshgrid(qx, qy)
    for _ in range(10):
        p = _random_state(rng)
        f = sensing(p, qx, qy, model)
        assert f.shape == (qy.size, qx.size)
        assert np.all(f >= 0.0) and np.all(f <= 1.0)
        rho = np.hypot(X - p[0], Y - p[1])
        delta = model.r * p[2] / p[3]
        assert np.all(f[rho > delta] == 0.0)
        assert np.any(f[rho < 0.9 * delta] > 0.0)
        # Independent formula typed from the paper (atol: cancellation in z/d - B near the rim).
        np.testing.assert_allclose(f, f_paper(p, X, Y, model), rtol=1e-10, atol=1e-13)


def test_f_closed_form_under_camera_and_at_rim():
    # Directly under the camera d = z, so f_pers = (1 - B)/(1 - B) = 1 and f = B^kappa exp(-(z - R)^2/(2 sigma^2)).
    # p = (0.3, -0.2, 3.2, 8): B = 8/sqrt(64 + 16) = 2/sqrt(5); f = (4/5)^2 exp(-0.04/0.18).
    p = np.array([0.3, -0.2, 3.2, 8.0])
    t = sensing_terms(p, np.array([0.3]), np.array([-0.2]), MODEL)
    assert t.f[0, 0] == pytest.approx(0.64 * np.exp(-0.04 / 0.18), rel=1e-13)
    # f_pers alone: divide out f_res; at the rim rho = Delta, d = z sqrt(1 + r^2/lambda^2) = z / B so f_pers = 0.
    delta = 4.0 * 3.2 / 8.0  # 1.6 m
    B = 2 / np.sqrt(5)
    for ang in np.linspace(0, 2 * np.pi, 7):
        for rho, want in [(0.0, 1.0), (0.5 * delta, None), (delta * (1 - 1e-12), 0.0)]:
            qx, qy = p[0] + rho * np.cos(ang), p[1] + rho * np.sin(ang)
            d = np.sqrt(rho**2 + p[2] ** 2)
            f_res = B**4 * np.exp(-((d - 3.0) ** 2) / (2 * 0.09))
            f_pers = sensing(p, np.array([qx]), np.array([qy]), MODEL)[0, 0] / f_res
            expect = (p[2] / d - B) / (1 - B) if want is None else want
            assert f_pers == pytest.approx(expect, abs=1e-10)


def test_f_continuous_across_rim():
    # Just inside and just outside the rim f differs by O(eps): f_pers vanishes linearly at the rim.
    p = np.array([0.0, 0.0, 2.5, 5.0])
    delta = 4.0 * 2.5 / 5.0
    for eps in [1e-3, 1e-5, 1e-7]:
        qx = np.array([delta - eps, delta + eps])
        f = sensing(p, qx, np.array([0.0]), MODEL)[0]
        assert f[1] == 0.0
        assert 0.0 < f[0] < 50 * eps  # slope of f_pers at the rim is O(1/m); f_res <= 1


@pytest.mark.parametrize("model", [MODEL, SOFT])
def test_gradient_matches_central_differences(model):
    rng = np.random.default_rng(7)
    h = 1e-6
    checked = 0
    for _ in range(8):
        p = _random_state(rng)
        delta = model.r * p[2] / p[3]
        # Points inside the FOV but away from the rim (f has a kink there), and some outside (gradient 0).
        ang = rng.uniform(0, 2 * np.pi, 40)
        rad = delta * np.concatenate([rng.uniform(0.0, 0.95, 30), rng.uniform(1.05, 1.5, 10)])
        qx, qy = p[0] + rad * np.cos(ang), p[1] + rad * np.sin(ang)
        for k in range(40):
            g = sensing_gradient(p, qx[k:k + 1], qy[k:k + 1], model)[:, 0, 0]
            fd = np.empty(4)
            for c in range(4):
                e = np.zeros(4)
                e[c] = h * max(1.0, abs(p[c]))
                fd[c] = (f_paper(p + e, qx[k], qy[k], model) - f_paper(p - e, qx[k], qy[k], model)) / (2 * e[c])
            np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-7)
            checked += 1
    assert checked == 320


def test_gradient_zero_outside_fov():
    p = np.array([0.0, 0.0, 3.0, 6.0])  # Delta = 2
    g = sensing_gradient(p, np.array([2.01, 3.0, -5.0]), np.array([0.0, 0.0, 1.0]), MODEL)
    assert np.all(g == 0.0)


def test_numba_field_matches_numpy_reference():
    rng = np.random.default_rng(3)
    for model in (MODEL, SOFT):
        for _ in range(5):
            p = _random_state(rng)
            qx = np.sort(rng.uniform(-5, 5, 63))
            qy = np.sort(rng.uniform(-5, 5, 47))
            ref = sensing(p, qx, qy, model)
            got = field(*p, model.r, model.kappa, model.R, model.sigma, qx, qy)
            assert got.shape == ref.shape
            np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-14)
            assert np.array_equal(got > 0, ref > 0)


def test_numba_gradient_matches_integrate_gradient():
    rng = np.random.default_rng(5)
    for model in (MODEL, SOFT):
        for _ in range(5):
            p = _random_state(rng)
            qx = np.linspace(-5, 5, 81)
            qy = np.linspace(-4, 4, 65)
            t = sensing_terms(p, qx, qy, model)
            weight = rng.uniform(0.5, 2.0, t.f.shape)
            # best_other: half the cells beaten by another agent, half not.
            best_other = np.where(rng.random(t.f.shape) < 0.5, t.f * 1.5 + 0.01, t.f * 0.5)
            mine = np.empty(t.f.shape, dtype=np.bool_)
            f_own = field(*p, model.r, model.kappa, model.R, model.sigma, qx, qy)
            got = gradient_pass(*p, model.r, model.kappa, model.R, model.sigma, qx, qy, weight, f_own, best_other,
                                mine)
            seen = t.f > 0
            expect_mine = seen & (t.f >= best_other)
            signed = np.where(expect_mine, weight, np.where(seen, -weight, 0.0))
            ref = integrate_gradient(t, signed)
            np.testing.assert_allclose(got, ref, rtol=1e-10, atol=1e-10 * np.abs(ref).max())
            assert np.array_equal(mine, expect_mine)
            # integrate_gradient itself: the signed sum of the pointwise gradient.
            direct = np.einsum("cij,ij->c", sensing_gradient(p, qx, qy, model), signed)
            np.testing.assert_allclose(ref, direct, rtol=1e-10, atol=1e-10 * np.abs(ref).max())
