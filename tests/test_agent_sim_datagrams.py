"""How agent-sim's frames travel in UDP datagrams. In lockstep a step's frames to one destination go out
together, in as few datagrams as 1472 bytes each allow, whole frames only; in real time every frame is its
own datagram, as PX4 sends them (`--coalesce` / `--no-coalesce` choose). Either way a plain pymavlink parser
reads every frame: valid MAVLink 2 (CRC, and the signature when signing is on), per-component sequence
numbers without a gap, nothing left over at the end of a datagram. Real processes, raw sockets as clients."""

from __future__ import annotations

import socket
import time
from collections import Counter

import pytest
from pymavlink.dialects.v20 import common as m

from protocol.mavlink import install_signing
from tests.simtools.mav import frame as _frame
from tests.simtools.mav import packer, split_frames
from tests.simtools.process import SimProcess

DATAGRAM_MAX = 1472  # agent_sim.link.DATAGRAM_MAX: an Ethernet MTU less the IPv4 and UDP headers
KEY = bytes(range(7, 39))
LPOS = m.MAVLINK_MSG_ID_LOCAL_POSITION_NED


class Client:
    """A raw UDP socket on a vehicle's client port: what arrives, datagram by datagram."""

    def __init__(self, port: int, vehicle_port: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
        self.sock.bind(("127.0.0.1", port))
        self.sock.setblocking(False)
        self.dest = ("127.0.0.1", vehicle_port)
        self.datagrams: list[bytes] = []

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, self.dest)

    def read(self) -> None:
        while True:
            try:
                self.datagrams.append(self.sock.recv(65535))
            except BlockingIOError:
                return

    def close(self) -> None:
        self.sock.close()


def _parse(datagrams: list[bytes], key: bytes | None = None) -> list:
    """Every frame of every datagram through one strict pymavlink parser (a bad CRC or signature raises); each
    datagram must end on a frame boundary."""
    parser = m.MAVLink(None)
    if key is not None:
        install_signing(parser, key, 0, sign_outgoing=False)  # unsigned or wrongly signed frames rejected
    out = []
    for d in datagrams:
        msgs = parser.parse_buffer(d) or []
        assert all(x.get_type() != "BAD_DATA" for x in msgs), msgs
        assert parser.buf_len() == 0, "a datagram ended inside a frame"
        assert sum(len(x.get_msgbuf()) for x in msgs) == len(d)
        out += msgs
    return out


def _sequences_in_order(msgs: list) -> None:
    last: dict[tuple[int, int], int] = {}
    for x in msgs:
        key = (x.get_srcSystem(), x.get_srcComponent())
        if key in last:
            assert x.get_seq() == (last[key] + 1) % 256, (key, last[key], x.get_seq())
        last[key] = x.get_seq()


def _lpos_50hz(cli: Client, P, sysid: int) -> None:
    cli.send(_frame(P, P.command_long_encode(sysid, 1, 511, 0, LPOS, 20000, 0, 0, 0, 0, 0)))


@pytest.mark.parametrize("signed", [False, True], ids=["unsigned", "signed"])
def test_lockstep_sends_a_steps_frames_together_and_every_frame_is_valid(signed):
    key = KEY if signed else None
    with SimProcess(2, lockstep=True, signing_key=key) as sim:
        assert sim.ready["coalesce"] is True
        P = packer(255, 190, signing_key=key)
        clients = [Client(sim.base_port + i, sim.ready["local_ports"][i]) for i in range(2)]
        for i, c in enumerate(clients):
            _lpos_50hz(c, P, i + 1)
        steps = 60
        for _ in range(steps):
            sim.ctl.step(0.05)
            for c in clients:
                c.read()
        t = sim.ctl.ping()["t"]
        for i, c in enumerate(clients):
            msgs = _parse(c.datagrams, key)
            assert {x.get_srcSystem() for x in msgs} == {i + 1}
            if signed:
                assert all(x.get_signed() for x in msgs)
            _sequences_in_order(msgs)
            per = [len(split_frames(d)) for d in c.datagrams]
            assert max(len(d) for d in c.datagrams) <= DATAGRAM_MAX
            # One datagram a step (and one for the ack of the interval command), several frames in each: LPOS
            # at 50 Hz alone is 2.5 frames per 0.05 s step.
            assert len(c.datagrams) <= steps + 2, len(c.datagrams)
            assert sum(per) == len(msgs) and min(per[2:]) >= 2, per
            lpos = [x for x in msgs if x.get_msgId() == LPOS]
            assert abs(len(lpos) - 50 * t) <= 2, (len(lpos), t)
            stamps = [x.time_boot_ms for x in lpos]
            assert stamps == sorted(stamps)
            assert any(x.get_type() == "COMMAND_ACK" and x.command == 511 and x.result == 0 for x in msgs)
        st = sim.ctl.status()["stats"]
        assert st["coalesce"] and st["datagrams"] < st["sent"] / 2, st
        for c in clients:
            c.close()


def test_a_long_step_is_cut_into_datagrams_of_whole_frames_within_the_budget():
    """A 1 s step while the parameter list streams (200 a second) holds several kilobytes: several datagrams,
    each at most DATAGRAM_MAX bytes, each ending on a frame boundary, the parameters all there once."""
    with SimProcess(1, lockstep=True) as sim:
        P = packer(255, 190)
        cli = Client(sim.base_port, sim.ready["local_ports"][0])
        _lpos_50hz(cli, P, 1)
        cli.send(_frame(P, P.param_request_list_encode(1, 1)))
        sim.ctl.step(1.0)
        cli.read()
        sizes = [len(d) for d in cli.datagrams]
        assert len(sizes) >= 3 and max(sizes) <= DATAGRAM_MAX, sizes
        # A datagram goes out before the end of the step only when the next frame (at most 280 bytes) would not
        # fit: all but the step's last are nearly full (the ack of the interval command, alone, aside).
        full = [len(d) for d in cli.datagrams[:-1] if len(split_frames(d)) > 1]
        assert len(full) >= 2 and min(full) > DATAGRAM_MAX - 280, sizes
        msgs = _parse(cli.datagrams)
        _sequences_in_order(msgs)
        params = [x for x in msgs if x.get_type() == "PARAM_VALUE"]
        assert params and sorted(x.param_index for x in params) == list(range(params[0].param_count))
        cli.close()


def test_a_wrong_key_fails_every_frame_of_a_coalesced_datagram():
    with SimProcess(1, lockstep=True, signing_key=KEY) as sim:
        P = packer(255, 190, signing_key=KEY)
        cli = Client(sim.base_port, sim.ready["local_ports"][0])
        _lpos_50hz(cli, P, 1)
        for _ in range(10):
            sim.ctl.step(0.05)
        cli.read()
        frames = [f for d in cli.datagrams for f in split_frames(d)]
        assert len(frames) > len(cli.datagrams) >= 5
        other = m.MAVLink(None)
        other.robust_parsing = True
        install_signing(other, bytes(32), 0, sign_outgoing=False)
        got = Counter(x.get_type() for f in frames for x in other.parse_buffer(f) or [])
        assert got == Counter({"BAD_DATA": len(frames)}), got
        right = m.MAVLink(None)
        install_signing(right, KEY, 0, sign_outgoing=False)
        assert [x.get_type() for f in frames for x in right.parse_buffer(f) or []].count("BAD_DATA") == 0
        cli.close()


@pytest.mark.parametrize(("lockstep", "extra", "together"), [
    (False, [], False),  # real time: one frame per datagram, as PX4
    (False, ["--coalesce"], True),  # real time, coalesced: a tick's frames together
    (True, ["--no-coalesce"], False),
], ids=["realtime", "realtime-coalesce", "lockstep-no-coalesce"])
def test_frames_per_datagram_follow_the_option(lockstep, extra, together):
    with SimProcess(1, lockstep=lockstep, extra=extra) as sim:
        assert sim.ready["coalesce"] is together
        P = packer(255, 190)
        cli = Client(sim.base_port, sim.ready["local_ports"][0])
        cli.send(_frame(P, P.heartbeat_encode(6, 8, 0, 0, 4)))
        cli.send(_frame(P, P.param_request_list_encode(1, 1)))  # 2 PARAM_VALUE a tick: ticks with 2+ frames
        end = time.monotonic() + 1.5
        while time.monotonic() < end:
            if lockstep:
                sim.ctl.step(0.05)
            else:
                time.sleep(0.05)
            cli.read()
        per = [len(split_frames(d)) for d in cli.datagrams]
        msgs = _parse(cli.datagrams)
        _sequences_in_order(msgs)
        assert len(per) >= 10 and any(x.get_type() == "PARAM_VALUE" for x in msgs)
        if together:
            assert max(per) >= 2, per
        else:
            assert set(per) == {1}, per
        cli.close()
