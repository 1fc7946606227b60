"""Vectorised multicopter motion: all vehicles in one step, no per-vehicle Python loop.

Velocity setpoints are tracked with a first-order response (time constant tau), the resulting
acceleration is limited (horizontal norm, up, down), the commanded velocity is limited (horizontal
norm, climb, descent). The ground (world z = 0) stops a descending vehicle; a disarmed vehicle above
it falls. Attitude is the tilt that produces the horizontal acceleration (small-angle multicopter).
World frame ENU throughout; yaw here is NED yaw (from north, clockwise) as PX4 reports it.
"""

from __future__ import annotations

import numpy as np

__all__ = ["GRAVITY", "Limits", "limit_velocity", "step", "tilt_from_accel"]

GRAVITY = 9.80665


class Limits:
    """Per-vehicle limits, each shape=(N,): speeds [m/s], accelerations [m/s^2], tau [s]."""

    __slots__ = ("a_dn", "a_hor", "a_up", "tau", "v_dn", "v_up", "v_xy")

    def __init__(self, v_xy, v_up, v_dn, a_hor, a_up, a_dn, tau):
        self.v_xy, self.v_up, self.v_dn = v_xy, v_up, v_dn
        self.a_hor, self.a_up, self.a_dn, self.tau = a_hor, a_up, a_dn, tau


def _clip_norm_xy(v: np.ndarray, limit: np.ndarray) -> np.ndarray:
    n = np.hypot(v[:, 0], v[:, 1])
    scale = np.where(n > limit, limit / np.maximum(n, 1e-12), 1.0)
    out = v.copy()
    out[:, 0] *= scale
    out[:, 1] *= scale
    return out


def limit_velocity(v_cmd: np.ndarray, lim: Limits) -> np.ndarray:
    """Clip commanded velocities `shape=(N, 3)` [m/s] to the horizontal, climb and descent limits."""
    v = _clip_norm_xy(v_cmd, lim.v_xy)
    v[:, 2] = np.clip(v[:, 2], -lim.v_dn, lim.v_up)
    return v


def step(pos: np.ndarray, vel: np.ndarray, v_cmd: np.ndarray, armed: np.ndarray, frozen: np.ndarray,
         lim: Limits, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Advance every vehicle by dt [s]. pos, vel, v_cmd: shape=(N, 3) world ENU [m], [m/s]; armed,
    frozen: shape=(N,) bool. Returns (pos, vel, acc) new arrays; acc [m/s^2] is what was applied."""
    v_target = limit_velocity(v_cmd, lim)
    acc = (v_target - vel) / lim.tau[:, None]
    acc = _clip_norm_xy(acc, lim.a_hor)
    acc[:, 2] = np.clip(acc[:, 2], -lim.a_dn, lim.a_up)
    # Never overshoot the target within one step (the first-order response is exact only for dt << tau).
    acc = np.where(np.abs(acc * dt) > np.abs(v_target - vel), (v_target - vel) / dt, acc)
    unpowered = ~armed
    acc[unpowered] = (0.0, 0.0, -GRAVITY)
    acc[frozen] = 0.0
    new_vel = vel + acc * dt
    new_vel[frozen] = 0.0
    new_pos = pos + new_vel * dt
    # Ground contact: nothing goes below z = 0; a vehicle on the ground that is not climbing stands still.
    grounded = new_pos[:, 2] <= 0.0
    new_pos[grounded, 2] = 0.0
    resting = grounded & (new_vel[:, 2] <= 0.0)
    new_vel[resting] = 0.0
    acc[resting] = 0.0
    return new_pos, new_vel, acc


def tilt_from_accel(acc_enu: np.ndarray, yaw_ned: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(roll, pitch) [rad] of a multicopter producing horizontal acceleration `acc_enu: shape=(N, 3)`."""
    a_n, a_e = acc_enu[:, 1], acc_enu[:, 0]
    c, s = np.cos(yaw_ned), np.sin(yaw_ned)
    a_fwd = a_n * c + a_e * s
    a_right = -a_n * s + a_e * c
    return np.arctan2(a_right, GRAVITY), -np.arctan2(a_fwd, GRAVITY)
