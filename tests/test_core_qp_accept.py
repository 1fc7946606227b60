"""The safety filter's last solver step (gcs/core/qp.py, step 4 of `FilterQP.solve`): OSQP's own answer to the
relaxed problem, used only when it violates no row by more than `ACCEPT`.

No natural input reaches that step: the exact dual active-set method (step 3) settles every relaxed problem
these tests can build, and the refinement after OSQP finds the exact minimiser. So the earlier steps are
made to fail here, each by the smallest patch (the dual method reports "not settled", the refinement finds
nothing) and OSQP's answer is moved off its optimum by a known amount: what is left to test is the decision
the step makes, which is real product code run on a real OSQP solve.
"""

from __future__ import annotations

import numpy as np
import pytest

import gcs.core.qp as qp
from gcs.core.qp import INF, FilterQP

# |u_x| <= 1 hard, u_x >= 3 soft: no answer holds both, so the all-hard problem (step 1) is infeasible and
# the relaxed one decides; its minimiser is u = (1, 0, 0, 0) (the hard row active).
ROWS = np.array([[1.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]])
LO, HI = np.array([-1.0, 3.0]), np.array([1.0, INF])
SOFT = np.array([0.0, 1.0])
SAFE = np.array([0.0, 0.0, -0.5, 0.0])


def _only_step_4(monkeypatch, offset: float) -> None:
    """Steps 1-3 leave the relaxed problem to OSQP; OSQP's answer moved by `offset` along +v_x (out of the
    active hard row u_x <= 1)."""
    relaxed = qp._relaxed

    def unsettled(*args):  # type: ignore[no-untyped-def]
        _, ans, *rest = relaxed(*args)
        return (0, ans, *rest)

    run = qp._Solver.run

    def moved(self):  # type: ignore[no-untyped-def]
        x, status = run(self)
        if x is not None and self.S:  # the relaxed problem's solve, not step 1's
            x = x.copy()
            x[0] += offset
        return x, status

    monkeypatch.setattr(qp, "_relaxed", unsettled)
    monkeypatch.setattr(qp, "refine", lambda *a, **k: None)
    monkeypatch.setattr(qp._Solver, "run", moved)


def _solve() -> qp.QPResult:
    return FilterQP(2, 1.0, soft_rows=1).solve(np.zeros(4), ROWS, LO, HI, SAFE, soft=SOFT)


def test_the_relaxed_problem_without_patches_is_exact():
    # The reference answer of the problem below: u_x at its hard bound, the soft row relaxed by 2.
    res = _solve()
    assert res.status == "solved" and res.exact
    np.testing.assert_allclose(res.u, [1.0, 0.0, 0.0, 0.0], atol=1e-12)


@pytest.mark.parametrize("offset", [1e-6, 1e-4, 1e-2])
def test_an_osqp_answer_off_a_hard_row_by_more_than_accept_falls_back(monkeypatch, offset):
    # 1e-6 is ten times ACCEPT (1e-7): no row may be violated by that much; the caller's safe input instead.
    _only_step_4(monkeypatch, offset)
    res = _solve()
    assert res.status.startswith("fallback: answer violates a row by")
    assert res.violation == pytest.approx(offset, rel=1e-2)
    np.testing.assert_array_equal(res.u, SAFE)


def test_an_osqp_answer_within_accept_is_used_and_not_called_exact(monkeypatch):
    # 1e-8: within ACCEPT; OSQP at tight tolerances adds at most about 1e-9 of its own.
    _only_step_4(monkeypatch, 1e-8)
    res = _solve()
    assert res.status == "solved" and not res.exact
    assert 0 < res.violation <= qp.ACCEPT
    np.testing.assert_allclose(res.u, [1.0, 0.0, 0.0, 0.0], atol=1e-7)
