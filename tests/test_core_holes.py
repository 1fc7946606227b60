"""Holes after Definition 1: the exact detector against closed forms and a fine independent grid, the grid
counter against an independent BFS flood fill and against the exact detector."""

from __future__ import annotations

import itertools
import math
import re
from collections import deque
from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage
from scipy.spatial import ConvexHull

from gcs.core.grid import make_grid
from gcs.core.holes import count_holes, covered, exact_holes, find_holes
from tests.core_cases import square_grid
from tests.reference import Undecided, holes_reference, signed_distance_to_polygon

PAPER = Path(__file__).resolve().parents[1] / "missions" / "paper.toml"
SQUARE = np.array([[-4.0, -4.0], [4.0, -4.0], [4.0, 4.0], [-4.0, 4.0]])


def _ring(cx, cy, a, rad, n=6, skip=(), phase=0.0):
    """n disks of radius rad with centres on a circle of radius a around (cx, cy)."""
    ang = [phase + 2 * np.pi * k / n for k in range(n) if k not in skip]
    return np.array([[cx + a * np.cos(t), cy + a * np.sin(t)] for t in ang]), np.full(len(ang), rad)


def _ring_hole_area(k, a, rad):
    """Closed form: the gap in the middle of a closed ring of k disks of radius rad, centres a from the
    middle (neighbours overlap, the middle is uncovered, only neighbours meet). Its corners are the inner
    crossing points of neighbours, t0 from the middle (a^2 + t^2 - 2 a t cos(pi/k) = rad^2); it is the
    regular k-gon on them minus the k circular segments of the disks cut off by its sides."""
    t0 = a * math.cos(math.pi / k) - math.sqrt(rad**2 - (a * math.sin(math.pi / k)) ** 2)
    polygon = 0.5 * k * t0**2 * math.sin(2 * math.pi / k)
    beta = math.asin(t0 * math.sin(math.pi / k) / rad)  # half the angle of a side seen from its disk's centre
    return polygon - k * 0.5 * rad**2 * (2 * beta - math.sin(2 * beta))


def _ring_corner(k, a, rad):
    """Distance from the middle to the corners of the ring's gap (its farthest points)."""
    return a * math.cos(math.pi / k) - math.sqrt(rad**2 - (a * math.sin(math.pi / k)) ** 2)


def _bfs_holes(centres, radii, grid, eight=True):
    """Independent count: components of uncovered cells of Q (cell centre outside every disk), 8-connected
    (or 4-connected), that neither reach the edge of the grid nor touch a cell outside Q (through the same
    connectivity). Returns (count, cells in holes)."""
    X, Y = np.meshgrid(grid.x, grid.y)
    cov = np.zeros(X.shape, dtype=bool)
    for (cx, cy), rad in zip(centres, radii, strict=True):
        cov |= (X - cx) ** 2 + (Y - cy) ** 2 <= rad**2
    gap = grid.inside & ~cov
    steps = [(dj, di) for dj in (-1, 0, 1) for di in (-1, 0, 1) if (dj, di) != (0, 0) and (eight or dj * di == 0)]
    ny, nx = gap.shape
    seen = np.zeros_like(gap)
    count = cells = 0
    for j0 in range(ny):
        for i0 in range(nx):
            if not gap[j0, i0] or seen[j0, i0]:
                continue
            seen[j0, i0] = True
            queue, size, open_ = deque([(j0, i0)]), 0, False
            while queue:
                j, i = queue.popleft()
                size += 1
                for dj, di in steps:
                    jj, ii = j + dj, i + di
                    if not (0 <= jj < ny and 0 <= ii < nx) or not grid.inside[jj, ii]:
                        open_ = True
                    elif gap[jj, ii] and not seen[jj, ii]:
                        seen[jj, ii] = True
                        queue.append((jj, ii))
            if not open_:
                count += 1
                cells += size
    return count, cells


@pytest.fixture(scope="module")
def grid():
    return square_grid(4.0, 0.05)  # Q = [-4, 4]^2, 160 x 160 cells


# ---- the grid counter -------------------------------------------------------------------------------


def test_ring_of_six_has_one_hole(grid):
    # Centres 2 m from the origin, 60 deg apart: neighbours 2 m apart overlap (2 * 1.3 > 2), the centre
    # (2 m > 1.3 m from all) is uncovered: one enclosed gap. The outside of the ring reaches Q's edge.
    c, r = _ring(0.0, 0.0, 2.0, 1.3)
    holes = find_holes(c, r, grid)
    assert holes.count == 1
    n_bfs, cells = _bfs_holes(c, r, grid)
    assert n_bfs == 1
    assert holes.area == pytest.approx(cells * grid.res**2)
    assert np.count_nonzero(holes.labels == 1) == cells
    assert holes.labels[80, 80] == 1  # the cell next to the origin is in the hole
    # The gap contains the disk of radius 2 - 1.3 = 0.7 around the origin (1.54 m^2) and lies inside the
    # circle through the pairwise intersection points, at 2 cos 30 - sqrt(1.3^2 - 1) = 0.90 m (2.56 m^2).
    assert np.pi * 0.7**2 * 0.97 < holes.area < np.pi * 0.91**2
    # ...and the cells add up to the closed form of the gap's area within the rim cells.
    assert holes.area == pytest.approx(_ring_hole_area(6, 2.0, 1.3), rel=0.03)


def test_broken_ring_has_no_hole(grid):
    c, r = _ring(0.0, 0.0, 2.0, 1.3, skip=(2,))
    assert find_holes(c, r, grid).count == 0
    assert _bfs_holes(c, r, grid)[0] == 0


def test_gap_open_to_the_boundary_is_not_a_hole(grid):
    # The same closed ring, centred at x = 3.5: its inner gap reaches x = 3.5 + 0.7 > 4, the edge of Q.
    c, r = _ring(3.5, 0.0, 2.0, 1.3)
    assert find_holes(c, r, grid).count == 0
    assert _bfs_holes(c, r, grid)[0] == 0
    # Moved inwards so the gap closes inside Q (3.0 + 0.7 < 4), the hole counts again.
    c2, r2 = _ring(1.0, 0.0, 2.0, 1.3)
    assert find_holes(c2, r2, grid).count == 1


def test_full_coverage_has_no_hole(grid):
    # One disk of radius 6 at the origin covers the square (corners at 4 sqrt 2 = 5.66 m).
    c, r = np.zeros((1, 2)), np.array([6.0])
    assert np.all(covered(c, r, grid)[grid.inside])
    holes = find_holes(c, r, grid)
    assert holes.count == 0 and holes.area == 0.0 and not holes.labels.any()


def test_no_agents_no_hole(grid):
    assert find_holes(np.zeros((0, 2)), np.zeros(0), grid).count == 0


def test_two_separate_gaps():
    g = square_grid(5.0, 0.05)
    c1, r1 = _ring(-2.2, 0.0, 1.4, 0.95)
    c2, r2 = _ring(2.2, 0.0, 1.4, 0.95)
    c, r = np.vstack([c1, c2]), np.concatenate([r1, r2])
    holes = find_holes(c, r, g)
    assert holes.count == 2
    assert _bfs_holes(c, r, g)[0] == 2
    assert set(np.unique(holes.labels)) == {0, 1, 2}


def test_count_holes_from_states(grid):
    # States (x, y, z, lambda) with Delta = r z / lambda = 4 * 3.25 / 10 = 1.3 m: the ring of six again.
    c, _ = _ring(0.0, 0.0, 2.0, 1.3)
    states = np.column_stack([c, np.full(6, 3.25), np.full(6, 10.0)])
    assert count_holes(states, grid, 4.0) == 1
    states[:, 3] = 8.0  # Delta = 1.625 m < 2 m: the centre is still uncovered, still one hole
    assert count_holes(states, grid, 4.0) == 1
    states[:, 3] = 6.0  # Delta = 2.1667 m > 2 m: the centre is covered
    assert count_holes(states, grid, 4.0) == 0


def test_covered_closed_form(grid):
    c, r = np.array([[0.0, 0.0]]), np.array([1.0])
    cov = covered(c, r, grid)
    X, Y = np.meshgrid(grid.x, grid.y)
    np.testing.assert_array_equal(cov, X**2 + Y**2 <= 1.0)
    # Area pi r^2 up to the rim cells (their errors average out; 2 % is generous at 5 cm cells).
    assert np.count_nonzero(cov) * grid.res**2 == pytest.approx(np.pi, rel=0.02)


def test_grid_does_not_cry_wolf_where_two_circles_cross(grid):
    # Two unit circles crossing at X = p - (0.00917, 0.00917) at 120 deg (a 60 deg free wedge opening
    # north-east), p a cell centre: p is 6.5 mm outside both, its east and south neighbours are in A
    # only, its west and north neighbours in B only. With 4-connected free cells p is a sealed one-cell
    # "hole"; it is open to the outside through its north-east corner, and two disks enclose nothing.
    j = i = 80
    p = np.array([grid.x[i], grid.y[j]])
    c = np.array([p + (0.25, -0.975), p + (-0.975, 0.25)])
    r = np.ones(2)
    assert np.linalg.norm(c[0] - c[1]) < 2.0  # they cross
    cov = [np.hypot(grid.x[None, :] - x, grid.y[:, None] - y) <= 1.0 for x, y in c]
    assert not cov[0][j, i] and not cov[1][j, i]
    assert all(cov[0][jj, ii] and not cov[1][jj, ii] for jj, ii in ((j, i + 1), (j - 1, i)))
    assert all(cov[1][jj, ii] and not cov[0][jj, ii] for jj, ii in ((j, i - 1), (j + 1, i)))
    assert not (cov[0] | cov[1])[j + 1, i + 1]  # the corner it leaks through
    assert _bfs_holes(c, r, grid, eight=False) == (1, 1)  # the old digital topology's false hole
    assert find_holes(c, r, grid).count == 0
    assert _bfs_holes(c, r, grid) == (0, 0)
    assert exact_holes(c, r, SQUARE).count == 0


@pytest.mark.parametrize("seed", range(6))
def test_random_disks_on_a_hexagon_match_bfs(seed):
    # A convex hexagon Q, so cells outside Q exist inside the bounding box.
    poly = np.array([[2 * np.cos(t), 2 * np.sin(t)] for t in np.arange(6) * np.pi / 3]) * 2.0
    g = make_grid(poly, 0.05, 1.0, [])
    rng = np.random.default_rng(seed)
    c = rng.uniform(-3, 3, (14, 2))
    r = rng.uniform(0.5, 1.2, 14)
    holes = find_holes(c, r, g)
    n_bfs, cells = _bfs_holes(c, r, g)
    assert holes.count == n_bfs
    assert holes.area == pytest.approx(cells * g.res**2)


def test_random_disks_produce_holes_somewhere():
    # Guard that the random comparison above is not vacuous: the same draws contain holes.
    poly = np.array([[2 * np.cos(t), 2 * np.sin(t)] for t in np.arange(6) * np.pi / 3]) * 2.0
    g = make_grid(poly, 0.05, 1.0, [])
    total = 0
    for seed in range(6):
        rng = np.random.default_rng(seed)
        c = rng.uniform(-3, 3, (14, 2))
        r = rng.uniform(0.5, 1.2, 14)
        total += _bfs_holes(c, r, g)[0]
    assert total >= 2


# ---- the exact detector: cases known by hand ----------------------------------------------------------


def test_exact_few_disks_have_no_hole():
    assert exact_holes(np.zeros((0, 2)), np.zeros(0), SQUARE).count == 0
    assert exact_holes([[0.0, 0.0]], [1.0], SQUARE).count == 0
    # Two crossing circles, and two crossing so that their crossing point is far inside Q.
    assert exact_holes([[-0.5, 0.0], [0.5, 0.0]], [1.0, 1.0], SQUARE).count == 0
    assert exact_holes([[0.0, 0.0], [1.9, 0.1]], [1.0, 1.0], SQUARE).count == 0
    none = exact_holes(np.zeros((0, 2)), np.zeros(0), SQUARE)
    assert none.area == 0.0 and none.areas == () and none.points.shape == (0, 2)


def test_exact_three_disks_around_an_uncovered_centre():
    # Centres 1 m from the origin at 90, 210, 330 deg (neighbours sqrt 3 = 1.73 m apart), radius 0.9:
    # neighbours overlap (1.8 > 1.73), the origin is 1 m > 0.9 m from all: one hole.
    c, r = _ring(0.0, 0.0, 1.0, 0.9, n=3, phase=np.pi / 2)
    holes = exact_holes(c, r, SQUARE)
    assert holes.count == 1
    assert holes.area == pytest.approx(_ring_hole_area(3, 1.0, 0.9), rel=1e-9)
    assert holes.areas == (holes.area,)
    # The closed form checked by an independent integration on a 0.4 mm grid around the origin (the gap
    # is within 0.26 m of it, and the window's rim is covered).
    h = 4e-4
    x = np.arange(-0.3, 0.3, h) + h / 2
    X, Y = np.meshgrid(x, x)
    free = np.all([(X - cx) ** 2 + (Y - cy) ** 2 > 0.81 for cx, cy in c], axis=0)
    assert not (free[0].any() or free[-1].any() or free[:, 0].any() or free[:, -1].any())
    assert np.count_nonzero(free) * h * h == pytest.approx(holes.area, abs=1e-4)
    assert np.linalg.norm(holes.points[0]) < _ring_corner(3, 1.0, 0.9)


def test_exact_three_disks_with_a_common_point_have_no_hole():
    c, _ = _ring(0.0, 0.0, 1.0, 1.0, n=3, phase=np.pi / 2)
    assert exact_holes(c, np.full(3, 1.05), SQUARE).count == 0  # the triple intersection is a region
    # Radius exactly 1: the three circles go through the origin, the 'hole' has shrunk to a point.
    assert exact_holes(c, np.full(3, 1.0), SQUARE).count == 0
    # 1 um smaller: a real hole, tiny (5e-12 m^2), with the closed-form area; 1 um larger: covered.
    tiny = exact_holes(c, np.full(3, 1.0 - 1e-6), SQUARE)
    assert tiny.count == 1
    assert tiny.area == pytest.approx(_ring_hole_area(3, 1.0, 1.0 - 1e-6), rel=1e-6)
    assert exact_holes(c, np.full(3, 1.0 + 1e-6), SQUARE).count == 0


def test_exact_ring_of_six_closed_form():
    c, r = _ring(0.0, 0.0, 2.0, 1.3)
    holes = exact_holes(c, r, SQUARE)
    assert holes.count == 1
    assert holes.area == pytest.approx(_ring_hole_area(6, 2.0, 1.3), rel=1e-12)
    # Its point lies in the gap: outside every disk, inside the corners' circle.
    p = holes.points[0]
    assert np.all(np.hypot(*(p - c).T) > r) and np.linalg.norm(p) < _ring_corner(6, 2.0, 1.3)
    # Broken (one disk missing): no hole.
    assert exact_holes(*_ring(0.0, 0.0, 2.0, 1.3, skip=(2,)), SQUARE).count == 0
    # The same ring in any orientation of Q, and as a clockwise polygon.
    assert exact_holes(c, r, SQUARE[::-1]).area == pytest.approx(holes.area, rel=1e-12)


def test_exact_two_rings_two_holes():
    c1, r1 = _ring(-2.2, 0.0, 1.4, 0.95)
    c2, r2 = _ring(2.2, 0.5, 1.3, 0.8, n=5)
    holes = exact_holes(np.vstack([c1, c2]), np.concatenate([r1, r2]), SQUARE * 1.25)
    assert holes.count == 2
    a1, a2 = _ring_hole_area(6, 1.4, 0.95), _ring_hole_area(5, 1.3, 0.8)
    assert sorted(holes.areas) == pytest.approx(sorted([a1, a2]), rel=1e-12)
    assert holes.areas[0] >= holes.areas[1]  # largest first
    assert holes.area == pytest.approx(a1 + a2, rel=1e-12)
    # One point in each gap.
    assert {int(np.argmin(np.hypot(*(p - [(-2.2, 0.0), (2.2, 0.5)]).T))) for p in holes.points} == {0, 1}


def test_exact_ring_with_an_island():
    c, r = _ring(0.0, 0.0, 2.0, 1.3)
    gap = _ring_hole_area(6, 2.0, 1.3)
    # An island disk of radius 0.3 in the middle: still one hole, its area less the island's.
    holes = exact_holes(np.vstack([c, [0.1, -0.05]]), np.append(r, 0.3), SQUARE)
    assert holes.count == 1
    assert holes.area == pytest.approx(gap - np.pi * 0.09, rel=1e-12)
    # A ring with its own hole inside the gap (a small ring of three, and an island in its hole): the
    # gap less the small ring's filled area, the small ring's hole less the island.
    cs, rs = _ring(0.0, 0.0, 0.2, 0.18, n=3)
    small = _ring_hole_area(3, 0.2, 0.18)
    # The small ring's union by inclusion-exclusion (no triple intersection): 3 disks less 3 lenses.
    d = 0.2 * math.sqrt(3)
    lens = 2 * 0.18**2 * math.acos(d / 0.36) - 0.5 * d * math.sqrt(4 * 0.18**2 - d * d)
    union3 = 3 * math.pi * 0.18**2 - 3 * lens
    nested = exact_holes(np.vstack([c, cs, [0.0, 0.0]]), np.concatenate([r, rs, [0.005]]), SQUARE)
    assert nested.count == 2
    assert nested.areas[0] == pytest.approx(gap - union3 - small, rel=1e-10)
    assert nested.areas[1] == pytest.approx(small - np.pi * 0.005**2, rel=1e-9)


def test_exact_island_touching_the_ring_seals_six_holes():
    # The arcs of the ring of six come closest to the middle at 2 - 1.3 = 0.7: an island of radius 0.7
    # touches all six and seals six curvilinear triangles; 1e-9 smaller, one hole around the island.
    c, r = _ring(0.0, 0.0, 2.0, 1.3)
    gap = _ring_hole_area(6, 2.0, 1.3)
    for rad, count in ((0.7, 6), (0.7 + 1e-9, 6), (0.7 - 1e-9, 1)):
        holes = exact_holes(np.vstack([c, [0.0, 0.0]]), np.append(r, rad), SQUARE)
        assert holes.count == count, rad
        assert holes.area == pytest.approx(gap - np.pi * rad**2, rel=1e-7)
        if count == 6:
            assert holes.areas == pytest.approx([(gap - np.pi * 0.49) / 6] * 6, rel=1e-6)


def test_exact_gap_open_to_the_boundary_is_not_a_hole():
    # The ring's gap reaches x = 3.5 + 0.9 > 4: open to Q's edge.
    assert exact_holes(*_ring(3.5, 0.0, 2.0, 1.3), SQUARE).count == 0
    assert exact_holes(*_ring(1.0, 0.0, 2.0, 1.3), SQUARE).count == 1


def test_exact_hole_cut_or_touched_by_an_edge_of_q():
    # The gap's corners at 30 deg and -30 deg are its farthest points east, at x = t0 cos 30.
    c, r = _ring(0.0, 0.0, 2.0, 1.3)
    east = _ring_corner(6, 2.0, 1.3) * math.cos(math.pi / 6)

    def q(x):
        return np.array([[-4.0, -4.0], [x, -4.0], [x, 4.0], [-4.0, 4.0]])

    assert exact_holes(c, r, q(east - 0.05)).count == 0  # cut: the gap leaves Q
    assert exact_holes(c, r, q(east)).count == 0  # touching Q's boundary at two corners
    assert exact_holes(c, r, q(east + 1e-6)).count == 1
    # A slanted edge through a corner, and one 1e-6 beyond it (Q need not be axis-aligned).
    corner = _ring_corner(6, 2.0, 1.3) * np.array([math.cos(math.pi / 6), math.sin(math.pi / 6)])
    for shift, count in ((0.0, 0), (1e-6, 1)):
        t = corner + shift * np.array([1.0, 1.0]) / math.sqrt(2)
        tri = np.array([[-6.0, -6.0], t + (6.0, -6.0), t + (-6.0, 6.0)])
        assert exact_holes(c, r, tri).count == count


def test_exact_tangent_disks():
    # Three pairwise tangent unit disks enclose a curvilinear triangle: a hole of area sqrt 3 - pi / 2.
    c = np.array([[0.0, 0.0], [2.0, 0.0], [1.0, math.sqrt(3)]])
    one = np.ones(3)
    holes = exact_holes(c, one, SQUARE)
    assert holes.count == 1 and holes.area == pytest.approx(math.sqrt(3) - math.pi / 2, rel=1e-12)
    assert np.linalg.norm(holes.points[0] - c.mean(axis=0)) < 2 / math.sqrt(3) - 1
    # Two tangent disks seal nothing.
    assert exact_holes(c[:2], one[:2], SQUARE).count == 0
    # A ring of six, neighbours tangent: one hole of area (6 sqrt 3 - 2 pi) R^2.
    rt, rad = _ring(0.0, 0.0, 2.0, 1.0)
    tangent = exact_holes(rt, rad, SQUARE)
    assert tangent.count == 1 and tangent.area == pytest.approx(6 * math.sqrt(3) - 2 * math.pi, rel=1e-12)


@pytest.mark.parametrize("eps", [1e-9, 1e-7])
def test_exact_near_tangencies(eps):
    c = np.array([[0.0, 0.0], [2.0, 0.0], [1.0, math.sqrt(3)]])
    # Gaps of 2 eps between the three: open channels, no hole; overlaps of 2 eps: sealed.
    assert exact_holes(c, np.full(3, 1.0 - eps), SQUARE).count == 0
    sealed = exact_holes(c, np.full(3, 1.0 + eps), SQUARE)
    assert sealed.count == 1 and sealed.area == pytest.approx(math.sqrt(3) - math.pi / 2, rel=1e-5)
    rt, _ = _ring(0.0, 0.0, 2.0, 1.0)
    assert exact_holes(rt, np.full(6, 1.0 - eps), SQUARE).count == 0
    assert exact_holes(rt, np.full(6, 1.0 + eps), SQUARE).count == 1
    # One neighbour pair apart by 2 eps opens the ring.
    gap = np.full(6, 1.0 + eps)
    gap[[0, 1]] = 1.0 - 2 * eps
    assert exact_holes(rt, gap, SQUARE).count == 0


def test_exact_coincident_and_nested_disks_change_nothing():
    c, r = _ring(0.0, 0.0, 2.0, 1.3)
    base = exact_holes(c, r, SQUARE)
    # Every disk twice, a disk inside one of them, a disk internally tangent to another, zero radii.
    c2 = np.vstack([c, c, c[0] + (0.1, 0.1), c[1] + 0.3 * (c[1] / 2), c[2]])
    r2 = np.concatenate([r, r, [0.5, 1.0, 0.0]])
    holes = exact_holes(c2, r2, SQUARE)
    assert holes.count == 1 and holes.area == pytest.approx(base.area, rel=1e-12)
    # Coincident disks that seal a gap together with others (the tangent triangle, its disks doubled).
    ct = np.array([[0.0, 0.0], [2.0, 0.0], [1.0, math.sqrt(3)]])
    assert exact_holes(np.vstack([ct, ct]), np.ones(6), SQUARE).count == 1


def test_exact_agents_outside_q():
    c, r = _ring(0.0, 0.0, 2.0, 1.3)
    base = exact_holes(c, r, SQUARE).area
    # A hole inside Q sealed by disks mostly outside it: Q = [-1, 1]^2 holds only the gap (corners at
    # 0.90 m from the middle, inside the square's inscribed circle of radius 1).
    small = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
    holes = exact_holes(c, r, small)
    assert holes.count == 1 and holes.area == pytest.approx(base, rel=1e-12)
    # Q inside the gap: Q \ U = Q touches Q's boundary, not a hole.
    assert exact_holes(c, r, small * 0.5).count == 0
    # Disks entirely outside Q, one ring of them with its own gap: nothing changes in Q.
    far_c, far_r = _ring(10.0, 0.0, 2.0, 1.3)
    holes = exact_holes(np.vstack([c, far_c, [[20.0, 20.0]]]), np.concatenate([r, far_r, [5.0]]), SQUARE)
    assert holes.count == 1 and holes.area == pytest.approx(base, rel=1e-12)
    assert exact_holes(far_c, far_r, SQUARE).count == 0


def test_exact_rejects_bad_input():
    with pytest.raises(ValueError):
        exact_holes([[0.0, 0.0]], [1.0, 2.0], SQUARE)
    with pytest.raises(ValueError):
        exact_holes([[0.0, np.nan]], [1.0], SQUARE)


# ---- random configurations: the exact detector against a fine grid, the grid counter against it ------


def _random_configuration(seed, scale):
    """A jittered square lattice of up to 16 disks near the radius at which gaps open, over a random
    convex Q that cuts through them (so holes, gaps open to Q's edge, and holes cut by it all occur)."""
    rng = np.random.default_rng(seed)
    k = int(rng.integers(3, 8))
    ang = np.sort(rng.uniform(0, 2 * np.pi, k))
    pts = np.column_stack([np.cos(ang), np.sin(ang)]) * rng.uniform(2.5, 4.0, (k, 1))
    poly = pts[ConvexHull(pts).vertices]
    lattice = np.array([[1.6 * i, 1.6 * j] for i in range(-2, 2) for j in range(-2, 2)])
    c = lattice + rng.uniform(-0.25, 0.25, lattice.shape) + rng.uniform(-1, 1, 2)
    c = c[rng.uniform(size=len(c)) < 0.9]
    r = rng.uniform(0.95, 1.25, len(c))
    return c * scale, r * scale, poly * scale


def _inside_q(p, poly, m):
    return all((b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0]) >= -m * np.hypot(*(b - a))
               for a, b in zip(poly, np.roll(poly, -1, axis=0), strict=True))


def _resolved(c, r, poly, m):
    """No change of topology within m: the events are two circles touching (outside or inside), three
    circles through one point, a crossing point on an edge of Q, a circle touching an edge, a vertex of Q
    on a circle. An event counts where it happens in Q and no other disk covers it with a margin m;
    without one the holes stay the same under any change of the disks or Q smaller than m, which is what
    lets a grid of cell m / 2 decide them."""
    n = len(r)

    def relevant(p, own):
        dist = np.hypot(*(p - c).T) - r
        dist[list(own)] = np.inf
        return _inside_q(p, poly, m) and not np.any(dist < -m)

    d = np.hypot(*(c[:, None] - c[None]).transpose(2, 0, 1))
    crossings = []
    for i, j in itertools.combinations(range(n), 2):
        e = (c[j] - c[i]) / d[i, j]
        if abs(d[i, j] - r[i] - r[j]) < m and relevant(c[i] + r[i] * e, (i, j)):
            return False
        if abs(d[i, j] - abs(r[i] - r[j])) < m:
            big, sign = (i, 1.0) if r[i] > r[j] else (j, -1.0)
            if relevant(c[big] + sign * r[big] * e, (i, j)):
                return False
        if abs(r[i] - r[j]) < d[i, j] < r[i] + r[j]:
            a = (d[i, j] ** 2 + r[i] ** 2 - r[j] ** 2) / (2 * d[i, j])
            h = math.sqrt(r[i] ** 2 - a * a)
            crossings += [(c[i] + a * e + s * h * np.array([-e[1], e[0]]), i, j) for s in (1.0, -1.0)]
    for p, i, j in crossings:
        on = [k for k in np.flatnonzero(np.abs(np.hypot(*(p - c).T) - r) < m) if k not in (i, j)]
        if on and relevant(p, (i, j, *on)):
            return False
    for a, b in zip(poly, np.roll(poly, -1, axis=0), strict=True):
        nrm = np.array([b[1] - a[1], a[0] - b[0]]) / np.hypot(*(b - a))
        for k in np.flatnonzero(np.abs(np.abs((c - a) @ nrm) - r) < m):
            if relevant(c[k] - ((c[k] - a) @ nrm) * nrm, (k,)):
                return False
        if any(abs((p - a) @ nrm) < m and relevant(p, (i, j)) for p, i, j in crossings):
            return False
        if any(relevant(a, (k,)) for k in np.flatnonzero(np.abs(np.hypot(*(a - c).T) - r) < m)):
            return False
    return True


def _fine_grid_holes(c, r, poly, h):
    """Independent of both detectors: cell centres h apart over Q's box, free = in Q and outside every
    disk; 8-connected components of free-or-outside cells; the components without an outside cell (or
    the padding) are holes. Returns (labels, hole ids, cells per hole, x0, y0)."""
    lo, hi = poly.min(axis=0), poly.max(axis=0)
    x = np.arange(lo[0] + h / 2, hi[0], h)
    y = np.arange(lo[1] + h / 2, hi[1], h)
    X, Y = np.meshgrid(x, y)
    inq = np.all([(b[0] - a[0]) * (Y - a[1]) - (b[1] - a[1]) * (X - a[0]) > 0
                  for a, b in zip(poly, np.roll(poly, -1, axis=0), strict=True)], axis=0)
    cov = np.any([(X - cx) ** 2 + (Y - cy) ** 2 <= rad * rad for (cx, cy), rad in zip(c, r, strict=True)], axis=0)
    lab, n = ndimage.label(np.pad(~cov | ~inq, 1, constant_values=True), structure=np.ones((3, 3)))
    outside = set(np.unique(lab[np.pad(~inq, 1, constant_values=True)]).tolist())
    ids = [k for k in range(1, n + 1) if k not in outside]
    sizes = np.bincount(lab.ravel(), minlength=n + 1)[ids]
    return lab[1:-1, 1:-1], ids, sizes, x[0], y[0]


def test_exact_matches_a_fine_grid_on_random_configurations():
    h = 0.01
    compared = holes_seen = 0
    for seed in range(70):
        c, r, poly = _random_configuration(seed, 1.0)
        if not _resolved(c, r, poly, 2 * h):
            continue
        lab, ids, sizes, x0, y0 = _fine_grid_holes(c, r, poly, h)
        exact = exact_holes(c, r, poly)
        if np.any(sizes < 30) or any(a < 30 * h * h for a in exact.areas):
            continue  # a hole of a few cells: the fine grid cannot tell it from a pinch
        compared += 1
        holes_seen += exact.count
        assert exact.count == len(ids), seed
        if not exact.count:
            continue
        # Each hole's point falls in its own grid hole, and the areas agree within the rim cells.
        ij = np.round((exact.points - (x0, y0)) / h).astype(int)
        cell = lab[ij[:, 1], ij[:, 0]]
        assert sorted(cell.tolist()) == sorted(ids), seed
        grid_area = dict(zip(ids, sizes * h * h, strict=True))
        for k, a in zip(cell, exact.areas, strict=True):
            assert grid_area[k] == pytest.approx(a, abs=h * math.sqrt(a)), seed
    assert compared >= 20 and holes_seen >= 10  # the comparison is not vacuous


def test_grid_counter_matches_the_exact_one_where_it_resolves_the_geometry():
    # The product's scale: fields of view about 3 m, 5 cm cells. The old 4-connected topology fails here.
    res = 0.05
    compared = holes_seen = old_wrong = 0
    for seed in range(280):
        c, r, poly = _random_configuration(seed, 3.0)
        if not _resolved(c, r, poly, 2 * res):
            continue
        exact = exact_holes(c, r, poly)
        if any(a < 10 * res * res for a in exact.areas):
            continue
        g = make_grid(poly, res, 1.0, [])
        compared += 1
        holes_seen += exact.count
        assert find_holes(c, r, g).count == exact.count, seed
        old_wrong += _four_connected_count(c, r, g) != exact.count
    assert compared >= 25 and holes_seen >= 10
    assert old_wrong >= 3  # the configurations include the crossings that fooled the 4-connected count


def _four_connected_count(c, r, g):
    gap = g.inside & ~covered(c, r, g)
    lab, _ = ndimage.label(np.pad(gap | ~g.inside, 1, constant_values=True))
    outside = np.unique(lab[np.pad(~g.inside, 1, constant_values=True)])
    inner = lab[1:-1, 1:-1][gap]
    return np.unique(inner[~np.isin(inner, outside)]).size


def test_exact_holes_on_a_square_of_four_and_a_100_agent_lattice():
    # Their cost is measured in tools/bench_core.py (no wall time in tests): these are the same inputs.
    q = SQUARE * 1.5
    four = np.array([[-1.8, -1.6], [2.0, -1.8], [2.1, 2.0], [-1.7, 2.2]]) * 1.25  # a hole in the middle
    assert exact_holes(four, np.full(4, 3.0), q).count == 1
    rng = np.random.default_rng(0)
    lattice = np.stack(np.meshgrid(np.arange(10), np.arange(10)), -1).reshape(-1, 2) * 4.0 - 18.0
    c = lattice + rng.normal(0, 0.4, lattice.shape)
    r = 2.6 * rng.uniform(0.9, 1.1, 100)
    assert exact_holes(c, r, SQUARE * 5.0).count > 20


# ---- what the product reports --------------------------------------------------------------------------


def test_step_metrics_and_evaluate_report_the_exact_count():
    # A real hole smaller than a grid cell: three fields of view (Delta = 1.99 m) around a cell corner,
    # 2 m from it. The exact detector sees it; no cell centre lies in it, so the grid cannot.
    from gcs import evaluate, load_mission
    from gcs.evaluate import step_metrics

    m = load_mission(PAPER)
    g = m.grid()
    corner = np.array([g.x[120] + g.res / 2, g.y[120] + g.res / 2])
    c, _ = _ring(*corner, 2.0, 1.99, n=3, phase=np.pi / 2)
    states = np.column_stack([c, np.full(3, 3.0), np.full(3, m.sensing.r * 3.0 / 1.99)])
    area = _ring_hole_area(3, 2.0, 1.99)
    assert 0 < area < 1e-3
    assert count_holes(states, g, m.sensing.r) == 0
    cost, n_holes = step_metrics(states, g, m.controller_config(), m.polygon)
    assert n_holes == 1 and np.isfinite(cost.H)
    # evaluate (four agents: the fourth far off in a corner) reports the exact count and area, and the
    # grid's count beside it.
    four = np.vstack([states, [-5.0, 5.0, 1.5, 12.0]])
    ev = evaluate(m, four)
    assert ev.holes == 1 and ev.hole_area == pytest.approx(area, rel=1e-6) and ev.grid_holes == 0


# ---- the compiled detector against an independent reference ---------------------------------------------
# tests/reference.py counts the holes another way (the nerve of the disks, and a fine raster for where they
# lie and how large they are), with margins of its own: where it cannot tell, it says so (`Undecided`) and the
# case is counted as skipped. Where it can, the compiled detector's count is its count, each area is its area
# within the raster's rim, and each point lies in a hole (outside every disk, inside Q, in a raster hole).


def _assert_agrees_with_reference(c, r, poly):
    """The compiled detector against the reference. Returns (the compiled answer, whether compared)."""
    got = exact_holes(c, r, poly)
    assert len(got.areas) == got.count and all(type(a) is float for a in got.areas)
    assert got.area == pytest.approx(sum(got.areas), rel=1e-12, abs=1e-300)
    assert list(got.areas) == sorted(got.areas, reverse=True)
    assert got.points.shape == (got.count, 2)
    cc, rr = np.asarray(c, float).reshape(-1, 2), np.asarray(r, float)
    for p in got.points:  # a point of a hole: in no disk, inside Q
        assert np.all(np.hypot(*(cc - p).T) > rr)
        assert signed_distance_to_polygon(p[0], p[1], poly) > 0
    try:
        ref = holes_reference(c, r, poly)
    except Undecided:
        return got, False
    assert got.count == ref.count
    if ref.areas is not None and got.count:
        for a, b, tol in zip(got.areas, ref.areas, ref.area_tol, strict=True):
            assert a == pytest.approx(b, abs=tol)
        # Each point in its own hole: the raster's hole with the pixel nearest to it (the point lies just off the
        # arc of a disk, so its own pixel may be covered).
        jj, ii = np.nonzero(ref.label)
        seen = [int(ref.label[jj[k], ii[k]]) for k in
                (np.argmin(np.hypot(ref.x0 + ii * ref.h - px, ref.y0 + jj * ref.h - py)) for px, py in got.points)]
        assert sorted(seen) == list(range(1, got.count + 1))
    return got, True


def _convex_polygon(rng, scale):
    """A random convex polygon (3 to 9 vertices) about the origin, counter-clockwise or not; now and then
    closed (its first vertex repeated: an edge of length 0)."""
    pts = rng.normal(size=(int(rng.integers(6, 13)), 2)) * scale
    poly = pts[ConvexHull(pts).vertices]
    if rng.uniform() < 0.3:
        poly = poly[::-1]
    if rng.uniform() < 0.05:
        poly = np.vstack([poly, poly[:1]])
    return poly


def _scattered(rng):
    """Up to 40 disks scattered over a square or a random convex Q."""
    n = int(rng.integers(3, 40))
    c, r = rng.uniform(-5, 5, (n, 2)), rng.uniform(0.5, 2.5, n)
    return c, r, SQUARE * rng.uniform(0.75, 1.75) if rng.uniform() < 0.5 else _convex_polygon(rng, 5.0)


def _lattice_team(rng):
    """A jittered square lattice of up to 100 fields of view 3.8 m apart (as the benchmarks' teams), their
    radii near the one at which the gaps open, some agents missing, Q a margin beyond."""
    k = int(rng.integers(2, 11))
    lattice = np.stack(np.meshgrid(np.arange(k), np.arange(k)), -1).reshape(-1, 2) * 3.8 - 1.9 * (k - 1)
    c = lattice + rng.uniform(-0.4, 0.4, lattice.shape)
    r = 3.8 * rng.uniform(0.66, 0.78) * rng.uniform(0.95, 1.05, len(c))
    keep = rng.uniform(size=len(c)) < rng.uniform(0.8, 1.0)
    return c[keep], r[keep], SQUARE / 4.0 * (1.9 * k + rng.uniform(0.0, 3.0))


def _near_tangent(rng):
    """A ring of disks whose neighbours touch, overlap or miss by 0 to 1e-7 of their radius (within and
    beyond the tangency tolerance), sometimes with a middle disk that (nearly) touches them all."""
    eps = rng.choice([0.0, 1e-16, 1e-14, 1e-13, 1e-12, 3e-12, 1e-11, 1e-9, 1e-7]) * rng.choice([-1.0, 1.0])
    n, rad = int(rng.integers(3, 9)), rng.uniform(0.5, 2.0)
    a = rad / math.sin(math.pi / n)  # neighbours tangent
    c, r = _ring(*rng.uniform(-1, 1, 2), a, rad * (1 + eps), n=n, phase=rng.uniform(0, 2 * np.pi))
    if rng.uniform() < 0.5:
        r[rng.integers(0, n, 2)] *= 1 + rng.choice([-1.0, 1.0]) * rng.choice([1e-15, 1e-13, 1e-12, 1e-10])
    if rng.uniform() < 0.3:
        c, r = np.vstack([c, c.mean(axis=0)]), np.append(r, (a - rad) * (1 + eps))
    return c, r, SQUARE / 4.0 * (a + rad) * rng.uniform(1.05, 3.0)


def _doubled_and_nested(rng):
    """A ring with coincident copies of its disks, disks inside others (some within the tolerance of
    internal tangency), radii 0 and negative, shuffled."""
    c, r = _ring(0.0, 0.0, 2.0, rng.uniform(1.0, 1.4), n=int(rng.integers(3, 8)), phase=rng.uniform(0, 2 * np.pi))
    cs, rs = [c], [r]
    if rng.uniform() < 0.7:
        cs, rs = [c, c.copy()], [r, r.copy()]
    idx = rng.integers(0, len(r), int(rng.integers(1, 5)))
    off = rng.normal(size=(len(idx), 2)) * 0.2
    cs.append(c[idx] + off)
    rs.append(np.maximum(r[idx] - np.hypot(*off.T) - rng.choice([0.0, 1e-13, 0.1], len(idx)), 0.01))
    if rng.uniform() < 0.5:  # internally tangent
        k, t, s = int(rng.integers(0, len(r))), rng.uniform(0, 2 * np.pi), rng.uniform(0.2, 0.9)
        cs.append(c[k] + (1 - s) * r[k] * np.array([[math.cos(t), math.sin(t)]]))
        rs.append(np.array([s * r[k]]))
    cs.append(rng.uniform(-3, 3, (2, 2)))
    rs.append(rng.choice([0.0, -1.0], 2))
    c, r = np.vstack(cs), np.concatenate(rs)
    perm = rng.permutation(len(r))
    return c[perm], r[perm], SQUARE * rng.uniform(0.9, 1.5) if rng.uniform() < 0.6 else _convex_polygon(rng, 5.0)


def _holes_in_holes(rng):
    """A big ring whose gap holds islands: small rings with holes of their own (some with an island in
    them: nested holes) and loose disks; Q a square or a random convex polygon around it."""
    n, big = int(rng.integers(8, 16)), rng.uniform(6.0, 9.0)
    rad = big * math.sin(math.pi / n) * rng.uniform(1.05, 1.3)
    c, r = _ring(0.0, 0.0, big, rad, n=n, phase=rng.uniform(0, 2 * np.pi))
    cs, rs = [c], [r]
    for _ in range(int(rng.integers(1, 4))):
        k, a = int(rng.integers(3, 7)), rng.uniform(0.8, 1.6)
        rk = a * math.sin(math.pi / k) * rng.uniform(1.02, 1.4)
        mid = rng.uniform(-1, 1, 2) * (big - rad - a - rk) * 0.6
        cs.append(_ring(*mid, a, rk, n=k, phase=rng.uniform(0, 2 * np.pi))[0])
        rs.append(np.full(k, rk))
        if rng.uniform() < 0.5:
            cs.append(mid[None])
            rs.append(np.array([rng.uniform(0.05, 0.3) * a]))
    if rng.uniform() < 0.5:
        cs.append(rng.uniform(-2, 2, (3, 2)))
        rs.append(rng.uniform(0.1, 0.5, 3))
    c, r = np.vstack(cs), np.concatenate(rs)
    if rng.uniform() < 0.7:
        return c, r, SQUARE / 4.0 * (big + rad) * rng.uniform(1.02, 1.5)
    return c, r, _convex_polygon(rng, big * 1.2)


def _through_one_point(rng):
    """Three to five circles through one point, exactly or within 1e-15 to 1e-9 of it."""
    p, m = rng.uniform(-1, 1, 2), int(rng.integers(3, 6))
    t, rad = np.sort(rng.uniform(0, 2 * np.pi, m)), rng.uniform(0.8, 1.5, m)
    c = p + rad[:, None] * np.column_stack([np.cos(t), np.sin(t)])
    return c, rad * (1 + rng.choice([0.0, 1e-15, -1e-15, 1e-12, -1e-12, 1e-9, -1e-9], m)), SQUARE


def _far_from_the_origin(rng):
    """The fine-grid comparison's configurations at another scale, moved far from the origin."""
    c, r, poly = _random_configuration(int(rng.integers(0, 10**6)), rng.uniform(0.5, 3.0))
    off = rng.choice([0.0, 1e3, 1e5]) * rng.normal(size=2)
    return c + off, r, poly + off


@pytest.mark.parametrize("family", [_scattered, _lattice_team, _near_tangent, _doubled_and_nested, _holes_in_holes,
                                    _through_one_point, _far_from_the_origin], ids=lambda f: f.__name__[1:])
def test_compiled_exact_holes_agrees_with_the_reference(family):
    rng = np.random.default_rng(sum(map(ord, family.__name__)))
    holes = compared = 0
    for _ in range(100):
        got, ok = _assert_agrees_with_reference(*family(rng))
        compared += ok
        holes += got.count if ok else 0
    # Not vacuous: most cases decided, with holes among them (three circles through a point have none).
    # The near tangencies are decided only where they are exact (rounding) or beyond 1e-8 of the scene; a
    # raster cannot resolve a hole of a few pixels, nor one close to Q's edge.
    assert compared >= (25 if family is _far_from_the_origin else 40)
    if family is not _through_one_point:
        assert holes >= 5


def _bench_team(n):
    """tools/bench_core.py's lattice team of n (`_lattice`): cols x rows agents 3.8 m apart, jittered by up
    to 0.2 m (seeded by n), 3 m fields of view (the paper's altitude and lens); Q 2.2 m beyond their cells."""
    rows = max(d for d in range(1, math.isqrt(n) + 1) if n % d == 0)
    cols = n // rows
    rng = np.random.default_rng(n)
    c = np.array([[(k % cols - (cols - 1) / 2) * 3.8 + rng.uniform(-0.2, 0.2),
                   (k // cols - (rows - 1) / 2) * 3.8 + rng.uniform(-0.2, 0.2)] for k in range(n)])
    hx, hy = cols * 3.8 / 2 + 2.2, rows * 3.8 / 2 + 2.2
    return c, np.full(n, 3.0), np.array([[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]])


def test_compiled_exact_holes_on_the_benchmarks_teams_and_the_paper_mission():
    # The benchmarks' teams (hole-free at the start) and the same with the fields of view shrunk until
    # holes open; the paper mission's start and the square of four with a hole in the middle.
    from gcs.core.sensing import fov_radius
    from gcs.mission import load_mission

    for n in (4, 16, 64, 100):
        c, r, q = _bench_team(n)
        got, compared = _assert_agrees_with_reference(c, r, q)
        assert compared and got.count == 0
        got, compared = _assert_agrees_with_reference(c, 0.85 * r, q)  # 2.55 m: gaps between four close
        assert compared and got.count > 0
    m = load_mission(PAPER)
    s = m.initial_states()
    assert _assert_agrees_with_reference(s[:, :2], fov_radius(s[:, 2], s[:, 3], m.sensing.r), m.polygon)[1]
    four = np.array([[-1.8, -1.6], [2.0, -1.8], [2.1, 2.0], [-1.7, 2.2]]) * 1.25
    got, compared = _assert_agrees_with_reference(four, np.full(4, 3.0), SQUARE * 1.5)
    assert compared and got.count == 1


def test_compiled_exact_holes_on_the_hand_made_cases():
    # The rings, islands and nested holes of the tests above, tangent triangles (doubled too), and Q given
    # closed (its first vertex repeated: an edge of length 0) or clockwise.
    c, r = _ring(0.0, 0.0, 2.0, 1.3)
    cs, rs = _ring(0.0, 0.0, 0.2, 0.18, n=3)
    nested = _assert_agrees_with_reference(np.vstack([c, cs, [0.0, 0.0]]), np.concatenate([r, rs, [0.005]]), SQUARE)
    assert nested[0].count == 2 and nested[1]
    decided = 0
    for rad in (0.3, 0.7 - 1e-9, 0.7, 0.7 + 1e-9):  # 0.7: the middle disk tangent to the ring's six
        decided += _assert_agrees_with_reference(np.vstack([c, [0.0, 0.0]]), np.append(r, rad), SQUARE)[1]
    tangent = np.array([[0.0, 0.0], [2.0, 0.0], [1.0, math.sqrt(3)]])
    for eps in (0.0, 1e-9, -1e-9, 1e-13, -1e-13):
        decided += _assert_agrees_with_reference(tangent, np.full(3, 1.0 + eps), SQUARE)[1]
        decided += _assert_agrees_with_reference(np.vstack([tangent, tangent]), np.full(6, 1.0 + eps), SQUARE)[1]
    assert decided >= 8
    # The ring's one hole whichever way Q is given (a closed Q once lost every hole: its edge of length 0 had a
    # NaN normal that no arc cleared; the numpy reference of the time had the same bug).
    for q in (SQUARE, np.vstack([SQUARE, SQUARE[:1]]), SQUARE[::-1]):
        got, compared = _assert_agrees_with_reference(c, r, q)
        assert compared and got.count == 1


@pytest.mark.parametrize(("centres", "radii", "polygon", "message"), [
    ([[0.0, 0.0]], [1.0, 2.0], SQUARE, "1 centres but 2 radii"),
    ([[0.0, np.nan]], [1.0], SQUARE, "centres, radii and polygon must be finite"),
    ([[0.0, 0.0]], [np.inf], SQUARE, "centres, radii and polygon must be finite"),
    ([[0.0, 0.0]], [1.0], [[0.0, 0.0], [1.0, np.nan], [0.0, 1.0]], "centres, radii and polygon must be finite"),
    ([[0.0, 0.0]], [1.0], [[0.0, 0.0], [1.0, 0.0]], "the polygon needs at least 3 vertices"),
    # non-finite is reported before the polygon
    ([[0.0, 0.0]], [np.nan], [[0.0, 0.0], [1.0, 0.0]], "centres, radii and polygon must be finite"),
    ([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]], [1.0, 1.0, 1.0], np.zeros((0, 2)), "the polygon needs at least 3 vertices"),
])
def test_compiled_exact_holes_rejects_bad_input_by_name(centres, radii, polygon, message):
    with pytest.raises(ValueError, match=f"^{re.escape(message)}$"):
        exact_holes(centres, radii, polygon)
