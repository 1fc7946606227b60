"""Power-diagram neighbours and the regular triangulation (Section IV), against independent constructions."""

from __future__ import annotations

from itertools import combinations, permutations

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from gcs.core.neighbours import fov_overlap, power_edges, regular_triangles, tie_break


def _lower_hull(centres, radii):
    """Regular triangulation by the lifting map: lower facets of the hull of (x, y, x^2 + y^2 - r^2)."""
    c = np.asarray(centres, float)
    lifted = np.column_stack([c, np.sum(c * c, axis=1) - np.asarray(radii, float) ** 2])
    hull = ConvexHull(lifted)
    tris = {tuple(sorted(int(v) for v in s)) for s, eq in zip(hull.simplices, hull.equations, strict=True)
            if eq[2] < -1e-9}
    edges = {e for t in tris for e in combinations(t, 2)}
    return edges, tris


def _sampled_edges(centres, radii, half=40.0, n=2001):
    """Pairs of power cells that are 4-adjacent on a dense sample of the plane (label = argmin power).
    The box is wide so that the unbounded edges of the diagram cross it too."""
    c = np.asarray(centres, float)
    g = np.linspace(-half, half, n)
    X, Y = np.meshgrid(g, g)
    best = np.full(X.shape, np.inf)
    lab = np.zeros(X.shape, dtype=int)
    for k, ((cx, cy), rad) in enumerate(zip(c, radii, strict=True)):
        pw = (X - cx) ** 2 + (Y - cy) ** 2 - rad**2
        lab[pw < best] = k
        np.minimum(best, pw, out=best)
    out = set()
    for a, b in ((lab[:, 1:], lab[:, :-1]), (lab[1:, :], lab[:-1, :])):
        diff = a != b
        for u, v in zip(a[diff], b[diff], strict=True):
            out.add((int(min(u, v)), int(max(u, v))))
    return out


def test_tie_break_range():
    t = tie_break(np.arange(100))
    assert np.all(t >= 1e-7) and np.all(t < 2e-7)
    assert len(np.unique(t)) == 100


def test_three_points_one_triangle():
    c = np.array([[0.0, 0.0], [3.0, 0.2], [1.0, 2.5]])
    r = np.array([1.0, 1.5, 0.8])
    assert power_edges(c, r, np.arange(3)) == {(0, 1), (0, 2), (1, 2)}
    assert regular_triangles(c, r, np.arange(3)) == [(0, 1, 2)]


@pytest.mark.parametrize("radii, diagonal", [
    # Square a=(0,0), b=(2,0), c=(2,2), d=(0,2). Lifted z = |c|^2 - r^2.
    # r = (1.2, .5, 1, .5): z = (-1.44, 3.75, 7, 3.75); plane through a, b, c: z = -1.44 + 2.595 x + 1.625 y,
    # which gives 1.81 at d < 3.75: d lies above, so abc is a lower facet: diagonal a-c.
    ((1.2, 0.5, 1.0, 0.5), (0, 2)),
    # The mirror choice: b and d heavy -> diagonal b-d.
    ((0.5, 1.2, 0.5, 1.0), (1, 3)),
])
def test_convex_quad_picks_lifted_diagonal(radii, diagonal):
    c = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])
    r = np.array(radii)
    lifted = np.column_stack([c, np.sum(c * c, axis=1) - r**2])
    # Independent lifted-plane test of the diagonal a-c: is lifted d above the plane through a, b, c?
    coef = np.linalg.solve(np.column_stack([np.ones(3), c[:3]]), lifted[:3, 2])
    d_above = lifted[3, 2] > coef @ [1.0, *c[3]]
    assert d_above == (diagonal == (0, 2))
    edges = power_edges(c, r, np.arange(4))
    other = (1, 3) if diagonal == (0, 2) else (0, 2)
    assert edges == {(0, 1), (1, 2), (2, 3), (0, 3), diagonal}
    assert other not in edges
    tris = regular_triangles(c, r, np.arange(4))
    assert len(tris) == 2 and all(set(diagonal) <= set(t) for t in tris)


def test_hidden_point_has_no_edges():
    # A small disk (r 0.1) at the centre of four large ones (r 3) on a square of side 2: lifted centre
    # z = -0.01 lies above the plane z = 2 - 9 = -7 of the four corners, so its power cell is empty.
    c = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0], [0.0, 0.0]])
    r = np.array([3.0, 3.0, 3.1, 3.0, 0.1])
    edges = power_edges(c, r, np.arange(5))
    assert all(4 not in e for e in edges)
    assert len(edges) == 5  # the four sides and one diagonal
    assert all(4 not in t for t in regular_triangles(c, r, np.arange(5)))
    # Without the big neighbours' weight the same point is an ordinary neighbour of all four.
    assert {(k, 4) for k in range(4)} <= power_edges(c, np.full(5, 0.5), np.arange(5))


@pytest.mark.parametrize("ids", [np.arange(4), np.array([7, 3, 12, 5])])
def test_symmetric_square_two_triangles_permutation_invariant(ids):
    # Four equal circles on a square: co-circular, both diagonals valid. Exactly one is chosen, the two
    # triangles tile the square, and the choice (as ids) does not depend on the order of the input.
    c = np.array([[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]])
    r = np.full(4, 1.5)
    answers = set()
    for perm in permutations(range(4)):
        perm = np.array(perm)
        cp, ip = c[perm], ids[perm]
        tris = regular_triangles(cp, r, ip)
        assert len(tris) == 2
        area = 0.0
        for t in tris:
            a, b, d = cp[list(t)]
            area += abs((b[0] - a[0]) * (d[1] - a[1]) - (b[1] - a[1]) * (d[0] - a[0])) / 2
        assert area == pytest.approx(4.0, rel=1e-12)
        shared = set(tris[0]) & set(tris[1])
        assert len(shared) == 2
        diag = cp[list(shared)]
        assert np.linalg.norm(diag[0] - diag[1]) == pytest.approx(2 * np.sqrt(2))
        answers.add(frozenset(frozenset(int(ip[k]) for k in t) for t in tris))
        assert len(power_edges(cp, r, ip)) == 5
    assert len(answers) == 1


@pytest.mark.parametrize("seed", [0, 1, 2, 3, 4])
def test_random_configurations_match_lifted_hull(seed):
    rng = np.random.default_rng(seed)
    m = 8
    c = rng.uniform(-5, 5, (m, 2))
    r = rng.uniform(0.3, 2.5, m)
    ids = rng.permutation(50)[:m]
    edges_h, tris_h = _lower_hull(c, r)
    assert power_edges(c, r, ids) == edges_h
    assert set(regular_triangles(c, r, ids)) == tris_h
    # Restricting the pairs tested gives the intersection.
    pairs = [(0, 1), (2, 5), (3, 7), (1, 6), (0, 4)]
    assert power_edges(c, r, ids, pairs=pairs) == edges_h & set(pairs)


@pytest.mark.parametrize("seed", [10, 11])
def test_random_configurations_match_dense_sampling(seed):
    rng = np.random.default_rng(seed)
    c = rng.uniform(-3, 3, (6, 2))
    r = rng.uniform(0.5, 2.0, 6)
    sampled = _sampled_edges(c, r)
    edges = power_edges(c, r, np.arange(6))
    assert edges == sampled


def test_fov_overlap_closed_form():
    # distances: 0-1 = 3 < 1 + 2.5 (overlap); 0-2 = 4 = 1 + 3 (tangent: no common area); 1-2 = 5 < 2.5 + 3.
    c = np.array([[0.0, 0.0], [3.0, 0.0], [0.0, 4.0]])
    r = np.array([1.0, 2.5, 3.0])
    want = np.array([[False, True, False], [True, False, True], [False, True, False]])
    np.testing.assert_array_equal(fov_overlap(c, r), want)


def test_critical_power_edges():
    from gcs.core.neighbours import critical_power_edges

    # Two disks apart with a third far above: their power edge runs through the gap between them (the
    # foot of the radical axis, on the segment of centres, is inside it): critical.
    c = np.array([[-2.15, -0.6], [2.15, -0.6], [0.0, 3.0]])
    r = np.array([2.0, 2.0, 3.0])
    assert critical_power_edges(c, r, np.arange(3), [(0, 1)]) == {(0, 1)}
    # The third disk covers the gap: the power edge of 0 and 1 starts below it, the foot is in 2's cell.
    c2 = c.copy()
    c2[2] = [0.0, 2.0]
    assert critical_power_edges(c2, r, np.arange(3), [(0, 1)]) == set()
    # A pair that is not a power edge at all is never critical.
    c3 = np.array([[-1.0, 0.0], [1.0, 0.0], [0.0, 0.0]])
    r3 = np.array([0.5, 0.5, 1.5])
    assert (0, 1) not in power_edges(c3, r3, np.arange(3))
    assert critical_power_edges(c3, r3, np.arange(3), [(0, 1)]) == set()
