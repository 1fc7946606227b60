"""The vehicles' state and PX4-like autopilot logic, as arrays over the fleet.

Modes, arming, setpoints and failsafes of all vehicles are arrays; each tick the mode logic and the
velocity command are computed for everyone at once, and the handful of vehicles whose mode changes are
reported back as events (so the simulator can send a heartbeat at once). World frame ENU [m, m/s];
`yaw` is NED yaw [rad] as PX4 reports it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from protocol.mavlink import (
    MAV_FRAME_BODY_NED,
    MAV_FRAME_BODY_OFFSET_NED,
    MAV_FRAME_LOCAL_NED,
    MAV_FRAME_LOCAL_OFFSET_NED,
    MAV_SEVERITY_CRITICAL,
    MAV_SEVERITY_INFO,
    MAV_SEVERITY_WARNING,
    TypeMask,
)
from protocol.px4 import Px4Mode

from . import dynamics
from .params import ParamTable

__all__ = ["MODES", "Fleet", "ModeEvent"]

MODES = list(Px4Mode)
M = {mode: k for k, mode in enumerate(MODES)}
# COM_OBL_RC_ACT value -> mode (PX4: 0 Position, 1 Altitude, 2 Manual, 3 Return, 4 Land, 5 Hold).
FAILSAFE_MODES = [Px4Mode.POSCTL, Px4Mode.ALTCTL, Px4Mode.MANUAL, Px4Mode.AUTO_RTL, Px4Mode.AUTO_LAND,
                  Px4Mode.AUTO_LOITER]
# NAV_DLL_ACT value -> mode (PX4: 0 disabled, 1 Hold, 2 Return, 3 Land; 5 Terminate, 6 Disarm not simulated).
DLL_MODES = {1: Px4Mode.AUTO_LOITER, 2: Px4Mode.AUTO_RTL, 3: Px4Mode.AUTO_LAND}
# GF_ACTION value -> mode (PX4: 0 none, 1 warning, 2 Hold, 3 Return, 4 Terminate, 5 Land).
GF_MODES = {2: Px4Mode.AUTO_LOITER, 3: Px4Mode.AUTO_RTL, 5: Px4Mode.AUTO_LAND}
GF_WARN, GF_TERMINATE = 1, 4
RC_DISABLED = 4  # COM_RC_IN_MODE: stick input disabled
NO_DATA_LINK = "No connection to the ground control station"  # PX4's preflight check (rcAndDataLinkCheck)
HOLD_LUT = np.zeros(len(MODES), dtype=bool)  # mode index -> holds position
HOLD_LUT[[M[Px4Mode.POSCTL], M[Px4Mode.ALTCTL], M[Px4Mode.MANUAL], M[Px4Mode.AUTO_LOITER]]] = True

_M_TAKEOFF, _M_LAND, _M_RTL, _M_OFFBOARD = (M[Px4Mode.AUTO_TAKEOFF], M[Px4Mode.AUTO_LAND], M[Px4Mode.AUTO_RTL],
                                            M[Px4Mode.OFFBOARD])

KP_POS = 1.0  # [1/s] position hold gain
KP_YAW = 2.0  # [1/s]
LANDED_Z = 0.02  # [m] below this a vehicle counts as on the ground
MAX_ABS_POSITION = 1e5  # [m] setpoints beyond this are absurd and refused
MAX_ABS_VELOCITY = 100.0  # [m/s] setpoints beyond this are absurd and refused

_POS_BITS = (int(TypeMask.X_IGNORE), int(TypeMask.Y_IGNORE), int(TypeMask.Z_IGNORE))
_VEL_BITS = (int(TypeMask.VX_IGNORE), int(TypeMask.VY_IGNORE), int(TypeMask.VZ_IGNORE))
_YAW_BIT = int(TypeMask.YAW_IGNORE)
_YAW_RATE_BIT = int(TypeMask.YAW_RATE_IGNORE)
_FRAMES = (MAV_FRAME_LOCAL_NED, MAV_FRAME_LOCAL_OFFSET_NED, MAV_FRAME_BODY_NED, MAV_FRAME_BODY_OFFSET_NED)


@dataclass
class ModeEvent:
    i: int
    mode: Px4Mode
    reason: str


class Fleet:
    """State of N vehicles. Arrays: pos, vel, acc shape=(N, 3) world ENU; yaw shape=(N,) NED [rad]."""

    def __init__(self, starts: np.ndarray, params: ParamTable):
        n = len(starts)
        self.n = n
        self.params = params
        self.spawn = np.array(starts, dtype=np.float64)
        self.pos = self.spawn.copy()
        self.vel = np.zeros((n, 3))
        self.acc = np.zeros((n, 3))
        self.yaw = np.zeros(n)
        self.yaw_rate = np.zeros(n)
        self.armed = np.zeros(n, dtype=bool)
        self.mode = np.full(n, M[Px4Mode.AUTO_LOITER], dtype=np.int16)  # PX4 boots into Hold on ground
        self.hold = self.spawn.copy()
        self.takeoff_z = np.zeros(n)
        self.arm_time = np.zeros(n)
        self.landed_since = np.zeros(n)
        self.flown = np.zeros(n, dtype=bool)  # took off since the last arming
        self.frozen = np.zeros(n, dtype=bool)  # removed by a fault: motion stops
        self.wind = np.zeros((n, 3))  # [m/s] world ENU, acting as drag (agent_sim.faults; written in place)
        self.drag = np.zeros(n)  # [1/s] the airframe's linear drag in the wind (0: no wind set)
        self._was_landed = np.ones(n, dtype=bool)
        self._landed: np.ndarray | None = None
        # Latest valid offboard setpoint, already converted to world ENU; NaN where not given.
        self.sp_time = np.full(n, -math.inf)
        self.sp_pos = np.full((n, 3), np.nan)
        self.sp_vel = np.full((n, 3), np.nan)
        self.sp_yaw = np.full(n, np.nan)
        self.sp_yaw_rate = np.full(n, np.nan)
        # The data link, as PX4's commander sees it: the last GCS HEARTBEAT, and whether the link counts
        # as lost (PX4 boots with it lost; the first GCS heartbeat makes it present).
        self.gcs_seen = np.full(n, -math.inf)
        self.dl_lost = np.ones(n, dtype=bool)
        self.fence_breached = np.zeros(n, dtype=bool)  # outside GF_MAX_HOR_DIST / GF_MAX_VER_DIST at the last tick
        self.notices: list[tuple[int, int, str]] = []  # (vehicle, MAV_SEVERITY, STATUSTEXT) to send

    # ----- queries -------------------------------------------------------------------------------
    def mode_of(self, i: int) -> Px4Mode:
        return MODES[int(self.mode[i])]

    def landed(self) -> np.ndarray:
        """shape=(N,) bool: on the ground. Cached until the next physics step changes the state."""
        if self._landed is None:
            self._landed = (self.pos[:, 2] <= LANDED_Z) & (self.vel[:, 2] <= 0.05)
        return self._landed

    def local_ned(self) -> tuple[np.ndarray, np.ndarray]:
        """Position and velocity in each vehicle's local NED frame (origin at its spawn point, as PX4's
        EKF origin), shape=(N, 3) each."""
        d = self.pos - self.spawn
        return np.stack([d[:, 1], d[:, 0], -d[:, 2]], axis=1), np.stack(
            [self.vel[:, 1], self.vel[:, 0], -self.vel[:, 2]], axis=1)

    def data_link_required(self) -> np.ndarray:
        """shape=(N,) bool: arming needs a data link. PX4 asks for RC or a data link; the simulator has no RC,
        so a data link, unless stick input is disabled (COM_RC_IN_MODE 4) and NAV_DLL_ACT is 0."""
        P = self.params
        return (P["COM_RC_IN_MODE"] != RC_DISABLED) | (P["NAV_DLL_ACT"] > 0)

    def armable(self, t: float) -> np.ndarray:
        """shape=(N,) bool: the preflight checks pass (SYS_STATUS's pre-arm bit)."""
        link = ~self.dl_lost & (t - self.gcs_seen <= self.params["COM_DL_LOSS_T"])
        return link | ~self.data_link_required()

    def arming_refusal(self, i: int, t: float) -> str | None:
        """Why PX4's preflight checks refuse to arm vehicle i, or None."""
        return None if self.armable(t)[i] else NO_DATA_LINK

    def offboard_fresh(self, i: int, t: float) -> bool:
        return t - self.sp_time[i] <= self.params["COM_OF_LOSS_T"][i]

    # ----- commands (one vehicle) ----------------------------------------------------------------
    def set_mode(self, i: int, mode: Px4Mode, t: float) -> None:
        self.mode[i] = M[mode]
        if mode in (Px4Mode.POSCTL, Px4Mode.ALTCTL, Px4Mode.MANUAL, Px4Mode.AUTO_LOITER):
            self.hold[i] = self.pos[i]
        if mode is Px4Mode.AUTO_TAKEOFF:
            self.hold[i] = self.pos[i]

    def arm(self, i: int, t: float) -> None:
        self.armed[i] = True
        self.arm_time[i] = t
        self.flown[i] = False
        self.hold[i] = self.pos[i]

    def disarm(self, i: int) -> None:
        self.armed[i] = False

    def start_takeoff(self, i: int, alt_above_home: float, t: float) -> None:
        self.takeoff_z[i] = self.spawn[i, 2] + alt_above_home
        self.set_mode(i, Px4Mode.AUTO_TAKEOFF, t)

    def accept_setpoint(self, i: int, t: float, frame: int, mask: int, pos_ned: tuple, vel_ned: tuple,
                        yaw: float, yaw_rate: float) -> str | None:
        """Store a SET_POSITION_TARGET_LOCAL_NED. Returns None if accepted, else why it was refused.

        Plain floats and int bit tests: this runs for every setpoint of every vehicle, and numpy or
        IntFlag on 3-vectors costs more than the arithmetic."""
        use_pos = [not mask & bit for bit in _POS_BITS]
        use_vel = [not mask & bit for bit in _VEL_BITS]
        use_yaw = not mask & _YAW_BIT
        use_rate = not mask & _YAW_RATE_BIT
        if frame not in _FRAMES:
            return f"coordinate_frame {frame} is not supported (1, 7, 8, 9 are)"
        if not any(use_pos) and not any(use_vel) and not use_yaw and not use_rate:
            return f"type_mask {mask} ignores position, velocity and yaw: nothing to track"
        p = [float(pos_ned[k]) if use_pos[k] else 0.0 for k in range(3)]
        v = [float(vel_ned[k]) if use_vel[k] else 0.0 for k in range(3)]
        if not (all(map(math.isfinite, p)) and all(map(math.isfinite, v))
                and (not use_yaw or math.isfinite(yaw)) and (not use_rate or math.isfinite(yaw_rate))):
            return "non-finite value in a field the type_mask uses"
        if max(map(abs, p)) > MAX_ABS_POSITION or max(map(abs, v)) > MAX_ABS_VELOCITY:
            return (f"absurd setpoint (|position| > {MAX_ABS_POSITION:g} m or "
                    f"|velocity| > {MAX_ABS_VELOCITY:g} m/s)")
        if frame in (MAV_FRAME_BODY_NED, MAV_FRAME_BODY_OFFSET_NED):
            # Body frame: x forward, y right, z down, rotated by the vehicle's yaw into NED.
            c, sn = math.cos(self.yaw[i]), math.sin(self.yaw[i])
            p = [c * p[0] - sn * p[1], sn * p[0] + c * p[1], p[2]]
            v = [c * v[0] - sn * v[1], sn * v[0] + c * v[1], v[2]]
        # NED (north, east, down) -> world ENU (east, north, up): NED axis k is world axis (1, 0, 2)[k].
        origin = (self.spawn if frame == MAV_FRAME_LOCAL_NED else self.pos)[i].tolist()  # local vs offset frames
        nan = math.nan
        pw = [nan, nan, nan]
        vw = [nan, nan, nan]
        for k, (wk, sign) in enumerate(((1, 1.0), (0, 1.0), (2, -1.0))):
            if use_pos[k]:
                pw[wk] = sign * p[k] + origin[wk]
            if use_vel[k]:
                vw[wk] = sign * v[k]
        self.sp_pos[i], self.sp_vel[i] = pw, vw
        self.sp_yaw[i] = yaw if use_yaw else np.nan
        self.sp_yaw_rate[i] = yaw_rate if use_rate else np.nan
        self.sp_time[i] = t
        return None

    def on_gcs_heartbeat(self, i: int, t: float) -> None:
        """A HEARTBEAT of type MAV_TYPE_GCS reached vehicle i: its data link is up."""
        if self.dl_lost[i] and self.gcs_seen[i] > -math.inf:
            self.notices.append((i, MAV_SEVERITY_INFO, "Data link regained"))
        self.gcs_seen[i] = t
        self.dl_lost[i] = False

    # ----- the tick (all vehicles) ---------------------------------------------------------------
    def update_modes(self, t: float) -> list[ModeEvent]:
        """Mode transitions PX4 makes by itself: offboard loss, takeoff done, touchdown, auto-disarm."""
        ev: list[ModeEvent] = []
        P = self.params
        landed = self.landed()
        armed = self.armed
        # Offboard loss: no setpoint for COM_OF_LOSS_T -> the COM_OBL_RC_ACT mode.
        lost = armed & (self.mode == M[Px4Mode.OFFBOARD]) & (t - self.sp_time > P["COM_OF_LOSS_T"])
        for i in np.flatnonzero(lost) if lost.any() else ():
            act = int(P["COM_OBL_RC_ACT"][i])
            mode = FAILSAFE_MODES[act] if 0 <= act < len(FAILSAFE_MODES) else Px4Mode.AUTO_LAND
            self.set_mode(int(i), mode, t)
            ev.append(ModeEvent(int(i), mode, f"offboard setpoints lost for > {P['COM_OF_LOSS_T'][i]:g} s"))
        # Data link loss: no GCS heartbeat for COM_DL_LOSS_T -> the NAV_DLL_ACT mode, if armed and not
        # landing already (PX4 ignores the loss in Land).
        gone = ~self.dl_lost & (t - self.gcs_seen > P["COM_DL_LOSS_T"])
        for i in np.flatnonzero(gone) if gone.any() else ():
            k = int(i)
            self.dl_lost[k] = True
            self.notices.append((k, MAV_SEVERITY_INFO, "Connection to ground station lost"))
            dll = DLL_MODES.get(int(P["NAV_DLL_ACT"][k]))
            if dll is None or not armed[k] or self.mode[k] == M[Px4Mode.AUTO_LAND]:
                continue
            why = f"no GCS heartbeat for > {P['COM_DL_LOSS_T'][k]:g} s (NAV_DLL_ACT {int(P['NAV_DLL_ACT'][k])})"
            self.notices.append((k, MAV_SEVERITY_WARNING, f"Failsafe activated: {NO_DATA_LINK}, "
                                 f"switching to {dll.label}"))
            if self.mode[k] != M[dll]:
                self.set_mode(k, dll, t)
                ev.append(ModeEvent(k, dll, why))
        ev += self._geofence(t)
        # Takeoff reached its altitude -> Hold (AUTO.LOITER), as PX4 does.
        done = (self.mode == M[Px4Mode.AUTO_TAKEOFF]) & armed & (self.pos[:, 2] >= self.takeoff_z - 0.05)
        for i in np.flatnonzero(done) if done.any() else ():
            self.set_mode(int(i), Px4Mode.AUTO_LOITER, t)
            ev.append(ModeEvent(int(i), Px4Mode.AUTO_LOITER, "takeoff altitude reached"))
        airborne = ~landed
        self.flown |= armed & airborne & (self.pos[:, 2] > 0.3)
        self.landed_since = np.where(landed & ~self._was_landed, t, self.landed_since)
        self._was_landed = landed
        # Auto-disarm on the ground: COM_DISARM_LAND after a landing, COM_DISARM_PRFLT after arming.
        limit = np.where(self.flown, P["COM_DISARM_LAND"], P["COM_DISARM_PRFLT"])
        since = np.maximum(self.landed_since, self.arm_time)
        auto_disarm = (armed & landed & (self.mode != M[Px4Mode.AUTO_TAKEOFF]) & (limit > 0)
                       & (t - since > limit) & ~self.frozen)
        for i in np.flatnonzero(auto_disarm) if auto_disarm.any() else ():
            k = int(i)
            self.disarm(k)
            if self.mode[k] in (M[Px4Mode.AUTO_LAND], M[Px4Mode.AUTO_RTL]):
                self.set_mode(k, Px4Mode.AUTO_LOITER, t)
            ev.append(ModeEvent(k, self.mode_of(k), "auto-disarmed on the ground"))
        return ev

    def _geofence(self, t: float) -> list[ModeEvent]:
        """PX4's distance geofence about home (the spawn point): GF_MAX_HOR_DIST horizontally, GF_MAX_VER_DIST
        above home (0: off). A breach while armed in the air, once per excursion: PX4's critical text, then
        GF_ACTION (1 the text only, 2 Hold, 3 Return, 5 Land, 4 flight termination: disarmed, it falls)."""
        P = self.params
        hor, ver, action = P["GF_MAX_HOR_DIST"], P["GF_MAX_VER_DIST"], P["GF_ACTION"]
        if not ((hor > 0) | (ver > 0)).any():
            self.fence_breached[:] = False
            return []
        d = self.pos - self.spawn
        over_h = (hor > 0) & (np.hypot(d[:, 0], d[:, 1]) > hor)
        over_v = (ver > 0) & (d[:, 2] > ver)
        out = (over_h | over_v) & self.armed & ~self.landed()
        new = out & ~self.fence_breached & (action > 0)
        self.fence_breached = out
        ev: list[ModeEvent] = []
        for i in np.flatnonzero(new) if new.any() else ():
            k = int(i)
            text = (f"Maximum distance from home reached ({hor[k]:.5f})" if over_h[k] else
                    f"Maximum altitude above home reached ({ver[k]:.5f})")  # PX4 navigator's geofence texts
            self.notices.append((k, MAV_SEVERITY_CRITICAL, text))
            act = int(action[k])
            why = f"geofence breach (GF_ACTION {act})"
            if act == GF_TERMINATE:
                self.notices.append((k, MAV_SEVERITY_CRITICAL, "Geofence violation: flight termination"))
                self.disarm(k)
                ev.append(ModeEvent(k, self.mode_of(k), why + ": flight termination"))
            elif act in GF_MODES and self.mode[k] != M[GF_MODES[act]] and self.mode[k] != M[Px4Mode.AUTO_LAND]:
                mode = GF_MODES[act]
                self.notices.append((k, MAV_SEVERITY_WARNING, f"Geofence violation: switching to {mode.label}"))
                self.set_mode(k, mode, t)
                ev.append(ModeEvent(k, mode, why))
        return ev

    def velocity_command(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Commanded velocity shape=(N, 3) world ENU [m/s] and yaw rate shape=(N,) [rad/s] by mode."""
        P = self.params
        f = np.ascontiguousarray
        return _velocity_command(
            f(self.mode, dtype=np.int64), HOLD_LUT, M[Px4Mode.AUTO_TAKEOFF], M[Px4Mode.AUTO_LAND],
            M[Px4Mode.AUTO_RTL], M[Px4Mode.OFFBOARD], self.pos, self.hold, self.spawn, self.takeoff_z,
            self.armed, self.sp_vel, self.sp_pos, self.sp_yaw, self.sp_yaw_rate, self.yaw,
            f(P["MPC_TKO_SPEED"], dtype=float), f(P["MPC_LAND_SPEED"], dtype=float),
            f(P["MPC_YAWRAUTO_MAX"], dtype=float))

    def warm_up(self) -> None:
        """Compile (or load from numba's cache) the per-tick loops now, not during the first tick: a tick of
        a copy of the fleet (this one's state is left as it is)."""
        self.velocity_command(0.0)
        dynamics.warm_up()
        twin = Fleet(self.spawn[:1], ParamTable(1))
        twin.step(0.0, 0.01)
        from .messages import _local_ned  # (messages imports this module)

        _local_ned(twin.pos, twin.spawn, twin.vel)

    def limits(self) -> dynamics.Limits:
        P = self.params
        return dynamics.Limits(P["MPC_XY_VEL_MAX"], P["MPC_Z_VEL_MAX_UP"], P["MPC_Z_VEL_MAX_DN"],
                               P["MPC_ACC_HOR"], P["MPC_ACC_UP_MAX"], P["MPC_ACC_DOWN_MAX"], P["SIM_VEL_TAU"])

    def step(self, t: float, dt: float) -> list[ModeEvent]:
        """One physics tick for everyone: mode logic, velocity command, motion. Returns mode events.

        Most ticks change no mode: one compiled call (`_quiet_step`) finds that, does update_modes'
        bookkeeping and the motion; only when some transition is due does update_modes itself run, then the
        motion (`_advance`). The motion is the arithmetic of velocity_command, dynamics.step and the yaw
        update; pos, vel, acc, yaw and yaw_rate are updated in place."""
        P = self.params.values  # (the arrays themselves: ParamTable changes them in place)
        landed = self.landed()
        motion = (self.mode, HOLD_LUT, _M_TAKEOFF, _M_LAND, _M_RTL, _M_OFFBOARD, self.pos, self.vel, self.acc,
                  self.yaw, self.yaw_rate, self.hold, self.spawn, self.takeoff_z, self.armed, self.frozen, self.sp_vel,
                  self.sp_pos, self.sp_yaw, self.sp_yaw_rate, P["MPC_TKO_SPEED"], P["MPC_LAND_SPEED"],
                  P["MPC_YAWRAUTO_MAX"], P["MPC_XY_VEL_MAX"], P["MPC_Z_VEL_MAX_UP"], P["MPC_Z_VEL_MAX_DN"],
                  P["MPC_ACC_HOR"], P["MPC_ACC_UP_MAX"], P["MPC_ACC_DOWN_MAX"], P["SIM_VEL_TAU"], float(dt), self.wind,
                  self.drag)
        new_landed = _quiet_step(t, landed, self._was_landed, self.sp_time, self.dl_lost, self.gcs_seen, self.flown,
                                 self.landed_since, self.arm_time, self.fence_breached, P["COM_OF_LOSS_T"],
                                 P["COM_DL_LOSS_T"], P["GF_MAX_HOR_DIST"], P["GF_MAX_VER_DIST"], P["GF_ACTION"],
                                 P["COM_DISARM_LAND"], P["COM_DISARM_PRFLT"], *motion)
        if new_landed.shape[0] == self.n:
            ev: list[ModeEvent] = []
            self._was_landed = landed
        else:  # a transition is due: update_modes, then the motion
            ev = self.update_modes(t)
            new_landed = _advance(*motion)
        self._landed = new_landed
        return ev


# The per-mode velocity law, one compiled loop over the vehicles (a tick with a handful of vehicles cost
# its number of numpy calls, not their size).
@njit(cache=True)
def _velocity_command(mode, hold_lut, m_tko, m_land, m_rtl, m_off, pos, hold, spawn, takeoff_z, armed, sp_vel,
                      sp_pos, sp_yaw, sp_yaw_rate, yaw, tko_speed, land_speed, yaw_rate_max_deg):
    n = pos.shape[0]
    v = np.zeros((n, 3))
    yr = np.zeros(n)
    for i in range(n):
        if not armed[i]:
            continue
        md = mode[i]
        hx = KP_POS * (hold[i, 0] - pos[i, 0])
        hy = KP_POS * (hold[i, 1] - pos[i, 1])
        hz = KP_POS * (hold[i, 2] - pos[i, 2])
        if hold_lut[md]:
            v[i, 0], v[i, 1], v[i, 2] = hx, hy, hz
        elif md == m_tko:  # climb at MPC_TKO_SPEED, slowing near the target; hold horizontally
            v[i, 0], v[i, 1] = hx, hy
            v[i, 2] = min(tko_speed[i], 1.5 * (takeoff_z[i] - pos[i, 2]) + 0.2)
        elif md == m_land:  # descend at MPC_LAND_SPEED, hold horizontally
            v[i, 0], v[i, 1], v[i, 2] = hx, hy, -land_speed[i]
        elif md == m_rtl:  # simplified RTL: back above the spawn point at the current altitude, then land
            ex, ey = spawn[i, 0] - pos[i, 0], spawn[i, 1] - pos[i, 1]
            v[i, 0], v[i, 1] = KP_POS * ex, KP_POS * ey
            v[i, 2] = 0.0 if math.hypot(ex, ey) > 0.5 else -land_speed[i]
        elif md == m_off:  # velocity setpoint plus a P term toward any position setpoint; yaw or yaw rate
            for c in range(3):
                sv = 0.0 if math.isnan(sp_vel[i, c]) else sp_vel[i, c]
                spp = 0.0 if math.isnan(sp_pos[i, c]) else KP_POS * (sp_pos[i, c] - pos[i, c])
                v[i, c] = sv + spp
            if not math.isnan(sp_yaw_rate[i]):
                rate = sp_yaw_rate[i]
            elif not math.isnan(sp_yaw[i]):
                rate = KP_YAW * ((sp_yaw[i] - yaw[i] + math.pi) % (2 * math.pi) - math.pi)
            else:
                rate = 0.0
            ymax = math.radians(yaw_rate_max_deg[i])
            yr[i] = min(max(rate, -ymax), ymax)
    return v, yr


# update_modes' transitions, checked all at once: True when none is due at time t (no offboard or data link
# loss, no new geofence breach, no takeoff done, no auto-disarm), after doing what update_modes does on such
# a tick (flown, landed_since, fence_breached); False, changing nothing, when update_modes must run. The
# conditions are update_modes' own, evaluated on the same state (nothing changes before the first event).
@njit(cache=True)
def _quiet_modes(t, landed, was_landed, armed, mode, frozen, pos, spawn, sp_time, dl_lost, gcs_seen, takeoff_z, flown,
                 landed_since, arm_time, fence_breached, of_loss_t, dl_loss_t, gf_hor, gf_ver, gf_action, disarm_land,
                 disarm_prflt, m_off, m_tko):
    n = pos.shape[0]
    for i in range(n):
        if armed[i] and mode[i] == m_off and t - sp_time[i] > of_loss_t[i]:
            return False
        if not dl_lost[i] and t - gcs_seen[i] > dl_loss_t[i]:
            return False
        dx, dy, dz = pos[i, 0] - spawn[i, 0], pos[i, 1] - spawn[i, 1], pos[i, 2] - spawn[i, 2]
        over = (gf_hor[i] > 0 and math.hypot(dx, dy) > gf_hor[i]) or (gf_ver[i] > 0 and dz > gf_ver[i])
        if over and armed[i] and not landed[i] and not fence_breached[i] and gf_action[i] > 0:
            return False
        if mode[i] == m_tko and armed[i] and pos[i, 2] >= takeoff_z[i] - 0.05:
            return False
        fl = flown[i] or (armed[i] and not landed[i] and pos[i, 2] > 0.3)
        ls = t if landed[i] and not was_landed[i] else landed_since[i]
        limit = disarm_land[i] if fl else disarm_prflt[i]
        if (armed[i] and landed[i] and mode[i] != m_tko and limit > 0 and t - max(ls, arm_time[i]) > limit
                and not frozen[i]):
            return False
    for i in range(n):
        if armed[i] and not landed[i] and pos[i, 2] > 0.3:
            flown[i] = True
        if landed[i] and not was_landed[i]:
            landed_since[i] = t
        dx, dy, dz = pos[i, 0] - spawn[i, 0], pos[i, 1] - spawn[i, 1], pos[i, 2] - spawn[i, 2]
        over = (gf_hor[i] > 0 and math.hypot(dx, dy) > gf_hor[i]) or (gf_ver[i] > 0 and dz > gf_ver[i])
        fence_breached[i] = over and armed[i] and not landed[i]
    return True


# A tick of Fleet.step in one compiled call when no mode transition is due: _quiet_modes, then _advance.
# Returns the new landed array; an empty one (nothing changed) when update_modes must run first.
@njit(cache=True)
def _quiet_step(t, landed, was_landed, sp_time, dl_lost, gcs_seen, flown, landed_since, arm_time, fence_breached,
                of_loss_t, dl_loss_t, gf_hor, gf_ver, gf_action, disarm_land, disarm_prflt, mode, hold_lut, m_tko,
                m_land, m_rtl, m_off, pos, vel, acc, yaw, yaw_rate, hold, spawn, takeoff_z, armed, frozen, sp_vel,
                sp_pos, sp_yaw, sp_yaw_rate, tko_speed, land_speed, yaw_rate_max_deg, v_xy, v_up, v_dn, a_hor, a_up,
                a_dn, tau, dt, wind, drag):
    if not _quiet_modes(t, landed, was_landed, armed, mode, frozen, pos, spawn, sp_time, dl_lost, gcs_seen, takeoff_z,
                        flown, landed_since, arm_time, fence_breached, of_loss_t, dl_loss_t, gf_hor, gf_ver, gf_action,
                        disarm_land, disarm_prflt, m_off, m_tko):
        return np.empty(0, dtype=np.bool_)
    return _advance(mode, hold_lut, m_tko, m_land, m_rtl, m_off, pos, vel, acc, yaw, yaw_rate, hold, spawn, takeoff_z,
                    armed, frozen, sp_vel, sp_pos, sp_yaw, sp_yaw_rate, tko_speed, land_speed, yaw_rate_max_deg, v_xy,
                    v_up, v_dn, a_hor, a_up, a_dn, tau, dt, wind, drag)


# velocity_command, dynamics.step and the yaw update of Fleet.step in one compiled call: pos, vel, acc, yaw
# and yaw_rate updated in place; returns the new landed (Fleet.landed of the new state).
@njit(cache=True)
def _advance(mode, hold_lut, m_tko, m_land, m_rtl, m_off, pos, vel, acc, yaw, yaw_rate, hold, spawn, takeoff_z, armed,
             frozen, sp_vel, sp_pos, sp_yaw, sp_yaw_rate, tko_speed, land_speed, yaw_rate_max_deg, v_xy, v_up, v_dn,
             a_hor, a_up, a_dn, tau, dt, wind, drag):
    v_cmd, yr = _velocity_command(mode, hold_lut, m_tko, m_land, m_rtl, m_off, pos, hold, spawn, takeoff_z, armed,
                                  sp_vel, sp_pos, sp_yaw, sp_yaw_rate, yaw, tko_speed, land_speed, yaw_rate_max_deg)
    new_pos, new_vel, new_acc = dynamics._step(pos, vel, v_cmd, armed, frozen, v_xy, v_up, v_dn, a_hor, a_up, a_dn,
                                               tau, dt, wind, drag)
    n = pos.shape[0]
    landed = np.empty(n, dtype=np.bool_)
    two_pi = 2 * math.pi
    for i in range(n):
        for c in range(3):
            pos[i, c], vel[i, c], acc[i, c] = new_pos[i, c], new_vel[i, c], new_acc[i, c]
        landed[i] = pos[i, 2] <= LANDED_Z and vel[i, 2] <= 0.05
        yaw_rate[i] = 0.0 if frozen[i] or landed[i] else yr[i]
        yaw[i] = (yaw[i] + yaw_rate[i] * dt + math.pi) % two_pi - math.pi
    return landed
