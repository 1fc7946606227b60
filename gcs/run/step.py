"""One control step of the mission for the whole team, and the controllers' commands it waits for.

Step k at mission time t = k dt: watch every active vehicle (link, armed, mode, position freshness,
envelope, setpoint tracking) and mark inactive, with the reason, the ones that fail -> publish every
active agent's newest telemetry on zenoh (its controller's only input) -> the in-process controllers
perceive and decide -> wait for every active agent's command of step t (exactly t, from its own key) ->
each command through the envelope (`envelope.clamp_command`), then one velocity setpoint and one zoom
command per vehicle -> the team's coverage cost and holes on the newest states, one log line.

What the supervisor does with a vehicle it marks inactive depends on why (`ACTIONS`): a vehicle out of
the envelope, with a stale position, not following its setpoints, or too close to another (separation:
its command closed on another vehicle within the envelope's separation band, when it is also sent a
zero-velocity setpoint at once, or it was found closer than `[vehicles] separation`; a `separation_hold`
event names both) is held (AUTO.LOITER, sent without blocking the loop and retried); a disarmed one or
one without a link cannot be commanded; one in its own offboard-loss failsafe is left to it until the
landing; one taken over (its mode changed by someone else while our setpoints streamed) is left to
whoever took it, and not landed by us.

Re-admission is the operator's act alone (`admit K` typed into the terminal, gcs/run/operator.py): an
inactive vehicle that is armed, in the air, heard, with a fresh position and inside the envelope gets
hold setpoints (zero velocity) streamed for ADMIT_STREAM, then OFFBOARD (retried as any command); when
its HEARTBEAT says OFFBOARD it is active again, with a fresh watch and a fresh guard memory, and its
controller flies it from where it is. A vehicle disarmed in the air or on the ground is not re-admitted.

In shadow mode (`shadow=True`, `gcs run --shadow`) the vehicles are flown by someone else and nothing is
sent to them: each step runs the same controllers on their telemetry and logs what would have been
commanded (through the same envelope); an agent's focal length is its camera's report (the mission's
start value until one comes). The watch keeps only what tells whether the controllers' input is alive
(the link, the position stream): armed, mode and tracking are the pilot's business, and leaving the
envelope is an event, not a hold.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from gcs.core.controller import ControllerConfig, reaching
from gcs.core.coverage import FieldCache, team_local_coverage
from gcs.evaluate import step_metrics
from gcs.log import MissionLogWriter
from gcs.mission import Mission
from protocol.exchange import AgentCommand, decode_agent_command
from protocol.mavlink import MavCmd
from protocol.payloads import AgentState, ZoomState, decode_agent_state, encode
from protocol.px4 import Px4Mode, set_mode_params
from protocol.zenoh_keys import agent_command_key, agent_state_key, alive_key, camera_zoom_key, id_from_key

from .agent import AgentController
from .bus import EPS, Bus
from .envelope import Envelope, check_state, clamp_command, separation_breach
from .events import RunEvents, RunSummary, StopRequest
from .link import LANDED_ON_GROUND, Vehicle
from .operator import HELP, OperatorCommand, OperatorInput
from .settings import RunSettings

LINK_BACK_AGE = 1.5  # [s] a vehicle lost for its link whose HEARTBEAT is younger than this has its link back
TRACKING_LAG = 0.3  # [s] a vehicle's velocity may lag its setpoints by this much (response, acceleration limits,
#                      the link): it is compared with the nearest of the setpoints sent over this long
STREAM_GRACE = 0.25  # [s] a HEARTBEAT this old with no position since: the position stream has stopped
OFFBOARD_GAP = 0.5  # [s] a vehicle that leaves OFFBOARD longer than this after our last setpoint is in its
#                      offboard-loss failsafe (COM_OF_LOSS_T, 1 s by default); sooner, someone else took it
ADMIT_STREAM = 0.3  # [s] hold setpoints streamed to a vehicle being re-admitted before OFFBOARD (PX4 needs them)
# What the supervisor does with a vehicle marked inactive, by reason.
ACTIONS = {"link": "none", "disarmed": "none", "failsafe": "none", "taken_over": "leave", "stale": "hold",
           "envelope": "hold", "not_following": "hold", "separation": "hold"}


class CommandInbox:
    """The controllers' commands of the current step and their liveliness tokens, as heard on the bus
    (zenoh's threads write, the supervisor's loop waits on `cond`). A command is taken only from its own
    agent's key (the key's id, checked by the bus), for exactly the step opened by `open_step`, and only
    the first one per agent and step; anything else is refused, counted and reported (rate-limited)."""

    def __init__(self, bus: Bus, mission_name: str, events: RunEvents, ids=None):
        self.events = events
        self.ids = None if ids is None else {int(i) for i in ids}
        self.commands: dict[int, AgentCommand] = {}
        self.step_t: float | None = None
        self.refused = 0
        self.alive: set[int] = set()
        self.cond = threading.Condition()
        bus.subscribe(agent_command_key(mission_name), decode_agent_command, self._on_command,
                      ids=None if self.ids is None else sorted(self.ids))
        bus.liveliness(alive_key(mission_name), self._on_alive)

    def open_step(self, t: float) -> None:
        """From now on take the commands of step t only."""
        with self.cond:
            self.step_t = t
            self.commands = {}

    def _on_command(self, c: AgentCommand) -> None:
        why = None
        with self.cond:
            st = self.step_t
            if st is None or abs(c.t - st) > EPS:
                why = "late_command" if st is not None and c.t < st else "command_refused"
            elif c.id in self.commands:
                why = "duplicate_command"
            else:
                self.commands[c.id] = c
                self.cond.notify_all()
            if why is not None:
                self.refused += 1
            n = self.refused
        if why is None:
            return
        now = "no step open" if st is None else f"the current step is t = {st:.3f} s"
        if why == "late_command":
            msg = f"agent {c.id}: command for t = {c.t:.3f} s arrived after its step ({now}); dropped"
        elif why == "command_refused":
            msg = f"agent {c.id}: command stamped t = {c.t:.6g} s refused ({now})"
        else:
            msg = (f"agent {c.id}: a second command for step t = {st:.3f} s refused (the first one stands; is "
                   "someone else publishing on its key?)")
        self.events(why, msg + f" ({n} refused so far)", agent=c.id, stamp=c.t, count=n)

    def _on_alive(self, key: str, alive: bool) -> None:
        try:
            j = int(id_from_key(key))
        except ValueError:  # the supervisor's own token, or a stranger's
            return
        if self.ids is not None and j not in self.ids:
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
                ok = self.step_t is not None and abs(self.step_t - t) <= EPS
                got = {j for j in want if j in self.commands} if ok else set()
                left = deadline - time.monotonic()
                if got == want or left <= 0:
                    break
                self.cond.wait(left)
            return {j: self.commands[j] for j in got}


@dataclass
class Watch:
    """What the supervisor keeps per vehicle to judge it: our last setpoint, the tracking errors, the hold
    it was sent, the HEARTBEAT it was lost at."""

    window: int
    lag: int = 1
    last_setpoint: float | None = None  # run clock [s]
    sent: deque = field(default_factory=deque)  # (vx, vy, vz) sent over the last TRACKING_LAG (world ENU)
    errors: deque = field(default_factory=deque)
    hold: bool = False
    hold_tries: int = 0
    hold_next: float = 0.0
    held: bool = False
    hold_failed: bool = False
    outside: bool = False  # shadow: outside the envelope at the last check (an event when it goes out)
    braking: bool = False  # the envelope's brake changed our last command (an event when that starts, stops)
    admitting: bool = False  # the operator asked to re-admit it; hold setpoints are streaming
    admit_steps: int = 0  # steps of hold setpoints streamed so far
    admit_tries: int = 0  # OFFBOARD requests sent
    admit_next: float = 0.0  # run clock [s] of the next OFFBOARD request
    lost_heartbeat: float | None = None
    back: bool = False
    local_seq: int = -1  # the position message count at the last check
    heartbeat_t: float | None = None  # the HEARTBEAT time at the last check
    heartbeats_since_position: int = 0  # HEARTBEATs seen (at distinct checks) since the last new position
    first_heartbeat_after_position: float | None = None  # run clock [s]

    def __post_init__(self) -> None:
        self.errors = deque(maxlen=max(1, self.window))
        self.sent = deque(maxlen=max(1, self.lag))


class ControlStep:
    """`step(k, t, now)` flies step k of the mission; it keeps what lasts from step to step (the newest
    states, the focal lengths commanded, the initial cost, each vehicle's watch) and adds each step's
    numbers to `summary`."""

    def __init__(self, m: Mission, *, cfg: ControllerConfig, settings: RunSettings, vehicles: list[Vehicle], bus: Bus,
                 controllers: list[AgentController], inbox: CommandInbox, focal: dict[int, float],
                 events: RunEvents, writer: MissionLogWriter | None, summary: RunSummary, wait: float,
                 shadow: bool = False, operator: OperatorInput | None = None):
        """focal: agent id -> the focal length last commanded (shadow: the one to assume until the camera
        reports); wait: wall seconds for a step's commands; shadow: send nothing, log what would be sent."""
        self.m, self.cfg, self.settings, self.vehicles = m, cfg, settings, vehicles
        self.bus, self.controllers, self.inbox = bus, controllers, inbox
        self.events, self.writer, self.summary, self.wait = events, writer, summary, wait
        self.focal = focal
        self.shadow = shadow
        self.operator = operator
        self._operator_dropped = 0
        self.env = Envelope.of(m.limits, m.polygon, settings.envelope_margin, m.dt,
                               separation=getattr(settings, "separation", 0.0))
        self.grid = m.grid()
        self.ids = m.ids
        # An agent's row keeps its last state once it is lost: the log still places it.
        self.states = np.array([[*v.world()[0], focal[v.agent_id]] for v in vehicles])
        window = max(1, int(round(settings.tracking_window / m.dt)))
        lag = max(2, int(round(TRACKING_LAG / m.dt)))
        self.watch = {v.agent_id: Watch(window, lag) for v in vehicles}
        self.H0: float | None = None
        self._unfinished: tuple | None = None  # what `finish` logs of the step `control` flew last

    def __call__(self, k: int, t: float, now: float) -> bool:
        """Step k at mission time t; `now` is the run's clock after this step's poll. False when no
        vehicle is active any more (nothing was sent)."""
        if not self.control(k, t, now):
            return False
        self.finish()
        return True

    def control(self, k: int, t: float, now: float) -> bool:
        """The part of step k that the vehicles wait for: the watch, the controllers, the setpoints sent.
        `finish()` then adds the step's cost, holes and log line (what needs nothing from the vehicles, so
        the run may have the simulator step meanwhile). False when no vehicle is active any more (nothing
        was sent, nothing to finish)."""
        self.finish()  # a step not finished yet is finished first: the log lines stay in order
        vs = self.vehicles
        if self.operator is not None:
            for cmd in self.operator.take():
                self._operator_command(cmd, t, now)
            if self.operator.dropped > self._operator_dropped:
                self.events("operator", f"{self.operator.dropped - self._operator_dropped} typed command(s) "
                            "dropped: more came in one step than the queue holds")
                self._operator_dropped = self.operator.dropped
        self._check(t, now)
        self._holds(now)
        self._admissions(t, now)
        active = np.array([v.active for v in vs])
        if not active.any():
            self.events("no_vehicle", f"no active vehicle left at t = {t:.2f} s; ending the mission")
            return False
        self.inbox.open_step(t)
        if self.shadow:  # the pilot zooms: the agent's focal length is what its camera reports
            for v in vs:
                if v.active and v.tel.camera_focal is not None:
                    self.focal[v.agent_id] = float(v.tel.camera_focal)
        self._publish(t)
        self._perceive_all(t, [c for c in self.controllers if vs[int(np.flatnonzero(self.ids == c.id)[0])].active])
        for c in self.controllers:
            c.decide_step(t)
        cmds = self.inbox.collect({v.agent_id for v in vs if v.active}, t, self.wait)
        grad, u_nom, u, h_all = self._send(t, now, cmds)
        self.summary.commands_refused = self.inbox.refused
        self._unfinished = (k, t, active, grad, u_nom, u, h_all)
        return True

    def finish(self) -> None:
        """The cost, holes and log line of the step `control` flew last (nothing if it is done already)."""
        done, self._unfinished = self._unfinished, None
        if done is not None:
            self._evaluate(*done)

    # --- watching the vehicles ---------------------------------------------------------------------------
    def _verdict(self, v: Vehicle, w: Watch, now: float) -> tuple[str, str] | None:
        """(reason, message) if active vehicle v must be marked inactive now, else None."""
        s, tel = self.settings, v.tel
        hb = v.heartbeat_age(now)
        if hb > s.link_timeout:
            return "link", f"no HEARTBEAT for {hb:.1f} s (link_timeout {s.link_timeout} s)"
        if not tel.armed and not self.shadow:
            return "disarmed", "disarmed in the air (its HEARTBEAT no longer has the armed flag)"
        if tel.mode is not Px4Mode.OFFBOARD and not self.shadow:
            mode = tel.mode.label if tel.mode else str(tel.custom_mode)
            gap = math.inf if w.last_setpoint is None else now - w.last_setpoint
            if gap > OFFBOARD_GAP:
                return "failsafe", (f"left OFFBOARD (now {mode}) {gap:.1f} s after its last setpoint: its "
                                    "offboard-loss failsafe")
            return "taken_over", (f"left OFFBOARD (now {mode}) while its setpoints streamed: taken over (another "
                                  "client, RC or a failsafe of its own); left to it")
        # The position stream stopped while the link is alive: a HEARTBEAT came after the last position and
        # STREAM_GRACE later there is still none (after a stall of the vehicle or the link the first message
        # may be a HEARTBEAT, but the position follows within a tick), or two HEARTBEATs came.
        if tel.local_seq != w.local_seq:
            w.local_seq, w.heartbeats_since_position, w.first_heartbeat_after_position = tel.local_seq, 0, None
        elif tel.heartbeat_t != w.heartbeat_t:
            w.heartbeats_since_position += 1
            if w.first_heartbeat_after_position is None:
                w.first_heartbeat_after_position = now
        w.heartbeat_t = tel.heartbeat_t
        pos_age = math.inf if tel.local_t is None else now - tel.local_t
        first = w.first_heartbeat_after_position
        link_alive = w.heartbeats_since_position >= 2 or (first is not None and now - first >= STREAM_GRACE)
        if pos_age > s.position_timeout and link_alive:
            return "stale", (f"no LOCAL_POSITION_NED for {pos_age:.1f} s (position_timeout {s.position_timeout} s) "
                             f"while its HEARTBEAT comes ({hb:.1f} s ago)")
        world = v.world()
        if world is None:  # no position yet: nothing to judge it on (cannot happen after connect)
            return None
        pos, vel = world
        why = check_state(pos, self.env)
        if self.shadow:
            if (why is not None) != w.outside:
                w.outside = why is not None
                self.events("outside_envelope" if w.outside else "inside_envelope",
                            f"agent {v.agent_id}: " + (f"outside the envelope: {why} (shadow: an observation, "
                                                       "nothing is sent)" if w.outside else "back inside the envelope"),
                            agent=v.agent_id)
            return None
        if why is not None:
            return "envelope", f"outside the envelope: {why}"
        ids, others = self._others(v) if self.env.separation > 0 else ([], None)
        breach = separation_breach(pos, others, self.env)
        if breach is not None:
            j, d = ids[breach[0]], breach[1]
            self._separation_event(v.agent_id, j, d)
            return "separation", (f"{d:.2f} m from agent {j}, closer than the separation distance "
                                  f"{self.env.separation:g} m")
        if len(w.sent) == w.sent.maxlen and s.tracking_tolerance > 0:  # after TRACKING_LAG of the mission
            vx, vy, vz = vel.tolist()
            w.errors.append(min(math.sqrt((vx - cx) ** 2 + (vy - cy) ** 2 + (vz - cz) ** 2) for cx, cy, cz in w.sent))
            if len(w.errors) == w.errors.maxlen:
                mean = sum(w.errors) / len(w.errors)
                self.summary.tracking_max = max(self.summary.tracking_max, mean)
                if mean > s.tracking_tolerance:
                    return "not_following", (f"not following its setpoints: velocity off by {mean:.2f} m/s on "
                                             f"average over {s.tracking_window:g} s (tracking_tolerance "
                                             f"{s.tracking_tolerance:g} m/s)")
        return None

    def _others(self, v: Vehicle) -> tuple[list[int], np.ndarray]:
        """The agent ids and world positions, shape=(k, 3) [m], of every other vehicle with a position that is
        not on the ground (active or not: a held or lost vehicle is still in the air where it was last seen)."""
        ids, rows = [], []
        for o in self.vehicles:
            if o is v or o.tel.landed_state == LANDED_ON_GROUND:
                continue
            world = o.world()
            if world is not None:
                ids.append(o.agent_id)
                rows.append(world[0])
        return ids, np.array(rows, dtype=float).reshape(-1, 3)

    def _separation_event(self, aid: int, other: int, distance: float, closing: float | None = None) -> None:
        """A `separation_hold` event: both agents, their distance [m], the closing speed commanded [m/s] (None:
        found closer than the separation distance)."""
        how = "closer than" if closing is None else f"commanded toward it at {closing:.2f} m/s, within the band of"
        self.summary.separation_holds += 1
        self.events("separation_hold", f"agent {aid}: {distance:.2f} m from agent {other}, {how} the separation "
                    f"distance {self.env.separation:g} m: held", agent=aid, other=other, distance=round(distance, 4),
                    closing=None if closing is None else round(closing, 4), separation=self.env.separation)

    def _check(self, t: float, now: float) -> None:
        for v in self.vehicles:
            w = self.watch[v.agent_id]
            if v.active:
                verdict = self._verdict(v, w, now)
                if verdict is not None:
                    self.lose(v, *verdict, t=t, now=now)
            elif (not w.back and w.lost_heartbeat is not None and v.tel.heartbeat_t is not None
                  and v.tel.heartbeat_t > w.lost_heartbeat + EPS and v.heartbeat_age(now) < LINK_BACK_AGE):
                w.back = True
                self.events("link_back", f"agent {v.agent_id}: link back, not re-admitted (held until the "
                            "operator's next run; landed at the end)", agent=v.agent_id)

    def lose(self, v: Vehicle, reason: str, why: str, *, t: float, now: float) -> None:
        """Vehicle v is out of the formation for the rest of the run; its neighbours hear it inactive; what
        happens to it depends on the reason (`ACTIONS`)."""
        v.active = False
        aid, sm, w = v.agent_id, self.summary, self.watch[v.agent_id]
        sm.inactive[aid] = f"t = {t:.2f} s: {why}"
        sm.inactive_kind[aid] = reason
        action = "none" if self.shadow else ACTIONS.get(reason, "none")
        if reason == "link":
            w.lost_heartbeat = v.tel.heartbeat_t
        self.events("vehicle_lost", f"agent {aid} (system {v.sysid}) inactive: {why}"
                    + ("; holding it" if action == "hold" else ""), agent=aid, reason=reason, action=action)
        world = v.world()
        if world is not None:
            p, vel = world
            self.bus.put(agent_state_key(self.m.name, aid), encode(AgentState(
                aid, t, (float(p[0]), float(p[1]), float(p[2])), (float(vel[0]), float(vel[1]), float(vel[2])),
                self.focal[aid], active=False)))
        if action == "hold":
            w.hold = True
            self._hold(v, w, now)

    def _hold(self, v: Vehicle, w: Watch, now: float) -> None:
        """One step of holding v (AUTO.LOITER): sent without waiting, re-sent after command_timeout, up to
        command_retries times, confirmed by its HEARTBEAT's mode."""
        s = self.settings
        if w.held or w.hold_failed:
            return
        if v.tel.mode is Px4Mode.AUTO_LOITER:
            w.held = True
            self.events("held", f"agent {v.agent_id}: holding (AUTO.LOITER)", agent=v.agent_id)
            return
        if now < w.hold_next:
            return
        if w.hold_tries >= s.command_retries:
            w.hold_failed = True
            mode = v.tel.mode.label if v.tel.mode else str(v.tel.custom_mode)
            self.events("hold_failed", f"agent {v.agent_id}: not in AUTO.LOITER after {w.hold_tries} attempts "
                        f"(mode {mode}); landed with the others at the end", agent=v.agent_id)
            return
        v.send_command(MavCmd.DO_SET_MODE, set_mode_params(Px4Mode.AUTO_LOITER), confirmation=min(w.hold_tries, 255))
        w.hold_tries += 1
        w.hold_next = now + s.command_timeout

    # --- the operator ------------------------------------------------------------------------------------
    def _operator_command(self, cmd: OperatorCommand, t: float, now: float) -> None:
        say = self.events
        if cmd.verb == "help":
            say("operator", HELP)
        elif cmd.verb == "invalid":
            say("operator", cmd.text)
        elif cmd.verb == "status":
            for v in self.vehicles:
                w, aid = self.watch[v.agent_id], v.agent_id
                state = ("active" if v.active else "being re-admitted" if w.admitting else
                         f"inactive ({self.summary.inactive.get(aid, '')})")
                say("operator", f"agent {aid} (system {v.sysid}): {state}", agent=aid)
        elif cmd.verb == "admit":
            found = next((x for x in self.vehicles if x.agent_id == cmd.agent), None)
            why = self._admit_refusal(found, now)
            if why is not None or found is None:
                say("operator", f"admit {cmd.agent}: refused: {why}", agent=cmd.agent)
                return
            v = found
            w = self.watch[v.agent_id]
            w.admitting, w.admit_steps, w.admit_tries, w.admit_next = True, 0, 0, 0.0
            w.hold = False  # a hold still being sent would fight the OFFBOARD request
            say("operator", f"admit {v.agent_id}: re-admitting at t = {t:.2f} s: hold setpoints, then OFFBOARD",
                agent=v.agent_id)

    def _admit_refusal(self, v: Vehicle | None, now: float) -> str | None:
        """Why vehicle v cannot be re-admitted now (None: it can)."""
        if v is None:
            return f"no such agent (the agents are {', '.join(map(str, self.ids))})"
        if self.shadow:
            return "shadow mode sends nothing"
        if v.active:
            return "it is active"
        if self.watch[v.agent_id].admitting:
            return "it is being re-admitted"
        return self._unfit(v, now)

    def _unfit(self, v: Vehicle, now: float) -> str | None:
        """Why inactive vehicle v may not fly in the formation again now (None: it may)."""
        tel, s = v.tel, self.settings
        if self.summary.inactive_kind.get(v.agent_id) == "disarmed" or not tel.armed:
            return "it is disarmed: land it and start a new run"
        if tel.landed_state == LANDED_ON_GROUND:
            return "it is on the ground"
        if v.heartbeat_age(now) > s.link_timeout:
            return f"no HEARTBEAT for {v.heartbeat_age(now):.1f} s"
        if tel.local_t is None or now - tel.local_t > s.position_timeout:
            return "no fresh LOCAL_POSITION_NED"
        world = v.world()
        why = None if world is None else check_state(world[0], self.env)
        if world is None or why is not None:
            return f"outside the envelope: {why}"
        ids, others = self._others(v) if self.env.separation > 0 else ([], None)
        breach = separation_breach(world[0], others, self.env)
        if breach is not None:
            return (f"{breach[1]:.2f} m from agent {ids[breach[0]]}, closer than the separation distance "
                    f"{self.env.separation:g} m")
        return None

    def _admissions(self, t: float, now: float) -> None:
        """One step of every re-admission under way: hold setpoints, then OFFBOARD, then active."""
        s = self.settings
        for v in self.vehicles:
            w, aid = self.watch[v.agent_id], v.agent_id
            if not w.admitting:
                continue
            why = self._unfit(v, now)
            if why is not None:
                w.admitting = False
                self.events("admit_failed", f"agent {aid}: re-admission abandoned: {why}", agent=aid)
                continue
            if v.tel.mode is Px4Mode.OFFBOARD and w.admit_steps * self.m.dt >= ADMIT_STREAM:
                self._readmit(v, t, now)
                continue
            v.send_velocity(np.zeros(3), int(now * 1000))
            w.admit_steps += 1
            if w.admit_steps * self.m.dt < ADMIT_STREAM or now < w.admit_next:
                continue
            if w.admit_tries >= s.command_retries:
                w.admitting = False
                mode = v.tel.mode.label if v.tel.mode else str(v.tel.custom_mode)
                self.events("admit_failed", f"agent {aid}: not in OFFBOARD after {w.admit_tries} requests (mode "
                            f"{mode}); still inactive", agent=aid)
                continue
            v.send_command(MavCmd.DO_SET_MODE, set_mode_params(Px4Mode.OFFBOARD), confirmation=min(w.admit_tries, 255))
            w.admit_tries += 1
            w.admit_next = now + s.command_timeout

    def _readmit(self, v: Vehicle, t: float, now: float) -> None:
        aid, sm = v.agent_id, self.summary
        old = self.watch[aid]
        fresh = Watch(old.errors.maxlen or 1, old.sent.maxlen or 1)
        fresh.last_setpoint = now
        self.watch[aid] = fresh
        kind = sm.inactive_kind.pop(aid, None)
        sm.inactive[aid] = f"{sm.inactive.get(aid, '')}; re-admitted by the operator at t = {t:.2f} s"
        sm.readmitted.append(aid)
        if v.tel.camera_focal is not None:
            self.focal[aid] = float(v.tel.camera_focal)
        for c in self.controllers:
            if c.id == aid:
                c.reset_memory()
        v.active = True
        self.events("readmitted", f"agent {aid} (system {v.sysid}) re-admitted by the operator at t = {t:.2f} s "
                    f"(it was {kind}); its controller flies it from where it is", agent=aid, was=kind)

    def _holds(self, now: float) -> None:
        for v in self.vehicles:
            w = self.watch[v.agent_id]
            if w.hold:
                self._hold(v, w, now)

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
            px, py, pz = pos.tolist()
            vx, vy, vz = vel.tolist()
            # plain ints and floats, as decode_agent_state returns them: the in-process controllers get it as is
            state = AgentState(int(v.agent_id), float(t), (px, py, pz), (vx, vy, vz), float(self.focal[v.agent_id]))
            self.bus.put(agent_state_key(m.name, v.agent_id), encode(state), known=(decode_agent_state, state))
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
        order = {j: k for k, j in enumerate(rows)}
        table = np.array(list(rows.values())).reshape(-1, 4)  # the first state heard of each agent
        same = all(np.array_equal(table[[order[j] for j in nbr_ids.tolist()]], nbr_states)
                   for _, (_, nbr_ids, nbr_states) in gathered)
        if not same:  # the controllers heard different states: each computes its own
            cache = FieldCache(grid, model)
            for c, g in gathered:
                c.perceive_step(t, cache, gathered=g)
            return
        lists = [np.zeros(0, dtype=np.int64) for _ in rows]
        for c, (p, nbr_ids, nbr_states) in gathered:
            near = reaching(p, nbr_states, model.r)
            lists[order[c.id]] = np.array([order[j] for j in nbr_ids[near].tolist()], dtype=np.int64)
        local = team_local_coverage(table, lists, grid, model)
        for c, g in gathered:
            c.perceive_step(t, gathered=g, coverage=local[order[c.id]])

    # --- the vehicles ------------------------------------------------------------------------------------
    def _send(self, t: float, now: float, cmds: dict[int, AgentCommand]):
        """Each active vehicle's command, through the envelope, as a velocity setpoint and a zoom command.
        Returns grad, u_nom, u (n, 4; u as sent), zeros for agents without a command, and the least
        barrier value of each command."""
        n, sm = len(self.vehicles), self.summary
        grad, u_nom, u = np.zeros((n, 4)), np.zeros((n, 4)), np.zeros((n, 4))
        h_all = []
        for a, v in enumerate(self.vehicles):
            if not v.active:
                continue
            aid = v.agent_id
            c = cmds.get(aid)
            if c is None:
                sm.missing_commands += 1
                self.events("no_command", f"agent {aid}: no command for t = {t:.2f} s; no setpoint sent", agent=aid)
                continue
            w = v.world()
            ids, others = self._others(v) if self.env.separation > 0 else ([], None)
            out = clamp_command(c.u, self.focal[aid], self.env, None if w is None else w[0], others)
            if out is None:
                self.inbox.refused += 1
                self.events("command_refused", f"agent {aid}: command for t = {t:.2f} s not finite; no setpoint "
                            "sent", agent=aid)
                continue
            if out.notes:
                sm.setpoints_clamped += 1
                self.events("setpoint_clamped", f"agent {aid}: command for t = {t:.2f} s clamped: "
                            + "; ".join(out.notes) + f" ({sm.setpoints_clamped} so far)", agent=aid,
                            u=list(c.u), sent=out.u.tolist())
            self._brake_transition(aid, t, out.braked)
            if out.separation is not None and not self.shadow:
                # Commanded to close on another vehicle within the separation band: stopped (a zero setpoint at
                # once) and held (AUTO.LOITER), whatever its controller says next.
                j, cut = ids[out.separation.other], out.separation
                v.send_setpoint(np.zeros(3), int(now * 1000), self.focal[aid])
                self.watch[aid].last_setpoint = now
                self._separation_event(aid, j, cut.distance, cut.closing)
                self.lose(v, "separation", f"commanded toward agent {j} at {cut.closing:.2f} m/s {cut.distance:.2f} m "
                          f"from it (separation {self.env.separation:g} m)", t=t, now=now)
                grad[a], u_nom[a] = c.grad, c.u_nom
                continue
            if not self.shadow:
                v.send_setpoint(out.velocity, int(now * 1000), out.focal)
                watch = self.watch[aid]
                watch.last_setpoint = now
                watch.sent.append(tuple(out.velocity.tolist()))
                self.focal[aid] = out.focal
            sm.latency_ms.append((time.monotonic() - v.tel.local_wall) * 1e3)
            grad[a], u_nom[a], u[a] = c.grad, c.u_nom, out.u
            if c.h_min is not None:
                h_all.append(c.h_min)
            if c.status != "solved":
                sm.qp_fallbacks += 1
        return grad, u_nom, u, h_all

    def _brake_transition(self, aid: int, t: float, braked: tuple[str, ...]) -> None:
        """An `envelope_brake` event when the brake starts (or stops) changing an agent's commands: a kind of
        its own, so that the clamps' rate limit (one flooding controller clamped at every step) never hides
        that the vehicle was braked at the geofence or the altitude range."""
        w = self.watch[aid]
        if bool(braked) == w.braking:
            return
        w.braking = bool(braked)
        if braked:
            self.summary.brakes += 1
            self.events("envelope_brake", f"agent {aid}: braked at t = {t:.2f} s: " + "; ".join(braked), agent=aid,
                        engaged=True)
        else:
            self.events("envelope_brake", f"agent {aid}: brake released at t = {t:.2f} s", agent=aid, engaged=False)

    def _evaluate(self, k: int, t: float, active: np.ndarray, grad: np.ndarray, u_nom: np.ndarray, u: np.ndarray,
                  h_all: list[float]) -> None:
        """The team's coverage cost and holes on the active agents' newest states: the log line, the summary."""
        act = self.states[active]
        cost, holes = step_metrics(act, self.grid, self.cfg, self.m.polygon)
        h_min = min(h_all) if h_all else None
        self.events.log_step(t, self.ids, self.states, active, grad, u_nom, u, cost.H, cost.H_C, cost.H_O, holes,
                             h_min)
        self.H0 = cost.H if self.H0 is None else self.H0
        sm = self.summary
        sm.steps, sm.duration, sm.H_initial, sm.H_final = k + 1, t, self.H0, cost.H
        sm.steps_with_holes += int(holes > 0)
        if h_min is not None:
            sm.h_min = h_min if sm.h_min is None else min(sm.h_min, h_min)
