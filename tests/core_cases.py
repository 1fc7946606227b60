"""Shared helpers for the core unit tests: independent formulas typed from the paper, small grids (built by
tests/reference.py's `grid_reference` from the polygon, not by the product's `make_grid`)."""

from __future__ import annotations

import numpy as np

from gcs.core.sensing import SensingModel
from tests.reference import grid_reference

# The paper's sensing constants (kappa = 4, R = 3, sigma = 0.3) with r = 4 mm (missions/paper.toml).
PAPER_MODEL = SensingModel(r=4.0, kappa=4.0, R=3.0, sigma=0.3)


def f_paper(p: np.ndarray, X: np.ndarray, Y: np.ndarray, model: SensingModel) -> np.ndarray:
    """Eq. (2) typed directly from the paper, pointwise on arrays X, Y (any equal shapes).

    f = (z/d - cos(theta)) / (1 - cos(theta)) * cos(theta)^kappa * exp(-(d - R)^2 / (2 sigma^2)) inside the FOV
    (|q - c| <= r z / lambda), 0 outside; cos(theta) = lambda / sqrt(lambda^2 + r^2), d = |q - p| (3-D).
    """
    x, y, z, lam = (float(v) for v in p)
    cos_t = lam / np.sqrt(lam**2 + model.r**2)
    rho = np.sqrt((X - x) ** 2 + (Y - y) ** 2)
    d = np.sqrt(rho**2 + z**2)
    val = (z / d - cos_t) / (1 - cos_t) * cos_t**model.kappa * np.exp(-((d - model.R) ** 2) / (2 * model.sigma**2))
    return np.where(rho <= model.r * z / lam, val, 0.0)


def square_grid(half: float, res: float, base: float = 1.0, gaussians=None, centre=(0.0, 0.0)):
    """A square Q of side 2*half centred at `centre`, cell `res`, density base (+ gaussians)."""
    cx, cy = centre
    poly = np.array([[cx - half, cy - half], [cx + half, cy - half], [cx + half, cy + half], [cx - half, cy + half]])
    return grid_reference(poly, res, base, gaussians or [])
