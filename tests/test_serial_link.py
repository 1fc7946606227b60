"""Serial links, end to end with real processes: agent-sim serving vehicles on pseudo-terminals
(`--serial-pty`) and on an existing device (`--serial`), with the radio's byte budget (baud / 10 bytes per
second of sim time each way, whole frames dropped beyond it), read by pymavlink clients; and `gcs run`
flying a team of four over serial links at 57600 baud, signed.

The budget test prints one `SERIAL_BUDGET {...}` line and the flight one `SERIAL_FLIGHT {...}` line with
their figures (`pytest -s` shows them): baud, bytes per second used per link against the budget, frames
dropped, steps without a command."""

from __future__ import annotations

import errno
import json
import math
import os
import re
import secrets
import subprocess
import sys
import time
import tty
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil
from pymavlink.dialects.v20 import common as m

from gcs import read_log
from gcs.run.tlog import read_tlog
from protocol.mavlink import GcsHeartbeat, write_signing_key
from tests.simtools.process import SimProcess

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "missions" / "paper.toml"
STEP = 0.02  # [s sim] the lockstep tests' step: the client reads everything between steps
MAX_FRAME = 280  # the largest MAVLink 2 frame (agent_sim.link.MAX_FRAME)


def burst_bytes(baud: int) -> float:
    """agent-sim's burst: 0.1 s of the link's byte rate, at least one largest frame."""
    return max(baud / 10 * 0.1, MAX_FRAME)


class PtyClient:
    """A pymavlink client on a serial device (`mavutil.mavlink_connection(device, baud=...)`, system 255).
    `read()` takes every byte waiting and parses it: the raw byte count and the parsed frames' lengths are
    kept, so a stray or half frame would show as a difference (and as BAD_DATA)."""

    def __init__(self, device: str, baud: int):
        self.conn = mavutil.mavlink_connection(device, baud=baud, source_system=255, source_component=190,
                                               dialect="common")
        self.raw_bytes = 0
        self.frame_bytes = 0
        self.bad = 0
        self.msgs: list = []
        self.seq_gaps = 0  # frames missing by their sequence numbers (per system and component)
        self._seq: dict[tuple[int, int], int] = {}

    def read(self) -> list:
        got = []
        while True:
            data = self.conn.port.read(4096)
            if not data:
                break
            self.raw_bytes += len(data)
            for msg in self.conn.mav.parse_buffer(data) or []:
                if msg.get_type() == "BAD_DATA":
                    self.bad += 1
                    continue
                self.frame_bytes += len(msg.get_msgbuf())
                src = (msg.get_srcSystem(), msg.get_srcComponent())
                if src in self._seq:
                    self.seq_gaps += (msg.get_seq() - self._seq[src] - 1) % 256
                self._seq[src] = msg.get_seq()
                got.append(msg)
        self.msgs += got
        return got

    def heartbeat(self) -> None:
        self.conn.mav.heartbeat_send(*GcsHeartbeat().as_args())

    def close(self) -> None:
        self.conn.close()


def pump(sim: SimProcess, client: PtyClient, seconds: float) -> list:
    """Step the simulator by `seconds` of sim time, STEP at a time, reading everything after each step."""
    got = []
    for _ in range(max(1, round(seconds / STEP))):
        sim.ctl.step(STEP)
        got += client.read()
    return got


def serial_stats(sim: SimProcess) -> list[dict]:
    return sim.ctl.status()["stats"]["serial"]


def test_pty_serves_heartbeat_telemetry_and_commands():
    """--serial-pty all: one pseudo-terminal per vehicle, its path in the ready line; a pymavlink client on
    vehicle 1's hears its HEARTBEAT and telemetry (and nothing of vehicle 2), its GCS heartbeat is the data
    link, and it arms and disarms the vehicle over the pty; 57600 baud carries the default streams whole."""
    with SimProcess(n=2, lockstep=True, extra=["--serial-pty", "all"]) as sim:
        serial = sim.ready["serial"]
        assert [s["sysid"] for s in serial] == [1, 2] and all(s["pty"] and s["baud"] == 57600 for s in serial)
        assert all(re.fullmatch(r"/dev/pts/\d+", s["device"]) for s in serial)
        assert [s["link"] for s in serial] == [f"serial:{s['device']}:57600" for s in serial]
        assert sim.ready["local_ports"] == [None, None]  # no UDP link for a vehicle on a serial device
        assert f"pseudo-terminal {serial[0]['device']} at 57600 baud" in sim.log()
        client = PtyClient(serial[0]["device"], 57600)
        try:
            pump(sim, client, 3.0)
            kinds = Counter((msg.get_srcComponent(), msg.get_type()) for msg in client.msgs)
            hb = next(msg for msg in client.msgs if msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == 1)
            assert hb.type == m.MAV_TYPE_QUADROTOR and hb.autopilot == m.MAV_AUTOPILOT_PX4
            assert kinds[(100, "HEARTBEAT")] >= 2  # the camera's own heartbeat
            for kind, least in (("HEARTBEAT", 2), ("SYS_STATUS", 2), ("LOCAL_POSITION_NED", 60),
                                ("GLOBAL_POSITION_INT", 20), ("ATTITUDE", 20), ("EXTENDED_SYS_STATE", 4)):
                assert kinds[(1, kind)] >= least, (kind, kinds)
            assert {msg.get_srcSystem() for msg in client.msgs} == {1}  # vehicle 2 has its own pty
            # The client's GCS heartbeat is the data link: arm, then disarm, acknowledged over the pty.
            for arm in (1.0, 0.0):
                client.heartbeat()
                client.conn.mav.command_long_send(1, 1, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, arm, 0, 0, 0, 0, 0, 0)
                got = pump(sim, client, 0.2)
                ack = next(msg for msg in got if msg.get_type() == "COMMAND_ACK")
                assert ack.command == m.MAV_CMD_COMPONENT_ARM_DISARM and ack.result == m.MAV_RESULT_ACCEPTED
                assert ack.target_system == 255 and ack.target_component == 190
                got += pump(sim, client, 1.1)
                beats = [msg for msg in got if msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == 1]
                assert bool(beats[-1].base_mode & m.MAV_MODE_FLAG_SAFETY_ARMED) == bool(arm)
            assert client.bad == 0 and client.conn.mav.total_receive_errors == 0
            assert client.raw_bytes == client.frame_bytes
            st = serial_stats(sim)[0]
            assert st["dropped_frames"] == 0 and st["unread_frames"] == 0  # 57600 carries the default streams
            assert st["sent_bytes"] == client.raw_bytes  # everything written reached the client, whole
            assert st["received_frames"] == 4 and st["rx_dropped_frames"] == 0  # 2 heartbeats, 2 commands
        finally:
            client.close()


def test_low_baud_budget_drops_whole_frames():
    """At 9600 baud (960 bytes/s) the default streams (about 2000 bytes/s) do not fit: what the client
    receives per second of sim time stays within the budget (plus one burst), every byte belongs to a
    whole frame that parses, and agent-sim counts and reports what it dropped. A flood from the client
    beyond the incoming budget is dropped as whole frames and counted too."""
    baud, seconds = 9600, 20.0
    with SimProcess(n=1, lockstep=True, extra=["--serial-pty", f"1:{baud}"]) as sim:
        device = sim.ready["serial"][0]["device"]
        client = PtyClient(device, baud)
        try:
            t0 = sim.ctl.ping()["t"]
            pump(sim, client, seconds)
            t1 = sim.ctl.ping()["t"]
            st = serial_stats(sim)[0]
            budget = baud / 10
            used = client.raw_bytes / (t1 - t0)
            assert client.raw_bytes <= budget * (t1 - t0) + burst_bytes(baud), (client.raw_bytes, t1 - t0)
            assert used >= 0.9 * budget  # the link is full, not idle
            assert client.bad == 0 and client.conn.mav.total_receive_errors == 0
            assert client.raw_bytes == client.frame_bytes  # no half frame, no stray byte
            assert st["sent_bytes"] == client.raw_bytes
            assert st["dropped_frames"] > 0 and st["dropped_bytes"] > 0 and st["unread_frames"] == 0
            assert client.seq_gaps > 0  # the receiver sees the drops as sequence gaps
            assert "frames beyond it dropped" in sim.log()
            # Incoming: 400 GCS heartbeats at once, far beyond the 960 bytes/s (280-byte burst) budget.
            frame_len = len(client.conn.mav.heartbeat_encode(*GcsHeartbeat().as_args()).pack(client.conn.mav))
            flood = 400
            ta = sim.ctl.ping()["t"]
            for _ in range(flood):
                client.heartbeat()
            for _ in range(500):  # until agent-sim has read all of it
                if serial_stats(sim)[0]["received_bytes"] >= flood * frame_len:
                    break
                pump(sim, client, STEP)
            tb = sim.ctl.ping()["t"]
            st = serial_stats(sim)[0]
            taken = st["received_frames"]
            assert st["rx_dropped_frames"] == flood - taken and st["rx_dropped_bytes"] == (flood - taken) * frame_len
            assert 1 <= taken * frame_len <= burst_bytes(baud) + budget * (tb - ta), (taken, tb - ta)
            assert st["dropped_frames"] > 0
            figures = {"baud": baud, "budget_bytes_per_s": budget, "sim_seconds": round(t1 - t0, 2),
                       "received_bytes_per_s": round(used, 1), "frames_received": len(client.msgs),
                       "frames_dropped": st["dropped_frames"], "bytes_dropped": st["dropped_bytes"],
                       "demand_bytes_per_s": round((st["sent_bytes"] + st["dropped_bytes"]) / tb, 1),
                       "bad_frames": client.bad, "crc_errors": client.conn.mav.total_receive_errors,
                       "seq_gaps": client.seq_gaps, "flood_frames": flood, "flood_taken": taken,
                       "flood_dropped": st["rx_dropped_frames"]}
            print("SERIAL_BUDGET " + json.dumps(figures))
        finally:
            client.close()


def test_serial_device_opened_exclusively_and_closed_at_exit():
    """--serial SYSID=DEVICE:BAUD opens an existing device (here the slave end of the test's own pty, as a
    USB-serial cable would be) exclusively; vehicle 2 stays on UDP. At exit agent-sim closes its devices:
    the device can be locked again, and a client of a --serial-pty vehicle sees the hang-up."""
    import serial

    master, slave = os.openpty()
    tty.setraw(master)
    os.set_blocking(master, False)
    device = os.ttyname(slave)
    reader = m.MAVLink(None)
    reader.robust_parsing = True
    try:
        sim = SimProcess(n=3, lockstep=True, extra=["--serial", f"1={device}:115200", "--serial-pty", "3:19200"])
        with sim:
            ready = sim.ready
            assert ready["serial"][0] == {"sysid": 1, "device": device, "baud": 115200, "pty": False,
                                          "link": f"serial:{device}:115200"}
            assert ready["serial"][1]["sysid"] == 3 and ready["serial"][1]["pty"] is True
            assert ready["local_ports"][0] is None and ready["local_ports"][2] is None
            assert isinstance(ready["local_ports"][1], int)  # vehicle 2: UDP as before
            pty3 = os.open(ready["serial"][1]["device"], os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
            with pytest.raises(serial.SerialException):  # agent-sim holds the device exclusively
                serial.Serial(device, 115200, exclusive=True).close()
            got: list = []
            for _ in range(100):
                sim.ctl.step(STEP)
                try:
                    got += [x for x in reader.parse_buffer(os.read(master, 65536)) or []]
                except BlockingIOError:
                    pass
            assert any(x.get_type() == "HEARTBEAT" and x.get_srcSystem() == 1 for x in got)
            assert not any(x.get_type() == "BAD_DATA" for x in got)
            assert sim.stop() == 0
        serial.Serial(device, 115200, exclusive=True).close()  # released at exit
        try:
            while os.read(pty3, 4096):  # what was sent before the exit, then the hang-up
                pass
            hung_up = True  # EOF
        except OSError as e:
            hung_up = e.errno == errno.EIO
        os.close(pty3)
        assert hung_up
    finally:
        os.close(master)
        os.close(slave)


def test_bad_serial_options_are_refused():
    for args in (["--serial-pty", "9"], ["--serial-pty", "1:12"], ["--serial", "1=dev/ttyUSB0"],
                 ["--serial", "1=/dev/nonexistent-serial-device:57600"], ["--serial-pty", "1", "--serial-pty", "1"]):
        proc = subprocess.run([sys.executable, "-m", "agent_sim", "-n", "2", "--gcs-port", "0", *args],
                              capture_output=True, text=True, timeout=120, cwd=ROOT)
        assert proc.returncode == 2, (args, proc.stderr)
        assert "agent-sim ready" not in proc.stdout


# --- gcs run over serial links --------------------------------------------------------------------------
FLIGHT_DURATION = 8.0


def _frame_header(frame: bytes) -> tuple[int, int]:
    """(system id, message id) of a raw MAVLink 1 or 2 frame."""
    if frame[0] == 0xFD:
        return frame[5], frame[7] | frame[8] << 8 | frame[9] << 16
    return frame[3], frame[5]


def _mission_rates(tlog: Path, sysids: list[int]) -> dict:
    """Bytes per second on each link over the mission, from the supervisor's tlog (every frame it sent and
    received, stamped when it did): from the mission's first setpoint to its last (the mission's carry their
    time_boot_ms, the approach's 0); down = from the vehicle, up = to it (the supervisor's heartbeat, sent on
    every link, counted on each)."""
    recs = read_tlog(tlog)
    parser = m.MAVLink(None)
    parser.robust_parsing = True
    sp = [us for us, f in recs if _frame_header(f) == (255, m.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED)
          and parser.decode(bytearray(f)).time_boot_ms > 0]
    start, end = min(sp), max(sp)
    down: Counter[int] = Counter()
    up: Counter[int] = Counter()
    for us, f in recs:
        if not start <= us <= end:
            continue
        src, mid = _frame_header(f)
        if src in sysids:
            down[src] += len(f)
        elif src == 255:
            msg = None if mid == m.MAVLINK_MSG_ID_HEARTBEAT else parser.decode(bytearray(f))
            target = getattr(msg, "target_system", 0)
            for s in sysids if target == 0 else [target]:
                up[s] += len(f)
    span = (end - start) / 1e6
    return {"mission_seconds": round(span, 2), "down_bytes_per_s": [round(down[s] / span) for s in sysids],
            "up_bytes_per_s": [round(up[s] / span) for s in sysids]}


def _requested_intervals(tlog: Path) -> dict[tuple[int, int], int]:
    """(target system, message id) -> the last MAV_CMD_SET_MESSAGE_INTERVAL interval [us] the supervisor sent."""
    mlog = mavutil.mavlink_connection(str(tlog), dialect="common")
    out: dict[tuple[int, int], int] = {}
    while (msg := mlog.recv_match(type="COMMAND_LONG")) is not None:
        if msg.get_srcSystem() == 255 and msg.command == m.MAV_CMD_SET_MESSAGE_INTERVAL:
            out[(msg.target_system, int(msg.param1))] = int(msg.param2)
    mlog.close()
    return out


def _busiest_second(samples: list[tuple[float, list[int]]]) -> list[int]:
    """The most bytes per second of sim time over any window of at least 1 s between samples (t, bytes per link)."""
    best = [0.0] * len(samples[0][1])
    for i, (ti, bi) in enumerate(samples):
        j = next((j for j in range(i + 1, len(samples)) if samples[j][0] - ti >= 1.0), None)
        if j is None:
            break
        tj, bj = samples[j]
        best = [max(b, (y - x) / (tj - ti)) for b, x, y in zip(best, bi, bj, strict=True)]
    return [round(b) for b in best]


def _notable_events(log: Path) -> str:
    """The events that explain a failed flight (for the assertion message)."""
    try:
        events = read_log(log).events
    except (OSError, ValueError) as exc:
        return f"\n(no mission log: {exc})"
    quiet = {"stale_state", "stale_edges", "setpoint_clamped", "suppressed"}
    return "\n" + "\n".join(f"{e.get('t', 0):.2f} {e['kind']}: {e['message']}" for e in events
                             if e["kind"] not in quiet)[-6000:]


@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_gcs_run_flies_a_team_over_serial_links(tmp_path, signed):
    """agent-sim serves four vehicles on pseudo-terminals at 57600 baud in real time; the test writes the
    mission's `[[agents]] mavlink = "serial:/dev/pts/N:57600"` from agent-sim's ready line, and `gcs run` (no
    --sim: external vehicles) flies it: exit 0, every agent landed, every step in the mission log, the
    traffic within the radios' budget, whole frames only. What the vehicles send during the mission
    (LOCAL_POSITION_NED at 40 Hz, the COMMAND_ACK of every step's zoom command, the camera's CAMERA_SETTINGS
    and CAMERA_FOV_STATUS at 5 Hz) is about half of the budget unsigned, two thirds signed (13 more bytes a
    frame); a late step answered at once may still burst past it: agent-sim drops what does not fit, whole
    frames, and the flight still completes; the figures say how much."""
    baud = 57600
    key = secrets.token_bytes(32) if signed else None
    key_file = write_signing_key(tmp_path / "fleet.key", key) if key else None
    text = re.sub(r"(?m)^resolution = 0\.05.*$", "resolution = 0.1", PAPER.read_text())  # a coarser grid: faster
    sim_mission = tmp_path / "sim.toml"
    sim_mission.write_text(text)
    log = tmp_path / "run"
    with SimProcess(n=4, mission=str(sim_mission), signing_key=key, extra=["--serial-pty", f"all:{baud}"]) as sim:
        links = [s["link"] for s in sim.ready["serial"]]
        assert len(links) == 4 and all(re.fullmatch(rf"serial:/dev/pts/\d+:{baud}", lk) for lk in links)
        head, *agents = text.split("[[agents]]")
        mission = tmp_path / "mission.toml"
        mission.write_text(head + "".join(f"[[agents]]{a.rstrip()}\nmavlink = \"{lk}\"\n\n"
                                          for a, lk in zip(agents, links, strict=True))
                           + (f"[vehicles]\nsigning_key = {json.dumps(str(key_file))}\n" if key_file else ""))
        env = dict(os.environ, PYTHONUNBUFFERED="1", COLUMNS="200")
        out = (tmp_path / "gcs.out").open("w+")
        gcs = subprocess.Popen([sys.executable, "-m", "gcs.cli", "run", str(mission), "--duration",
                                str(FLIGHT_DURATION), "--log", str(log), "--quiet", "--zenoh-port", "0"], stdout=out,
                               stderr=subprocess.STDOUT, text=True, cwd=ROOT, env=env)
        samples: list[tuple[float, list[int], list[int]]] = []  # sim time, bytes sent and received per link
        try:
            deadline = time.monotonic() + 600
            while gcs.poll() is None and time.monotonic() < deadline:
                status = sim.ctl.status()
                samples.append((status["t"], [st["sent_bytes"] for st in status["stats"]["serial"]],
                                [st["received_bytes"] for st in status["stats"]["serial"]]))
                time.sleep(0.2)
        finally:
            if gcs.poll() is None:
                gcs.terminate()
            rc = gcs.wait(timeout=120)
            out.seek(0)
            stdout = out.read()
            out.close()
        stats = serial_stats(sim)
        sim_t = sim.ctl.ping()["t"]
        assert sim.stop() == 0
    assert rc == 0, stdout + _notable_events(log)
    assert "mission complete" in stdout
    run = read_log(log)
    steps = int(round(FLIGHT_DURATION / 0.05)) + 1
    assert run.t.size == steps and np.allclose(run.t, np.arange(steps) * 0.05)
    assert run.active.all()
    outcome = next(e for e in run.events if e["kind"] == "outcome")
    assert sorted(outcome["landed"]) == [0, 1, 2, 3] and not (outcome["held"] or outcome["lost"]
                                                              or outcome["not_landed"])
    kinds = Counter(e["kind"] for e in run.events)
    assert kinds["connected"] == 4 and kinds["error"] == 0 and kinds["serial_dropped"] == 0
    assert kinds["mavlink_rejected"] == 0  # (signed: every frame from the vehicles was signed with the key)
    assert kinds["link_error"] == 0 and kinds["bad_telemetry"] == 0
    assert any(e["kind"] == "signing" and ("signing on" if signed else "signing off") in e["message"]
               for e in run.events)
    # The supervisor asked for what a 57600 radio can carry (gcs.run.budget.fit_rates): it cannot carry the
    # paper mission's 40 Hz position and 20 Hz zoom even at the floors, so every non-essential stream is at
    # its floor (ATTITUDE off, GLOBAL_POSITION_INT and GPS_RAW_INT 0.2 Hz), the position stays at 40 Hz,
    # and a link_budget event per link says so.
    fits = [e for e in run.events if e["kind"] == "link_budget"]
    assert len(fits) == 4 and all(not e["ok"] and e["rates"]["ATTITUDE"] == 0 for e in fits), fits
    asked = _requested_intervals(log / "mission.tlog")
    for sysid in (1, 2, 3, 4):
        assert asked[(sysid, m.MAVLINK_MSG_ID_ATTITUDE)] == -1, asked
        assert asked[(sysid, m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT)] == 5_000_000, asked
        assert asked[(sysid, m.MAVLINK_MSG_ID_GPS_RAW_INT)] == 5_000_000, asked
        assert asked[(sysid, m.MAVLINK_MSG_ID_LOCAL_POSITION_NED)] == 25_000, asked
    # agent-sim kept to the budget in sim time (plus the one burst), over the run and in every second; what
    # the supervisor sends fits whole; nothing arrived garbled either way (whole frames only). What the
    # vehicles sent before the supervisor opened the ptys waited in them; beyond the pty's buffer it was
    # dropped (`unread`).
    budget = baud / 10
    sent_peak = _busiest_second([(t, sent) for t, sent, _ in samples])
    received_peak = _busiest_second([(t, rec) for t, _, rec in samples])
    for k, st in enumerate(stats):
        assert st["baud"] == baud and st["rx_dropped_frames"] == 0 and st["bad"] == 0 and st["broken"] is None, st
        assert st["sent_bytes"] <= budget * sim_t + burst_bytes(baud), st
        assert sent_peak[k] <= budget + burst_bytes(baud) and received_peak[k] <= budget + burst_bytes(baud)
        # about half of the budget (two thirds signed): only a burst (a late step answered at once) drops
        assert st["dropped_frames"] <= 0.02 * (st["sent_frames"] + st["dropped_frames"]), json.dumps(st)
    rates = _mission_rates(log / "mission.tlog", [1, 2, 3, 4])
    for down, up in zip(rates["down_bytes_per_s"], rates["up_bytes_per_s"], strict=True):
        # the supervisor's stamps are wall-clock receipt times: a late poll reads in the window what was sent
        # before it, so the mean is checked loosely
        assert down <= 1.1 * budget and up <= 1.1 * budget, rates
    missing = re.search(r"missing commands\s*│\s*\d+ / (\d+)", stdout)
    assert missing, stdout
    no_cmd = {round(e["t"], 3) for e in run.events if e["kind"] == "no_command"}
    held = sum(e.get("count", 0) for e in run.events
               if e["kind"] == "suppressed" and e.get("held_kind") == "no_command")
    dropped_types: Counter[str] = Counter()
    for st in stats:
        dropped_types.update(st["dropped_types"])
    figures = {"signed": signed, "baud": baud, "budget_bytes_per_s": budget, "links": links, "steps": int(run.t.size),
               "agent_steps_without_command": int(missing.group(1)), "steps_without_command": len(no_cmd) + held,
               **rates, "sim_busiest_second_sent": sent_peak, "sim_busiest_second_received": received_peak,
               "sim_sent_frames": [st["sent_frames"] for st in stats],
               "sim_dropped_frames": [st["dropped_frames"] for st in stats],
               "sim_dropped_share": round(sum(st["dropped_frames"] for st in stats)
                                          / sum(st["sent_frames"] + st["dropped_frames"] for st in stats), 4),
               "sim_dropped_types": dict(dropped_types.most_common()),
               "sim_rx_dropped_frames": [st["rx_dropped_frames"] for st in stats],
               "unread_before_connect": [st["unread_frames"] for st in stats], "sim_seconds": round(sim_t, 1)}
    assert math.isfinite(figures["mission_seconds"])
    print("SERIAL_FLIGHT " + json.dumps(figures))
