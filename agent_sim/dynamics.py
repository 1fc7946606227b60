"""Vectorised multicopter motion: all vehicles in one step, no per-vehicle Python loop.

Velocity setpoints are tracked with a first-order response (time constant tau), the resulting
acceleration is limited (horizontal norm, up, down), the commanded velocity is limited (horizontal
norm, climb, descent). The ground (world z = 0) stops a descending vehicle; a disarmed vehicle above
it falls. Attitude is the tilt that produces the horizontal acceleration (small-angle multicopter).
World frame ENU throughout; yaw here is NED yaw (from north, clockwise) as PX4 reports it.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["GRAVITY", "Limits", "step", "tilt_from_accel", "warm_up"]

GRAVITY = 9.80665


class Limits:
    """Per-vehicle limits, each shape=(N,): speeds [m/s], accelerations [m/s^2], tau [s]."""

    __slots__ = ("a_dn", "a_hor", "a_up", "tau", "v_dn", "v_up", "v_xy")

    def __init__(self, v_xy, v_up, v_dn, a_hor, a_up, a_dn, tau):
        self.v_xy, self.v_up, self.v_dn = v_xy, v_up, v_dn
        self.a_hor, self.a_up, self.a_dn, self.tau = a_hor, a_up, a_dn, tau


def step(pos: np.ndarray, vel: np.ndarray, v_cmd: np.ndarray, armed: np.ndarray, frozen: np.ndarray,
         lim: Limits, dt: float, wind: np.ndarray | None = None, drag: float | np.ndarray = 0.0
         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Advance every vehicle by dt [s]. pos, vel, v_cmd: shape=(N, 3) world ENU [m], [m/s]; armed,
    frozen: shape=(N,) bool; wind: shape=(N, 3) world ENU [m/s] (None: calm), acting in the air as linear
    drag, drag * (wind - vel) [m/s^2] horizontally (drag [1/s], one for all or shape=(N,)). Returns (pos, vel,
    acc) new arrays; acc [m/s^2] is what was applied."""
    f = np.ascontiguousarray
    wind = np.zeros((len(pos), 3)) if wind is None else f(wind, dtype=float)
    return _step(f(pos, dtype=float), f(vel, dtype=float), f(v_cmd, dtype=float), f(armed, dtype=np.bool_),
                 f(frozen, dtype=np.bool_), f(lim.v_xy, dtype=float), f(lim.v_up, dtype=float),
                 f(lim.v_dn, dtype=float), f(lim.a_hor, dtype=float), f(lim.a_up, dtype=float),
                 f(lim.a_dn, dtype=float), f(lim.tau, dtype=float), float(dt), wind,
                 np.broadcast_to(np.asarray(drag, dtype=float), (len(pos),)).copy())


def warm_up() -> None:
    """Compile the step (or load it from numba's cache) now, so that the first tick is not late."""
    one = np.ones(1)
    step(np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 3)), np.ones(1, dtype=bool), np.zeros(1, dtype=bool),
         Limits(one, one, one, one, one, one, one), 0.01)


# One compiled loop over the vehicles: with a handful of vehicles a tick's cost was the number of numpy
# calls, not their size, and this step is most of a tick.
@njit(cache=True)
def _step(pos, vel, v_cmd, armed, frozen, v_xy, v_up, v_dn, a_hor, a_up, a_dn, tau, dt, wind, drag):
    n = pos.shape[0]
    new_pos = np.empty((n, 3))
    new_vel = np.empty((n, 3))
    acc = np.empty((n, 3))
    for i in range(n):
        # The commanded velocity within the horizontal, climb and descent limits.
        tx, ty = v_cmd[i, 0], v_cmd[i, 1]
        h = math.hypot(tx, ty)
        if h > v_xy[i]:
            k = v_xy[i] / max(h, 1e-12)
            tx, ty = tx * k, ty * k
        tz = min(max(v_cmd[i, 2], -v_dn[i]), v_up[i])
        # First-order response, acceleration limited.
        ax, ay, az = (tx - vel[i, 0]) / tau[i], (ty - vel[i, 1]) / tau[i], (tz - vel[i, 2]) / tau[i]
        h = math.hypot(ax, ay)
        if h > a_hor[i]:
            k = a_hor[i] / max(h, 1e-12)
            ax, ay = ax * k, ay * k
        az = min(max(az, -a_dn[i]), a_up[i])
        # Never overshoot the target within one step (the first-order response is exact only for dt << tau).
        if abs(ax * dt) > abs(tx - vel[i, 0]):
            ax = (tx - vel[i, 0]) / dt
        if abs(ay * dt) > abs(ty - vel[i, 1]):
            ay = (ty - vel[i, 1]) / dt
        if abs(az * dt) > abs(tz - vel[i, 2]):
            az = (tz - vel[i, 2]) / dt
        if not armed[i]:
            ax, ay, az = 0.0, 0.0, -GRAVITY
        # Wind: an external force on the airframe, after the controller's limits (on the ground the contact
        # below stops it).
        ax += drag[i] * (wind[i, 0] - vel[i, 0])
        ay += drag[i] * (wind[i, 1] - vel[i, 1])
        if frozen[i]:
            ax, ay, az = 0.0, 0.0, 0.0
            vx, vy, vz = 0.0, 0.0, 0.0
        else:
            vx, vy, vz = vel[i, 0] + ax * dt, vel[i, 1] + ay * dt, vel[i, 2] + az * dt
        px, py, pz = pos[i, 0] + vx * dt, pos[i, 1] + vy * dt, pos[i, 2] + vz * dt
        # Ground contact: nothing goes below z = 0; a vehicle on the ground that is not climbing stands still.
        if pz <= 0.0:
            pz = 0.0
            if vz <= 0.0:
                vx, vy, vz = 0.0, 0.0, 0.0
                ax, ay, az = 0.0, 0.0, 0.0
        new_pos[i, 0], new_pos[i, 1], new_pos[i, 2] = px, py, pz
        new_vel[i, 0], new_vel[i, 1], new_vel[i, 2] = vx, vy, vz
        acc[i, 0], acc[i, 1], acc[i, 2] = ax, ay, az
    return new_pos, new_vel, acc


def tilt_from_accel(acc_enu: np.ndarray, yaw_ned: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(roll, pitch) [rad] of a multicopter producing horizontal acceleration `acc_enu: shape=(N, 3)`."""
    a_n, a_e = acc_enu[:, 1], acc_enu[:, 0]
    c, s = np.cos(yaw_ned), np.sin(yaw_ned)
    a_fwd = a_n * c + a_e * s
    a_right = -a_n * s + a_e * c
    return np.arctan2(a_right, GRAVITY), -np.arctan2(a_fwd, GRAVITY)
