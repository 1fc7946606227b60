"""The per-agent safety filter, eq. (21): the input closest to the nominal one in the W metric that
satisfies every barrier and limit row, solved with OSQP and checked before use.

    min (u - u_nom)^T W (u - u_nom)   s.t.   lo <= A u <= hi,   W = diag(1, 1, 1, w_lambda)

u = (vx, vy, vz, dlambda/dt) [m/s, m/s, m/s, lens unit/s]. The solver works in v = sqrt(W) u, with
unit-norm rows, so that w_lambda = 1e5 does not wreck its conditioning; one solver per agent is set up
once with a fixed dense pattern and only updated afterwards.

OSQP's own polishing is off: in osqp 1.1 it prints to stdout whenever no row is active, whatever
`verbose` says (osqp issue #785), and it can accept a polished point far outside tolerance (#790).
Instead the ADMM answer's near-active rows are taken as the active set and the projection onto them is
solved exactly; that point is used when it satisfies the KKT conditions (every row feasible, every
multiplier of the right sign), else the ADMM answer when it is within `ACCEPT`, else the fallback.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
import osqp
import scipy.sparse as sp
from numba import njit

# A first pass at moderate tolerance usually finds the active set, which `refine` then solves exactly;
# only when it does not is the problem solved again at tolerances far below any barrier's margin.
SETTINGS = {"eps_abs": 1e-6, "eps_rel": 1e-6, "polishing": False, "max_iter": 20000,
            "verbose": False, "warm_starting": True}
TIGHT = {"eps_abs": 1e-10, "eps_rel": 1e-10}
LOOSE = {"eps_abs": 1e-6, "eps_rel": 1e-6}
# A returned u is accepted only if no row is violated by more than this (rows of unit norm in v).
ACCEPT = 1e-7
INF = math.inf


@njit(cache=True)
def _refine(v0: np.ndarray, A: np.ndarray, lo: np.ndarray, hi: np.ndarray, v: np.ndarray, tol: float
           ) -> tuple[bool, np.ndarray]:
    """Exact minimiser of |v - v0|^2 over lo <= A v <= hi, guessed from an approximate one `v`: project v0
    onto the rows active at v (within tol); (True, point) if that point satisfies the KKT conditions."""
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
        big = 1.0 + np.max(np.abs(mu))
        for q in range(act.size):
            r = act[q]
            if at_lo[r] and at_hi[r]:
                continue  # an equality row's multiplier may have either sign
            # Lower-bound rows need mu <= 0, upper-bound rows mu >= 0 (v = v0 + A^T y, y >= 0 on lower).
            if (-mu[q] if at_lo[r] else mu[q]) < -1e-9 * big:
                return False, cand
    Ac = A @ cand
    limit = 1e-10 if act.size else 1e-12
    for r in range(k):
        if lo[r] - Ac[r] > limit or Ac[r] - hi[r] > limit:
            return False, cand
    return True, cand


class QPResult(NamedTuple):
    """u: (4,) the input to apply; status: "solved", or "fallback: <why>" when `safe` was used;
    violation: the largest row violation of the solver's answer (before any fallback);
    exact: True when the answer was refined to satisfy the KKT conditions exactly."""

    u: np.ndarray
    status: str
    violation: float
    exact: bool = False


def _violation(Ax: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    return float(max(np.max(lo - Ax, initial=0.0), np.max(Ax - hi, initial=0.0)))


def refine(v0: np.ndarray, A: np.ndarray, lo: np.ndarray, hi: np.ndarray, v: np.ndarray,
           tol: float = 1e-6) -> np.ndarray | None:
    """Exact minimiser of |v - v0|^2 over lo <= A v <= hi guessed from an approximate one `v`: project
    v0 onto the rows active at v; return it if it satisfies the KKT conditions, else None."""
    ok, cand = _refine(np.ascontiguousarray(v0, dtype=float), np.ascontiguousarray(A, dtype=float),
                              np.ascontiguousarray(lo, dtype=float), np.ascontiguousarray(hi, dtype=float),
                              np.ascontiguousarray(v, dtype=float), tol)
    return cand if ok else None


class FilterQP:
    """One agent's filter with room for `rows` constraint rows (unused rows are made free)."""

    def __init__(self, rows: int, w_lambda: float):
        self.rows = rows
        self.scale = np.array([1.0, 1.0, 1.0, math.sqrt(w_lambda)])
        m = rows
        # Every entry of the dense (m, 4) matrix is kept in the pattern, so updates never change it.
        self._pattern = sp.csc_matrix(
            (np.ones(4 * m), np.tile(np.arange(m), 4), np.arange(0, 4 * m + 1, m)), shape=(m, 4))
        self._full = np.zeros((m, 4))
        self._lo = np.full(m, -INF)
        self._hi = np.full(m, INF)
        self._solver = osqp.OSQP()
        self._solver.setup(sp.identity(4, format="csc"), np.zeros(4), self._pattern,
                           np.full(m, -INF), np.full(m, INF), **SETTINGS)

    def solve(self, u_nom: np.ndarray, A: np.ndarray, lo: np.ndarray, hi: np.ndarray,
              safe: np.ndarray) -> QPResult:
        """Filter u_nom (4,) through lo <= A u <= hi, A: (k, 4) with k <= rows. `safe` (4,) is the
        defined input returned when the problem is infeasible, the solver fails or its answer is off."""
        A = np.asarray(A, dtype=float).reshape(-1, 4)
        k = A.shape[0]
        if k > self.rows:
            raise ValueError(f"{k} constraint rows, the filter was built for {self.rows}")
        if not (math.isfinite(float(np.sum(u_nom))) and math.isfinite(float(np.sum(A)))):
            return QPResult(np.asarray(safe, float), "fallback: non-finite input", INF)
        Av = A / self.scale  # rows in v = sqrt(W) u
        norm = np.sqrt(np.einsum("ij,ij->i", Av, Av))
        norm[norm == 0] = 1.0
        full, lo_n, hi_n = self._full, self._lo, self._hi  # rows past k stay free (0 <= +-inf)
        full[:k] = Av / norm[:, None]
        full[k:] = 0.0
        lo_n[:k] = lo / norm
        hi_n[:k] = hi / norm
        lo_n[k:], hi_n[k:] = -INF, INF
        if np.any(lo_n > hi_n):
            return QPResult(np.asarray(safe, float), "fallback: contradictory bounds", INF)
        self._solver.update(q=-(self.scale * u_nom), l=lo_n, u=hi_n, Ax=full.T.ravel())
        v0 = self.scale * u_nom
        v, status_text = self._run()
        if v is not None:
            exact = refine(v0, full[:k], lo_n[:k], hi_n[:k], v)
            if exact is not None:
                return QPResult(exact / self.scale, "solved", _violation(full[:k] @ v, lo_n[:k], hi_n[:k]), True)
        self._solver.update_settings(**TIGHT)
        try:
            v, status_text = self._run()
        finally:
            self._solver.update_settings(**LOOSE)
        if v is None:
            return QPResult(np.asarray(safe, float), f"fallback: OSQP {status_text}", INF)
        violation = _violation(full[:k] @ v, lo_n[:k], hi_n[:k])
        exact = refine(v0, full[:k], lo_n[:k], hi_n[:k], v)
        if exact is not None:
            return QPResult(exact / self.scale, "solved", violation, True)
        if violation > ACCEPT:
            return QPResult(np.asarray(safe, float), f"fallback: answer violates a row by {violation:.2e}",
                            violation)
        return QPResult(v / self.scale, "solved", violation)

    def _run(self) -> tuple[np.ndarray | None, str]:
        res = self._solver.solve(raise_error=False)
        v = np.asarray(res.x, dtype=float)
        if res.info.status_val != osqp.SolverStatus.OSQP_SOLVED or not np.all(np.isfinite(v)):
            return None, str(res.info.status)
        return v, "solved"
