"""`gcs check MISSION`: the pre-flight check of a real team, without arming.

It connects to every vehicle of the mission as `gcs run` would (the same links, the same GCS heartbeat,
the same signing keys) and judges, per vehicle, what the mission relies on, then prints one table with
what to change (the exact `param set NAME VALUE` line, a PX4 shell / QGroundControl MAVLink console /
MAVProxy command, or the mission key). Nothing that moves a vehicle is sent: no arm, no mode, no setpoint.
What it does send: PARAM_REQUEST_READ, MAV_CMD_REQUEST_MESSAGE (CAMERA_INFORMATION, HOME_POSITION),
TIMESYNC, MAV_CMD_SET_MESSAGE_INTERVAL with the rates `gcs run` requests, and MAV_CMD_SET_CAMERA_ZOOM (the
focal-length probe; the lens ends where it started).

Rows (`pass`, `warn`: reported, not a failure unless --strict, `fail`):

    HEARTBEAT, SYS_STATUS       the vehicle answers; gyro, accel, mag, baro and GPS present and healthy
    LOCAL_POSITION_NED          arriving, finite, at >= 2/dt Hz once the supervisor's rates are requested
    GLOBAL_POSITION_INT         arriving (the world origin of every vehicle is fixed from it at connect)
    stream rates                MAV_CMD_SET_MESSAGE_INTERVAL accepted for the supervisor's streams
    COM_OF_LOSS_T               >= 2 dt (one step without a command must not trip it) and speed x T <= DRIFT_MAX_M
                                (the vehicle flies its last setpoint for T before its offboard-loss failsafe)
    COM_OBL_RC_ACT              4 Land or 5 Hold; Position / Altitude / Manual only with an RC receiver
                                reported (SYS_STATUS) and stick input on (COM_RC_IN_MODE != 4); 3 Return: warn
    NAV_DLL_ACT                 3 Land; 1 Hold, 2 Return: warn; 0 disabled, 5 Terminate, 6 Disarm: fail
    COM_DL_LOSS_T               3 .. 30 s (a few GCS heartbeats; not minutes of an unattended vehicle)
    COM_RC_IN_MODE              reported; warn when an RC receiver is there but stick input is disabled
    MIS_TAKEOFF_ALT             home + it within [z_min, z_max]; warn above the lowest start altitude
    GF_ACTION                   2 Hold, 3 Return, 5 Land; 0 None, 1 Warning: warn; 4 Terminate: fail
    GF_MAX_HOR_DIST / _VER_DIST beyond the mission: the farthest polygon vertex from home (z_max above
                                home) plus [vehicles] envelope_margin; 0 (off): warn
    CAMERA_INFORMATION          answered to MAV_CMD_REQUEST_MESSAGE by the camera component
    sensor                      the sensor's half diagonal within 5 % of sensing.r
    zoom                        CAMERA_CAP_FLAGS_HAS_BASIC_ZOOM, and MAV_CMD_SET_CAMERA_ZOOM type 3 (focal
                                length) accepted
    focal range                 the lens reaches limits.focal_min and focal_max (zoomed there and back,
                                read from CAMERA_FOV_STATUS or CAMERA_INFORMATION; off with --no-zoom-probe)
    TIMESYNC                    round trip [ms] (median of TIMESYNC_PINGS); warn above one control period
    link budget (per link)      gcs.run.budget at the supervisor's rates; a failing link gets the rates that
                                fit, or why none do and what would

A parameter the vehicle does not report (no PARAM_VALUE after `command_retries` requests) is a `warn`
row saying "not reported by the vehicle". Exit status (`CheckReport.exit_code`): 0 when nothing failed
(and with `strict` nothing warned), 1 otherwise; the CLI exits 2 for a bad mission.
"""

from __future__ import annotations

import math
import statistics
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import common as mav

from gcs.mission import Mission
from protocol.camera import LensRange
from protocol.geodesy import geodetic_to_enu
from protocol.mavlink import GCS_HEARTBEAT_PERIOD, MavCmd, MavResult, client_port, interval_us

from .budget import RateFit, fit_rates, mission_links, supervisor_rates
from .link import LinkError, Links, Vehicle, command_all, signing_keys_for
from .settings import RunSettings

__all__ = ["DRIFT_MAX_M", "FAIL", "NOT_REPORTED", "PARAMS", "PASS", "WARN", "CheckOptions", "CheckReport", "Row",
           "budget_rows", "group_rows", "judge_params", "judge_timesync", "run_check"]

PASS, WARN, FAIL = "pass", "warn", "fail"
NOT_REPORTED = "not reported by the vehicle"
PARAMS = ("COM_OF_LOSS_T", "COM_OBL_RC_ACT", "NAV_DLL_ACT", "COM_DL_LOSS_T", "COM_RC_IN_MODE", "MIS_TAKEOFF_ALT",
          "GF_ACTION", "GF_MAX_HOR_DIST", "GF_MAX_VER_DIST")
DRIFT_MAX_M = 1.0  # [m] how far a vehicle may fly on its last setpoint before its offboard-loss failsafe acts
DL_LOSS_RANGE = (3.0 * GCS_HEARTBEAT_PERIOD, 30.0)  # [s] COM_DL_LOSS_T
SENSOR_TOLERANCE = 0.05  # relative, sensor half diagonal against sensing.r (as gcs run's camera_mismatch)
TIMESYNC_PINGS = 5
RATE_WINDOW = 1.0  # [s wall] LOCAL_POSITION_NED counted over this after the rates are requested

OBL_ACT = {0: "Position mode", 1: "Altitude mode", 2: "Manual", 3: "Return", 4: "Land", 5: "Hold", 6: "Terminate",
           7: "Disarm"}
DLL_ACT = {0: "Disabled", 1: "Hold", 2: "Return", 3: "Land", 5: "Terminate", 6: "Disarm"}
RC_IN_MODE = {0: "RC only", 1: "Joystick only", 2: "RC and Joystick with fallback", 3: "RC or Joystick keep first",
              4: "Stick input disabled"}
GF_ACT = {0: "None", 1: "Warning", 2: "Hold", 3: "Return", 4: "Terminate", 5: "Land"}
INT_TYPES = {mav.MAV_PARAM_TYPE_UINT8, mav.MAV_PARAM_TYPE_INT8, mav.MAV_PARAM_TYPE_UINT16,
             mav.MAV_PARAM_TYPE_INT16, mav.MAV_PARAM_TYPE_UINT32, mav.MAV_PARAM_TYPE_INT32}


@dataclass(frozen=True)
class Row:
    """One line of the check: `who` (agent id, link or 'team'), the item, what the vehicle reports, what the
    mission needs, the result and what to change."""

    who: str
    item: str
    value: str
    need: str
    status: str
    fix: str = ""


@dataclass
class CheckReport:
    mission: str
    rows: list[Row] = field(default_factory=list)
    strict: bool = False

    @property
    def failed(self) -> list[Row]:
        return [r for r in self.rows if r.status == FAIL]

    @property
    def warned(self) -> list[Row]:
        return [r for r in self.rows if r.status == WARN]

    @property
    def exit_code(self) -> int:
        return 1 if self.failed or (self.strict and self.warned) else 0


@dataclass(frozen=True)
class CheckOptions:
    zoom_probe: bool = True  # zoom every camera to focal_max, focal_min and back
    strict: bool = False  # warnings fail too
    connect_timeout: float | None = None  # default [vehicles] connect_timeout


# --- the judgments (pure) ---------------------------------------------------------------------------------
def _num(v: float) -> str:
    return f"{v:g}"


def _named(table: dict[int, str], v: float) -> str:
    return f"{int(v)} {table.get(int(v), '(unknown)')}"


def _round_down(x: float, step: float = 0.01) -> float:
    return math.floor(x / step + 1e-9) * step


def judge_params(m: Mission, s: RunSettings, p: dict[str, float | None], *, rc: bool,
                 home_enu: np.ndarray | None) -> list[tuple[str, str, str, str, str]]:
    """(item, value, need, status, fix) for each of PARAMS. p: name -> value (None: not reported); rc: an
    RC receiver is reported present and healthy; home_enu: the vehicle's home in the world frame [m] (None:
    unknown)."""
    out: list[tuple[str, str, str, str, str]] = []
    dt, lim = m.dt, m.limits

    def row(name: str, value: str, need: str, status: str, fix_value: float | str | None = None) -> None:
        fix = "" if fix_value is None else (fix_value if isinstance(fix_value, str) else
                                            f"param set {name} {_num(fix_value)}")
        out.append((name, value, need, status, fix))

    def val(name: str) -> float:
        v = p[name]
        assert v is not None
        return float(v)

    def missing(name: str, need: str) -> bool:
        if p.get(name) is None:
            row(name, NOT_REPORTED, need, WARN)
            return True
        return False

    # Offboard loss: the timeout and the action.
    lo, hi = 2 * dt, DRIFT_MAX_M / lim.speed
    need = f"{_num(lo)} .. {_num(hi)} s (>= 2 dt; limits.speed x T <= {_num(DRIFT_MAX_M)} m)"
    if not missing("COM_OF_LOSS_T", need):
        t = val("COM_OF_LOSS_T")
        if lo > hi:
            row("COM_OF_LOSS_T", f"{_num(t)} s", need, FAIL, "lower mission.dt or limits.speed: 2 dt > "
                f"{_num(DRIFT_MAX_M)} m / speed")
        elif lo <= t <= hi:
            row("COM_OF_LOSS_T", f"{_num(t)} s", need, PASS)
        else:
            why = "one step without a command trips it" if t < lo else \
                f"the vehicle flies its last setpoint {t * lim.speed:.3g} m before its failsafe"
            row("COM_OF_LOSS_T", f"{_num(t)} s: {why}", need, FAIL, max(lo, _round_down(min(1.0, hi))))
    rc_text = "an RC receiver is reported" if rc else "no RC receiver reported (or COM_RC_IN_MODE 4)"
    if not missing("COM_OBL_RC_ACT", "4 Land or 5 Hold"):
        a = int(val("COM_OBL_RC_ACT"))
        if a in (4, 5):
            row("COM_OBL_RC_ACT", _named(OBL_ACT, a), "4 Land or 5 Hold", PASS)
        elif a in (0, 1, 2):
            row("COM_OBL_RC_ACT", f"{_named(OBL_ACT, a)}: a pilot on RC takes over; {rc_text}",
                "4 Land or 5 Hold (a manual mode only with RC)", PASS if rc else FAIL, None if rc else 5)
        elif a == 3:
            row("COM_OBL_RC_ACT", f"{_named(OBL_ACT, a)}: the team climbs and flies home at once",
                "4 Land or 5 Hold", WARN, 5)
        else:
            row("COM_OBL_RC_ACT", f"{_named(OBL_ACT, a)}: motors stop in the air", "4 Land or 5 Hold", FAIL, 5)
    if not missing("NAV_DLL_ACT", "3 Land"):
        d = int(val("NAV_DLL_ACT"))
        if d == 3:
            row("NAV_DLL_ACT", _named(DLL_ACT, d), "3 Land", PASS)
        elif d in (1, 2):
            row("NAV_DLL_ACT", _named(DLL_ACT, d), "3 Land (1 Hold hovers until the battery failsafe)", WARN, 3)
        else:
            why = "nothing lands a held vehicle if the supervisor dies" if d == 0 else "motors stop in the air"
            row("NAV_DLL_ACT", f"{_named(DLL_ACT, d)}: {why}", "3 Land", FAIL, 3)
    lo_dl, hi_dl = DL_LOSS_RANGE
    need = f"{_num(lo_dl)} .. {_num(hi_dl)} s (GCS heartbeat every {_num(GCS_HEARTBEAT_PERIOD)} s)"
    if not missing("COM_DL_LOSS_T", need):
        t = val("COM_DL_LOSS_T")
        row("COM_DL_LOSS_T", f"{_num(t)} s", need, PASS if lo_dl <= t <= hi_dl else FAIL,
            None if lo_dl <= t <= hi_dl else 10)
    if not missing("COM_RC_IN_MODE", "any (informs COM_OBL_RC_ACT)"):
        r = int(val("COM_RC_IN_MODE"))
        if r == 4 and rc:
            row("COM_RC_IN_MODE", f"{_named(RC_IN_MODE, r)}, but an RC receiver is reported",
                "stick input on if a pilot stands by", WARN, 3)
        else:
            row("COM_RC_IN_MODE", _named(RC_IN_MODE, r), "any (informs COM_OBL_RC_ACT)", PASS)
    # Take-off altitude: above home, in the world frame against [z_min, z_max].
    home_z = float(home_enu[2]) if home_enu is not None else 0.0
    lowest = min(a.position[2] for a in m.agents)
    need = f"home + it within [{_num(lim.z_min)}, {_num(lim.z_max)}] m (home at {home_z:.2f} m)"
    if not missing("MIS_TAKEOFF_ALT", need):
        h = val("MIS_TAKEOFF_ALT")
        z = home_z + h
        suggest = round(min(max(lowest, lim.z_min), lim.z_max) - home_z, 1)
        if not lim.z_min <= z <= lim.z_max:
            row("MIS_TAKEOFF_ALT", f"{_num(h)} m (world z {z:.2f} m)", need, FAIL, suggest)
        elif z > lowest + 1e-9:
            row("MIS_TAKEOFF_ALT", f"{_num(h)} m: above the lowest start ({_num(lowest)} m), PX4 climbs to it "
                "first", need, WARN, suggest)
        else:
            row("MIS_TAKEOFF_ALT", f"{_num(h)} m", need, PASS)
    # Geofence: the vehicle's own fence must lie beyond the mission.
    if not missing("GF_ACTION", "2 Hold, 3 Return or 5 Land"):
        g = int(val("GF_ACTION"))
        status = PASS if g in (2, 3, 5) else FAIL if g == 4 else WARN
        why = {0: ": a breach does nothing", 1: ": a breach only warns", 4: ": a breach stops the motors"}.get(g, "")
        row("GF_ACTION", _named(GF_ACT, g) + why, "2 Hold, 3 Return or 5 Land", status, None if status == PASS else 2)
    margin = s.envelope_margin
    for name, reach, what in (
            ("GF_MAX_HOR_DIST", None if home_enu is None else
             float(np.max(np.linalg.norm(m.polygon - home_enu[:2], axis=1))), "the farthest polygon vertex"),
            ("GF_MAX_VER_DIST", lim.z_max - home_z, "z_max")):
        if reach is None:
            row(name, "home unknown", "beyond the mission", WARN)
            continue
        least = reach + margin
        need = f"> {least:.1f} m ({what} {reach:.1f} m from home + envelope_margin {_num(margin)} m)"
        if missing(name, f"beyond {what} from home + envelope_margin"):
            continue
        dist = val(name)
        if dist <= 0:
            row(name, f"{_num(dist)}: off", need, WARN, math.ceil(least + 1))
        elif dist <= least:
            row(name, f"{_num(dist)} m: the fence cuts the mission", need, FAIL, math.ceil(least + 1))
        else:
            row(name, f"{_num(dist)} m", need, PASS)
    return out


def judge_timesync(dt: float, rtts_ms: list[float]) -> tuple[str, str, str]:
    """(value, need, status) of the TIMESYNC row from the round trips [ms]."""
    need = f"<= {dt * 1e3:.0f} ms (one control period)"
    if not rtts_ms:
        return NOT_REPORTED, need, WARN
    med = statistics.median(rtts_ms)
    value = f"{med:.2g} ms median, {max(rtts_ms):.2g} max ({len(rtts_ms)} of {TIMESYNC_PINGS})"
    return value, need, PASS if med <= dt * 1e3 else WARN


def budget_rows(fits: list[RateFit]) -> list[Row]:
    """One row per physical link: its agents (`agent 0`, or `agents 0, 1` on a shared radio), the link's kind
    and need against what it carries, and what to request instead when it does not fit."""
    rows = []
    for f in fits:
        b = f.before
        who = f"agent {b.agents[0]}" if len(b.agents) == 1 else "agents " + ", ".join(map(str, b.agents))
        item = f"link budget ({b.link.kind}{', shared' if len(b.agents) > 1 else ''})"
        if b.link.is_serial:
            item = f"link budget ({b.link.device} at {b.link.baud}{', shared' if len(b.agents) > 1 else ''})"
        need = f"<= {b.usable:.0f} B/s ({100 * b.max_load:.0f} % of {b.capacity:.0f})"
        if b.fits:
            rows.append(Row(who, item, b.summary(), need, PASS))
        elif f.ok:
            rows.append(Row(who, item, b.summary(), need, FAIL,
                            "request " + ", ".join(f.changes) + f" ({f.after.need:.0f} B/s)"))
        else:
            rows.append(Row(who, item, b.summary(), need, FAIL, f"cannot fit: {f.why}; {f.advice}"))
    return rows


def group_rows(rows: list[Row]) -> list[Row]:
    """Rows that differ only in the agent collapse into one ('agents 0, 1, 2, 3'); the rows of one item stay
    together, in the order items first appear."""
    groups: dict[tuple[str, ...], list[str]] = {}
    order: dict[str, int] = {}
    for r in rows:
        order.setdefault(r.item, len(order))
        groups.setdefault((r.item, r.value, r.need, r.status, r.fix), []).append(r.who)
    out = []
    for (item, value, need, status, fix), whos in groups.items():
        ids = [w[len("agent "):] for w in whos if w.startswith("agent ")]
        who = "agents " + ", ".join(ids) if len(whos) > 1 and len(ids) == len(whos) else ", ".join(
            dict.fromkeys(whos))
        out.append(Row(who, item, value, need, status, fix))
    return sorted(out, key=lambda r: order[r.item])


# --- talking to the vehicles ------------------------------------------------------------------------------
@dataclass
class _Seen:
    """What the check reads beyond what gcs run's Vehicle keeps."""

    params: dict[str, float] = field(default_factory=dict)
    sys_status: Any = None
    home: Any = None
    camera_info: Any = None  # the first CAMERA_INFORMATION (the answer to the check's request)
    info_focal: float | None = None  # [mm] the newest CAMERA_INFORMATION's focal_length
    fov_hfov: float | None = None  # [deg] newest CAMERA_FOV_STATUS
    fov_wall: float = 0.0
    info_wall: float = 0.0
    timesync: dict[int, float] = field(default_factory=dict)  # our ts1 [ns] -> round trip [ms]
    lp_wall: list[float] = field(default_factory=list)
    lp_hz: float | None = None  # LOCAL_POSITION_NED [Hz wall] over RATE_WINDOW after the rates are requested


def _param_value(msg: Any) -> float:
    """PARAM_VALUE's value: PX4 sends integer types bytewise (their bits in the float)."""
    if msg.param_type in INT_TYPES:
        bits = struct.unpack("<I", struct.pack("<f", msg.param_value))[0]
        if msg.param_type == mav.MAV_PARAM_TYPE_INT32:
            return float(struct.unpack("<i", struct.pack("<I", bits))[0])
        return float(bits)
    return float(msg.param_value)


class _Session:
    def __init__(self, m: Mission, s: RunSettings, links: Links, say: Callable[[str], None]):
        self.m, self.s, self.links, self.say = m, s, links, say
        self.t0 = time.monotonic()
        self.seen = {v.sysid: _Seen() for v in links.vehicles}
        for v in links.vehicles:
            self._tap(v)

    def _tap(self, v: Vehicle) -> None:
        seen, inner = self.seen[v.sysid], v.on_message

        def on_message(msg: Any, t: float) -> None:
            inner(msg, t)
            kind, comp = msg.get_type(), msg.get_srcComponent()
            if kind == "PARAM_VALUE" and comp == v.autopilot:
                seen.params[msg.param_id] = _param_value(msg)
            elif kind == "SYS_STATUS" and comp == v.autopilot:
                seen.sys_status = msg
            elif kind == "HOME_POSITION" and comp == v.autopilot:
                seen.home = msg
            elif kind == "TIMESYNC" and msg.ts1 in seen.timesync and math.isnan(seen.timesync[msg.ts1]):
                seen.timesync[msg.ts1] = (time.monotonic_ns() - msg.ts1) / 1e6
            elif kind == "LOCAL_POSITION_NED" and comp == v.autopilot:
                seen.lp_wall.append(time.monotonic())
            elif comp == v.camera and kind == "CAMERA_INFORMATION":
                seen.camera_info = seen.camera_info or msg
                seen.info_focal, seen.info_wall = float(msg.focal_length), time.monotonic()
            elif comp == v.camera and kind == "CAMERA_FOV_STATUS" and math.isfinite(msg.hfov) and msg.hfov > 0:
                seen.fov_hfov, seen.fov_wall = float(msg.hfov), time.monotonic()

        v.on_message = on_message  # type: ignore[method-assign]

    # The clock of a check is the wall clock (real vehicles; agent-sim in real time or sped up).
    def now(self) -> float:
        return time.monotonic() - self.t0

    def wait(self, dt: float) -> None:
        time.sleep(max(dt, 0.0))

    def poll(self) -> None:
        self.links.poll(self.now())

    def wait_until(self, pred: Callable[[], bool], timeout: float, step: float = 0.01) -> bool:
        end = time.monotonic() + timeout
        while True:
            self.poll()
            if pred():
                return True
            if time.monotonic() >= end:
                return False
            time.sleep(step)

    # --- the steps ---------------------------------------------------------------------------------
    def connect(self, timeout: float) -> list[Vehicle]:
        vs = self.links.vehicles

        def ok(v: Vehicle) -> bool:
            t = v.tel
            return (t.heartbeat_t is not None and t.local_ned is not None and t.global_lla is not None
                    and t.sensors_ok is not None)

        self.wait_until(lambda: all(ok(v) for v in vs), timeout)
        return [v for v in vs if v.tel.heartbeat_t is not None]

    def read_params(self, vs: list[Vehicle]) -> None:
        s = self.s
        for _ in range(s.command_retries):
            todo = [(v, name) for v in vs for name in PARAMS if name not in self.seen[v.sysid].params]
            if not todo:
                return
            for v, name in todo:
                v.conn.mav.param_request_read_send(v.sysid, v.autopilot, name.encode(), -1)
            self.wait_until(lambda: all(n in self.seen[v.sysid].params for v in vs for n in PARAMS),
                            s.command_timeout)

    def request(self, vs: list[Vehicle], msg_id: int, compid: int | None, got: Callable[[Vehicle], bool]) -> None:
        s = self.s
        command_all(self.links, self, vs, MavCmd.REQUEST_MESSAGE, (msg_id,), compid=compid,
                    timeout=s.command_timeout, retries=s.command_retries)
        self.wait_until(lambda: all(got(v) for v in vs), s.command_timeout)

    def timesync(self, vs: list[Vehicle]) -> None:
        for _ in range(TIMESYNC_PINGS):
            for v in vs:
                ts1 = time.monotonic_ns()
                self.seen[v.sysid].timesync[ts1] = math.nan
                v.conn.mav.timesync_send(0, ts1)
            self.wait_until(lambda: False, 0.1)
        self.wait_until(lambda: all(not math.isnan(x) for v in vs for x in self.seen[v.sysid].timesync.values()),
                        self.s.command_timeout)

    def stream_rates(self, vs: list[Vehicle]) -> dict[int, list[str]]:
        """Request the supervisor's rates; returns sysid -> the streams it refused."""
        refused: dict[int, list[str]] = {v.sysid: [] for v in vs}
        s = self.s
        for name, hz in supervisor_rates(self.m).items():
            res = command_all(self.links, self, vs, MavCmd.SET_MESSAGE_INTERVAL,
                              (getattr(mav, f"MAVLINK_MSG_ID_{name}"), interval_us(hz)),
                              timeout=s.command_timeout, retries=s.command_retries)
            for sysid, r in res.items():
                if r != MavResult.ACCEPTED:
                    refused[sysid].append(name)
        self.wait_until(lambda: False, 0.2)  # the new rates settle
        for v in vs:
            self.seen[v.sysid].lp_wall.clear()
        start = time.monotonic()
        self.wait_until(lambda: False, RATE_WINDOW)
        for v in vs:
            seen = self.seen[v.sysid]
            seen.lp_hz = sum(1 for w in seen.lp_wall if w >= start) / (time.monotonic() - start)
        return refused

    def focal_now(self, v: Vehicle, since: float) -> float | None:
        """The camera's focal length [mm] from a report newer than `since` (wall): CAMERA_FOV_STATUS's hfov
        with the sensor width, else CAMERA_INFORMATION's focal_length."""
        seen = self.seen[v.sysid]
        if seen.fov_hfov is not None and seen.fov_wall > since and v.tel.sensor_size:
            return v.tel.sensor_size[0] / (2 * math.tan(math.radians(seen.fov_hfov) / 2))
        if seen.info_focal is not None and seen.info_wall > since:
            return seen.info_focal
        return None

    def zoom_to(self, vs: list[Vehicle], target: float) -> dict[int, float | None]:
        """Zoom every camera to `target` [mm] (focal-length zoom) and wait until each settles; returns
        sysid -> the focal length it settled at (None: no report)."""
        s, m = self.s, self.m
        start = time.monotonic()
        for v in vs:
            v.send_zoom(target)
        last: dict[int, tuple[float, float]] = {}  # sysid -> (focal, wall when it last changed)
        done: dict[int, float | None] = {}
        timeout = abs(m.limits.focal_max - m.limits.focal_min) / m.limits.zoom_rate * 2 + 3.0
        next_info = 0.0
        while len(done) < len(vs) and time.monotonic() - start < timeout:
            self.poll()
            now = time.monotonic()
            if now >= next_info:  # a camera without CAMERA_FOV_STATUS: ask for CAMERA_INFORMATION
                for v in vs:
                    if v.sysid not in done and self.seen[v.sysid].fov_wall <= start:
                        v.send_command(MavCmd.REQUEST_MESSAGE, (mav.MAVLINK_MSG_ID_CAMERA_INFORMATION,),
                                       compid=v.camera)
                next_info = now + 0.25
            for v in vs:
                if v.sysid in done:
                    continue
                f = self.focal_now(v, start)
                if f is None:
                    continue
                prev = last.get(v.sysid)
                if prev is None or abs(f - prev[0]) > 1e-3:
                    last[v.sysid] = (f, now)
                if abs(f - target) <= s.focal_tolerance or now - last[v.sysid][1] >= 1.0:
                    done[v.sysid] = f
            time.sleep(0.01)
        for v in vs:
            done.setdefault(v.sysid, last.get(v.sysid, (None, 0.0))[0])
        return done

    def home_enu(self, v: Vehicle) -> tuple[np.ndarray | None, str]:
        home = self.seen[v.sysid].home
        if home is not None:
            lla = np.array([home.latitude * 1e-7, home.longitude * 1e-7, home.altitude * 1e-3])
            return geodetic_to_enu(lla, self.s.origin), "HOME_POSITION"
        if v.tel.global_lla is not None:
            return geodetic_to_enu(v.tel.global_lla, self.s.origin), "the current position (no HOME_POSITION)"
        return None, "unknown"


def _agent_rows(ses: _Session, v: Vehicle, refused: list[str], probe: dict[str, float | None] | None,
                zoom_ack: int | None) -> list[Row]:
    m, s, seen = ses.m, ses.s, ses.seen[v.sysid]
    who = f"agent {v.agent_id}"
    rows: list[Row] = []

    def add(item: str, value: str, need: str, status: str, fix: str = "") -> None:
        rows.append(Row(who, item, value, need, status, fix))

    tel = v.tel
    mode = tel.mode.label if tel.mode else str(tel.custom_mode)
    add("HEARTBEAT", f"{mode}, {'ARMED' if tel.armed else 'disarmed'}", "answering, disarmed (a pre-flight check)",
        WARN if tel.armed else PASS)
    if tel.sensors_ok is None:
        add("SYS_STATUS", "none", "gyro, accel, mag, baro, GPS healthy", FAIL, "check the vehicle's link and streams")
    else:
        add("SYS_STATUS", "sensors healthy" if tel.sensors_ok else "gyro, accel, mag, baro or GPS missing or unhealthy",
            "gyro, accel, mag, baro, GPS healthy", PASS if tel.sensors_ok else FAIL,
            "" if tel.sensors_ok else "calibrate / fix the sensors (QGroundControl's Vehicle Setup)")
    lp_need = f">= {2 / m.dt:g} Hz (2 per control period)"
    if tel.local_ned is None:
        add("LOCAL_POSITION_NED", "none" + (f" ({tel.rejected['LOCAL_POSITION_NED']} rejected as non-finite)"
                                            if tel.rejected.get("LOCAL_POSITION_NED") else ""),
            lp_need, FAIL, "a position estimate (GPS lock, EKF2 healthy)")
    else:
        hz = seen.lp_hz or 0.0
        add("LOCAL_POSITION_NED", f"{hz:.0f} Hz", lp_need,
            PASS if hz >= 0.8 * 2 / m.dt else FAIL,
            "" if hz >= 0.8 * 2 / m.dt else "raise the link's rate (MAV_x_RATE) or see the link budget")
    if tel.global_lla is None:
        add("GLOBAL_POSITION_INT", "none", "arriving (the world origin)", FAIL, "a global position estimate (GPS lock)")
    else:
        add("GLOBAL_POSITION_INT", "arriving", "arriving (the world origin)", PASS)
    add("stream rates", "refused: " + ", ".join(refused) if refused else "accepted",
        "SET_MESSAGE_INTERVAL accepted", WARN if refused else PASS)
    # Parameters.
    rc = False
    if seen.sys_status is not None:
        bit = mav.MAV_SYS_STATUS_SENSOR_RC_RECEIVER
        st = seen.sys_status
        rc = bool(st.onboard_control_sensors_present & bit and st.onboard_control_sensors_health & bit)
    rc = rc and seen.params.get("COM_RC_IN_MODE") != 4
    home, where = ses.home_enu(v)
    p: dict[str, float | None] = {name: seen.params.get(name) for name in PARAMS}
    for item, value, need, status, fix in judge_params(m, s, p, rc=rc, home_enu=home):
        if item.startswith("GF_MAX") and home is not None and where != "HOME_POSITION":
            value += f" (home: {where})"
        add(item, value, need, status, fix)
    # The camera.
    info = seen.camera_info
    if info is None:
        add("CAMERA_INFORMATION", f"none from component {v.camera}", "answered (MAV_CMD_REQUEST_MESSAGE 259)", FAIL,
            "a MAVLink camera on component [vehicles] camera_compid")
    else:
        raw = info.model_name
        model = raw if isinstance(raw, str) else bytes(raw).split(b"\0")[0].decode(errors="replace")
        add("CAMERA_INFORMATION", f"{model}, {info.focal_length:g} mm, sensor {info.sensor_size_h:g} x "
            f"{info.sensor_size_v:g} mm", "answered (MAV_CMD_REQUEST_MESSAGE 259)", PASS)
        r_cam = math.hypot(info.sensor_size_h, info.sensor_size_v) / 2
        ok = abs(r_cam - m.sensing.r) <= SENSOR_TOLERANCE * m.sensing.r
        add("sensor", f"half diagonal {r_cam:.2f} mm", f"sensing.r = {m.sensing.r:g} mm (within 5 %)",
            PASS if ok else FAIL, "" if ok else f"set sensing.r = {r_cam:.2f} in the mission")
        zoom = bool(info.flags & mav.CAMERA_CAP_FLAGS_HAS_BASIC_ZOOM)
        ack = "no COMMAND_ACK" if zoom_ack is None else MavResult(zoom_ack).name
        ok = zoom and zoom_ack == MavResult.ACCEPTED
        add("zoom", f"{'HAS_BASIC_ZOOM' if zoom else 'no zoom flag'}; focal-length zoom: {ack}",
            "MAV_CMD_SET_CAMERA_ZOOM type 3 accepted", PASS if ok else FAIL,
            "" if ok else "a camera that zooms by focal length (CAMERA_ZOOM_TYPE 3)")
    lim = m.limits
    need = f"[{lim.focal_min:g}, {lim.focal_max:g}] mm (within {s.focal_tolerance:g})"
    if probe is None:
        add("focal range", "not probed (--no-zoom-probe)", need, WARN)
    elif probe.get("min") is None or probe.get("max") is None:
        add("focal range", "no CAMERA_FOV_STATUS or CAMERA_INFORMATION while zooming", need, FAIL,
            "a camera that reports its field of view")
    else:
        fmin, fmax = float(probe["min"]), float(probe["max"])  # type: ignore[arg-type]
        ok = fmin <= lim.focal_min + s.focal_tolerance and fmax >= lim.focal_max - s.focal_tolerance
        fix = "" if ok else (f"set limits.focal_min = {max(fmin, lim.focal_min):.2f}, limits.focal_max = "
                             f"{min(fmax, lim.focal_max):.2f} in the mission")
        add("focal range", f"reached {fmin:.2f} .. {fmax:.2f} mm", need, PASS if ok else FAIL, fix)
    value, need, status = judge_timesync(m.dt, [x for x in seen.timesync.values() if not math.isnan(x)])
    add("TIMESYNC", value, need, status)
    return rows


def run_check(m: Mission, settings: RunSettings, opts: CheckOptions | None = None,
              say: Callable[[str], None] | None = None) -> CheckReport:
    """Connect to the mission's vehicles and check them (see the module docstring)."""
    opts = opts or CheckOptions()
    say = say or (lambda _text: None)
    report = CheckReport(m.name, strict=opts.strict)
    s = settings
    urls = [a.mavlink or f"udpin:127.0.0.1:{client_port(k)}" for k, a in enumerate(m.agents)]
    specs = [(a.id, s.sysids[k], urls[k]) for k, a in enumerate(m.agents)]
    keys = signing_keys_for(s, m.n)
    budget = budget_rows(fit_rates(m, signed=keys is not None, links=mission_links(m)))  # the last rows

    def events(kind: str, message: str, agent: Any = None, **_: Any) -> None:
        if kind in ("link_error", "bad_telemetry", "mavlink_rejected"):
            say(f"{kind}: {message}")

    try:
        links = Links(specs, tlog=None, autopilot=s.autopilot_compid, camera=s.camera_compid,
                      lens=LensRange(m.limits.focal_min, m.limits.focal_max), origin=s.origin, events=events,
                      signing_keys=keys)
    except LinkError as exc:
        report.rows.append(Row("team", "links", str(exc), "every link opens", FAIL, "fix the agent's mavlink"))
        report.rows += budget
        return report
    try:
        ses = _Session(m, s, links, say)
        timeout = opts.connect_timeout if opts.connect_timeout is not None else s.connect_timeout
        say(f"connecting to {m.n} vehicle(s), at most {timeout:g} s")
        vs = ses.connect(timeout)
        for v in links.vehicles:
            if v not in vs:
                report.rows.append(Row(f"agent {v.agent_id}", "HEARTBEAT", f"none within {timeout:g} s on {v.url}",
                                       f"system {v.sysid} answering", FAIL,
                                       "check the link, the vehicle's power and its MAV_SYS_ID"))
        if not vs:
            return report
        for v in vs:
            v.calibrate()
        say("reading parameters")
        ses.read_params(vs)
        ses.request(vs, mav.MAVLINK_MSG_ID_HOME_POSITION, None, lambda v: ses.seen[v.sysid].home is not None)
        say("camera information")
        ses.request(vs, mav.MAVLINK_MSG_ID_CAMERA_INFORMATION, s.camera_compid,
                    lambda v: ses.seen[v.sysid].camera_info is not None)
        say("time sync")
        ses.timesync(vs)
        say("stream rates")
        refused = ses.stream_rates(vs)
        cams = [v for v in vs if ses.seen[v.sysid].camera_info is not None]
        zoom_acks: dict[int, int | None] = {}
        if cams:
            start_focal = {v.sysid: a.focal_length for v, a in zip(links.vehicles, m.agents, strict=True)}
            f0 = {}
            for v in cams:
                f = float(ses.seen[v.sysid].camera_info.focal_length)  # a camera that does not know: NaN
                f0[v.sysid] = f if math.isfinite(f) and f > 0 else start_focal[v.sysid]
            for v in cams:  # the focal length it has now: nothing moves
                res = command_all(links, ses, [v], MavCmd.SET_CAMERA_ZOOM, (3, v.lens.clamp(f0[v.sysid])),
                                  compid=v.camera, timeout=s.command_timeout, retries=s.command_retries)
                zoom_acks[v.sysid] = res[v.sysid]
        probes: dict[int, dict[str, float | None]] = {}
        zoomers = [v for v in cams if zoom_acks.get(v.sysid) == MavResult.ACCEPTED]
        if opts.zoom_probe and zoomers:
            say(f"zooming to {m.limits.focal_max:g} mm, {m.limits.focal_min:g} mm and back")
            hi = ses.zoom_to(zoomers, m.limits.focal_max)
            lo = ses.zoom_to(zoomers, m.limits.focal_min)
            start = statistics.median(f0[v.sysid] for v in zoomers)
            ses.zoom_to(zoomers, start)
            probes = {v.sysid: {"min": lo[v.sysid], "max": hi[v.sysid]} for v in zoomers}
        for v in vs:
            probe = probes.get(v.sysid) if opts.zoom_probe else None
            if opts.zoom_probe and probe is None:
                probe = {"min": None, "max": None}
            report.rows += _agent_rows(ses, v, refused[v.sysid], probe, zoom_acks.get(v.sysid))
    finally:
        links.close()
        report.rows += budget
    return report

