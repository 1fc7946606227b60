"""Telemetry streams: which messages, at what rate, and how each is built from the fleet's arrays.

Rates are per vehicle and changeable with MAV_CMD_SET_MESSAGE_INTERVAL (511). Scheduling is
vectorised: `next_due` is shape=(N, M) in sim seconds; one tick sends the (vehicle, stream) pairs
that are due.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from pymavlink.dialects.v20 import common as m

from protocol.px4 import MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, MAV_MODE_FLAG_SAFETY_ARMED, Px4Mode

__all__ = ["DEFAULT_RATES_HZ", "STREAM_IDS", "Streams", "heartbeat", "camera_heartbeat"]

# msg id -> default rate [Hz] (PX4's onboard link streams similar ones; 0 = only on request).
DEFAULT_RATES_HZ: dict[int, float] = {
    m.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    m.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
    m.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 2.0,
    m.MAVLINK_MSG_ID_GPS_RAW_INT: 2.0,
    m.MAVLINK_MSG_ID_ATTITUDE: 10.0,
    m.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
    m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 10.0,
    m.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    m.MAVLINK_MSG_ID_BATTERY_STATUS: 0.0,  # on request (512) or at a rate set with 511
}
STREAM_IDS = list(DEFAULT_RATES_HZ)

# PX4 also sets these base_mode flags per mode (commander's get_base_mode); QGC shows them.
_MANUAL_INPUT, _STABILIZE, _GUIDED, _AUTO = 64, 16, 8, 4
_MODE_FLAGS = {
    Px4Mode.MANUAL: _MANUAL_INPUT, Px4Mode.ALTCTL: _MANUAL_INPUT | _STABILIZE,
    Px4Mode.POSCTL: _MANUAL_INPUT | _STABILIZE | _GUIDED,
    Px4Mode.AUTO_TAKEOFF: _AUTO | _GUIDED | _STABILIZE, Px4Mode.AUTO_LOITER: _AUTO | _GUIDED | _STABILIZE,
    Px4Mode.AUTO_RTL: _AUTO | _GUIDED | _STABILIZE, Px4Mode.AUTO_LAND: _AUTO | _GUIDED | _STABILIZE,
    Px4Mode.OFFBOARD: _AUTO | _GUIDED | _STABILIZE,
}

# Sensors reported present, enabled and healthy in SYS_STATUS: gyro, accel, mag, baro, GPS, motor
# outputs, AHRS; plus the pre-arm check bit, which MAVSDK reads as 'armable'.
SENSORS = (m.MAV_SYS_STATUS_SENSOR_3D_GYRO | m.MAV_SYS_STATUS_SENSOR_3D_ACCEL | m.MAV_SYS_STATUS_SENSOR_3D_MAG
           | m.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | m.MAV_SYS_STATUS_SENSOR_GPS
           | m.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | m.MAV_SYS_STATUS_AHRS)
PREARM = m.MAV_SYS_STATUS_PREARM_CHECK


def heartbeat(mode: Px4Mode, armed: bool, in_air: bool):
    base = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | _MODE_FLAGS[mode]
    base |= MAV_MODE_FLAG_SAFETY_ARMED if armed else 0
    state = m.MAV_STATE_ACTIVE if armed or in_air else m.MAV_STATE_STANDBY
    return m.MAVLink_heartbeat_message(m.MAV_TYPE_QUADROTOR, m.MAV_AUTOPILOT_PX4, base, mode.custom_mode,
                                       state, 3)


def camera_heartbeat():
    return m.MAVLink_heartbeat_message(m.MAV_TYPE_CAMERA, m.MAV_AUTOPILOT_INVALID, 0, 0,
                                       m.MAV_STATE_ACTIVE, 3)


class Streams:
    """Per-vehicle stream intervals [s] (inf = off) and due times, shape=(N, M) over STREAM_IDS."""

    def __init__(self, n: int):
        self.col = {mid: k for k, mid in enumerate(STREAM_IDS)}
        rates = np.array([DEFAULT_RATES_HZ[mid] for mid in STREAM_IDS])
        self.default_interval = np.where(rates > 0, 1.0 / np.maximum(rates, 1e-12), math.inf)
        self.interval = np.tile(self.default_interval, (n, 1))
        # Stagger the first sends so N vehicles do not burst in the same tick.
        self.next_due = np.tile(np.zeros(len(STREAM_IDS)), (n, 1)) + (np.arange(n)[:, None] % 10) * 1e-3
        self._earliest = 0.0  # at most the earliest of next_due: before it nothing is due (a tick's shortcut)
        self._none = np.empty((0, 2), dtype=np.intp)
        _due(np.zeros((1, 1)), np.ones((1, 1)), np.zeros(1, dtype=np.bool_), 0.0)  # compiled (or loaded) now

    def set_interval_us(self, i: int, msg_id: int, interval_us: float, now: float) -> bool:
        """MAV_CMD_SET_MESSAGE_INTERVAL semantics: -1 off, 0 default, > 0 interval [us]. False if unknown."""
        k = self.col.get(msg_id)
        if k is None:
            return False
        if interval_us < 0:
            self.interval[i, k] = math.inf
            self.next_due[i, k] = math.inf
            return True
        if interval_us == 0:
            self.interval[i, k] = self.default_interval[k]
        else:
            self.interval[i, k] = interval_us * 1e-6
        self.next_due[i, k] = now
        self._earliest = min(self._earliest, now)
        return True

    def interval_us(self, i: int, msg_id: int) -> int | None:
        k = self.col.get(msg_id)
        if k is None:
            return None
        iv = self.interval[i, k]
        return -1 if math.isinf(iv) else round(iv * 1e6)

    def due(self, t: float, live: np.ndarray) -> np.ndarray:
        """(vehicle, column) pairs due at sim time t among live vehicles, shape=(K, 2); advances the clock.
        (Whoever changes next_due other than through set_interval_us must lower `_earliest` with it.)"""
        if t + 1e-9 < self._earliest:
            return self._none
        pairs, self._earliest = _due(self.next_due, self.interval, live, t)
        return pairs


# Streams.due in one compiled loop: the due (vehicle, column) pairs in row-major order (np.argwhere's),
# next_due advanced in place by one interval (after a stall: one interval from t, no burst), and the
# earliest next_due left.
@njit(cache=True)
def _due(next_due, interval, live, t):
    n, k = next_due.shape
    pairs = np.empty((n * k, 2), dtype=np.intp)
    m = 0
    for i in range(n):
        if not live[i]:
            continue
        for j in range(k):
            if next_due[i, j] <= t + 1e-9:
                nxt = next_due[i, j] + interval[i, j]
                next_due[i, j] = t + interval[i, j] if nxt <= t else nxt
                pairs[m, 0], pairs[m, 1] = i, j
                m += 1
    earliest = np.inf
    for i in range(n):
        for j in range(k):
            earliest = min(earliest, next_due[i, j])
    return pairs[:m], earliest
