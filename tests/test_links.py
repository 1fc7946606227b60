"""Link strings as MAVSDK, pymavlink and MAVProxy users write them (protocol.links): parsed values, the
pymavlink strings, the mission loader's refusals, and real pymavlink connections opened through them
(a serial pseudo-terminal, UDP and TCP on loopback)."""

from __future__ import annotations

import os
import subprocess
import sys
import time
import tomllib
import tty
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mav

from gcs.mission import MissionError, load_mission
from gcs.run.link import LinkError, open_connection
from protocol.links import Link, LinkSyntaxError, parse_link
from protocol.mavlink import GcsHeartbeat
from tests.simtools.ports import free_tcp_port, free_udp_ports

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "missions" / "paper.toml"
fast = pytest.mark.fast

# text -> (kind, host, port, device, baud), pymavlink string
TABLE = [
    # MAVSDK connection URLs
    ("udpin://0.0.0.0:14540", ("udpin", "0.0.0.0", 14540, None, None), "udpin:0.0.0.0:14540"),
    ("udpin://:14540", ("udpin", "0.0.0.0", 14540, None, None), "udpin:0.0.0.0:14540"),
    ("udpin://127.0.0.1:14541", ("udpin", "127.0.0.1", 14541, None, None), "udpin:127.0.0.1:14541"),
    ("udp://:14540", ("udpin", "0.0.0.0", 14540, None, None), "udpin:0.0.0.0:14540"),
    ("udp://0.0.0.0:14550", ("udpin", "0.0.0.0", 14550, None, None), "udpin:0.0.0.0:14550"),
    ("udpout://127.0.0.12:14550", ("udpout", "127.0.0.12", 14550, None, None), "udpout:127.0.0.12:14550"),
    ("tcp://127.0.0.20:5760", ("tcp", "127.0.0.20", 5760, None, None), "tcp:127.0.0.20:5760"),
    ("tcp://:5760", ("tcpin", "0.0.0.0", 5760, None, None), "tcpin:0.0.0.0:5760"),
    ("tcpout://px4-sim:4560", ("tcp", "px4-sim", 4560, None, None), "tcp:px4-sim:4560"),
    ("tcpin://0.0.0.0:5760", ("tcpin", "0.0.0.0", 5760, None, None), "tcpin:0.0.0.0:5760"),
    ("serial:///dev/ttyUSB0:57600", ("serial", None, None, "/dev/ttyUSB0", 57600), "/dev/ttyUSB0,57600"),
    ("serial:///dev/ttyACM0:921600", ("serial", None, None, "/dev/ttyACM0", 921600), "/dev/ttyACM0,921600"),
    # this project's own
    ("serial:/dev/ttyUSB0:57600", ("serial", None, None, "/dev/ttyUSB0", 57600), "/dev/ttyUSB0,57600"),
    ("serial:/dev/ttyUSB1", ("serial", None, None, "/dev/ttyUSB1", 57600), "/dev/ttyUSB1,57600"),
    ("serial:/dev/ttyUSB0,115200", ("serial", None, None, "/dev/ttyUSB0", 115200), "/dev/ttyUSB0,115200"),
    # pymavlink (mavutil.mavlink_connection) and MAVProxy (--master / --out)
    ("udpin:127.0.0.1:14540", ("udpin", "127.0.0.1", 14540, None, None), "udpin:127.0.0.1:14540"),
    ("udpin::14540", ("udpin", "0.0.0.0", 14540, None, None), "udpin:0.0.0.0:14540"),
    ("udpout:127.0.0.2:14550", ("udpout", "127.0.0.2", 14550, None, None), "udpout:127.0.0.2:14550"),
    ("udp:127.0.0.1:14550", ("udpin", "127.0.0.1", 14550, None, None), "udpin:127.0.0.1:14550"),
    ("tcp:127.0.0.1:5760", ("tcp", "127.0.0.1", 5760, None, None), "tcp:127.0.0.1:5760"),
    ("tcpin:0.0.0.0:5760", ("tcpin", "0.0.0.0", 5760, None, None), "tcpin:0.0.0.0:5760"),
    ("tcpout:10.10.1.1:14550", ("tcp", "10.10.1.1", 14550, None, None), "tcp:10.10.1.1:14550"),
    ("127.0.0.1:14550", ("udpin", "127.0.0.1", 14550, None, None), "udpin:127.0.0.1:14550"),
    ("/dev/ttyACM0", ("serial", None, None, "/dev/ttyACM0", 57600), "/dev/ttyACM0,57600"),
    ("/dev/ttyUSB0,57600", ("serial", None, None, "/dev/ttyUSB0", 57600), "/dev/ttyUSB0,57600"),
    ("/dev/ttyUSB0:57600", ("serial", None, None, "/dev/ttyUSB0", 57600), "/dev/ttyUSB0,57600"),
    ("/dev/serial/by-path/pci-0000:00:14.0-usb-0:2:1.0-port0:115200",
     ("serial", None, None, "/dev/serial/by-path/pci-0000:00:14.0-usb-0:2:1.0-port0", 115200),
     "/dev/serial/by-path/pci-0000:00:14.0-usb-0:2:1.0-port0,115200"),
    ("  udpin:127.0.0.1:14540  ", ("udpin", "127.0.0.1", 14540, None, None), "udpin:127.0.0.1:14540"),
]

# text -> a phrase of the reason
BAD = [
    ("COM3", "Windows serial port"),
    ("com14", "Windows serial port"),
    ("COM17,9600", "Windows serial port"),
    ("serial://COM3:57600", "Windows serial port"),
    ("udp://127.0.0.1:14540", "write udpin://HOST:PORT"),
    ("udp://:14540@127.0.0.1:14557", "BIND@REMOTE"),
    ("udpout:0.0.0.0:14550", "0.0.0.0 is where one listens"),
    ("udpout://0.0.0.0:14550", "0.0.0.0 is where one listens"),
    ("tcp:0.0.0.0:5760", "0.0.0.0 is where one listens"),
    ("udpout://:14550", "needs the host"),
    ("udpbcast:127.0.0.1:14550", "broadcast"),  # refused by its scheme: parsed, never opened
    ("mcast:", "multicast"),
    ("udp-b://:14555@:14550", "broadcast"),
    ("udpin:[::1]:14550", "IPv6"),
    ("[::1]:14550", "IPv6"),
    ("udpin:127.0.0.1:70000", "1..65535"),
    ("udpin:127.0.0.1:0", "1..65535"),
    ("udpin:127.0.0.1", "HOST:PORT"),
    ("udpin:127.0.0.1:port", "1..65535"),
    ("serial:dev/ttyUSB0", "absolute path"),
    ("serial:/dev/ttyUSB0:12", "50..4000000"),
    ("/dev/ttyUSB0,fast", "50..4000000"),
    ("serial:/dev/tty USB0", "not a device path"),
    ("ws://127.0.0.1:8080", "websocket"),
    ("runs/paper-cbf/mission.tlog", "log file"),
    ("ftp://host:21", "unknown scheme"),
    ("", "empty"),
    ("localhost", "expected one of"),
]


@fast
@pytest.mark.parametrize(("text", "want", "pym"), TABLE, ids=[t for t, _, _ in TABLE])
def test_parse_link_table(text, want, pym):
    link = parse_link(text)
    assert (link.kind, link.host, link.port, link.device, link.baud) == want
    assert link.pymavlink() == pym
    assert parse_link(str(link)) == link  # the canonical form parses back to itself
    assert parse_link(link.pymavlink()) == link  # and so does the pymavlink string


@fast
def test_table_is_wide():
    assert len(TABLE) >= 20
    assert {parse_link(t).kind for t, _, _ in TABLE} == {"udpin", "udpout", "tcp", "tcpin", "serial"}


@fast
def test_flow_control_and_keys():
    fc = parse_link("serial_flowcontrol:///dev/ttyS1:921600")
    assert (fc.kind, fc.device, fc.baud, fc.flow_control) == ("serial", "/dev/ttyS1", 921600, True)
    # one radio, whatever its spelling: one key
    spellings = ["serial:/dev/ttyUSB0:57600", "serial:///dev/ttyUSB0:57600", "/dev/ttyUSB0,57600", "/dev/ttyUSB0"]
    assert {parse_link(t).key for t in spellings} == {"serial:/dev/ttyUSB0"}
    assert parse_link("udpin://:14540").key == parse_link("udp://0.0.0.0:14540").key == "udpin:0.0.0.0:14540"
    assert parse_link("udpin:127.0.0.1:14540").listens and not parse_link("tcp:h:1").listens
    with pytest.raises(LinkSyntaxError):
        Link("serial", host="h", port=1)


@fast
@pytest.mark.parametrize(("text", "phrase"), BAD, ids=[t or "empty" for t, _ in BAD])
def test_parse_link_refuses(text, phrase):
    with pytest.raises(LinkSyntaxError) as exc:
        parse_link(text)
    assert phrase in str(exc.value)
    assert exc.value.text == text and phrase in exc.value.why


def _paper() -> dict:
    with PAPER.open("rb") as fh:
        return tomllib.load(fh)


@fast
@pytest.mark.parametrize(("text", "phrase"), [b for b in BAD if b[0]], ids=[t for t, _ in BAD if t])
def test_mission_refuses_bad_link_naming_the_agent(text, phrase):
    d = _paper()
    d["agents"][2]["mavlink"] = text
    with pytest.raises(MissionError) as exc:
        load_mission(d)
    msg = str(exc.value)
    assert msg.startswith(f"agents[2].mavlink = {text!r}: ") and phrase in msg


@fast
def test_mission_takes_every_form_and_keeps_the_string():
    d = _paper()
    forms = ["udpin://0.0.0.0:14540", "udp://:14541", "serial:///dev/ttyUSB0:57600", "/dev/ttyUSB0,57600"]
    for a, text in zip(d["agents"], forms, strict=True):
        a["mavlink"] = text
    m = load_mission(d)
    assert [a.mavlink for a in m.agents] == forms  # as written: the resolved mission round-trips
    assert load_mission(m.to_dict()).agents == m.agents


@fast
def test_mission_refuses_one_radio_at_two_bauds():
    d = _paper()
    d["agents"][0]["mavlink"] = "serial:/dev/ttyUSB0:57600"
    d["agents"][3]["mavlink"] = "/dev/ttyUSB0,115200"
    with pytest.raises(MissionError, match=r"agents\[3\]\.mavlink = '/dev/ttyUSB0,115200': /dev/ttyUSB0 at 115200 "
                       r"baud, but agents\[0\]\.mavlink has the same device at 57600"):
        load_mission(d)


def test_cli_exits_2_naming_the_agent_and_the_string(tmp_path):
    text = PAPER.read_text().replace('focal_length = 4.0\n', 'focal_length = 4.0\nmavlink = "COM3"\n', 1)
    path = tmp_path / "com3.toml"
    path.write_text(text)
    for cmd in (["check", str(path)], ["simulate", str(path), "--quiet"]):
        r = subprocess.run([sys.executable, "-m", "gcs.cli", *cmd], capture_output=True, text=True, timeout=120,
                           cwd=ROOT)
        assert r.returncode == 2, r.stderr
        err = " ".join(r.stderr.split())
        assert "agents[0].mavlink = 'COM3'" in err and "Windows serial port" in err


# --- real connections through parsed links ---------------------------------------------------------------
class _PtyVehicle:
    """The vehicle's end of a pseudo-terminal: pymavlink's MAVLink codec on the master fd."""

    def __init__(self, fd: int):
        self.fd = fd
        self.mav = mav.MAVLink(self, srcSystem=1, srcComponent=1)
        self.mav.robust_parsing = True

    def write(self, buf: bytes) -> int:
        return os.write(self.fd, buf)

    def recv(self, timeout: float = 2.0):
        end = time.monotonic() + timeout
        os.set_blocking(self.fd, False)
        while time.monotonic() < end:
            try:
                data = os.read(self.fd, 4096)
            except BlockingIOError:
                time.sleep(0.005)
                continue
            for msg in self.mav.parse_buffer(data) or []:
                if msg.get_type() != "BAD_DATA":
                    return msg
        return None


def _recv(conn, kind: str, timeout: float = 3.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        msg = conn.recv_match(type=kind, blocking=True, timeout=0.05)
        if msg is not None:
            return msg
    return None


@pytest.mark.parametrize("form", ["serial:{dev}:57600", "serial:///{rel}:57600", "{dev},57600", "{dev}"])
def test_heartbeat_both_ways_over_a_serial_pty(form):
    master, slave = os.openpty()
    tty.setraw(slave)
    dev = os.ttyname(slave)
    text = form.format(dev=dev, rel=dev.lstrip("/"))
    link = parse_link(text)
    assert link.is_serial and link.device == dev and link.baud == 57600
    conn = open_connection(text)
    try:
        vehicle = _PtyVehicle(master)
        # supervisor -> vehicle: the GCS heartbeat
        conn.mav.heartbeat_send(*GcsHeartbeat().as_args())
        got = vehicle.recv()
        assert got is not None and got.get_type() == "HEARTBEAT" and got.type == mav.MAV_TYPE_GCS
        assert got.get_srcSystem() == 255
        # vehicle -> supervisor: a PX4 quadrotor's heartbeat
        vehicle.mav.heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 0, 0, mav.MAV_STATE_STANDBY)
        hb = _recv(conn, "HEARTBEAT")
        assert hb is not None and hb.autopilot == mav.MAV_AUTOPILOT_PX4 and hb.get_srcSystem() == 1
    finally:
        conn.close()
        os.close(master)
        os.close(slave)


@pytest.mark.parametrize(("listen", "connect"), [("udpin://127.0.0.1:{p}", "udpout://127.0.0.1:{p}"),
                                                 ("udpin:127.0.0.1:{p}", "udpout:127.0.0.1:{p}"),
                                                 ("tcpin://127.0.0.1:{p}", "tcp://127.0.0.1:{p}"),
                                                 ("tcpin:127.0.0.1:{p}", "tcpout:127.0.0.1:{p}")])
def test_heartbeat_both_ways_over_network_links(listen, connect):
    port = free_tcp_port() if "tcp" in listen else free_udp_ports(1)[0]
    server = open_connection(listen.format(p=port))
    client = open_connection(connect.format(p=port))
    try:
        client.mav.heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, 0, 0, mav.MAV_STATE_STANDBY)
        assert _recv(server, "HEARTBEAT") is not None  # (a TCP server accepts on its first read)
        server.mav.heartbeat_send(*GcsHeartbeat().as_args())
        hb = _recv(client, "HEARTBEAT")
        assert hb is not None and hb.type == mav.MAV_TYPE_GCS
    finally:
        client.close()
        server.close()


def test_open_connection_errors_name_the_link(tmp_path):
    with pytest.raises(LinkError, match=r"mavlink = 'COM3': COM3 is a Windows serial port"):
        open_connection("COM3")
    missing = tmp_path / "ttyUSB9"
    with pytest.raises(LinkError, match=rf"mavlink = 'serial:{missing}:57600' \(serial:{missing}:57600\): cannot open"):
        open_connection(f"serial:{missing}:57600")
