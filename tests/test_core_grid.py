"""gcs/core/grid.py's cells held against the polygon itself, not against the product's own grid: the area of
Q, its bounding box, every cell centre in Q and every point of Q in a cell, and the density of eq. (26)
typed from the paper. The paper's mission (Q = [-6, 6]^2, 144 m^2) at its 0.05 m and at 0.2 m."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import ConvexHull

from gcs.core.grid import make_grid
from gcs.mission import load_mission
from tests.reference import grid_reference, signed_distance_to_polygon

PAPER = Path(__file__).resolve().parents[1] / "missions" / "paper.toml"
SQUARE12 = np.array([[-6.0, -6.0], [6.0, -6.0], [6.0, 6.0], [-6.0, 6.0]])


def _shoelace(poly):
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y)))


def _assert_cells_hold_the_polygon(g, poly, res):
    """Bounding box, centres in Q, every point of Q in a cell, and the cells' area that of Q within its rim."""
    lo, hi = poly.min(axis=0), poly.max(axis=0)
    assert g.res == res
    # The cells tile the box from its lower-left corner and reach its far sides, no cell wholly beyond them.
    assert g.x[0] - res / 2 == pytest.approx(lo[0], abs=1e-12) and g.y[0] - res / 2 == pytest.approx(lo[1], abs=1e-12)
    assert hi[0] <= g.x[-1] + res / 2 + 1e-9 and g.x[-1] - res / 2 < hi[0] - 1e-9
    assert hi[1] <= g.y[-1] + res / 2 + 1e-9 and g.y[-1] - res / 2 < hi[1] - 1e-9
    np.testing.assert_allclose(np.diff(g.x), res, rtol=1e-9)
    np.testing.assert_allclose(np.diff(g.y), res, rtol=1e-9)
    assert g.inside.shape == g.phi.shape == g.weight.shape == (g.y.size, g.x.size)
    # A cell is in Q exactly when its centre is (closed Q; no centre of these grids lies on an edge).
    X, Y = np.meshgrid(g.x, g.y)
    dist = signed_distance_to_polygon(X, Y, poly)
    assert np.all(np.abs(dist) > 1e-9)
    np.testing.assert_array_equal(g.inside, dist > 0)
    # Every point of Q lies in a cell of the grid.
    rng = np.random.default_rng(0)
    pts = rng.uniform(lo, hi, (20000, 2))
    pts = pts[signed_distance_to_polygon(pts[:, 0], pts[:, 1], poly) >= 0]
    pts = np.vstack([pts, poly])  # its corners too
    i = np.floor((pts[:, 0] - (g.x[0] - res / 2)) / res + 1e-9).astype(int)
    j = np.floor((pts[:, 1] - (g.y[0] - res / 2)) / res + 1e-9).astype(int)
    i, j = np.minimum(i, g.x.size - 1), np.minimum(j, g.y.size - 1)
    assert np.all((i >= 0) & (j >= 0))
    assert np.all(np.abs(g.x[i] - pts[:, 0]) <= res / 2 + 1e-9) and np.all(np.abs(g.y[j] - pts[:, 1]) <= res / 2 + 1e-9)
    # Area: the cells whose centre is in Q, against the shoelace area, within the cells the rim crosses
    # (at most the perimeter over res, plus one per vertex, each off by at most a cell).
    perimeter = float(np.sum(np.hypot(*np.diff(np.vstack([poly, poly[:1]]), axis=0).T)))
    rim_cells = 2 * perimeter / res + len(poly)
    assert g.inside.sum() * res * res == pytest.approx(_shoelace(poly), abs=rim_cells * res * res / 2)


@pytest.mark.parametrize("res", [0.05, 0.2])
def test_the_paper_mission_grid_covers_its_144_square_metres(res):
    # Q = [-6, 6]^2: 12 / res cells a side (240 at 0.05 m, 60 at 0.2 m), every one inside: 144 m^2 exactly.
    g = load_mission(PAPER).grid(res)
    n = round(12.0 / res)
    assert g.x.size == g.y.size == n
    assert int(g.inside.sum()) == n * n
    assert g.inside.sum() * res * res == pytest.approx(144.0, rel=1e-12)
    _assert_cells_hold_the_polygon(g, SQUARE12, res)


def test_the_paper_mission_density_is_eq_26_with_table_i():
    # phi = 10 + 3000 N1 + 2500 N2 + 600 N3 with N_k = exp(-d^T Sigma_k^-1 d / 2), typed from Table I, at a few
    # cell centres; weight = phi res^2; the integral of phi over Q by the cells against a 5x finer sum.
    m = load_mission(PAPER)
    g = m.grid()
    table = [(3000.0, (0.6, 2.8), ((20.0, 6.0), (6.0, 20.0))), (2500.0, (3.0, -0.8), ((12.0, -2.4), (-2.4, 12.0))),
             (600.0, (-0.3, 4.0), ((8.5, 2.55), (2.55, 8.5)))]

    def phi(x, y):
        out = 10.0
        for k, (mx, my), ((a, b), (c, d)) in table:
            det = a * d - b * c
            dx, dy = x - mx, y - my
            out += k * math.exp(-0.5 * (d * dx * dx - (b + c) * dx * dy + a * dy * dy) / det)
        return out

    for j, i in [(0, 0), (120, 120), (239, 0), (57, 181), (239, 239)]:
        assert g.phi[j, i] == pytest.approx(phi(g.x[i], g.y[j]), rel=1e-12)
        assert g.weight[j, i] == pytest.approx(phi(g.x[i], g.y[j]) * 0.05**2, rel=1e-12)
    fine = grid_reference(m.polygon, 0.01, 10.0, [(k, np.array(mu), np.array(cov)) for k, mu, cov in table])
    assert g.weight.sum() == pytest.approx(fine.weight.sum(), rel=1e-4)


@pytest.mark.parametrize("seed", range(8))
def test_a_random_convex_polygon_is_held_by_its_cells(seed):
    # Not a whole number of cells a side, not axis-aligned, either orientation: the grid is the reference's.
    rng = np.random.default_rng(seed)
    pts = rng.normal(size=(9, 2)) * 4.0 + rng.uniform(-20, 20, 2)
    poly = pts[ConvexHull(pts).vertices]
    res = float(rng.choice([0.05, 0.13, 0.2]))
    gauss = [(500.0, rng.uniform(-3, 3, 2), np.array([[4.0, 1.0], [1.0, 3.0]]))]
    g = make_grid(poly, res, 2.0, gauss)
    _assert_cells_hold_the_polygon(g, poly, res)
    ref = grid_reference(poly, res, 2.0, gauss)
    np.testing.assert_array_equal(g.inside, ref.inside)
    np.testing.assert_allclose(g.x, ref.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(g.y, ref.y, rtol=0, atol=1e-12)
    np.testing.assert_allclose(g.phi, ref.phi, rtol=1e-12)
    np.testing.assert_allclose(g.weight, ref.weight, rtol=1e-12)


def test_a_polygon_without_width_or_height_still_has_a_row_and_a_column():
    # Q degenerate to a segment (width 0, then height 0): one column (row) of cells, none of them in Q's
    # interior but every one of them on the segment's line, so the grid's arrays are never empty.
    for poly in (np.array([[1.0, -2.0], [1.0, 2.0], [1.0, 0.0]]), np.array([[-2.0, 1.0], [2.0, 1.0], [0.0, 1.0]])):
        g = make_grid(poly, 0.5, 1.0, [])
        assert g.weight.shape == (g.y.size, g.x.size) and min(g.x.size, g.y.size) == 1 and max(g.shape) == 8
