"""The supervisor's safety layer without processes: the envelope's pure functions, the time-sane stores
(TimedSamples, StepGate), the command inbox's rules, the rate-limited event writer, and the bus's key and
id checks on a real zenoh session."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest

from gcs.core.controller import Limits
from gcs.run.agent import StepGate
from gcs.run.bus import Bus, TimedSamples, open_config
from gcs.run.envelope import BRAKE_GAIN, Envelope, check_state, clamp_command, fence_distance
from gcs.run.events import RunEvents
from gcs.run.step import CommandInbox
from protocol.exchange import AgentCommand, encode_exchange
from protocol.payloads import AgentState, encode
from protocol.zenoh_keys import agent_command_key, alive_key
from tests.simtools.ports import free_tcp_port

SQUARE = np.array([[-6.0, -6.0], [6.0, -6.0], [6.0, 6.0], [-6.0, 6.0]])
LIMITS = Limits(speed=1.0, climb=0.5, zoom_rate=2.0, z_min=1.5, z_max=8.0, focal_min=2.8, focal_max=12.0)
ENV = Envelope.of(LIMITS, SQUARE, margin=0.5, dt=0.05)


# --- the envelope -------------------------------------------------------------------------------------
def test_commands_within_the_limits_pass_unchanged():
    out = clamp_command([0.6, -0.7, 0.3, 1.5], 4.0, ENV, position=[0.0, 0.0, 3.0])
    assert out.notes == ()
    assert np.allclose(out.u, [0.6, -0.7, 0.3, 1.5]) and out.focal == pytest.approx(4.0 + 1.5 * 0.05)


def test_speed_climb_and_zoom_rate_are_clamped_with_a_note():
    out = clamp_command([50.0, 0.0, -3.0, 40.0], 4.0, ENV)
    assert np.hypot(*out.velocity[:2]) == pytest.approx(1.0) and out.velocity[0] == pytest.approx(1.0)
    assert out.velocity[2] == pytest.approx(-0.5) and out.zoom_rate == pytest.approx(2.0)
    assert out.focal == pytest.approx(4.1)
    assert len(out.notes) == 3 and "speed" in out.notes[0]
    # The direction survives the clamp.
    out = clamp_command([30.0, -40.0, 0.0, 0.0], 4.0, ENV)
    assert np.allclose(out.velocity[:2], [0.6, -0.8])


def test_noise_at_the_limit_is_clamped_silently():
    out = clamp_command([1.0 + 1e-9, 0.0, 0.5 + 1e-9, 2.0], 4.0, ENV)
    assert out.notes == () and np.hypot(*out.velocity[:2]) <= 1.0 and out.velocity[2] <= 0.5


def test_focal_range_is_a_hard_limit():
    out = clamp_command([0, 0, 0, 2.0], 11.95, ENV)
    assert out.focal == pytest.approx(12.0) and out.zoom_rate == pytest.approx(1.0)
    out = clamp_command([0, 0, 0, -2.0], 2.8, ENV)
    assert out.focal == pytest.approx(2.8) and out.zoom_rate == pytest.approx(0.0)


@pytest.mark.parametrize("bad", [[np.nan, 0, 0, 0], [0, np.inf, 0, 0], [0, 0, 0, -np.inf], [0, 0, 0]])
def test_non_finite_or_malformed_commands_are_refused(bad):
    assert clamp_command(bad, 4.0, ENV) is None
    assert clamp_command([0, 0, 0, 0], float("nan"), ENV) is None


def test_the_brake_stops_descent_at_z_min_and_climb_at_z_max():
    out = clamp_command([0, 0, -0.5, 0], 4.0, ENV, position=[0, 0, 1.5])
    assert out.velocity[2] == 0.0 and "descent" in out.notes[0]
    out = clamp_command([0, 0, -0.5, 0], 4.0, ENV, position=[0, 0, 1.55])
    assert out.velocity[2] == pytest.approx(-BRAKE_GAIN * 0.05)
    out = clamp_command([0, 0, 0.5, 0], 4.0, ENV, position=[0, 0, 9.0])
    assert out.velocity[2] == 0.0
    # Back into the range is never braked.
    assert clamp_command([0, 0, 0.5, 0], 4.0, ENV, position=[0, 0, 1.0]).velocity[2] == 0.5
    assert clamp_command([0, 0, -0.5, 0], 4.0, ENV, position=[0, 0, 9.0]).velocity[2] == -0.5


def test_the_brake_stops_outward_motion_at_the_geofence():
    out = clamp_command([-1.0, 0, 0, 0], 4.0, ENV, position=[-6.0, 0, 3])
    assert np.allclose(out.velocity, 0) and out.notes
    # Along the fence is fine, inward is fine.
    out = clamp_command([0, 1.0, 0, 0], 4.0, ENV, position=[-6.0, 0, 3])
    assert np.allclose(out.velocity, [0, 1, 0]) and out.notes == ()
    assert np.allclose(clamp_command([1.0, 0, 0, 0], 4.0, ENV, position=[-7.0, 0, 3]).velocity, [1, 0, 0])
    # In a corner, both outward components go.
    out = clamp_command([0.7, 0.7, 0, 0], 4.0, ENV, position=[6.0, 6.0, 3])
    assert np.allclose(out.velocity[:2], 0)
    # Close to the fence the outward speed is limited to BRAKE_GAIN x the distance left.
    out = clamp_command([1.0, 0, 0, 0], 4.0, ENV, position=[5.9, 0, 3])
    assert out.velocity[0] == pytest.approx(BRAKE_GAIN * 0.1)


def test_braked_names_the_brake_and_only_the_brake():
    """`braked` is the brake's own notes (what the supervisor reports as `envelope_brake`), never the speed
    or zoom clamps': a 50 m/s command far from the fence is clamped, not braked; at the fence it is both."""
    far = clamp_command([-50.0, 0, 0, 0], 4.0, ENV, position=[0.0, 0, 3])
    assert far.notes and far.braked == ()
    near = clamp_command([-50.0, 0, 0, 0], 4.0, ENV, position=[-5.9, 0, 3])
    assert len(near.notes) == 2 and near.braked == near.notes[1:] and "geofence" in near.braked[0]
    assert near.velocity[0] == pytest.approx(-BRAKE_GAIN * 0.1)
    low = clamp_command([0, 0, -0.5, 0], 4.0, ENV, position=[0, 0, 1.5])
    assert low.braked == low.notes and "descent" in low.braked[0]
    assert clamp_command([-50.0, 0, 0, 0], 4.0, ENV).braked == ()  # no position: no brake


def test_a_correct_controller_is_never_braked():
    """The QP's own barriers (limits_gain 1/s) keep the outward velocity below 1/s x the distance left;
    the brake allows BRAKE_GAIN/s."""
    rng = np.random.default_rng(1)
    for _ in range(500):
        p = np.array([rng.uniform(-6, 6), rng.uniform(-6, 6), rng.uniform(1.5, 8.0)])
        room = min(6 - abs(p[0]), 6 - abs(p[1]))
        v = rng.uniform(-1, 1, 3) * np.array([1, 1, 0.5]) / np.sqrt(2)
        v[:2] *= min(1.0, room / max(1e-9, np.abs(v[:2]).max()))
        v[2] = np.clip(v[2], -(p[2] - 1.5), 8.0 - p[2])
        assert clamp_command([*v, 0.0], 4.0, ENV, position=p).notes == (), (p, v)


def test_fence_distance_is_signed_and_exact_at_corners():
    assert fence_distance([0, 0], SQUARE) == pytest.approx(6.0)
    assert fence_distance([5.5, 0], SQUARE) == pytest.approx(0.5)
    assert fence_distance([7.0, 0], SQUARE) == pytest.approx(-1.0)
    assert fence_distance([7.0, 7.0], SQUARE) == pytest.approx(-np.sqrt(2))
    assert fence_distance([7.0, 7.0], SQUARE[::-1]) == pytest.approx(-np.sqrt(2))  # clockwise too


def test_check_state_with_the_margin():
    assert check_state([0, 0, 3], ENV) is None
    assert check_state([0, 0, 1.1], ENV) is None  # within the margin
    assert "below z_min" in check_state([0, 0, 0.9], ENV)
    assert "above z_max" in check_state([0, 0, 8.6], ENV)
    assert check_state([6.4, 0, 3], ENV) is None
    assert "geofence" in check_state([6.6, 0, 3], ENV)
    assert "finite" in check_state([0, np.nan, 3], ENV)


# --- time-sane stores ------------------------------------------------------------------------------------
def _st(j, t, z=3.0, active=True):
    return AgentState(j, t, (0.0, 0.0, z), (0.0, 0.0, 0.0), 4.0, active)


def test_one_sample_stamped_in_the_future_never_hides_the_good_ones():
    store = TimedSamples(depth=8)
    store.add(_st(0, 1e9, z=20.0))
    for k in range(20):
        store.add(_st(0, k * 0.05))
        assert store.exact(0, k * 0.05).position[2] == 3.0
        assert store.pick(0, k * 0.05, 0.25).t == pytest.approx(k * 0.05)
    assert store.pick(0, 5.0, 0.25) is None  # nothing fresh: not the one stamped 1e9


def test_pick_prefers_the_step_then_the_newest_fresh_before_it():
    store = TimedSamples()
    for t in (0.0, 0.05, 0.10, 0.20):
        store.add(_st(1, t))
    assert store.pick(1, 0.10, 0.25).t == pytest.approx(0.10)
    assert store.pick(1, 0.15, 0.25).t == pytest.approx(0.10)  # never the later 0.20
    assert store.pick(1, 0.60, 0.25) is None and store.newest_before(1, 0.60).t == pytest.approx(0.20)
    seq = store.seq
    store.add(_st(1, 0.25))
    assert [x.t for _, x in store.since(1, seq)] == [0.25]


def test_step_gate_refuses_jumps_but_resynchronises_on_a_confirmed_one():
    g = StepGate(jump=0.5)
    assert g.offer(0.0) and g.offer(0.05)
    assert not g.offer(1e9) and g.offer(0.10)  # a lone forged stamp changes nothing
    assert not g.offer(0.10)  # a repeat is not a new step
    assert not g.offer(-50.0) and g.offer(0.15)
    assert not g.offer(30.0) and g.offer(30.05) and g.t == pytest.approx(30.05)  # a late start, confirmed
    g2 = StepGate(jump=0.5)
    assert not g2.offer(12.0) and g2.offer(12.05)  # joined mid-mission


# --- the command inbox -----------------------------------------------------------------------------------
def _cmd(j, t, u=(0.0, 0.0, 0.0, 0.0)):
    return AgentCommand(j, t, tuple(u), (0.0,) * 4, (0.0,) * 4, None, "solved")


def test_the_inbox_takes_exactly_the_current_step_once_per_agent():
    # On the run's real zenoh bus (a router in this process): this session's own puts reach the inbox at
    # once, in this thread, through the same key and payload checks as a sample from the network.
    ev = RunEvents(say=lambda s: None)
    port = free_tcp_port()
    with Bus(open_config("router", listen=[f"tcp/127.0.0.1:{port}"]), ev) as bus:
        inbox = CommandInbox(bus, "m", ev, ids=[0, 1, 2])

        def put(c, key_id=None):
            bus.put(agent_command_key("m", c.id if key_id is None else key_id), encode_exchange(c))

        put(_cmd(7, 1.0))  # no agent of the mission: dropped by the bus, never the inbox's
        put(_cmd(1, 1.0), key_id=2)  # a payload id not its key's: dropped too
        assert bus.unknown == 1 and bus.bad == 1
        put(_cmd(0, 0.5))  # before any step is open
        inbox.open_step(1.0)
        put(_cmd(0, 1e9, (50.0, 0, 0, 0)))  # future
        put(_cmd(0, 0.95))  # late
        put(_cmd(0, 1.0, (0.1, 0, 0, 0)))
        put(_cmd(0, 1.0, (50.0, 0, 0, 0)))  # a second one for the same step
        put(_cmd(1, 1.0))
        got = inbox.collect({0, 1}, 1.0, timeout=0.5)
        assert set(got) == {0, 1} and got[0].u[0] == 0.1
        assert inbox.refused == 4
        inbox.open_step(1.05)
        assert inbox.collect({0}, 1.05, timeout=0.05) == {}  # nothing carried over
        # Liveliness tokens of ids that are no agents of the mission are ignored; a token undeclared is gone.
        seven, one = bus.token(alive_key("m", 7)), bus.token(alive_key("m", 1))
        end = time.monotonic() + 10.0
        while inbox.alive != {1} and time.monotonic() < end:
            time.sleep(0.01)
        assert inbox.alive == {1}
        one.undeclare()
        while inbox.alive and time.monotonic() < end:
            time.sleep(0.01)
        assert inbox.alive == set()
        seven.undeclare()
    ev.close()
    kinds = [e["kind"] for e in ev.seen]
    assert kinds.count("command_refused") == 2 and "late_command" in kinds and "duplicate_command" in kinds
    assert "unknown_agent" in kinds and "bad_payload" in kinds


# --- events -------------------------------------------------------------------------------------------
def test_events_are_rate_limited_per_kind_and_counted():
    said = []
    ev = RunEvents(say=said.append, burst=5, rate=1.0)
    for k in range(3000):
        ev("bad_payload", f"junk {k}", key=f"coverage/m/agent/{k}/state")
    ev("vehicle_lost", "agent 0 inactive")  # the run's own life is never held back
    ev.close()
    kinds = [e["kind"] for e in ev.seen]
    assert 5 <= kinds.count("bad_payload") <= 8 and kinds.count("vehicle_lost") == 1
    sup = [e for e in ev.seen if e["kind"] == "suppressed"]
    assert len(sup) == 1 and sup[0]["held_kind"] == "bad_payload"
    assert sup[0]["count"] + kinds.count("bad_payload") == 3000
    assert any("vehicle_lost" in s for s in said)


def test_events_do_not_block_the_caller():
    """The caller only queues: a console that cannot print at all (held shut here) does not block the
    thread that raises; were it to, the 50 calls below would never return (the test's timeout)."""
    gate, printed = threading.Event(), []
    ev = RunEvents(say=lambda s: (gate.wait(), printed.append(s)), burst=50)
    for k in range(50):
        ev("bad_payload", f"x {k}")  # a kind the console prints
    assert len(printed) == 0  # all 50 raised while the console printed nothing
    gate.set()
    ev.close()
    assert len(ev.seen) == 50 and len(printed) == 50


# --- the bus on a real zenoh session ---------------------------------------------------------------------
def test_the_bus_drops_unknown_ids_undecoded_and_id_key_mismatches():
    import socket

    from gcs.run.bus import Bus, open_config
    from protocol.ports import free_port
    from protocol.zenoh_keys import agent_command_key, agent_state_key

    got, ev = [], RunEvents(say=lambda s: None)
    port = free_port(socket.SOCK_STREAM)
    done = threading.Event()
    from protocol.exchange import decode_agent_command

    with Bus(open_config("peer", listen=[f"tcp/127.0.0.1:{port}"]), ev) as bus:
        def on_cmd(c):
            got.append(c)
            if c.id == 2:
                done.set()

        bus.subscribe(agent_command_key("m"), decode_agent_command, on_cmd, ids=[0, 1, 2])
        bus.put(agent_command_key("m", 2999), b"junk")  # unknown id: never decoded
        bus.put(agent_command_key("m", 2), encode_exchange(_cmd(0, 1.0)))  # payload id 0 on agent 2's key
        bus.put(agent_command_key("m", 1), b"{not json")
        bus.put(agent_state_key("m", 1), encode(_st(1, 1.0)))  # another key expression
        bus.put(agent_command_key("m", 2), encode_exchange(_cmd(2, 1.0)))
        assert done.wait(5.0)
        assert [c.id for c in got] == [2]
        assert bus.unknown == 1 and bus.bad == 2
    ev.close()
    kinds = [e["kind"] for e in ev.seen]
    assert kinds.count("unknown_agent") == 1 and kinds.count("bad_payload") == 2
    assert any("payload id 0 on the key of agent 2" in e["message"] for e in ev.seen)


def test_the_in_process_inbox_judges_samples_heard_before_the_first_step():
    """`gcs run`'s inbox knows the first step (t = 0) before it is computed: a state stamped 1e9 heard
    between the mission's start and the first step is refused with an event, where `gcs agent`'s inbox
    (start unknown: it may join a mission under way) keeps it, and only picks by time."""
    import socket

    from gcs.run.agent import Inbox
    from gcs.run.bus import Bus, open_config
    from protocol.ports import free_port
    from protocol.zenoh_keys import agent_state_key

    ev = RunEvents(say=lambda s: None)
    port = free_port(socket.SOCK_STREAM)
    with Bus(open_config("peer", listen=[f"tcp/127.0.0.1:{port}"]), ev) as bus:
        run = Inbox(bus, "m", [0, 1], events=ev, future_tolerance=0.5, start=0.0)
        joiner = Inbox(bus, "m", [0, 1], future_tolerance=0.5)
        for x in (_st(0, 1e9, z=8.0), _st(0, 0.4), _st(0, 0.6), _st(1, 0.0)):
            bus.put(agent_state_key("m", x.id), encode(x))

        def heard(inbox, n):
            with inbox.cond:
                return inbox.cond.wait_for(lambda: len(inbox.states.since(0, 0)) + len(inbox.states.since(1, 0))
                                           + inbox.refused >= n, timeout=5.0)

        assert heard(run, 4) and heard(joiner, 4)
        with run.cond:
            assert run.refused == 2 and [x.t for _, x in run.states.since(0, 0)] == [0.4]
        with joiner.cond:
            assert joiner.refused == 0 and [x.t for _, x in joiner.states.since(0, 0)] == [1e9, 0.4, 0.6]
            assert joiner.states.pick(0, 0.5, 0.25).t == 0.4  # the forged stamp is never a step's sample
    ev.close()
    refused = [e for e in ev.seen if e["kind"] == "future_state"]
    assert sorted(e["stamp"] for e in refused) == [0.6, 1e9] and all(e["agent"] == 0 for e in refused)


# --- the supervisor's watch of one vehicle ------------------------------------------------------------------
class _Vehicle:
    """What ControlStep._verdict reads of a link's Vehicle."""

    def __init__(self, agent_id: int = 0):
        from gcs.run.link import Telemetry
        from protocol.px4 import Px4Mode

        self.tel = Telemetry(armed=True, mode=Px4Mode.OFFBOARD, custom_mode=0, local_seq=0, local_t=0.0,
                             heartbeat_t=0.0)  # the link's own record: every field the watch may read
        self.pos, self.vel = np.array([5.0 * agent_id, 0.0, 3.0]), np.zeros(3)  # apart: no separation hold
        self.agent_id = agent_id

    def heartbeat_age(self, now):
        return now - self.tel.heartbeat_t

    def world(self):
        return self.pos, self.vel

    def position(self, t):
        self.tel.local_seq += 1
        self.tel.local_t = t


_BUSES: list = []


@pytest.fixture(autouse=True)
def _close_buses():
    yield
    while _BUSES:
        _BUSES.pop().close()


def _watcher(**settings):
    """A ControlStep built by its constructor for the paper mission (its limits and square are LIMITS and
    SQUARE: its envelope is ENV) on the run's real zenoh bus, with no controllers; and agent 0's watch."""
    from gcs import load_mission
    from gcs.run.events import RunSummary
    from gcs.run.settings import RunSettings
    from gcs.run.step import ControlStep

    m = load_mission(Path(__file__).resolve().parents[1] / "missions" / "paper.toml")
    ev = RunEvents(say=lambda s: None)
    bus = Bus(open_config("router", listen=[f"tcp/127.0.0.1:{free_tcp_port()}"]), ev)
    _BUSES.append(bus)
    vehicles = [_Vehicle(int(j)) for j in m.ids]
    cs = ControlStep(m, cfg=m.controller_config(), settings=RunSettings(**settings), vehicles=vehicles, bus=bus,
                     controllers=[], inbox=CommandInbox(bus, m.name, ev, ids=m.ids),
                     focal={int(j): 4.0 for j in m.ids}, events=ev, writer=None, summary=RunSummary(m.name, 0, ""),
                     wait=0.0)
    assert (cs.env.limits, cs.env.margin, cs.env.dt) == (ENV.limits, ENV.margin, ENV.dt) and not cs.shadow
    np.testing.assert_array_equal(cs.env.polygon, ENV.polygon)
    w = cs.watch[int(m.ids[0])]
    assert (w.window, w.lag) == (20, 6)  # tracking_window 1 s and TRACKING_LAG 0.3 s at dt 0.05 s
    return cs, w


def _fly(cs, w, v, t0, t1, *, positions=True, heartbeats=(), sent=(0.0, 0.0, 0.0), dt=0.05):
    """Checks every dt from t0 to t1; the first verdict, or None."""
    for k in range(int(round((t1 - t0) / dt)) + 1):
        t = t0 + k * dt
        if positions:
            v.position(t)
        if any(abs(t - h) < dt / 2 for h in heartbeats):
            v.tel.heartbeat_t = t
        verdict = cs._verdict(v, w, t)
        if verdict is not None:
            return t, verdict
        w.sent.append(np.asarray(sent, dtype=float))
        w.last_setpoint = t
    return None


def test_the_watch_sees_a_stopped_position_stream_but_not_a_stall():
    cs, w = _watcher()
    v = cs.vehicles[0]  # the watched one of the team (the others are 5 m apart: no separation hold)
    assert _fly(cs, w, v, 0.0, 1.0, heartbeats=(0.0, 1.0)) is None
    # A stall of 1.5 s (vehicle and link): the first message after it is a HEARTBEAT, a position next tick.
    assert _fly(cs, w, v, 2.5, 2.5, positions=False, heartbeats=(2.5,)) is None
    assert _fly(cs, w, v, 2.55, 4.0, heartbeats=(3.5,)) is None
    # The position stream switched off while the HEARTBEATs go on: marked after position_timeout.
    t, (reason, msg) = _fly(cs, w, v, 4.05, 8.0, positions=False, heartbeats=(4.5, 5.5, 6.5))
    assert reason == "stale" and "LOCAL_POSITION_NED" in msg and 5.0 <= t <= 5.1


def test_the_watch_tells_disarm_takeover_failsafe_and_not_following():
    from protocol.px4 import Px4Mode

    cs, w = _watcher()
    v = cs.vehicles[0]  # the watched one of the team (the others are 5 m apart: no separation hold)
    assert _fly(cs, w, v, 0.0, 2.0, heartbeats=(0.0, 1.0, 2.0)) is None  # following (at rest, setpoints 0)
    v.vel = np.array([1.2, 0.0, 0.0])  # pushed by someone else's setpoints
    t, (reason, _) = _fly(cs, w, v, 2.05, 5.0, heartbeats=(3.0, 4.0))
    assert reason == "not_following" and t < 3.2
    cs, w = _watcher()
    v = cs.vehicles[0]  # the watched one of the team (the others are 5 m apart: no separation hold)
    _fly(cs, w, v, 0.0, 1.0)
    v.tel.mode = Px4Mode.POSCTL
    assert cs._verdict(v, w, 1.05)[0] == "taken_over"  # our setpoints were streaming
    assert cs._verdict(v, w, 1.05 + 1.0)[0] == "failsafe"  # a second after our last one: its offboard loss
    v.tel.mode, v.tel.armed = Px4Mode.OFFBOARD, False
    assert cs._verdict(v, w, 1.1)[0] == "disarmed"
    v.tel.armed, v.pos = True, np.array([0.0, 0.0, 0.8])
    v.position(1.1)
    assert cs._verdict(v, w, 1.1)[0] == "envelope"
    assert cs._verdict(v, w, 9.0)[0] == "link"  # no HEARTBEAT for link_timeout
