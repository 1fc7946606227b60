"""The link budget (gcs.run.budget) against figures computed by hand from the MAVLink 2 frame layout:
10 header bytes + payload + 2 CRC bytes (+ 13 signed), payloads from the MAVLink message definitions."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import common as mav

from gcs.mission import load_mission
from gcs.run.budget import (
    NETWORK_BYTES_PER_S,
    fit_rates,
    frame_bytes,
    link_budgets,
    link_capacity,
    mission_links,
    supervisor_rates,
)
from gcs.run.flight import Flight
from protocol.links import parse_link

pytestmark = pytest.mark.fast
PAPER = Path(__file__).resolve().parents[1] / "missions" / "paper.toml"

# Payload bytes (extensions included), from the MAVLink common.xml definitions.
PAYLOAD = {"HEARTBEAT": 9, "LOCAL_POSITION_NED": 28, "GLOBAL_POSITION_INT": 28, "ATTITUDE": 28, "GPS_RAW_INT": 52,
           "SYS_STATUS": 43, "EXTENDED_SYS_STATE": 2, "SET_POSITION_TARGET_LOCAL_NED": 53, "COMMAND_LONG": 33,
           "COMMAND_ACK": 10, "CAMERA_SETTINGS": 14, "CAMERA_FOV_STATUS": 53}
FRAME = {k: 10 + v + 2 for k, v in PAYLOAD.items()}

# One vehicle of the paper's mission (dt = 0.05 s: 20 steps a second), by hand [B/s]:
DOWN_PER_VEHICLE = (40 * FRAME["LOCAL_POSITION_NED"]  # max(30, 2/dt) = 40 Hz: 1600
                    + 2 * FRAME["GLOBAL_POSITION_INT"] + 2 * FRAME["ATTITUDE"] + 1 * FRAME["GPS_RAW_INT"]  # 224
                    + 2 * FRAME["HEARTBEAT"] + FRAME["SYS_STATUS"] + FRAME["EXTENDED_SYS_STATE"]  # 111
                    + 20 * (FRAME["COMMAND_ACK"] + FRAME["CAMERA_SETTINGS"] + FRAME["CAMERA_FOV_STATUS"]))  # 2260
UP_PER_VEHICLE = 20 * (FRAME["SET_POSITION_TARGET_LOCAL_NED"] + FRAME["COMMAND_LONG"])  # 2200
GCS_HEARTBEAT = FRAME["HEARTBEAT"]  # 21, once per link


def _mission(links=None, dt=None):
    with PAPER.open("rb") as fh:
        d = tomllib.load(fh)
    if dt is not None:
        d["mission"]["dt"] = dt
    for a, text in zip(d["agents"], links or [], strict=False):
        a["mavlink"] = text
    return load_mission(d)


def test_frame_sizes_are_mavlink2():
    for name, size in FRAME.items():
        assert frame_bytes(name) == size, name
        assert frame_bytes(name, signed=True) == size + 13
    with pytest.raises(ValueError):
        frame_bytes("NO_SUCH_MESSAGE")


def test_capacity():
    assert link_capacity(parse_link("serial:/dev/ttyUSB0:57600")) == 5760.0  # 10 bits a byte (8N1)
    assert link_capacity(parse_link("/dev/ttyUSB0,115200")) == 11520.0
    assert link_capacity(parse_link("udpin://:14540")) == NETWORK_BYTES_PER_S == 1_250_000


def test_supervisor_rates_are_what_flight_requests():
    m = _mission()
    ids = Flight(m, None, None, None, None, None)._stream_rates()
    names = {mav.mavlink_map[k].msgname: hz for k, hz in ids.items()}
    assert names == supervisor_rates(m) == {"LOCAL_POSITION_NED": 40.0, "GLOBAL_POSITION_INT": 2.0, "ATTITUDE": 2.0,
                                            "GPS_RAW_INT": 1.0}


def test_paper_mission_budget_by_hand():
    assert (DOWN_PER_VEHICLE, UP_PER_VEHICLE) == (4195, 2200)
    # default links: one UDP port per vehicle
    budgets = link_budgets(_mission())
    assert [b.agents for b in budgets] == [(0,), (1,), (2,), (3,)]
    for b in budgets:
        assert b.down == pytest.approx(DOWN_PER_VEHICLE) and b.up == pytest.approx(UP_PER_VEHICLE + GCS_HEARTBEAT)
        assert b.capacity == NETWORK_BYTES_PER_S and b.fits
    # one radio per vehicle at 57600: 6416 B/s against 5760 (4608 usable at 80 %)
    radios = link_budgets(_mission([f"serial:/dev/ttyUSB{k}:57600" for k in range(4)]))
    assert len(radios) == 4
    b = radios[0]
    assert b.capacity == 5760 and b.usable == pytest.approx(4608)
    assert b.need == pytest.approx(6416) and not b.fits and b.load == pytest.approx(6416 / 5760)
    # signed: 13 more bytes a frame, 109 frames a second down and 41 up
    s = link_budgets(_mission([f"serial:/dev/ttyUSB{k}:57600" for k in range(4)]), signed=True)[0]
    down_frames = 40 + 2 + 2 + 1 + 2 + 1 + 1 + 60
    up_frames = 40 + 1
    assert s.need == pytest.approx(6416 + 13 * (down_frames + up_frames))


def test_a_shared_radio_is_one_link_whatever_the_spelling():
    spellings = ["serial:/dev/ttyUSB0:57600", "serial:///dev/ttyUSB0:57600", "/dev/ttyUSB0,57600", "/dev/ttyUSB0"]
    m = _mission(spellings)
    (b,) = link_budgets(m)
    assert b.agents == (0, 1, 2, 3) and b.capacity == 5760
    assert b.down == pytest.approx(4 * DOWN_PER_VEHICLE)
    assert b.up == pytest.approx(4 * UP_PER_VEHICLE + GCS_HEARTBEAT)  # one supervisor heartbeat for the radio
    assert b.need == pytest.approx(25601)


def test_fit_keeps_rates_that_fit():
    (f,) = fit_rates(_mission(), links=[(0, parse_link("serial:/dev/ttyUSB0:115200"))])
    assert f.ok and not f.changed and f.rates == supervisor_rates(_mission())
    assert f.before.need == pytest.approx(6416) and f.before.usable == pytest.approx(9216)


# dt = 0.1 s, one vehicle on a 57600 radio: LOCAL_POSITION_NED max(30, 20) = 30 Hz. By hand:
#   per step (10 Hz): (65 + 45 + 22 + 26 + 65) = 223 B -> 2230; position 30 x 40 = 1200;
#   GLOBAL 2 x 40 + ATTITUDE 2 x 40 + GPS 1 x 64 = 224; vehicle 2 x 21 + 55 + 14 = 111; GCS heartbeat 21.
NEED_DT01 = 2230 + 1200 + 224 + 111 + 21  # 3786


def test_fit_halves_the_non_essential_streams_first():
    m = _mission(dt=0.1)
    link = [(0, parse_link("serial:/dev/ttyUSB0:57600"))]
    (f,) = fit_rates(m, links=link, max_load=3700 / 5760)  # 3700 B/s usable
    assert f.before.need == pytest.approx(NEED_DT01)
    # one halving: GLOBAL 2 -> 1, ATTITUDE 2 -> 1, GPS 1 -> 0.5: 40 + 40 + 32 B/s less
    assert f.ok and f.after.need == pytest.approx(NEED_DT01 - 112)
    assert f.rates == {"LOCAL_POSITION_NED": 30.0, "GLOBAL_POSITION_INT": 1.0, "ATTITUDE": 1.0, "GPS_RAW_INT": 0.5}
    assert f.changes == ("GLOBAL_POSITION_INT 2 -> 1 Hz", "ATTITUDE 2 -> 1 Hz", "GPS_RAW_INT 1 -> 0.5 Hz")


def test_fit_then_lowers_the_position_stream_not_below_twice_the_control_rate():
    m = _mission(dt=0.1)
    link = [(0, parse_link("serial:/dev/ttyUSB0:57600"))]
    (f,) = fit_rates(m, links=link, max_load=3500 / 5760)  # 3500 B/s usable
    # non-essential at their floors: GLOBAL 0.2 (8), ATTITUDE off, GPS 0.2 (12.8): 203.2 B/s less
    others = NEED_DT01 - 1200 - 203.2  # 2382.8
    # position: (3500 - 2382.8) / 40 = 27.9 -> 27 Hz (>= 2 / dt = 20)
    assert f.ok and f.rates == {"LOCAL_POSITION_NED": 27.0, "GLOBAL_POSITION_INT": 0.2, "ATTITUDE": 0.0,
                                "GPS_RAW_INT": 0.2}
    assert f.after.need == pytest.approx(others + 27 * 40)
    assert "LOCAL_POSITION_NED 30 -> 27 Hz" in f.changes


def test_fit_says_when_it_cannot():
    # The paper's 20 Hz mission on one 57600 radio per vehicle: even the floors need
    # 2 x 40 Hz of position (1600) + 20 x 223 per step (4460) + 20.8 + 111 + 21 = 6212.8 B/s > 4608.
    m = _mission([f"serial:/dev/ttyUSB{k}:57600" for k in range(4)])
    fits = fit_rates(m)
    assert len(fits) == 4 and not any(f.ok for f in fits)
    f = fits[0]
    assert f.rates["LOCAL_POSITION_NED"] == 40.0  # never below 2 / dt
    assert f.after.need == pytest.approx(6212.8)
    assert "6213 B/s with every stream at its floor" in f.why and "4608 usable" in f.why
    # what would carry it: 115200 baud (9216 usable >= 6416), or dt >= 303 / (4608 - 152.8) = 0.069 s
    assert "a 115200 baud link carries it" in f.advice and "mission.dt >= 0.069 s" in f.advice
    # four vehicles on one radio: 25601 B/s; 460800 baud (36864 usable) carries it
    (shared,) = fit_rates(_mission(["serial:/dev/ttyUSB0:57600"] * 4))
    assert not shared.ok and "a 460800 baud link" in shared.advice and "one link per vehicle" in shared.advice


def test_mission_links_default_to_px4_sitl_ports():
    links = mission_links(_mission())
    assert [(a, str(lk)) for a, lk in links] == [(k, f"udpin:127.0.0.1:{14540 + k}") for k in range(4)]
