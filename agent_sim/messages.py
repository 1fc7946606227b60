"""MAVLink messages built from the fleet's state: telemetry streams, on-request and camera messages.

`Snapshot` converts the fleet's arrays once per tick (local NED, geodetic, attitude) into Python
lists, so that building each of thousands of messages per second is cheap.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from pymavlink.dialects.v20 import common as m

from protocol.geodesy import GeoOrigin, enu_to_geodetic

from . import dynamics
from .camera import CameraBank
from .fleet import MODES, Fleet
from .telemetry import PREARM, SENSORS, heartbeat

__all__ = ["CAMERA_FLAGS", "FAST_STREAMS", "Snapshot", "build_stream", "stream_payload", "autopilot_version",
           "camera_information", "camera_settings", "camera_fov_status", "camera_capture_status", "statustext"]

FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255  # reported as PX4 v1.15.0 release
CAPABILITIES = (m.MAV_PROTOCOL_CAPABILITY_MAVLINK2 | m.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | m.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE | m.MAV_PROTOCOL_CAPABILITY_MISSION_INT
                | m.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED)
# Camera looking straight down: attitude quaternion (w, x, y, z) of a -90 deg pitch.
Q_DOWN = [math.cos(-math.pi / 4), 0.0, math.sin(-math.pi / 4), 0.0]


class Snapshot:
    """The fleet's state at one instant, converted lazily (each piece at most once per tick) to lists."""

    def __init__(self, fleet: Fleet, origin: GeoOrigin, t: float, home_lla: list, err: np.ndarray | None = None,
                 imp=None):
        self.fleet, self.origin, self.t = fleet, origin, t
        # The position estimate's error (agent_sim.faults), shape=(N, 3) world ENU [m]: what the vehicle
        # reports is truth + err. None: no error.
        self.err = err
        self.imp = imp  # agent_sim.faults.Impairments (the battery), or None
        self.ms = int(t * 1000.0) & 0xFFFFFFFF
        self.home_lla = home_lla  # (N, 3) spawn points, lat, lon [deg], alt [m AMSL]: fixed
        self._lpos: list | None = None
        self._lvel: list = []
        self._lla: list | None = None
        self._att: list | None = None
        self._armable: list | None = None
        self._mode: list | None = None
        self._armed: list | None = None
        self._in_air: list | None = None

    @classmethod
    def take(cls, fleet: Fleet, origin: GeoOrigin, t: float, home_lla: list | None = None,
             err: np.ndarray | None = None, imp=None) -> Snapshot:
        return cls(fleet, origin, t, home_lla or enu_to_geodetic(fleet.spawn, origin).tolist(), err, imp)

    @property
    def pos(self) -> np.ndarray:  # (N, 3) world ENU [m]: the position estimate
        return self.fleet.pos if self.err is None else self.fleet.pos + self.err

    @property
    def mode(self) -> list:  # (N,) Px4Mode
        if self._mode is None:
            self._mode = [MODES[k] for k in self.fleet.mode.tolist()]
        assert self._mode is not None
        return self._mode

    @property
    def armed(self) -> list:  # (N,) bool
        if self._armed is None:
            self._armed = self.fleet.armed.tolist()
        assert self._armed is not None
        return self._armed

    @property
    def in_air(self) -> list:  # (N,) bool: not landed
        if self._in_air is None:
            self._in_air = (~self.fleet.landed()).tolist()
        assert self._in_air is not None
        return self._in_air

    def _local(self):
        if self._lpos is None:
            f = self.fleet
            lp, lv = _local_ned(self.pos, f.spawn, f.vel)  # Fleet.local_ned's numbers (of the estimate)
            self._lpos, self._lvel = lp.tolist(), lv.tolist()
        return self._lpos, self._lvel

    @property
    def lpos(self) -> list:  # (N, 3) local NED [m]
        return self._local()[0]

    @property
    def lvel(self) -> list:  # (N, 3) local NED [m/s]
        return self._local()[1]

    @property
    def lla(self) -> list:  # (N, 3) lat, lon [deg], alt [m AMSL]
        if self._lla is None:
            self._lla = enu_to_geodetic(self.pos, self.origin).tolist()
        assert self._lla is not None
        return self._lla

    @property
    def armable(self) -> list:  # (N,) the preflight checks pass (a data link, see Fleet.armable)
        if self._armable is None:
            self._armable = self.fleet.armable(self.t).tolist()
        assert self._armable is not None
        return self._armable

    @property
    def att(self) -> list:  # (N, 3) roll, pitch, yaw [rad]
        if self._att is None:
            f = self.fleet
            roll, pitch = dynamics.tilt_from_accel(f.acc, f.yaw)
            self._att = np.stack([roll, pitch, f.yaw], axis=1).tolist()
            self._yaw_rate = f.yaw_rate.tolist()
        assert self._att is not None
        return self._att

    @property
    def yaw_rate(self) -> list:
        self.att  # noqa: B018  (computes both)
        return self._yaw_rate


# Fleet.local_ned in one compiled loop: world ENU -> each vehicle's local NED (origin at its spawn point, as
# PX4's EKF origin), (north, east, down) = (y, x, -z) of position and velocity.
@njit(cache=True)
def _local_ned(pos, spawn, vel):
    n = pos.shape[0]
    lp = np.empty((n, 3))
    lv = np.empty((n, 3))
    for i in range(n):
        lp[i, 0], lp[i, 1], lp[i, 2] = pos[i, 1] - spawn[i, 1], pos[i, 0] - spawn[i, 0], -(pos[i, 2] - spawn[i, 2])
        lv[i, 0], lv[i, 1], lv[i, 2] = vel[i, 1], vel[i, 0], -vel[i, 2]
    return lp, lv


def _i32(x: float) -> int:
    return int(max(min(x, 2**31 - 1), -(2**31)))


def _wire_packer(cls, names: list[str]):
    """cls.unpacker.pack, which takes the fields in wire order: checked here to be `names` (so that a
    pymavlink that orders them otherwise fails at import, not on the wire)."""
    if list(cls.ordered_fieldnames) != names or any(cls.array_lengths):
        raise ImportError(f"pymavlink's {cls.msgname} fields are {cls.ordered_fieldnames}, expected {names}")
    return cls.unpacker.pack


_LPOS = m.MAVLink_local_position_ned_message
_ATT = m.MAVLink_attitude_message
_GPI = m.MAVLink_global_position_int_message
_pack_lpos = _wire_packer(_LPOS, ["time_boot_ms", "x", "y", "z", "vx", "vy", "vz"])
_pack_att = _wire_packer(_ATT, ["time_boot_ms", "roll", "pitch", "yaw", "rollspeed", "pitchspeed", "yawspeed"])
_pack_gpi = _wire_packer(_GPI, ["time_boot_ms", "lat", "lon", "alt", "relative_alt", "vx", "vy", "vz", "hdg"])
FAST_STREAMS = frozenset({m.MAVLINK_MSG_ID_LOCAL_POSITION_NED, m.MAVLINK_MSG_ID_ATTITUDE,
                          m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT})


def stream_payload(msg_id: int, s: Snapshot, i: int) -> tuple[type, bytes]:
    """The most frequent streams (msg_id in FAST_STREAMS) as (pymavlink class, full payload), without a message
    object: the same fields as build_stream, packed by the class's own struct (for LinkBase.send_payload)."""
    if msg_id == m.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
        lp, lv = s._local()
        p, v = lp[i], lv[i]
        return _LPOS, _pack_lpos(s.ms, p[0], p[1], p[2], v[0], v[1], v[2])
    if msg_id == m.MAVLINK_MSG_ID_ATTITUDE:
        a = s.att[i]
        return _ATT, _pack_att(s.ms, a[0], a[1], a[2], 0.0, 0.0, s.yaw_rate[i])
    if msg_id == m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
        return _GPI, _pack_gpi(*_gpi_fields(s, i))
    raise KeyError(msg_id)


def _gpi_fields(s: Snapshot, i: int) -> tuple:
    g, v, home = s.lla[i], s.lvel[i], s.home_lla[i]
    hdg = round(math.degrees(s.att[i][2]) % 360.0 * 100) % 36000
    return (s.ms, _i32(g[0] * 1e7), _i32(g[1] * 1e7), _i32(g[2] * 1e3), _i32((g[2] - home[2]) * 1e3),
            int(max(min(v[0] * 100, 32767), -32768)), int(max(min(v[1] * 100, 32767), -32768)),
            int(max(min(v[2] * 100, 32767), -32768)), hdg)


def build_stream(msg_id: int, s: Snapshot, i: int):
    """The message `msg_id` of vehicle i at snapshot s (msg_id from telemetry.STREAM_IDS)."""
    if msg_id == m.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
        p, v = s.lpos[i], s.lvel[i]
        return m.MAVLink_local_position_ned_message(s.ms, p[0], p[1], p[2], v[0], v[1], v[2])
    if msg_id == m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
        return m.MAVLink_global_position_int_message(*_gpi_fields(s, i))
    if msg_id == m.MAVLINK_MSG_ID_ATTITUDE:
        a = s.att[i]
        return m.MAVLink_attitude_message(s.ms, a[0], a[1], a[2], 0.0, 0.0, s.yaw_rate[i])
    if msg_id == m.MAVLINK_MSG_ID_HEARTBEAT:
        return heartbeat(s.mode[i], s.armed[i], s.in_air[i])
    if msg_id == m.MAVLINK_MSG_ID_SYS_STATUS:
        if s.imp is not None and s.imp.any_battery:
            return sys_status(s.armable[i], round(s.imp.voltage(i) * 1000), round(float(s.imp.battery[i]) * 100))
        return sys_status(s.armable[i])
    if msg_id == m.MAVLINK_MSG_ID_BATTERY_STATUS:
        return battery_status(s, i)
    if msg_id == m.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
        landed = m.MAV_LANDED_STATE_IN_AIR if s.in_air[i] else m.MAV_LANDED_STATE_ON_GROUND
        mode = s.mode[i].name
        if s.in_air[i] and mode == "AUTO_LAND":
            landed = m.MAV_LANDED_STATE_LANDING
        elif mode == "AUTO_TAKEOFF" and s.armed[i]:
            landed = m.MAV_LANDED_STATE_TAKEOFF
        return m.MAVLink_extended_sys_state_message(m.MAV_VTOL_STATE_MC, landed)
    if msg_id == m.MAVLINK_MSG_ID_GPS_RAW_INT:
        g, v = s.lla[i], s.lvel[i]
        speed = math.hypot(v[0], v[1])
        cog = round(math.degrees(math.atan2(v[1], v[0])) % 360.0 * 100) % 36000 if speed > 0.1 else 65535
        return m.MAVLink_gps_raw_int_message(int(s.t * 1e6), m.GPS_FIX_TYPE_3D_FIX, _i32(g[0] * 1e7),
                                             _i32(g[1] * 1e7), _i32(g[2] * 1e3), 80, 120, int(speed * 100),
                                             cog, 12, _i32(g[2] * 1e3), 500, 800, 200, 0, 0)
    if msg_id == m.MAVLINK_MSG_ID_HOME_POSITION:
        return home_position(s, i)
    raise KeyError(msg_id)


def sys_status(armable: bool = True, voltage_mv: int = 16200, remaining: int = 100):
    """Every sensor present, enabled and healthy; the pre-arm bit of the health field (MAVSDK's 'armable')
    only while the preflight checks pass (not without a data link, as PX4); the battery's voltage [mV] and
    remaining charge [%]."""
    return m.MAVLink_sys_status_message(SENSORS, SENSORS, SENSORS | (PREARM if armable else 0), 150, voltage_mv, -1,
                                        remaining, 0, 0, 0, 0, 0, 0, 0, 0, 0)


# PX4's battery_status warning level -> MAV_BATTERY_CHARGE_STATE (ok, low, critical, emergency)
_CHARGE_STATE = (m.MAV_BATTERY_CHARGE_STATE_OK, m.MAV_BATTERY_CHARGE_STATE_LOW, m.MAV_BATTERY_CHARGE_STATE_CRITICAL,
                 m.MAV_BATTERY_CHARGE_STATE_EMERGENCY)


def battery_status(s: Snapshot, i: int):
    """BATTERY_STATUS (147) of vehicle i: a 4S pack, its remaining charge [%] and PX4's warning level as the
    charge state (full and OK without a battery fault)."""
    imp = s.imp
    rem = 1.0 if imp is None else float(imp.battery[i])
    level = 0 if imp is None else int(imp.level[i])
    cell = 4050 if imp is None else round(imp.voltage(i) * 1000 / 4)
    return m.MAVLink_battery_status_message(0, m.MAV_BATTERY_FUNCTION_ALL, m.MAV_BATTERY_TYPE_LIPO, 2500,
                                            [cell] * 4 + [65535] * 6, -1, -1, -1, round(rem * 100), 0,
                                            _CHARGE_STATE[level])


def home_position(s: Snapshot, i: int):
    h = s.home_lla[i]
    return m.MAVLink_home_position_message(_i32(h[0] * 1e7), _i32(h[1] * 1e7), _i32(h[2] * 1e3),
                                           0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(s.t * 1e6))


def autopilot_version(sysid: int):
    uid = 0x5349_4D00_0000_0000 | sysid  # 'SIM' + sysid: unique per vehicle
    return m.MAVLink_autopilot_version_message(CAPABILITIES, FLIGHT_SW_VERSION, 0, 0, 0, [0] * 8, [0] * 8,
                                               [0] * 8, 0, 0, uid, [0] * 18)


STATUSTEXT_CHUNK = 50  # characters in one STATUSTEXT.text


def statustext(severity: int, text: str, text_id: int) -> list:
    """STATUSTEXT message(s) for `text`: one if it fits in 50 characters, else MAVLink 2 chunks sharing the
    non-zero `text_id`, numbered by chunk_seq, the last one shorter than 50 (null-terminated)."""
    raw = text.encode()
    if len(raw) <= STATUSTEXT_CHUNK:
        return [m.MAVLink_statustext_message(severity, raw, 0, 0)]
    chunks = [raw[k:k + STATUSTEXT_CHUNK] for k in range(0, len(raw), STATUSTEXT_CHUNK)]
    if len(chunks[-1]) == STATUSTEXT_CHUNK:
        chunks.append(b"")
    return [m.MAVLink_statustext_message(severity, c, text_id, k) for k, c in enumerate(chunks)]


def _name(text: str) -> list[int]:
    b = text.encode()[:32]
    return list(b) + [0] * (32 - len(b))


# What the camera accepts, and nothing more: zoom (MAV_CMD_SET_CAMERA_ZOOM, every type but step). It takes
# no image or video capture command, has no modes, focus, stream or tracking: none of those flags.
CAMERA_FLAGS = m.CAMERA_CAP_FLAGS_HAS_BASIC_ZOOM


def camera_information(cams: CameraBank, i: int, ms: int):
    flags = CAMERA_FLAGS
    return m.MAVLink_camera_information_message(ms, _name("coverage"), _name("agent_sim zoom"), 1,
                                                float(cams.focal[i]), cams.sensor_w, cams.sensor_h, 1280, 960,
                                                0, flags, 0, b"", 0, 0)


def camera_settings(cams: CameraBank, i: int, ms: int):
    return m.MAVLink_camera_settings_message(ms, m.CAMERA_MODE_IMAGE, cams.percent(i), math.nan, 0)


def camera_fov_status(cams: CameraBank, i: int, s: Snapshot):
    g, home = s.lla[i], s.home_lla[i]
    # The camera looks straight down: the image centre is on the ground (home altitude) below it.
    lat, lon = _i32(g[0] * 1e7), _i32(g[1] * 1e7)
    return m.MAVLink_camera_fov_status_message(s.ms, lat, lon, _i32(g[2] * 1e3), lat, lon,
                                               _i32(home[2] * 1e3), Q_DOWN, cams.hfov_deg(i),
                                               cams.vfov_deg(i), 0)


def camera_capture_status(ms: int):
    return m.MAVLink_camera_capture_status_message(ms, 0, 0, 0.0, 0, math.nan, 0, 0)
