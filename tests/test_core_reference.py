"""tests/reference.py's own answers on cases with known ones, so that what the product is held to is right:
the nerve's count of gaps, the raster's holes and areas against closed forms, the reference grid's cells."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tests.reference import Undecided, grid_reference, holes_reference, nerve_betti1

SQUARE = np.array([[-4.0, -4.0], [4.0, -4.0], [4.0, 4.0], [-4.0, 4.0]])


def _ring(a, rad, n=6, skip=()):
    t = [2 * np.pi * k / n for k in range(n) if k not in skip]
    return np.array([[a * math.cos(x), a * math.sin(x)] for x in t]), np.full(len(t), rad)


def test_the_nerve_counts_the_gaps_of_rings():
    c, r = _ring(2.0, 1.3)
    assert nerve_betti1(c, r) == 1  # a closed ring of six: one gap
    assert nerve_betti1(*_ring(2.0, 1.3, skip=(2,))) == 0  # broken
    assert nerve_betti1(np.vstack([c, [0.0, 0.0]]), np.append(r, 0.5)) == 1  # an island in the gap: still one
    # ... but the island touching all six (2 - 1.3 = 0.7 plus a hair) splits the gap in six.
    assert nerve_betti1(np.vstack([c, [0.0, 0.0]]), np.append(r, 0.75)) == 6
    two = np.vstack([c - (5.0, 0.0), c + (5.0, 0.0)])
    assert nerve_betti1(two, np.concatenate([r, r])) == 2
    # Three disks through one point share it: no gap; pulled apart by 1e-6 of their size: one.
    tri = np.array([[1.0, 0.0], [-0.5, math.sqrt(3) / 2], [-0.5, -math.sqrt(3) / 2]])
    assert nerve_betti1(tri, np.ones(3)) == 0
    assert nerve_betti1(tri, np.full(3, 1.0 - 1e-6)) == 1
    with pytest.raises(Undecided):
        nerve_betti1(tri, np.full(3, 1.0 - 1e-10))  # within the margins


def test_the_raster_finds_the_ring_hole_with_its_closed_form_area():
    # The ring of six's gap: the hexagon on its corners, t0 from the middle, minus six circular segments.
    a, rad, k = 2.0, 1.3, 6
    t0 = a * math.cos(math.pi / k) - math.sqrt(rad**2 - (a * math.sin(math.pi / k)) ** 2)
    beta = math.asin(t0 * math.sin(math.pi / k) / rad)
    area = 0.5 * k * t0**2 * math.sin(2 * math.pi / k) - k * 0.5 * rad**2 * (2 * beta - math.sin(2 * beta))
    c, r = _ring(a, rad)
    # Q cutting a disk (so the raster decides, not the nerve alone), well away from the gap.
    q = SQUARE * np.array([1.0, 0.7])  # y within 2.8 m: the disks at y = +-1.73 reach 3.03 m
    ref = holes_reference(c, r, q)
    assert ref.count == 1 and ref.areas is not None and ref.area_tol is not None
    assert abs(ref.areas[0] - area) <= ref.area_tol[0] and ref.area_tol[0] < 0.1 * area
    # Q's edge through the gap: no hole. Every disk well inside Q: the nerve's count.
    assert holes_reference(c, r, SQUARE * np.array([1.0, 0.1])).count == 0
    assert holes_reference(c, r, SQUARE).count == 1 and holes_reference(c, r, SQUARE).areas is None


@pytest.mark.parametrize(("res", "cells"), [(0.05, 240), (0.2, 60), (0.07, 172)])
def test_the_reference_grid_tiles_the_square(res, cells):
    # 12 m / res cells a side, rounded up (12 / 0.07 = 171.4: 172), centres half a cell in from the corner.
    g = grid_reference(SQUARE * 1.5, res, 1.0, [])
    assert g.x.size == g.y.size == cells
    assert g.x[0] == pytest.approx(-6.0 + res / 2) and g.y[-1] == pytest.approx(-6.0 + (cells - 0.5) * res)
    inside = math.floor(12.0 / res - 0.5) + 1  # centres -6 + (k + 1/2) res <= 6
    assert int(g.inside.sum()) == inside**2 and g.weight.sum() == pytest.approx(inside**2 * res * res, rel=1e-12)
