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

This module opens the run's resources (log, tlog, simulator, clock, links, zenoh, controllers), runs the
phases in order and closes everything; the flight procedure is `flight`, one control step `step`, the
events and the summary `events`.
"""

from __future__ import annotations

import math
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from gcs.core.controller import ControllerConfig
from gcs.log import MissionLogWriter
from gcs.mission import Mission, MissionError
from protocol.camera import LensRange
from protocol.mavlink import client_port
from protocol.ports import free_port
from protocol.simctl import SimControlClient
from protocol.zenoh_keys import alive_key

from .agent import SUPERVISOR_TOKEN, AgentController, Inbox, warm_up
from .bus import Bus, open_config
from .clock import LockstepClock, RealClock
from .events import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK, Interrupted, RunEvents, RunSummary, StopRequest
from .flight import Flight
from .link import LinkError, Links
from .settings import RunSettings, run_settings
from .simchild import SimChild
from .step import CommandInbox, ControlStep
from .tlog import TlogWriter

__all__ = ["EXIT_FAILED", "EXIT_INTERRUPTED", "EXIT_OK", "Interrupted", "MissionRunner", "PreflightError",
           "RunOptions", "RunSummary", "preflight"]

TLOG_FILE = "mission.tlog"


class PreflightError(MissionError):
    """The mission's starting configuration fails a preflight check."""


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


def preflight(m: Mission, cfg: ControllerConfig) -> dict[str, Any]:
    """Checks of the starting configuration (the mission loader already checked domain and limits):
    no hole, every triangle's barrier positive. Raises PreflightError."""
    from gcs.evaluate import evaluate

    ev = evaluate(m)
    if ev.holes:
        raise PreflightError(f"agents: the starting fields of view leave {ev.holes} hole(s) "
                             f"({ev.hole_area:.3f} m^2); move the agents closer or widen the fields of view")
    if cfg.cbf.enabled and ev.h_min is not None and ev.h_min <= 0:
        bad = [(i, j, k, h) for i, bs in ev.barriers.items() for j, k, h in bs if h <= 0]
        raise PreflightError(f"agents: barrier h_ijk <= 0 at the start for triangle(s) {bad[:4]}: the fields of "
                             "view must overlap with margin cbf.M")
    return {"holes": ev.holes, "h_min": ev.h_min, "H": ev.cost.H}


class MissionRunner:
    """One `gcs run`: `run()` flies the mission and returns its summary (the exit status in it)."""

    def __init__(self, mission: Mission, opts: RunOptions, say=print):
        if opts.duration is not None:
            if not (math.isfinite(opts.duration) and opts.duration > 0):
                raise MissionError(f"--duration = {opts.duration!r}: must be positive")
            mission = mission.with_section("mission", duration=float(opts.duration))
        self.m = mission
        self.opts = opts
        self.settings: RunSettings = run_settings(mission)
        self.cfg = mission.controller_config(cbf=opts.cbf)
        self.lens = LensRange(mission.limits.focal_min, mission.limits.focal_max)
        self.events = RunEvents(say)
        self.stop = StopRequest()
        self.summary = RunSummary(mission.name, EXIT_FAILED, "not started", log_dir=str(opts.log_dir))
        # What `_open` opens, in order; `_close` closes whatever of it was opened.
        self.writer: MissionLogWriter | None = None
        self.tlog: TlogWriter | None = None
        self.sim: SimChild | None = None
        self.simctl: SimControlClient | None = None
        self.clock: Any = None
        self.links: Links | None = None
        self.flight: Flight | None = None
        self.bus: Bus | None = None
        self.inbox: CommandInbox | None = None
        self.controllers: list[AgentController] = []

    def run(self) -> RunSummary:
        preflight(self.m, self.cfg)
        sm = self.summary
        with self.stop.installed():
            try:
                self._open()
                try:
                    self._phases()
                    sm.exit_code, sm.reason = EXIT_OK, "mission complete"
                except Interrupted as exc:
                    sm.exit_code, sm.reason = EXIT_INTERRUPTED, f"interrupted ({exc})"
                except LinkError as exc:
                    sm.exit_code, sm.reason = EXIT_FAILED, str(exc)
                    self.events("error", str(exc))
                except Exception as exc:
                    sm.exit_code, sm.reason = EXIT_FAILED, f"{type(exc).__name__}: {exc}"
                    self.events("error", sm.reason)
                    raise
                finally:
                    if self.links is not None and any(v.tel.armed for v in self.links.vehicles):
                        self._land()
                    if sm.exit_code == EXIT_OK and sm.not_landed:
                        sm.exit_code, sm.reason = EXIT_FAILED, f"not landed: {sm.not_landed}"
            finally:
                self._close()
        return sm

    # --- the phases --------------------------------------------------------------------------------------
    def _phases(self) -> None:
        ev, flight = self.events, self.flight
        if self.opts.external_agents:
            ev.phase = "agents"
            self._wait_agents()
        ev.phase = "connect"
        flight.connect()
        ev.phase = "arm"
        flight.arm()
        ev.phase = "takeoff"
        flight.take_off()
        ev.phase = "approach"
        focal = flight.approach()
        ev.phase = "mission"
        self._mission(focal)

    def _wait_agents(self) -> None:
        want = {int(i) for i in self.m.ids}
        missing = self.inbox.wait_alive(want, self.opts.agents_timeout, self.stop)
        self.stop.check()
        if missing:
            raise LinkError(f"agent controller(s) {missing} did not come up within {self.opts.agents_timeout} s "
                            f"(start `gcs agent MISSION --id K --connect {self.summary.zenoh_endpoint}`)")
        self.events("agents_up", f"{len(want)} external controller(s) alive")

    def _mission(self, focal: dict[int, float]) -> None:
        m, o, ev, sm = self.m, self.opts, self.events, self.summary
        steps = int(round(m.duration / m.dt)) + 1
        step = ControlStep(m, cfg=self.cfg, settings=self.settings, vehicles=self.links.vehicles, bus=self.bus,
                           controllers=self.controllers, inbox=self.inbox, focal=focal, events=ev,
                           writer=self.writer, summary=sm, wait=self.settings.command_wait(m.dt, self.clock.lockstep))
        ev.t0 = self.clock.now()
        if o.sim_faults:
            sim_t0 = float(self.simctl.ping()["t"])
            for sysid, kind, at in o.sim_faults:
                self.simctl.fault(sysid, kind, at=sim_t0 + at)
                ev("sim_fault", f"simulator fault scheduled: system {sysid} {kind} at t = {at} s",
                   sysid=sysid, fault=kind, at=at)
        ev("mission_start", f"{steps} steps of {m.dt} s, {m.n} agents, "
           f"{'external' if o.external_agents else 'in-process'} controllers")
        wall0 = time.monotonic()
        for k in range(steps):
            t = k * m.dt
            if k:
                self.clock.wait_until(ev.t0 + t)
            loop_start = time.monotonic()
            self.links.poll(self.clock.now())
            if self.stop.reason is not None:
                ev("interrupted", f"{self.stop.reason} at t = {t:.2f} s")
                raise Interrupted(self.stop.reason)
            if not step(k, t, self.clock.now()):
                break
            sm.loop_ms.append((time.monotonic() - loop_start) * 1e3)
            if o.progress:
                o.progress(k + 1, steps)
        sm.wall = time.monotonic() - wall0
        ev("mission_end", f"{sm.steps} steps flown")

    def _land(self) -> None:
        self.events.phase = "landing"
        landing = self.flight.land()
        self.summary.not_landed += landing.not_landed
        self.summary.landed += landing.landed

    # --- resources ---------------------------------------------------------------------------------------
    def _open(self) -> None:
        o, s, m, ev = self.opts, self.settings, self.m, self.events
        o.log_dir.mkdir(parents=True, exist_ok=True)
        resolved = m.to_dict()
        resolved["cbf"]["enabled"] = self.cfg.cbf.enabled
        self.writer = ev.writer = MissionLogWriter(
            o.log_dir, resolved, source="gcs run", cbf=self.cfg.cbf.enabled, sim=o.sim,
            lockstep=bool(o.sim and o.lockstep), external_agents=o.external_agents, tlog=TLOG_FILE,
            label=f"{m.name} flown ({'with' if self.cfg.cbf.enabled else 'without'} barrier, gcs run)")
        self.tlog = TlogWriter(o.log_dir / TLOG_FILE)
        if o.sim:
            self.sim = SimChild(m, o.log_dir, lockstep=o.lockstep, speed_up=o.speed_up, extra_args=o.sim_args)
            ready = self.sim.start()
            ev("sim_started", f"agent-sim pid {self.sim.proc.pid}, vehicles send to 127.0.0.1:{self.sim.base_port}+k, "
               f"control port {self.sim.control_port}", ready=ready)
            urls = self.sim.links()
            self.simctl = SimControlClient(self.sim.control_port, timeout=10.0)
        else:
            urls = [a.mavlink or f"udpin:127.0.0.1:{client_port(k)}" for k, a in enumerate(m.agents)]
        if o.sim and o.lockstep:
            self.clock = LockstepClock(self.simctl)
        else:
            self.clock = RealClock(o.speed_up if o.sim and o.speed_up else 1.0)
        ev.clock = self.clock
        specs = [(a.id, s.sysids[k], urls[k]) for k, a in enumerate(m.agents)]
        self.links = Links(specs, tlog=self.tlog, autopilot=s.autopilot_compid, camera=s.camera_compid,
                           lens=self.lens, origin=s.origin, events=ev)
        self.flight = Flight(m, s, self.links, self.clock, ev, self.stop)
        port = o.zenoh_port if o.zenoh_port is not None else s.zenoh_port
        port = port or free_port(socket.SOCK_STREAM)
        endpoint = f"tcp/{s.zenoh_host}:{port}"
        self.summary.zenoh_endpoint = endpoint
        self.bus = Bus(open_config("router", listen=[endpoint]), ev)
        self.inbox = CommandInbox(self.bus, m.name, ev)
        self.bus.token(alive_key(m.name, SUPERVISOR_TOKEN))
        ev("zenoh_up", f"zenoh router on {endpoint}", endpoint=endpoint)
        if not o.external_agents:
            grid = m.grid()
            wait = s.exchange_wait(m.dt, self.clock.lockstep)
            warm_up(m, self.cfg, grid)
            inbox = Inbox(self.bus, m.name)  # one decode per sample for all in-process controllers
            self.controllers = [AgentController(a.id, m, self.cfg, grid, self.bus, stale_age=s.stale_age, wait=wait,
                                                events=ev, inbox=inbox) for a in m.agents]

    def _close(self) -> None:
        for c in self.controllers:
            c.close()
        for closer in (self.bus, self.links):
            if closer is not None:
                try:
                    closer.close()
                except Exception as exc:
                    self.events.say(f"teardown: {exc}")
        if self.simctl is not None:
            self.simctl.close()
        if self.sim is not None:
            rc = self.sim.stop()
            self.events("sim_stopped", f"agent-sim exited with {rc}")
        if self.tlog is not None:
            self.tlog.close()
        if self.writer is not None:
            self.writer.close()
