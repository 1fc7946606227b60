"""PX4-like parameters, stored as one array per parameter (one entry per vehicle) so physics reads them
vectorised, and the MAVLink parameter protocol over them (PARAM_REQUEST_LIST / _READ / PARAM_SET).

INT32 values travel as their bit pattern inside the float (PX4's 'bytewise' encoding). Python floats
cannot keep a signalling-NaN bit pattern, so INT32 values whose bits form one are refused; no PX4
parameter of ours comes near them.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import numpy as np

__all__ = ["INT32", "PARAMS", "REAL32", "ParamSpec", "ParamTable", "float_bits_to_int", "int_to_float_bits",
           "parse_override"]

INT32 = 6  # MAV_PARAM_TYPE_INT32
REAL32 = 9  # MAV_PARAM_TYPE_REAL32


def int_to_float_bits(v: int) -> float:
    """INT32 value -> the float whose bit pattern it is."""
    return struct.unpack("<f", struct.pack("<i", int(v)))[0]


def float_bits_to_int(raw4: bytes) -> int:
    """4 little-endian bytes of a param_value field -> INT32 value."""
    return struct.unpack("<i", raw4)[0]


@dataclass(frozen=True)
class ParamSpec:
    name: str
    type: int
    default: float
    lo: float
    hi: float
    writable: bool = True
    doc: str = ""
    values: tuple[int, ...] | None = None  # INT32 enums: the values the simulator implements


# Defaults are PX4's (v1.15) unless marked; SIM_* are the simulator's own.
PARAMS: tuple[ParamSpec, ...] = (
    ParamSpec("MIS_TAKEOFF_ALT", REAL32, 2.5, 0.0, 100.0, doc="takeoff altitude above home [m]"),
    ParamSpec("COM_OF_LOSS_T", REAL32, 1.0, 0.0, 60.0, doc="offboard loss timeout [s]"),
    ParamSpec("COM_OBL_RC_ACT", INT32, 0, 0, 5,
              doc="offboard loss action: 0 POSCTL, 1 ALTCTL, 2 MANUAL, 3 RTL, 4 LAND, 5 HOLD"),
    # The data link (PX4 commander): a GCS HEARTBEAT (MAV_TYPE_GCS) is the link; without one (and
    # without RC, which the simulator never has) arming is refused; when it stops for COM_DL_LOSS_T the
    # vehicle runs NAV_DLL_ACT (PX4 also has 5 Terminate and 6 Disarm, not simulated: refused).
    ParamSpec("COM_DL_LOSS_T", INT32, 10, 5, 300, doc="GCS connection loss time threshold [s]"),
    ParamSpec("NAV_DLL_ACT", INT32, 0, 0, 6, values=(0, 1, 2, 3),
              doc="GCS connection loss failsafe: 0 disabled, 1 Hold, 2 Return, 3 Land"),
    ParamSpec("COM_RC_IN_MODE", INT32, 3, 0, 4,
              doc="manual control input: 0 RC, 1 MAVLink, 2 RC or MAVLink, 3 keep first, 4 disabled "
                  "(4 with NAV_DLL_ACT 0: arming needs no data link)"),
    ParamSpec("COM_DISARM_LAND", REAL32, 2.0, -1.0, 20.0, doc="auto-disarm after landing [s], <= 0 off"),
    ParamSpec("COM_DISARM_PRFLT", REAL32, 10.0, -1.0, 60.0, doc="auto-disarm if no takeoff [s], <= 0 off"),
    # PX4's geofence (navigator's geofence_params): the action on a breach and the distances from home that
    # are one (0: off). Readable and settable for a ground station's pre-flight check (gcs check); the
    # simulator has no geofence and acts on none of them.
    ParamSpec("GF_ACTION", INT32, 2, 0, 5,
              doc="geofence violation action: 0 None, 1 Warning, 2 Hold, 3 Return, 4 Terminate, 5 Land "
                  "(not simulated)"),
    ParamSpec("GF_MAX_HOR_DIST", REAL32, 0.0, 0.0, 10000.0,
              doc="max horizontal distance from home [m], 0 off (not simulated)"),
    ParamSpec("GF_MAX_VER_DIST", REAL32, 0.0, 0.0, 10000.0,
              doc="max vertical distance from home [m], 0 off (not simulated)"),
    # The battery (agent_sim.faults, with a battery fault): PX4's warning thresholds (battery_params.c, remaining
    # charge below each) and the commander's action (failsafe.cpp: 0 Warning, 1 Return (deprecated), 2 Land,
    # 3 Return at critical, Land at emergency).
    ParamSpec("BAT_LOW_THR", REAL32, 0.15, 0.12, 0.5, doc="low battery threshold [fraction]"),
    ParamSpec("BAT_CRIT_THR", REAL32, 0.07, 0.05, 0.25, doc="critical battery threshold [fraction]"),
    ParamSpec("BAT_EMERGEN_THR", REAL32, 0.05, 0.03, 0.1, doc="emergency battery threshold [fraction]"),
    ParamSpec("COM_LOW_BAT_ACT", INT32, 0, 0, 3,
              doc="battery failsafe: 0 warning, 1 Return, 2 Land, 3 Return at critical, Land at emergency"),
    ParamSpec("MPC_XY_VEL_MAX", REAL32, 12.0, 0.0, 20.0, doc="horizontal speed limit [m/s]"),
    ParamSpec("MPC_Z_VEL_MAX_UP", REAL32, 3.0, 0.5, 8.0, doc="climb rate limit [m/s]"),
    ParamSpec("MPC_Z_VEL_MAX_DN", REAL32, 1.5, 0.5, 4.0, doc="descent rate limit [m/s]"),
    ParamSpec("MPC_ACC_HOR", REAL32, 3.0, 2.0, 15.0, doc="horizontal acceleration limit [m/s^2]"),
    ParamSpec("MPC_ACC_UP_MAX", REAL32, 4.0, 1.0, 15.0, doc="upward acceleration limit [m/s^2]"),
    ParamSpec("MPC_ACC_DOWN_MAX", REAL32, 3.0, 1.0, 15.0, doc="downward acceleration limit [m/s^2]"),
    ParamSpec("MPC_TKO_SPEED", REAL32, 1.5, 1.0, 5.0, doc="takeoff climb rate [m/s]"),
    ParamSpec("MPC_LAND_SPEED", REAL32, 0.7, 0.6, 4.0, doc="landing descent rate [m/s]"),
    ParamSpec("MPC_YAWRAUTO_MAX", REAL32, 45.0, 0.0, 360.0, doc="yaw rate limit [deg/s]"),
    ParamSpec("MAV_SYS_ID", INT32, 1, 1, 254, writable=False, doc="system id (i + 1)"),
    ParamSpec("MAV_TYPE", INT32, 2, 0, 255, writable=False, doc="MAV_TYPE_QUADROTOR"),
    ParamSpec("SYS_AUTOSTART", INT32, 10016, 0, 9999999, writable=False, doc="PX4 SITL quadrotor airframe"),
    ParamSpec("CAL_GYRO0_ID", INT32, 1311244, 0, 2**31 - 1, writable=False, doc="nonzero: calibrated"),
    ParamSpec("CAL_ACC0_ID", INT32, 1311244, 0, 2**31 - 1, writable=False, doc="nonzero: calibrated"),
    ParamSpec("CAL_MAG0_ID", INT32, 197388, 0, 2**31 - 1, writable=False, doc="nonzero: calibrated"),
    ParamSpec("SIM_VEL_TAU", REAL32, 0.15, 0.02, 2.0, doc="(simulator) velocity response time constant [s]"),
)


def parse_override(text: str) -> tuple[str, float]:
    """NAME=VALUE (agent-sim --param) -> (name, value), checked as a PARAM_SET would be: a known, writable
    parameter, a finite value within its range (an INT32 whole and one of the values simulated). Raises
    ValueError naming the parameter."""
    name, sep, value = text.partition("=")
    name = name.strip().upper()
    specs = {s.name: s for s in PARAMS}
    if not sep or name not in specs:
        raise ValueError(f"{text!r}: expected NAME=VALUE with NAME one of the simulated parameters "
                         f"({', '.join(s.name for s in PARAMS if s.writable)})")
    spec = specs[name]
    try:
        v = float(value)
    except ValueError:
        raise ValueError(f"{name}={value.strip()!r}: not a number") from None
    if not spec.writable:
        raise ValueError(f"{name} is read-only")
    if not (math.isfinite(v) and spec.lo <= v <= spec.hi):
        raise ValueError(f"{name}={value.strip()}: outside [{spec.lo:g}, {spec.hi:g}]")
    if spec.type == INT32 and (v != int(v) or (spec.values is not None and int(v) not in spec.values)):
        allowed = list(spec.values) if spec.values is not None else "whole numbers"
        raise ValueError(f"{name}={value.strip()}: must be one of {allowed}")
    return name, v


class ParamTable:
    """Values of every parameter for N vehicles: `table["MPC_XY_VEL_MAX"]` is shape=(N,) float64."""

    def __init__(self, n: int, overrides: dict[str, float] | None = None):
        self.specs = {s.name: s for s in PARAMS}
        self.names = [s.name for s in PARAMS]
        self.index = {name: k for k, name in enumerate(self.names)}
        self.values = {s.name: np.full(n, float(s.default)) for s in PARAMS}
        self.values["MAV_SYS_ID"][:] = np.arange(1, n + 1)
        for name, v in (overrides or {}).items():
            self.values[name][:] = v

    def __getitem__(self, name: str) -> np.ndarray:
        return self.values[name]

    def __len__(self) -> int:
        return len(self.names)

    def wire_value(self, name: str, i: int) -> float:
        """The float that goes into PARAM_VALUE.param_value for vehicle i."""
        v = self.values[name][i]
        return int_to_float_bits(int(v)) if self.specs[name].type == INT32 else float(v)

    def set_from_wire(self, name: str, i: int, raw4: bytes, value: float, ptype: int) -> str | None:
        """Apply a PARAM_SET. Returns None on success, else the reason it was refused (value unchanged)."""
        spec = self.specs[name]
        if not spec.writable:
            return f"{name} is read-only"
        if ptype != spec.type:
            return f"{name} is type {spec.type}, PARAM_SET said type {ptype}"
        if spec.type == INT32:
            v: float = float_bits_to_int(raw4)
        else:
            v = value
            if not math.isfinite(v):
                return f"{name} = {v!r} is not finite"
        if not spec.lo <= v <= spec.hi:
            return f"{name} = {v} is outside [{spec.lo}, {spec.hi}]"
        if spec.values is not None and v not in spec.values:
            return f"{name} = {v} is not one of {list(spec.values)} (not simulated)"
        self.values[name][i] = v
        return None
