"""The cost H = H_C - H_O (eqs. 5-7) and the gradient of eq. (13)."""

from __future__ import annotations

import numpy as np
import pytest

from gcs.core.coverage import FieldCache, coverage_cost, coverage_gradients, local_coverage
from tests.core_cases import PAPER_MODEL, f_paper, square_grid
from tests.reference import coverage_cost_reference, local_gradient_reference

MODEL = PAPER_MODEL
GAUSS = [(3000.0, np.array([0.5, 0.8]), np.array([[4.0, 1.0], [1.0, 3.0]]))]


@pytest.fixture(scope="module")
def grid():
    # 5 m x 5 m, 2 cm cells, a density with a strong bump so that the x and y gradients do not vanish.
    return square_grid(2.5, 0.02, 10.0, GAUSS)


def _fields(states, grid):
    X, Y = np.meshgrid(grid.x, grid.y)
    return np.array([f_paper(p, X, Y, MODEL) for p in states])


THREE = np.array([[-0.6, -0.3, 2.9, 6.5], [0.7, 0.2, 3.1, 7.0], [0.1, 1.0, 2.8, 6.0]])


def test_cost_matches_pointwise_integrand(grid):
    # Integrand of H is (2 max f - sum f) phi: H_C counts the best camera, H_O the others (eqs. 5-7).
    F = _fields(THREE, grid)
    assert np.any((F > 0).sum(axis=0) == 3)  # a triple overlap exists, where the integrand can go negative
    best, tot = F.max(axis=0), F.sum(axis=0)
    cost = coverage_cost(THREE, grid, MODEL)
    w = grid.weight
    assert cost.H_C == pytest.approx(np.sum(w * best), rel=1e-10)
    assert cost.H_O == pytest.approx(np.sum(w * (tot - best)), rel=1e-10)
    assert cost.H == pytest.approx(np.sum(w * (2 * best - tot)), rel=1e-10)
    assert cost.H == pytest.approx(cost.H_C - cost.H_O, rel=1e-12)
    assert cost.H_O > 0


def test_single_agent_has_no_overlap_cost(grid):
    p = np.array([0.2, -0.4, 3.0, 7.0])
    cost = coverage_cost(p[None], grid, MODEL)
    assert cost.H_O == 0.0
    X, Y = np.meshgrid(grid.x, grid.y)
    assert cost.H_C == pytest.approx(np.sum(grid.weight * f_paper(p, X, Y, MODEL)), rel=1e-10)
    assert cost.H == cost.H_C


def test_disjoint_fovs_are_additive(grid):
    # Delta = 4 * 2.5 / 10 = 1 m each; centres 2.4 m apart: disjoint.
    a, b = np.array([-1.2, 0.0, 2.5, 10.0]), np.array([1.2, 0.3, 2.5, 10.0])
    both = coverage_cost(np.array([a, b]), grid, MODEL)
    ha, hb = coverage_cost(a[None], grid, MODEL).H, coverage_cost(b[None], grid, MODEL).H
    assert both.H_O == 0.0
    assert both.H == pytest.approx(ha + hb, rel=1e-12)


def test_weight_is_zero_outside_q():
    # Q a triangle inside its bounding box: cells outside Q carry no weight, so a camera outside Q adds 0.
    from gcs.core.grid import make_grid

    g = make_grid(np.array([[0.0, 0.0], [4.0, 0.0], [0.0, 4.0]]), 0.05, 2.0, [])
    assert np.all(g.weight[~g.inside] == 0.0)
    assert np.allclose(g.weight[g.inside], 2.0 * 0.05**2)
    # Area of the triangle (8 m^2) from the weights: sum(weight)/base, up to the cells on the hypotenuse.
    assert np.sum(g.weight) / 2.0 == pytest.approx(8.0, rel=0.02)
    out = coverage_cost(np.array([[3.5, 3.5, 2.0, 16.0]]), g, MODEL)  # Delta = 0.5 m, all beyond x + y = 4
    assert out.H == 0.0


CONFIGS = [
    THREE,
    np.array([[-0.5, 0.1, 3.0, 8.0], [0.6, -0.2, 2.7, 6.0]]),
    np.array([[0.3, 0.4, 3.2, 6.5]]),
    # FOV (Delta 1.6 m) crossing the edge of Q at x = 2.5: cells outside Q weigh nothing.
    np.array([[1.9, -0.2, 3.0, 7.5], [0.6, 0.5, 2.9, 6.0]]),
]


@pytest.mark.parametrize("states", CONFIGS)
def test_gradient_matches_central_differences_of_H(grid, states):
    """Eq. (13) against central differences of H on the same grid.

    Step 5 mm (x, y, z) and 0.01 mm (lambda): the z truncation error (h^2/6) d^3H/dz^3 is ~1e-4 relative
    with sigma = 0.3 m at this step (2e-2 m gave 0.5 %). The grid sum of H is piecewise smooth in p (cells
    enter and leave the FOV where f = 0), and 2 cm cells give a discretisation error of order 1e-3 of the
    largest component (a 1 cm grid halves it). So: |error| <= 4e-3 * max |grad| per component.
    """
    G = coverage_gradients(states, grid, MODEL)
    steps = [0.005, 0.005, 0.005, 0.01]
    for i in range(len(states)):
        fd = np.empty(4)
        for c in range(4):
            e = np.zeros_like(states)
            e[i, c] = steps[c]
            up, down = coverage_cost(states + e, grid, MODEL).H, coverage_cost(states - e, grid, MODEL).H
            fd[c] = (up - down) / (2 * steps[c])
        scale = np.abs(fd).max()
        assert scale > 100.0  # a real gradient, not a vanishing one
        np.testing.assert_allclose(G[i], fd, rtol=0, atol=4e-3 * scale)


def test_compiled_gradient_equals_numpy_reference(grid):
    for i in range(len(THREE)):
        others = np.delete(THREE, i, axis=0)
        lc = local_coverage(THREE[i], others, grid, MODEL)
        ref = local_gradient_reference(THREE[i], others, grid, MODEL)
        np.testing.assert_allclose(lc.grad, ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())
        # Same answer with a shared cache (filled by the other agents first).
        cache = FieldCache(grid, MODEL)
        for p in others:
            cache.field(p)
        np.testing.assert_array_equal(local_coverage(THREE[i], others, grid, MODEL, cache).grad, lc.grad)


def test_far_agents_do_not_change_the_gradient(grid):
    p = np.array([-1.0, -1.0, 3.0, 8.0])  # Delta 1.5
    far = np.array([[1.8, 1.8, 2.0, 16.0]])  # Delta 0.5, 4 m away
    alone = local_coverage(p, np.empty((0, 4)), grid, MODEL)
    with_far = local_coverage(p, far, grid, MODEL)
    np.testing.assert_array_equal(alone.grad, with_far.grad)
    assert with_far.conic_neighbours == ()


def test_conic_neighbours_hand_built(grid):
    # Agents 0 and 1 overlap (centres 1.6 m apart, Delta 1.2 m each); agent 2 is far from both.
    p_i = np.array([-0.8, 0.0, 3.0, 10.0])
    others = np.array([[0.8, 0.0, 3.0, 10.0], [1.8, 2.0, 2.0, 20.0]])
    lc = local_coverage(p_i, others, grid, MODEL)
    assert lc.conic_neighbours == (0,)
    # Symmetric: seen from agent 1, agent 0 (index 0 of its others) is a neighbour.
    lc1 = local_coverage(others[0], np.array([p_i, others[1]]), grid, MODEL)
    assert lc1.conic_neighbours == (0,)


def test_conic_neighbours_touching_only_across_a_gap(grid):
    # FOVs that overlap nowhere (centres 2.2 m apart, Delta 1 m): not neighbours.
    p_i = np.array([-1.1, 0.0, 2.5, 10.0])
    lc = local_coverage(p_i, np.array([[1.1, 0.0, 2.5, 10.0]]), grid, MODEL)
    assert lc.conic_neighbours == ()


def test_team_pass_equals_each_agents_own_computation():
    """The offline team's one-pass evaluation gives every agent exactly what its own controller computes
    from its neighbours (gradient and conic neighbours), including a neighbour list that is not sorted."""
    from gcs.core.coverage import team_local_coverage
    from gcs.core.grid import make_grid
    from gcs.core.sensing import SensingModel

    model = SensingModel(4.0, 4.0, 3.0, 0.3)
    grid = make_grid(np.array([[-6.0, -6.0], [6.0, -6.0], [6.0, 6.0], [-6.0, 6.0]]), 0.07, 10.0,
                     [(3000.0, np.array([0.6, 2.8]), np.array([[20.0, 6.0], [6.0, 20.0]]))])
    rng = np.random.default_rng(21)
    states = np.column_stack([rng.uniform(-4, 4, (7, 2)), rng.uniform(2.5, 3.5, 7), rng.uniform(3.5, 5.5, 7)])
    neighbours = [np.array([k for k in rng.permutation(7) if k != a]) for a in range(7)]
    team = team_local_coverage(states, neighbours, grid, model)
    for a in range(7):
        # The kernel against the independent reference (eq. 13 over the whole grid, numpy f and df) ...
        ref = local_gradient_reference(states[a], states[neighbours[a]], grid, model)
        np.testing.assert_allclose(team[a].grad, ref, rtol=1e-9, atol=1e-9 * np.abs(ref).max())
        # ... and, a consistency test of two public paths (the offline team's pass, one agent's own
        # controller), the same numbers to the bit.
        own = local_coverage(states[a], states[neighbours[a]], grid, model)
        np.testing.assert_array_equal(team[a].grad, own.grad)
        assert team[a].conic_neighbours == own.conic_neighbours


def test_cost_from_the_team_pass_fields_is_the_same_bit_for_bit():
    """`coverage_cost` of the states the team pass just evaluated reads that pass's fields (the offline
    simulator's log figures); it gives exactly what the computation from scratch gives, and other states
    or another grid are computed afresh."""
    from gcs.core import coverage as C
    from gcs.core.grid import make_grid
    from gcs.core.sensing import SensingModel

    model = SensingModel(4.0, 4.0, 3.0, 0.3)
    grid = make_grid(np.array([[-6.0, -6.0], [6.0, -6.0], [6.0, 6.0], [-6.0, 6.0]]), 0.05, 10.0,
                     [(3000.0, np.array([0.6, 2.8]), np.array([[20.0, 6.0], [6.0, 20.0]]))])
    rng = np.random.default_rng(5)
    states = np.column_stack([rng.uniform(-5, 5, (9, 2)), rng.uniform(2.5, 3.5, 9), rng.uniform(3.5, 5.5, 9)])
    C.team_local_coverage(states, [np.array([k for k in range(9) if k != a]) for a in range(9)], grid, model)
    assert C._last_fields and C._last_fields[0].grid is grid
    memo = C.coverage_cost(states, grid, model)
    # The kernel against the independent reference (eqs. 5-7 over every cell, numpy f) ...
    h_c, h_o = coverage_cost_reference(states, grid, model)
    assert memo.H_C == pytest.approx(h_c, rel=1e-12) and memo.H_O == pytest.approx(h_o, rel=1e-12)
    assert memo.H == pytest.approx(h_c - h_o, rel=1e-12) and h_o > 0.01 * h_c  # overlaps: H_O counts
    # ... and, a consistency test of the memo (the team pass's fields) with the computation from scratch.
    C._last_fields.clear()
    assert memo == C.coverage_cost(states, grid, model)
    moved = states.copy()
    moved[0, 0] += 0.3
    C.team_local_coverage(states, [np.array([k for k in range(9) if k != a]) for a in range(9)], grid, model)
    C._last_fields[:] = [C._last_fields[0]]
    fresh = C.coverage_cost(moved, grid, model)
    C._last_fields.clear()
    assert fresh == C.coverage_cost(moved, grid, model)
    # Teams of every size, windows overlapping in every way, across the grid's edge and beyond it.
    for trial in range(40):
        n = int(rng.integers(1, 30))
        team = np.column_stack([rng.uniform(-8, 8, (n, 2)), rng.uniform(1.0, 5.0, n), rng.uniform(2.0, 8.0, n)])
        C.team_local_coverage(team, [np.array([k for k in range(n) if k != a]) for a in range(n)], grid, model)
        memo = C.coverage_cost(team, grid, model)
        C._last_fields.clear()
        assert memo == C.coverage_cost(team, grid, model), trial


def test_team_windows_are_each_agents_window():
    """The compiled `team_windows` gives each agent's `agent_window` (the index bounds of the compiled
    passes), for fields of view inside, across and beyond the grid's edge; a non-finite state is refused."""
    from gcs.core.coverage import agent_window, team_windows

    grid = square_grid(4.0, 0.05)
    rng = np.random.default_rng(3)
    states = np.column_stack([rng.uniform(-7, 7, 400), rng.uniform(-7, 7, 400), rng.uniform(0.5, 9, 400),
                              rng.uniform(2, 16, 400)])
    win = team_windows(states, grid, MODEL)
    X, Y = np.meshgrid(grid.x, grid.y)
    for p, w in zip(states, win, strict=True):
        # Independently: every cell whose centre the field of view reaches (Delta = r z / lambda) is in the
        # window, which is in the grid and at most two cells beyond the disk's box on each side.
        delta = MODEL.r * p[2] / p[3]
        jj, ii = np.nonzero((X - p[0]) ** 2 + (Y - p[1]) ** 2 <= delta * delta)
        j0, j1, i0, i1 = (int(v) for v in w)
        assert 0 <= j0 <= j1 and 0 <= i0 <= i1
        if j1 > j0 and i1 > i0:  # (an empty window may lie beyond the grid: no cell is read)
            assert j1 <= grid.y.size and i1 <= grid.x.size
        if jj.size:
            assert j0 <= jj.min() and jj.max() < j1 and i0 <= ii.min() and ii.max() < i1
        if j1 > j0 and i1 > i0:
            assert grid.x[i0] >= p[0] - delta - 2 * grid.res and grid.x[i1 - 1] <= p[0] + delta + 2 * grid.res
            assert grid.y[j0] >= p[1] - delta - 2 * grid.res and grid.y[j1 - 1] <= p[1] + delta + 2 * grid.res
        # A consistency test of two product paths: the compiled windows are `agent_window`'s.
        sy, sx = agent_window(grid, p, MODEL.r)
        assert tuple(w) == (sy.start, sy.stop, sx.start, sx.stop)
    assert any(w[0] == w[1] or w[2] == w[3] for w in win) and any(w[0] > 0 and w[3] < grid.x.size for w in win)
    for bad in (np.nan, np.inf):
        s = states[:3].copy()
        s[1, 0] = bad
        with pytest.raises(ValueError, match="not finite"):
            team_windows(s, grid, MODEL)
