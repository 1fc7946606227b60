"""One control step of the mission for the whole team, and the controllers' commands it waits for.

Step k at mission time t = k dt: drop the vehicles whose link or OFFBOARD is gone -> publish every active
agent's newest telemetry on zenoh (its controller's only input) -> the in-process controllers perceive
and decide -> wait for every active agent's command of step t -> one velocity setpoint and one zoom
command per vehicle -> the team's coverage cost and holes on the newest states, one log line.
"""

from __future__ import annotations

import math
import threading
import time

import numpy as np

from gcs.core.controller import ControllerConfig, reaching
from gcs.core.coverage import FieldCache, coverage_cost, team_local_coverage
from gcs.core.holes import count_holes
from gcs.log import MissionLogWriter
from gcs.mission import Mission
from protocol.camera import LensRange
from protocol.exchange import AgentCommand, decode_agent_command
from protocol.payloads import AgentState, ZoomState, encode
from protocol.px4 import Px4Mode
from protocol.zenoh_keys import agent_command_key, agent_state_key, alive_key, camera_zoom_key, id_from_key

from .agent import AgentController
from .bus import Bus, keep_newest
from .events import RunEvents, RunSummary, StopRequest
from .link import Vehicle
from .settings import RunSettings

LINK_BACK_AGE = 1.5  # [s] a lost vehicle whose HEARTBEAT is younger than this has its link back


class CommandInbox:
    """The controllers' newest commands and their liveliness tokens, as heard on the bus (zenoh's threads
    write, the supervisor's loop waits on `cond`)."""

    def __init__(self, bus: Bus, mission_name: str, events: RunEvents):
        self.events = events
        self.commands: dict[int, AgentCommand] = {}
        self.alive: set[int] = set()
        self.cond = threading.Condition()
        bus.subscribe(agent_command_key(mission_name), decode_agent_command, self._on_command)
        bus.liveliness(alive_key(mission_name), self._on_alive)

    def _on_command(self, c: AgentCommand) -> None:
        keep_newest(self.commands, self.cond, c)

    def _on_alive(self, key: str, alive: bool) -> None:
        try:
            j = int(id_from_key(key))
        except ValueError:  # the supervisor's own token, or a stranger's
            return
        with self.cond:
            (self.alive.add if alive else self.alive.discard)(j)
            self.cond.notify_all()
        if not alive and self.events.phase == "mission":
            self.events("controller_lost", f"agent {j}'s controller token went away", agent=j)

    def wait_alive(self, want: set[int], timeout: float, stop: StopRequest) -> list[int]:
        """Wait [wall s] until every controller in `want` holds its token; returns the missing ones, sorted."""
        end = time.monotonic() + timeout
        with self.cond:
            while not want <= self.alive:
                left = end - time.monotonic()
                if left <= 0 or stop.reason:
                    break
                self.cond.wait(min(left, 0.2))
            return sorted(want - self.alive)

    def collect(self, want: set[int], t: float, timeout: float) -> dict[int, AgentCommand]:
        """The commands of step t of the agents in `want`, waiting at most `timeout` wall seconds for all."""
        deadline = time.monotonic() + timeout
        with self.cond:
            while True:
                got = {j for j in want if j in self.commands and abs(self.commands[j].t - t) < 1e-9}
                left = deadline - time.monotonic()
                if got == want or left <= 0:
                    break
                self.cond.wait(left)
            return {j: self.commands[j] for j in got}


class ControlStep:
    """`step(k, t, now)` flies step k of the mission; it keeps what lasts from step to step (the newest
    states, the focal lengths commanded, the initial cost) and adds each step's numbers to `summary`."""

    def __init__(self, m: Mission, *, cfg: ControllerConfig, settings: RunSettings, vehicles: list[Vehicle], bus: Bus,
                 controllers: list[AgentController], inbox: CommandInbox, focal: dict[int, float],
                 events: RunEvents, writer: MissionLogWriter, summary: RunSummary, wait: float):
        """focal: agent id -> the focal length last commanded; wait: wall seconds for a step's commands."""
        self.m, self.cfg, self.settings, self.vehicles = m, cfg, settings, vehicles
        self.bus, self.controllers, self.inbox = bus, controllers, inbox
        self.events, self.writer, self.summary, self.wait = events, writer, summary, wait
        self.focal = focal
        self.lens = LensRange(m.limits.focal_min, m.limits.focal_max)
        self.grid = m.grid()
        self.ids = m.ids
        # An agent's row keeps its last state once it is lost: the log still places it.
        self.states = np.array([[*v.world()[0], focal[v.agent_id]] for v in vehicles])
        self.came_back: set[int] = set()
        self.H0: float | None = None

    def __call__(self, k: int, t: float, now: float) -> bool:
        """Step k at mission time t; `now` is the run's clock after this step's poll. False when no
        vehicle is active any more (nothing was sent)."""
        vs = self.vehicles
        self._check_links(now)
        active = np.array([v.active for v in vs])
        if not active.any():
            self.events("no_vehicle", "no active vehicle left; ending the mission")
            return False
        self._publish(t)
        self._perceive_all(t, [c for c in self.controllers if vs[int(np.flatnonzero(self.ids == c.id)[0])].active])
        for c in self.controllers:
            c.decide_step(t)
        cmds = self.inbox.collect({v.agent_id for v in vs if v.active}, t, self.wait)
        grad, u_nom, u, h_all = self._send(t, now, cmds)
        self._evaluate(k, t, active, grad, u_nom, u, h_all)
        return True

    # --- the team's links --------------------------------------------------------------------------------
    def _check_links(self, now: float) -> None:
        s = self.settings
        for v in self.vehicles:
            if v.active and v.heartbeat_age(now) > s.link_timeout:
                self.lose(v, f"no HEARTBEAT for {v.heartbeat_age(now):.1f} s (link_timeout {s.link_timeout} s)")
            elif v.active and v.tel.mode is not Px4Mode.OFFBOARD:
                mode = v.tel.mode.label if v.tel.mode else str(v.tel.custom_mode)
                self.lose(v, f"left OFFBOARD (now {mode})")
            elif not v.active and v.agent_id not in self.came_back and v.heartbeat_age(now) < LINK_BACK_AGE:
                self.came_back.add(v.agent_id)
                self.events("link_back", f"agent {v.agent_id}: link back, not re-admitted (held until the "
                            "operator's next run; landed at the end)", agent=v.agent_id)

    def lose(self, v: Vehicle, why: str) -> None:
        """Vehicle v is out of the formation for the rest of the run; its neighbours hear it inactive."""
        v.active = False
        self.summary.lost.append(v.agent_id)
        self.events("vehicle_lost", f"agent {v.agent_id} (system {v.sysid}) inactive: {why}", agent=v.agent_id)
        pos = v.world()
        if pos is not None:
            self.bus.put(agent_state_key(self.m.name, v.agent_id), encode(AgentState(
                v.agent_id, self.events.mission_t(), tuple(pos[0]), tuple(pos[1]), self.focal[v.agent_id],
                active=False)))

    # --- the controllers ---------------------------------------------------------------------------------
    def _publish(self, t: float) -> None:
        """Every active agent's newest telemetry on zenoh, stamped with the step's time t: its controller's
        only input."""
        m, t0 = self.m, self.events.t0
        for a, v in enumerate(self.vehicles):
            if not v.active:
                continue
            pos, vel = v.world()
            self.states[a] = [*pos, self.focal[v.agent_id]]
            self.bus.put(agent_state_key(m.name, v.agent_id), encode(AgentState(
                v.agent_id, t, tuple(map(float, pos)), tuple(map(float, vel)), self.focal[v.agent_id])))
            if v.tel.camera_t is not None:
                self.bus.put(camera_zoom_key(m.name, v.agent_id), encode(ZoomState(
                    v.agent_id, v.tel.camera_t - t0, v.tel.camera_focal, self.focal[v.agent_id],
                    m.limits.focal_min, m.limits.focal_max, m.limits.zoom_rate,
                    math.degrees(2 * math.atan(v.tel.sensor_size[0] / (2 * v.tel.camera_focal))))))

    def _perceive_all(self, t: float, controllers: list[AgentController]) -> None:
        """Phase 1 of step t for the in-process controllers: each gathers what it received, then the
        coverage of all of them is computed in one compiled pass (the same numbers each would compute
        alone, see `team_local_coverage`), then each perceives and publishes its edges."""
        grid, model = self.grid, self.cfg.model
        gathered = [(c, g) for c in controllers if (g := c.gather(t)) is not None]
        if not gathered:
            return
        rows: dict[int, np.ndarray] = {c.id: g[0] for c, g in gathered}
        for _, (_, nbr_ids, nbr_states) in gathered:
            for j, row in zip(nbr_ids.tolist(), nbr_states, strict=True):
                rows.setdefault(j, row)
        same = all(np.array_equal(rows[j], row) for _, (_, nbr_ids, nbr_states) in gathered
                   for j, row in zip(nbr_ids.tolist(), nbr_states, strict=True))
        if not same:  # the controllers heard different states: each computes its own
            cache = FieldCache(grid, model)
            for c, g in gathered:
                c.perceive_step(t, cache, gathered=g)
            return
        order = {j: k for k, j in enumerate(rows)}
        lists = [np.zeros(0, dtype=np.int64) for _ in rows]
        for c, (p, nbr_ids, nbr_states) in gathered:
            near = reaching(p, nbr_states, model.r)
            lists[order[c.id]] = np.array([order[j] for j in nbr_ids[near].tolist()], dtype=np.int64)
        local = team_local_coverage(np.array(list(rows.values())), lists, grid, model)
        for c, g in gathered:
            c.perceive_step(t, gathered=g, coverage=local[order[c.id]])

    # --- the vehicles ------------------------------------------------------------------------------------
    def _send(self, t: float, now: float, cmds: dict[int, AgentCommand]):
        """Each active vehicle's command as a velocity setpoint and a zoom command. Returns grad, u_nom, u
        (n, 4), zeros for agents without a command, and the least barrier value of each command."""
        n, sm = len(self.vehicles), self.summary
        grad, u_nom, u = np.zeros((n, 4)), np.zeros((n, 4)), np.zeros((n, 4))
        h_all = []
        for a, v in enumerate(self.vehicles):
            if not v.active:
                continue
            c = cmds.get(v.agent_id)
            if c is None:
                sm.missing_commands += 1
                self.events("no_command", f"agent {v.agent_id}: no command for t = {t:.2f} s; no setpoint sent",
                            agent=v.agent_id)
                continue
            uu = np.array(c.u)
            v.send_velocity(uu[:3], int(now * 1000))
            target = self.lens.clamp(self.focal[v.agent_id] + uu[3] * self.m.dt)
            v.send_zoom(target)
            sm.latency_ms.append((time.monotonic() - v.tel.local_wall) * 1e3)
            self.focal[v.agent_id] = target
            grad[a], u_nom[a], u[a] = c.grad, c.u_nom, uu
            if c.h_min is not None:
                h_all.append(c.h_min)
            if c.status != "solved":
                sm.qp_fallbacks += 1
        return grad, u_nom, u, h_all

    def _evaluate(self, k: int, t: float, active: np.ndarray, grad: np.ndarray, u_nom: np.ndarray, u: np.ndarray,
                  h_all: list[float]) -> None:
        """The team's coverage cost and holes on the active agents' newest states: the log line, the summary."""
        act = self.states[active]
        cost = coverage_cost(act, self.grid, self.cfg.model)
        holes = count_holes(act, self.grid, self.cfg.model.r)
        h_min = min(h_all) if h_all else None
        self.writer.step(t, self.ids, self.states, active, grad, u_nom, u, cost.H, cost.H_C, cost.H_O, holes, h_min)
        self.H0 = cost.H if self.H0 is None else self.H0
        sm = self.summary
        sm.steps, sm.duration, sm.H_initial, sm.H_final = k + 1, t, self.H0, cost.H
        sm.steps_with_holes += int(holes > 0)
        if h_min is not None:
            sm.h_min = h_min if sm.h_min is None else min(sm.h_min, h_min)
