"""What a vehicle does with each MAVLink message it receives: commands, setpoints, parameters, mission.

Every message with a target_system other than this vehicle's (and not 0, broadcast) is ignored, as
is anything addressed to a component the vehicle does not have. Commands are answered with a
COMMAND_ACK from the component that handles them (autopilot 1 or camera 100), UNSUPPORTED for what is
not implemented. Bad values are refused with a warning, never with an exception.
"""

from __future__ import annotations

import logging
import math
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import common as m

from protocol.camera import ZoomType, decode_zoom
from protocol.mavlink import (
    AUTOPILOT_COMPID,
    CAMERA_COMPID,
    MAV_SEVERITY_CRITICAL,
    MAV_SEVERITY_WARNING,
    MAV_TYPE_GCS,
    MavCmd,
    MavResult,
)
from protocol.px4 import MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, Px4Mode

from . import messages
from .params import INT32

if TYPE_CHECKING:
    from .sim import Simulator

__all__ = ["handle", "param_value"]

log = logging.getLogger("agent_sim")

CAMERA_COMMANDS = {MavCmd.SET_CAMERA_ZOOM, MavCmd.REQUEST_CAMERA_INFORMATION, MavCmd.REQUEST_CAMERA_SETTINGS,
                   MavCmd.REQUEST_CAMERA_CAPTURE_STATUS}
CAMERA_MESSAGES = {m.MAVLINK_MSG_ID_CAMERA_INFORMATION, m.MAVLINK_MSG_ID_CAMERA_SETTINGS,
                   m.MAVLINK_MSG_ID_CAMERA_FOV_STATUS, m.MAVLINK_MSG_ID_CAMERA_CAPTURE_STATUS}
SETTABLE_MODES = {Px4Mode.POSCTL, Px4Mode.ALTCTL, Px4Mode.MANUAL, Px4Mode.AUTO_TAKEOFF, Px4Mode.AUTO_LOITER,
                  Px4Mode.AUTO_RTL, Px4Mode.AUTO_LAND, Px4Mode.OFFBOARD}
FORCE_MAGIC = 21196  # param2 of MAV_CMD_COMPONENT_ARM_DISARM that forces it


def handle(sim: Simulator, i: int, msg) -> None:
    """Dispatch one valid message received by vehicle i."""
    sysid = i + 1
    target = getattr(msg, "target_system", 0)
    if target not in (0, sysid):
        return  # another vehicle's message on a shared link
    kind = msg.get_type()
    fn = _HANDLERS.get(kind)
    if fn is not None:
        fn(sim, i, msg)


# ----- commands -----------------------------------------------------------------------------------

def _command_long(sim: Simulator, i: int, msg) -> None:
    params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
    _command(sim, i, msg.command, params, msg.target_component, msg)


def _command_int(sim: Simulator, i: int, msg) -> None:
    # COMMAND_INT carries x, y as scaled integers and z as a float; our commands only read params 1-4, 7.
    params = [msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z]
    _command(sim, i, msg.command, params, msg.target_component, msg)


def _command(sim: Simulator, i: int, cmd: int, p: list[float], target_comp: int, msg) -> None:
    if target_comp == CAMERA_COMPID:
        camera = True
    elif target_comp == AUTOPILOT_COMPID:
        camera = False
    elif target_comp == 0:
        camera = cmd in CAMERA_COMMANDS or (cmd == MavCmd.REQUEST_MESSAGE and _num(p[0]) in CAMERA_MESSAGES)
    else:
        return  # no such component on this vehicle: no answer, as on a real system
    result = _camera_command(sim, i, cmd, p) if camera else _autopilot_command(sim, i, cmd, p)
    ack = m.MAVLink_command_ack_message(cmd, int(result), 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
    link = sim.links[i]
    link.send(ack, camera=camera)
    if result == MavResult.ACCEPTED:
        for after in sim.pending_after_ack:
            after()
    sim.pending_after_ack.clear()


def _num(x: float) -> int:
    return int(x) if math.isfinite(x) and abs(x) < 2**31 else -1


def _bad(sim: Simulator, i: int, cmd: int, why: str) -> MavResult:
    sim.warn.warning((i, "cmd", cmd), "vehicle %d: command %d refused: %s", i + 1, cmd, why)
    return MavResult.DENIED


def _autopilot_command(sim: Simulator, i: int, cmd: int, p: list[float]) -> MavResult:
    f = sim.fleet
    t = sim.t
    if cmd == MavCmd.COMPONENT_ARM_DISARM:
        if p[0] not in (0.0, 1.0):
            return _bad(sim, i, cmd, f"param1 must be 0 or 1, got {p[0]!r}")
        force = math.isfinite(p[1]) and int(p[1]) == FORCE_MAGIC
        if p[0] == 1.0:
            if not f.armed[i]:
                if not f.landed()[i] and not force:
                    return _bad(sim, i, cmd, "cannot arm in the air")
                why = None if force else f.arming_refusal(i, t)
                if why is not None:
                    # PX4's words: the failed preflight check, then the refusal; the ACK says 'not now'.
                    sim.send_statustext(i, MAV_SEVERITY_WARNING, f"Preflight Fail: {why}")
                    sim.send_statustext(i, MAV_SEVERITY_CRITICAL,
                                        "Arming denied: Resolve system health failures first")
                    sim.warn.warning((i, "arm"), "vehicle %d: arming denied: %s (no GCS HEARTBEAT within "
                                     "COM_DL_LOSS_T)", i + 1, why)
                    return MavResult.TEMPORARILY_REJECTED
                f.arm(i, t)
                sim.after_ack(lambda: sim.send_heartbeat(i))
            return MavResult.ACCEPTED
        if f.armed[i]:
            if not f.landed()[i] and not force:
                return _bad(sim, i, cmd, "cannot disarm in the air (param2 = 21196 forces)")
            f.disarm(i)
            sim.after_ack(lambda: sim.send_heartbeat(i))
        return MavResult.ACCEPTED
    if cmd == MavCmd.NAV_TAKEOFF:
        if not f.armed[i]:
            sim.warn.warning((i, "tko"), "vehicle %d: takeoff refused: not armed", i + 1)
            return MavResult.TEMPORARILY_REJECTED
        if not f.landed()[i] and f.mode_of(i) is not Px4Mode.AUTO_TAKEOFF:
            return _bad(sim, i, cmd, "already in the air")
        # PX4 reads param7 as an altitude above mean sea level; NaN means MIS_TAKEOFF_ALT above home.
        if math.isnan(p[6]):
            alt = float(sim.params["MIS_TAKEOFF_ALT"][i])
        elif math.isfinite(p[6]):
            alt = p[6] - (sim.origin.alt_m + f.spawn[i, 2])
            if not 0.5 <= alt <= 500.0:
                return _bad(sim, i, cmd, f"takeoff altitude {p[6]} m AMSL is {alt:.1f} m above home")
        else:
            return _bad(sim, i, cmd, f"param7 {p[6]!r} is not an altitude")
        f.start_takeoff(i, alt, t)
        sim.after_ack(lambda: sim.send_heartbeat(i))
        return MavResult.ACCEPTED
    if cmd == MavCmd.NAV_LAND:
        if not f.armed[i]:
            return MavResult.TEMPORARILY_REJECTED
        return _switch(sim, i, Px4Mode.AUTO_LAND)
    if cmd == MavCmd.NAV_RETURN_TO_LAUNCH:
        if not f.armed[i]:
            return MavResult.TEMPORARILY_REJECTED
        return _switch(sim, i, Px4Mode.AUTO_RTL)
    if cmd == MavCmd.DO_SET_MODE:
        if not all(math.isfinite(x) for x in p[:3]):
            return _bad(sim, i, cmd, f"non-finite mode parameters {p[:3]}")
        if not int(p[0]) & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return _bad(sim, i, cmd, "only custom (PX4) modes are supported")
        try:
            mode = Px4Mode.from_main_sub(int(p[1]), int(p[2]))
        except ValueError:
            sim.warn.warning((i, "mode"), "vehicle %d: unsupported mode main=%s sub=%s", i + 1, p[1], p[2])
            return MavResult.UNSUPPORTED
        if mode is Px4Mode.AUTO_TAKEOFF:
            if not f.armed[i]:
                return MavResult.TEMPORARILY_REJECTED
            f.start_takeoff(i, float(sim.params["MIS_TAKEOFF_ALT"][i]), t)
            sim.after_ack(lambda: sim.send_heartbeat(i))
            return MavResult.ACCEPTED
        if mode is Px4Mode.OFFBOARD and not f.offboard_fresh(i, t):
            # PX4 refuses OFFBOARD until setpoints stream (the offboard signal is 'lost').
            sim.warn.warning((i, "offb"), "vehicle %d: OFFBOARD refused: no setpoint within COM_OF_LOSS_T",
                             i + 1)
            return MavResult.TEMPORARILY_REJECTED
        if mode in (Px4Mode.AUTO_LAND, Px4Mode.AUTO_RTL) and not f.armed[i]:
            return MavResult.TEMPORARILY_REJECTED
        return _switch(sim, i, mode)
    if cmd == MavCmd.REQUEST_MESSAGE:
        mid = _num(p[0])
        builder = sim.on_request(i, mid)
        if builder is None:
            return MavResult.UNSUPPORTED
        sim.after_ack(lambda: sim.links[i].send(builder()))
        return MavResult.ACCEPTED
    if cmd == MavCmd.REQUEST_AUTOPILOT_CAPABILITIES:
        sim.after_ack(lambda: sim.links[i].send(messages.autopilot_version(i + 1)))
        return MavResult.ACCEPTED
    if cmd == MavCmd.SET_MESSAGE_INTERVAL:
        mid = _num(p[0])
        if not math.isfinite(p[1]):
            return _bad(sim, i, cmd, f"interval {p[1]!r} is not a number")
        if not sim.streams.set_interval_us(i, mid, p[1], t):
            return MavResult.UNSUPPORTED
        return MavResult.ACCEPTED
    if cmd == MavCmd.GET_MESSAGE_INTERVAL:
        mid = _num(p[0])
        iv = sim.streams.interval_us(i, mid)
        if iv is None:
            return MavResult.UNSUPPORTED
        sim.after_ack(lambda: sim.links[i].send(m.MAVLink_message_interval_message(mid, iv)))
        return MavResult.ACCEPTED
    return MavResult.UNSUPPORTED


def _switch(sim: Simulator, i: int, mode: Px4Mode) -> MavResult:
    if sim.fleet.mode_of(i) is not mode:
        sim.fleet.set_mode(i, mode, sim.t)
        sim.after_ack(lambda: sim.send_heartbeat(i))
    return MavResult.ACCEPTED


def _camera_command(sim: Simulator, i: int, cmd: int, p: list[float]) -> MavResult:
    cams = sim.cams
    if cmd == MavCmd.SET_CAMERA_ZOOM:
        try:
            kind, value = decode_zoom(p[0], p[1])
            if kind is ZoomType.STEP:
                return MavResult.UNSUPPORTED
            cams.command(i, kind, value)
        except ValueError as e:
            return _bad(sim, i, cmd, str(e))
        sim.after_ack(lambda: sim.send_camera_state(i))
        return MavResult.ACCEPTED
    mid: int | None = {int(MavCmd.REQUEST_CAMERA_INFORMATION): m.MAVLINK_MSG_ID_CAMERA_INFORMATION,
                       int(MavCmd.REQUEST_CAMERA_SETTINGS): m.MAVLINK_MSG_ID_CAMERA_SETTINGS,
                       int(MavCmd.REQUEST_CAMERA_CAPTURE_STATUS): m.MAVLINK_MSG_ID_CAMERA_CAPTURE_STATUS}.get(cmd)
    if cmd == MavCmd.REQUEST_MESSAGE:
        mid = _num(p[0])
    elif mid is None:
        return MavResult.UNSUPPORTED
    builder = sim.on_camera_request(i, mid)
    if builder is None:
        return MavResult.UNSUPPORTED
    sim.after_ack(lambda: sim.links[i].send(builder(), camera=True))
    return MavResult.ACCEPTED


# ----- setpoints -------------------------------------------------------------------------------------

def _setpoint(sim: Simulator, i: int, msg) -> None:
    if msg.target_component not in (0, AUTOPILOT_COMPID):
        return
    why = sim.fleet.accept_setpoint(i, sim.t, msg.coordinate_frame, msg.type_mask, (msg.x, msg.y, msg.z),
                                    (msg.vx, msg.vy, msg.vz), msg.yaw, msg.yaw_rate)
    if why is not None:
        sim.warn.warning((i, "sp"), "vehicle %d: setpoint ignored: %s", i + 1, why)


# ----- parameters ------------------------------------------------------------------------------------

def param_value(sim: Simulator, i: int, name: str):
    P = sim.params
    return m.MAVLink_param_value_message(name.encode(), P.wire_value(name, i), P.specs[name].type, len(P),
                                         P.index[name])


def _param_request_list(sim: Simulator, i: int, msg) -> None:
    if msg.target_component not in (0, AUTOPILOT_COMPID):
        return
    sim.request_param_list(i)  # streamed at a bounded rate by the tick, once however often it is asked


def _param_request_read(sim: Simulator, i: int, msg) -> None:
    if msg.target_component not in (0, AUTOPILOT_COMPID):
        return
    P = sim.params
    if msg.param_index >= 0:
        if msg.param_index >= len(P):
            sim.warn.warning((i, "param"), "vehicle %d: no parameter index %d", i + 1, msg.param_index)
            return
        name = P.names[msg.param_index]
    else:
        name = msg.param_id
        if name not in P.index:
            sim.warn.warning((i, "param"), "vehicle %d: no parameter %r", i + 1, name)
            return
    sim.links[i].send(param_value(sim, i, name))


def _param_set(sim: Simulator, i: int, msg) -> None:
    if msg.target_component not in (0, AUTOPILOT_COMPID):
        return
    P = sim.params
    name = msg.param_id
    if name not in P.index:
        sim.warn.warning((i, "param"), "vehicle %d: PARAM_SET of unknown parameter %r", i + 1, name)
        return
    # The float field carries INT32 bits: read them from the raw payload, not from a Python float.
    payload = bytes(msg.get_msgbuf())[10:14] if msg.get_msgbuf()[0] == 0xFD else bytes(msg.get_msgbuf())[6:10]
    raw = (payload + b"\0\0\0\0")[:4]
    ptype = msg.param_type if msg.param_type else P.specs[name].type
    why = P.set_from_wire(name, i, raw, msg.param_value, INT32 if ptype == INT32 else ptype)
    if why is not None:
        sim.warn.warning((i, "pset"), "vehicle %d: PARAM_SET refused: %s", i + 1, why)
    # Answer with the value now in force, whether or not it changed (PX4 does the same).
    sim.links[i].send(param_value(sim, i, name))


# ----- the data link ----------------------------------------------------------------------------------

def _heartbeat(sim: Simulator, i: int, msg) -> None:
    # PX4 counts a HEARTBEAT of type GCS from any system and component as its data link. With signing on,
    # an unsigned heartbeat gets through (as in PX4) but does not count: only the key holder is the GCS.
    if msg.type == MAV_TYPE_GCS and getattr(msg, "trusted", True):
        sim.fleet.on_gcs_heartbeat(i, sim.t)


def _setup_signing(sim: Simulator, i: int, msg) -> None:
    # PX4 takes SETUP_SIGNING only over USB, never on a network link (agent-sim: --usb-base-port).
    sim.warn.warning((i, "setup_signing_net"), "vehicle %d: SETUP_SIGNING on the network link ignored: keys are "
                     "set only over the vehicle's USB link (--usb-base-port)", i + 1)


# ----- mission, time ---------------------------------------------------------------------------------

def _mission_request_list(sim: Simulator, i: int, msg) -> None:
    if msg.target_component not in (0, AUTOPILOT_COMPID):
        return
    sim.links[i].send(m.MAVLink_mission_count_message(msg.get_srcSystem(), msg.get_srcComponent(), 0,
                                                      msg.mission_type))


def _mission_clear_all(sim: Simulator, i: int, msg) -> None:
    sim.links[i].send(m.MAVLink_mission_ack_message(msg.get_srcSystem(), msg.get_srcComponent(),
                                                    m.MAV_MISSION_ACCEPTED, msg.mission_type))


def _mission_count(sim: Simulator, i: int, msg) -> None:
    # Uploads are not supported: an empty one is accepted, anything else refused.
    result = m.MAV_MISSION_ACCEPTED if msg.count == 0 else m.MAV_MISSION_UNSUPPORTED
    sim.links[i].send(m.MAVLink_mission_ack_message(msg.get_srcSystem(), msg.get_srcComponent(), result,
                                                    msg.mission_type))


def _timesync(sim: Simulator, i: int, msg) -> None:
    if msg.tc1 == 0:
        sim.links[i].send(m.MAVLink_timesync_message(int(sim.t * 1e9), msg.ts1))


_HANDLERS = {
    "HEARTBEAT": _heartbeat,
    "COMMAND_LONG": _command_long,
    "COMMAND_INT": _command_int,
    "SET_POSITION_TARGET_LOCAL_NED": _setpoint,
    "PARAM_REQUEST_LIST": _param_request_list,
    "PARAM_REQUEST_READ": _param_request_read,
    "PARAM_SET": _param_set,
    "MISSION_REQUEST_LIST": _mission_request_list,
    "MISSION_CLEAR_ALL": _mission_clear_all,
    "MISSION_COUNT": _mission_count,
    "TIMESYNC": _timesync,
    "SETUP_SIGNING": _setup_signing,
}
