"""A whole team's controllers stepped together in one process, from exact states: the offline simulator's
and the in-process evaluation's fast path (every agent's coverage in one compiled pass).

Each agent still uses only what it would hear of its neighbours: perceive from the agents it hears of,
publish its edges, decide from its own perception and memory, exactly the calls a distributed team
makes. The team holds each agent's own guard memory (`GuardMemory`) from one step to the next.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from gcs.core.controller import ControllerConfig, Decision, GuardMemory, Perception, decide, perceive
from gcs.core.coverage import team_local_coverage
from gcs.core.grid import Grid
from gcs.core.qp import FilterQP


@dataclass
class TeamStep:
    """The outputs of one control step of the whole team, agents in mission order.

    grad, u_nom, u: (n, 4); h_min: least barrier over the team (None without triangles);
    fallbacks: (agent id, status) of every agent whose QP fell back; barriers: id -> ((j, k, h), ...);
    edges: id -> its G-edges; slack: the largest relaxation of a hole guard over the team (0 when every
    guard holds); slacks: (n,) per agent; pockets: id -> ((k, gap), ...) guarded pockets.
    """

    grad: np.ndarray
    u_nom: np.ndarray
    u: np.ndarray
    h_min: float | None
    fallbacks: list[tuple[int, str]]
    barriers: dict[int, tuple[tuple[int, int, float], ...]]
    edges: dict[int, frozenset[int]]
    slack: float = 0.0
    slacks: np.ndarray = field(default_factory=lambda: np.zeros(0))
    pockets: dict[int, tuple[tuple[int, float], ...]] = field(default_factory=dict)


class Team:
    """The controllers of a team, one filter QP and one guard memory per agent, stepped together from
    exact states."""

    def __init__(self, ids: np.ndarray, cfg: ControllerConfig, grid: Grid):
        self.ids = np.asarray(ids, dtype=int)
        self.cfg = cfg
        self.grid = grid
        self.qps: dict[int, FilterQP] = {int(i): cfg.make_qp() for i in self.ids}
        self.memory: dict[int, GuardMemory] = {int(i): GuardMemory() for i in self.ids}

    def step(self, states: np.ndarray, active: np.ndarray) -> TeamStep:
        """Every active agent's controller from the other active agents' states. states: (n, 4)."""
        n = len(self.ids)
        idx = np.flatnonzero(active)
        perceptions: dict[int, Perception] = {}
        # Each agent's coverage from the agents that reach it, for the whole team in one compiled pass.
        heard: dict[int, np.ndarray] = {a: idx[idx != a] for a in idx.tolist()}
        # `reaching` for every pair at once (the same arithmetic): j's field of view overlaps a's.
        s = states[idx]
        fov = self.cfg.model.r * s[:, 2] / s[:, 3]
        dx = s[None, :, 0] - s[:, None, 0]
        dy = s[None, :, 1] - s[:, None, 1]
        reach = np.sqrt(dx * dx + dy * dy) < fov[None, :] + fov[:, None]
        np.fill_diagonal(reach, False)
        local = team_local_coverage(s, [np.flatnonzero(row) for row in reach], self.grid, self.cfg.model)
        nbr_ids = {a: self.ids[h] for a, h in heard.items()}
        nbr_states = {a: np.ascontiguousarray(states[h], dtype=float) for a, h in heard.items()}
        for a, lc in zip(idx.tolist(), local, strict=True):
            perceptions[a] = perceive(int(self.ids[a]), states[a], nbr_ids[a], nbr_states[a], self.grid, self.cfg,
                                      coverage=lc)
        edges = {int(self.ids[a]): perceptions[a].edges for a in idx.tolist()}
        grad, u_nom, u = np.zeros((n, 4)), np.zeros((n, 4)), np.zeros((n, 4))
        slacks = np.zeros(n)
        fallbacks: list[tuple[int, str]] = []
        barriers: dict[int, tuple[tuple[int, int, float], ...]] = {}
        pockets: dict[int, tuple[tuple[int, float], ...]] = {}
        h_all: list[float] = []
        grads = {int(self.ids[a]): perceptions[a].grad for a in idx.tolist()}
        for a in idx.tolist():
            i = int(self.ids[a])
            d: Decision = decide(i, states[a], perceptions[a], nbr_ids[a], nbr_states[a], edges, self.cfg,
                                 self.qps[i], self.memory[i], grads)
            if d.memory is not None:
                self.memory[i] = d.memory
            grad[a], u_nom[a], u[a] = perceptions[a].grad, d.u_nom, d.u
            barriers[i] = d.barriers
            pockets[i] = d.pockets
            slacks[a] = d.slack
            if d.h_min is not None:
                h_all.append(d.h_min)
            if d.status != "solved":
                fallbacks.append((i, d.status))
        return TeamStep(grad, u_nom, u, min(h_all) if h_all else None, fallbacks, barriers, edges,
                        float(slacks.max(initial=0.0)), slacks, pockets)
