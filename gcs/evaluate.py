"""What the product reports about a team configuration, the same for `gcs simulate` and `gcs run`:
H, H_C, H_O and the holes at each step (`step_metrics`), and the full view of one configuration
(`evaluate`: gradients, barriers, G) for the API and the supervisor's preflight check.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from gcs.core.controller import ControllerConfig
from gcs.core.coverage import Cost, coverage_cost
from gcs.core.grid import Grid
from gcs.core.holes import count_holes, find_holes
from gcs.core.sensing import fov_radius
from gcs.core.team import Team
from gcs.mission import Mission


def step_metrics(states: np.ndarray, grid: Grid, cfg: ControllerConfig) -> tuple[Cost, int]:
    """H, H_C, H_O and the number of holes of the agents in `states` (n, 4): one step's log figures."""
    return coverage_cost(states, grid, cfg.model), count_holes(states, grid, cfg.model.r)


@dataclass
class Evaluation:
    """The core's view of one team configuration (n agents, mission order).

    cost: H, H_C, H_O; grad: (n, 4) dH/dp_i; holes: count; hole_area [m^2]; h_min: least h_ijk (None
    without triangles); barriers: agent id -> ((j, k, h_ijk), ...); edges: agent id -> its ids in G.
    """

    cost: Cost
    grad: np.ndarray
    holes: int
    hole_area: float
    h_min: float | None
    barriers: dict[int, tuple[tuple[int, int, float], ...]]
    edges: dict[int, frozenset[int]]


def evaluate(mission: Mission, states: np.ndarray | None = None, resolution: float | None = None) -> Evaluation:
    """H, gradients, holes and barriers for any team states (n, 4) (default: the mission's start)."""
    states = mission.initial_states() if states is None else np.asarray(states, float).reshape(mission.n, 4)
    cfg = mission.controller_config()
    grid = mission.grid(resolution)
    ts = Team(mission.ids, cfg, grid).step(states, np.ones(mission.n, dtype=bool))
    holes = find_holes(states[:, :2], fov_radius(states[:, 2], states[:, 3], cfg.model.r), grid)
    return Evaluation(coverage_cost(states, grid, cfg.model), ts.grad, holes.count, holes.area, ts.h_min,
                      ts.barriers, ts.edges)
