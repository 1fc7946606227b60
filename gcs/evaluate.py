"""What the product reports about a team configuration, the same for `gcs simulate` and `gcs run`:
H, H_C, H_O and the holes at each step (`step_metrics`), and the full view of one configuration
(`evaluate`: gradients, barriers, G) for the API and the supervisor's preflight check.

Holes are counted by the exact detector (`exact_holes`: Definition 1 on the disks and Q's polygon, no
grid); the grid counter (`find_holes`) stays beside it in `evaluate` as a cross-check.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gcs.core.controller import ControllerConfig
from gcs.core.coverage import Cost, coverage_cost
from gcs.core.grid import Grid
from gcs.core.holes import exact_holes, find_holes
from gcs.core.sensing import fov_radius
from gcs.core.team import Team
from gcs.mission import Mission


def step_metrics(states: np.ndarray, grid: Grid, cfg: ControllerConfig, polygon: np.ndarray) -> tuple[Cost, int]:
    """H, H_C, H_O and the number of holes of the agents in `states` (n, 4) in Q = `polygon` (V, 2) [m]
    (the polygon `grid` was made from): one step's log figures. Holes by the exact detector."""
    s = np.asarray(states, float).reshape(-1, 4)
    holes = exact_holes(s[:, :2], fov_radius(s[:, 2], s[:, 3], cfg.model.r), polygon)
    return coverage_cost(states, grid, cfg.model), holes.count


@dataclass
class Evaluation:
    """The core's view of one team configuration (n agents, mission order).

    cost: H, H_C, H_O; grad: (n, 4) dH/dp_i; holes: count; hole_area [m^2] (both exact, `exact_holes`);
    h_min: least h_ijk (None without triangles); barriers: agent id -> ((j, k, h_ijk), ...); edges: agent
    id -> its ids in G; grid_holes: the grid counter's count (`find_holes`), a cross-check that may differ
    where a feature is narrower than the grid.
    """

    cost: Cost
    grad: np.ndarray
    holes: int
    hole_area: float
    h_min: float | None
    barriers: dict[int, tuple[tuple[int, int, float], ...]]
    edges: dict[int, frozenset[int]]
    grid_holes: int | None = None


def evaluate(mission: Mission, states: np.ndarray | None = None, resolution: float | None = None) -> Evaluation:
    """H, gradients, holes and barriers for any team states (n, 4) (default: the mission's start)."""
    states = mission.initial_states() if states is None else np.asarray(states, float).reshape(mission.n, 4)
    cfg = mission.controller_config()
    grid = mission.grid(resolution)
    ts = Team(mission.ids, cfg, grid).step(states, np.ones(mission.n, dtype=bool))
    radii = fov_radius(states[:, 2], states[:, 3], cfg.model.r)
    holes = exact_holes(states[:, :2], radii, mission.polygon)
    return Evaluation(coverage_cost(states, grid, cfg.model), ts.grad, holes.count, holes.area, ts.h_min,
                      ts.barriers, ts.edges, grid_holes=find_holes(states[:, :2], radii, grid).count)
