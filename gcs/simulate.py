"""The offline simulator: every agent runs its own controller on single-integrator motion, p += u dt.

Each agent hears the other active agents' states, computes its perception, publishes its edges, then
decides with its neighbours' edges: the same two calls a distributed team makes over zenoh. Runs are
deterministic: the same mission gives the same log.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gcs.controller import ControllerConfig, Decision, Perception, decide, perceive, reaching
from gcs.coverage import coverage_cost, team_local_coverage
from gcs.grid import Grid, mission_grid
from gcs.holes import count_holes
from gcs.log import MissionLogWriter
from gcs.mission import Mission
from gcs.qp import FilterQP


@dataclass
class TeamStep:
    """The outputs of one control step of the whole team, agents in mission order.

    grad, u_nom, u: (n, 4); h_min: least barrier over the team (None without triangles);
    fallbacks: (agent id, status) of every agent whose QP fell back; barriers: id -> ((j, k, h), ...).
    """

    grad: np.ndarray
    u_nom: np.ndarray
    u: np.ndarray
    h_min: float | None
    fallbacks: list[tuple[int, str]]
    barriers: dict[int, tuple[tuple[int, int, float], ...]]
    edges: dict[int, frozenset[int]]


class Team:
    """The controllers of a team, one filter QP per agent, stepped together from exact states."""

    def __init__(self, ids: np.ndarray, cfg: ControllerConfig, grid: Grid):
        self.ids = np.asarray(ids, dtype=int)
        self.cfg = cfg
        self.grid = grid
        self.qps: dict[int, FilterQP] = {int(i): cfg.make_qp() for i in self.ids}

    def step(self, states: np.ndarray, active: np.ndarray) -> TeamStep:
        """Every active agent's controller from the other active agents' states. states: (n, 4)."""
        n = len(self.ids)
        idx = np.flatnonzero(active)
        perceptions: dict[int, Perception] = {}
        # Each agent's coverage from the agents that reach it, for the whole team in one compiled pass.
        heard = {a: idx[idx != a] for a in idx}
        near = {a: heard[a][reaching(states[a], states[heard[a]], self.cfg.model.r)] for a in idx}
        local = team_local_coverage(states[idx], [np.searchsorted(idx, near[a]) for a in idx], self.grid,
                                    self.cfg.model)
        for a, lc in zip(idx, local, strict=True):
            perceptions[a] = perceive(int(self.ids[a]), states[a], self.ids[near[a]], states[near[a]],
                                      self.grid, self.cfg, coverage=lc)
        edges = {int(self.ids[a]): perceptions[a].edges for a in idx}
        grad, u_nom, u = np.zeros((n, 4)), np.zeros((n, 4)), np.zeros((n, 4))
        fallbacks: list[tuple[int, str]] = []
        barriers: dict[int, tuple[tuple[int, int, float], ...]] = {}
        h_all: list[float] = []
        for a in idx:
            others = idx[idx != a]
            d: Decision = decide(int(self.ids[a]), states[a], perceptions[a], self.ids[others], states[others],
                                 edges, self.cfg, self.qps[int(self.ids[a])])
            grad[a], u_nom[a], u[a] = perceptions[a].grad, d.u_nom, d.u
            barriers[int(self.ids[a])] = d.barriers
            if d.h_min is not None:
                h_all.append(d.h_min)
            if d.status != "solved":
                fallbacks.append((int(self.ids[a]), d.status))
        return TeamStep(grad, u_nom, u, min(h_all) if h_all else None, fallbacks, barriers, edges)


@dataclass
class SimResult:
    """Per-step arrays of an offline run (T steps, n agents); see `MissionLog` for the meaning."""

    mission: Mission
    cbf: bool
    t: np.ndarray
    ids: np.ndarray
    states: np.ndarray
    grad: np.ndarray
    u_nom: np.ndarray
    u: np.ndarray
    H: np.ndarray
    H_C: np.ndarray
    H_O: np.ndarray
    holes: np.ndarray
    h_min: np.ndarray
    fallbacks: int
    events: list[dict[str, Any]] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        """Initial and final H, steps with holes, least h, QP fallbacks."""
        h = self.h_min[np.isfinite(self.h_min)]
        return {"mission": self.mission.name, "cbf": self.cbf, "steps": int(self.t.size),
                "duration": float(self.t[-1]) if self.t.size else 0.0,
                "H_initial": float(self.H[0]), "H_final": float(self.H[-1]), "H_max": float(self.H.max()),
                "steps_with_holes": int(np.count_nonzero(self.holes)), "max_holes": int(self.holes.max()),
                "first_hole_t": float(self.t[np.argmax(self.holes > 0)]) if self.holes.any() else None,
                "h_min": float(h.min()) if h.size else None, "qp_fallbacks": self.fallbacks}


def simulate(mission: Mission, cbf: bool | None = None, duration: float | None = None,
             log_dir: str | Path | None = None,
             progress: Callable[[int, int], None] | None = None) -> SimResult:
    """Fly `mission` offline. cbf: override [cbf] enabled; duration: override [mission] duration [s];
    log_dir: write the mission log there; progress(k, total) is called after each step."""
    use_cbf = mission.cbf_enabled if cbf is None else cbf
    if duration is not None:
        if not duration > 0:
            raise ValueError(f"duration = {duration!r}: must be positive")
        mission = mission.with_section("mission", duration=float(duration))
    cfg = ControllerConfig.from_mission(mission, cbf=use_cbf)
    grid = mission_grid(mission)
    ids = mission.ids
    n = len(ids)
    steps = int(round(mission.duration / mission.dt)) + 1
    states = mission.initial_states()
    active = np.ones(n, dtype=bool)
    team = Team(ids, cfg, grid)
    out = {k: np.zeros((steps, n, 4)) for k in ("states", "grad", "u_nom", "u")}
    scal = {k: np.zeros(steps) for k in ("H", "H_C", "H_O", "h_min")}
    holes = np.zeros(steps, dtype=int)
    events: list[dict[str, Any]] = []
    fallbacks = 0
    writer = None
    if log_dir is not None:
        resolved = mission.to_dict()
        resolved["cbf"]["enabled"] = use_cbf
        writer = MissionLogWriter(log_dir, resolved, source="gcs simulate", cbf=use_cbf)
    try:
        for k in range(steps):
            t = k * mission.dt
            ts = team.step(states, active)
            cost = coverage_cost(states, grid, cfg.model)
            n_holes = count_holes(states, grid, cfg.model.r)
            out["states"][k], out["grad"][k], out["u_nom"][k], out["u"][k] = states, ts.grad, ts.u_nom, ts.u
            scal["H"][k], scal["H_C"][k], scal["H_O"][k] = cost
            scal["h_min"][k] = np.nan if ts.h_min is None else ts.h_min
            holes[k] = n_holes
            for agent, status in ts.fallbacks:
                fallbacks += 1
                ev = {"type": "event", "t": t, "kind": "qp_fallback", "agent": agent, "message": status}
                events.append(ev)
                if writer:
                    writer.event(t, "qp_fallback", status, agent=agent)
            if writer:
                writer.step(t, ids, states, active, ts.grad, ts.u_nom, ts.u, cost.H, cost.H_C, cost.H_O,
                            n_holes, ts.h_min)
            states = states + ts.u * mission.dt
            if progress:
                progress(k + 1, steps)
    finally:
        if writer:
            writer.close()
    return SimResult(mission, use_cbf, np.arange(steps) * mission.dt, ids, out["states"], out["grad"],
                     out["u_nom"], out["u"], scal["H"], scal["H_C"], scal["H_O"], holes, scal["h_min"],
                     fallbacks, events)


@dataclass
class Evaluation:
    """The core's view of one team configuration (n agents, mission order).

    cost: H, H_C, H_O; grad: (n, 4) dH/dp_i; holes: count; hole_area [m^2]; h_min: least h_ijk (None
    without triangles); barriers: agent id -> ((j, k, h_ijk), ...); edges: agent id -> its ids in G.
    """

    cost: Any
    grad: np.ndarray
    holes: int
    hole_area: float
    h_min: float | None
    barriers: dict[int, tuple[tuple[int, int, float], ...]]
    edges: dict[int, frozenset[int]]


def evaluate(mission: Mission, states: np.ndarray | None = None, resolution: float | None = None) -> Evaluation:
    """H, gradients, holes and barriers for any team states (n, 4) (default: the mission's start)."""
    from gcs.holes import find_holes

    states = mission.initial_states() if states is None else np.asarray(states, float).reshape(mission.n, 4)
    cfg = ControllerConfig.from_mission(mission)
    grid = mission_grid(mission, resolution)
    ts = Team(mission.ids, cfg, grid).step(states, np.ones(mission.n, dtype=bool))
    holes = find_holes(states[:, :2], cfg.model.r * states[:, 2] / states[:, 3], grid)
    return Evaluation(coverage_cost(states, grid, cfg.model), ts.grad, holes.count, holes.area, ts.h_min,
                      ts.barriers, ts.edges)
