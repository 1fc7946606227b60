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
    # The projection of (2, 0, 0, 0) on u_x = 1: (1, 0, 0, 0), the row met exactly. (`violation` is that of
    # OSQP's iterate before the exact projection: about 1e-9 here, not the answer's.)
    assert res.exact and res.status == "solved" and res.violation <= 1e-8
    np.testing.assert_allclose(res.u, [1.0, 0.0, 0.0, 0.0], rtol=0, atol=1e-12)


# ---- soft rows (slack with an exact L1 penalty) and the exact dual active-set completion ---------------


def _soft_random(rng, k_hard, k_soft, feasible=True):
    A = rng.normal(size=(k_hard + k_soft, 4))
    u0 = rng.normal(size=4)
    Au0 = A @ u0
    lo = Au0 - rng.uniform(0.0, 1.0, k_hard + k_soft)
    hi = Au0 + rng.uniform(0.0, 1.0, k_hard + k_soft)
    hi[k_hard:] = INF  # soft rows are lower bounds
    if not feasible:
        lo[k_hard:] += rng.uniform(0.5, 3.0, k_soft)  # usually more than the hard rows allow
    soft = np.r_[np.zeros(k_hard), np.ones(k_soft)]
    return u0 + 3 * rng.normal(size=4), A, lo, hi, soft


@pytest.mark.parametrize("w_lambda", [1.0, 1e-6, 1e5])
def test_satisfiable_soft_rows_give_the_all_hard_answer(w_lambda):
    # The exact penalty: when every soft row can hold, the answer is the all-hard one and no slack is used.
    rng = np.random.default_rng(31)
    qp = FilterQP(6, w_lambda, soft_rows=6)
    w = np.array([1.0, 1.0, 1.0, w_lambda])
    for trial in range(40):
        u_nom, A, lo, hi, soft = _soft_random(rng, 1 + trial % 4, 1 + trial % 3)
        res = qp.solve(u_nom, A, lo, hi, np.full(4, 99.0), soft=soft)
        assert res.status == "solved"
        assert res.max_slack <= 1e-7 * (1 + np.abs(lo).max())
        Au = A @ res.u
        assert np.all(Au >= lo - 1e-8 * (1 + np.abs(lo))) and np.all(Au <= hi + 1e-8 * (1 + np.abs(hi)))
        ref = _brute_force(u_nom, A, lo, hi, w)
        ours, theirs = ((x - u_nom) @ (w * (x - u_nom)) for x in (res.u, ref))
        assert ours <= theirs + 1e-7 * (1 + theirs)  # the enumeration is not exact at w 1e-6
        if w_lambda >= 1.0:
            np.testing.assert_allclose(res.u, ref, rtol=1e-6, atol=1e-6)


def test_unsatisfiable_soft_rows_give_way_and_hard_rows_never_do():
    rng = np.random.default_rng(32)
    qp = FilterQP(6, 1e5, soft_rows=6)
    relaxed = 0
    for trial in range(40):
        u_nom, A, lo, hi, soft = _soft_random(rng, 2 + trial % 3, 1 + trial % 4, feasible=False)
        res = qp.solve(u_nom, A, lo, hi, np.full(4, 99.0), soft=soft)
        assert res.status == "solved"  # always an answer
        Au = A @ res.u
        hard = soft == 0
        assert np.all(Au[hard] >= lo[hard] - 1e-9) and np.all(Au[hard] <= hi[hard] + 1e-9)
        # Each soft row holds up to its reported slack (row units), which is never negative.
        assert np.all(res.slack >= 0) and np.all(res.slack[hard] == 0)
        assert np.all(Au[~hard] + res.slack[~hard] >= lo[~hard] - 1e-7 * (1 + np.abs(lo[~hard])))
        relaxed += res.max_slack > 1e-6
    assert relaxed > 10


def test_least_violation_and_priorities_closed_form():
    qp = FilterQP(2, 1.0, soft_rows=2)
    # Hard u_x <= 1, soft u_x >= 3: the answer stops at the hard row, slack 2.
    res = qp.solve(np.zeros(4), np.array([[1.0, 0, 0, 0], [1.0, 0, 0, 0]]), np.array([-INF, 3.0]),
                   np.array([1.0, INF]), np.zeros(4), soft=np.array([0.0, 1.0]))
    np.testing.assert_allclose(res.u, [1.0, 0, 0, 0], atol=1e-9)
    assert res.slack[1] == pytest.approx(2.0, abs=1e-9)
    # Two soft rows in conflict, u_x >= 1 (tier 10) and -u_x >= 1 (tier 1): the higher tier holds.
    res = qp.solve(np.zeros(4), np.array([[1.0, 0, 0, 0], [-1.0, 0, 0, 0]]), np.array([1.0, 1.0]),
                   np.full(2, INF), np.zeros(4), soft=np.array([10.0, 1.0]))
    assert res.u[0] == pytest.approx(1.0, abs=1e-9)
    assert res.slack[0] == pytest.approx(0.0, abs=1e-9) and res.slack[1] == pytest.approx(2.0, abs=1e-9)


def test_a_soft_row_with_an_upper_bound_is_refused():
    with pytest.raises(ValueError):
        FilterQP(2, 1.0, soft_rows=2).solve(np.zeros(4), np.eye(4)[:1], np.zeros(1), np.ones(1), np.zeros(4),
                                            soft=np.ones(1))


def test_cheap_zoom_and_a_huge_nominal_zoom_rate_are_solved():
    # From a random mission: w_lambda (in the lens unit) 2.5e-6, the nominal zoom rate 6.5e4 mm/s against
    # a 2 mm/s limit; OSQP alone hit its iteration limit here (the exact completion answers).
    qp = FilterQP(13, np.array([1.0, 1.0, 1.0, 2.4692e-06]), soft_rows=4)
    oct_ = np.array([[np.cos(a), np.sin(a), 0, 0] for a in np.arange(4) * np.pi / 4])
    A = np.vstack([oct_, np.eye(4)[2:], [[0.91606, -0.072698, 0.7493, -0.44228]]])
    lo = np.r_[np.full(4, -0.92388), -0.5, -1.9652, -0.71761]
    hi = np.r_[np.full(4, 0.92388), 0.5, 2.0, INF]
    u_nom = np.array([-0.17355, -0.048988, 0.16468, 6.4668e4])
    res = qp.solve(u_nom, A, lo, hi, np.zeros(4), soft=np.r_[np.zeros(6), 1.0])
    assert res.status == "solved" and res.exact
    assert res.u[3] <= 2.0 + 1e-9 and A[6] @ res.u >= lo[6] - 1e-9


def test_dual_active_set_is_exact_on_random_projections():
    from gcs.core.qp import _dual_active_set

    rng = np.random.default_rng(33)
    for trial in range(100):
        n, k = 4 + trial % 4, 3 + trial % 8
        A = rng.normal(size=(k, n))
        A /= np.linalg.norm(A, axis=1)[:, None]
        x1 = rng.normal(size=n)
        lo, hi = A @ x1 - rng.uniform(0, 1, k), A @ x1 + rng.uniform(0, 1, k)
        lo[rng.random(k) < 0.3] = -INF
        hi[rng.random(k) < 0.5] = INF
        if trial % 5 == 0:  # a repeated row and an equality row
            A[1], lo[1], hi[1] = A[0], lo[0], hi[0]
            lo[2] = hi[2] = A[2] @ x1
        x0 = x1 + 3 * rng.normal(size=n)
        ok, x, kkt, _ = _dual_active_set(x0, A, lo, hi, 1e-12)
        assert ok and kkt <= 1e-9
        if n == 4:
            np.testing.assert_allclose(x, _brute_force(x0, A, lo, hi, np.ones(4)), atol=1e-7)


@pytest.mark.parametrize("price", [0.3, 0.7, 2.0])
def test_a_priced_request_is_met_as_far_as_its_price(price):
    # min (u_x - 0)^2 / 2 + price * max(0, 1 - u_x) under |u_x| <= 1.5: u_x = min(price, 1).
    qp = FilterQP(2, 1.0, soft_rows=2)
    A = np.array([[1.0, 0, 0, 0], [1.0, 0, 0, 0]])
    res = qp.solve(np.zeros(4), A, np.array([-1.5, 1.0]), np.array([1.5, INF]), np.zeros(4),
                   soft=np.array([0.0, 0.1]), price=np.array([0.0, price]))
    assert res.status == "solved"
    assert res.u[0] == pytest.approx(min(price, 1.0), abs=1e-6)
    assert res.slack[1] == pytest.approx(max(0.0, 1.0 - price), abs=1e-6)


def test_a_request_missed_at_the_all_hard_answer_skips_osqp_with_the_same_answer(monkeypatch):
    """A request far from holding at the all-hard answer sends the filter straight to the relaxed
    problem (no OSQP solve); the answer is the one the full path gives."""
    import gcs.core.qp as Q

    runs = []
    run = Q._Solver.run  # every OSQP solve goes through it
    monkeypatch.setattr(Q._Solver, "run", lambda self: runs.append(1) or run(self))
    A = np.array([[1.0, 0, 0, 0], [1.0, 0, 0, 0], [0.0, 1.0, 0, 0]])
    lo, hi = np.array([-1.5, 1.0, -0.2]), np.array([1.5, INF, INF])
    soft, price = np.array([0.0, 0.1, 1.0]), np.array([0.0, 0.6, 0.0])
    u_nom = np.array([0.0, -1.0, 0.0, 0.0])
    fast = FilterQP(2, 1.0, soft_rows=2).solve(u_nom, A, lo, hi, np.zeros(4), soft=soft, price=price)
    assert not runs
    # (The independent expectation is the closed form at the end: u_x = price 0.6, u_y = -0.2; the
    # comparison with the full path below is a consistency test of two product paths.)
    # The path after the compiled front (`_front` has REQUEST_MISS compiled in), told never to skip.
    monkeypatch.setattr(Q, "REQUEST_MISS", INF)
    full = FilterQP(2, 1.0, soft_rows=2)._solve_osqp(u_nom, A, lo, hi, np.zeros(4), soft, price)
    assert runs
    assert fast.status == full.status == "solved"
    np.testing.assert_allclose(fast.u, full.u, rtol=0, atol=1e-12)
    assert fast.u[0] == pytest.approx(0.6, abs=1e-6) and fast.u[1] == pytest.approx(-0.2, abs=1e-9)


def test_a_feasible_nominal_runs_no_solver(monkeypatch):
    """u_nom inside every row is the answer itself, without an OSQP solve."""
    import gcs.core.qp as Q

    runs = []
    run = Q._Solver.run  # every OSQP solve goes through it
    monkeypatch.setattr(Q._Solver, "run", lambda self: runs.append(1) or run(self))
    u_nom = np.array([0.1, -0.2, 0.05, 0.3])
    res = FilterQP(2, 0.5, soft_rows=2).solve(u_nom, np.eye(4)[:3], np.full(3, -1.0), np.array([1.0, 1.0, INF]),
                                              np.zeros(4), soft=np.array([0.0, 0.0, 1.0]))
    assert not runs and res.status == "solved" and res.exact
    # The answer is u_nom itself (up to the rounding of the solver's scaling there and back: one ulp).
    np.testing.assert_allclose(res.u, u_nom, rtol=2.3e-16, atol=0)


def _random_filter_problem(rng, p_request: float, nominal: float):
    """A random filter problem of 2-8 rows: the first hard, about half soft (with bounds of the kind the
    controller gives: hard rows boxed, soft rows bounded below), a soft row a request with probability
    p_request; u_nom of scale `nominal`. (A, lo, hi, tiers, prices, u_nom)."""
    k = int(rng.integers(2, 9))
    A = rng.normal(size=(k, 4))
    tiers = np.where(rng.random(k) < 0.5, 1.0, 0.0)
    tiers[0] = 0.0
    prices = np.where((tiers > 0) & (rng.random(k) < p_request), rng.uniform(0.05, 2.0, k), 0.0)
    tiers[prices > 0] = 0.1
    lo = rng.normal(size=k) - np.where(tiers > 0, 0.0, 1.0)
    hi = np.where(tiers > 0, INF, lo + rng.uniform(0.5, 3.0, k))
    return A, lo, hi, tiers, prices, nominal * rng.normal(size=4)


def test_the_compiled_front_answers_as_the_solver_path_does():
    """`_front` (no OSQP) and `_solve_osqp` (the path after it) give the same answer, to the last bit,
    on random problems `_front` settles: u_nom inside every row, and requests missed at the all-hard answer."""
    import gcs.core.qp as Q

    rng = np.random.default_rng(5)
    settled = 0
    for _ in range(300):
        A, lo, hi, tiers, prices, u_nom = _random_filter_problem(rng, 0.5, 1.0)
        qp = FilterQP(8, 0.3, soft_rows=8)
        code, u, slack, _ = Q._front(A, lo, hi, u_nom, tiers, prices, qp.scale, qp.rows, qp.soft_rows, qp.infty)
        if code != Q._F_DONE:
            continue
        settled += 1
        if not np.any(prices > 0):  # independently: u_nom inside every row is its own answer (to an ulp)
            np.testing.assert_allclose(u, u_nom, rtol=4.5e-16, atol=1e-300)
        # A consistency test of two product paths (`solve` with and without the compiled front).
        full = qp._solve_osqp(u_nom, A, lo, hi, np.zeros(4), tiers, prices)
        assert full.status == "solved"
        np.testing.assert_array_equal(u, full.u)
        np.testing.assert_array_equal(slack, full.slack)
    assert settled > 30


def test_step_one_on_osqp_answers_as_the_solver_path_does():
    """The filter's step 1 as `solve` runs it (the problem packed by `_front`, OSQP, then the refinement
    and checks in one compiled call) gives `_solve_osqp`'s answer to the last bit, on random problems that
    need OSQP; each path on its own filters (OSQP warm-starts from its last answer)."""
    import gcs.core.qp as Q

    rng = np.random.default_rng(21)
    need = checked = 0
    for _ in range(300):
        A, lo, hi, tiers, prices, u_nom = _random_filter_problem(rng, 0.3, 3.0)
        fast, full = FilterQP(8, 0.3, soft_rows=8), FilterQP(8, 0.3, soft_rows=8)
        code = Q._front(A, lo, hi, u_nom, tiers, prices, fast.scale, fast.rows, fast.soft_rows, fast.infty)[0]
        if code != Q._F_OSQP:
            continue
        need += 1
        a = fast.solve(u_nom, A, lo, hi, np.zeros(4), soft=tiers, price=prices)
        # Independently: with no request, where every row can hold at once the answer is the minimiser
        # with every row hard (the exact L1 penalty), found by enumerating active sets in W = diag(1, 1, 1, 0.3).
        if not np.any(prices > 0):
            brute = _brute_force(u_nom, A, lo, hi, np.array([1.0, 1.0, 1.0, 0.3]))
            if brute is not None:
                checked += 1
                assert a.status == "solved"
                np.testing.assert_allclose(a.u, brute, rtol=0, atol=1e-7 * (1 + np.abs(brute).max()))
        # A consistency test of two product paths (`solve`'s compiled step 1 and `_solve_osqp`'s).
        b = full._solve_osqp(u_nom, A, lo, hi, np.zeros(4), tiers, prices)
        assert (a.status, a.exact, a.violation) == (b.status, b.exact, b.violation)
        np.testing.assert_array_equal(a.u, b.u)
        np.testing.assert_array_equal(a.slack, b.slack)
    assert need > 100 and checked > 30
