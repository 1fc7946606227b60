"""agent_sim with pymavlink, raw MAVLink messages, in lockstep (deterministic and fast)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from protocol.camera import hfov_rad, sensor_size_mm
from protocol.px4 import Px4Mode
from tests.simtools.mav import MavClient, gcs_heartbeat_frame, int_bits, packer, raw_socket_to
from tests.simtools.process import SimProcess

DT = 0.02


def _hb(msg, sysid=1):
    return msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == sysid and msg.get_srcComponent() == 1


@pytest.fixture
def sim1():
    with SimProcess(1, lockstep=True) as sim:
        cli = MavClient(sim.base_port)
        step = lambda: sim.ctl.step(DT)  # noqa: E731
        # pymavlink's udpin answers the last sender: hear the vehicle before talking to it.
        cli.wait(lambda m: _hb(m), 2, step)
        yield sim, cli, step
        cli.close()


def _airborne(sim, cli, step, sysid=1):
    assert cli.command(sysid, 1, 400, 1, step=step).result == 0
    assert cli.command(sysid, 1, 22, 0, 0, 0, math.nan, math.nan, math.nan, math.nan, step=step).result == 0
    cli.wait(lambda m: _hb(m, sysid) and cli.mode_of(m) is Px4Mode.AUTO_LOITER, 10, step)


def test_takeoff_offboard_velocity_land(sim1):
    sim, cli, step = sim1
    hb = cli.wait(lambda m: _hb(m), 2, step)
    assert hb.type == 2 and hb.autopilot == 12 and not hb.base_mode & 128
    ack = cli.command(1, 1, 400, 1, step=step)
    assert ack.result == 0 and ack.get_srcComponent() == 1
    # A heartbeat follows the ACK at once (same step), already armed.
    assert cli.wait(lambda m: _hb(m), 0.5).base_mode & 128
    assert cli.command(1, 1, 22, 0, 0, 0, math.nan, math.nan, math.nan, math.nan, step=step).result == 0
    cli.wait(lambda m: _hb(m) and cli.mode_of(m) is Px4Mode.AUTO_LOITER, 10, step)
    lp = cli.wait(lambda m: m.get_type() == "LOCAL_POSITION_NED", 1, step)
    assert lp.z == pytest.approx(-2.5, abs=0.1)  # MIS_TAKEOFF_ALT default 2.5 m (param7 NaN)
    # Offboard with velocity north 0.5, east 1.0 (NED); stream one setpoint per step.
    vn, ve = 0.5, 1.0

    def sp_step():
        cli.setpoint_velocity_ned(1, vn, ve, 0.0)
        sim.ctl.step(DT)

    for _ in range(5):
        sp_step()
    assert cli.set_mode(1, Px4Mode.OFFBOARD, step=sp_step).result == 0
    cli.wait(lambda m: _hb(m) and cli.mode_of(m) is Px4Mode.OFFBOARD, 1, sp_step)
    for _ in range(int(1.5 / DT)):  # let the first-order response settle (tau 0.15 s)
        sp_step()
    samples = []
    for _ in range(int(2.0 / DT)):
        sp_step()
        samples += [m for m in cli.drain() if m.get_type() == "LOCAL_POSITION_NED"]
    t = np.array([s.time_boot_ms for s in samples]) / 1000.0
    x = np.array([s.x for s in samples])
    y = np.array([s.y for s in samples])
    # Position must move at the commanded velocity (slope of a least-squares line, over 2 s).
    assert np.polyfit(t, x, 1)[0] == pytest.approx(vn, rel=0.02)
    assert np.polyfit(t, y, 1)[0] == pytest.approx(ve, rel=0.02)
    assert samples[-1].vx == pytest.approx(vn, abs=0.02)
    assert abs(samples[-1].z + 2.5) < 0.1  # holds altitude
    # Land, touch down, disarm.
    assert cli.command(1, 1, 21, step=step).result == 0
    cli.wait(lambda m: m.get_type() == "EXTENDED_SYS_STATE" and m.landed_state == 1, 15, step)
    ack = cli.command(1, 1, 400, 0, step=step)
    assert ack.result == 0
    assert not cli.wait(lambda m: _hb(m), 2, step).base_mode & 128


def test_offboard_refused_without_setpoints(sim1):
    sim, cli, step = sim1
    _airborne(sim, cli, step)
    ack = cli.set_mode(1, Px4Mode.OFFBOARD, step=step)
    assert ack.result != 0  # TEMPORARILY_REJECTED in PX4
    assert cli.mode_of(cli.wait(lambda m: _hb(m), 2, step)) is Px4Mode.AUTO_LOITER
    assert "OFFBOARD refused" in sim.log()


@pytest.mark.parametrize("loss_t,action,mode", [(0.5, 4, Px4Mode.AUTO_LAND), (1.0, 0, Px4Mode.POSCTL)])
def test_failsafe_after_setpoints_stop(sim1, loss_t, action, mode):
    sim, cli, step = sim1
    P = packer()
    # COM_OF_LOSS_T is REAL32, COM_OBL_RC_ACT is INT32 (bits in the float).
    cli.conn.mav.param_set_send(1, 1, b"COM_OF_LOSS_T", loss_t, 9)
    cli.wait(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "COM_OF_LOSS_T", 1, step)
    cli.conn.mav.param_set_send(1, 1, b"COM_OBL_RC_ACT", struct_float(action), 6)
    pv = cli.wait(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "COM_OBL_RC_ACT", 1, step)
    assert int_bits(pv.param_value) == action
    del P
    _airborne(sim, cli, step)

    def sp_step():
        cli.setpoint_velocity_ned(1, 0.2, 0.0, 0.0)
        sim.ctl.step(DT)

    for _ in range(5):
        sp_step()
    assert cli.set_mode(1, Px4Mode.OFFBOARD, step=sp_step).result == 0
    for _ in range(25):
        sp_step()
    t_stop = sim.ctl.ping()["t"]  # the last setpoint went in before this instant
    hb = cli.wait(lambda m: _hb(m) and cli.mode_of(m) is not Px4Mode.OFFBOARD, 5, step)
    elapsed = hb_time(sim) - t_stop
    assert cli.mode_of(hb) is mode
    # The failsafe must come after COM_OF_LOSS_T, and within one tick plus one step of it.
    assert loss_t - DT <= elapsed <= loss_t + 0.05, elapsed


def hb_time(sim) -> float:
    return sim.ctl.ping()["t"]


def struct_float(v: int) -> float:
    import struct

    return struct.unpack("<f", struct.pack("<i", v))[0]


def test_params_list_complete_and_int32_exact(sim1):
    sim, cli, step = sim1
    cli.conn.mav.param_request_list_send(1, 1)
    cli.conn.mav.param_request_list_send(1, 1)  # asked twice while it streams: still one list
    step()
    first = [m for m in cli.drain() if m.get_type() == "PARAM_VALUE"]
    assert 1 <= len(first) <= 5  # streamed at 200 per second of sim time (2 per 10 ms tick), not at once
    for _ in range(10):
        step()
    values = first + [m for m in cli.drain() if m.get_type() == "PARAM_VALUE"]
    got = {m.param_id: m for m in values}
    count = next(iter(got.values())).param_count
    assert len(got) == count == len(values) >= 5
    assert sorted(m.param_index for m in got.values()) == list(range(count))
    for name in ("MIS_TAKEOFF_ALT", "COM_OF_LOSS_T", "COM_OBL_RC_ACT", "MPC_XY_VEL_MAX", "MPC_Z_VEL_MAX_UP"):
        assert name in got
    assert got["MIS_TAKEOFF_ALT"].param_value == pytest.approx(2.5) and got["MIS_TAKEOFF_ALT"].param_type == 9
    assert got["COM_OBL_RC_ACT"].param_type == 6 and int_bits(got["COM_OBL_RC_ACT"].param_value) == 0
    assert int_bits(got["SYS_AUTOSTART"].param_value) == 10016
    assert int_bits(got["MAV_SYS_ID"].param_value) == 1
    # Set an INT32 and a REAL32, read them back by name and by index.
    cli.conn.mav.param_set_send(1, 1, b"COM_OBL_RC_ACT", struct_float(5), 6)
    cli.conn.mav.param_set_send(1, 1, b"MIS_TAKEOFF_ALT", 7.25, 9)
    step()
    cli.drain()
    cli.conn.mav.param_request_read_send(1, 1, b"COM_OBL_RC_ACT", -1)
    cli.conn.mav.param_request_read_send(1, 1, b"", got["MIS_TAKEOFF_ALT"].param_index)
    step()
    back = {m.param_id: m for m in cli.drain() if m.get_type() == "PARAM_VALUE"}
    assert int_bits(back["COM_OBL_RC_ACT"].param_value) == 5
    assert back["MIS_TAKEOFF_ALT"].param_value == 7.25
    # Refused sets leave the value alone and are answered with the value in force.
    cli.conn.mav.param_set_send(1, 1, b"MIS_TAKEOFF_ALT", math.nan, 9)
    cli.conn.mav.param_set_send(1, 1, b"MAV_SYS_ID", struct_float(9), 6)
    cli.conn.mav.param_set_send(1, 1, b"COM_OBL_RC_ACT", struct_float(99), 6)
    step()
    back = {m.param_id: m for m in cli.drain() if m.get_type() == "PARAM_VALUE"}
    assert back["MIS_TAKEOFF_ALT"].param_value == 7.25
    assert int_bits(back["MAV_SYS_ID"].param_value) == 1
    assert int_bits(back["COM_OBL_RC_ACT"].param_value) == 5
    assert "PARAM_SET refused" in sim.log()
    # The takeoff then climbs to the new MIS_TAKEOFF_ALT.
    _airborne(sim, cli, step)
    lp = cli.wait(lambda m: m.get_type() == "LOCAL_POSITION_NED", 1, step)
    assert lp.z == pytest.approx(-7.25, abs=0.1)


def test_requests_rates_mission_and_unsupported(sim1):
    sim, cli, step = sim1
    assert cli.command(1, 1, 512, 148, step=step).result == 0
    av = cli.wait(lambda m: m.get_type() == "AUTOPILOT_VERSION", 1, step)
    assert av.capabilities & 8192 and av.capabilities & 16  # MAVLink 2, bytewise param encoding
    assert cli.command(1, 1, 512, 242, step=step).result == 0
    cli.wait(lambda m: m.get_type() == "HOME_POSITION", 1, step)
    assert cli.command(1, 1, 512, 9999, step=step).result == 3
    assert cli.command(1, 1, 183, 1, 1, step=step).result == 3  # DO_SET_SERVO: not implemented
    cli.conn.mav.mission_request_list_send(1, 1, 0)
    assert cli.wait(lambda m: m.get_type() == "MISSION_COUNT", 1, step).count == 0
    # 511: LOCAL_POSITION_NED at 50 Hz, counted over 2 s of sim time; then stopped.
    assert cli.command(1, 1, 511, 32, 20000, step=step).result == 0
    cli.drain()
    for _ in range(int(2.0 / DT)):
        step()
    n = sum(1 for m in cli.drain() if m.get_type() == "LOCAL_POSITION_NED")
    assert 99 <= n <= 101
    assert cli.command(1, 1, 511, 32, -1, step=step).result == 0
    cli.drain()
    for _ in range(20):
        step()
    assert not [m for m in cli.drain() if m.get_type() == "LOCAL_POSITION_NED"]
    assert cli.command(1, 1, 511, 12345, 1000, step=step).result == 3


MISSION = """
[mission]
name = "zoomtest"
[sensing]
r = 5.0
[limits]
focal_min = 4.0
focal_max = 12.0
zoom_rate = 2.0
speed = 2.0
climb = 1.0
[[agents]]
id = 7
position = [10.0, -5.0, 20.0]
focal_length = 4.0
mavlink = "udpin:127.0.0.1:{port}"
[[agents]]
id = 8
position = [-3.0, 4.0, 20.0]
focal_length = 6.0
mavlink = "udpin:127.0.0.1:{port}"
"""


@pytest.fixture
def sim2(tmp_path):
    from tests.simtools.ports import free_udp_ports

    port = free_udp_ports(1)[0]
    path = tmp_path / "m.toml"
    path.write_text(MISSION.format(port=port))
    # Both vehicles send to the same client port: two vehicles behind one client.
    with SimProcess(2, lockstep=True, mission=str(path), base_port=port) as sim:
        cli = MavClient(port)
        step = lambda: sim.ctl.step(DT)  # noqa: E731
        cli.wait(lambda m: _hb(m, 2), 2, step)
        yield sim, cli, step
        cli.close()


def test_zoom_focal_length_settings_and_hfov(sim2):
    sim, cli, step = sim2
    w, _ = sensor_size_mm(5.0)  # 8 mm wide
    ack = cli.command(1, 100, 531, 3, 10.0, step=step)
    assert ack.result == 0 and ack.get_srcComponent() == 100
    t0 = sim.ctl.ping()["t"]
    # 4 -> 10 mm at 2 mm/s: 3 s; then zoomLevel = (10-4)/(12-4) = 75 %, hfov = 2 atan(8/20).
    st = cli.wait(lambda m: m.get_type() == "CAMERA_SETTINGS" and m.get_srcSystem() == 1
                  and abs(m.zoomLevel - 75.0) < 1e-3, 10, step)
    assert st.get_srcComponent() == 100
    assert sim.ctl.ping()["t"] - t0 == pytest.approx(3.0, abs=0.1)
    fov = cli.wait(lambda m: m.get_type() == "CAMERA_FOV_STATUS" and m.get_srcSystem() == 1, 1, step)
    fovs = [m for m in cli.log if m.get_type() == "CAMERA_FOV_STATUS" and m.get_srcSystem() == 1]
    assert fovs[-1].hfov == pytest.approx(math.degrees(hfov_rad(w, 10.0)), abs=1e-3)
    del fov
    # Vehicle 2's camera did not move; CAMERA_INFORMATION has the lens and the 4:3 sensor.
    assert cli.command(2, 100, 512, 259, step=step).result == 0
    info = cli.wait(lambda m: m.get_type() == "CAMERA_INFORMATION" and m.get_srcSystem() == 2, 1, step)
    assert (info.sensor_size_h, info.sensor_size_v) == (pytest.approx(8.0), pytest.approx(6.0))
    assert info.focal_length == pytest.approx(6.0)
    # Range zoom (type 2) and a NaN value (refused).
    assert cli.command(2, 100, 531, 2, 50.0, step=step).result == 0
    assert cli.command(2, 100, 531, 3, math.nan, step=step).result == 2
    truth = sim.ctl.advance(3.0, 0.1)
    del truth
    v = sim.ctl.truth()["vehicles"]
    assert v[1]["focal_length"] == pytest.approx(8.0)  # 50 % of 4..12 mm
    assert v[0]["position"] == [10.0, -5.0, 0.0] and v[1]["id"] == 8  # on the ground below the agent


def test_camera_state_at_most_5_hz_under_a_zoom_command_every_step(sim2):
    """A supervisor commands the zoom every control step (20 Hz), each a small move that settles within the
    step: every command is acknowledged, the camera's state comes at most every 0.2 s (not an answer per
    command and per settling), and the last change is reported."""
    sim, cli, _ = sim2
    cli.drain()
    t0 = sim.ctl.ping()["t"]
    for k in range(1, 41):  # 4 -> 6 mm in 0.05 mm steps at 20 Hz (1 mm/s, the lens moves 2 mm/s)
        cli.conn.mav.command_long_send(1, 100, 531, 0, 3, 4.0 + 0.05 * k, 0, 0, 0, 0, 0)
        sim.ctl.step(0.05)
        cli.drain()
    sim.ctl.advance(1.0, 0.05)
    cli.drain()
    ours = [m for m in cli.log if m.get_srcSystem() == 1 and m.get_srcComponent() == 100]
    acks = [m for m in ours if m.get_type() == "COMMAND_ACK" and m.command == 531]
    settings = [m for m in ours if m.get_type() == "CAMERA_SETTINGS"]
    fovs = [m for m in ours if m.get_type() == "CAMERA_FOV_STATUS"]
    assert len(acks) == 40 and all(a.result == 0 for a in acks)
    span = sim.ctl.ping()["t"] - t0  # 3 s, of which 2 s commanded
    assert 8 <= len(settings) <= 2.0 / 0.2 + 2 and len(fovs) == len(settings)
    stamps = [m.time_boot_ms / 1000 for m in settings]
    assert min(b - a for a, b in zip(stamps, stamps[1:], strict=False)) >= 0.2 - 1e-6 and span == pytest.approx(3.0)
    assert settings[-1].zoomLevel == pytest.approx(25.0, abs=1e-3)  # 6 mm of 4..12: the final state reported
    assert sim.ctl.truth()["vehicles"][0]["focal_length"] == pytest.approx(6.0)


def test_two_vehicles_each_obey_only_their_target_system(sim2):
    sim, cli, step = sim2
    ports = sim.ready["local_ports"]
    P = packer()
    # One peer sends every message to both vehicles' sockets; each must act only on its own. (Its GCS
    # heartbeat first: both vehicles hear the ground station, the arm command is then the only difference.)
    raw_socket_to(ports, gcs_heartbeat_frame(P))
    raw_socket_to(ports, P.command_long_encode(2, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(P))
    P.seq += 1
    step()
    step()
    acks = [m for m in cli.drain() if m.get_type() == "COMMAND_ACK"]
    assert [m.get_srcSystem() for m in acks] == [2]
    v = sim.ctl.truth()["vehicles"]
    assert [x["armed"] for x in v] == [False, True]
    raw_socket_to(ports, P.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(P))
    step()
    raw_socket_to(ports, P.command_long_encode(1, 1, 22, 0, 0, 0, 0, 0, math.nan, math.nan, math.nan).pack(P))
    for _ in range(int(3.0 / DT)):
        step()
    v = sim.ctl.truth()["vehicles"]
    assert v[0]["position"][2] == pytest.approx(2.5, abs=0.1) and v[1]["position"][2] == 0.0
    # A setpoint for vehicle 2 only: vehicle 1 (in AUTO.LOITER) must not move.
    for _ in range(int(1.0 / DT)):
        raw_socket_to(ports, P.set_position_target_local_ned_encode(0, 2, 1, 1, 3527, 0, 0, 0, 1, 0, 0,
                                                                    0, 0, 0, 0, 0).pack(P))
        step()
    v2 = sim.ctl.truth()["vehicles"]
    # (1 m/s north for 1 s would have moved it about 1 m; it holds within millimetres.)
    assert v2[0]["position"][:2] == pytest.approx(v[0]["position"][:2], abs=5e-3)
    assert v2[0]["mode"] == "AUTO.LOITER"
    # GLOBAL_POSITION_INT sits about the configured home: vehicle 2 spawned 4 m north of the origin.
    g = cli.wait(lambda m: m.get_type() == "GLOBAL_POSITION_INT" and m.get_srcSystem() == 2, 2, step)
    assert (g.lat / 1e7 - 47.397742) * math.pi / 180 * 6371000.0 == pytest.approx(4.0, abs=0.02)


# ----- the data link: PX4 treats a GCS HEARTBEAT as its data link --------------------------------------

PREARM = 1 << 28  # MAV_SYS_STATUS_PREARM_CHECK
NO_LINK = "Preflight Fail: No connection to the ground control station"
DENIED = "Arming denied: Resolve system health failures first"


def _set_int(cli, step, name: str, value: int) -> int:
    """PARAM_SET of an INT32; returns the value in force from the PARAM_VALUE answer."""
    cli.conn.mav.param_set_send(1, 1, name.encode(), struct_float(value), 6)
    pv = cli.wait(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name, 1, step)
    assert pv.param_type == 6
    return int_bits(pv.param_value)


def _advance(sim, cli, seconds: float) -> None:
    """Step the sim by `seconds` while reading what it sends (an unread socket overflows in a few seconds)."""
    end = sim.ctl.ping()["t"] + seconds
    while sim.ctl.step(0.1) < end - 1e-9:
        cli.drain()
    cli.drain()


def _sys_status(cli, step):
    cli.drain()
    return cli.wait(lambda m: m.get_type() == "SYS_STATUS" and m.get_srcSystem() == 1, 2, step)


def test_arming_needs_a_gcs_heartbeat():
    """No GCS HEARTBEAT: arming TEMPORARILY_REJECTED with PX4's two STATUSTEXTs, the pre-arm bit clear;
    one HEARTBEAT of type GCS (not of another type) and arming is accepted; older than COM_DL_LOSS_T it no
    longer counts; COM_RC_IN_MODE 4 with NAV_DLL_ACT 0 arms without a data link, as in PX4."""
    with SimProcess(1, lockstep=True) as sim:
        cli = MavClient(sim.base_port, gcs_heartbeat=False)
        step = lambda: sim.ctl.step(DT)  # noqa: E731
        cli.wait(lambda m: _hb(m), 2, step)
        assert not _sys_status(cli, step).onboard_control_sensors_health & PREARM
        ack = cli.command(1, 1, 400, 1, step=step)
        assert ack.result == 1 and ack.get_srcComponent() == 1  # MAV_RESULT_TEMPORARILY_REJECTED
        step()
        texts = cli.statustexts(1)
        assert (4, NO_LINK) in texts and (2, DENIED) in texts, texts  # WARNING, CRITICAL
        assert not sim.ctl.truth()["vehicles"][0]["armed"]
        assert "arming denied" in sim.log()
        # A HEARTBEAT of another type (an onboard computer, MAV_TYPE_ONBOARD_CONTROLLER) is no data link.
        cli.conn.mav.heartbeat_send(18, 8, 0, 0, 4)
        step()
        assert cli.command(1, 1, 400, 1, step=step).result == 1
        # The ground station's HEARTBEAT: the link is up at once.
        cli.heartbeat()
        step()
        assert _sys_status(cli, step).onboard_control_sensors_health & PREARM
        assert cli.command(1, 1, 400, 1, step=step).result == 0
        assert sim.ctl.truth()["vehicles"][0]["armed"]
        assert cli.command(1, 1, 400, 0, step=step).result == 0
        # Silent for more than COM_DL_LOSS_T (10 s): the link is lost, arming refused again.
        _advance(sim, cli, 10.2)
        assert cli.command(1, 1, 400, 1, step=step).result == 1
        assert (6, "Connection to ground station lost") in cli.statustexts(1)
        # Back: "Data link regained".
        cli.heartbeat()
        step()
        step()
        assert (6, "Data link regained") in cli.statustexts(1)
        assert cli.command(1, 1, 400, 1, step=step).result == 0
        assert cli.command(1, 1, 400, 0, step=step).result == 0
        # Stick input disabled and no data-link failsafe: PX4 requires no data link to arm.
        _advance(sim, cli, 10.2)
        assert _set_int(cli, step, "COM_RC_IN_MODE", 4) == 4
        assert cli.command(1, 1, 400, 1, step=step).result == 0
        assert cli.command(1, 1, 400, 0, step=step).result == 0
        # ... but with a data-link failsafe configured it does.
        assert _set_int(cli, step, "NAV_DLL_ACT", 1) == 1
        assert cli.command(1, 1, 400, 1, step=step).result == 1
        assert "Traceback" not in sim.log()
        cli.close()


def test_data_link_parameters():
    with SimProcess(1, lockstep=True) as sim:
        cli = MavClient(sim.base_port)
        step = lambda: sim.ctl.step(DT)  # noqa: E731
        cli.wait(lambda m: _hb(m), 2, step)
        cli.conn.mav.param_request_list_send(1, 1)
        sim.ctl.step(0.2)  # the list streams at 200 per second of sim time
        got = {m.param_id: m for m in cli.drain() if m.get_type() == "PARAM_VALUE"}
        for name, default in (("COM_DL_LOSS_T", 10), ("NAV_DLL_ACT", 0), ("COM_RC_IN_MODE", 3)):
            assert got[name].param_type == 6 and int_bits(got[name].param_value) == default, name
        # PX4's ranges: COM_DL_LOSS_T 5..300 s; NAV_DLL_ACT 5 (terminate) and 6 (disarm) are not simulated.
        assert _set_int(cli, step, "COM_DL_LOSS_T", 2) == 10
        assert _set_int(cli, step, "COM_DL_LOSS_T", 7) == 7
        assert _set_int(cli, step, "NAV_DLL_ACT", 5) == 0
        assert _set_int(cli, step, "NAV_DLL_ACT", 6) == 0
        assert _set_int(cli, step, "NAV_DLL_ACT", 2) == 2
        cli.close()


@pytest.mark.parametrize("action,mode", [(0, Px4Mode.OFFBOARD), (1, Px4Mode.AUTO_LOITER), (2, Px4Mode.AUTO_RTL),
                                         (3, Px4Mode.AUTO_LAND)])
def test_data_link_loss_failsafe(sim1, action, mode):
    """In OFFBOARD with setpoints streaming, the GCS heartbeats stop: after COM_DL_LOSS_T the vehicle runs
    NAV_DLL_ACT (0: nothing, it flies on in OFFBOARD), with PX4's STATUSTEXTs; when they come back the
    link is regained and the failsafe's mode stays."""
    sim, cli, step = sim1
    loss_t = 5
    assert _set_int(cli, step, "COM_DL_LOSS_T", loss_t) == loss_t
    assert _set_int(cli, step, "NAV_DLL_ACT", action) == action
    _airborne(sim, cli, step)

    def sp_step():
        cli.setpoint_velocity_ned(1, 0.2, 0.0, 0.0)
        sim.ctl.step(DT)

    for _ in range(5):
        sp_step()
    assert cli.set_mode(1, Px4Mode.OFFBOARD, step=sp_step).result == 0
    for _ in range(10):
        sp_step()
    cli.gcs_heartbeat = False
    cli.heartbeat()  # the last one: handled at the start of the next step, at sim time t_last
    t_last = sim.ctl.ping()["t"]
    if action == 0:
        while sim.ctl.ping()["t"] < t_last + loss_t + 1.0:
            sp_step()
            cli.drain()
        assert sim.ctl.truth()["vehicles"][0]["mode"] == "OFFBOARD"
        texts = [t for _, t in cli.statustexts(1)]
        assert "Connection to ground station lost" in texts and not [t for t in texts if "Failsafe" in t]
        return
    hb = cli.wait(lambda m: _hb(m) and cli.mode_of(m) is not Px4Mode.OFFBOARD, loss_t + 3, sp_step)
    elapsed = sim.ctl.ping()["t"] - t_last
    assert cli.mode_of(hb) is mode
    assert loss_t - DT <= elapsed <= loss_t + 0.05, elapsed
    step()
    texts = cli.statustexts(1)
    assert (6, "Connection to ground station lost") in texts
    assert (4, f"Failsafe activated: No connection to the ground control station, switching to {mode.label}") \
        in texts, texts
    cli.gcs_heartbeat = True
    cli.heartbeat()
    for _ in range(3):
        sp_step()
        cli.drain()
    assert (6, "Data link regained") in cli.statustexts(1)
    assert sim.ctl.truth()["vehicles"][0]["mode"] == mode.label  # the failsafe's mode stays
    if mode is Px4Mode.AUTO_LAND:
        cli.wait(lambda m: m.get_type() == "EXTENDED_SYS_STATE" and m.landed_state == 1, 15, step)
