"""`gcs check`: the judgments on their own (PX4's parameters against the mission), then the whole check
against a real agent-sim process: with its defaults (PX4's), with the values the check asks for, and with
deliberately wrong parameters set over MAVLink (PARAM_SET)."""

from __future__ import annotations

import os
import struct
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

from gcs.mission import load_mission
from gcs.run.check import (
    FAIL,
    NOT_REPORTED,
    PARAMS,
    PASS,
    WARN,
    CheckOptions,
    Row,
    group_rows,
    judge_params,
    judge_timesync,
    run_check,
)
from gcs.run.settings import run_settings
from gcs.run.simchild import sim_mission_text
from tests.simtools.process import SimProcess

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "missions" / "paper.toml"
# PX4's defaults (v1.15) of the parameters the check reads; GF_* as PX4 ships them (the fence off).
PX4_DEFAULTS = {"COM_OF_LOSS_T": 1.0, "COM_OBL_RC_ACT": 0, "NAV_DLL_ACT": 0, "COM_DL_LOSS_T": 10,
                "COM_RC_IN_MODE": 3, "MIS_TAKEOFF_ALT": 2.5, "GF_ACTION": 2, "GF_MAX_HOR_DIST": 0,
                "GF_MAX_VER_DIST": 0}
GOOD = {**PX4_DEFAULTS, "COM_OBL_RC_ACT": 5, "NAV_DLL_ACT": 3, "GF_MAX_HOR_DIST": 30, "GF_MAX_VER_DIST": 20}
HOME = np.array([-1.8, -1.6, 0.0])  # agent 0's spawn point, on the ground


def _paper(**links):
    with PAPER.open("rb") as fh:
        d = tomllib.load(fh)
    for k, text in links.items():
        d["agents"][int(k[1:])]["mavlink"] = text
    return load_mission(d)


def _judge(p, rc=False, home=HOME):
    m = _paper()
    return {item: (value, need, status, fix) for item, value, need, status, fix in
            judge_params(m, run_settings(m), p, rc=rc, home_enu=home)}


# --- the judgments ---------------------------------------------------------------------------------------
@pytest.mark.fast
def test_px4_defaults_fail_the_two_failsafe_actions_without_rc():
    j = _judge(PX4_DEFAULTS)
    assert set(j) == set(PARAMS)
    assert {k for k, v in j.items() if v[2] == FAIL} == {"COM_OBL_RC_ACT", "NAV_DLL_ACT"}
    assert j["COM_OBL_RC_ACT"][3] == "param set COM_OBL_RC_ACT 5" and j["NAV_DLL_ACT"][3] == "param set NAV_DLL_ACT 3"
    assert {k for k, v in j.items() if v[2] == WARN} == {"GF_MAX_HOR_DIST", "GF_MAX_VER_DIST"}  # the fence off
    # farthest vertex of the 12 m square from (-1.8, -1.6): (6, 6) at hypot(7.8, 7.6) = 10.89 m, + 0.5 margin
    assert j["GF_MAX_HOR_DIST"][3] == "param set GF_MAX_HOR_DIST 13"
    assert j["GF_MAX_VER_DIST"][3] == "param set GF_MAX_VER_DIST 10"  # z_max 8 + 0.5, + 1, rounded up
    # with a pilot on RC, position mode is a fine offboard-loss action
    assert _judge(PX4_DEFAULTS, rc=True)["COM_OBL_RC_ACT"][2] == PASS


@pytest.mark.fast
def test_good_values_pass():
    j = _judge(GOOD)
    assert all(v[2] == PASS for v in j.values()), j


@pytest.mark.fast
@pytest.mark.parametrize(("name", "value", "status", "fix"), [
    ("COM_OF_LOSS_T", 30.0, FAIL, "param set COM_OF_LOSS_T 1"),  # 30 m of drift at 1 m/s
    ("COM_OF_LOSS_T", 0.05, FAIL, "param set COM_OF_LOSS_T 1"),  # below 2 dt = 0.1 s
    ("COM_OF_LOSS_T", 0.1, PASS, ""),
    ("COM_OBL_RC_ACT", 4, PASS, ""),
    ("COM_OBL_RC_ACT", 3, WARN, "param set COM_OBL_RC_ACT 5"),
    ("COM_OBL_RC_ACT", 7, FAIL, "param set COM_OBL_RC_ACT 5"),
    ("NAV_DLL_ACT", 1, WARN, "param set NAV_DLL_ACT 3"),
    ("NAV_DLL_ACT", 6, FAIL, "param set NAV_DLL_ACT 3"),
    ("COM_DL_LOSS_T", 300, FAIL, "param set COM_DL_LOSS_T 10"),
    ("MIS_TAKEOFF_ALT", 20.0, FAIL, "param set MIS_TAKEOFF_ALT 3"),  # above z_max = 8
    ("MIS_TAKEOFF_ALT", 1.0, FAIL, "param set MIS_TAKEOFF_ALT 3"),  # below z_min = 1.5
    ("MIS_TAKEOFF_ALT", 4.0, WARN, "param set MIS_TAKEOFF_ALT 3"),  # above the start altitude 3 m
    ("GF_ACTION", 4, FAIL, "param set GF_ACTION 2"),
    ("GF_ACTION", 1, WARN, "param set GF_ACTION 2"),
    ("GF_MAX_HOR_DIST", 10.0, FAIL, "param set GF_MAX_HOR_DIST 13"),  # inside the polygon's reach
    ("GF_MAX_VER_DIST", 8.0, FAIL, "param set GF_MAX_VER_DIST 10"),
    ("COM_RC_IN_MODE", 4, PASS, ""),
])
def test_one_parameter(name, value, status, fix):
    v = _judge({**GOOD, name: value})[name]
    assert (v[2], v[3]) == (status, fix), v


@pytest.mark.fast
def test_unreported_parameters_warn_and_home_matters():
    j = _judge({**GOOD, "GF_ACTION": None, "COM_OF_LOSS_T": None})
    assert j["GF_ACTION"][:3:2] == (NOT_REPORTED, WARN) and j["COM_OF_LOSS_T"][0] == NOT_REPORTED
    assert _judge(GOOD, home=None)["GF_MAX_HOR_DIST"][0] == "home unknown"
    # a home 3 m up (a rooftop): MIS_TAKEOFF_ALT 2.5 puts the take-off at 5.5 m, above the 3 m start
    assert _judge(GOOD, home=HOME + [0, 0, 3.0])["MIS_TAKEOFF_ALT"][2] == WARN


@pytest.mark.fast
def test_timesync_and_grouping():
    assert judge_timesync(0.05, [])[0:3:2] == (NOT_REPORTED, WARN)
    assert judge_timesync(0.05, [1.0, 2.0, 3.0])[2] == PASS
    assert judge_timesync(0.05, [80.0, 90.0])[2] == WARN
    rows = [Row("agent 0", "A", "1", "n", PASS), Row("agent 1", "B", "x", "n", FAIL), Row("agent 1", "A", "1", "n",
                                                                                        PASS)]
    assert group_rows(rows) == [Row("agents 0, 1", "A", "1", "n", PASS), Row("agent 1", "B", "x", "n", FAIL)]


# --- against agent-sim ------------------------------------------------------------------------------------
def _f32_bits(v: int) -> float:
    return struct.unpack("<f", struct.pack("<i", int(v)))[0]


INT32 = {"COM_OBL_RC_ACT", "NAV_DLL_ACT", "COM_DL_LOSS_T", "COM_RC_IN_MODE", "GF_ACTION"}


def set_params(sim: SimProcess, values: dict[str, float]) -> None:
    """PARAM_SET on every vehicle over its own MAVLink port, each answered by PARAM_VALUE with the value."""
    for k in range(sim.n):
        conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{sim.base_port + k}", source_system=255,
                                          source_component=190, dialect="common")
        try:
            assert conn.recv_match(type="HEARTBEAT", blocking=True, timeout=5) is not None
            for name, v in values.items():
                int32 = name in INT32
                conn.mav.param_set_send(k + 1, 1, name.encode(), _f32_bits(v) if int32 else float(v), 6 if int32 else 9)
                end = time.monotonic() + 5
                while time.monotonic() < end:
                    pv = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.5)
                    if pv is not None and pv.param_id == name:
                        got = struct.unpack("<i", struct.pack("<f", pv.param_value))[0] if int32 else pv.param_value
                        assert got == pytest.approx(v), (name, got, v)
                        break
                else:
                    raise AssertionError(f"no PARAM_VALUE for {name} from system {k + 1}")
        finally:
            conn.close()


@pytest.fixture(scope="module")
def team(tmp_path_factory):
    """agent-sim (no signing key) with the paper's four vehicles, 5x real time (the zoom probe takes 9 s of
    camera time), and the paper mission pointing each agent at its vehicle's port."""
    d = tmp_path_factory.mktemp("check")
    m = _paper()
    (d / "sim.toml").write_text(sim_mission_text(m))
    with SimProcess(m.n, mission=str(d / "sim.toml"), speed_up=5.0) as sim:
        text, k, out = PAPER.read_text(), 0, []
        for line in text.splitlines():
            out.append(line)
            if line.startswith("focal_length"):
                out.append(f'mavlink = "udpin://127.0.0.1:{sim.base_port + k}"')  # MAVSDK's form
                k += 1
        (d / "mission.toml").write_text("\n".join(out) + "\n")
        yield sim, d / "mission.toml"


def _by_status(report):
    out: dict[str, set[tuple[str, str]]] = {PASS: set(), WARN: set(), FAIL: set()}
    for r in report.rows:
        out[r.status].add((r.who, r.item))
    return out


def test_agent_sim_defaults(team):
    sim, path = team
    set_params(sim, PX4_DEFAULTS)  # agent-sim's own defaults, which are PX4's
    m = load_mission(path)
    report = run_check(m, run_settings(m), CheckOptions())
    s = _by_status(report)
    agents = [f"agent {a}" for a in range(4)]
    # PX4's defaults: the offboard-loss action is position mode (no RC here) and the data-link loss is off.
    assert s[FAIL] == {(a, item) for a in agents for item in ("COM_OBL_RC_ACT", "NAV_DLL_ACT")}, report.failed
    # PX4's geofence is off by default (both distances 0): reported, not a failure.
    assert s[WARN] == {(a, item) for a in agents for item in ("GF_MAX_HOR_DIST", "GF_MAX_VER_DIST")}
    assert all(r.value == "0: off" for r in report.warned)
    for item in ("HEARTBEAT", "SYS_STATUS", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "stream rates",
                 "COM_OF_LOSS_T", "COM_DL_LOSS_T", "MIS_TAKEOFF_ALT", "GF_ACTION", "CAMERA_INFORMATION", "sensor",
                 "zoom", "focal range", "TIMESYNC"):
        assert {(a, item) for a in agents} <= s[PASS], item
    assert {(a, "link budget (udpin)") for a in agents} <= s[PASS]
    assert report.exit_code == 1


def _cli(path, *extra):
    env = dict(os.environ, COLUMNS="250")
    r = subprocess.run([sys.executable, "-m", "gcs.cli", "check", str(path), "--quiet", *extra], capture_output=True,
                       text=True, timeout=180, cwd=ROOT, env=env)
    return r.returncode, r.stdout, r.stderr


def test_agent_sim_with_the_values_the_check_asks_for_passes(team):
    sim, path = team
    set_params(sim, GOOD)
    code, out, err = _cli(path)
    print(out)
    assert code == 0, out + err
    assert "gcs check paper: ready (0 warning(s))" in out
    assert "fail" not in out.replace("failsafe", "")
    code, out, _ = _cli(path, "--strict", "--no-zoom-probe")  # the unprobed lens fails a strict check
    assert code == 1 and "not probed" in out
    set_params(sim, {"GF_MAX_HOR_DIST": 0, "GF_MAX_VER_DIST": 0})  # the fence off again: warnings, still ready
    code, out, _ = _cli(path, "--no-zoom-probe")
    assert code == 0 and "gcs check paper: ready (12 warning(s))" in out  # 2 fence rows + the lens x 4 agents


def test_agent_sim_with_wrong_parameters_fails_those_rows(team):
    sim, path = team
    set_params(sim, {"COM_OBL_RC_ACT": 5, "NAV_DLL_ACT": 0, "COM_OF_LOSS_T": 30.0, "MIS_TAKEOFF_ALT": 20.0,
                     "COM_DL_LOSS_T": 10})
    m = load_mission(path)
    report = run_check(m, run_settings(m), CheckOptions(zoom_probe=False))
    failed = {(r.who, r.item): r for r in report.failed}
    assert {item for _, item in failed} == {"NAV_DLL_ACT", "COM_OF_LOSS_T", "MIS_TAKEOFF_ALT"}
    assert len(failed) == 12
    assert failed[("agent 0", "COM_OF_LOSS_T")].fix == "param set COM_OF_LOSS_T 1"
    assert failed[("agent 2", "NAV_DLL_ACT")].fix == "param set NAV_DLL_ACT 3"
    assert failed[("agent 3", "MIS_TAKEOFF_ALT")].fix == "param set MIS_TAKEOFF_ALT 3"
    code, out, _ = _cli(path, "--no-zoom-probe")
    print(out)
    assert code == 1 and "gcs check paper: 12 failed" in out  # rows grouped, failures counted per agent
    assert "agents 0, 1, 2, 3" in out and "param set COM_OF_LOSS_T 1" in out
    set_params(sim, {"NAV_DLL_ACT": 3, "COM_OF_LOSS_T": 1.0, "MIS_TAKEOFF_ALT": 2.5})


def test_a_silent_vehicle_fails_its_heartbeat_row(team, tmp_path):
    sim, path = team
    set_params(sim, {"COM_OBL_RC_ACT": 5, "NAV_DLL_ACT": 3})
    text = path.read_text().replace(f"127.0.0.1:{sim.base_port + 3}", f"127.0.0.1:{sim.base_port + 7}")
    (tmp_path / "m.toml").write_text(text)
    m = load_mission(tmp_path / "m.toml")
    report = run_check(m, run_settings(m), CheckOptions(zoom_probe=False, connect_timeout=2.0))
    (row,) = [r for r in report.failed if r.who == "agent 3"]
    assert row.item == "HEARTBEAT" and "none within 2 s" in row.value
    assert not [r for r in report.failed if r.who != "agent 3"]
    assert report.exit_code == 1


def test_agent_sim_with_a_fence_tighter_than_the_mission_fails_the_fence_rows(team):
    """PX4's own geofence set on agent-sim (PARAM_SET) tighter than the mission's domain and altitude range,
    and a breach action that stops the motors: those rows fail, each with the value that clears the mission."""
    sim, path = team
    set_params(sim, {**GOOD, "GF_ACTION": 4, "GF_MAX_HOR_DIST": 8.0, "GF_MAX_VER_DIST": 6.0})
    try:
        m = load_mission(path)
        report = run_check(m, run_settings(m), CheckOptions(zoom_probe=False))
        failed = {(r.who, r.item): r for r in report.failed}
        assert {item for _, item in failed} == {"GF_ACTION", "GF_MAX_HOR_DIST", "GF_MAX_VER_DIST"}
        assert len(failed) == 12
        assert failed[("agent 1", "GF_ACTION")].value == "4 Terminate: a breach stops the motors"
        assert failed[("agent 1", "GF_ACTION")].fix == "param set GF_ACTION 2"
        row = failed[("agent 0", "GF_MAX_HOR_DIST")]
        # agent 0's home (-1.8, -1.6): the farthest domain vertex (6, 6) at 10.9 m, + envelope_margin 0.5 m
        assert row.value == "8 m: the fence cuts the mission" and row.fix == "param set GF_MAX_HOR_DIST 13"
        assert "farthest polygon vertex 10.9 m" in row.need
        row = failed[("agent 3", "GF_MAX_VER_DIST")]
        assert row.value == "6 m: the fence cuts the mission" and row.fix == "param set GF_MAX_VER_DIST 10"
        assert row.need.startswith("> 8.5 m (z_max 8.0 m from home")
        code, out, _ = _cli(path, "--no-zoom-probe")
        print(out)
        assert code == 1 and "gcs check paper: 12 failed" in out
        assert "param set GF_MAX_VER_DIST 10" in out and "param set GF_ACTION 2" in out
        # A fence just beyond the mission passes.
        set_params(sim, {"GF_ACTION": 2, "GF_MAX_HOR_DIST": 14.0, "GF_MAX_VER_DIST": 9.0})
        report = run_check(m, run_settings(m), CheckOptions(zoom_probe=False))
        assert not [r for r in report.rows if r.item.startswith("GF_") and r.status != PASS], report.rows
    finally:
        set_params(sim, GOOD)
