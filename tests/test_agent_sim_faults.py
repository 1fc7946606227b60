"""agent-sim's realistic faults (agent_sim.faults), on a real agent-sim process in lockstep over UDP on
127.0.0.1: packet loss, latency and jitter, position noise and bias, wind with gusts, the battery and PX4's
low-battery failsafe. Every figure is checked against an expectation derived beside it (binomial bounds,
delays in lockstep sim time, a chi-square interval, closed forms); no wall-clock timing is asserted."""

from __future__ import annotations

import math
import os
import socket

import numpy as np
import pytest

from protocol.simfaults import FaultSyntaxError, parse_fault
from tests.simtools.mav import split_frames
from tests.simtools.process import SimProcess

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as m

TICK = 0.01  # [s] agent-sim's default tick (100 Hz)


class Listener:
    """Bound where a vehicle sends (its client port): every frame that arrives, parsed, with the sim time of
    the step after which it arrived."""

    def __init__(self, port: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.sock.bind(("127.0.0.1", port))
        self.sock.setblocking(False)
        self.parser = m.MAVLink(None)
        self.parser.robust_parsing = True
        self.got: list[tuple[float, object, bytes]] = []  # (sim time of arrival, message, raw frame)

    def poll(self, t: float) -> None:
        while True:
            try:
                data = self.sock.recv(65535)
            except BlockingIOError:
                return
            for raw in split_frames(data):
                for msg in self.parser.parse_buffer(raw) or []:
                    if msg.get_type() != "BAD_DATA":
                        self.got.append((t, msg, raw))

    def of(self, kind: str) -> list[tuple[float, object]]:
        return [(t, msg) for t, msg, _ in self.got if msg.get_type() == kind]

    def close(self) -> None:
        self.sock.close()


def _run(sim: SimProcess, listeners: list[Listener], seconds: float, dt: float = TICK) -> float:
    t = 0.0
    for _ in range(int(round(seconds / dt))):
        t = sim.ctl.step(dt)
        for li in listeners:
            li.poll(t)
    return t


# ----- the grammar -------------------------------------------------------------------------------------

def test_grammar_and_its_errors():
    f = parse_fault("2:loss=20%,latency=0.1,jitter=0.02@30")
    assert (f.who, f.action, f.at, f.as_dict()) == (2, "set", 30.0, {"loss": 0.2, "latency": 0.1, "jitter": 0.02})
    assert parse_fault(f"2:{f.kind}@30") == f  # the canonical form the control port carries parses back
    assert parse_fault("all:wind=2,gust=3@0").who == 0
    assert parse_fault("1:bias=0.5/-0.2@1").as_dict()["bias"] == (0.5, -0.2, 0.0)
    assert parse_fault("3:silence@2.5").action == "silence"
    for bad, why in [("2:loss=120%@3", "loss='120%': must be within 0..100 %"),
                     ("2:loss=20@3", "loss='20': must be within"), ("x:loss=0.1@2", "neither a system id"),
                     ("2:foo=1@3", "unknown fault setting 'foo'"), ("2:loss=0.1", "expected SYSID:WHAT@T"),
                     ("all:silence@3", "not all"), ("2:bias=1@2", "expected E/N or E/N/U"),
                     ("2:latency=-1@0", "latency='-1': must be within 0..5 s"), ("2:loss=0.1,loss=0.2@0", "twice"),
                     ("2:latency=nan@0", "must be within"), ("2:loss=0.1@-1", "must be >= 0")]:
        with pytest.raises(FaultSyntaxError, match=why.replace("(", r"\(").replace(".", r"\.")):
            parse_fault(bad)


def test_bad_fault_option_stops_agent_sim_with_a_message():
    with pytest.raises(RuntimeError, match="loss='2': must be within"):
        with SimProcess(1, lockstep=True, extra=["--fault", "1:loss=2@0"]):
            pass


# ----- packet loss ---------------------------------------------------------------------------------------

def test_packet_loss_each_direction_within_binomial_bounds():
    """Vehicle 1 loses 20 % of what it sends and of what it receives; vehicle 2, on the same schedule, none.
    Telemetry: vehicle 1 gets a fraction 0.8 of vehicle 2's LOCAL_POSITION_NED through. Commands: a request
    reaches the vehicle with 0.8 and its ack comes back with 0.8, so 0.64 of the acks arrive. Bounds: 4.5
    binomial standard deviations (a false failure about once in 150,000 runs)."""
    p = 0.2
    with SimProcess(2, lockstep=True, extra=["--fault", "1:loss=20%@0"]) as sim:
        lis = [Listener(sim.base_port), Listener(sim.base_port + 1)]
        try:
            _run(sim, lis, 60.0, dt=0.05)
            n1, n2 = len(lis[0].of("LOCAL_POSITION_NED")), len(lis[1].of("LOCAL_POSITION_NED"))
            assert n2 == pytest.approx(60 * 30, abs=3)  # 30 Hz for 60 s
            sd = math.sqrt(n2 * p * (1 - p))
            assert abs(n1 - (1 - p) * n2) <= 4.5 * sd, (n1, n2)
            # Commands: MAV_CMD_REQUEST_MESSAGE (512) for HOME_POSITION, one per step, from the client's port.
            mav = m.MAVLink(None, srcSystem=255, srcComponent=190)
            k, acks = 600, 0
            vehicle = ("127.0.0.1", sim.ready["local_ports"][0])
            for _ in range(k):
                frame = mav.command_long_encode(1, 1, 512, 0, m.MAVLINK_MSG_ID_HOME_POSITION, 0, 0, 0, 0, 0, 0)
                lis[0].sock.sendto(frame.pack(mav), vehicle)
                mav.seq = (mav.seq + 1) % 256
                t = sim.ctl.step(0.05)
                lis[0].poll(t)
            acks = sum(1 for _, a in lis[0].of("COMMAND_ACK") if a.command == 512)
            q = (1 - p) ** 2
            assert abs(acks - q * k) <= 4.5 * math.sqrt(k * q * (1 - q)), acks
            st = sim.ctl.status()["stats"]["link_faults"]["1"]
            assert st["loss"] == p and st["lost_in"] > 0 and st["lost_out"] > 0
            assert "2" not in sim.ctl.status()["stats"]["link_faults"]
        finally:
            for li in lis:
                li.close()


# ----- latency and jitter ----------------------------------------------------------------------------------

def test_latency_and_jitter_measured_in_sim_time():
    """Vehicle 1: latency 0.1 s +- 0.02 s (uniform) each way; vehicle 2: 0.2 s flat. Stepping one tick at a
    time, a frame stamped t0 (time_boot_ms) arrives after the first tick at or after t0 + d: the delay seen is
    d rounded up to the tick, in [0.08, 0.12 + tick), mean 0.1 + tick / 2 (d's mean, plus half a tick of
    rounding), std sqrt(0.02^2 / 3 + tick^2 / 12). A command's round trip through vehicle 2: exactly 0.4 s."""
    with SimProcess(2, lockstep=True, extra=["--fault", "1:latency=0.1,jitter=0.02@0",
                                             "--fault", "2:latency=0.2@0"]) as sim:
        lis = [Listener(sim.base_port), Listener(sim.base_port + 1)]
        try:
            _run(sim, lis, 30.0)
            d = np.array([t - msg.time_boot_ms / 1000.0 for t, msg in lis[0].of("LOCAL_POSITION_NED")])
            assert len(d) >= 890
            ms = 1e-3 + 1e-9  # time_boot_ms is whole milliseconds (truncated)
            assert d.min() >= 0.08 - 1e-9 and d.max() <= 0.12 + TICK + ms
            sd = math.sqrt(0.02 ** 2 / 3 + TICK ** 2 / 12)
            assert abs(d.mean() - (0.1 + TICK / 2)) <= 4.5 * sd / math.sqrt(len(d)) + ms / 2
            assert d.std() == pytest.approx(sd, rel=0.1)
            d2 = np.array([t - msg.time_boot_ms / 1000.0 for t, msg in lis[1].of("LOCAL_POSITION_NED")])
            assert d2.min() >= 0.2 - 1e-9 and d2.max() <= 0.2 + ms
            # The round trip of a command through vehicle 2: 0.2 s in, 0.2 s back for the ack.
            mav = m.MAVLink(None, srcSystem=255, srcComponent=190)
            t0 = sim.ctl.ping()["t"]
            frame = mav.command_long_encode(2, 1, 512, 0, m.MAVLINK_MSG_ID_HOME_POSITION, 0, 0, 0, 0, 0, 0)
            lis[1].sock.sendto(frame.pack(mav), ("127.0.0.1", sim.ready["local_ports"][1]))
            lis[1].got.clear()
            _run(sim, lis, 0.6)
            ack = [t for t, a in lis[1].of("COMMAND_ACK") if a.command == 512]
            assert ack and ack[0] - t0 == pytest.approx(0.4, abs=1e-6)
        finally:
            for li in lis:
                li.close()


def test_lockstep_with_faults_repeats_bit_for_bit():
    """The same seed, the same frames, byte for byte (loss, jitter, noise, gusts drawn in sim time); another
    seed, other frames."""

    def flight(seed: int) -> list[bytes]:
        faults = ["--fault", "all:loss=10%,latency=0.05,jitter=0.04,noise=0.1,wind=2,gust=1@0",
                  "--fault-seed", str(seed)]
        with SimProcess(2, lockstep=True, extra=faults) as sim:
            lis = [Listener(sim.base_port), Listener(sim.base_port + 1)]
            try:
                _run(sim, lis, 5.0, dt=0.05)
                return [raw for li in lis for _, _, raw in li.got]
            finally:
                for li in lis:
                    li.close()

    a, b, c = flight(7), flight(7), flight(8)
    assert len(a) > 500 and a == b
    assert a != c
