"""Hole counting after Definition 1, against hand-built configurations and an independent BFS flood fill."""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest

from gcs.core.grid import make_grid
from gcs.core.holes import count_holes, covered, find_holes
from tests.core_cases import square_grid


def _ring(cx, cy, a, rad, n=6, skip=()):
    """n disks of radius rad with centres on a circle of radius a around (cx, cy)."""
    ang = [2 * np.pi * k / n for k in range(n) if k not in skip]
    return np.array([[cx + a * np.cos(t), cy + a * np.sin(t)] for t in ang]), np.full(len(ang), rad)


def _bfs_holes(centres, radii, grid):
    """Independent count: 4-connected components of uncovered cells of Q (cell centre outside every disk)
    that neither reach the edge of the grid nor touch a cell outside Q. Returns (count, cells in holes)."""
    X, Y = np.meshgrid(grid.x, grid.y)
    cov = np.zeros(X.shape, dtype=bool)
    for (cx, cy), rad in zip(centres, radii, strict=True):
        cov |= (X - cx) ** 2 + (Y - cy) ** 2 <= rad**2
    gap = grid.inside & ~cov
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
                for jj, ii in ((j + 1, i), (j - 1, i), (j, i + 1), (j, i - 1)):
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
