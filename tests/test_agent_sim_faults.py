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

from protocol.px4 import Px4Mode
from protocol.simfaults import FaultSyntaxError, parse_fault
from tests.simtools.mav import MavClient, split_frames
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
    d rounded up to the tick, in [0.08, 0.12 + tick), frames in the order they were sent. The draw's mean is
    0.1 s; keeping the order only lengthens delays (a frame waits for the one before it), and rounding up to
    the tick adds half a tick on average, so the mean seen lies within [0.1 + tick / 2, 0.12 + tick] (less
    4.5 standard errors of the uniform draw). Vehicle 2's delay is 0.2 s exactly (to the millisecond
    stamp), and a command's round trip through it exactly 0.4 s."""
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
            assert 0.1 + TICK / 2 - 4.5 * sd / math.sqrt(len(d)) <= d.mean() <= 0.12 + TICK + ms
            assert d.std() > 0.005  # it varies (a flat 0.1 s would be 0.1 rounded up: std 0)
            stamps = [msg.time_boot_ms for _, msg in lis[0].of("LOCAL_POSITION_NED")]
            assert stamps == sorted(stamps)  # in order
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


# ----- position noise and bias ---------------------------------------------------------------------------

def test_position_noise_and_bias_in_what_the_vehicle_reports():
    """Vehicle 1 on the ground at its spawn point (truth: local NED 0) reports truth + bias + noise: bias
    (east 0.5, north -0.3, up 0.2) m, noise 0.1 m per axis, drawn every tick, so LOCAL_POSITION_NED's 30 Hz
    samples are independent. The mean of each axis within 4.5 sigma / sqrt(n) of the bias; the sample variance
    within the chi-square interval of n - 1 degrees of freedom at 1e-5 each side. Vehicle 2 reports 0."""
    from scipy.stats import chi2

    sigma, bias = 0.1, (0.5, -0.3, 0.2)
    with SimProcess(2, lockstep=True, extra=["--fault", "1:noise=0.1,bias=0.5/-0.3/0.2@0"]) as sim:
        lis = [Listener(sim.base_port), Listener(sim.base_port + 1)]
        try:
            _run(sim, lis, 40.0, dt=0.05)
            lp = np.array([(msg.x, msg.y, msg.z) for _, msg in lis[0].of("LOCAL_POSITION_NED")])
            n = len(lp)
            assert n >= 1190
            expect = np.array([bias[1], bias[0], -bias[2]])  # NED: north, east, down
            assert np.all(np.abs(lp.mean(axis=0) - expect) <= 4.5 * sigma / math.sqrt(n))
            var = lp.var(axis=0, ddof=1)
            lo, hi = chi2.ppf(1e-5, n - 1) / (n - 1), chi2.ppf(1 - 1e-5, n - 1) / (n - 1)
            assert np.all((lo * sigma ** 2 <= var) & (var <= hi * sigma ** 2)), (var, lo, hi)
            # GLOBAL_POSITION_INT carries the same estimate: its relative altitude [mm] is bias up + noise.
            rel = np.array([msg.relative_alt for _, msg in lis[0].of("GLOBAL_POSITION_INT")]) / 1000.0
            assert abs(rel.mean() - bias[2]) <= 4.5 * sigma / math.sqrt(len(rel)) + 1e-3
            clean = np.array([(msg.x, msg.y, msg.z) for _, msg in lis[1].of("LOCAL_POSITION_NED")])
            assert np.all(clean == 0.0)
            truth = sim.ctl.truth()["vehicles"]
            assert truth[0]["position"][:2] == [0.0, 0.0] and len(truth[0]["position_error"]) == 3
        finally:
            for li in lis:
                li.close()


def test_correlated_position_noise_has_its_std_and_correlation_time():
    """noise 0.2 m with noise_tau 5 s: each axis of the estimate's error a Gauss-Markov process. Sampled 25 s
    (5 correlation times) apart on 8 vehicles: variance within the chi-square interval at 1e-5 each side;
    pairs 5 s apart correlate by e^-1, within 4.5 standard errors."""
    from scipy.stats import chi2

    sigma, tau = 0.2, 5.0
    with SimProcess(8, lockstep=True, extra=["--tick-hz", "20", "--fault", "all:noise=0.2,noise_tau=5@0"]) as sim:
        first, later = [], []
        for _ in range(40):
            sim.ctl.advance(25.0 - tau, 1.0)
            first += [v["position_error"] for v in sim.ctl.truth()["vehicles"]]
            sim.ctl.advance(tau, 1.0)
            later += [v["position_error"] for v in sim.ctl.truth()["vehicles"]]
    a, b = np.array(first).ravel(), np.array(later).ravel()
    n = len(a)
    assert n == 960
    var = a.var(ddof=1)
    assert chi2.ppf(1e-5, n - 1) / (n - 1) * sigma ** 2 <= var <= chi2.ppf(1 - 1e-5, n - 1) / (n - 1) * sigma ** 2
    rho = np.corrcoef(a, b)[0, 1]
    assert abs(rho - math.exp(-1.0)) <= 4.5 * (1 - math.exp(-2.0)) / math.sqrt(n), rho


# ----- wind and gusts ------------------------------------------------------------------------------------

def _airborne(sim: SimProcess, cli: MavClient, sysid: int, step) -> None:
    def hb(msg):
        return msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == sysid and msg.get_srcComponent() == 1

    cli.wait(hb, 2, step)
    assert cli.command(sysid, 1, 400, 1, step=step).result == 0
    assert cli.command(sysid, 1, 22, 0, 0, 0, math.nan, math.nan, math.nan, math.nan, step=step).result == 0
    cli.wait(lambda msg: hb(msg) and cli.mode_of(msg) is Px4Mode.AUTO_LOITER, 10, step)


def test_steady_wind_offsets_a_hovering_vehicle_by_the_closed_form():
    """A vehicle holding position (AUTO.LOITER, P gain KP_POS = 1 /s on position, first-order velocity loop
    SIM_VEL_TAU = 0.15 s, no integrator) in a steady wind w acting as drag c (w - v), c = WIND_DRAG = 0.5 /s,
    settles where KP (hold - x) / tau + c w = 0: x - hold = c tau w / KP = 0.5 * 0.15 * 2 / 1 = 0.15 m
    downwind. The wind (2 m/s from the west: toward +x, east) is set through the control port, on vehicle 1
    only: vehicle 2, in calm air, stays on its hold point."""
    with SimProcess(2, lockstep=True) as sim:
        cli, cli2 = MavClient(sim.base_port), MavClient(sim.base_port + 1)
        try:
            def step():
                sim.ctl.step(0.05)

            _airborne(sim, cli, 1, step)
            _airborne(sim, cli2, 2, step)
            sim.ctl.advance(5.0, 0.05)  # vehicle 2's climb settles
            hold = np.array(sim.ctl.truth()["vehicles"][0]["position"])
            hold2 = np.array(sim.ctl.truth()["vehicles"][1]["position"])
            with pytest.raises(ValueError, match="wind=.x.: not a number"):  # checked before it is sent
                sim.ctl.fault(1, "wind=x")
            sim.ctl.fault(1, "wind=2,dir=270")
            sim.ctl.advance(20.0, 0.05)
            v = sim.ctl.truth()["vehicles"][0]
            assert v["wind"] == pytest.approx([2.0, 0.0, 0.0], abs=1e-12)
            offset = np.array(v["position"]) - hold
            # the slowest pole of s^2 + (1/tau + c) s + KP/tau is -1.09 /s: after 20 s the transient is < 1e-9 m
            assert offset[0] == pytest.approx(0.5 * 0.15 * 2.0 / 1.0, abs=1e-6)
            assert abs(offset[1]) < 1e-6  # (z: the climb was still settling when `hold` was read)
            calm = np.array(sim.ctl.truth()["vehicles"][1]["position"]) - hold2
            assert np.all(np.abs(calm[:2]) < 1e-9) and sim.ctl.truth()["vehicles"][1]["wind"] == [0.0, 0.0, 0.0]
            sim.ctl.fault(1, "clear")
            sim.ctl.advance(20.0, 0.05)
            back = np.array(sim.ctl.truth()["vehicles"][0]["position"]) - hold
            assert abs(back[0]) < 1e-6  # calm again: back on its hold point
        finally:
            cli.close()
            cli2.close()


def test_gusts_have_the_declared_std_and_correlation_time():
    """Gusts: each horizontal wind component a first-order Gauss-Markov process, std 1.5 m/s, correlation time
    2 s, on 8 vehicles. Sampled 10 s (5 correlation times, correlation e^-5) apart: mean 0 within 4.5 sigma /
    sqrt(n), variance within the chi-square interval at 1e-5 each side; pairs 2 s apart correlate by
    e^-1 = 0.368, within 4.5 standard errors (1 - rho^2) / sqrt(n)."""
    from scipy.stats import chi2

    sigma, tau = 1.5, 2.0
    with SimProcess(8, lockstep=True, extra=["--tick-hz", "20", "--fault", "all:gust=1.5,gust_tau=2@0"]) as sim:
        first, later = [], []
        for _ in range(50):
            sim.ctl.advance(10.0 - tau, 0.5)
            first += [v["wind"][:2] for v in sim.ctl.truth()["vehicles"]]
            sim.ctl.advance(tau, 0.5)
            later += [v["wind"][:2] for v in sim.ctl.truth()["vehicles"]]
    a, b = np.array(first).ravel(), np.array(later).ravel()
    n = len(a)
    assert n == 800
    assert abs(a.mean()) <= 4.5 * sigma / math.sqrt(n)
    var = a.var(ddof=1)
    assert chi2.ppf(1e-5, n - 1) / (n - 1) * sigma ** 2 <= var <= chi2.ppf(1 - 1e-5, n - 1) / (n - 1) * sigma ** 2
    rho = np.corrcoef(a, b)[0, 1]
    assert abs(rho - math.exp(-1.0)) <= 4.5 * (1 - math.exp(-2.0)) / math.sqrt(n), rho


# ----- battery and PX4's low-battery failsafe ------------------------------------------------------------

def test_battery_drains_to_each_threshold_on_time_and_px4s_failsafe_acts():
    """Two vehicles hovering, each set at t_b to 20 % remaining, draining 60 %/min (1 %/s) while armed:
    BAT_LOW_THR 0.15 is crossed 5 s later, BAT_CRIT_THR 0.07 13 s later, BAT_EMERGEN_THR 0.05 15 s later (each
    within a tick: the level is checked at the end of every tick). Vehicle 1 has COM_LOW_BAT_ACT 3: PX4's
    commander (failsafe.cpp) takes Return at critical and Land at emergency. Vehicle 2 keeps PX4's default 0:
    warnings only, it stays in Hold."""
    import struct

    with SimProcess(2, lockstep=True) as sim:
        clis = [MavClient(sim.base_port), MavClient(sim.base_port + 1)]
        try:
            def step():
                sim.ctl.step(0.05)

            for k, cli in enumerate(clis):
                _airborne(sim, cli, k + 1, step)
            three = struct.unpack("<f", struct.pack("<i", 3))[0]  # INT32 travels as its bit pattern
            clis[0].conn.mav.param_set_send(1, 1, b"COM_LOW_BAT_ACT", three, m.MAV_PARAM_TYPE_INT32)
            clis[0].wait(lambda msg: msg.get_type() == "PARAM_VALUE" and msg.param_id == "COM_LOW_BAT_ACT", 2, step)
            t_b = sim.ctl.ping()["t"]
            sim.ctl.fault(0, "battery=20%,drain=60")
            seen: dict[tuple[int, str], float] = {}
            t = t_b
            while t < t_b + 17.0:
                t = sim.ctl.step(TICK)
                for k, cli in enumerate(clis):
                    for msg in cli.drain():
                        if msg.get_type() == "STATUSTEXT":
                            seen.setdefault((k + 1, msg.text.split(":")[0]), t)
                        elif msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == 1:
                            seen.setdefault((k + 1, cli.mode_of(msg).label), t)
            for sysid in (1, 2):
                for text, after in [("Low battery level", 5.0), ("Critical battery level", 13.0),
                                    ("Emergency battery level", 15.0)]:
                    assert seen[(sysid, text)] - t_b == pytest.approx(after + TICK / 2, abs=TICK / 2 + 1e-6), text
            assert seen[(1, Px4Mode.AUTO_RTL.label)] == seen[(1, "Critical battery level")]
            assert seen[(1, Px4Mode.AUTO_LAND.label)] == seen[(1, "Emergency battery level")]
            assert (2, Px4Mode.AUTO_RTL.label) not in seen and (2, Px4Mode.AUTO_LAND.label) not in seen
            truth = sim.ctl.truth()["vehicles"]
            assert [v["mode"] for v in truth] == [Px4Mode.AUTO_LAND.label, Px4Mode.AUTO_LOITER.label]
            assert truth[1]["battery"] == pytest.approx(0.2 - (t - t_b) / 100, abs=TICK / 100 + 1e-9)
            assert truth[1]["battery_level"] == "emergency"
            # What a ground station reads: SYS_STATUS's remaining %, BATTERY_STATUS's charge state.
            sys_status = clis[1].wait(lambda msg: msg.get_type() == "SYS_STATUS", 2, step)
            assert sys_status.battery_remaining in (2, 3)
            ack = clis[1].command(2, 1, 512, m.MAVLINK_MSG_ID_BATTERY_STATUS, step=step)
            assert ack.result == 0
            bs = clis[1].wait(lambda msg: msg.get_type() == "BATTERY_STATUS", 2, step)
            assert bs.charge_state == m.MAV_BATTERY_CHARGE_STATE_EMERGENCY and bs.battery_remaining <= 3
        finally:
            for cli in clis:
                cli.close()


def test_silence_drops_what_was_on_its_way_and_restore_brings_the_link_back():
    """Latency 0.5 s from 0; silenced at 2 s, restored at 4 s (--fault 1:restore@4): the frames stamped
    before 1.5 s arrived, those stamped 1.5..2 s were on their way when the link went dead and never arrive,
    and from 4 s on frames come again, 0.5 s late."""
    with SimProcess(1, lockstep=True, extra=["--fault", "1:latency=0.5@0", "--fault", "1:silence@2",
                                             "--fault", "1:restore@4"]) as sim:
        li = Listener(sim.base_port)
        try:
            _run(sim, [li], 6.0, dt=0.05)
            stamps = np.array([msg.time_boot_ms for _, msg in li.of("LOCAL_POSITION_NED")]) / 1000.0
            assert stamps.min() < 0.1 and 1.4 < stamps[stamps < 3].max() <= 1.5
            assert 4.0 <= stamps[stamps > 3].min() < 4.1 and 5.4 < stamps.max() <= 5.5
            assert sim.ctl.truth()["vehicles"][0]["link"] == "up"
        finally:
            li.close()
