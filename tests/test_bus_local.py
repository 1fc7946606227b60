"""The run's bus (gcs.run.bus.Bus) on a real zenoh router: what a session puts reaches its own subscribers
at once, in the putting thread, decoded once and held to the same checks as a sample from the network,
and reaches every other session over zenoh exactly once; samples from other sessions still arrive."""

from __future__ import annotations

import threading
import time

import zenoh

from gcs.run.bus import Bus, open_config
from protocol.payloads import AgentState, decode_agent_state, encode
from protocol.zenoh_keys import agent_state_key
from tests.simtools.ports import free_tcp_port

NAME = "m"


def _state(j: int, t: float = 0.5, payload_id: int | None = None) -> bytes:
    return encode(AgentState(j if payload_id is None else payload_id, t, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0), 4.0))


def _wait(pred, timeout: float = 10.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


def test_own_puts_are_delivered_at_once_checked_and_decoded_once():
    events: list[tuple] = []
    port = free_tcp_port()
    with Bus(open_config("router", listen=[f"tcp/127.0.0.1:{port}"]), lambda *a, **k: events.append(a)) as bus:
        got_a: list[tuple[AgentState, str]] = []
        got_b: list[AgentState] = []
        bus.subscribe(agent_state_key(NAME, "*"), decode_agent_state,
                      lambda s: got_a.append((s, threading.current_thread().name)), ids=[0, 1])
        bus.subscribe(agent_state_key(NAME, "*"), decode_agent_state, got_b.append, ids=[0, 1])
        bus.put(agent_state_key(NAME, 1), _state(1))
        # Before put returned, in this thread, to both subscribers, the same decoded object.
        assert len(got_a) == 1 and len(got_b) == 1
        assert got_a[0][1] == threading.current_thread().name
        assert got_a[0][0] is got_b[0] and got_b[0].id == 1 and got_b[0].t == 0.5
        # The same checks as a sample from the network: an id no agent has, a payload id not the key's,
        # a malformed payload: none reaches a handler, each is counted and reported.
        bus.put(agent_state_key(NAME, 7), _state(7))
        bus.put(agent_state_key(NAME, 0), _state(0, payload_id=1))
        bus.put(agent_state_key(NAME, 0), b"\xff not json")
        assert len(got_a) == 1 and len(got_b) == 1
        assert bus.unknown == 2  # once per subscriber
        assert bus.bad == 4
        kinds = [e[0] for e in events]
        assert kinds.count("bad_payload") == 4
        time.sleep(0.3)  # nothing comes back through zenoh: delivered once
        assert len(got_a) == 1 and len(got_b) == 1


def test_own_puts_reach_other_sessions_and_theirs_reach_us():
    port = free_tcp_port()
    with Bus(open_config("router", listen=[f"tcp/127.0.0.1:{port}"]), lambda *a, **k: None) as bus:
        mine: list[AgentState] = []
        bus.subscribe(agent_state_key(NAME, "*"), decode_agent_state, mine.append, ids=[0, 1])
        other = zenoh.open(open_config("client", connect=[f"tcp/127.0.0.1:{port}"]))
        try:
            theirs: list[bytes] = []
            sub = other.declare_subscriber(agent_state_key(NAME, "*"), lambda s: theirs.append(s.payload.to_bytes()))
            time.sleep(0.5)  # the subscription reaches the router
            for k in range(20):
                bus.put(agent_state_key(NAME, 1), _state(1, t=k * 0.05))
            assert _wait(lambda: len(theirs) == 20)
            time.sleep(0.3)
            assert len(theirs) == 20 and theirs[0] == _state(1, t=0.0)  # every one, once, as put
            assert len(mine) == 20
            other.put(agent_state_key(NAME, 0), _state(0, t=9.0))
            assert _wait(lambda: any(s.id == 0 and s.t == 9.0 for s in mine))
            sub.undeclare()
        finally:
            other.close()
