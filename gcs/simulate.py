"""The offline simulator: every agent runs its own controller on single-integrator motion, p += u dt.

Each agent hears the other active agents' states, computes its perception, publishes its edges, then
decides with its neighbours' edges: the same two calls a distributed team makes over zenoh. Runs are
deterministic: the same mission gives the same log.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from gcs.core.team import Team
from gcs.evaluate import step_metrics
from gcs.log import LOG_SCHEMA, MissionLog, MissionLogWriter
from gcs.mission import Mission


def simulate(mission: Mission, cbf: bool | None = None, duration: float | None = None,
             log_dir: str | Path | None = None,
             progress: Callable[[int, int], None] | None = None) -> MissionLog:
    """Fly `mission` offline and return its log (the same record `read_log` gives back). cbf: override
    [cbf] enabled; duration: override [mission] duration [s]; log_dir: also write the mission log there;
    progress(k, total) is called after each step."""
    use_cbf = mission.cbf.enabled if cbf is None else cbf
    if duration is not None:
        if not duration > 0:
            raise ValueError(f"duration = {duration!r}: must be positive")
        mission = mission.with_section("mission", duration=float(duration))
    cfg = mission.controller_config(cbf=use_cbf)
    grid = mission.grid()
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
    resolved = mission.to_dict()
    resolved["cbf"]["enabled"] = use_cbf
    header: dict[str, Any] = {"type": "header", "schema": LOG_SCHEMA, "mission": resolved,
                              "source": "gcs simulate", "cbf": use_cbf}
    writer = MissionLogWriter(log_dir, resolved, source="gcs simulate", cbf=use_cbf) if log_dir else None
    try:
        for k in range(steps):
            t = k * mission.dt
            ts = team.step(states, active)
            cost, n_holes = step_metrics(states, grid, cfg, mission.polygon)
            out["states"][k], out["grad"][k], out["u_nom"][k], out["u"][k] = states, ts.grad, ts.u_nom, ts.u
            scal["H"][k], scal["H_C"][k], scal["H_O"][k] = cost
            scal["h_min"][k] = np.nan if ts.h_min is None else ts.h_min
            holes[k] = n_holes
            for agent, status in ts.fallbacks:
                events.append({"type": "event", "t": t, "kind": "qp_fallback", "agent": agent, "message": status})
                if writer:
                    writer.event(t, "qp_fallback", status, agent=agent)
            if writer:
                writer.step(t, ids, states, active, ts.grad, ts.u_nom, ts.u, cost.H, cost.H_C, cost.H_O,
                            n_holes, ts.h_min, slack=ts.slack)
            states = states + ts.u * mission.dt
            if progress:
                progress(k + 1, steps)
    finally:
        if writer:
            writer.close()
    return MissionLog(header=header, t=np.arange(steps) * mission.dt, ids=ids, states=out["states"],
                      active=np.ones((steps, n), dtype=bool), grad=out["grad"], u_nom=out["u_nom"], u=out["u"],
                      H=scal["H"], H_C=scal["H_C"], H_O=scal["H_O"], holes=holes, h_min=scal["h_min"],
                      events=events, path=writer.path if writer else None)
