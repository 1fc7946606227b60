"""The MAVLink flight procedure of a team, before and after the coverage mission.

connect (HEARTBEAT, health, position, camera, stream rates) -> arm -> take off to the start altitude ->
approach (OFFBOARD after streaming setpoints, then fly to the start positions and focal lengths) ->
... the mission (`step`) ... -> land (hold, land, wait until landed). Every wait polls the links on the
run's clock and honours the stop request, except the landing's.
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
    """Who the landing phase saw on the ground, and who it could not land (lost links included)."""

    landed: list[int] = field(default_factory=list)
    not_landed: list[int] = field(default_factory=list)


class Flight:
    """The flight procedure on `links`; each method is one phase and raises LinkError naming the vehicle
    that does not answer or refuses (Interrupted when a stop is requested)."""

    def __init__(self, m: Mission, settings: RunSettings, links: Links, clock, events: RunEvents, stop: StopRequest):
        self.m, self.settings, self.links, self.clock = m, settings, links, clock
        self.events, self.stop = events, stop

    # --- waiting and commanding -------------------------------------------------------------------------
    def _poll(self) -> None:
        self.links.poll(self.clock.now())

    def _wait_until(self, pred, timeout: float, step: float = 0.05) -> bool:
        end = self.clock.now() + timeout
        while True:
            self._poll()
            if pred():
                return True
            self.stop.check()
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
        self.events(what.replace(" ", "_"), f"{what}: accepted by {len(vehicles)} vehicle(s)")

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
    def land(self) -> Landing:
        """Hold, then land, every vehicle still reachable; wait until they report landed."""
        s = self.settings
        out = Landing()
        now = self.clock.now()
        vs = [v for v in self.links.vehicles if v.heartbeat_age(now) <= s.link_timeout and v.tel.armed]
        gone = [v for v in self.links.vehicles if v.heartbeat_age(now) > s.link_timeout and v.tel.heartbeat_t]
        for v in gone:
            self.events("not_landed", f"agent {v.agent_id}: link lost, cannot command a landing (its own failsafe "
                        "acts)", agent=v.agent_id)
            out.not_landed.append(v.agent_id)
        if not vs:
            return out
        for what, cmd, params in (("hold", MavCmd.DO_SET_MODE, set_mode_params(Px4Mode.AUTO_LOITER)),
                                  ("land", MavCmd.NAV_LAND, (0, 0, 0, math.nan, math.nan, math.nan, math.nan))):
            try:
                self._command(vs, cmd, params, what)
            except LinkError as exc:
                self.events("land_error", str(exc))

        def landed(v: Vehicle) -> bool:
            return v.tel.landed_state == LANDED_ON_GROUND or not v.tel.armed

        with self.stop.suspended():  # the Ctrl-C that led here must not cut the landing short
            ok = self._wait_until(lambda: all(landed(v) for v in vs), s.land_timeout, step=self.m.dt)
        for v in vs:
            (out.landed if landed(v) else out.not_landed).append(v.agent_id)
        self.events("landed" if ok else "land_timeout",
                    f"landed: {out.landed}" + ("" if ok else f"; still flying: {out.not_landed}"))
        return out
