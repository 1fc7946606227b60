"""agent-sim as a network citizen: bounded output per request and per peer, telemetry only to configured
and heartbeat peers (at most MAX_PEERS of them), and a normal client served under a flood.

The flood test prints one `FLOOD {...}` line with its figures (requests, reply bytes per request byte
beyond the first list, datagrams the simulator sent per request, the normal client's heartbeat rate before
and during the flood). Loopback only; the flood is bounded by count and by time.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

from tests.simtools.mav import Attacker, MavClient, packer
from tests.simtools.mav import frame as _frame
from tests.simtools.process import SimProcess

KEY = bytes(range(1, 33))

FLOOD_FRAMES = 5_000_000  # at most this many PARAM_REQUEST_LIST frames ...
FLOOD_SECONDS = 8.0  # ... within this many seconds
BASELINE_SECONDS = 5.0

FLOODER = r"""
import json, socket, sys, time
from pymavlink.dialects.v20 import common as m
port, count, seconds = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3])
p = m.MAVLink(None, srcSystem=254, srcComponent=190)
def frame(msg):
    b = msg.pack(p); p.seq = (p.seq + 1) % 256; return b
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
s.bind(("127.0.0.1", 0)); s.setblocking(False)
dest = ("127.0.0.1", port)
got = {"param_frames": 0, "param_bytes": 0, "frames": 0, "bytes": 0}
def drain():
    while True:
        try:
            d = s.recv(65535)
        except BlockingIOError:
            return
        k = 0
        while k + 12 <= len(d) and d[k] == 0xFD:  # every frame of the datagram (agent-sim may coalesce them)
            size = 12 + d[k + 1] + (13 if d[k + 2] & 1 else 0)
            got["frames"] += 1; got["bytes"] += size
            if (d[k + 7] | d[k + 8] << 8) == 22:
                got["param_frames"] += 1; got["param_bytes"] += size
            k += size
# A GCS heartbeat first: the flooder is a peer the vehicle answers (the worst case).
s.sendto(frame(p.heartbeat_encode(6, 8, 0, 0, 4)), dest)
time.sleep(0.3)
req = frame(p.param_request_list_encode(1, 1))
sent = 0
t0 = time.monotonic()
while sent < count and time.monotonic() - t0 < seconds:
    for _ in range(200):
        try:
            s.sendto(req, dest); sent += 1
        except OSError:
            pass
    if sent % 5000 < 200:
        drain()
took = time.monotonic() - t0
time.sleep(0.5)
drain()
print(json.dumps({"sent": sent, "sent_bytes": sent * len(req), "seconds": took, **got}))
"""


def _heartbeat_rate(times: list[float]) -> float:
    return (len(times) - 1) / (times[-1] - times[0]) if len(times) > 1 else 0.0


def _collect(cli: MavClient, seconds: float) -> tuple[list[float], int, int]:
    """Arrival times of the vehicle's HEARTBEATs, and PARAM_VALUE frames and bytes, over `seconds`."""
    end = time.monotonic() + seconds
    beats, pv, pv_bytes = [], 0, 0
    while time.monotonic() < end:
        for m in cli.drain():
            if m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1 and m.get_srcComponent() == 1:
                beats.append(time.monotonic())
            elif m.get_type() == "PARAM_VALUE":
                pv += 1
                pv_bytes += len(m.get_msgbuf())
        time.sleep(0.002)
    return beats, pv, pv_bytes


def test_param_request_list_flood_is_bounded_and_a_normal_client_keeps_its_heartbeat():
    with SimProcess(1) as sim:  # real time, signing off: the bounds must hold without it
        cli = MavClient(sim.base_port)
        cli.wait(lambda m: m.get_type() == "HEARTBEAT", 3)
        base, _, _ = _collect(cli, BASELINE_SECONDS)
        sent0 = sim.ctl.status()["stats"]["sent"]
        flooder = subprocess.Popen([sys.executable, "-c", FLOODER, str(sim.ready["local_ports"][0]),
                                    str(FLOOD_FRAMES), str(FLOOD_SECONDS)], stdout=subprocess.PIPE, text=True,
                                   env=dict(os.environ))
        try:
            beats, pv, pv_bytes = _collect(cli, FLOOD_SECONDS + 0.3)
            out, _ = flooder.communicate(timeout=60)
        finally:
            if flooder.poll() is None:
                flooder.kill()
        more, pv2, pv_bytes2 = _collect(cli, 0.5)
        pv, pv_bytes = pv + pv2, pv_bytes + pv_bytes2
        st = sim.ctl.status()["stats"]
        f = json.loads(out)
        list_bytes = 24 * 37  # one list: 24 PARAM_VALUE of 37 bytes (unsigned)
        reply_bytes = pv_bytes + f["param_bytes"]
        beyond = max(0, reply_bytes - 2 * list_bytes)  # one list to each of the two receivers
        # Telemetry to the two peers during the window is not a reply: LPOS 30 + ATT 10 + GPI 10 + ... Hz.
        datagrams = st["sent"] - sent0
        fig = {"requests": f["sent"], "request_bytes": f["sent_bytes"], "flood_s": round(f["seconds"], 2),
               "param_values_received": pv + f["param_frames"], "reply_bytes": reply_bytes,
               "reply_per_request_byte_beyond_first_list": round(beyond / f["sent_bytes"], 5),
               "sim_datagrams": datagrams, "sim_datagrams_per_request": round(datagrams / f["sent"], 5),
               "dropped_unparsed": st["dropped"], "hb_hz_before": round(_heartbeat_rate(base), 3),
               "hb_hz_during": round(_heartbeat_rate(beats), 3), "heartbeats_during": len(beats)}
        print("FLOOD " + json.dumps(fig))
        assert f["sent"] >= 20_000, fig  # a real flood
        assert beyond <= f["sent_bytes"], fig  # at most 1:1 beyond the first list
        assert fig["hb_hz_during"] >= 0.8 * fig["hb_hz_before"] and len(beats) >= 0.8 * FLOOD_SECONDS, fig
        assert sim.proc.poll() is None
        assert "Traceback" not in sim.log()
        del more
        cli.close()


def test_a_signed_vehicle_answers_a_flood_of_unsigned_requests_with_nothing():
    with SimProcess(1, lockstep=True, signing_key=KEY) as sim:
        cli = MavClient(sim.base_port, signing_key=KEY)
        cli.wait(lambda m: m.get_type() == "HEARTBEAT", 2, lambda: sim.ctl.step(0.02))
        att = Attacker(sim.ready["local_ports"][0])
        P = packer(254, 190)
        att.send(_frame(P, P.heartbeat_encode(6, 8, 0, 0, 4)))
        req = _frame(P, P.param_request_list_encode(1, 1))
        for _ in range(20):
            att.send(*[req] * 200)
            sim.ctl.step(0.05)
        sim.ctl.step(0.5)
        assert not [m for m in cli.drain() if m.get_type() == "PARAM_VALUE"]
        assert att.received() == []
        st = sim.ctl.status()["stats"]
        assert st["rejected"]["unsigned"] + st["dropped"] == 4000, st
        att.close()
        cli.close()


def test_telemetry_goes_only_to_configured_and_heartbeat_peers_at_most_four():
    with SimProcess(1, lockstep=True) as sim:
        step = lambda: sim.ctl.step(0.1)  # noqa: E731
        port = sim.ready["local_ports"][0]
        P = packer(254, 190)
        # A stranger that sends anything but a heartbeat gets nothing, not even the answer to its request:
        # the answer goes to the configured client.
        quiet = Attacker(port)
        cli = MavClient(sim.base_port)
        quiet.send(_frame(P, P.command_long_encode(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0)))
        for _ in range(5):
            step()
        assert quiet.received() == []
        assert any(m.get_type() == "AUTOPILOT_VERSION" for m in cli.drain())
        # Six ground stations send a heartbeat: the first four are answered, the other two are not.
        gcs = [Attacker(port) for _ in range(6)]
        for g in gcs:
            g.send(_frame(P, P.heartbeat_encode(6, 8, 0, 0, 4)))
        for _ in range(12):
            step()
        heard = [len(g.received_frames()) for g in gcs]
        assert all(h > 10 for h in heard[:4]) and heard[4:] == [0, 0], heard
        assert sim.ctl.status()["stats"]["peers_refused"] >= 2
        # Peers whose heartbeats stop are dropped after 10 s; then a waiting one is answered.
        for _ in range(int(11.0 / 0.1)):
            gcs[0].send(_frame(P, P.heartbeat_encode(6, 8, 0, 0, 4)))
            step()
        for g in gcs:
            g.received()
        gcs[5].send(_frame(P, P.heartbeat_encode(6, 8, 0, 0, 4)))
        for _ in range(12):
            step()
        heard = [len(g.received_frames()) for g in gcs]
        assert heard[0] > 10 and heard[1:4] == [0, 0, 0] and heard[5] > 10, heard
        for s in gcs + [quiet]:
            s.close()
        cli.close()


def test_replies_are_bounded_per_vehicle():
    """A flood of requests that each deserve an answer (REQUEST_MESSAGE): at most REPLY_RATE answers per
    second of sim time (burst REPLY_BURST), and the telemetry streams keep their rates."""
    with SimProcess(1, lockstep=True) as sim:
        cli = MavClient(sim.base_port)
        sim.ctl.step(0.02)
        att = Attacker(sim.ready["local_ports"][0])
        P = packer(254, 190)
        req = _frame(P, P.command_long_encode(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0))
        got = []
        for _ in range(20):
            att.send(*[req] * 250)  # 5000 per second of sim time, five times the input budget
            sim.ctl.step(0.05)
            got += cli.drain()  # (an unread socket overflows: read every step)
        answers = sum(1 for m in got if m.get_type() in ("COMMAND_ACK", "AUTOPILOT_VERSION"))
        lpos = sum(1 for m in got if m.get_type() == "LOCAL_POSITION_NED")
        st = sim.ctl.status()["stats"]
        # Input: 1000 per sim second for strangers (burst 1000): about 2000 requests parsed in 1 s; each
        # would be answered twice (ACK + AUTOPILOT_VERSION); replies: 400 per s plus a burst of 200.
        assert answers <= 400 * 1.0 + 200 + 10, (answers, st)
        assert st["dropped"] >= 2500 and st["replies_dropped"] > 0, st
        assert 28 <= lpos <= 32, lpos  # 30 Hz LOCAL_POSITION_NED, unaffected
        att.close()
        cli.close()
