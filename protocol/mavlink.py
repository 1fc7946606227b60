"""The MAVLink mapping both sides use: ids, ports, commands, setpoint type masks.

Conventions follow PX4 SITL: vehicle i (0-based) has system id i+1, its autopilot is component 1 and
its camera component 100; it sends to the offboard client at UDP 127.0.0.1:(14540 + i) and to a
ground station at 127.0.0.1:14550.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from .frames import enu_to_ned, yaw_enu_to_ned

__all__ = [
    "AUTOPILOT_COMPID", "CAMERA_COMPID", "DEFAULT_BASE_PORT", "DEFAULT_GCS_PORT", "GCS_HEARTBEAT_PERIOD",
    "GCS_SYSID", "GcsHeartbeat", "MAV_AUTOPILOT_INVALID", "MAV_SEVERITY_CRITICAL", "MAV_SEVERITY_INFO",
    "MAV_SEVERITY_WARNING", "MAV_STATE_ACTIVE", "MAV_TYPE_GCS",
    "MAV_FRAME_BODY_NED", "MAV_FRAME_BODY_OFFSET_NED", "MAV_FRAME_LOCAL_NED", "MAV_FRAME_LOCAL_OFFSET_NED",
    "MavCmd", "MavResult", "TYPE_MASK_POSITION", "TYPE_MASK_VELOCITY", "TYPE_MASK_VELOCITY_YAW",
    "TypeMask", "VelocitySetpoint", "client_port", "interval_us", "sysid_for_index", "velocity_setpoint",
]

AUTOPILOT_COMPID = 1
CAMERA_COMPID = 100
GCS_SYSID = 255
DEFAULT_BASE_PORT = 14540
DEFAULT_GCS_PORT = 14550

# The ground station's HEARTBEAT (what QGroundControl sends): PX4 treats it as its data link. Without one
# it refuses to arm; when it stops for COM_DL_LOSS_T while armed it runs its NAV_DLL_ACT failsafe.
MAV_TYPE_GCS = 6
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_ACTIVE = 4
GCS_HEARTBEAT_PERIOD = 1.0  # [s] 1 Hz, as QGroundControl and MAVSDK
# STATUSTEXT severities (MAV_SEVERITY) PX4 uses for its preflight and failsafe messages.
MAV_SEVERITY_CRITICAL = 2
MAV_SEVERITY_WARNING = 4
MAV_SEVERITY_INFO = 6

MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_LOCAL_OFFSET_NED = 7
MAV_FRAME_BODY_NED = 8
MAV_FRAME_BODY_OFFSET_NED = 9


@dataclass(frozen=True)
class GcsHeartbeat:
    """The fields of a ground station's HEARTBEAT, in pymavlink's `heartbeat_send` order."""

    type: int = MAV_TYPE_GCS
    autopilot: int = MAV_AUTOPILOT_INVALID
    base_mode: int = 0
    custom_mode: int = 0
    system_status: int = MAV_STATE_ACTIVE

    def as_args(self) -> tuple[int, int, int, int, int]:
        return self.type, self.autopilot, self.base_mode, self.custom_mode, self.system_status


def sysid_for_index(i: int) -> int:
    """0-based vehicle index -> MAVLink system id (1..254)."""
    if not 0 <= i <= 253:
        raise ValueError(f"vehicle index must be within [0, 253], got {i}")
    return i + 1


def client_port(i: int, base_port: int = DEFAULT_BASE_PORT) -> int:
    """UDP port where the offboard client of vehicle i listens (PX4 SITL convention)."""
    port = base_port + i
    if not 1 <= port <= 65535:
        raise ValueError(f"port {port} for vehicle {i} is outside 1..65535")
    return port


class MavCmd(enum.IntEnum):
    """The MAV_CMD values the project sends or answers."""

    NAV_RETURN_TO_LAUNCH = 20
    NAV_LAND = 21
    NAV_TAKEOFF = 22
    DO_SET_MODE = 176
    COMPONENT_ARM_DISARM = 400
    GET_MESSAGE_INTERVAL = 510
    SET_MESSAGE_INTERVAL = 511
    REQUEST_MESSAGE = 512
    REQUEST_AUTOPILOT_CAPABILITIES = 520
    REQUEST_CAMERA_INFORMATION = 521
    REQUEST_CAMERA_SETTINGS = 522
    REQUEST_CAMERA_CAPTURE_STATUS = 527
    SET_CAMERA_ZOOM = 531


class MavResult(enum.IntEnum):
    """MAV_RESULT of COMMAND_ACK."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5


class TypeMask(enum.IntFlag):
    """POSITION_TARGET_TYPEMASK bits of SET_POSITION_TARGET_LOCAL_NED: a set bit means 'ignore this field'."""

    X_IGNORE = 1
    Y_IGNORE = 2
    Z_IGNORE = 4
    VX_IGNORE = 8
    VY_IGNORE = 16
    VZ_IGNORE = 32
    AX_IGNORE = 64
    AY_IGNORE = 128
    AZ_IGNORE = 256
    FORCE_SET = 512
    YAW_IGNORE = 1024
    YAW_RATE_IGNORE = 2048


POSITION_BITS = TypeMask.X_IGNORE | TypeMask.Y_IGNORE | TypeMask.Z_IGNORE
VELOCITY_BITS = TypeMask.VX_IGNORE | TypeMask.VY_IGNORE | TypeMask.VZ_IGNORE
ACCEL_BITS = TypeMask.AX_IGNORE | TypeMask.AY_IGNORE | TypeMask.AZ_IGNORE

# Velocity only: position, acceleration, yaw and yaw rate ignored (0b110111000111).
TYPE_MASK_VELOCITY = int(POSITION_BITS | ACCEL_BITS | TypeMask.YAW_IGNORE | TypeMask.YAW_RATE_IGNORE)
# Velocity and yaw (what MAVSDK's set_velocity_ned sends, 0b100111000111).
TYPE_MASK_VELOCITY_YAW = int(POSITION_BITS | ACCEL_BITS | TypeMask.YAW_RATE_IGNORE)
# Position only, with yaw.
TYPE_MASK_POSITION = int(VELOCITY_BITS | ACCEL_BITS | TypeMask.YAW_RATE_IGNORE)
assert TYPE_MASK_VELOCITY == 3527 and TYPE_MASK_VELOCITY_YAW == 2503


def interval_us(rate_hz: float) -> int:
    """Stream rate [Hz] -> MAV_CMD_SET_MESSAGE_INTERVAL param2 [us]; rate 0 -> -1 (stop the stream)."""
    if not math.isfinite(rate_hz) or rate_hz < 0:
        raise ValueError(f"rate_hz must be finite and >= 0, got {rate_hz!r}")
    return -1 if rate_hz == 0 else round(1e6 / rate_hz)


@dataclass(frozen=True)
class VelocitySetpoint:
    """The fields of one velocity SET_POSITION_TARGET_LOCAL_NED, already in NED: [m/s], yaw [rad]."""

    type_mask: int
    coordinate_frame: int
    vx: float
    vy: float
    vz: float
    yaw: float

    def as_kwargs(self) -> dict[str, float | int]:
        """Keyword arguments for pymavlink's `set_position_target_local_ned_send` (targets excluded)."""
        return {"coordinate_frame": self.coordinate_frame, "type_mask": self.type_mask, "x": 0.0, "y": 0.0,
                "z": 0.0, "vx": self.vx, "vy": self.vy, "vz": self.vz, "afx": 0.0, "afy": 0.0, "afz": 0.0,
                "yaw": self.yaw, "yaw_rate": 0.0}


def velocity_setpoint(v_enu: ArrayLike, yaw_enu: float | None = None) -> VelocitySetpoint:
    """A world-frame velocity `v_enu: shape=(3,) [m/s]` (and optional ENU heading [rad]) -> NED setpoint.

    Raises ValueError for a non-finite component, so that a NaN from the controller never reaches a vehicle.
    """
    v = np.asarray(v_enu, dtype=np.float64)
    if v.shape != (3,) or not np.all(np.isfinite(v)):
        raise ValueError(f"v_enu must be 3 finite numbers, got {v_enu!r}")
    n = enu_to_ned(v)
    if yaw_enu is None:
        return VelocitySetpoint(TYPE_MASK_VELOCITY, MAV_FRAME_LOCAL_NED, float(n[0]), float(n[1]), float(n[2]), 0.0)
    if not math.isfinite(yaw_enu):
        raise ValueError(f"yaw_enu must be finite, got {yaw_enu!r}")
    yaw = float(yaw_enu_to_ned(yaw_enu))
    return VelocitySetpoint(TYPE_MASK_VELOCITY_YAW, MAV_FRAME_LOCAL_NED, float(n[0]), float(n[1]), float(n[2]), yaw)
