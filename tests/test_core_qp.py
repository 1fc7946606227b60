"""The filter QP of eq. (21): KKT conditions, brute-force active-set enumeration, fallbacks."""

from __future__ import annotations

from itertools import product

import numpy as np
import pytest

from gcs.core.qp import FilterQP

INF = np.inf


def _brute_force(u_nom, A, lo, hi, w):
    """Exact minimiser of (u - u_nom)^T W (u - u_nom) over lo <= A u <= hi by enumerating active sets:
    every feasible face projection is a candidate, the optimum is the feasible candidate of least cost."""
    Winv = 1.0 / w
    best, best_cost = None, INF
    choices = [[0] + ([-1] if np.isfinite(lo[i]) else []) + ([1] if np.isfinite(hi[i]) else []) for i in range(len(A))]
    for pick in product(*choices):
        act = [i for i, s in enumerate(pick) if s]
        if len(act) > 4:
            continue
        if act:
            As = A[act]
            b = np.array([lo[i] if pick[i] < 0 else hi[i] for i in act])
            G = As @ (Winv[:, None] * As.T)
            if np.linalg.matrix_rank(G) < len(act):
                continue
            mu = np.linalg.solve(G, As @ u_nom - b)
            u = u_nom - Winv * (As.T @ mu)
        else:
            u = u_nom.copy()
        Au = A @ u
        if np.all(Au >= lo - 1e-9 * (1 + np.abs(lo))) and np.all(Au <= hi + 1e-9 * (1 + np.abs(hi))):
            cost = (u - u_nom) @ (w * (u - u_nom))
            if cost < best_cost:
                best, best_cost = u, cost
    return best


def _check_kkt(u, u_nom, A, lo, hi, w, tol=1e-8):
    """Feasibility, stationarity W (u - u_nom) = A^T y, y >= 0 on rows at lo, y <= 0 at hi, 0 elsewhere."""
    Au = A @ u
    scale = 1 + np.abs(Au)
    assert np.all(Au >= lo - tol * scale) and np.all(Au <= hi + tol * scale)
    at_lo = np.abs(Au - lo) <= 1e-7 * scale
    at_hi = np.abs(Au - hi) <= 1e-7 * scale
    act = at_lo | at_hi
    g = w * (u - u_nom)
    if not act.any():
        np.testing.assert_allclose(u, u_nom, rtol=1e-9, atol=1e-12)
        return
    y, *_ = np.linalg.lstsq(A[act].T, g, rcond=None)
    # Stationarity residual, relative to the size of the gradient of the objective.
    assert np.linalg.norm(A[act].T @ y - g) <= 1e-7 * (1 + np.linalg.norm(g))
    ymax = 1 + np.abs(y).max()
    assert np.all(y[at_lo[act] & ~at_hi[act]] >= -1e-7 * ymax)
    assert np.all(y[at_hi[act] & ~at_lo[act]] <= 1e-7 * ymax)


def _random_problem(rng, k):
    A = rng.normal(size=(k, 4))
    u0 = rng.normal(size=4)  # a feasible point
    Au0 = A @ u0
    lo = Au0 - rng.uniform(0.0, 1.0, k)
    hi = Au0 + rng.uniform(0.0, 1.0, k)
    lo[rng.random(k) < 0.3] = -INF
    hi[rng.random(k) < 0.5] = INF
    u_nom = u0 + 3 * rng.normal(size=4)
    return u_nom, A, lo, hi


@pytest.mark.parametrize("w_lambda", [1.0, 1e5])
def test_random_problems_kkt_and_brute_force(w_lambda):
    rng = np.random.default_rng(21)
    qp = FilterQP(8, w_lambda)  # one solver reused, as each agent does
    w = np.array([1.0, 1.0, 1.0, w_lambda])
    active_seen = 0
    for trial in range(60):
        k = 1 + trial % 6
        u_nom, A, lo, hi = _random_problem(rng, k)
        res = qp.solve(u_nom, A, lo, hi, safe=np.full(4, 99.0))
        assert res.status == "solved"
        _check_kkt(res.u, u_nom, A, lo, hi, w)
        ref = _brute_force(u_nom, A, lo, hi, w)
        np.testing.assert_allclose(res.u, ref, rtol=1e-7, atol=1e-7)
        active_seen += not np.allclose(ref, u_nom)
    assert active_seen > 30  # most problems had an active constraint


def test_box_projection_closed_form_with_heavy_zoom_weight():
    # Separable box rows: the W-projection is the componentwise clip whatever W is.
    qp = FilterQP(4, 1e5)
    u_nom = np.array([2.0, -3.0, 0.1, 5.0])
    res = qp.solve(u_nom, np.eye(4), np.array([-1.0, -1.0, -0.5, -2.0]), np.array([1.0, 1.0, 0.5, 2.0]), np.zeros(4))
    np.testing.assert_allclose(res.u, [1.0, -1.0, 0.1, 2.0], atol=1e-10)


def test_heavy_zoom_weight_moves_position_not_zoom():
    # One row u_x + u_lambda >= 1 from u_nom = 0: minimiser of u_x^2 + w u_l^2 on u_x + u_l = 1 is
    # u_x = w / (1 + w), u_l = 1 / (1 + w) (Lagrange: 2 u_x = mu, 2 w u_l = mu).
    w = 1e5
    qp = FilterQP(2, w)
    res = qp.solve(np.zeros(4), np.array([[1.0, 0.0, 0.0, 1.0]]), np.array([1.0]), np.array([INF]), np.zeros(4))
    np.testing.assert_allclose(res.u, [w / (1 + w), 0.0, 0.0, 1 / (1 + w)], rtol=1e-9, atol=1e-12)


def test_feasible_nominal_is_returned_unchanged():
    rng = np.random.default_rng(22)
    qp = FilterQP(6, 1e5)
    for _ in range(10):
        A = rng.normal(size=(6, 4))
        u_nom = rng.normal(size=4)
        lo, hi = A @ u_nom - 0.5, A @ u_nom + np.where(rng.random(6) < 0.5, 0.5, INF)
        res = qp.solve(u_nom, A, lo, hi, np.zeros(4))
        assert res.status == "solved"
        np.testing.assert_allclose(res.u, u_nom, rtol=1e-12, atol=1e-14)


def test_lo_above_hi_falls_back_to_safe():
    qp = FilterQP(3, 1e5)
    safe = np.array([0.0, 0.0, 0.1, -0.2])
    res = qp.solve(np.ones(4), np.eye(4)[:2], np.array([0.0, 1.0]), np.array([1.0, 0.5]), safe)
    assert res.status.startswith("fallback")
    np.testing.assert_array_equal(res.u, safe)


def test_contradictory_rows_fall_back_to_safe():
    # Rows u_x >= 1 and 2 u_x <= -2: each row is satisfiable, together they are not.
    qp = FilterQP(4, 1e5)
    safe = np.array([0.0, 0.0, 0.0, 0.3])
    A = np.array([[1.0, 0.0, 0.0, 0.0], [2.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])
    res = qp.solve(np.zeros(4), A, np.array([1.0, -INF, -1.0]), np.array([INF, -2.0, 1.0]), safe)
    assert res.status.startswith("fallback")
    np.testing.assert_array_equal(res.u, safe)
    # The same solver still answers a feasible problem correctly afterwards.
    ok = qp.solve(np.array([3.0, 0.0, 0.0, 0.0]), A[:1], np.array([-INF]), np.array([1.0]), safe)
    assert ok.status == "solved"
    np.testing.assert_allclose(ok.u, [1.0, 0.0, 0.0, 0.0], atol=1e-9)


@pytest.mark.parametrize("bad", ["u_nom", "A"])
def test_nan_input_falls_back(bad):
    qp = FilterQP(2, 1e5)
    u_nom, A = np.zeros(4), np.eye(4)[:1]
    if bad == "u_nom":
        u_nom = np.array([0.0, np.nan, 0.0, 0.0])
    else:
        A = np.array([[np.nan, 0.0, 0.0, 1.0]])
    safe = np.array([0.0, 0.0, -0.1, 0.0])
    res = qp.solve(u_nom, A, np.array([-1.0]), np.array([1.0]), safe)
    assert res.status.startswith("fallback")
    np.testing.assert_array_equal(res.u, safe)


def test_too_many_rows_raise():
    with pytest.raises(ValueError):
        FilterQP(2, 1.0).solve(np.zeros(4), np.eye(4)[:3], -np.ones(3), np.ones(3), np.zeros(4))


@pytest.mark.parametrize("u_nom", [[2.0, 0.0, 0.0, 0.0], [-2.0, 0.0, 0.0, 0.0]])
def test_equality_row_is_refined_exactly_from_either_side(u_nom):
    # lo == hi: u_x = 1. The optimum is u = (1, 0, 0, 0) from either side; its multiplier has either sign.
    qp = FilterQP(2, 1e5)
    res = qp.solve(np.array(u_nom), np.array([[1.0, 0.0, 0.0, 0.0]]), np.array([1.0]), np.array([1.0]), np.zeros(4))
    assert res.status == "solved"
    np.testing.assert_allclose(res.u, [1.0, 0.0, 0.0, 0.0], atol=1e-8)


def test_equality_row_reports_exact_when_approached_from_above():
    # Equality rows occur in the controller: outside the altitude band both vz bounds clip to -climb.
    qp = FilterQP(2, 1e5)
    res = qp.solve(np.array([2.0, 0.0, 0.0, 0.0]), np.array([[1.0, 0.0, 0.0, 0.0]]), np.array([1.0]),
                   np.array([1.0]), np.zeros(4))
    assert res.exact
