"""The per-agent safety filter, eq. (21) with soft barrier rows: the input closest to the nominal one in
the metric W that satisfies every hard row, and every soft row as far as the hard rows allow.

    min  (u - u_nom)^T W (u - u_nom) + sum_t rho_t s_t + |s|^2 / 2
    s.t. lo_h <= A_h u <= hi_h                      (hard rows: the limits)
         lo_s <= A_s u + n_s s,  s >= 0             (soft rows: the barriers, one slack each)

u = (vx, vy, vz, dlambda/dt) [m/s, m/s, m/s, lens unit/s]; W = diag(weights) (the controller passes its
metric, see `ControllerConfig.metric`; a scalar w means diag(1, 1, 1, w)). The slack s_t is measured in
the solver's scaled units (n_s: the row's norm there) and reported in the row's own units.

Priorities: the hard rows are never relaxed (the caller keeps them jointly feasible: u = 0 or a braking
input satisfies them). When every soft row can hold too, the answer is the all-hard one (slack 0):
the L1 penalty is exact. Otherwise the soft rows give way, by (nearly) the least L1 relaxation weighted
by rho_t = RHO (1 + |v_nom|) tier_t (a row of a higher tier gives way last); |s|^2 / 2 makes the
problem strictly convex. A soft row given a finite `price` is a request instead: relaxed at that price,
met only as far as that is worth it (not part of the all-hard problem).

The solver works in v = sqrt(W) u, with unit-norm rows, so that a heavy or a light zoom weight does not
wreck the conditioning. In order, the first answer that passes its check is used:
0. u_nom itself, when it satisfies every row (requests included): then it is the exact answer, and
   no solver runs;
1. every row hard, on OSQP (one solver per agent and soft-row capacity, set up once with a fixed
   sparsity pattern and only updated): the rows active at its answer are taken as the active set and
   the projection onto them is solved exactly; used if it satisfies the KKT conditions (every row
   feasible to 1e-10, every multiplier of the right sign);
2. the same problem by the exact dual active-set method (Goldfarb-Idnani, `_dual_active_set`, finite,
   with its own KKT certificate), which also proves it infeasible when it is (skipped when step 1's
   exact answer only failed a request: the minimiser is unique, the method would find it again);
3. the soft problem, x = (v, s), by the dual active-set method: always feasible, so it always ends;
4. the soft problem on OSQP at tight tolerances, refined; its own answer if within `ACCEPT`;
5. else the fallback: the caller's `safe` input, with the reason in the status (the controller logs it
   as a `qp_fallback` event).
Steps 0, 2 (when a request fails at the all-hard answer) and the set-up of step 1 run in one compiled call
(`_front`), OSQP's step 1 in Python on the problem it packed, the refinement and checks after it in one
more (`_after_first`). The controller's compiled decision (`gcs.core.controller._decide_nb`) calls
`_front` itself and hands `solve` only the problems `_front` does not settle: the QP's sequence is here
alone.
OSQP's own polishing is off: in osqp 1.1 it prints to stdout whenever no row is active, whatever
`verbose` says (osqp issue #785), and it can accept a polished point far outside tolerance (#790).
OSQP runs at eps 1e-5 and at most 200 iterations: it only has to find the active set (when it needs
more, the problem is badly scaled or degenerate, and the dual active-set method is faster).
"""

from __future__ import annotations

import ctypes
import math
import signal
from typing import NamedTuple

import numpy as np
import osqp
import scipy.sparse as sp
from numba import njit

# OSQP at moderate tolerance usually finds the active set, which `refine` then solves exactly; when it
# does not, the dual active-set method does (see the module docstring).
SETTINGS = {"eps_abs": 1e-5, "eps_rel": 1e-5, "polishing": False, "max_iter": 200,
            "verbose": False, "warm_starting": True}
# OSQP's C solve installs its own SIGINT handler for its length (ctrlc.c: it only sets a flag; the solve
# stops with status OSQP_SIGINT, or finishes if the signal came after its last check): a Ctrl-C there
# never reaches Python. `run` asks that flag after each solve and delivers the signal again (issue 18).
_osqp_interrupted = getattr(ctypes.CDLL(osqp.ext_builtin.__file__), "osqp_is_interrupted", lambda: 0)
TIGHT = {"eps_abs": 1e-9, "eps_rel": 1e-9}
LOOSE = {"eps_abs": SETTINGS["eps_abs"], "eps_rel": SETTINGS["eps_rel"]}
# The rows within these distances of a bound at OSQP's answer are tried in turn as the active set.
ACTIVE_TOLS = (1e-6, 1e-5, 1e-4, 1e-3)
# A returned u is accepted only if no row is violated by more than this (rows of unit norm in v).
ACCEPT = 1e-7
# The penalty of a soft row, per unit of its tier, in the scaled problem: RHO (1 + |v_nom|_inf). It only
# matters when the soft rows cannot all hold (otherwise steps 1-2 give the all-hard answer): a
# multiplier of the all-hard problem is about |v - v_nom| over the sine of the angle between active rows,
# so a violation is traded for moving closer to u_nom only at rates beyond that.
RHO = 1e4
PRICED_SLACK = 1e3
# A request missed by more than this (times 1 + |v0|_inf, rows of unit norm in v) at the all-hard problem's
# exact answer is missed at any of its exact answers (they differ by the KKT tolerances, about 1e-9).
REQUEST_MISS = 1e-6
INF = math.inf


@njit(cache=True)
def _refine(v0: np.ndarray, A: np.ndarray, lo: np.ndarray, hi: np.ndarray, v: np.ndarray, tol: float,
            sign_tol: float) -> tuple[bool, np.ndarray]:
    """Exact minimiser of |v - v0|^2 over lo <= A v <= hi, guessed from an approximate one `v`: project v0
    onto the rows active at v (within tol); (True, point) if that point satisfies the KKT conditions
    (every row feasible, every multiplier of the right sign to within sign_tol)."""
    k = A.shape[0]
    Av = A @ v
    at_lo = Av - lo <= tol
    at_hi = hi - Av <= tol
    act = np.flatnonzero(at_lo | at_hi)
    cand = v0.copy()
    if act.size:
        As = A[act]
        bs = np.where(at_lo[act], lo[act], hi[act])
        mu = np.linalg.lstsq(As @ As.T, As @ v0 - bs)[0]
        cand = v0 - As.T @ mu
        for q in range(act.size):
            r = act[q]
            if at_lo[r] and at_hi[r]:
                continue  # an equality row's multiplier may have either sign
            # Lower-bound rows need mu <= 0, upper-bound rows mu >= 0 (v = v0 + A^T y, y >= 0 on lower).
            if (-mu[q] if at_lo[r] else mu[q]) < -sign_tol:
                return False, cand
    Ac = A @ cand
    limit = 1e-10 if act.size else 1e-12
    for r in range(k):
        if lo[r] - Ac[r] > limit or Ac[r] - hi[r] > limit:
            return False, cand
    return True, cand


@njit(cache=True)
def _dual_active_set(x0: np.ndarray, A: np.ndarray, lo: np.ndarray, hi: np.ndarray, tol: float
                     ) -> tuple[bool, np.ndarray, float, np.ndarray]:
    """The exact minimiser of |x - x0|^2 / 2 over lo <= A x <= hi by the dual active-set method of
    Goldfarb and Idnani (1983) with the identity Hessian: start at x0, add the most violated row, step
    along its normal projected on the active rows' null space, dropping active rows whose multiplier
    would turn negative, until no row is violated by more than tol. Finite; (False, x) if the rows are
    infeasible (or it does not finish in 20 (k + n) steps). The third value is the KKT residual of the
    answer: |x - x0 - sum_j u_j n_j| (stationarity with the method's own multipliers u >= 0, n_j the active
    rows' inward normals), which `FilterQP` checks; the fourth the final active set (signed: +(r + 1)
    for a lower bound of row r, -(r + 1) for an upper one)."""
    k, n = A.shape
    x = x0.copy()
    act = np.zeros(n + 1, dtype=np.int64)  # active rows, signed: +(r + 1) lower bound, -(r + 1) upper
    u = np.zeros(n + 1)  # their multipliers (>= 0)
    q = 0
    for _ in range(20 * (k + n)):
        # The most violated row, oriented as n_p . x >= b_p.
        worst, p, sgn = tol, -1, 0
        Ax = A @ x
        for r in range(k):
            if lo[r] - Ax[r] > worst:
                worst, p, sgn = lo[r] - Ax[r], r, 1
            elif Ax[r] - hi[r] > worst:
                worst, p, sgn = Ax[r] - hi[r], r, -1
        if p < 0:
            res = x - x0
            for j in range(q):
                rj = abs(act[j]) - 1
                res -= u[j] * (A[rj] if act[j] > 0 else -A[rj])
                if u[j] < -1e-12:
                    return False, x, np.inf, act[:q].copy()
            return True, x, float(np.sqrt(res @ res)), act[:q].copy()
        npv = sgn * A[p]
        bp = lo[p] if sgn > 0 else -hi[p]
        up = 0.0
        for _inner in range(2 * n + 2):
            if q > 0:
                N = np.empty((n, q))
                for j in range(q):
                    rj = abs(act[j]) - 1
                    N[:, j] = A[rj] if act[j] > 0 else -A[rj]
                G = N.T @ N
                rr = np.linalg.lstsq(G, N.T @ npv)[0]
                z = npv - N @ rr
            else:
                rr = np.zeros(0)
                z = npv.copy()
            t1, drop = np.inf, -1
            for j in range(q):
                if rr[j] > 1e-12 and u[j] / rr[j] < t1:
                    t1, drop = u[j] / rr[j], j
            zz = float(z @ z)
            # n_p in the span of the active rows (to rounding): only the multipliers move.
            t2 = max(bp - float(npv @ x), 0.0) / zz if zz > 1e-18 * float(npv @ npv) else np.inf
            t = min(t1, t2)
            if t == np.inf:
                return False, x, np.inf, act[:q].copy()
            if t2 < np.inf:
                x = x + t * z
            for j in range(q):
                u[j] -= t * rr[j]
            up += t
            if t2 <= t1:  # full step: p joins the active set
                if q < n + 1:
                    act[q] = (p + 1) * sgn
                    u[q] = up
                    q += 1
                break
            # partial step: the row whose multiplier reached 0 leaves
            for j in range(drop, q - 1):
                act[j] = act[j + 1]
                u[j] = u[j + 1]
            q -= 1
    return False, x, np.inf, act[:q].copy()


@njit(cache=True)
def _project_on(x0: np.ndarray, A: np.ndarray, lo: np.ndarray, hi: np.ndarray, act: np.ndarray,
                sign_tol: float) -> tuple[bool, np.ndarray]:
    """The projection of x0 on the rows of the signed active set `act` (see `_dual_active_set`) held as
    equalities; (True, point) when it satisfies the KKT conditions of min |x - x0|^2 over lo <= A x <= hi."""
    q = act.size
    cand = x0.copy()
    if q:
        N = np.empty((q, A.shape[1]))
        b = np.empty(q)
        for j in range(q):
            r = abs(act[j]) - 1
            N[j] = A[r] if act[j] > 0 else -A[r]
            b[j] = lo[r] if act[j] > 0 else -hi[r]
        mu = np.linalg.lstsq(N @ N.T, b - N @ x0)[0]  # x = x0 + N^T mu, mu >= 0
        cand = x0 + N.T @ mu
        for j in range(q):
            if mu[j] < -sign_tol:
                return False, cand
    Ac = A @ cand
    for r in range(A.shape[0]):
        if lo[r] - Ac[r] > 1e-10 or Ac[r] - hi[r] > 1e-10:
            return False, cand
    return True, cand


class QPResult(NamedTuple):
    """u: (4,) the input to apply; status: "solved", or "fallback: <why>" when `safe` was used;
    violation: the largest row violation of the solver's answer (before any fallback);
    exact: True when the answer was refined to satisfy the KKT conditions exactly;
    slack: (k,) how much each row was relaxed, in the row's own units (0 for hard rows)."""

    u: np.ndarray
    status: str
    violation: float
    exact: bool = False
    slack: np.ndarray | None = None

    @property
    def max_slack(self) -> float:
        return float(np.max(self.slack, initial=0.0)) if self.slack is not None else 0.0


def _violation(Ax: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    return float(max(np.max(lo - Ax, initial=0.0), np.max(Ax - hi, initial=0.0)))


def refine(v0: np.ndarray, A: np.ndarray, lo: np.ndarray, hi: np.ndarray, v: np.ndarray,
           tol: float | tuple[float, ...] = ACTIVE_TOLS, scale: float | None = None) -> np.ndarray | None:
    """Exact minimiser of |v - v0|^2 over lo <= A v <= hi guessed from an approximate one `v`: project
    v0 onto the rows active at v (within each tol in turn); return the first projection that satisfies
    the KKT conditions, else None. A multiplier of the wrong sign is tolerated up to 1e-9 scale (default
    1 + |v0|_inf; multipliers are distances in v)."""
    v0c, Ac, loc, hic, vc = (np.ascontiguousarray(x, dtype=float) for x in (v0, A, lo, hi, v))
    sign_tol = 1e-9 * (1.0 + float(np.max(np.abs(v0))) if scale is None else scale)
    for t in (tol,) if isinstance(tol, float) else tol:
        ok, cand = _refine(v0c, Ac, loc, hic, vc, float(t), sign_tol)
        if ok:
            return cand
    return None


def _weights(weights: float | np.ndarray) -> np.ndarray:
    w = np.asarray(weights, dtype=float)
    if w.ndim == 0:
        w = np.array([1.0, 1.0, 1.0, float(w)])
    if w.shape != (4,) or not np.all(np.isfinite(w)) or np.any(w <= 0):
        raise ValueError(f"QP weights {weights!r}: expected a positive number or 4 positive numbers")
    return w


class FilterQP:
    """One agent's filter with room for `rows` hard rows and `soft_rows` soft rows (unused ones are
    made free). weights: the metric W, a scalar w_lambda (W = diag(1, 1, 1, w_lambda)) or (4,)."""

    def __init__(self, rows: int, weights: float | np.ndarray, soft_rows: int = 0):
        self.rows = int(rows)
        self.soft_rows = int(soft_rows)
        self.weights = _weights(weights)
        self.scale = np.sqrt(self.weights)
        # One OSQP solver per soft-row capacity (0, 2, 4, 8, ... up to soft_rows), set up on first use,
        # each updated in place afterwards: a few barrier rows do not pay for the largest problem.
        self._solvers: dict[tuple[int, bool], _Solver] = {}
        self._by_count: dict[tuple[int, bool], _Solver] = {}
        self.infty = self._solver_for(0, hard=True).infty  # OSQP's infinity

    def _solver_for(self, ns: int, hard: bool = False) -> _Solver:
        """The OSQP problem for ns soft rows: with them as hard rows (hard=True), or relaxed by slacks."""
        found = self._by_count.get((ns, hard))
        if found is not None:
            return found
        cap = 0 if ns == 0 else min(max(2, 1 << (ns - 1).bit_length()), self.soft_rows)
        key = (cap, hard)
        if key not in self._solvers:
            self._solvers[key] = _Solver(self.rows + cap, 0) if hard else _Solver(self.rows, cap)
        self._by_count[(ns, hard)] = self._solvers[key]
        return self._solvers[key]

    def run_first(self, ns: int, vec: np.ndarray) -> tuple[np.ndarray | None, str]:
        """OSQP on step 1's problem as `_front` packs it, ns soft rows held hard: (answer or None, status)."""
        return self._solver_for(ns, hard=True).run_packed(vec)

    def solve(self, u_nom: np.ndarray, A: np.ndarray, lo: np.ndarray, hi: np.ndarray,
              safe: np.ndarray, soft: np.ndarray | None = None, price: np.ndarray | None = None) -> QPResult:
        """Filter u_nom (4,) through lo <= A u <= hi, A: (k, 4). soft: (k,) penalty tier of each row, 0 for
        a hard row (default: every row hard); a soft row must have hi = +inf. price: (k,) optional; a soft
        row with price > 0 is a *request*, relaxed at that price (per unit of the row's violation, in the
        units of the objective (u - u_nom)^T W (u - u_nom) / 2) instead of the exact penalty: the answer
        meets it only as far as that is worth it. `safe` (4,) is the defined input returned when the
        solver fails or its answer is off (then status says why)."""
        A = np.ascontiguousarray(A, dtype=float).reshape(-1, 4)
        lo = np.ascontiguousarray(lo, dtype=float).reshape(-1)
        hi = np.ascontiguousarray(hi, dtype=float).reshape(-1)
        u_nom = np.ascontiguousarray(u_nom, dtype=float).reshape(4)
        k = A.shape[0]
        tiers = np.zeros(k) if soft is None else np.ascontiguousarray(soft, dtype=float).reshape(k)
        prices = np.zeros(k) if price is None else np.ascontiguousarray(price, dtype=float).reshape(k)
        safe = np.asarray(safe, float)
        # The answers found without OSQP (u_nom itself; the relaxed problem when a request fails at the
        # all-hard answer) in one compiled call: per agent, the set-up cost more than the solve.
        code, u_fast, slack_fast, vec = _front(A, lo, hi, u_nom, tiers, prices, self.scale, self.rows, self.soft_rows,
                                               self.infty)
        if code == _F_DONE:
            return QPResult(u_fast, "solved", 0.0, True, slack_fast)
        if code == _F_OSQP:
            # Step 1 with what `_front` built: OSQP on the all-hard problem, then its answer refined and
            # checked in one compiled call; `_solve_osqp` goes on from step 2 when that does not settle it.
            x, status_text = self.run_first(int(slack_fast[0]), vec)
            stage, ans, violation, slack = _after_first(A, lo, hi, u_nom, tiers, prices, self.scale,
                                                        x if x is not None else _NO_X, x is not None)
            if stage:
                return QPResult(ans, "solved", violation, True, slack)
            return self._solve_osqp(u_nom, A, lo, hi, safe, tiers, prices, first_status=status_text)
        if code == _F_TOO_MANY_HARD or code == _F_TOO_MANY_SOFT:
            n_rows = int(slack_fast[0])
            if code == _F_TOO_MANY_HARD:
                raise ValueError(f"{n_rows} hard constraint rows, the filter was built for {self.rows}")
            raise ValueError(f"{n_rows} soft constraint rows, the filter was built for {self.soft_rows}")
        if code == _NON_FINITE:
            return QPResult(safe, "fallback: non-finite input", INF, slack=np.zeros(k))
        if code == _SOFT_BOUNDED:
            raise ValueError("a soft row must have no upper bound")
        if code == _CONTRADICTORY:
            return QPResult(safe, "fallback: contradictory bounds", INF, slack=np.zeros(k))
        return self._solve_osqp(u_nom, A, lo, hi, safe, tiers, prices)

    def _solve_osqp(self, u_nom: np.ndarray, A: np.ndarray, lo: np.ndarray, hi: np.ndarray, safe: np.ndarray,
                    tiers: np.ndarray, prices: np.ndarray, first_status: str | None = None) -> QPResult:
        """`solve` from step 1 on, for the problems `_front` left (valid input that u_nom does not
        satisfy and the relaxed problem did not settle beforehand): the same compiled pieces. With
        first_status (OSQP's status in step 1), step 1 has been run and did not settle it: from step 2."""
        k = A.shape[0]
        An, lo_n, hi_n, norm = _scaled(A, lo, hi, self.scale)
        _, v0, scale, hard_idx, soft_idx, first_idx, req_idx = _prepare(A, An, lo, hi, lo_n, hi_n, self.scale,
                                                                        u_nom, tiers, prices)
        nh, ns = hard_idx.size, soft_idx.size

        def result(u_v: np.ndarray, violation: float, exact: bool) -> QPResult:
            u = u_v / self.scale
            return QPResult(u, "solved", violation, exact, _slack(A, lo, soft_idx, u))

        # 1. Every row hard but the requests: OSQP (well scaled, fast), its active set solved exactly and
        #    KKT-checked. When the soft rows can all hold this is the answer (the exact penalty's, for any
        #    large rho), provided the requests hold there too (then they cost nothing). If OSQP does not
        #    settle it (in at most 200 iterations), the exact dual active-set method on the same rows
        #    (which also proves them infeasible when they are), unless the refinement already found the
        #    (unique) minimiser and a request fails there.
        A1, l1, h1 = An[first_idx], lo_n[first_idx], hi_n[first_idx]
        # With requests, the all-hard answer is first found by the dual active-set method: when it misses
        # a request by far more than two exact answers can differ (REQUEST_MISS), step 1 cannot answer
        # (OSQP and its refinement would find the same point, to rounding), and step 2 follows at once.
        if first_status is not None:
            status_text = first_status
        elif req_idx.size == 0 or not _misses_requests(v0, A1, l1, h1, An[req_idx], lo_n[req_idx],
                                                       REQUEST_MISS * scale):
            first = self._solver_for(first_idx.size - nh, hard=True)
            x, status_text = first.solve_hard(A1, l1, h1, v0)
            stage, ans, violation = _first_stage(v0, A1, l1, h1, An[req_idx], lo_n[req_idx],
                                                 x if x is not None else v0, x is not None, scale)
            if stage:
                return result(ans, violation, True)
        else:
            status_text = "not run (a request fails at the all-hard answer)"
        # 2. The soft rows relaxed (`_relaxed`), by the dual active-set method.
        stage, ans, x0, Ak, lk, hk, rho, coef = _relaxed(v0, An, lo_n, hi_n, norm, hard_idx, soft_idx, tiers,
                                                         prices, scale)
        if stage == 1:
            return result(ans[:4], 0.0, True)
        feasible = ans if stage == 2 else None  # feasible but not certified optimal: kept in case OSQP fails
        # 3. The relaxed problem on OSQP at tight tolerances, refined; its answer if within ACCEPT.
        An_h, lo_h, hi_h = An[hard_idx], lo_n[hard_idx], hi_n[hard_idx]
        second = self._solver_for(ns)
        second.load(An_h, lo_h, hi_h, An[soft_idx], lo_n[soft_idx], v0, rho, coef)
        second.osqp.update_settings(**TIGHT)
        try:
            x, status_text = second.run()
        finally:
            second.osqp.update_settings(**LOOSE)
        if x is not None:
            xs = x[np.r_[0:4, 4:4 + ns]]
            violation = _violation(Ak @ xs, lk, hk)
            exact = refine(x0, Ak, lk, hk, xs, scale=scale)
            if exact is not None:
                return result(exact[:4], violation, True)
            if violation <= ACCEPT:
                return result(xs[:4], violation, False)
        if feasible is not None:  # every row held by the dual active-set method's answer
            return result(feasible[:4], 0.0, False)
        if x is None:
            return QPResult(safe, f"fallback: OSQP {status_text}", INF, slack=np.zeros(k))
        return QPResult(safe, f"fallback: answer violates a row by {violation:.2e}", violation, slack=np.zeros(k))


def warm_up() -> None:
    """Load (or compile) every kernel that `FilterQP.solve` calls from Python, on a filter of its own (an
    agent's filter warm-starts from its last answer: solving on it would change what it does next).
    A kernel that only compiled code calls is part of its caller's cache entry, so numba loads the ones
    below only when Python first calls them: mid-flight, the first time some agent's filter goes past
    step 1 (57-64 ms of one control step, measured). `gcs.run.agent.warm_up` calls this; the test of the
    run's warm-up checks that a flight and every step of the filter load nothing more."""
    qp = FilterQP(2, 1.0, soft_rows=2)
    zero = np.zeros(4)
    x = np.array([[1.0, 0.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]])
    lo, hi = np.array([-1.5, 1.0, -0.2]), np.array([1.5, INF, INF])
    # |u_x| <= 1.5 hard, u_x >= 1 and u_y >= -0.2 soft: step 1 holds them all. With u_x >= 1 a request
    # (priced), the all-hard answer misses it: `_front` skips to the relaxed problem; the path after it
    # looks first (`_misses_requests`).
    u_nom, tiers, prices = np.array([0.0, -1.0, 0.0, 0.0]), np.array([0.0, 0.1, 1.0]), np.array([0.0, 0.6, 0.0])
    qp.solve(u_nom, x, lo, hi, zero, soft=np.array([0.0, 1.0, 1.0]))
    qp.solve(u_nom, x, lo, hi, zero, soft=tiers, price=prices)
    qp._solve_osqp(u_nom, x, lo, hi, zero, tiers, prices)
    # u_x <= 1 hard, u_x >= 3 soft: no answer holds both; from step 1's answer and without it (`_scaled`,
    # `_prepare`, `_relaxed`, `_slack`).
    two, lo2, hi2, soft2 = x[:2], np.array([-INF, 3.0]), np.array([1.0, INF]), np.array([0.0, 1.0])
    qp.solve(zero, two, lo2, hi2, zero, soft=soft2)
    qp._solve_osqp(zero, two, lo2, hi2, zero, soft2, np.zeros(2))
    # Step 4's refinement of OSQP's answer to the relaxed problem.
    refine(np.zeros(5), np.eye(5), np.full(5, -1.0), np.ones(5), np.zeros(5), scale=1.0)


# `_front`'s codes beyond `_prepare`'s: answered; too many hard or soft rows (their number returned);
# step 1 on OSQP, its problem packed (`_packed_first`).
_F_DONE, _F_TOO_MANY_HARD, _F_TOO_MANY_SOFT, _F_OSQP = 10, 11, 12, 13
_NO_X = np.zeros(4)  # `_after_first`'s x when OSQP gave no answer (not read)


@njit(cache=True)
def _einsum_sq(row: np.ndarray) -> float:
    """sum(row**2) of a contiguous row."""
    acc = 0.0
    for j in range(row.size):
        acc += row[j] * row[j]
    return acc


@njit(cache=True)
def _scaled(A: np.ndarray, lo: np.ndarray, hi: np.ndarray, sqrtw: np.ndarray
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The rows A (k, 4) in v = sqrt(W) u scaled to unit norm, their bounds, and the norms (k,) (1 for a
    zero row)."""
    k = A.shape[0]
    An = np.empty((k, 4))
    lo_n = np.empty(k)
    hi_n = np.empty(k)
    norm = np.empty(k)
    av = np.empty(4)
    for r in range(k):
        for c in range(4):
            av[c] = A[r, c] / sqrtw[c]
        nr = math.sqrt(_einsum_sq(av))
        if nr == 0.0:
            nr = 1.0
        norm[r] = nr
        for c in range(4):
            An[r, c] = av[c] / nr
        lo_n[r] = lo[r] / nr
        hi_n[r] = hi[r] / nr
    return An, lo_n, hi_n, norm


@njit(cache=True)
def _matvec(A: np.ndarray, u: np.ndarray) -> np.ndarray:
    """A @ u for A (k, 4), u (4,)."""
    k = A.shape[0]
    out = np.empty(k)
    for r in range(k):
        out[r] = A[r, 0] * u[0] + A[r, 1] * u[1] + A[r, 2] * u[2] + A[r, 3] * u[3]
    return out


@njit(cache=True)
def _slack(A: np.ndarray, lo: np.ndarray, soft_idx: np.ndarray, u: np.ndarray) -> np.ndarray:
    """(k,) how far u (4,) leaves each soft row of A (k, 4) u >= lo, in the row's units (0 elsewhere)."""
    out = np.zeros(A.shape[0])
    Au = _matvec(A[soft_idx], u)
    for t in range(soft_idx.size):
        d = lo[soft_idx[t]] - Au[t]
        out[soft_idx[t]] = d if d > 0.0 else 0.0
    return out


@njit(cache=True)
def _relaxed(v0: np.ndarray, An: np.ndarray, lo_n: np.ndarray, hi_n: np.ndarray, norm: np.ndarray,
             hard_idx: np.ndarray, soft_idx: np.ndarray, tiers: np.ndarray, prices: np.ndarray, scale: float
             ) -> tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Step 2 of `FilterQP.solve`: the soft rows relaxed, x = (v, s): min |v - v0|^2 / 2 + rho . s +
    |s|^2 / 2, a projection of (v0, -rho), solved exactly by the dual active-set method on unit rows and
    checked by its own certificate (`_soft_solve`). A request's slack enters as PRICED_SLACK sigma, so that
    its |sigma|^2 / 2 is negligible beside the price (the request is met exactly as far as the price says).
    (stage, x, and the problem: x0, Ak, lk, hk, rho, coef)."""
    x0, Ak, lk, hk, rho, coef = _soft_rows(v0, An, lo_n, hi_n, norm, hard_idx, soft_idx, tiers, prices, scale)
    m, nv = Ak.shape
    # Unit rows for the method: a request's row [a, PRICED_SLACK] would dominate the Gram matrix.
    Akc = np.empty((m, nv))
    lkc = np.empty(m)
    hkc = np.empty(m)
    for r in range(m):
        rn = math.sqrt(_einsum_sq(Ak[r]))
        for c in range(nv):
            Akc[r, c] = Ak[r, c] / rn
        lkc[r] = lk[r] / rn
        hkc[r] = hk[r] / rn
    stage, ans = _soft_solve(x0, Ak, lk, hk, Akc, lkc, hkc, scale)
    return stage, ans, x0, Ak, lk, hk, rho, coef


@njit(cache=True)
def _front(A: np.ndarray, lo: np.ndarray, hi: np.ndarray, u_nom: np.ndarray, tiers: np.ndarray, prices: np.ndarray,
           sqrtw: np.ndarray, max_hard: int, max_soft: int, infty: float
           ) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """`FilterQP.solve` as far as it goes without OSQP, compiled: (_F_DONE, u, slack, -) when u_nom
    satisfies every row (step 0) or when a request fails at the all-hard answer and the relaxed problem
    settles it (step 2); (_F_OSQP, v0, [its soft-row count], the packed problem) when step 1 is OSQP's
    (`_packed_first`); otherwise `_prepare`'s code (or _F_TOO_MANY_*, the count in slack[0]) and the rest is
    `FilterQP._solve_osqp`'s."""
    An, lo_n, hi_n, norm = _scaled(A, lo, hi, sqrtw)
    code, v0, scale, hard_idx, soft_idx, first_idx, req_idx = _prepare(A, An, lo, hi, lo_n, hi_n, sqrtw, u_nom,
                                                                       tiers, prices)
    count = np.zeros(1)
    none = np.zeros(0)
    if hard_idx.size > max_hard:
        count[0] = hard_idx.size
        return _F_TOO_MANY_HARD, v0, count, none
    if soft_idx.size > max_soft:
        count[0] = soft_idx.size
        return _F_TOO_MANY_SOFT, v0, count, none
    if code == _NOMINAL:
        u = v0 / sqrtw
        return _F_DONE, u, _slack(A, lo, soft_idx, u), none
    if code != _SOLVE:
        return code, v0, count, none
    if req_idx.size == 0 or not _misses_requests(v0, An[first_idx], lo_n[first_idx], hi_n[first_idx],
                                                 An[req_idx], lo_n[req_idx], REQUEST_MISS * scale):
        ns = first_idx.size - hard_idx.size
        count[0] = ns
        return _F_OSQP, v0, count, _packed_first(An[first_idx], lo_n[first_idx], hi_n[first_idx], v0,
                                                 max_hard + _capacity(ns, max_soft), infty)
    stage, ans, _, _, _, _, _, _ = _relaxed(v0, An, lo_n, hi_n, norm, hard_idx, soft_idx, tiers, prices, scale)
    if stage != 1:
        return code, v0, count, none
    u = ans[:4] / sqrtw
    return _F_DONE, u, _slack(A, lo, soft_idx, u), none


@njit(cache=True)
def _capacity(ns: int, max_soft: int) -> int:
    """The soft-row capacity of the solver for ns soft rows (`FilterQP._solver_for`): 0, else the next
    power of two from 2, at most max_soft."""
    if ns == 0:
        return 0
    cap = 2
    while cap < ns:
        cap *= 2
    return min(cap, max_soft)


@njit(cache=True)
def _packed_first(A1: np.ndarray, l1: np.ndarray, h1: np.ndarray, v0: np.ndarray, H: int, infty: float
                  ) -> np.ndarray:
    """What `_Solver.load` gives OSQP for step 1 (H hard rows, no slacks) in one array
    (`_Solver.run_packed`): q = -v0 (4), the bounds clipped to OSQP's infinity (H each; unused rows free),
    A's values column by column (4 H; unused rows 0)."""
    out = np.zeros(4 + 6 * H)
    out[:4] = -v0
    out[4:4 + H] = -infty
    out[4 + H:4 + 2 * H] = infty
    ax = 4 + 2 * H
    for r in range(l1.size):
        out[4 + r] = max(l1[r], -infty)
        out[4 + H + r] = min(h1[r], infty)
        for c in range(4):
            out[ax + c * H + r] = A1[r, c]
    return out


@njit(cache=True)
def _after_first(A: np.ndarray, lo: np.ndarray, hi: np.ndarray, u_nom: np.ndarray, tiers: np.ndarray,
                 prices: np.ndarray, sqrtw: np.ndarray, x: np.ndarray, have_x: bool
                 ) -> tuple[int, np.ndarray, float, np.ndarray]:
    """Step 1 of `FilterQP.solve` after OSQP's answer x (have_x False: none), compiled: (stage, u, violation,
    slack) as `_solve_osqp` finds them from the same rows (`_first_stage`); stage 0: step 1 did not settle it."""
    An, lo_n, hi_n, _ = _scaled(A, lo, hi, sqrtw)
    _, v0, scale, _, soft_idx, first_idx, req_idx = _prepare(A, An, lo, hi, lo_n, hi_n, sqrtw, u_nom, tiers, prices)
    stage, ans, violation = _first_stage(v0, An[first_idx], lo_n[first_idx], hi_n[first_idx], An[req_idx],
                                         lo_n[req_idx], x if have_x else v0, have_x, scale)
    if not stage:
        return 0, v0, 0.0, np.zeros(0)
    u = ans / sqrtw
    return stage, u, violation, _slack(A, lo, soft_idx, u)


_NON_FINITE, _SOFT_BOUNDED, _CONTRADICTORY, _NOMINAL, _SOLVE = 0, 1, 2, 3, 4


@njit(cache=True)
def _prepare(A: np.ndarray, An: np.ndarray, lo: np.ndarray, hi: np.ndarray, lo_n: np.ndarray, hi_n: np.ndarray,
             sqrtw: np.ndarray, u_nom: np.ndarray, tiers: np.ndarray, prices: np.ndarray
             ) -> tuple[int, np.ndarray, float, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """`FilterQP.solve`'s set-up, from the rows An in v = sqrt(W) u scaled to unit norm (bounds lo_n,
    hi_n): v0 = sqrt(W) u_nom, the multipliers' scale 1 + |v0|_inf, the hard and soft row indices, the
    rows of the all-hard problem (hard rows, then the soft rows that are not requests) and the requests;
    and a code: non-finite input, a soft row with an upper bound, contradictory hard bounds, u_nom
    satisfies every row, or solve."""
    k = A.shape[0]
    v0 = np.empty(4)
    nh, nreq = 0, 0
    for r in range(k):
        if not tiers[r] > 0:
            nh += 1
        elif prices[r] > 0:
            nreq += 1
    hard_idx = np.empty(nh, dtype=np.int64)
    soft_idx = np.empty(k - nh, dtype=np.int64)
    first_idx = np.empty(k - nreq, dtype=np.int64)
    req_idx = np.empty(nreq, dtype=np.int64)
    a, b, q = 0, 0, 0
    for r in range(k):
        if tiers[r] > 0:
            soft_idx[b] = r
            b += 1
            if prices[r] > 0:
                req_idx[q] = r
                q += 1
        else:
            hard_idx[a] = r
            first_idx[a] = r
            a += 1
    f = nh
    for t in range(soft_idx.size):
        if not prices[soft_idx[t]] > 0:
            first_idx[f] = soft_idx[t]
            f += 1
    finite = True
    top = 0.0
    for c in range(4):
        v0[c] = sqrtw[c] * u_nom[c]
        finite = finite and math.isfinite(u_nom[c])
        top = max(top, abs(v0[c]))
    for r in range(k):
        for c in range(4):
            finite = finite and math.isfinite(A[r, c])
        finite = finite and not (math.isnan(lo[r]) or math.isnan(hi[r]))
    scale = 1.0 + top
    if not finite:
        return _NON_FINITE, v0, scale, hard_idx, soft_idx, first_idx, req_idx
    for t in range(soft_idx.size):
        if math.isfinite(hi[soft_idx[t]]):
            return _SOFT_BOUNDED, v0, scale, hard_idx, soft_idx, first_idx, req_idx
    for t in range(nh):
        if lo_n[hard_idx[t]] > hi_n[hard_idx[t]]:
            return _CONTRADICTORY, v0, scale, hard_idx, soft_idx, first_idx, req_idx
    for r in range(k):
        d = An[r, 0] * v0[0] + An[r, 1] * v0[1] + An[r, 2] * v0[2] + An[r, 3] * v0[3]
        if not (d >= lo_n[r] and d <= hi_n[r]):
            return _SOLVE, v0, scale, hard_idx, soft_idx, first_idx, req_idx
    return _NOMINAL, v0, scale, hard_idx, soft_idx, first_idx, req_idx


@njit(cache=True)
def _first_stage(v0: np.ndarray, A1: np.ndarray, l1: np.ndarray, h1: np.ndarray, RA: np.ndarray, Rl: np.ndarray,
                 x: np.ndarray, have_x: bool, scale: float) -> tuple[int, np.ndarray, float]:
    """Step 1 of `FilterQP.solve` after OSQP: (1, answer, violation of OSQP's answer) from the refinement
    of OSQP's iterate x, (2, answer, 0) from the dual active-set method, or (0, v0, 0) when the all-hard
    problem has no answer that meets the requests RA v >= Rl (to 1e-12)."""
    settled = False
    if have_x:
        xv = np.ascontiguousarray(x[:4])
        sign_tol = 1e-9 * scale
        for t in ACTIVE_TOLS:
            ok, cand = _refine(v0, A1, l1, h1, xv, t, sign_tol)
            if ok:
                if _holds(RA, Rl, cand):
                    Ax = A1 @ xv
                    worst = 0.0
                    for r in range(Ax.size):
                        worst = max(worst, l1[r] - Ax[r], Ax[r] - h1[r])
                    return 1, cand, worst
                settled = True
                break
    if not settled:
        ok, xd, kkt, act = _dual_active_set(v0, A1, l1, h1, 1e-12)
        if ok and kkt > 1e-12 * scale:
            ok, xd = _project_on(v0, A1, l1, h1, act, 1e-9 * scale)
        if ok and _holds(RA, Rl, xd):
            return 2, xd, 0.0
    return 0, v0, 0.0


@njit(cache=True)
def _misses_requests(v0: np.ndarray, A1: np.ndarray, l1: np.ndarray, h1: np.ndarray, RA: np.ndarray,
                     Rl: np.ndarray, miss: float) -> bool:
    """The all-hard problem's exact answer (dual active-set method) misses some request RA v >= Rl by
    more than `miss` (REQUEST_MISS (1 + |v0|_inf)): then so does any answer within that of it."""
    ok, xd, _, _ = _dual_active_set(v0, A1, l1, h1, 1e-12)
    if not ok:
        return False
    d = RA @ xd
    for r in range(Rl.size):
        if d[r] < Rl[r] - miss:
            return True
    return False


@njit(cache=True)
def _holds(RA: np.ndarray, Rl: np.ndarray, v: np.ndarray) -> bool:
    """Every request RA v >= Rl holds (to 1e-12)."""
    if Rl.size == 0:
        return True
    d = RA @ v
    for r in range(Rl.size):
        if not d[r] >= Rl[r] - 1e-12:
            return False
    return True


@njit(cache=True)
def _soft_rows(v0: np.ndarray, An: np.ndarray, lo_n: np.ndarray, hi_n: np.ndarray, norm: np.ndarray,
               hard_idx: np.ndarray, soft_idx: np.ndarray, tiers: np.ndarray, prices: np.ndarray, scale: float
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Step 2 of `FilterQP.solve`, the relaxed problem x = (v, s): min |x - x0|^2 / 2 over lk <= Ak x <= hk
    (hard rows, soft rows with their slacks, s >= 0); (x0, Ak, lk, hk, rho, coef)."""
    nh, ns = hard_idx.size, soft_idx.size
    coef = np.empty(ns)
    rho = np.empty(ns)
    for t in range(ns):
        r = soft_idx[t]
        asked = prices[r] > 0
        coef[t] = PRICED_SLACK if asked else 1.0
        rho[t] = prices[r] * norm[r] * coef[t] if asked else RHO * scale * tiers[r]
    m, nv = nh + 2 * ns, 4 + ns
    Ak = np.zeros((m, nv))
    lk = np.empty(m)
    hk = np.full(m, np.inf)
    for t in range(nh):
        r = hard_idx[t]
        Ak[t, :4] = An[r]
        lk[t], hk[t] = lo_n[r], hi_n[r]
    for t in range(ns):
        r = soft_idx[t]
        Ak[nh + t, :4] = An[r]
        Ak[nh + t, 4 + t] = coef[t]
        Ak[nh + ns + t, 4 + t] = 1.0
        lk[nh + t] = lo_n[r]
        lk[nh + ns + t] = 0.0
    x0 = np.empty(nv)
    x0[:4] = v0
    x0[4:] = -rho
    return x0, Ak, lk, hk, rho, coef


@njit(cache=True)
def _soft_solve(x0: np.ndarray, Ak: np.ndarray, lk: np.ndarray, hk: np.ndarray, Akc: np.ndarray, lkc: np.ndarray,
                hkc: np.ndarray, scale: float) -> tuple[int, np.ndarray]:
    """Step 2 of `FilterQP.solve` by the dual active-set method on the unit rows (Akc, lkc, hkc):
    (1, x) when certified (its certificate, the projection on its active set or the refinement),
    (2, x) feasible but not certified, (0, x) not solved."""
    ok, xd, kkt, act = _dual_active_set(x0, Akc, lkc, hkc, 1e-12)
    if ok:  # every row holds (to 1e-12); exact when its certificate or the projection on its active set
        #     says so
        top = 0.0
        for c in range(x0.size):
            top = max(top, abs(x0[c]))
        if kkt <= 1e-11 * (1.0 + top):
            return 1, xd
        good, xp = _project_on(x0, Akc, lkc, hkc, act, 1e-9 * scale)
        if good:
            return 1, xp
        for t in (1e-9, 1e-7, 1e-5):
            good, cand = _refine(x0, Ak, lk, hk, xd, t, 1e-9 * scale)
            if good:
                return 1, cand
        return 2, xd
    return 0, xd


class _Solver:
    """One OSQP problem with room for H hard and S soft rows, variables x = (v (4), s (S)):
    rows [0, H) hard, [H, H + S) soft (v part dense, slack t on soft row H + t), [H + S, H + 2 S) s >= 0.
    The sparsity pattern is fixed; unused rows are free, unused slacks cost 1 and end at 0."""

    def __init__(self, H: int, S: int):
        self.H, self.S = H, S
        m, nv = H + 2 * S, 4 + S
        indices = [np.tile(np.arange(H + S), 4)]
        indptr = [0]
        for _ in range(4):
            indptr.append(indptr[-1] + H + S)
        for t in range(S):
            indices.append(np.array([H + t, H + S + t]))
            indptr.append(indptr[-1] + 2)
        ind = np.concatenate(indices).astype(np.int64)
        ptr = np.array(indptr, dtype=np.int64)
        pattern = sp.csc_matrix((np.ones(int(ptr[-1])), ind, ptr), shape=(m, nv))
        self.dense = np.zeros((H + S, 4))
        self.lo = np.full(m, -INF)
        self.hi = np.full(m, INF)
        self.lo[H + S:] = 0.0
        self.osqp = osqp.OSQP()
        self.osqp.setup(sp.identity(nv, format="csc"), np.zeros(nv), pattern, self.lo.copy(), self.hi.copy(),
                        **SETTINGS)
        self.infty = float(self.osqp.constant("OSQP_INFTY"))

    def load(self, Ah: np.ndarray, lh: np.ndarray, hh: np.ndarray, As: np.ndarray, ls: np.ndarray,
             v0: np.ndarray, rho: np.ndarray, coef: np.ndarray | None = None) -> None:
        """The rows and costs; coef (ns,): each used slack's coefficient in its soft row (default 1)."""
        H, S = self.H, self.S
        nh, ns = len(lh), len(ls)
        self.dense[:] = 0.0
        self.dense[:nh] = Ah
        self.dense[H:H + ns] = As
        self.lo[:H + S], self.hi[:H + S] = -INF, INF
        self.lo[:nh], self.hi[:nh] = lh, hh
        self.lo[H:H + ns] = ls
        q = np.concatenate([-v0, np.ones(S)])
        q[4:4 + ns] = rho
        slack_ax = np.ones(2 * S)
        if coef is not None:
            slack_ax[0:2 * ns:2] = coef
        # OSQP's own `update` and `solve`, minus the interface's bookkeeping (the derivative cache, the
        # result namespace): the same calls into the solver, a fraction of the per-agent overhead.
        core = self.osqp._solver
        core.update_data_vec(q=q, l=np.maximum(self.lo, -self.infty), u=np.minimum(self.hi, self.infty))
        core.update_data_mat(P_x=None, P_i=None, A_x=np.concatenate([self.dense.T.ravel(), slack_ax]), A_i=None)

    def solve_hard(self, A: np.ndarray, lo: np.ndarray, hi: np.ndarray, v0: np.ndarray
                   ) -> tuple[np.ndarray | None, str]:
        """`load` (every row hard, no slacks: S = 0) and `run`, the vectors built in compiled code."""
        return self.run_packed(_packed_first(A, lo, hi, v0, self.H, self.infty))

    def run_packed(self, vec: np.ndarray) -> tuple[np.ndarray | None, str]:
        """`run` on the all-hard problem packed by `_packed_first` (S = 0)."""
        H = self.H
        core = self.osqp._solver
        core.update_data_vec(q=vec[:4], l=vec[4:4 + H], u=vec[4 + H:4 + 2 * H])
        core.update_data_mat(P_x=None, P_i=None, A_x=vec[4 + 2 * H:], A_i=None)
        return self.run()

    def run(self) -> tuple[np.ndarray | None, str]:
        core = self.osqp._solver
        core.solve()
        info = core.info
        if info.status_val == osqp.SolverStatus.OSQP_SIGINT or _osqp_interrupted():
            signal.raise_signal(signal.SIGINT)  # to Python's handler, taken back from OSQP's (see above)
        x = np.asarray(core.solution.x, dtype=float)
        if info.status_val != osqp.SolverStatus.OSQP_SOLVED or not np.all(np.isfinite(x)):
            return None, str(info.status)
        return x, "solved"
