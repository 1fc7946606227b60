"""The mission space Q as a regular grid of cells, and the density phi on it (eq. 26).

Integrals over Q are sums over cell centres times the cell area. Arrays are indexed [row, col] =
[y, x]: `phi[j, i]` is the density at `(x[i], y[j])`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def density(qx: np.ndarray, qy: np.ndarray, base: float,
            gaussians: list[tuple[float, np.ndarray, np.ndarray]]) -> np.ndarray:
    """phi(q) = base + sum_k K_k exp(-(q - mu_k)^T Sigma_k^-1 (q - mu_k) / 2), eq. (26).

    qx, qy: broadcastable arrays of ground coordinates [m]; gaussians: (K, mu (2,), Sigma (2, 2)).
    Returns phi with the broadcast shape [importance per m^2].
    """
    phi = np.full(np.broadcast(qx, qy).shape, float(base))
    for weight, mu, cov in gaussians:
        inv = np.linalg.inv(cov)
        dx, dy = qx - mu[0], qy - mu[1]
        phi += weight * np.exp(-0.5 * (inv[0, 0] * dx * dx + 2 * inv[0, 1] * dx * dy + inv[1, 1] * dy * dy))
    return phi


def inside_polygon(qx: np.ndarray, qy: np.ndarray, ccw: np.ndarray) -> np.ndarray:
    """Mask of points inside (or on) a convex counter-clockwise polygon ccw (V, 2) [m]."""
    inside = np.ones(np.broadcast(qx, qy).shape, dtype=bool)
    for a, b in zip(ccw, np.roll(ccw, -1, axis=0), strict=True):
        inside &= (b[0] - a[0]) * (qy - a[1]) - (b[1] - a[1]) * (qx - a[0]) >= 0
    return inside


@dataclass(frozen=True)
class Grid:
    """Cell centres over the bounding box of Q, with the density weight of each cell.

    x: (nx,) [m], y: (ny,) [m], res: cell side [m]; inside: (ny, nx) cell centre in Q;
    phi: (ny, nx) density; weight: (ny, nx) = phi * res^2 inside Q, 0 outside (so that sum(weight * g)
    is the integral of g phi over Q).
    """

    x: np.ndarray
    y: np.ndarray
    res: float
    inside: np.ndarray = field(repr=False)
    phi: np.ndarray = field(repr=False)
    weight: np.ndarray = field(repr=False)

    @property
    def shape(self) -> tuple[int, int]:
        return self.weight.shape

    def window(self, cx: float, cy: float, radius: float) -> tuple[slice, slice]:
        """Row and column slices of the cells whose centres can lie within `radius` of (cx, cy)."""
        x0, y0, res = self.x[0], self.y[0], self.res
        i0 = max(int(np.floor((cx - radius - x0) / res)), 0)
        i1 = min(int(np.ceil((cx + radius - x0) / res)) + 1, self.x.size)
        j0 = max(int(np.floor((cy - radius - y0) / res)), 0)
        j1 = min(int(np.ceil((cy + radius - y0) / res)) + 1, self.y.size)
        return slice(j0, max(j1, j0)), slice(i0, max(i1, i0))


def make_grid(polygon: np.ndarray, resolution: float, base: float,
              gaussians: list[tuple[float, np.ndarray, np.ndarray]]) -> Grid:
    """Grid of cell centres `resolution` apart covering the bounding box of `polygon` (V, 2) [m]."""
    lo, hi = polygon.min(axis=0), polygon.max(axis=0)
    nx = max(int(np.ceil((hi[0] - lo[0]) / resolution)), 1)
    ny = max(int(np.ceil((hi[1] - lo[1]) / resolution)), 1)
    x = lo[0] + (np.arange(nx) + 0.5) * resolution
    y = lo[1] + (np.arange(ny) + 0.5) * resolution
    inside = inside_polygon(x[None, :], y[:, None], polygon)
    phi = density(x[None, :], y[:, None], base, gaussians)
    weight = np.where(inside, phi * resolution**2, 0.0)
    return Grid(x=x, y=y, res=float(resolution), inside=inside, phi=phi, weight=weight)
