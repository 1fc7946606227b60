"""A sender with no key floods the supervisor's own MAVLink ports while `gcs run --sim` flies (signed).

A real `gcs run missions/paper.toml --sim` (agent-sim child, lockstep and real time `--speed-up 1`,
signing on with a throw-away key) and a real flooding process: one Python process that writes unsigned
HEARTBEAT + LOCAL_POSITION_NED frames for every system id of the team, as fast as it can, to each of the
supervisor's client ports (`client_ports` of the `sim_started` event), from the moment the simulator
is up until the run ends (bounded: FLOOD_FRAMES datagrams, FLOOD_SECONDS s). On main before issue 18 the
supervisor parsed every one of them: at 23.6k datagrams/s one vehicle was lost, at 209k/s the run
exited 1 ("lost (no HEARTBEAT for 3.5 s)").

What must hold: the mission completes, exit 0, every vehicle landed, none marked inactive; the flood is
reported as datagrams from strangers dropped (`mavlink_strangers` events with their count), not
parsed. The test prints one `FLOOD_GCS {...}` line with the figures (datagrams sent, their rate, exit
status, vehicles lost). Loopback only; no wall-time assertion.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.simtools.gcsrun import GcsRun
from tests.test_run_hostile import table_row

FLOOD_FRAMES = 30_000_000  # at most this many datagrams ...
FLOOD_SECONDS = 240.0  # ... within this many seconds (the run ends long before: the flooder is stopped then)

FLOODER = r"""
import json, os, signal, socket, sys, time
from pymavlink.dialects.v20 import common as m
ports = [int(x) for x in sys.argv[1].split(",")]
count, seconds, sysids = int(sys.argv[2]), float(sys.argv[3]), [int(x) for x in sys.argv[4].split(",")]
stop = []
signal.signal(signal.SIGTERM, lambda *a: stop.append(1))
frames = []
for sysid in sysids:  # what each vehicle sends, unsigned, with its system id: the impostor's telemetry
    p = m.MAVLink(None, srcSystem=sysid, srcComponent=1)
    frames.append(p.heartbeat_encode(2, 12, 1 | 128, 6 << 16, 4).pack(p))
    frames.append(p.local_position_ned_encode(0, 50.0, 50.0, -100.0, 0.0, 0.0, 0.0).pack(p))
socks = []
for port in ports:  # one connected socket per port: send() is the cheapest write Python has
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    s.connect(("127.0.0.1", port))
    socks.append(s.send)
sent = 0
t0 = time.monotonic()
while sent < count and not stop and time.monotonic() - t0 < seconds:
    for _ in range(50):
        for send in socks:
            for f in frames:
                try:
                    send(f)
                    sent += 1
                except OSError:  # ECONNREFUSED for an earlier datagram (the port closed at the end)
                    pass
took = time.monotonic() - t0
print(json.dumps({"sent": sent, "seconds": took, "rate": sent / took if took > 0 else 0.0}), flush=True)
"""


@pytest.mark.parametrize("clock", ["lockstep", "realtime"])
def test_an_unsigned_flood_of_the_supervisors_ports_costs_the_team_nothing(tmp_path: Path, clock: str):
    run = GcsRun(tmp_path / "run", *(["--speed-up", "1"] if clock == "realtime" else []), duration=8.0)
    flooder = None
    try:
        ev = None
        end = time.monotonic() + 240
        while ev is None and time.monotonic() < end:
            ev = next((e for e in run.events() if e.get("kind") == "sim_started"), None)
            assert ev is not None or run.proc.poll() is None, run.text()
            time.sleep(0.02)
        assert ev is not None, "no sim_started event"
        ready = ev["ready"]
        ports = ",".join(str(p) for p in ready["client_ports"])
        flooder = subprocess.Popen([sys.executable, "-c", FLOODER, ports, str(FLOOD_FRAMES), str(FLOOD_SECONDS),
                                    ",".join(map(str, ready["sysids"]))], stdout=subprocess.PIPE, text=True)
        rc = run.wait(600)
    finally:
        if flooder is not None:
            if flooder.poll() is None:
                flooder.terminate()
            out, _ = flooder.communicate(timeout=60)
        run.kill()
    f = json.loads(out.strip().splitlines()[-1])
    events = run.events()
    lost = sorted({e["agent"] for e in events if e.get("kind") == "vehicle_lost"})
    outcome = next(e for e in events if e.get("kind") == "outcome")
    strangers = [e for e in events if e.get("kind") == "mavlink_strangers"]
    fig = {"clock": clock, "sent": f["sent"], "rate_per_s": round(f["rate"]), "flood_s": round(f["seconds"], 1),
           "exit": rc, "lost": lost, "landed": outcome["landed"],
           "strangers_dropped": sum(max(e["count"] for e in strangers if e["agent"] == a)
                                    for a in {e["agent"] for e in strangers})}
    print("FLOOD_GCS " + json.dumps(fig))
    assert f["sent"] >= 100_000, fig  # a real flood
    assert rc == 0, run.text()
    assert lost == [] and outcome["landed"] == [0, 1, 2, 3], fig
    assert strangers and fig["strangers_dropped"] > 0, fig  # dropped and counted, not parsed
    # The closing table counts them too: the links' total, which their last events report.
    row = table_row(run.text(), "MAVLink from other addresses").split()
    assert row and int(row[0]) == fig["strangers_dropped"], run.text()
