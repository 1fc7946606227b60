"""`gcs replay LOG --rerun`: open loop. The controllers of this build are fed every logged step's states,
in order, and what they command now is compared with the logged `u`.

The controllers are built as the log's producer built them, so an unchanged build reproduces every
logged command:
- `gcs simulate` logs: the offline team (`gcs.core.team.Team`), stepped with the logged states and active
  set, one filter QP and one memory per agent carried from step to step;
- `gcs run` logs (in-process controllers, or `gcs agent` processes): one `AgentController` per agent, the
  supervisor's own class, on an in-memory bus that carries the same payloads as zenoh (`protocol`'s
  encoders and decoders): each step, every active agent's logged state is published, each controller
  gathers its inputs, perceives and publishes its edges, then decides, exactly as in the flight.
A flight's controllers may have computed from inputs the log does not hold: a neighbour's state or
edges that came late (`stale_state` / `stale_edges` events), a step without a command (`no_command`,
`command_refused`). Those (step, agent) pairs are not compared; they are counted as such. A flight logs
the u it sent: where the supervisor's envelope clamped a command, the controller's own u is taken from
the `setpoint_clamped` event; below 1e-6 of a limit the envelope clamps silently, hence a flight's
default tolerance (`default_tolerance`).

With overrides (`--set cbf.M=0.3`, a changed gain) the same states give other commands: the result holds
the per-step, per-agent difference, each agent's least barrier value under the new settings, and the
steps where the new controller would have seen a hole (a barrier h_ijk < 0: the margin of a triangle of
fields of view lost; or a hole counted from the fields of view when the sensing model changed).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gcs.log import MissionLog, MissionLogWriter
from gcs.mission import Mission, MissionError, load_mission

from .controllers import FlightControllers, TeamControllers, producer_of

__all__ = ["RerunResult", "commanded", "default_tolerance", "first_step_heard", "not_in_log", "producer_of",
           "rerun"]


@dataclass
class RerunResult:
    """The rerun of a log: per step k and agent a (mission order).

    u_log: (T, n, 4) what the log says was commanded (`commanded`); u_new: the rerun's; du = u_new - u_log
    (NaN where not compared); compared: (T, n) the pairs whose inputs are all in the log; skipped: (k,
    agent id) -> why not compared; h_new: (T, n) each agent's least barrier under the rerun's settings
    (NaN without triangles); holes_new, H_new: (T,) holes and H of the logged states under the rerun's
    mission; fallbacks: (k, agent id, status) of the rerun's QP fallbacks; first_heard: flights only,
    agent -> the neighbours its controller had heard at its first step when not all (`FlightControllers`);
    tol: the tolerance the first step was matched with (`default_tolerance` unless given).
    """

    log: MissionLog
    mission: Mission
    producer: str
    u_log: np.ndarray
    u_new: np.ndarray
    grad_new: np.ndarray
    u_nom_new: np.ndarray
    du: np.ndarray
    compared: np.ndarray
    skipped: dict[tuple[int, int], str]
    h_new: np.ndarray
    holes_new: np.ndarray
    H_new: np.ndarray
    fallbacks: list[tuple[int, int, str]]
    first_heard: dict[int, list[int]] = field(default_factory=dict)
    tol: float = 0.0

    @property
    def t(self) -> np.ndarray:
        return self.log.t

    @property
    def ids(self) -> np.ndarray:
        return self.log.ids

    @property
    def max_abs(self) -> float:
        """The largest |u_new - u_log| over every compared step, agent and component (0 if none)."""
        d = np.abs(self.du[self.compared])
        return float(d.max()) if d.size else 0.0

    def argmax(self) -> tuple[int, int] | None:
        """(step, agent index) of the largest difference."""
        if not self.compared.any():
            return None
        d = np.where(self.compared, np.nan_to_num(np.abs(self.du), nan=0.0).max(axis=2), -1.0)
        k, a = np.unravel_index(int(np.argmax(d)), d.shape)
        return int(k), int(a)

    def differing(self, tol: float) -> np.ndarray:
        """(T, n) the compared pairs whose command differs by more than tol in some component."""
        return self.compared & (np.nan_to_num(np.abs(self.du), nan=0.0).max(axis=2) > tol)

    @property
    def margin_lost(self) -> np.ndarray:
        """(T, n) the new controller's least barrier is negative (the margin of a triangle is gone)."""
        return np.nan_to_num(self.h_new, nan=math.inf) < 0

    @property
    def hole_steps(self) -> np.ndarray:
        """(T,) the steps where the new controller would have seen a hole: a barrier below zero, or a hole
        counted from the fields of view under its sensing model."""
        return self.margin_lost.any(axis=1) | (self.holes_new > 0)


def _step_of(ev: dict[str, Any], dt: float) -> int | None:
    """The step an event belongs to: its `step_t`, else the `t = X s` of its message (2 decimals), else
    the step its mission time falls in."""
    if ev.get("step_t") is not None:
        return int(round(float(ev["step_t"]) / dt))
    mt = re.search(r"for t = ([0-9]{1,9}(?:\.[0-9]{1,9})?) s", str(ev.get("message", "")))
    if mt and dt >= 0.02:
        return int(round(float(mt.group(1)) / dt))
    if ev.get("t") is None:
        return None
    return int(math.floor(float(ev["t"]) / dt + 1e-6))


NOT_IN_LOG = ("stale_state", "stale_edges", "no_command", "command_refused")


def not_in_log(log: MissionLog, dt: float) -> dict[tuple[int, int], str]:
    """(step, agent id) -> why the flight's controller computed from inputs the log does not hold, or
    gave a command the log does not hold (none, or one refused as not finite)."""
    out: dict[tuple[int, int], str] = {}
    for ev in log.events:
        kind = ev.get("kind")
        if kind not in NOT_IN_LOG or ev.get("agent") is None:
            continue
        k = _step_of(ev, dt)
        if k is not None and 0 <= k < log.t.size:
            out.setdefault((k, int(ev["agent"])), str(kind))
    return out


def commanded(log: MissionLog, dt: float) -> np.ndarray:
    """(T, n, 4) what the controllers commanded: the logged u, except where the supervisor's envelope
    clamped a command before sending it (a `setpoint_clamped` event holds the controller's own u)."""
    u = log.u.copy()
    where = {int(i): a for a, i in enumerate(log.ids.tolist())}
    for ev in log.events:
        if ev.get("kind") != "setpoint_clamped" or ev.get("agent") not in where or ev.get("u") is None:
            continue
        k = _step_of(ev, dt)
        if k is not None and 0 <= k < log.t.size and len(ev["u"]) == 4:
            u[k, where[int(ev["agent"])]] = [math.nan if x is None else float(x) for x in ev["u"]]
    return u


def default_tolerance(log: MissionLog, mission: Mission) -> float:
    """The difference below which a command counts as reproduced: 1e-12 for offline logs (the same
    arithmetic, in practice bit for bit); for flights, the supervisor's envelope, which scales a command
    that exceeds a limit by less than 1e-6 of it without an event (the logged u is the u sent), so
    1e-6 times the largest of speed, climb and zoom_rate."""
    if producer_of(log.header) == "team":
        return 1e-12
    lim = mission.limits
    return 1e-6 * max(lim.speed, lim.climb, lim.zoom_rate)


def first_step_heard(log: MissionLog, tol: float | None = None) -> dict[int, list[int]]:
    """For a flight log: agent -> the neighbours its controller had heard at its first step, where that
    was not every agent active then (found with the log's own mission, `FlightControllers`)."""
    own = load_mission(log.mission)
    tol = default_tolerance(log, own) if tol is None else tol
    ctl = FlightControllers(own, own.controller_config(), own.grid(), lambda *a, **k: None,
                            in_process=producer_of(log.header) == "inprocess")
    u_ref = commanded(log, own.dt)
    heard: dict[int, list[int]] = {}
    try:
        prev = np.ones(log.ids.size, dtype=bool)
        for k in range(log.t.size):
            act = log.active[k].astype(bool)
            out = ctl.step(float(log.t[k]), log.states[k], act, prev & ~act, u_ref[k], tol)
            prev = act
            heard.update(out.heard)
            if ctl.started >= {int(i) for i in log.ids}:
                break
    finally:
        ctl.close()
    return heard


def rerun(log: MissionLog, mission: Mission, *, log_dir: str | Path | None = None, tol: float | None = None,
          header_extra: dict[str, Any] | None = None, progress: Any = None) -> RerunResult:
    """Feed every step of `log` to controllers built from `mission` (the log's own, or with overrides)
    as the log's producer built them; compare with the logged u. log_dir: write the rerun as a mission
    log (the logged states, the new grad / u_nom / u, H and holes under `mission`, and the logged u as
    `u_logged` per step)."""
    from gcs.evaluate import step_metrics

    producer = producer_of(log.header)
    cfg = mission.controller_config()
    grid = mission.grid()
    T, n = log.t.size, log.ids.size
    if [int(i) for i in log.ids] != [int(i) for i in mission.ids]:
        raise MissionError(f"{log.path}: the log's agents {log.ids.tolist()} are not its mission's "
                           f"{mission.ids.tolist()}")
    events: list[dict[str, Any]] = []

    def sink(kind: str, message: str, agent: int | None = None, **extra: Any) -> None:
        events.append({"kind": kind, "agent": agent, "message": message, **extra})

    u_ref = commanded(log, mission.dt) if producer != "team" else log.u
    tol = default_tolerance(log, mission) if tol is None else tol
    unchanged = mission.to_dict() == load_mission(log.mission).to_dict()
    ctl: TeamControllers | FlightControllers
    if producer == "team":
        ctl = TeamControllers(mission, cfg, grid)
    else:  # a flight's first step: what each controller had heard (see FlightControllers)
        known = None if unchanged else first_step_heard(log)
        ctl = FlightControllers(mission, cfg, grid, sink, in_process=producer == "inprocess", first_heard=known)
    first_heard: dict[int, list[int]] = {}
    u_new, grad_new, u_nom_new = np.zeros((T, n, 4)), np.zeros((T, n, 4)), np.zeros((T, n, 4))
    h_new = np.full((T, n), np.nan)
    holes_new, H_new = np.zeros(T, dtype=int), np.zeros(T)
    skipped = not_in_log(log, mission.dt) if producer != "team" else {}
    fallbacks: list[tuple[int, int, str]] = []
    writer = None
    if log_dir is not None:
        resolved = mission.to_dict()
        writer = MissionLogWriter(log_dir, resolved, source="gcs replay --rerun", cbf=cfg.cbf.enabled,
                                  producer=producer, **(header_extra or {}))
    try:
        prev_active = np.ones(n, dtype=bool)
        for k in range(T):
            t = float(log.t[k])
            states, active = log.states[k], log.active[k].astype(bool)
            out = ctl.step(t, states, active, prev_active & ~active, u_ref[k] if unchanged else None, tol)
            prev_active = active
            first_heard.update(out.heard)
            u_new[k], grad_new[k], u_nom_new[k], h_new[k] = out.u, out.grad, out.u_nom, out.h_agent
            for i in out.missing:
                skipped.setdefault((k, i), "no command from the rerun's controller")
            for i, status in out.fallbacks:
                fallbacks.append((k, i, status))
                if writer:
                    writer.event(t, "qp_fallback", status, agent=i)
            act = states[active]
            cost, holes = step_metrics(act, grid, cfg, mission.polygon)
            holes_new[k], H_new[k] = holes, cost.H
            if writer:
                h_step = h_new[k][np.isfinite(h_new[k])]
                writer.step(t, log.ids, states, active, out.grad, out.u_nom, out.u, cost.H, cost.H_C, cost.H_O,
                            holes, float(h_step.min()) if h_step.size else None, u_logged=log.u[k])
            if progress:
                progress(k + 1, T)
    finally:
        ctl.close()
        if writer:
            writer.close()
    compared = log.active.astype(bool) & np.isfinite(u_ref).all(axis=2)
    where = {int(i): a for a, i in enumerate(log.ids.tolist())}
    for k, i in skipped:
        if i in where:
            compared[k, where[i]] = False
    du = np.where(compared[..., None], u_new - u_ref, np.nan)
    return RerunResult(log, mission, producer, u_ref, u_new, grad_new, u_nom_new, du, compared, skipped, h_new,
                       holes_new, H_new, fallbacks, first_heard, tol)
