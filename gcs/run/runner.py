"""`gcs run`: fly a coverage mission over MAVLink, with the per-agent controllers on zenoh.

Phases: preflight checks of the mission (start inside the domain and the limits, hole-free, every
field-of-view triangle's barrier positive) -> connect (HEARTBEAT, health, position, camera) -> arm ->
take off to the start altitude -> OFFBOARD (setpoints streamed first) and fly to the start position
and focal length -> the mission: every control period each active agent's newest telemetry goes out
on zenoh, its controller's command comes back, and one velocity setpoint and one zoom command go to
the vehicle -> hold, land, wait until landed. Ctrl-C, SIGTERM and errors jump to hold-and-land: in
every phase (setup, connect, arm, take-off, approach, the mission) the signal is logged once as an
`interrupted` event naming the phase, and exactly the vehicles that were armed are landed (released,
i.e. disarmed, when never sent off the ground); the others are `not_armed`.

Every step the supervisor watches each vehicle (`step`): a vehicle whose HEARTBEAT stops for
`network.link_timeout`, that is disarmed, leaves OFFBOARD (its offboard-loss failsafe, or taken over by
someone else), whose position stream stops, that leaves the envelope (altitude range and geofence, with
`vehicles.envelope_margin`) or does not follow its setpoints becomes inactive at once: logged with the
reason, published as inactive (its neighbours drop it), no setpoints any more, held where the reason
allows it. It is never re-admitted during the run; if its link comes back that is logged and it is
landed with the others at the end (a taken-over vehicle is left to whoever took it). Before the mission
a heard vehicle whose HEARTBEAT stops for the link timeout ends the phase at once ("link lost"). At the
end each agent is in exactly one of landed, held, lost, not_landed, not_armed (`_outcome`), and the exit
status says it.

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
from typing import Any, cast

import numpy as np

from gcs.core.controller import ControllerConfig
from gcs.log import MissionLogWriter
from gcs.mission import Mission, MissionError
from protocol.camera import LensRange
from protocol.mavlink import DEFAULT_GCS_PORT, client_port
from protocol.ports import free_port
from protocol.px4 import Px4Mode
from protocol.simctl import SimControlClient
from protocol.zenoh_config import TlsFiles
from protocol.zenoh_keys import alive_key

from .agent import SUPERVISOR_TOKEN, AgentController, Inbox, warm_up
from .bus import Bus, router_config
from .clock import LockstepClock, RealClock
from .events import EXIT_FAILED, EXIT_INTERRUPTED, EXIT_OK, EXIT_SETUP, Interrupted, RunEvents, RunSummary, StopRequest
from .flight import Armed, Flight, Landing
from .keys import AGENTS_FILE, RunCredentials, run_credentials
from .link import LANDED_ON_GROUND, LinkError, Links, signing_keys_for
from .operator import OperatorInput
from .settings import RunSettings, run_settings
from .simchild import SimChild, SimulatorDied
from .step import CommandInbox, ControlStep
from .tlog import TlogWriter

__all__ = ["EXIT_FAILED", "EXIT_INTERRUPTED", "EXIT_OK", "EXIT_SETUP", "Interrupted", "MissionRunner", "PreflightError",
           "RunOptions", "RunSummary", "preflight"]

TLOG_FILE = "mission.tlog"


class _LinksView:
    """Some of a run's vehicles, on the run's links (what the flight procedure reads of `Links`)."""

    def __init__(self, links: Links, vehicles: list):
        self._links, self.vehicles = links, vehicles

    def poll(self, t: float) -> int:
        return self._links.poll(t)


class PreflightError(MissionError):
    """The mission's starting configuration fails a preflight check."""


@dataclass
class RunOptions:
    sim: bool = False
    lockstep: bool = True
    speed_up: float | None = None
    sim_args: list[str] = field(default_factory=list)
    sim_unsigned: bool = False  # with sim: no MAVLink 2 signing (by default a throw-away key signs the run)
    sim_faults: list[tuple[int, str, float]] = field(default_factory=list)  # (sysid, kind, mission time [s])
    gcs_port: int = DEFAULT_GCS_PORT  # with sim: its vehicles also send to 127.0.0.1:gcs_port (0: not)
    duration: float | None = None
    log_dir: Path = Path("runs/run")
    cbf: bool | None = None
    external_agents: bool = False
    shadow: bool = False  # follow vehicles flown by someone else: send them nothing, log what we would send
    agents_timeout: float = 60.0
    zenoh_port: int | None = None
    progress: Any = None  # callable(k, total) or None
    operator: Any = None  # a text stream of operator commands (gcs/run/operator.py), e.g. a terminal's stdin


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
    eps = cfg.cbf.state_error
    if cfg.cbf.enabled and eps > 0:
        from gcs.core.barrier import robust_margin, shared_barrier

        states = dict(zip(m.ids.tolist(), m.initial_states(), strict=True))
        worst = None
        for i, bs in ev.barriers.items():
            for j, k, _ in bs:
                p = states[i], states[j], states[k]
                slack = shared_barrier(*p, cfg.model.r, cfg.cbf.M).B - robust_margin(*p, cfg.model.r, cfg.cbf.M, eps)
                if worst is None or slack < worst[0]:
                    worst = (slack, (i, j, k))
        if worst is not None and worst[0] <= 0:
            raise PreflightError(f"cbf.state_error: the triangle {worst[1]}'s barrier at the start is "
                                 f"{-worst[0]:.3g} m^2 short of its robust margin for a state error of {eps:g} m: "
                                 "overlap the fields of view more or declare a smaller state_error")
    return {"holes": ev.holes, "h_min": ev.h_min, "H": ev.cost.H}


class MissionRunner:
    """One `gcs run`: `run()` flies the mission and returns its summary (the exit status in it)."""

    def __init__(self, mission: Mission, opts: RunOptions, say=print):
        if opts.shadow and opts.sim:
            raise MissionError("--shadow follows vehicles someone else flies: start agent-sim yourself (or point the "
                               "mission at the vehicles) instead of --sim")
        if opts.duration is not None:
            if not (math.isfinite(opts.duration) and opts.duration > 0):
                raise MissionError(f"--duration = {opts.duration!r}: must be positive")
            mission = mission.with_section("mission", duration=float(opts.duration))
        self.m = mission
        self.opts = opts
        self.settings: RunSettings = run_settings(mission)
        self.signing = signing_keys_for(self.settings, mission.n, sim=opts.sim, unsigned=opts.sim_unsigned)
        # The zenoh bus's users file, checked before anything starts (None: throw-away ones, made at _open).
        self.credentials: RunCredentials | None = run_credentials(self.settings, mission.ids,
                                                                  external_agents=opts.external_agents)
        self._agent_hint = "--credentials FILE"
        self.cfg = mission.controller_config(cbf=opts.cbf)
        self.lens = LensRange(mission.limits.focal_min, mission.limits.focal_max)
        self.events = RunEvents(say)
        self.stop = StopRequest()
        self.summary = RunSummary(mission.name, EXIT_FAILED, "not started", log_dir=str(opts.log_dir),
                                  shadow=opts.shadow)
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
        self.entered: list[str] = []  # the phases entered, in order (`_enter`)

    def run(self) -> RunSummary:
        sm = self.summary
        with self.stop.installed():  # from here on a signal is a request, logged in the phase it came
            if not self.opts.shadow:  # a shadow starts where the vehicles are, not at the mission's start
                preflight(self.m, self.cfg)
            try:
                try:
                    self._open()
                except Exception as exc:  # a busy port, a simulator that would not start, unusable keys
                    sm.exit_code, sm.reason = EXIT_SETUP, f"setup failed: {type(exc).__name__}: {exc}"
                    self.events("error", sm.reason)
                    self._outcome(None)
                    return sm
                try:
                    self._phases()
                    sm.exit_code, sm.reason = EXIT_OK, "mission complete"
                except Interrupted as exc:
                    sm.exit_code, sm.reason = EXIT_INTERRUPTED, f"interrupted ({exc})"
                    ev = self.events
                    where = f" at t = {ev.mission_t():.2f} s" if ev.phase == "mission" else ""
                    ev("interrupted", f"{exc} during {ev.phase}{where}", signal=str(exc), clock=self._clock_now())
                except LinkError as exc:
                    sm.exit_code, sm.reason = EXIT_FAILED, str(exc)
                    self.events("error", str(exc), clock=self._clock_now())
                except Exception as exc:
                    sm.exit_code, sm.reason = EXIT_FAILED, f"{type(exc).__name__}: {exc}"
                    self.events("error", sm.reason)
                    raise
                finally:
                    landing = None
                    armed = self.flight is not None and bool(self.flight.to_land())
                    if armed and not self._sim_dead() and not self.opts.shadow:
                        try:
                            landing = self._land()
                        except SimulatorDied:  # died during the landing: the outcome says so
                            pass
                    self._outcome(landing)
            finally:
                self._close()
        return sm

    # --- the truth at the end ----------------------------------------------------------------------------
    def _outcome(self, landing: Landing | None) -> None:
        """Each agent in exactly one of landed, held, lost, not_landed, not_armed, from what its vehicle
        reports at the end and whether it was armed during the run; the exit status: 0 only if every step
        of the mission was flown, no vehicle was marked inactive and all landed; 1 if a vehicle was lost,
        held or not landed (whatever else happened). A vehicle never armed is not_armed (never answered,
        or on the ground): nothing to land, it counts against nothing."""
        sm, s = self.summary, self.settings
        sm.landed, sm.held, sm.lost, sm.not_landed, sm.not_armed, sm.watched = [], [], [], [], [], []
        if self.opts.shadow and self.links is not None:
            self._shadow_outcome()
            return
        if self.links is None:  # nothing was reached
            for a in self.m.agents:
                sm.not_armed.append(int(a.id))
                sm.outcome_why[int(a.id)] = "never connected"
        else:
            now = self.clock.now() if self.clock is not None else 0.0
            tried = set(landing.landed + landing.not_landed) if landing is not None else set()
            released = set(landing.released) if landing is not None else set()
            armed = self.flight.armed if self.flight is not None else Armed()
            armed.note(self.links.vehicles)
            for v in self.links.vehicles:
                aid, kind, tel = v.agent_id, sm.inactive_kind.get(v.agent_id), v.tel
                reachable = tel.heartbeat_t is not None and v.heartbeat_age(now) <= s.link_timeout
                on_ground = tel.landed_state == LANDED_ON_GROUND or not tel.armed
                if tel.heartbeat_t is None:
                    where, why = sm.not_armed, ("never answered" if "connect" in self.entered else
                                                "not connected (the run ended before connecting)")
                elif not armed.ever(aid):
                    where, why = sm.not_armed, ("on the ground, never armed" if reachable else "never armed; link "
                                                f"lost (no HEARTBEAT for {v.heartbeat_age(now):.1f} s)")
                elif self._sim_dead():
                    where, why = sm.lost, self._sim_dead() or "the simulator died"
                elif kind == "disarmed":
                    where, why = sm.lost, "disarmed in the air"
                elif not reachable:
                    where, why = sm.lost, f"link lost (no HEARTBEAT for {v.heartbeat_age(now):.1f} s at the end)"
                elif on_ground:
                    where, why = sm.landed, ("released: disarmed on the ground, never took off" if aid in released
                                             else "on the ground" + (" (landed by whoever took it over)"
                                                                     if kind == "taken_over" else ""))
                elif kind == "taken_over":
                    where, why = sm.lost, "taken over, left to whoever took it"
                elif tel.mode is Px4Mode.AUTO_LOITER:
                    where, why = sm.held, "holding (AUTO.LOITER), not landed"
                else:
                    mode = tel.mode.label if tel.mode else str(tel.custom_mode)
                    where, why = sm.not_landed, f"still flying in {mode}" + ("" if aid in tried else
                                                                             ", no land command sent")
                where.append(aid)
                sm.outcome_why[aid] = why
            self.events("outcome", f"landed {sm.landed}, held {sm.held}, lost {sm.lost}, not landed "
                        f"{sm.not_landed}, not armed {sm.not_armed}", landed=sm.landed, held=sm.held, lost=sm.lost,
                        not_landed=sm.not_landed, not_armed=sm.not_armed,
                        why={str(k): v for k, v in sm.outcome_why.items()})
        bad = sorted(sm.lost + sm.held + sm.not_landed)
        if bad:
            parts = [f"{name}: {', '.join(map(str, ids))}" for name, ids in
                     (("lost", sm.lost), ("held", sm.held), ("not landed", sm.not_landed)) if ids]
            if sm.exit_code in (EXIT_OK, EXIT_INTERRUPTED):
                base = "mission flown" if sm.exit_code == EXIT_OK else sm.reason
                sm.exit_code, sm.reason = EXIT_FAILED, f"{base}; " + "; ".join(parts)
            else:
                sm.reason = f"{sm.reason} ({'; '.join(parts)})"
        elif sm.exit_code == EXIT_OK and (sm.inactive or not sm.mission_flown):
            notes = []
            if sm.inactive:
                notes.append(f"agent(s) {', '.join(map(str, sm.inactive))} marked inactive during the mission")
            if not sm.mission_flown:
                notes.append(f"mission cut short after {sm.steps} of {sm.planned_steps} steps")
            sm.exit_code, sm.reason = EXIT_FAILED, "; ".join(notes) + "; all landed"

    def _shadow_outcome(self) -> None:
        """Shadow mode: each agent watched (heard to the end) or lost; exit 0 only when every step was run
        with every vehicle heard."""
        sm, s, links = self.summary, self.settings, self.links
        assert links is not None
        now = self.clock.now() if self.clock is not None else 0.0
        for v in links.vehicles:
            tel = v.tel
            if tel.heartbeat_t is None:
                where, why = sm.lost, "never answered"
            elif v.heartbeat_age(now) > s.link_timeout:
                where, why = sm.lost, f"no HEARTBEAT for {v.heartbeat_age(now):.1f} s at the end"
            else:
                mode = tel.mode.label if tel.mode else str(tel.custom_mode)
                state = "on the ground" if tel.landed_state == LANDED_ON_GROUND or not tel.armed else "flying"
                where, why = sm.watched, f"{state} in {mode}, flown by someone else"
            where.append(v.agent_id)
            sm.outcome_why[v.agent_id] = why
        self.events("outcome", f"shadow: watched {sm.watched}, lost {sm.lost}", watched=sm.watched, lost=sm.lost,
                    why={str(k): v for k, v in sm.outcome_why.items()})
        if sm.exit_code == EXIT_OK and (sm.lost or sm.inactive or not sm.mission_flown):
            notes = []
            if sm.lost:
                notes.append(f"lost: {', '.join(map(str, sm.lost))}")
            if sm.inactive:
                notes.append(f"agent(s) {', '.join(map(str, sm.inactive))} marked inactive")
            if not sm.mission_flown:
                notes.append(f"cut short after {sm.steps} of {sm.planned_steps} steps")
            sm.exit_code, sm.reason = EXIT_FAILED, "shadow run; " + "; ".join(notes)

    # --- the phases --------------------------------------------------------------------------------------
    def _phases(self) -> None:
        ev, flight, links = self.events, self.flight, self.links
        assert flight is not None and links is not None  # opened by _open
        self.stop.check()  # a signal during preflight or setup: "interrupted during setup"
        if self.opts.external_agents:
            self._enter("agents")
            self._wait_agents()
        self._enter("connect")
        flight.connect(shadow=self.opts.shadow)
        if self.opts.shadow:
            ev("shadow", "shadow mode: the vehicles are flown by someone else; the controllers run on their "
               "telemetry and the log holds what they would command; nothing is sent to any vehicle (no "
               "heartbeat, no command, no setpoint)")
            starts = {int(a.id): float(a.focal_length) for a in self.m.agents}
            self._enter("mission")
            self._mission({v.agent_id: v.tel.camera_focal if v.tel.camera_focal is not None else starts[v.agent_id]
                           for v in links.vehicles})
            return
        self._enter("arm")
        flight.arm()
        self._enter("takeoff")
        flight.take_off()
        self._enter("approach")
        focal = flight.approach()
        self._enter("mission")
        self._mission(focal)

    def _enter(self, phase: str) -> None:
        """The next phase: a signal that came before it is honoured in the one it came in; logged."""
        self.stop.check()
        self.entered.append(phase)
        self.events.phase = phase
        self.events("phase", f"{phase} (run clock {self.clock.now():.2f} s)", clock=self.clock.now())

    def _wait_agents(self) -> None:
        want = {int(i) for i in self.m.ids}
        missing = self.inbox.wait_alive(want, self.opts.agents_timeout, self.stop)
        self.stop.check()
        if missing:
            raise LinkError(f"agent controller(s) {missing} did not come up within {self.opts.agents_timeout} s "
                            f"(start `gcs agent MISSION --id K --connect {self.summary.zenoh_endpoint} "
                            f"{self._agent_hint}`)")
        self.events("agents_up", f"{len(want)} external controller(s) alive")

    def _mission(self, focal: dict[int, float]) -> None:
        m, o, ev, sm = self.m, self.opts, self.events, self.summary
        steps = int(round(m.duration / m.dt)) + 1
        sm.planned_steps = steps
        operator = OperatorInput(o.operator) if o.operator is not None and not o.shadow else None
        step = ControlStep(m, cfg=self.cfg, settings=self.settings, vehicles=self.links.vehicles, bus=self.bus,
                           controllers=self.controllers, inbox=self.inbox, focal=focal, events=ev,
                           writer=self.writer, summary=sm, wait=self.settings.command_wait(m.dt, self.clock.lockstep),
                           shadow=o.shadow, operator=operator)
        ev.t0 = self.clock.now()
        if o.sim_faults:
            sim_t0 = float(self.simctl.ping()["t"])
            for sysid, kind, at in o.sim_faults:
                self.simctl.fault(sysid, kind, at=sim_t0 + at)
                ev("sim_fault", f"simulator fault scheduled: system {sysid} {kind} at t = {at} s",
                   sysid=sysid, fault=kind, at=at)
        ev("mission_start", f"{steps} steps of {m.dt} s, {m.n} agents, "
           f"{'external' if o.external_agents else 'in-process'} controllers"
           + ("; type `admit K` + Enter here to re-admit an inactive agent, `status`, `help`" if operator else ""))
        wall0 = time.monotonic()
        for k in range(steps):
            t = k * m.dt
            if k:
                self.clock.wait_until(ev.t0 + t)
            loop_start = time.monotonic()
            self.links.poll(self.clock.now())
            self.stop.check()  # logged by `run`, with the phase and the mission time
            if not step.control(k, t, self.clock.now()):
                break
            if k + 1 < steps:  # lockstep: the simulator steps while this step's cost and log line are computed
                self.clock.begin_until(ev.t0 + (k + 1) * m.dt)
            step.finish()
            sm.loop_ms.append((time.monotonic() - loop_start) * 1e3)
            if o.progress:
                o.progress(k + 1, steps)
        else:
            sm.mission_flown = True
        sm.wall = time.monotonic() - wall0
        loop = np.array(sm.loop_ms) if sm.loop_ms else np.zeros(1)
        ev("mission_end", f"{sm.steps} of {steps} steps flown; control loop median {np.median(loop):.1f} ms, "
           f"p99 {np.percentile(loop, 99):.1f} ms, max {loop.max():.1f} ms", steps=sm.steps,
           loop_ms_median=float(np.median(loop)), loop_ms_p99=float(np.percentile(loop, 99)),
           loop_ms_max=float(loop.max()), commands_refused=sm.commands_refused,
           setpoints_clamped=sm.setpoints_clamped, brakes=sm.brakes, tracking_max=sm.tracking_max)

    def _clock_now(self) -> float | None:
        """The run clock [s] (lockstep: the simulator's time), None before it exists."""
        return self.clock.now() if self.clock is not None else None

    def _sim_dead(self) -> str | None:
        """How the simulator child ended, if it died during the run: its vehicles are gone with it."""
        return self.sim.dead if self.sim is not None else None

    def _land(self) -> Landing:
        """Hold and land every vehicle we may still command: not one taken over (left to whoever took it)."""
        self.events.phase = "landing"
        links, flight = self.links, self.flight
        assert links is not None and flight is not None
        mine = [v for v in links.vehicles if self.summary.inactive_kind.get(v.agent_id) != "taken_over"]
        if len(mine) < len(links.vehicles):
            flight = Flight(self.m, self.settings, cast(Links, _LinksView(links, mine)), self.clock, self.events,
                            self.stop, armed=flight.armed)
        return flight.land()

    # --- resources ---------------------------------------------------------------------------------------
    def _open(self) -> None:
        o, s, m, ev = self.opts, self.settings, self.m, self.events
        o.log_dir.mkdir(parents=True, exist_ok=True)
        resolved = m.to_dict()
        resolved["cbf"]["enabled"] = self.cfg.cbf.enabled
        self.writer = ev.writer = MissionLogWriter(
            o.log_dir, resolved, source="gcs run", cbf=self.cfg.cbf.enabled, sim=o.sim,
            lockstep=bool(o.sim and o.lockstep), external_agents=o.external_agents, tlog=TLOG_FILE, shadow=o.shadow,
            label=f"{m.name} {'shadowed' if o.shadow else 'flown'} ({'with' if self.cfg.cbf.enabled else 'without'} "
                  f"barrier, gcs run{' --shadow' if o.shadow else ''})")
        self.tlog = TlogWriter(o.log_dir / TLOG_FILE, ev, clock=lambda: self.clock if o.sim and o.lockstep else None)
        if o.sim:
            self.sim = SimChild(m, o.log_dir, lockstep=o.lockstep, speed_up=o.speed_up, extra_args=o.sim_args,
                                events=ev, signing_keys=self.signing, gcs_port=o.gcs_port)
            ready = self.sim.start()
            watch = (f" and to the ground-station port 127.0.0.1:{o.gcs_port} (QGroundControl, MAVProxy)"
                     if o.gcs_port else "")
            ev("sim_started", f"agent-sim pid {self.sim.proc.pid}, vehicles send to 127.0.0.1:{self.sim.base_port}+k"
               f"{watch}, control port {self.sim.control_port}", ready=ready)
            urls = self.sim.links()
            self.simctl = self.sim.control_client(timeout=10.0)
        else:
            urls = [a.mavlink or f"udpin:127.0.0.1:{client_port(k)}" for k, a in enumerate(m.agents)]
        if o.sim and o.lockstep:
            self.clock = LockstepClock(self.simctl, watch=self.sim.check)
        else:
            self.clock = RealClock(o.speed_up if o.sim and o.speed_up else 1.0,
                                   watch=self.sim.check if self.sim else None)
        ev.clock = self.clock
        specs = [(a.id, s.sysids[k], urls[k]) for k, a in enumerate(m.agents)]
        self.links = Links(specs, tlog=self.tlog, autopilot=s.autopilot_compid, camera=s.camera_compid,
                           lens=self.lens, origin=s.origin, events=ev, signing_keys=self.signing,
                           listen_only=o.shadow)
        self.flight = Flight(m, s, self.links, self.clock, ev, self.stop)
        port = o.zenoh_port if o.zenoh_port is not None else s.zenoh_port
        port = port or free_port(socket.SOCK_STREAM)
        tls = TlsFiles(s.tls_certificate, s.tls_private_key, s.tls_root_ca) if s.tls_certificate else None
        endpoint = f"{'tls' if tls else 'tcp'}/{s.zenoh_host}:{port}"
        self.summary.zenoh_endpoint = endpoint
        # Every session logs in (usrpwd) and is held to the mission's access control; without a users
        # file in the mission, throw-away credentials for this run, in a private temporary directory.
        if self.credentials is None:
            self.credentials = RunCredentials.make_throwaway(m.ids)
        creds = self.credentials
        self.bus = Bus(router_config(m.name, m.ids, [endpoint], str(creds.users_file), tls), ev)
        creds.router_opened()  # zenoh has read the file: throw-away ones leave the disk at once
        self.inbox = CommandInbox(self.bus, m.name, ev, ids=m.ids)
        self.bus.token(alive_key(m.name, SUPERVISOR_TOKEN))
        if creds.throwaway:
            how = "throw-away credentials for this run"
            if o.external_agents:
                agents_file = creds.write_agents_file(o.log_dir / AGENTS_FILE, m.ids)
                self._agent_hint = f"--credentials {agents_file}"
                how += f"; external agents log in with `--credentials {agents_file}` (removed at the end)"
        else:
            how = f"users of {s.credentials}"
            self._agent_hint = "--credentials agent-K.cred (or [network] credentials)"
        ev("zenoh_up", f"zenoh router on {endpoint}, login required ({how}), access control per agent",
           endpoint=endpoint, auth="throwaway" if creds.throwaway else "credentials_file")
        if not o.external_agents:
            grid = m.grid()
            wait = s.exchange_wait(m.dt, self.clock.lockstep)
            warm_up(m, self.cfg, grid)
            # one decode per sample for all in-process controllers
            inbox = Inbox(self.bus, m.name, m.ids, events=ev, future_tolerance=s.future_tolerance, start=0.0)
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
        if self.links is not None:
            self.summary.strangers = self.links.strangers  # with the last drops the closing read found
        if self.credentials is not None:
            self.credentials.close()  # throw-away credentials (and their copy for external agents) go
        if self.simctl is not None:
            self.simctl.close()
        if self.sim is not None:
            rc = self.sim.stop()
            self.events("sim_stopped", f"agent-sim exited with {rc}")
        self.events.close()  # what is queued reaches the log before it closes
        if self.tlog is not None:
            self.tlog.close()
        if self.writer is not None:
            self.writer.close()
