"""agent-sim's PX4 behaviours a ground station meets first, against a real agent-sim process in lockstep with a
pymavlink client: a takeoff below the minimum altitude raised to it with PX4's STATUSTEXT (not refused), a
STATUSTEXT from the refusing component for every refused command, a CAMERA_INFORMATION that advertises only
what the camera accepts, and PX4's geofence parameters (readable, settable, typed as in PX4)."""

from __future__ import annotations

import math
import struct

import pytest
from pymavlink.dialects.v20 import common as m

from protocol.px4 import Px4Mode
from tests.simtools.mav import MavClient, int_bits
from tests.simtools.process import SimProcess

DT = 0.02
CRITICAL, WARNING, INFO = 2, 4, 6


def _hb(msg, sysid=1):
    return msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == sysid and msg.get_srcComponent() == 1


def _f32(v: int) -> float:
    return struct.unpack("<f", struct.pack("<i", v))[0]


@pytest.fixture
def sim1():
    with SimProcess(1, lockstep=True) as sim:
        cli = MavClient(sim.base_port)
        step = lambda: sim.ctl.step(DT)  # noqa: E731
        cli.wait(lambda msg: _hb(msg), 5, step)
        yield sim, cli, step
        cli.close()


def texts(cli: MavClient, since: int = 0) -> list[tuple[int, int, str]]:
    """(component, severity, text) of every STATUSTEXT in cli.log[since:], MAVLink 2 chunks joined by
    (system, component, id)."""
    cli.drain()
    out, parts = [], {}
    for msg in cli.log[since:]:
        if msg.get_type() != "STATUSTEXT":
            continue
        if not msg.id:
            out.append((msg.get_srcComponent(), msg.severity, msg.text))
            continue
        key = (msg.get_srcSystem(), msg.get_srcComponent(), msg.id)
        parts.setdefault(key, []).append(msg.text)
        if len(msg.text) < 50:
            out.append((msg.get_srcComponent(), msg.severity, "".join(parts.pop(key))))
    return out


def _home_amsl(cli, step) -> float:
    assert cli.command(1, 1, 512, m.MAVLINK_MSG_ID_HOME_POSITION, step=step).result == 0
    return cli.wait(lambda msg: msg.get_type() == "HOME_POSITION", 2, step).altitude / 1000.0


def _set(cli, step, name: str, value: float, ptype: int):
    cli.conn.mav.param_set_send(1, 1, name.encode(), _f32(int(value)) if ptype == 6 else value, ptype)
    return cli.wait(lambda msg: msg.get_type() == "PARAM_VALUE" and msg.param_id == name, 2, step)


def _climb_until_hold(cli, step) -> None:
    cli.wait(lambda msg: _hb(msg) and cli.mode_of(msg) is Px4Mode.AUTO_LOITER, 15, step)


# ----- takeoff below the minimum: raised to it, with PX4's text --------------------------------------------

def test_takeoff_below_the_minimum_is_raised_to_it_not_refused(sim1):
    sim, cli, step = sim1
    home = _home_amsl(cli, step)
    assert home == pytest.approx(488.0, abs=0.01)  # --home's default: PX4 SITL's
    assert cli.command(1, 1, 400, 1, step=step).result == 0
    n = len(cli.log)
    # 1 m above home, below MIS_TAKEOFF_ALT (2.5 m): ACCEPTED, PX4 v1.14's CRITICAL text, the climb to 2.5 m.
    ack = cli.command(1, 1, 22, 0, 0, 0, math.nan, math.nan, math.nan, home + 1.0, step=step)
    assert ack.result == 0 and ack.get_srcComponent() == 1
    step()
    assert (1, CRITICAL, "Using minimum takeoff altitude: 2.50 m") in texts(cli, n)
    _climb_until_hold(cli, step)
    truth = sim.ctl.truth()["vehicles"][0]
    assert truth["position"][2] == pytest.approx(2.5, abs=0.06) and truth["mode"] == "AUTO.LOITER"
    lp = cli.wait(lambda msg: msg.get_type() == "LOCAL_POSITION_NED", 1, step)
    assert lp.z == pytest.approx(-2.5, abs=0.06)
    assert "raised to MIS_TAKEOFF_ALT" in sim.log()
    # Land, then the same with a raised MIS_TAKEOFF_ALT and a target below home (0 m AMSL): raised to 4 m.
    assert cli.command(1, 1, 21, step=step).result == 0
    cli.wait(lambda msg: msg.get_type() == "EXTENDED_SYS_STATE" and msg.landed_state == 1, 20, step)
    assert _set(cli, step, "MIS_TAKEOFF_ALT", 4.0, 9).param_value == 4.0
    cli.drain()
    if not sim.ctl.truth()["vehicles"][0]["armed"]:
        assert cli.command(1, 1, 400, 1, step=step).result == 0
    n = len(cli.log)
    assert cli.command(1, 1, 22, 0, 0, 0, math.nan, math.nan, math.nan, 0.0, step=step).result == 0
    step()
    assert (1, CRITICAL, "Using minimum takeoff altitude: 4.00 m") in texts(cli, n)
    _climb_until_hold(cli, step)
    assert sim.ctl.truth()["vehicles"][0]["position"][2] == pytest.approx(4.0, abs=0.06)
    assert "Traceback" not in sim.log()


def test_takeoff_without_altitude_within_10_cm_and_absurd(sim1):
    sim, cli, step = sim1
    home = _home_amsl(cli, step)
    assert cli.command(1, 1, 400, 1, step=step).result == 0
    # Within 10 cm below the minimum: raised without a word (PX4 does not complain under 10 cm).
    n = len(cli.log)
    assert cli.command(1, 1, 22, 0, 0, 0, math.nan, math.nan, math.nan, home + 2.45, step=step).result == 0
    step()
    assert not [t for t in texts(cli, n) if "takeoff" in t[2]]
    _climb_until_hold(cli, step)
    assert sim.ctl.truth()["vehicles"][0]["position"][2] == pytest.approx(2.5, abs=0.06)
    # In the air, takeoff again: refused, with the reason.
    n = len(cli.log)
    assert cli.command(1, 1, 22, 0, 0, 0, math.nan, math.nan, math.nan, math.nan, step=step).result == 2
    step()
    assert (1, CRITICAL, "Takeoff denied: already in the air") in texts(cli, n)
    assert cli.command(1, 1, 21, step=step).result == 0
    cli.wait(lambda msg: msg.get_type() == "EXTENDED_SYS_STATE" and msg.landed_state == 1, 20, step)
    if not sim.ctl.truth()["vehicles"][0]["armed"]:
        assert cli.command(1, 1, 400, 1, step=step).result == 0
    # Above 500 m over home: refused as absurd, with a text saying so.
    n = len(cli.log)
    assert cli.command(1, 1, 22, 0, 0, 0, math.nan, math.nan, math.nan, home + 900.0, step=step).result == 2
    step()
    assert any(c == 1 and s == CRITICAL and t.startswith("Takeoff denied: ") and "900.0 m above home" in t
               for c, s, t in texts(cli, n)), texts(cli, n)
    # No altitude (NaN): MIS_TAKEOFF_ALT, with PX4's INFO.
    n = len(cli.log)
    assert cli.command(1, 1, 22, 0, 0, 0, math.nan, math.nan, math.nan, math.nan, step=step).result == 0
    step()
    assert (1, INFO, "Using minimum takeoff altitude: 2.50 m") in texts(cli, n)
    _climb_until_hold(cli, step)
    assert sim.ctl.truth()["vehicles"][0]["position"][2] == pytest.approx(2.5, abs=0.06)


# ----- a STATUSTEXT for every refusal, from the component that refused --------------------------------------

ON_GROUND = [  # (component, command, params, MAV_RESULT, severity, the STATUSTEXT or its start)
    (1, 400, (2,), 2, CRITICAL, "Unsupported ARM_DISARM param: 2.000"),
    (1, 22, (0, 0, 0, math.nan, math.nan, math.nan, math.nan), 1, CRITICAL,
     "Switching to Takeoff is currently not available: not armed"),
    (1, 21, (), 1, CRITICAL, "Switching to Land is currently not available: not armed"),
    (1, 20, (), 1, CRITICAL, "Switching to Return is currently not available: not armed"),
    (1, 176, (1, 4, 6), 1, CRITICAL, "Switching to Land is currently not available: not armed"),
    (1, 176, (1, 6, 0), 1, CRITICAL, "Switching to Offboard is currently not available: no setpoints"),
    (1, 176, (1, 4, 4), 3, CRITICAL, "Switching to Mission is currently not available: not simulated"),
    (1, 176, (1, 5, 0), 3, CRITICAL, "Switching to Acro is currently not available: not simulated"),
    (1, 176, (1, 4, 42), 3, CRITICAL, "Unsupported auto mode"),
    (1, 176, (1, 42, 0), 3, CRITICAL, "Unsupported mode: main 42, sub 0"),
    (1, 176, (0, 4, 3), 2, CRITICAL, "Mode change denied: only custom (PX4) modes are supported"),
    (1, 176, (math.nan, math.nan, math.nan), 2, CRITICAL, "Mode change denied: non-finite parameters"),
    (1, 183, (1, 1500), 3, WARNING, "Unsupported command: MAV_CMD_DO_SET_SERVO (183)"),
    (1, 512, (9999,), 3, WARNING, "Unsupported command: MAV_CMD_REQUEST_MESSAGE (512), no message 9999"),
    (1, 512, (264,), 3, WARNING, "Unsupported command: MAV_CMD_REQUEST_MESSAGE (512), no FLIGHT_INFORMATION (264)"),
    (1, 511, (32, math.nan), 2, CRITICAL, "Message interval denied: nan is not a number"),
    (1, 511, (12345, 1000), 3, WARNING, "Unsupported command: MAV_CMD_SET_MESSAGE_INTERVAL (511), no stream of"),
    (1, 510, (12345,), 3, WARNING, "Unsupported command: MAV_CMD_GET_MESSAGE_INTERVAL (510), no stream of"),
    (100, 531, (3, math.nan), 2, CRITICAL, "Zoom denied: zoom parameters must be finite"),
    (100, 531, (2, 150.0), 2, CRITICAL, "Zoom denied: range zoom takes 0..100 percent, got 150.0"),
    (100, 531, (7, 1.0), 2, CRITICAL, "Zoom denied: unknown zoom type 7"),
    (100, 531, (0, 1.0), 3, WARNING, "Zoom type 0 (step) unsupported"),
    (100, 2000, (0, 0, 1, 0), 3, WARNING,
     "Unsupported command: MAV_CMD_IMAGE_START_CAPTURE (2000), the camera only zooms"),
    (100, 2500, (0, 0), 3, WARNING, "Unsupported command: MAV_CMD_VIDEO_START_CAPTURE (2500), the camera only zooms"),
    (100, 530, (0, 1), 3, WARNING, "Unsupported command: MAV_CMD_SET_CAMERA_MODE (530), the camera only zooms"),
    (100, 512, (33,), 3, WARNING, "Unsupported command: MAV_CMD_REQUEST_MESSAGE (512), no GLOBAL_POSITION_INT (33) "
     "from the camera"),
]
IN_AIR = [
    (1, 400, (0,), 2, CRITICAL, "Disarming denied: not landed (param2 = 21196 forces)"),
    (1, 22, (0, 0, 0, math.nan, math.nan, math.nan, math.nan), 2, CRITICAL, "Takeoff denied: already in the air"),
]


def _refusals(sim, cli, step, cases) -> None:
    for comp, cmd, params, result, severity, text in cases:
        n = len(cli.log)
        ack = cli.command(1, comp, cmd, *params, step=step)
        assert (ack.result, ack.get_srcComponent()) == (result, comp), (cmd, params, ack)
        step()
        got = [(c, s, t) for c, s, t in texts(cli, n) if c == comp and s == severity and t.startswith(text)]
        assert got, (cmd, params, text, texts(cli, n))


def test_every_refusal_says_why_from_the_refusing_component(sim1):
    sim, cli, step = sim1
    _refusals(sim, cli, step, ON_GROUND)
    # A mission upload is refused too (agent-sim flies none): MISSION_ACK UNSUPPORTED and a text.
    n = len(cli.log)
    cli.conn.mav.mission_count_send(1, 1, 3, 0)
    ack = cli.wait(lambda msg: msg.get_type() == "MISSION_ACK", 2, step)
    assert ack.type == m.MAV_MISSION_UNSUPPORTED
    step()
    assert (1, WARNING, "Mission upload refused: 3 items, the simulator flies no missions") in texts(cli, n)
    # In the air.
    assert cli.command(1, 1, 400, 1, step=step).result == 0
    assert cli.command(1, 1, 22, 0, 0, 0, math.nan, math.nan, math.nan, math.nan, step=step).result == 0
    _climb_until_hold(cli, step)
    _refusals(sim, cli, step, IN_AIR)
    assert sim.ctl.truth()["vehicles"][0]["armed"]
    # An accepted command sends no refusal text.
    n = len(cli.log)
    assert cli.command(1, 1, 176, 1, 3, 0, step=step).result == 0  # POSCTL
    assert cli.command(1, 100, 531, 3, 4.5, step=step).result == 0
    step()
    assert texts(cli, n) == []
    assert "Traceback" not in sim.log()


def test_arming_refused_without_a_data_link_says_why():
    with SimProcess(1, lockstep=True) as sim:
        cli = MavClient(sim.base_port, gcs_heartbeat=False)
        step = lambda: sim.ctl.step(DT)  # noqa: E731
        cli.wait(lambda msg: _hb(msg), 5, step)
        ack = cli.command(1, 1, 400, 1, step=step)
        assert (ack.result, ack.get_srcComponent()) == (1, 1)
        step()
        got = texts(cli)
        assert (1, WARNING, "Preflight Fail: No connection to the ground control station") in got
        assert (1, CRITICAL, "Arming denied: Resolve system health failures first") in got
        # The ACK goes first, the texts after it (when the reply budget runs short, the ACK is what counts).
        kinds = [msg.get_type() for msg in cli.log if msg.get_type() in ("COMMAND_ACK", "STATUSTEXT")]
        assert kinds[:3] == ["COMMAND_ACK", "STATUSTEXT", "STATUSTEXT"]
        cli.close()


def test_refusal_texts_share_the_reply_budget(sim1):
    """A flood of unsupported commands: ACK and STATUSTEXT per command, all drawn from the vehicle's reply
    budget (burst 200, 400 per second of sim time); the ACKs come first."""
    sim, cli, step = sim1
    cli.drain()
    before = sim.ctl.status()["stats"]["replies_dropped"]
    for _ in range(600):
        cli.conn.mav.command_long_send(1, 1, 183, 0, 1, 1500, 0, 0, 0, 0, 0)
    step()
    step()
    got = [msg for msg in cli.drain() if msg.get_type() in ("COMMAND_ACK", "STATUSTEXT")]
    acks = [msg for msg in got if msg.get_type() == "COMMAND_ACK"]
    assert len(got) <= 200 + 400 * 2 * DT + 2, len(got)
    assert len(acks) >= len(got) // 2 and acks
    assert sim.ctl.status()["stats"]["replies_dropped"] - before > 0  # the rest: dropped, counted
    # The vehicle still answers once the budget refills.
    sim.ctl.step(1.0)
    cli.drain()
    assert cli.command(1, 1, 512, m.MAVLINK_MSG_ID_HOME_POSITION, step=step).result == 0


# ----- the camera advertises only what it accepts ---------------------------------------------------------

CAPTURE_FLAGS = {  # flag -> a command it announces (the camera must then accept it)
    m.CAMERA_CAP_FLAGS_CAPTURE_IMAGE: (2000, (0, 0, 1, 0)),  # MAV_CMD_IMAGE_START_CAPTURE
    m.CAMERA_CAP_FLAGS_CAPTURE_VIDEO: (2500, (0, 0)),  # MAV_CMD_VIDEO_START_CAPTURE
    m.CAMERA_CAP_FLAGS_HAS_MODES: (530, (0, 1)),  # MAV_CMD_SET_CAMERA_MODE
    m.CAMERA_CAP_FLAGS_HAS_BASIC_FOCUS: (532, (3, 50)),  # MAV_CMD_SET_CAMERA_FOCUS
    m.CAMERA_CAP_FLAGS_HAS_VIDEO_STREAM: (2504, (0,)),  # MAV_CMD_REQUEST_VIDEO_STREAM_INFORMATION
    m.CAMERA_CAP_FLAGS_HAS_TRACKING_POINT: (2004, (0.5, 0.5, 0)),  # MAV_CMD_CAMERA_TRACK_POINT
}


def test_camera_information_advertises_only_what_the_camera_accepts(sim1):
    sim, cli, step = sim1
    assert cli.command(1, 100, 512, m.MAVLINK_MSG_ID_CAMERA_INFORMATION, step=step).result == 0
    info = cli.wait(lambda msg: msg.get_type() == "CAMERA_INFORMATION", 2, step)
    assert info.get_srcComponent() == 100
    assert info.flags == m.CAMERA_CAP_FLAGS_HAS_BASIC_ZOOM, info.flags
    for flag, (cmd, params) in CAPTURE_FLAGS.items():
        result = cli.command(1, 100, cmd, *params, step=step).result
        assert bool(info.flags & flag) == (result == 0), (flag, cmd, result)
    # The zoom it advertises works, by focal length (what gcs flies with) and by range.
    for kind, value in ((3, 5.0), (2, 50.0), (1, 1), (1, 0), (4, 60.0)):
        assert cli.command(1, 100, 531, kind, value, step=step).result == 0, (kind, value)


# ----- PX4's geofence parameters ----------------------------------------------------------------------------

def test_geofence_parameters_readable_settable_typed_as_px4(sim1):
    sim, cli, step = sim1
    cli.conn.mav.param_request_list_send(1, 1)
    sim.ctl.step(0.3)  # the list streams at 200 per second of sim time
    got = {msg.param_id: msg for msg in cli.drain() if msg.get_type() == "PARAM_VALUE"}
    assert len(got) == next(iter(got.values())).param_count
    # PX4's definitions (navigator/geofence_params): GF_ACTION INT32 default 2 (Hold), the distances FLOAT 0 (off).
    assert got["GF_ACTION"].param_type == 6 and int_bits(got["GF_ACTION"].param_value) == 2
    for name in ("GF_MAX_HOR_DIST", "GF_MAX_VER_DIST"):
        assert got[name].param_type == 9 and got[name].param_value == 0.0
    # Set, read back by name and by index.
    assert int_bits(_set(cli, step, "GF_ACTION", 4, 6).param_value) == 4
    assert _set(cli, step, "GF_MAX_HOR_DIST", 25.5, 9).param_value == 25.5
    assert _set(cli, step, "GF_MAX_VER_DIST", 12.0, 9).param_value == 12.0
    cli.conn.mav.param_request_read_send(1, 1, b"GF_ACTION", -1)
    cli.conn.mav.param_request_read_send(1, 1, b"", got["GF_MAX_HOR_DIST"].param_index)
    step()
    back = {msg.param_id: msg for msg in cli.drain() if msg.get_type() == "PARAM_VALUE"}
    assert int_bits(back["GF_ACTION"].param_value) == 4 and back["GF_MAX_HOR_DIST"].param_value == 25.5
    # PX4's ranges: GF_ACTION 0..5, distances 0..10000 m; a wrong type is refused too. The value stays.
    assert int_bits(_set(cli, step, "GF_ACTION", 6, 6).param_value) == 4
    assert _set(cli, step, "GF_MAX_HOR_DIST", -1.0, 9).param_value == 25.5
    assert _set(cli, step, "GF_MAX_VER_DIST", 20000.0, 9).param_value == 12.0
    assert _set(cli, step, "GF_MAX_VER_DIST", 7, 6).param_value == 12.0  # INT32 bits for a FLOAT
    assert "PARAM_SET refused" in sim.log()


def _fly_out(sim, cli, step, v_east: float, v_up: float) -> None:
    """Arm, take off to 2.5 m, OFFBOARD, then a velocity setpoint (ENU east, up) streamed every step."""
    assert cli.command(1, 1, 400, 1, step=step).result == 0
    assert cli.command(1, 1, 22, 0, 0, 0, math.nan, math.nan, math.nan, math.nan, step=step).result == 0
    _climb_until_hold(cli, step)
    for _ in range(10):
        cli.setpoint_velocity_ned(1, 0.0, v_east, -v_up)
        step()
    assert cli.set_mode(1, Px4Mode.OFFBOARD, step=step).result == 0


@pytest.mark.parametrize("action, mode", [(2, "AUTO.LOITER"), (5, "AUTO.LAND"), (1, "OFFBOARD")])
def test_a_horizontal_geofence_breach_runs_gf_action(sim1, action, mode):
    """GF_MAX_HOR_DIST 3 m about home: flying east at 2 m/s in OFFBOARD, the vehicle crosses it; PX4's critical
    text, then GF_ACTION: 2 Hold (stops near the fence), 5 Land, 1 the text only (it flies on)."""
    sim, cli, step = sim1
    _set(cli, step, "GF_MAX_HOR_DIST", 3.0, 9)
    _set(cli, step, "GF_ACTION", action, 6)
    n = len(cli.log)
    _fly_out(sim, cli, step, 2.0, 0.0)
    crossed_at = None
    for k in range(200):  # 4 s of sim time
        cli.setpoint_velocity_ned(1, 0.0, 2.0, 0.0)
        step()
        x = sim.ctl.truth()["vehicles"][0]["position"][0] if k % 5 == 0 else None
        if crossed_at is None and x is not None and x > 3.0:
            crossed_at = k
    assert crossed_at is not None
    said = texts(cli, n)
    assert (1, CRITICAL, "Maximum distance from home reached (3.00000)") in said, said
    assert sum(1 for _, _, t in said if t.startswith("Maximum distance")) == 1  # once per excursion
    truth = sim.ctl.truth()["vehicles"][0]
    assert truth["mode"] == mode, truth
    if action == 2:
        assert 3.0 < truth["position"][0] < 4.5, truth  # held just past the fence, not at the setpoint's 8 m
    elif action == 1:
        assert truth["position"][0] > 6.0, truth


def test_a_vertical_geofence_breach_holds(sim1):
    sim, cli, step = sim1
    _set(cli, step, "GF_MAX_VER_DIST", 4.0, 9)
    n = len(cli.log)
    _fly_out(sim, cli, step, 0.0, 1.0)
    for _ in range(250):
        cli.setpoint_velocity_ned(1, 0.0, 0.0, -1.0)
        step()
    said = texts(cli, n)
    assert (1, CRITICAL, "Maximum altitude above home reached (4.00000)") in said, said
    truth = sim.ctl.truth()["vehicles"][0]
    assert truth["mode"] == "AUTO.LOITER" and 4.0 < truth["position"][2] < 5.0, truth  # GF_ACTION's default 2
