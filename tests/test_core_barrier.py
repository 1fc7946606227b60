"""Radical axis and centre (eqs. 22-23, with the corrected C_ij) and the hole barrier h_ijk (eq. 24)."""

from __future__ import annotations

import numpy as np
import pytest

from gcs.core.barrier import h_ijk, hole_barriers, radical_center
from tests import reference
from tests.reference import power, radical_axis

R_IMG = 4.0  # image-plane radius [mm]


def _delta(p):
    return R_IMG * p[2] / p[3]


def _random_triple(rng):
    while True:
        ps = [np.array([rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(1.5, 5), rng.uniform(3, 10)])
              for _ in range(3)]
        a, b, c = (p[:2] for p in ps)
        # well-conditioned triangle: area not small against the longest side squared
        area = abs((b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])) / 2
        side = max(np.linalg.norm(b - a), np.linalg.norm(c - a), np.linalg.norm(c - b))
        if area > 0.1 * side**2:
            return ps


def test_power_closed_form():
    # |(3, 4) - (0, 0)|^2 - 2^2 = 25 - 4 = 21; inside a circle the power is negative.
    assert power(np.array([3.0, 4.0]), np.zeros(2), 2.0) == pytest.approx(21.0)
    assert power(np.array([0.5, 0.0]), np.zeros(2), 1.0) == pytest.approx(-0.75)
    np.testing.assert_allclose(power(np.array([[1.0, 1.0], [0.0, 2.0]]), np.array([1.0, 0.0]), 1.0), [0.0, 4.0])


def test_radical_axis_points_have_equal_power():
    rng = np.random.default_rng(11)
    for _ in range(50):
        ci, cj = rng.uniform(-3, 3, 2), rng.uniform(-3, 3, 2)
        di, dj = rng.uniform(0.5, 3, 2)
        A, B, C = radical_axis(ci, di, cj, dj)
        # The axis is perpendicular to c_j - c_i (A, B) = 2 (c_j - c_i).
        np.testing.assert_allclose([A, B], 2 * (cj - ci))
        # Points on A x + B y + C = 0: a foot point plus any multiple of the direction (-B, A).
        foot = -C * np.array([A, B]) / (A * A + B * B)
        for t in (-2.0, 0.0, 1.5):
            P = foot + t * np.array([-B, A])
            assert power(P, ci, di) == pytest.approx(power(P, cj, dj), abs=1e-9 * (1 + abs(power(P, ci, di))))


def test_radical_center_has_equal_power_and_lies_on_all_three_axes():
    rng = np.random.default_rng(12)
    for _ in range(100):
        pi, pj, pk = _random_triple(rng)
        v = radical_center(pi, pj, pk, R_IMG)
        pw = [power(v, p[:2], _delta(p)) for p in (pi, pj, pk)]
        scale = 1 + max(abs(x) for x in pw)
        assert pw[0] == pytest.approx(pw[1], abs=1e-9 * scale)
        assert pw[0] == pytest.approx(pw[2], abs=1e-9 * scale)
        for a, b in ((pi, pj), (pi, pk), (pj, pk)):
            A, B, C = radical_axis(a[:2], _delta(a), b[:2], _delta(b))
            assert abs(A * v[0] + B * v[1] + C) <= 1e-9 * (abs(A * v[0]) + abs(B * v[1]) + abs(C) + 1)


def _paper_center(pi, pj, pk):
    """Eq. (23) with eq. (22) exactly as printed: C_ij = x_i^2 - x_j^2 + y_i^2 - y_j^2 + r (z_j/l_j - z_i/l_i)."""
    def abc(a, b):
        return (2 * (b[0] - a[0]), 2 * (b[1] - a[1]),
                a[0] ** 2 - b[0] ** 2 + a[1] ** 2 - b[1] ** 2 + R_IMG * (b[2] / b[3] - a[2] / a[3]))
    a1, b1, c1 = abc(pi, pj)
    a2, b2, c2 = abc(pi, pk)
    det = a1 * b2 - b1 * a2
    return np.array([(b1 * c2 - c1 * b2) / det, (c1 * a2 - a1 * c2) / det])


def test_paper_printed_c_ij_is_not_the_radical_centre():
    # Documentation of the typo in eq. (22): with the printed C_ij the point has unequal powers.
    pi = np.array([0.0, 0.0, 3.0, 4.0])  # Delta 3
    pj = np.array([3.0, 0.0, 2.0, 4.0])  # Delta 2
    pk = np.array([0.0, 3.0, 4.0, 8.0])  # Delta 2
    bad = _paper_center(pi, pj, pk)
    pw = [power(bad, p[:2], _delta(p)) for p in (pi, pj, pk)]
    assert abs(pw[0] - pw[1]) > 0.5 and abs(pw[0] - pw[2]) > 0.5
    # Corrected centre by hand, power_i = power_j: x^2 + y^2 - 9 = (x - 3)^2 + y^2 - 4 -> 6 x = 14 ->
    # x = 7/3; likewise with k: y = 7/3.
    np.testing.assert_allclose(radical_center(pi, pj, pk, R_IMG), [7 / 3, 7 / 3], rtol=1e-14)


def test_h_closed_form_equilateral():
    # Three equal circles at the vertices of an equilateral triangle of side s: by symmetry the radical
    # centre is the centroid, at the circumradius s / sqrt(3) from each centre; h = (Delta - M)^2 - s^2 / 3.
    s, M = 2.0, 0.2
    c0 = np.array([0.4, -0.3])
    verts = [c0 + s / np.sqrt(3) * np.array([np.cos(a), np.sin(a)]) for a in (0.3, 0.3 + 2 * np.pi / 3,
                                                                           0.3 + 4 * np.pi / 3)]
    ps = [np.array([v[0], v[1], 3.0, 6.0]) for v in verts]  # Delta = 2
    for i in range(3):
        b = h_ijk(ps[i], ps[(i + 1) % 3], ps[(i + 2) % 3], R_IMG, M)
        np.testing.assert_allclose(b.v, c0, atol=1e-12)
        assert b.h == pytest.approx((2.0 - M) ** 2 - s**2 / 3, rel=1e-12)  # 3.24 - 4/3 = 1.90667


def test_h_sign():
    # v at the origin by symmetry (three equal circles centred on a circle of radius a around it);
    # h > 0 when a < Delta - M, h < 0 when a > Delta - M.
    M = 0.2
    for a, sign in ((1.0, 1), (1.7, 1), (1.9, -1), (2.5, -1)):
        ps = [np.array([a * np.cos(t), a * np.sin(t), 3.0, 6.0]) for t in (0.0, 2.1, 4.2)]  # Delta = 2
        b = h_ijk(ps[0], ps[1], ps[2], R_IMG, M)
        assert np.sign(b.h) == sign
        assert b.h == pytest.approx((2.0 - M) ** 2 - a**2, rel=1e-10)


def test_gradient_matches_central_differences():
    rng = np.random.default_rng(13)
    h = 1e-6
    for _ in range(40):
        pi, pj, pk = _random_triple(rng)
        b = h_ijk(pi, pj, pk, R_IMG, 0.2)
        fd = np.empty(4)
        for c in range(4):
            e = np.zeros(4)
            e[c] = h
            fd[c] = (h_ijk(pi + e, pj, pk, R_IMG, 0.2).h - h_ijk(pi - e, pj, pk, R_IMG, 0.2).h) / (2 * h)
        np.testing.assert_allclose(b.grad, fd, rtol=1e-5, atol=1e-6 * (1 + np.abs(fd).max()))


def test_gradient_of_radical_centre_moves_with_zoom():
    # Zooming agent i in (larger lambda) shrinks Delta_i. |P - c_i|^2 - D_i^2 = |P - c_j|^2 - D_j^2 moves
    # the radical axes towards the smaller circle, so v moves towards c_i (and leaves less margin).
    pi, pj = np.array([0.0, 0.0, 3.0, 6.0]), np.array([3.0, 0.0, 3.0, 6.0])
    pk = np.array([1.5, 2.5, 3.0, 6.0])
    v0 = radical_center(pi, pj, pk, R_IMG)
    v1 = radical_center(pi + np.array([0, 0, 0, 0.5]), pj, pk, R_IMG)
    assert np.linalg.norm(v1 - pi[:2]) < np.linalg.norm(v0 - pi[:2])


@pytest.mark.parametrize("pts", [
    [(0.0, 0.0), (1.0, 1.0), (2.5, 2.5)],  # collinear
    [(0.0, 0.0), (0.0, 0.0), (1.0, 2.0)],  # two coincide
    [(-1.0, 3.0), (0.0, 3.0), (4.0, 3.0)],  # on a horizontal line
])
def test_collinear_centres_raise(pts):
    ps = [np.array([x, y, 3.0, 6.0]) for x, y in pts]
    with pytest.raises(ValueError):
        radical_center(*ps, R_IMG)
    with pytest.raises(ValueError):
        h_ijk(*ps, R_IMG, 0.2)


def test_compiled_barriers_match_the_reference():
    """hole_barriers (the controller's hot path) against the numpy reference for random triangles, batched."""
    rng = np.random.default_rng(11)
    p_i = np.array([0.3, -0.2, 3.0, 4.5])
    pj = np.column_stack([rng.uniform(-4, 4, (50, 2)), rng.uniform(2, 4, 50), rng.uniform(3, 8, 50)])
    pk = np.column_stack([rng.uniform(-4, 4, (50, 2)), rng.uniform(2, 4, 50), rng.uniform(3, 8, 50)])
    pk[0, :2] = p_i[:2] + 2.0 * (pj[0, :2] - p_i[:2])  # collinear: no radical centre
    h, grad, v, ok = hole_barriers(p_i, pj, pk, 4.0, 0.2)
    assert not ok[0]
    with pytest.raises(ValueError):
        reference.h_ijk(p_i, pj[0], pk[0], 4.0, 0.2)
    for t in range(1, 50):
        ref = reference.h_ijk(p_i, pj[t], pk[t], 4.0, 0.2)
        np.testing.assert_allclose(v[t], ref.v, rtol=1e-10, atol=1e-10)
        assert ok[t]
        assert h[t] == pytest.approx(ref.h, rel=1e-10, abs=1e-10)
        np.testing.assert_allclose(grad[t], ref.grad, rtol=1e-9, atol=1e-9 * np.abs(ref.grad).max())


def test_shared_barrier_is_the_same_for_the_three_members_and_below_every_h():
    from gcs.core.barrier import shared_barrier

    rng = np.random.default_rng(14)
    for _ in range(40):
        ps = _random_triple(rng)
        bs = [shared_barrier(ps[a], ps[b], ps[c], R_IMG, 0.2) for a, b, c in ((0, 1, 2), (1, 0, 2), (2, 0, 1))]
        hs = [h_ijk(ps[a], ps[b], ps[c], R_IMG, 0.2).h for a, b, c in ((0, 1, 2), (1, 0, 2), (2, 0, 1))]
        for b in bs:
            assert b.B == pytest.approx(bs[0].B, abs=1e-9 * (1 + abs(bs[0].B)))
        assert bs[0].B <= min(hs) + 1e-12
        assert bs[0].B >= min(hs) - 2 * 0.2 * 0.02 * np.log(3) - 1e-12  # the smooth maximum's price
        # The power of the radical centre is the same from every member, and decides whether it is filled.
        assert bs[1].power == pytest.approx(bs[0].power, abs=1e-9 * (1 + abs(bs[0].power)))


def test_shared_barrier_gradient_matches_central_differences():
    from gcs.core.barrier import shared_barrier

    rng = np.random.default_rng(15)
    eps = 1e-6
    for _ in range(30):
        pi, pj, pk = _random_triple(rng)
        g = shared_barrier(pi, pj, pk, R_IMG, 0.2).grad
        fd = np.empty(4)
        for c in range(4):
            e = np.zeros(4)
            e[c] = eps
            up, down = shared_barrier(pi + e, pj, pk, R_IMG, 0.2), shared_barrier(pi - e, pj, pk, R_IMG, 0.2)
            fd[c] = (up.B - down.B) / (2 * eps)
        np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-6 * (1 + np.abs(fd).max()))
