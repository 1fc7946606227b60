"""Holes after Definition 1, counted from the fields of view alone (never from the barrier values).

On the grid: the uncovered cells of Q form connected components (4-connected, so that two disks that
only touch diagonally across a cell do not seal a gap); a component is a hole when it touches neither
the outside of Q nor the edge of the grid. A gap open to the boundary of Q is not a hole.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from scipy import ndimage

from gcs.core.grid import Grid
from gcs.core.sensing import fov_radius


class Holes(NamedTuple):
    """count: number of holes; area: their total area [m^2]; labels: (ny, nx) hole id per cell, 0 elsewhere."""

    count: int
    area: float
    labels: np.ndarray


def covered(centres: np.ndarray, radii: np.ndarray, grid: Grid) -> np.ndarray:
    """(ny, nx) bool: the cell centre lies in at least one field of view (disk (c_k, Delta_k))."""
    cov = np.zeros(grid.shape, dtype=bool)
    for (cx, cy), rad in zip(np.asarray(centres, float).reshape(-1, 2), np.asarray(radii, float), strict=True):
        sy, sx = grid.window(cx, cy, rad)
        if sy.start == sy.stop or sx.start == sx.stop:
            continue
        d2 = (grid.y[sy, None] - cy) ** 2 + (grid.x[None, sx] - cx) ** 2
        cov[sy, sx] |= d2 <= rad * rad
    return cov


def find_holes(centres: np.ndarray, radii: np.ndarray, grid: Grid) -> Holes:
    """Holes of the team's coverage of Q. centres: (n, 2) [m]; radii: (n,) [m]."""
    gap = grid.inside & ~covered(centres, radii, grid)
    # Pad with a ring of "outside" so that components reaching the grid edge join the outside.
    free = np.pad(gap | ~grid.inside, 1, constant_values=True)
    labels, _ = ndimage.label(free)
    outside = np.unique(labels[np.pad(~grid.inside, 1, constant_values=True)])
    hole_labels = labels[1:-1, 1:-1].copy()
    hole_labels[~gap | np.isin(hole_labels, outside)] = 0
    ids = np.unique(hole_labels[hole_labels > 0])
    relabelled = np.zeros_like(hole_labels)
    for new, old in enumerate(ids, start=1):
        relabelled[hole_labels == old] = new
    area = float(np.count_nonzero(relabelled)) * grid.res**2
    return Holes(int(ids.size), area, relabelled)


def count_holes(states: np.ndarray, grid: Grid, r: float) -> int:
    """Number of holes for states (n, 4) rows (x, y, z, lambda); Delta = r z / lambda."""
    s = np.asarray(states, float).reshape(-1, 4)
    return find_holes(s[:, :2], fov_radius(s[:, 2], s[:, 3], r), grid).count
