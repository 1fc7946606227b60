"""What a vehicle does with each MAVLink message it receives: commands, setpoints, parameters, mission.

Every message with a target_system other than this vehicle's (and not 0, broadcast) is ignored, as
is anything addressed to a component the vehicle does not have. Commands are answered with a
COMMAND_ACK from the component that handles them (autopilot 1 or camera 100), UNSUPPORTED for what is
not implemented. Bad values are refused with a warning, never with an exception. Every refusal (an ACK
other than ACCEPTED, a refused mission upload) is followed by a STATUSTEXT from the same component saying
why, in PX4's words where PX4 has them ("Arming denied: ...", "Switching to Offboard is currently not
available: ..."); these are replies, within the link's reply budget like the ACK before them.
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
    MAV_SEVERITY_INFO,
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

__all__ = ["MODE_NAMES", "command_name", "handle", "param_value", "send_statustext"]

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

# PX4's names of its modes in STATUSTEXT (commander's mode_util::nav_state_names, v1.15).
MODE_NAMES = {Px4Mode.MANUAL: "Manual", Px4Mode.ALTCTL: "Altitude", Px4Mode.POSCTL: "Position",
              Px4Mode.AUTO_TAKEOFF: "Takeoff", Px4Mode.AUTO_LOITER: "Hold", Px4Mode.AUTO_RTL: "Return",
              Px4Mode.AUTO_LAND: "Land", Px4Mode.OFFBOARD: "Offboard"}
# PX4 modes the simulator does not fly (px4_custom_mode.h main modes; AUTO sub modes), for the refusal text.
OTHER_MAIN = {5: "Acro", 7: "Stabilized", 8: "Rattitude", 10: "Termination"}
OTHER_AUTO = {0: "Mission", 1: "Ready", 4: "Mission", 8: "Follow Target", 9: "Precision Landing",
              10: "VTOL Takeoff", **{k: f"External {k - 10}" for k in range(11, 19)}}
MAX_TAKEOFF_ALT = 500.0  # [m above home] higher takeoff targets are refused as absurd
TAKEOFF_QUIET = 0.1  # [m] PX4 raises a takeoff target this close below the minimum without a message


class _Reply:
    """The command being answered: its refusal reason or notices, sent as STATUSTEXT after the COMMAND_ACK
    by the component that answers (as PX4's mavlink_log texts), within the link's reply budget."""

    __slots__ = ("camera", "cmd", "i", "sim", "texts")

    def __init__(self, sim: Simulator, i: int, cmd: int, camera: bool):
        self.sim, self.i, self.cmd, self.camera = sim, i, cmd, camera
        self.texts: list[tuple[int, str]] = []

    def note(self, severity: int, text: str) -> None:
        self.texts.append((severity, text))

    def refuse(self, result: MavResult, text: str, severity: int = MAV_SEVERITY_CRITICAL,
               log_text: str | None = None) -> MavResult:
        """Refuse the command: a (rate-limited) warning on stderr and a STATUSTEXT saying why."""
        self.sim.warn.warning((self.i, "cmd", self.cmd, int(result)), "vehicle %d: command %d (%s) refused, %s: %s",
                              self.i + 1, self.cmd, command_name(self.cmd), result.name, log_text or text)
        self.note(severity, text)
        return result

    def unsupported(self, what: str = "") -> MavResult:
        return self.refuse(MavResult.UNSUPPORTED, f"Unsupported command: {command_name(self.cmd)} ({self.cmd})"
                           + (f", {what}" if what else ""), MAV_SEVERITY_WARNING)


def command_name(cmd: int) -> str:
    """MAV_CMD_* name of a command number ('MAV_CMD_DO_SET_SERVO'), or 'command N'."""
    entry = m.enums["MAV_CMD"].get(cmd)
    return entry.name if entry is not None and not entry.name.endswith("ENUM_END") else f"command {cmd}"


def _message_name(mid: int) -> str:
    cls = m.mavlink_map.get(mid)
    return f"{cls.msgname} ({mid})" if cls is not None else f"message {mid}"


def send_statustext(sim: Simulator, i: int, severity: int, text: str, camera: bool = False) -> None:
    """A STATUSTEXT from vehicle i's autopilot or camera (chunked beyond 50 characters; one text id counter
    for both components, so chunks of the two never share an id)."""
    if not camera:
        sim.send_statustext(i, severity, text)
        return
    sim._text_id = sim._text_id % 65535 + 1
    for msg in messages.statustext(severity, text, sim._text_id):
        sim.links[i].send(msg, camera=True)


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
    r = _Reply(sim, i, cmd, camera)
    result = _camera_command(sim, i, cmd, p, r) if camera else _autopilot_command(sim, i, cmd, p, r)
    ack = m.MAVLink_command_ack_message(cmd, int(result), 0, 0, msg.get_srcSystem(), msg.get_srcComponent())
    link = sim.links[i]
    link.send(ack, camera=camera)
    for severity, text in r.texts:  # after the ACK: when the reply budget runs short, the ACK goes first
        send_statustext(sim, i, severity, text, camera)
    if result == MavResult.ACCEPTED:
        for after in sim.pending_after_ack:
            after()
    sim.pending_after_ack.clear()


def _num(x: float) -> int:
    return int(x) if math.isfinite(x) and abs(x) < 2**31 else -1


def _not_available(r: _Reply, mode: Px4Mode | str, why: str) -> MavResult:
    """PX4's refusal of a mode switch (commander's printRejectMode), with the reason appended."""
    name = MODE_NAMES[mode] if isinstance(mode, Px4Mode) else mode
    return r.refuse(MavResult.TEMPORARILY_REJECTED, f"Switching to {name} is currently not available: {why}")


def _takeoff_altitude(sim: Simulator, i: int, param7: float | None, r: _Reply) -> float | MavResult:
    """The altitude above home [m] a takeoff climbs to, or the refusal.

    PX4 up to v1.14 (navigator's Takeoff::set_takeoff_position): no altitude (NaN) means the minimum,
    home + MIS_TAKEOFF_ALT, with an INFO "Using minimum takeoff altitude: 2.50 m"; a target below the
    minimum is raised to it, with that text as CRITICAL unless it was within 10 cm; a target below the
    vehicle is raised to its altitude ("Already higher than takeoff altitude", CRITICAL). PX4 v1.15 dropped
    the minimum (it flies a commanded altitude as given); agent-sim keeps it, the stricter case for a ground
    station (the vehicle may climb higher than asked). The minimum is taken above home (PX4 v1.14: above the
    current altitude, the same on the ground)."""
    f = sim.fleet
    floor = float(sim.params["MIS_TAKEOFF_ALT"][i])
    minimum = f"Using minimum takeoff altitude: {floor:.2f} m"
    if param7 is None or math.isnan(param7):
        alt = floor
        r.note(MAV_SEVERITY_INFO, minimum)
    elif math.isfinite(param7):
        alt = param7 - (sim.origin.alt_m + f.spawn[i, 2])
        if alt > MAX_TAKEOFF_ALT:
            return r.refuse(MavResult.DENIED, f"Takeoff denied: {param7:g} m AMSL is {alt:.1f} m above home "
                            f"(at most {MAX_TAKEOFF_ALT:g})")
        if alt < floor:
            if alt < floor - TAKEOFF_QUIET:
                r.note(MAV_SEVERITY_CRITICAL, minimum)
                sim.warn.warning((i, "tko_min"), "vehicle %d: takeoff to %.2f m above home raised to "
                                 "MIS_TAKEOFF_ALT %.2f m", i + 1, alt, floor)
            alt = floor
    else:
        return r.refuse(MavResult.DENIED, f"Takeoff denied: param7 {param7!r} is not an altitude")
    above = float(f.pos[i, 2] - f.spawn[i, 2])
    if alt < above:
        r.note(MAV_SEVERITY_CRITICAL, "Already higher than takeoff altitude")
        alt = above
    return alt


def _autopilot_command(sim: Simulator, i: int, cmd: int, p: list[float], r: _Reply) -> MavResult:
    f = sim.fleet
    t = sim.t
    if cmd == MavCmd.COMPONENT_ARM_DISARM:
        if p[0] not in (0.0, 1.0):
            return r.refuse(MavResult.DENIED, f"Unsupported ARM_DISARM param: {p[0]:.3f}")
        force = math.isfinite(p[1]) and int(p[1]) == FORCE_MAGIC
        if p[0] == 1.0:
            if not f.armed[i]:
                if not f.landed()[i] and not force:
                    return r.refuse(MavResult.DENIED, "Arming denied: not landed (param2 = 21196 forces)")
                why = None if force else f.arming_refusal(i, t)
                if why is not None:
                    # PX4's words: the failed preflight check, then the refusal; the ACK says 'not now'.
                    r.note(MAV_SEVERITY_WARNING, f"Preflight Fail: {why}")
                    return r.refuse(MavResult.TEMPORARILY_REJECTED,
                                    "Arming denied: Resolve system health failures first",
                                    log_text=f"arming denied: {why} (no GCS HEARTBEAT within COM_DL_LOSS_T)")
                f.arm(i, t)
                sim.after_ack(lambda: sim.send_heartbeat(i))
            return MavResult.ACCEPTED
        if f.armed[i]:
            if not f.landed()[i] and not force:
                return r.refuse(MavResult.DENIED, "Disarming denied: not landed (param2 = 21196 forces)")
            f.disarm(i)
            sim.after_ack(lambda: sim.send_heartbeat(i))
        return MavResult.ACCEPTED
    if cmd == MavCmd.NAV_TAKEOFF:
        if not f.armed[i]:
            return _not_available(r, Px4Mode.AUTO_TAKEOFF, "not armed")
        if not f.landed()[i] and f.mode_of(i) is not Px4Mode.AUTO_TAKEOFF:
            return r.refuse(MavResult.DENIED, "Takeoff denied: already in the air")
        # PX4 reads param7 as an altitude above mean sea level; NaN means MIS_TAKEOFF_ALT above home.
        alt = _takeoff_altitude(sim, i, p[6], r)
        if isinstance(alt, MavResult):
            return alt
        f.start_takeoff(i, alt, t)
        sim.after_ack(lambda: sim.send_heartbeat(i))
        return MavResult.ACCEPTED
    if cmd == MavCmd.NAV_LAND:
        if not f.armed[i]:
            return _not_available(r, Px4Mode.AUTO_LAND, "not armed")
        return _switch(sim, i, Px4Mode.AUTO_LAND)
    if cmd == MavCmd.NAV_RETURN_TO_LAUNCH:
        if not f.armed[i]:
            return _not_available(r, Px4Mode.AUTO_RTL, "not armed")
        return _switch(sim, i, Px4Mode.AUTO_RTL)
    if cmd == MavCmd.DO_SET_MODE:
        if not all(math.isfinite(x) for x in p[:3]):
            return r.refuse(MavResult.DENIED, f"Mode change denied: non-finite parameters {p[:3]}")
        if not int(p[0]) & MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return r.refuse(MavResult.DENIED, "Mode change denied: only custom (PX4) modes are supported")
        main, sub = int(p[1]), int(p[2])
        try:
            mode = Px4Mode.from_main_sub(main, sub)
        except ValueError:
            if main == 4 and sub not in OTHER_AUTO:
                return r.refuse(MavResult.UNSUPPORTED, "Unsupported auto mode",
                                log_text=f"unsupported auto mode main={main} sub={sub}")
            name = OTHER_AUTO.get(sub) if main == 4 else OTHER_MAIN.get(main)
            if name is None:
                return r.refuse(MavResult.UNSUPPORTED, f"Unsupported mode: main {main}, sub {sub}")
            return r.refuse(MavResult.UNSUPPORTED, f"Switching to {name} is currently not available: "
                            "not simulated")
        if mode is Px4Mode.AUTO_TAKEOFF:
            if not f.armed[i]:
                return _not_available(r, mode, "not armed")
            alt = _takeoff_altitude(sim, i, None, r)
            assert not isinstance(alt, MavResult)
            f.start_takeoff(i, alt, t)
            sim.after_ack(lambda: sim.send_heartbeat(i))
            return MavResult.ACCEPTED
        if mode is Px4Mode.OFFBOARD and not f.offboard_fresh(i, t):
            # PX4 refuses OFFBOARD until setpoints stream (the offboard signal is 'lost').
            return r.refuse(MavResult.TEMPORARILY_REJECTED, "Switching to Offboard is currently not available: "
                            "no setpoints", log_text="OFFBOARD refused: no setpoint within COM_OF_LOSS_T")
        if mode in (Px4Mode.AUTO_LAND, Px4Mode.AUTO_RTL) and not f.armed[i]:
            return _not_available(r, mode, "not armed")
        return _switch(sim, i, mode)
    if cmd == MavCmd.REQUEST_MESSAGE:
        mid = _num(p[0])
        builder = sim.on_request(i, mid)
        if builder is None:
            return r.unsupported(f"no {_message_name(mid)}")
        sim.after_ack(lambda: sim.links[i].send(builder()))
        return MavResult.ACCEPTED
    if cmd == MavCmd.REQUEST_AUTOPILOT_CAPABILITIES:
        sim.after_ack(lambda: sim.links[i].send(messages.autopilot_version(i + 1)))
        return MavResult.ACCEPTED
    if cmd == MavCmd.SET_MESSAGE_INTERVAL:
        mid = _num(p[0])
        if not math.isfinite(p[1]):
            return r.refuse(MavResult.DENIED, f"Message interval denied: {p[1]!r} is not a number")
        if not sim.streams.set_interval_us(i, mid, p[1], t):
            return r.unsupported(f"no stream of {_message_name(mid)}")
        return MavResult.ACCEPTED
    if cmd == MavCmd.GET_MESSAGE_INTERVAL:
        mid = _num(p[0])
        iv = sim.streams.interval_us(i, mid)
        if iv is None:
            return r.unsupported(f"no stream of {_message_name(mid)}")
        sim.after_ack(lambda: sim.links[i].send(m.MAVLink_message_interval_message(mid, iv)))
        return MavResult.ACCEPTED
    return r.unsupported()


def _switch(sim: Simulator, i: int, mode: Px4Mode) -> MavResult:
    if sim.fleet.mode_of(i) is not mode:
        sim.fleet.set_mode(i, mode, sim.t)
        sim.after_ack(lambda: sim.send_heartbeat(i))
    return MavResult.ACCEPTED


def _camera_command(sim: Simulator, i: int, cmd: int, p: list[float], r: _Reply) -> MavResult:
    cams = sim.cams
    if cmd == MavCmd.SET_CAMERA_ZOOM:
        try:
            kind, value = decode_zoom(p[0], p[1])
            if kind is ZoomType.STEP:
                return r.refuse(MavResult.UNSUPPORTED, "Zoom type 0 (step) unsupported: use 1 (continuous), "
                                "2 (range), 3 (focal length) or 4 (horizontal FOV)", MAV_SEVERITY_WARNING)
            cams.command(i, kind, value)
        except ValueError as e:
            return r.refuse(MavResult.DENIED, f"Zoom denied: {e}")
        sim.after_ack(lambda: sim.report_camera(i))
        return MavResult.ACCEPTED
    mid: int | None = {int(MavCmd.REQUEST_CAMERA_INFORMATION): m.MAVLINK_MSG_ID_CAMERA_INFORMATION,
                       int(MavCmd.REQUEST_CAMERA_SETTINGS): m.MAVLINK_MSG_ID_CAMERA_SETTINGS,
                       int(MavCmd.REQUEST_CAMERA_CAPTURE_STATUS): m.MAVLINK_MSG_ID_CAMERA_CAPTURE_STATUS}.get(cmd)
    if cmd == MavCmd.REQUEST_MESSAGE:
        mid = _num(p[0])
    elif mid is None:
        # Image and video capture, camera modes, focus, tracking...: the camera only zooms (its
        # CAMERA_INFORMATION advertises no capture flag).
        return r.unsupported("the camera only zooms")
    builder = sim.on_camera_request(i, mid)
    if builder is None:
        return r.unsupported(f"no {_message_name(mid)} from the camera")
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
    if result != m.MAV_MISSION_ACCEPTED:
        sim.warn.warning((i, "mission"), "vehicle %d: mission upload of %d items refused", i + 1, msg.count)
        send_statustext(sim, i, MAV_SEVERITY_WARNING, f"Mission upload refused: {msg.count} items, the simulator "
                        "flies no missions")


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
