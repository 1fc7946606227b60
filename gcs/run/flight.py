"""The MAVLink flight procedure of a team, before and after the coverage mission.

connect (HEARTBEAT, health, position, camera, stream rates) -> arm -> take off to the start altitude ->
approach (OFFBOARD after streaming setpoints, then fly to the start positions and focal lengths) ->
... the mission (`step`) ... -> land (hold, land, wait until landed). Every wait polls the links on the
run's clock and honours the stop request (before every command too), except the landing's; every wait
before the mission also watches each heard vehicle's HEARTBEAT: a link silent for `[network]
link_timeout` is a LinkError ("link lost") at once, whatever the phase's own timeout. `Armed` records
which vehicles this run armed and sent off the ground, so that a stop at any phase lands (in the air)
or releases (disarms, still on the ground) exactly those.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from pymavlink.dialects.v20 import common as mav

from gcs.mission import Mission
from protocol.links import parse_link
from protocol.mavlink import MavCmd, MavResult, interval_us
from protocol.px4 import Px4Mode, set_mode_params

from .budget import fit_rates, supervisor_rates
from .events import RunEvents, StopRequest
from .link import LANDED_ON_GROUND, LinkError, Links, Vehicle, command_all
from .settings import RunSettings

ARM = (1,)  # MAV_CMD_COMPONENT_ARM_DISARM param1: 1 arms, 0 disarms
APPROACH_GAIN = 1.0  # [1/s] position error -> velocity on the way to the start
AT_REST = 0.1  # [m/s] a vehicle slower than this is at its start
ALTITUDE_MARGIN = 0.3  # [m] take-off is done this close below the start altitude


@dataclass
class Landing:
    """What the landing phase did, per agent: landed (on the ground at the end; `released` among them:
    disarmed on the ground, never sent off it), not_landed (still flying after `land_timeout`), lost
    (its link dead: it cannot be commanded)."""

    landed: list[int] = field(default_factory=list)
    not_landed: list[int] = field(default_factory=list)
    lost: list[int] = field(default_factory=list)
    released: list[int] = field(default_factory=list)


@dataclass
class Armed:
    """Which agents were armed during the run (their arm command accepted, or armed in a HEARTBEAT we
    read), and which this run sent off the ground (their take-off command accepted)."""

    acked: set[int] = field(default_factory=set)
    seen: set[int] = field(default_factory=set)  # armed in a HEARTBEAT read by the flight procedure
    took_off: set[int] = field(default_factory=set)

    def ever(self, agent: int) -> bool:
        return agent in self.acked or agent in self.seen

    def note(self, vehicles: list[Vehicle]) -> None:
        for v in vehicles:
            if v.tel.armed:
                self.seen.add(v.agent_id)


class Flight:
    """The flight procedure on `links`; each method is one phase and raises LinkError naming the vehicle
    that does not answer or refuses (Interrupted when a stop is requested)."""

    def __init__(self, m: Mission, settings: RunSettings, links: Links, clock, events: RunEvents, stop: StopRequest,
                 armed: Armed | None = None):
        self.m, self.settings, self.links, self.clock = m, settings, links, clock
        self.events, self.stop = events, stop
        self.armed = Armed() if armed is None else armed

    # --- waiting and commanding -------------------------------------------------------------------------
    def _poll(self) -> None:
        self.links.poll(self.clock.now())
        self.armed.note(self.links.vehicles)

    def _silent(self, v: Vehicle, now: float) -> bool:
        """Heard once, and no HEARTBEAT since for longer than the link timeout."""
        return v.tel.heartbeat_t is not None and v.heartbeat_age(now) > self.settings.link_timeout

    def _check_links(self) -> None:
        """LinkError for the first heard vehicle whose HEARTBEAT stopped for the link timeout."""
        now = self.clock.now()
        for v in self.links.vehicles:
            if self._silent(v, now):
                raise LinkError(f"agent {v.agent_id} (system {v.sysid} on {v.url}): link lost (no HEARTBEAT for "
                                f"{v.heartbeat_age(now):.1f} s, [network] link_timeout = "
                                f"{self.settings.link_timeout} s) during {self.events.phase}")

    def _wait_until(self, pred, timeout: float, step: float = 0.05, watch_links: bool = True) -> bool:
        end = self.clock.now() + timeout
        while True:
            self._poll()
            if pred():
                return True
            self.stop.check()
            if watch_links:
                self._check_links()
            if self.clock.now() >= end:
                return False
            self.clock.wait(step)

    def _command(self, vehicles: list[Vehicle], cmd: int, params, what: str, compid: int | None = None,
                 accept=(MavResult.ACCEPTED,)) -> dict[int, int | None]:
        """Send and wait for the acks; a stop request is honoured before anything is sent. Returns
        sysid -> MAV_RESULT after raising LinkError if any vehicle did not accept."""
        s = self.settings
        self.stop.check()
        res = command_all(self.links, self.clock, vehicles, cmd, params, compid=compid, timeout=s.command_timeout,
                          retries=s.command_retries, accept=accept)
        self.armed.note(self.links.vehicles)
        if cmd == MavCmd.COMPONENT_ARM_DISARM and tuple(params) == ARM:
            self.armed.acked.update(v.agent_id for v in vehicles if res[v.sysid] in accept)
        elif cmd == MavCmd.NAV_TAKEOFF:
            self.armed.took_off.update(v.agent_id for v in vehicles if res[v.sysid] in accept)
        bad = {sysid: r for sysid, r in res.items() if r not in accept}
        if bad:
            names = ", ".join(f"system {k}: " + ("no COMMAND_ACK" if r is None else MavResult(r).name)
                              for k, r in bad.items())
            raise LinkError(f"{what} failed after {s.command_retries} attempts ({names})")
        self.events(what.replace(" ", "_"), f"{what}: accepted by {len(vehicles)} vehicle(s)")
        return res

    # --- before the mission -----------------------------------------------------------------------------
    def connect(self, shadow: bool = False) -> None:
        """Every vehicle heard (HEARTBEAT, health, position), its world origin fixed, its camera known and
        its streams at our rates. `shadow`: listen only: nothing is requested (the camera and the rates
        are what the vehicle sends of itself)."""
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
            self.events("connected", f"agent {v.agent_id}: system {v.sysid} on {v.url}, mode "
                        f"{v.tel.mode.label if v.tel.mode else v.tel.custom_mode}", agent=v.agent_id,
                        sysid=v.sysid, link=v.url, world=v.world()[0].tolist())
        if shadow:
            return
        self._command(vs, MavCmd.REQUEST_MESSAGE, (mav.MAVLINK_MSG_ID_CAMERA_INFORMATION,),
                      "camera information request", compid=s.camera_compid)
        if not self._wait_until(lambda: all(v.tel.camera_info for v in vs), s.command_timeout * s.command_retries):
            missing = [v.agent_id for v in vs if not v.tel.camera_info]
            raise LinkError(f"agents {missing}: no CAMERA_INFORMATION from camera component {s.camera_compid}")
        self._set_stream_rates(vs)
        for v in vs:
            w, h = v.tel.sensor_size
            r_cam = math.hypot(w, h) / 2
            if abs(r_cam - self.m.sensing.r) > 0.05 * self.m.sensing.r:
                self.events("camera_mismatch", f"agent {v.agent_id}: camera half diagonal {r_cam:.2f} mm, mission "
                            f"sensing.r = {self.m.sensing.r} mm", agent=v.agent_id)

    # Streams the supervisor reads at what it needs them (`budget.supervisor_rates`: positions at least
    # twice per control period, the rest slowly; PX4's defaults on an offboard link are far higher and
    # every message costs a parse), lowered on a link that cannot carry them (`budget.fit_rates`).
    def _stream_rates(self, rates: dict[str, float] | None = None) -> dict[int, float]:
        named = supervisor_rates(self.m) if rates is None else rates
        return {getattr(mav, f"MAVLINK_MSG_ID_{name}"): hz for name, hz in named.items()}

    def _fitted_rates(self, vs: list[Vehicle]) -> dict[int, dict[str, float]]:
        """sysid -> the rates its physical link carries (a radio shared by several vehicles is one link)."""
        links = [(v.agent_id, parse_link(v.url)) for v in vs]
        by_agent = {v.agent_id: v.sysid for v in vs}
        out: dict[int, dict[str, float]] = {}
        for fit in fit_rates(self.m, signed=self.links.signed, links=links):
            agents = ", ".join(map(str, fit.before.agents))
            if fit.changed or not fit.ok:
                self.events("link_budget", f"agents {agents} on {fit.before.link}: {fit.before.need:.0f} B/s needed "
                            f"at the supervisor's rates, {fit.before.usable:.0f} usable; "
                            + (f"requesting {'; '.join(fit.changes)} ({fit.after.need:.0f} B/s)" if fit.ok else
                               f"it cannot carry the mission even at the floors: {fit.why}; {fit.advice} (flying at "
                               "the floors: expect lost setpoints; `gcs check` fails this link)"),
                            agents=list(fit.before.agents), need=fit.before.need, usable=fit.before.usable,
                            rates=fit.rates, ok=fit.ok)
            for a in fit.before.agents:
                out[by_agent[a]] = fit.rates
        return out

    def _set_stream_rates(self, vs: list[Vehicle]) -> None:
        s = self.settings
        fitted = self._fitted_rates(vs)
        groups: dict[tuple[tuple[str, float], ...], list[Vehicle]] = {}
        for v in vs:
            groups.setdefault(tuple(sorted(fitted[v.sysid].items())), []).append(v)
        for rates, members in groups.items():
            for msg_id, hz in self._stream_rates(dict(rates)).items():
                res = command_all(self.links, self.clock, members, MavCmd.SET_MESSAGE_INTERVAL,
                                  (msg_id, interval_us(hz)), timeout=s.command_timeout,
                                  retries=s.command_retries)
                refused = [k for k, r in res.items() if r != MavResult.ACCEPTED]
                if refused:  # not fatal: the vehicle keeps its own rate
                    self.events("stream_rate", f"message {msg_id} at {hz:g} Hz not accepted by systems {refused}")

    def arm(self) -> None:
        self._command(self.links.vehicles, MavCmd.COMPONENT_ARM_DISARM, ARM, "arm")

    def take_off(self) -> None:
        s, vs, m = self.settings, self.links.vehicles, self.m
        for v, a in zip(vs, m.agents, strict=True):
            alt = s.origin.alt_m + a.position[2]
            self._command([v], MavCmd.NAV_TAKEOFF, (0, 0, 0, math.nan, math.nan, math.nan, alt),
                          f"takeoff agent {a.id}")

        def up() -> bool:
            for v, a in zip(vs, m.agents, strict=True):
                w = v.world()
                if w is None or w[0][2] < a.position[2] - ALTITUDE_MARGIN or v.tel.mode is Px4Mode.AUTO_TAKEOFF:
                    return False
            return True

        if not self._wait_until(up, s.takeoff_timeout, step=m.dt):
            low = [a.id for v, a in zip(vs, m.agents, strict=True)
                   if not (v.world() and v.world()[0][2] >= a.position[2] - ALTITUDE_MARGIN)]
            raise LinkError(f"agents {low} did not reach their start altitude within {s.takeoff_timeout} s")
        self.events("takeoff_done", f"{len(vs)} vehicle(s) at their start altitude")

    def approach(self) -> dict[int, float]:
        """OFFBOARD (after streaming setpoints), then fly to the start positions and focal lengths.
        Returns each agent's commanded focal length, where the mission's zoom commands start from."""
        s, vs, m = self.settings, self.links.vehicles, self.m
        starts = m.initial_states()

        def stream() -> list[float]:
            errs = []
            for v, p in zip(vs, starts, strict=True):
                pos, vel = v.world()
                e = p[:3] - pos
                u = APPROACH_GAIN * e
                h = math.hypot(u[0], u[1])
                if h > m.limits.speed:
                    u[:2] *= m.limits.speed / h
                u[2] = float(np.clip(u[2], -m.limits.climb, m.limits.climb))
                v.send_velocity(u)
                v.send_zoom(p[3])
                f = v.tel.camera_focal if v.tel.camera_focal is not None else math.inf
                errs.append(max(float(np.linalg.norm(e)) / s.start_tolerance, float(np.linalg.norm(vel)) / AT_REST,
                                abs(f - p[3]) / s.focal_tolerance))
            return errs

        for _ in range(max(3, int(math.ceil(0.3 / m.dt)))):
            self._poll()
            self.stop.check()
            self._check_links()
            stream()
            self.clock.wait(m.dt)
        # OFFBOARD needs setpoints streaming while the command is handled: keep streaming while waiting.
        for _ in range(s.command_retries):
            todo = [v for v in vs if v.tel.mode is not Px4Mode.OFFBOARD]
            if not todo:
                break
            for v in todo:
                v.send_command(MavCmd.DO_SET_MODE, set_mode_params(Px4Mode.OFFBOARD))
            for _ in range(max(2, int(math.ceil(s.command_timeout / m.dt)))):
                self.clock.wait(m.dt)
                self._poll()
                self.stop.check()
                self._check_links()
                stream()
                if all(v.tel.mode is Px4Mode.OFFBOARD for v in vs):
                    break
        todo = [v.agent_id for v in vs if v.tel.mode is not Px4Mode.OFFBOARD]
        if todo:
            raise LinkError(f"agents {todo} did not switch to OFFBOARD after {s.command_retries} attempts")
        self.events("offboard", f"{len(vs)} vehicle(s) in OFFBOARD")
        end = self.clock.now() + s.takeoff_timeout
        while True:
            self._poll()
            self.stop.check()
            self._check_links()
            errs = stream()
            if max(errs) <= 1.0:
                break
            if self.clock.now() >= end:
                far = [a.id for a, e in zip(m.agents, errs, strict=True) if e > 1.0]
                raise LinkError(f"agents {far} did not reach their start position and focal length within "
                                f"{s.takeoff_timeout} s")
            self.clock.wait(m.dt)
        self.events("at_start", "every vehicle at its start position and focal length")
        return {v.agent_id: float(p[3]) for v, p in zip(vs, starts, strict=True)}

    # --- after the mission ------------------------------------------------------------------------------
    def to_land(self) -> list[Vehicle]:
        """The vehicles a landing must command: reachable, and armed (by us: its arm accepted, even if no
        HEARTBEAT has said so yet; or by anyone: an armed vehicle is never left to itself)."""
        now = self.clock.now()
        return [v for v in self.links.vehicles if not self._silent(v, now) and v.tel.heartbeat_t is not None
                and (v.tel.armed or (v.agent_id in self.armed.acked and v.agent_id not in self.armed.seen))]

    def land(self) -> Landing:
        """Release (disarm) every armed vehicle we never sent off the ground; hold, then land, every other
        one still reachable; wait until they report landed (or their link is lost). A stop request (the
        Ctrl-C that led here, or a second one) does not cut it short."""
        with self.stop.suspended():
            out = self._land()
        if self.stop.late is not None:  # honoured: the landing it asks for was under way, and went on
            self.events("interrupted", f"{self.stop.late} during the landing: the landing went on to its end",
                        signal=self.stop.late, clock=self.clock.now())
        return out

    def _land(self) -> Landing:
        s = self.settings
        out = Landing()
        now = self.clock.now()
        vs = self.to_land()
        for v in self.links.vehicles:
            if self._silent(v, now) and self.armed.ever(v.agent_id):
                self.events("lost", f"agent {v.agent_id}: link lost (no HEARTBEAT for {v.heartbeat_age(now):.1f} s), "
                            "cannot command a landing (its own failsafe acts)", agent=v.agent_id)
                out.lost.append(v.agent_id)
        if not vs:
            return out
        ground = [v for v in vs if v.agent_id not in self.armed.took_off and v.tel.landed_state == LANDED_ON_GROUND]
        air = [v for v in vs if v not in ground]
        if ground:
            try:
                self._command(ground, MavCmd.COMPONENT_ARM_DISARM, (0,), "release")
            except LinkError as exc:
                self.events("land_error", str(exc))
        for what, cmd, params in (("hold", MavCmd.DO_SET_MODE, set_mode_params(Px4Mode.AUTO_LOITER)),
                                  ("land", MavCmd.NAV_LAND, (0, 0, 0, math.nan, math.nan, math.nan, math.nan))):
            if not air:
                break
            try:
                self._command(air, cmd, params, what)
            except LinkError as exc:
                self.events("land_error", str(exc))

        def landed(v: Vehicle) -> bool:
            return v.tel.landed_state == LANDED_ON_GROUND or not v.tel.armed

        def done() -> bool:
            t = self.clock.now()
            return all(landed(v) or self._silent(v, t) for v in vs)

        ok = self._wait_until(done, s.land_timeout, step=self.m.dt, watch_links=False)
        now = self.clock.now()
        for v in vs:
            if landed(v):
                out.landed.append(v.agent_id)
                if v in ground:
                    out.released.append(v.agent_id)
            elif self._silent(v, now):
                self.events("lost", f"agent {v.agent_id}: link lost during the landing (no HEARTBEAT for "
                            f"{v.heartbeat_age(now):.1f} s)", agent=v.agent_id)
                out.lost.append(v.agent_id)
            else:
                out.not_landed.append(v.agent_id)
        self.events("landed" if ok and not out.not_landed else "land_timeout",
                    f"landed: {out.landed}" + (f" (released on the ground: {out.released})" if out.released else "")
                    + (f"; link lost: {out.lost}" if out.lost else "")
                    + (f"; still flying: {out.not_landed}" if out.not_landed else ""))
        return out
