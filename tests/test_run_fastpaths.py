"""The supervisor's per-step shortcuts give what the long way gives: the envelope's quick tests, the
objects handed to in-process subscribers without a decode, the tlog's held writes, both setpoints of a
step in one datagram, and the lockstep step whose reply is read later. No flight, no wall-time checks."""

from __future__ import annotations

import json
import os
import socket
import threading
import time

import numpy as np
import pytest
import zenoh

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mav

import gcs.run.envelope as envelope
from gcs import load_mission
from gcs.core.controller import Limits
from gcs.run.agent import AgentController
from gcs.run.bus import Bus, open_config
from gcs.run.clock import LockstepClock
from gcs.run.envelope import Envelope, check_state, clamp_command
from gcs.run.link import Links, ListenOnly
from gcs.run.tlog import TlogWriter, read_tlog
from protocol.camera import LensRange
from protocol.exchange import AgentCommand, AgentEdges, decode_agent_command, decode_agent_edges, encode_exchange
from protocol.geodesy import GeoOrigin
from protocol.payloads import AgentState, decode_agent_state, encode
from protocol.ports import free_udp_block
from protocol.simctl import SimControlClient
from protocol.zenoh_keys import agent_command_key, agent_edges_key
from tests.simtools.ports import free_tcp_port
from tests.simtools.process import SimProcess

SQUARE = np.array([[-6.0, -6.0], [6.0, -6.0], [6.0, 6.0], [-6.0, 6.0]])
TRIANGLE_CW = np.array([[0.0, 5.0], [5.0, -4.0], [-5.0, -4.0]])  # clockwise on purpose
LIMITS = Limits(speed=1.0, climb=0.5, zoom_rate=2.0, z_min=1.5, z_max=8.0, focal_min=2.8, focal_max=12.0)


# --- the envelope: the quick tests never change an answer ---------------------------------------------
@pytest.mark.parametrize("poly", [SQUARE, TRIANGLE_CW])
def test_quick_envelope_tests_agree_with_the_exact_ones(poly, monkeypatch):
    env = Envelope.of(LIMITS, poly, margin=0.5, dt=0.05)
    raw = Envelope(LIMITS, np.asarray(poly, dtype=float), 0.5, 0.05)  # as given (a cw polygon stays cw)
    rng = np.random.default_rng(7)
    cases = []
    for _ in range(3000):
        # points inside, near and beyond the fence and the altitude range; commands around the limits
        p = np.array([*rng.uniform(-7.5, 7.5, 2), rng.uniform(0.5, 9.0)])
        if rng.random() < 0.3:  # on an edge or a corner exactly, or a hair inside
            k = rng.integers(len(poly))
            a, b = poly[k], poly[(k + 1) % len(poly)]
            p[:2] = a + rng.choice([0.0, 1.0, rng.random()]) * (b - a) + rng.choice([0.0, 1e-10, -1e-10, 1e-3])
        u = rng.normal(0, 1.5, 4)
        cases.append((p, u, float(rng.uniform(2.0, 13.0))))
    quick = [(check_state(p, e), clamp_command(u, f, e, p)) for p, u, f in cases for e in (env, raw)]
    monkeypatch.setattr(envelope, "_surely_inside", lambda *a: False)
    monkeypatch.setattr(envelope, "_brake_idle", lambda *a: False)
    exact = [(check_state(p, e), clamp_command(u, f, e, p)) for p, u, f in cases for e in (env, raw)]
    assert sum(c is not None for c, _ in exact) > 100  # the cases reach outside the envelope too
    assert sum(bool(o.notes) for _, o in exact if o is not None) > 100
    for (qs, qc), (es, ec) in zip(quick, exact, strict=True):
        assert qs == es
        assert qc.notes == ec.notes and qc.focal == ec.focal and qc.zoom_rate == ec.zoom_rate
        assert np.array_equal(qc.velocity, ec.velocity)


def test_check_state_still_refuses_non_finite_positions():
    env = Envelope.of(LIMITS, SQUARE, margin=0.5, dt=0.05)
    for bad in ([np.nan, 0.0, 3.0], [0.0, np.inf, 3.0], [0.0, 0.0]):
        assert "finite" in check_state(bad, env)


# --- objects handed to in-process subscribers are what their decoders would give ----------------------
def test_the_known_objects_equal_the_decoded_payloads():
    # The agent's controller on the run's real zenoh bus (a router in this process): its in-process
    # subscribers get the objects it encoded (no decode); another session gets the bytes over zenoh. Each
    # object is what its decoder makes of those bytes, of the same type.
    m = load_mission("missions/paper.toml")
    cfg, grid = m.controller_config(), m.grid()
    port = free_tcp_port()
    with Bus(open_config("router", listen=[f"tcp/127.0.0.1:{port}"]), lambda *a, **k: None) as bus:
        local: dict[str, list] = {"edges": [], "cmd": []}
        bus.subscribe(agent_edges_key(m.name), decode_agent_edges, local["edges"].append, ids=m.ids)
        bus.subscribe(agent_command_key(m.name), decode_agent_command, local["cmd"].append, ids=m.ids)
        other = zenoh.open(open_config("client", connect=[f"tcp/127.0.0.1:{port}"]))
        try:
            remote: list[tuple[str, bytes]] = []
            subs = [other.declare_subscriber(k, lambda s: remote.append((str(s.key_expr), s.payload.to_bytes())))
                    for k in (agent_edges_key(m.name), agent_command_key(m.name))]
            time.sleep(0.5)  # the subscriptions reach the router
            ctl = AgentController(int(m.ids[0]), m, cfg, grid, bus, stale_age=0.25, wait=0.0,
                                  events=lambda *a, **k: None)
            states = m.initial_states()
            t = np.float64(0.1)  # numpy scalars where a caller might pass them
            for j, s in zip(m.ids, states, strict=True):
                ctl.inbox._on_state(AgentState(int(j), float(t), tuple(map(float, s[:3])), (0.0, 0.0, 0.0),
                                               float(s[3])))
            assert ctl.perceive_step(float(t)) and ctl.decide_step(float(t)) is not None
            assert len(local["edges"]) == len(local["cmd"]) == 1  # at once, in this thread
            end = time.monotonic() + 10.0
            while len(remote) < 2 and time.monotonic() < end:
                time.sleep(0.01)
            for sub in subs:
                sub.undeclare()
        finally:
            other.close()
    assert sorted(k for k, _ in remote) == sorted([agent_edges_key(m.name, int(m.ids[0])),
                                                  agent_command_key(m.name, int(m.ids[0]))])
    for key, data in remote:
        decode, obj = ((decode_agent_edges, local["edges"][0]) if key == agent_edges_key(m.name, int(m.ids[0]))
                       else (decode_agent_command, local["cmd"][0]))
        assert decode(data) == obj and type(decode(data)) is type(obj)
    assert {type(local["edges"][0]), type(local["cmd"][0])} == {AgentEdges, AgentCommand}


def test_payloads_built_from_numpy_scalars_decode_to_themselves():
    # the supervisor's state puts: built the same way as in ControlStep._publish
    pos, vel = np.array([1.0, -2.5, 3.0]), np.array([0.1, 0.0, -0.2])
    px, py, pz = pos.tolist()
    vx, vy, vz = vel.tolist()
    state = AgentState(int(np.int64(3)), float(np.float64(0.15)), (px, py, pz), (vx, vy, vz), float(np.float64(4.2)))
    assert decode_agent_state(encode(state)) == state
    assert decode_agent_edges(encode_exchange(AgentEdges(1, 0.5, (4, 2), (1.0, 2.0, 3.0, 4.0)))).edges == (2, 4)
    cmd = AgentCommand(1, 0.5, (0.1,) * 4, (0.2,) * 4, (0.3,) * 4, None, "x" * 300)
    assert decode_agent_command(encode_exchange(cmd)).status == "x" * 200


# --- the tlog's held writes ----------------------------------------------------------------------------
def test_held_tlog_records_reach_the_file_in_order_at_the_end(tmp_path):
    w = TlogWriter(tmp_path / "x.tlog")
    frames = [bytes([0xFE, 1, k, 1, 1, 0, k, 0, 0]) for k in range(6)]
    w.write(frames[0])
    with w.held():
        w.write(frames[1])
        with w.held():
            w.write(frames[2])
        assert [f for _, f in read_tlog(tmp_path / "x.tlog")] == frames[:1]  # nothing yet
        w.write(frames[3])
    assert [f for _, f in read_tlog(tmp_path / "x.tlog")] == frames[:4]
    with pytest.raises(RuntimeError), w.held():
        w.write(frames[4])
        raise RuntimeError("boom")
    assert [f for _, f in read_tlog(tmp_path / "x.tlog")] == frames[:5]  # written however the block ends
    with w.held():
        w.write(frames[5])
        w.close()  # a close inside a held block still writes what was held
    recs = read_tlog(tmp_path / "x.tlog")
    assert [f for _, f in recs] == frames and w.records == 6
    assert [s for s, _ in recs] == sorted(s for s, _ in recs)


# --- both setpoints of a step in one datagram ----------------------------------------------------------
def _links(tmp_path, listen_only=False):
    port = free_udp_block(1)
    tlog = TlogWriter(tmp_path / "t.tlog")
    links = Links([(0, 1, f"udpin:127.0.0.1:{port}")], tlog=tlog, autopilot=1, camera=100, lens=LensRange(2.8, 12.0),
                  origin=GeoOrigin(), events=lambda *a, **k: None, signing_keys=None, listen_only=listen_only)
    return links, tlog


def test_velocity_and_zoom_go_in_one_datagram_and_to_the_tlog(tmp_path):
    links, tlog = _links(tmp_path)
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    vehicle.settimeout(2.0)
    try:
        conn = next(iter(links.conns.values()))
        conn.clients.add(vehicle.getsockname())  # as after the vehicle's first valid frame
        v = links.vehicles[0]
        v.send_setpoint(np.array([0.5, -0.25, 0.1]), 1234, 6.0)
        data = vehicle.recv(65535)
        with pytest.raises(TimeoutError):
            vehicle.settimeout(0.2)
            vehicle.recv(65535)  # nothing else: one datagram
        parser = mav.MAVLink(None)
        msgs = parser.parse_buffer(data)
        assert [m.get_type() for m in msgs] == ["SET_POSITION_TARGET_LOCAL_NED", "COMMAND_LONG"]
        sp, zoom = msgs
        assert (sp.type_mask, sp.time_boot_ms) == (3527, 1234)
        assert (sp.vx, sp.vy, sp.vz) == pytest.approx((-0.25, 0.5, -0.1))  # ENU -> NED
        assert zoom.command == 531 and zoom.target_component == 100 and zoom.param2 == pytest.approx(6.0)
        assert sp.get_seq() + 1 == zoom.get_seq()
        tlog.close()
        assert b"".join(f for _, f in read_tlog(tmp_path / "t.tlog")) == data
    finally:
        vehicle.close()
        links.close()


def test_shadow_links_send_no_setpoint(tmp_path):
    links, tlog = _links(tmp_path, listen_only=True)
    try:
        with pytest.raises(ListenOnly):
            links.vehicles[0].send_setpoint(np.zeros(3), 0, 6.0)
        tlog.close()
        assert read_tlog(tmp_path / "t.tlog") == []
    finally:
        links.close()


# --- the lockstep step whose reply is read later -------------------------------------------------------
class _DroppingRelay(threading.Thread):
    """A UDP relay between a control client and a real agent-sim control port that drops the first reply
    to request `drop_id` (so the client must re-send it), counting the step requests that pass."""

    def __init__(self, sim_port: int, drop_id: int):
        super().__init__(daemon=True)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.05)
        self.port = self.sock.getsockname()[1]
        self.sim = ("127.0.0.1", sim_port)
        self.drop_id, self.dropped, self.step_requests = drop_id, 0, 0
        self.client: tuple[str, int] | None = None
        self.stop = threading.Event()

    def run(self) -> None:
        while not self.stop.is_set():
            try:
                data, addr = self.sock.recvfrom(65535)
            except TimeoutError:
                continue
            if addr != self.sim:
                self.client = addr
                self.step_requests += json.loads(data)["op"] == "step"
                self.sock.sendto(data, self.sim)
            elif self.client is not None:
                if json.loads(data)["id"] == self.drop_id and not self.dropped:
                    self.dropped += 1
                    continue
                self.sock.sendto(data, self.client)


def test_a_step_begun_is_read_later_and_never_executed_twice():
    with SimProcess(1, lockstep=True) as sim:
        relay = _DroppingRelay(sim.control_port, drop_id=3)  # 1: ping, 2: the first step, 3: the second
        relay.start()
        client = SimControlClient(relay.port, timeout=5.0, token=sim.token)
        try:
            clock = LockstepClock(client)
            t0 = clock.now()
            clock.begin_until(t0 + 0.05)
            assert clock.now() == t0  # the time before the advance, until its reply is read
            clock.finish()
            assert clock.now() == pytest.approx(t0 + 0.05)
            clock.begin_until(t0 + 0.10)
            clock.wait_until(t0 + 0.10)  # reads the reply, re-sent (same id) after the lost one
            assert relay.dropped == 1 and relay.step_requests == 3  # the first step, the second one twice
            assert sim.ctl.ping()["t"] == pytest.approx(t0 + 0.10)  # the simulator stepped it once
            clock.begin_until(t0 + 0.10)  # nothing to advance
            clock.finish()
            clock.wait(0.05)
            assert clock.now() == pytest.approx(t0 + 0.15) == sim.ctl.ping()["t"]
        finally:
            relay.stop.set()
            client.close()
            relay.join(timeout=2)
