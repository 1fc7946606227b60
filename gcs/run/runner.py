"""`gcs run`: fly a coverage mission over MAVLink, with the per-agent controllers on zenoh.

Phases: preflight checks of the mission (start inside the domain and the limits, hole-free, every
field-of-view triangle's barrier positive) -> connect (HEARTBEAT, health, position, camera) -> arm ->
take off to the start altitude -> OFFBOARD (setpoints streamed first) and fly to the start position
and focal length -> the mission: every control period each active agent's newest telemetry goes out
on zenoh, its controller's command comes back, and one velocity setpoint and one zoom command go to
the vehicle -> hold, land, wait until landed. Ctrl-C, SIGTERM and errors jump to hold-and-land.

A vehicle whose HEARTBEAT stops for `network.link_timeout`, or that leaves OFFBOARD by itself (its
offboard-loss failsafe), becomes inactive: logged, published as inactive (its neighbours drop it), no
setpoints any more. It is never re-admitted during the run; if its link comes back that is logged and
it is landed with the others at the end.
"""

from __future__ import annotations

import math
import signal
import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gcs.controller import ControllerConfig, reaching
from gcs.coverage import FieldCache, coverage_cost, team_local_coverage
from gcs.grid import mission_grid
from gcs.holes import count_holes
from gcs.log import MissionLogWriter
from gcs.mission import Mission, MissionError
from protocol.camera import LensRange
from protocol.exchange import AgentCommand, decode_agent_command
from protocol.mavlink import MavCmd, MavResult, client_port, interval_us
from protocol.payloads import AgentState, ZoomState, encode
from protocol.ports import free_port
from protocol.px4 import Px4Mode
from protocol.zenoh_keys import agent_command_key, agent_state_key, alive_key, camera_zoom_key, id_from_key

from .agent import SUPERVISOR_TOKEN, AgentController
from .bus import Bus, keep_newest, open_config
from .clock import LockstepClock, RealClock
from .link import LANDED_ON_GROUND, LinkError, Links, Vehicle, command_all
from .settings import RunSettings, run_settings
from .simchild import SimChild
from .tlog import TlogWriter

EXIT_OK, EXIT_FAILED, EXIT_INTERRUPTED = 0, 1, 130
TLOG_FILE = "mission.tlog"


class PreflightError(MissionError):
    """The mission's starting configuration fails a preflight check."""


class Interrupted(Exception):
    """SIGINT or SIGTERM arrived."""


@dataclass
class RunOptions:
    sim: bool = False
    lockstep: bool = True
    speed_up: float | None = None
    sim_args: list[str] = field(default_factory=list)
    sim_faults: list[tuple[int, str, float]] = field(default_factory=list)  # (sysid, kind, mission time [s])
    duration: float | None = None
    log_dir: Path = Path("runs/run")
    cbf: bool | None = None
    external_agents: bool = False
    agents_timeout: float = 60.0
    zenoh_port: int | None = None
    progress: Any = None  # callable(k, total) or None


@dataclass
class RunSummary:
    mission: str
    exit_code: int
    reason: str
    steps: int = 0
    duration: float = 0.0
    wall: float = 0.0
    H_initial: float | None = None
    H_final: float | None = None
    steps_with_holes: int = 0
    h_min: float | None = None
    qp_fallbacks: int = 0
    missing_commands: int = 0
    lost: list[int] = field(default_factory=list)
    landed: list[int] = field(default_factory=list)
    not_landed: list[int] = field(default_factory=list)
    latency_ms: list[float] = field(default_factory=list)
    loop_ms: list[float] = field(default_factory=list)
    log_dir: str = ""
    zenoh_endpoint: str = ""


def preflight(m: Mission, cfg: ControllerConfig) -> dict[str, Any]:
    """Checks of the starting configuration (the mission loader already checked domain and limits):
    no hole, every triangle's barrier positive. Raises PreflightError."""
    from gcs.simulate import evaluate

    ev = evaluate(m)
    if ev.holes:
        raise PreflightError(f"agents: the starting fields of view leave {ev.holes} hole(s) "
                             f"({ev.hole_area:.3f} m^2); move the agents closer or widen the fields of view")
    if cfg.cbf_enabled and ev.h_min is not None and ev.h_min <= 0:
        bad = [(i, j, k, h) for i, bs in ev.barriers.items() for j, k, h in bs if h <= 0]
        raise PreflightError(f"agents: barrier h_ijk <= 0 at the start for triangle(s) {bad[:4]}: the fields of "
                             "view must overlap with margin cbf.M")
    return {"holes": ev.holes, "h_min": ev.h_min, "H": ev.cost.H}


class MissionRunner:
    def __init__(self, mission: Mission, opts: RunOptions, say=print):
        if opts.duration is not None:
            if not (math.isfinite(opts.duration) and opts.duration > 0):
                raise MissionError(f"--duration = {opts.duration!r}: must be positive")
            mission = mission.with_section("mission", duration=float(opts.duration))
        self.m = mission
        self.opts = opts
        self.say = say
        self.settings: RunSettings = run_settings(mission)
        self.cfg = ControllerConfig.from_mission(mission, cbf=opts.cbf)
        self.lens = LensRange(mission.focal_min, mission.focal_max)
        self.stop_reason: str | None = None
        self.phase = "setup"
        self.t_mission0: float | None = None
        self._ev_lock = threading.Lock()
        self.writer: MissionLogWriter | None = None
        self.events_seen: list[dict[str, Any]] = []
        self.commands: dict[int, AgentCommand] = {}
        self.cmd_cond = threading.Condition()
        self.alive_agents: set[int] = set()
        self.clock: Any = None
        self.simctl: Any = None
        self.links: Links | None = None
        self.bus: Bus | None = None
        self.sim: SimChild | None = None
        self.tlog: TlogWriter | None = None
        self.controllers: list[AgentController] = []
        self.focal: dict[int, float] = {}
        self.summary = RunSummary(mission.name, EXIT_FAILED, "not started", log_dir=str(opts.log_dir))

    # --- events -----------------------------------------------------------------------------------------
    def mission_t(self) -> float:
        if self.clock is None or self.t_mission0 is None:
            return 0.0
        return self.clock.now() - self.t_mission0

    def event(self, kind: str, message: str, agent: int | None = None, **extra: Any) -> None:
        t = self.mission_t()
        rec = {"t": t, "kind": kind, "agent": agent, "message": message, "phase": self.phase, **extra}
        with self._ev_lock:
            self.events_seen.append(rec)
            if self.writer is not None:
                self.writer.event(t, kind, message, agent=agent, phase=self.phase, **extra)
        if kind not in ("stale_state", "stale_edges", "no_command", "bad_telemetry", "zoom_refused"):
            self.say(f"[{self.phase}] {kind}: {message}")

    def _check_stop(self) -> None:
        if self.stop_reason is not None:
            raise Interrupted(self.stop_reason)

    def _on_signal(self, signum, frame) -> None:
        if self.stop_reason is None:
            self.stop_reason = signal.Signals(signum).name

    # --- setup and teardown -----------------------------------------------------------------------------
    def _setup(self) -> None:
        o, s, m = self.opts, self.settings, self.m
        o.log_dir.mkdir(parents=True, exist_ok=True)
        resolved = m.to_dict()
        resolved["cbf"]["enabled"] = self.cfg.cbf_enabled
        self.writer = MissionLogWriter(o.log_dir, resolved, source="gcs run", cbf=self.cfg.cbf_enabled,
                                       sim=o.sim, lockstep=bool(o.sim and o.lockstep),
                                       external_agents=o.external_agents, tlog=TLOG_FILE,
                                       label=f"{m.name} flown ({'with' if self.cfg.cbf_enabled else 'without'} "
                                             "barrier, gcs run)")
        self.tlog = TlogWriter(o.log_dir / TLOG_FILE)
        if o.sim:
            self.sim = SimChild(m, o.log_dir, lockstep=o.lockstep, speed_up=o.speed_up, extra_args=o.sim_args)
            ready = self.sim.start()
            self.event("sim_started", f"agent-sim pid {self.sim.proc.pid}, vehicles send to "
                       f"127.0.0.1:{self.sim.base_port}+k, control port {self.sim.control_port}",
                       ready=ready)
            urls = self.sim.links()
        else:
            urls = [a.mavlink or f"udpin:127.0.0.1:{client_port(k)}" for k, a in enumerate(m.agents)]
        if o.sim:
            from protocol.simctl import SimControlClient

            self.simctl = SimControlClient(self.sim.control_port, timeout=10.0)
        if o.sim and o.lockstep:
            self.clock = LockstepClock(self.simctl)
        else:
            self.clock = RealClock(o.speed_up if o.sim and o.speed_up else 1.0)
        specs = [(a.id, s.sysids[k], urls[k]) for k, a in enumerate(m.agents)]
        self.links = Links(specs, tlog=self.tlog, autopilot=s.autopilot_compid, camera=s.camera_compid,
                           lens=self.lens, origin=s.origin, events=self.event)
        port = o.zenoh_port if o.zenoh_port is not None else s.zenoh_port
        port = port or free_port(socket.SOCK_STREAM)
        endpoint = f"tcp/{s.zenoh_host}:{port}"
        self.summary.zenoh_endpoint = endpoint
        self.bus = Bus(open_config("router", listen=[endpoint]), self.event)
        name = m.name
        self.bus.subscribe(agent_command_key(name), decode_agent_command, self._on_command)
        self.bus.liveliness(alive_key(name), self._on_alive)
        self.bus.token(alive_key(name, SUPERVISOR_TOKEN))
        self.event("zenoh_up", f"zenoh router on {endpoint}", endpoint=endpoint)
        if not o.external_agents:
            grid = mission_grid(m)
            wait = s.exchange_wait(m.dt, self.clock.lockstep)
            from .agent import Inbox, warm_up

            warm_up(m, self.cfg, grid)
            inbox = Inbox(self.bus, m.name)  # one decode per sample for all in-process controllers
            self.controllers = [AgentController(a.id, m, self.cfg, grid, self.bus, stale_age=s.stale_age, wait=wait,
                                                events=self.event, inbox=inbox) for a in m.agents]

    def _teardown(self) -> None:
        for c in self.controllers:
            c.close()
        for closer in (self.bus, self.links):
            if closer is not None:
                try:
                    closer.close()
                except Exception as exc:
                    self.say(f"teardown: {exc}")
        if self.simctl is not None:
            self.simctl.close()
        if self.sim is not None:
            rc = self.sim.stop()
            self.event("sim_stopped", f"agent-sim exited with {rc}")
        if self.tlog is not None:
            self.tlog.close()
        if self.writer is not None:
            self.writer.close()

    # --- zenoh handlers ----------------------------------------------------------------------------------
    def _on_command(self, c: AgentCommand) -> None:
        keep_newest(self.commands, self.cmd_cond, c)

    def _on_alive(self, key: str, alive: bool) -> None:
        try:
            j = int(id_from_key(key))
        except ValueError:
            return
        with self.cmd_cond:
            (self.alive_agents.add if alive else self.alive_agents.discard)(j)
            self.cmd_cond.notify_all()
        if not alive and self.phase == "mission":
            self.event("controller_lost", f"agent {j}'s controller token went away", agent=j)

    # --- waiting helpers ---------------------------------------------------------------------------------
    def _poll(self) -> None:
        self.links.poll(self.clock.now())

    def _wait_until(self, pred, timeout: float, step: float = 0.05) -> bool:
        end = self.clock.now() + timeout
        while True:
            self._poll()
            if pred():
                return True
            self._check_stop()
            if self.clock.now() >= end:
                return False
            self.clock.wait(step)

    def _command(self, vehicles: list[Vehicle], cmd: int, params, what: str, compid: int | None = None,
                 accept=(MavResult.ACCEPTED,)) -> None:
        s = self.settings
        res = command_all(self.links, self.clock, vehicles, cmd, params, compid=compid, timeout=s.command_timeout,
                          retries=s.command_retries, accept=accept)
        bad = {sysid: r for sysid, r in res.items() if r not in accept}
        if bad:
            names = ", ".join(f"system {k}: " + ("no COMMAND_ACK" if r is None else MavResult(r).name)
                              for k, r in bad.items())
            raise LinkError(f"{what} failed after {s.command_retries} attempts ({names})")
        self.event(what.replace(" ", "_"), f"{what}: accepted by {len(vehicles)} vehicle(s)")

    # --- phases ------------------------------------------------------------------------------------------
    def _connect(self) -> None:
        self.phase = "connect"
        s, vs = self.settings, self.links.vehicles

        def ok() -> bool:
            return all(v.tel.heartbeat_t is not None and v.tel.local_ned is not None and v.tel.global_lla is not None
                       and v.tel.sensors_ok is not None for v in vs)

        if not self._wait_until(ok, s.connect_timeout):
            for v in vs:
                where = f"agent {v.agent_id} (system {v.sysid} on {v.url})"
                if v.tel.heartbeat_t is None:
                    raise LinkError(f"{where} sent no HEARTBEAT within {s.connect_timeout} s")
                if v.tel.local_ned is None or v.tel.global_lla is None:
                    raise LinkError(f"{where} sent no valid LOCAL_POSITION_NED / GLOBAL_POSITION_INT within "
                                    f"{s.connect_timeout} s")
                if v.tel.sensors_ok is None:
                    raise LinkError(f"{where} sent no SYS_STATUS within {s.connect_timeout} s")
        for v in vs:
            if not v.tel.sensors_ok:
                raise LinkError(f"agent {v.agent_id} (system {v.sysid}): SYS_STATUS reports gyro, accel, mag, baro "
                                "or GPS missing or unhealthy")
            v.calibrate()
            self.event("connected", f"agent {v.agent_id}: system {v.sysid} on {v.url}, mode "
                       f"{v.tel.mode.label if v.tel.mode else v.tel.custom_mode}", agent=v.agent_id,
                       sysid=v.sysid, link=v.url, world=v.world()[0].tolist())
        self._command(vs, MavCmd.REQUEST_MESSAGE, (259,), "camera information request", compid=s.camera_compid)
        if not self._wait_until(lambda: all(v.tel.camera_info for v in vs), s.command_timeout * s.command_retries):
            missing = [v.agent_id for v in vs if not v.tel.camera_info]
            raise LinkError(f"agents {missing}: no CAMERA_INFORMATION from camera component {s.camera_compid}")
        self._set_stream_rates(vs)
        for v in vs:
            w, h = v.tel.sensor_size
            r_cam = math.hypot(w, h) / 2
            if abs(r_cam - self.m.r) > 0.05 * self.m.r:
                self.event("camera_mismatch", f"agent {v.agent_id}: camera half diagonal {r_cam:.2f} mm, mission "
                           f"sensing.r = {self.m.r} mm", agent=v.agent_id)

    # Streams the supervisor reads at what it needs them: positions at least twice per control period,
    # the rest slowly (PX4's defaults on an offboard link are far higher; every message costs a parse).
    def _stream_rates(self) -> dict[int, float]:
        return {32: max(30.0, 2.0 / self.m.dt),  # LOCAL_POSITION_NED
                33: 2.0,  # GLOBAL_POSITION_INT (the world origin is fixed at connect)
                30: 2.0,  # ATTITUDE (not used by the controller)
                24: 1.0}  # GPS_RAW_INT

    def _set_stream_rates(self, vs: list[Vehicle]) -> None:
        s = self.settings
        for msg_id, hz in self._stream_rates().items():
            res = command_all(self.links, self.clock, vs, MavCmd.SET_MESSAGE_INTERVAL, (msg_id, interval_us(hz)),
                              timeout=s.command_timeout, retries=s.command_retries)
            refused = [k for k, r in res.items() if r != MavResult.ACCEPTED]
            if refused:  # not fatal: the vehicle keeps its own rate
                self.event("stream_rate", f"message {msg_id} at {hz:g} Hz not accepted by systems {refused}")

    def _takeoff(self) -> None:
        s, vs, m = self.settings, self.links.vehicles, self.m
        self.phase = "arm"
        self._command(vs, MavCmd.COMPONENT_ARM_DISARM, (1,), "arm")
        self.phase = "takeoff"
        for v, a in zip(vs, m.agents, strict=True):
            alt = s.origin.alt_m + a.position[2]
            self._command([v], MavCmd.NAV_TAKEOFF, (0, 0, 0, math.nan, math.nan, math.nan, alt),
                          f"takeoff agent {a.id}")

        def up() -> bool:
            for v, a in zip(vs, m.agents, strict=True):
                w = v.world()
                if w is None or w[0][2] < a.position[2] - 0.3 or v.tel.mode is Px4Mode.AUTO_TAKEOFF:
                    return False
            return True

        if not self._wait_until(up, s.takeoff_timeout, step=m.dt):
            low = [a.id for v, a in zip(vs, m.agents, strict=True) if not (v.world() and
                                                                          v.world()[0][2] >= a.position[2] - 0.3)]
            raise LinkError(f"agents {low} did not reach their start altitude within {s.takeoff_timeout} s")
        self.event("takeoff_done", f"{len(vs)} vehicle(s) at their start altitude")

    def _approach(self) -> None:
        """OFFBOARD (after streaming setpoints), then fly to the start positions and focal lengths."""
        s, vs, m = self.settings, self.links.vehicles, self.m
        self.phase = "approach"
        starts = m.initial_states()
        gain = 1.0  # [1/s] position error -> velocity

        def stream() -> list[float]:
            errs = []
            for v, p in zip(vs, starts, strict=True):
                pos, vel = v.world()
                e = p[:3] - pos
                u = gain * e
                h = math.hypot(u[0], u[1])
                if h > m.speed:
                    u[:2] *= m.speed / h
                u[2] = float(np.clip(u[2], -m.climb, m.climb))
                v.send_velocity(u)
                v.send_zoom(p[3])
                f = v.tel.camera_focal if v.tel.camera_focal is not None else math.inf
                errs.append(max(float(np.linalg.norm(e)) / s.start_tolerance, float(np.linalg.norm(vel)) / 0.1,
                                abs(f - p[3]) / s.focal_tolerance))
            return errs

        for _ in range(max(3, int(math.ceil(0.3 / m.dt)))):
            self._poll()
            stream()
            self.clock.wait(m.dt)
        # OFFBOARD needs setpoints streaming while the command is handled: keep streaming while waiting.
        for _ in range(s.command_retries):
            todo = [v for v in vs if v.tel.mode is not Px4Mode.OFFBOARD]
            if not todo:
                break
            for v in todo:
                v.send_command(MavCmd.DO_SET_MODE, (1, 6, 0))
            for _ in range(max(2, int(math.ceil(s.command_timeout / m.dt)))):
                self.clock.wait(m.dt)
                self._poll()
                stream()
                if all(v.tel.mode is Px4Mode.OFFBOARD for v in vs):
                    break
        todo = [v.agent_id for v in vs if v.tel.mode is not Px4Mode.OFFBOARD]
        if todo:
            raise LinkError(f"agents {todo} did not switch to OFFBOARD after {s.command_retries} attempts")
        self.event("offboard", f"{len(vs)} vehicle(s) in OFFBOARD")
        end = self.clock.now() + s.takeoff_timeout
        while True:
            self._poll()
            self._check_stop()
            errs = stream()
            if max(errs) <= 1.0:
                break
            if self.clock.now() >= end:
                far = [a.id for a, e in zip(m.agents, errs, strict=True) if e > 1.0]
                raise LinkError(f"agents {far} did not reach their start position and focal length within "
                                f"{s.takeoff_timeout} s")
            self.clock.wait(m.dt)
        for v, p in zip(vs, starts, strict=True):
            self.focal[v.agent_id] = float(p[3])
        self.event("at_start", "every vehicle at its start position and focal length")

    def _lose(self, v: Vehicle, why: str) -> None:
        v.active = False
        self.summary.lost.append(v.agent_id)
        self.event("vehicle_lost", f"agent {v.agent_id} (system {v.sysid}) inactive: {why}", agent=v.agent_id)
        pos = v.world()
        if pos is not None:
            self.bus.put(agent_state_key(self.m.name, v.agent_id), encode(AgentState(
                v.agent_id, self.mission_t(), tuple(pos[0]), tuple(pos[1]), self.focal[v.agent_id], active=False)))

    def _mission(self) -> None:
        s, vs, m = self.settings, self.links.vehicles, self.m
        self.phase = "mission"
        steps = int(round(m.duration / m.dt)) + 1
        ids = m.ids
        n = len(ids)
        grid = mission_grid(m)
        wait = s.command_wait(m.dt, self.clock.lockstep)
        self.t_mission0 = self.clock.now()
        if self.opts.sim_faults:
            sim_t0 = float(self.simctl.ping()["t"])
            for sysid, kind, at in self.opts.sim_faults:
                self.simctl.fault(sysid, kind, at=sim_t0 + at)
                self.event("sim_fault", f"simulator fault scheduled: system {sysid} {kind} at t = {at} s",
                           sysid=sysid, fault=kind, at=at)
        self.event("mission_start", f"{steps} steps of {m.dt} s, {n} agents, "
                   f"{'external' if self.opts.external_agents else 'in-process'} controllers")
        last_states = np.array([[*v.world()[0], self.focal[v.agent_id]] for v in vs])
        came_back: set[int] = set()
        H0 = None
        wall0 = time.monotonic()
        for k in range(steps):
            t = k * m.dt
            if k:
                self.clock.wait_until(self.t_mission0 + t)
            loop_start = time.monotonic()
            self._poll()
            if self.stop_reason is not None:
                self.event("interrupted", f"{self.stop_reason} at t = {t:.2f} s")
                raise Interrupted(self.stop_reason)
            now = self.clock.now()
            for v in vs:
                if v.active and v.heartbeat_age(now) > s.link_timeout:
                    self._lose(v, f"no HEARTBEAT for {v.heartbeat_age(now):.1f} s (link_timeout {s.link_timeout} s)")
                elif v.active and v.tel.mode is not Px4Mode.OFFBOARD:
                    mode = v.tel.mode.label if v.tel.mode else str(v.tel.custom_mode)
                    self._lose(v, f"left OFFBOARD (now {mode})")
                elif not v.active and v.agent_id not in came_back and v.heartbeat_age(now) < 1.5:
                    came_back.add(v.agent_id)
                    self.event("link_back", f"agent {v.agent_id}: link back, not re-admitted (held until the "
                               "operator's next run; landed at the end)", agent=v.agent_id)
            active = np.array([v.active for v in vs])
            if not active.any():
                self.event("no_vehicle", "no active vehicle left; ending the mission")
                break
            # Publish the newest telemetry of every active agent: its controller's only input.
            for a, v in enumerate(vs):
                if not v.active:
                    continue
                pos, vel = v.world()
                last_states[a] = [*pos, self.focal[v.agent_id]]
                self.bus.put(agent_state_key(m.name, v.agent_id), encode(AgentState(
                    v.agent_id, t, tuple(map(float, pos)), tuple(map(float, vel)), self.focal[v.agent_id])))
                if v.tel.camera_t is not None:
                    self.bus.put(camera_zoom_key(m.name, v.agent_id), encode(ZoomState(
                        v.agent_id, v.tel.camera_t - self.t_mission0, v.tel.camera_focal, self.focal[v.agent_id],
                        m.focal_min, m.focal_max, m.zoom_rate,
                        math.degrees(2 * math.atan(v.tel.sensor_size[0] / (2 * v.tel.camera_focal))))))
            self._perceive_all(t, [c for c in self.controllers if vs[int(np.flatnonzero(ids == c.id)[0])].active],
                               grid)
            for c in self.controllers:
                c.decide_step(t)
            want = {v.agent_id for v in vs if v.active}
            deadline = time.monotonic() + wait
            with self.cmd_cond:
                while True:
                    got = {j for j in want if j in self.commands and abs(self.commands[j].t - t) < 1e-9}
                    left = deadline - time.monotonic()
                    if got == want or left <= 0:
                        break
                    self.cmd_cond.wait(left)
                cmds = {j: self.commands[j] for j in got}
            grad, u_nom, u = np.zeros((n, 4)), np.zeros((n, 4)), np.zeros((n, 4))
            h_all = []
            for a, v in enumerate(vs):
                if not v.active:
                    continue
                c = cmds.get(v.agent_id)
                if c is None:
                    self.summary.missing_commands += 1
                    self.event("no_command", f"agent {v.agent_id}: no command for t = {t:.2f} s; no setpoint sent",
                               agent=v.agent_id)
                    continue
                uu = np.array(c.u)
                v.send_velocity(uu[:3], int(now * 1000))
                target = self.lens.clamp(self.focal[v.agent_id] + uu[3] * m.dt)
                v.send_zoom(target)
                self.summary.latency_ms.append((time.monotonic() - v.tel.local_wall) * 1e3)
                self.focal[v.agent_id] = target
                grad[a], u_nom[a], u[a] = c.grad, c.u_nom, uu
                if c.h_min is not None:
                    h_all.append(c.h_min)
                if c.status != "solved":
                    self.summary.qp_fallbacks += 1
            act = last_states[active]
            cost = coverage_cost(act, grid, self.cfg.model)
            holes = count_holes(act, grid, self.cfg.model.r)
            h_min = min(h_all) if h_all else None
            self.writer.step(t, ids, last_states, active, grad, u_nom, u, cost.H, cost.H_C, cost.H_O, holes, h_min)
            H0 = cost.H if H0 is None else H0
            sm = self.summary
            sm.steps, sm.duration, sm.H_initial, sm.H_final = k + 1, t, H0, cost.H
            sm.steps_with_holes += int(holes > 0)
            if h_min is not None:
                sm.h_min = h_min if sm.h_min is None else min(sm.h_min, h_min)
            sm.loop_ms.append((time.monotonic() - loop_start) * 1e3)
            if self.opts.progress:
                self.opts.progress(k + 1, steps)
        self.summary.wall = time.monotonic() - wall0
        self.event("mission_end", f"{self.summary.steps} steps flown")

    def _perceive_all(self, t: float, controllers: list[AgentController], grid) -> None:
        """Phase 1 of step t for the in-process controllers: each gathers what it received, then the
        coverage of all of them is computed in one compiled pass (the same numbers each would compute
        alone, see `team_local_coverage`), then each perceives and publishes its edges."""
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
            cache = FieldCache(grid, self.cfg.model)
            for c, g in gathered:
                c.perceive_step(t, cache, gathered=g)
            return
        order = {j: k for k, j in enumerate(rows)}
        lists = [np.zeros(0, dtype=np.int64) for _ in rows]
        for c, (p, nbr_ids, nbr_states) in gathered:
            near = reaching(p, nbr_states, self.cfg.model.r)
            lists[order[c.id]] = np.array([order[j] for j in nbr_ids[near].tolist()], dtype=np.int64)
        local = team_local_coverage(np.array(list(rows.values())), lists, grid, self.cfg.model)
        for c, g in gathered:
            c.perceive_step(t, gathered=g, coverage=local[order[c.id]])

    def _land(self) -> None:
        """Hold, then land, every vehicle still reachable; wait until they report landed."""
        self.phase = "landing"
        if self.links is None:
            return
        s = self.settings
        now = self.clock.now()
        vs = [v for v in self.links.vehicles if v.heartbeat_age(now) <= s.link_timeout and v.tel.armed]
        gone = [v for v in self.links.vehicles if v.heartbeat_age(now) > s.link_timeout and v.tel.heartbeat_t]
        for v in gone:
            self.event("not_landed", f"agent {v.agent_id}: link lost, cannot command a landing (its own failsafe "
                       "acts)", agent=v.agent_id)
            self.summary.not_landed.append(v.agent_id)
        if not vs:
            return
        for what, cmd, params in (("hold", MavCmd.DO_SET_MODE, (1, 4, 3)),
                                  ("land", MavCmd.NAV_LAND, (0, 0, 0, math.nan, math.nan, math.nan, math.nan))):
            try:
                self._command(vs, cmd, params, what)
            except LinkError as exc:
                self.event("land_error", str(exc))
        def landed(v: Vehicle) -> bool:
            return v.tel.landed_state == LANDED_ON_GROUND or not v.tel.armed

        saved, self.stop_reason = self.stop_reason, None  # a second Ctrl-C must not stop the landing
        try:
            ok = self._wait_until(lambda: all(landed(v) for v in vs), s.land_timeout, step=0.1)
        finally:
            self.stop_reason = saved
        for v in vs:
            if landed(v):
                self.summary.landed.append(v.agent_id)
            else:
                self.summary.not_landed.append(v.agent_id)
        self.event("landed" if ok else "land_timeout",
                   f"landed: {self.summary.landed}" + ("" if ok else f"; still flying: {self.summary.not_landed}"))

    def _wait_agents(self) -> None:
        self.phase = "agents"
        want = {int(i) for i in self.m.ids}
        end = time.monotonic() + self.opts.agents_timeout
        with self.cmd_cond:
            while not want <= self.alive_agents:
                left = end - time.monotonic()
                if left <= 0 or self.stop_reason:
                    break
                self.cmd_cond.wait(min(left, 0.2))
            missing = sorted(want - self.alive_agents)
        self._check_stop()
        if missing:
            raise LinkError(f"agent controller(s) {missing} did not come up within {self.opts.agents_timeout} s "
                            f"(start `gcs agent MISSION --id K --connect {self.summary.zenoh_endpoint}`)")
        self.event("agents_up", f"{len(want)} external controller(s) alive")

    def run(self) -> RunSummary:
        preflight(self.m, self.cfg)
        old = {}
        if threading.current_thread() is threading.main_thread():
            old = {sg: signal.signal(sg, self._on_signal) for sg in (signal.SIGINT, signal.SIGTERM)}
        sm = self.summary
        try:
            self._setup()
            try:
                if self.opts.external_agents:
                    self._wait_agents()
                self._connect()
                self._takeoff()
                self._approach()
                self._mission()
                sm.exit_code, sm.reason = EXIT_OK, "mission complete"
            except Interrupted as exc:
                sm.exit_code, sm.reason = EXIT_INTERRUPTED, f"interrupted ({exc})"
            except LinkError as exc:
                sm.exit_code, sm.reason = EXIT_FAILED, str(exc)
                self.event("error", str(exc))
            except Exception as exc:
                sm.exit_code, sm.reason = EXIT_FAILED, f"{type(exc).__name__}: {exc}"
                self.event("error", sm.reason)
                raise
            finally:
                if self.links is not None and any(v.tel.armed for v in self.links.vehicles):
                    self._land()
                if sm.exit_code == EXIT_OK and sm.not_landed:
                    sm.exit_code, sm.reason = EXIT_FAILED, f"not landed: {sm.not_landed}"
        finally:
            self._teardown()
            for sg, h in old.items():
                signal.signal(sg, h)
        return sm
