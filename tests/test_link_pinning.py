"""The supervisor's UDP links take frames only from their vehicle (issue 18): `gcs.run.link.UdpGuard`.

A `Links` on real loopback sockets, a genuine vehicle (system 1, signing with the team's key) and a
stranger on another address. Before the vehicle is heard, everything is parsed (the stranger's
unsigned frames are rejected one by one); once a valid frame of the vehicle has come, the link is
pinned to its address: the stranger's datagrams are dropped unparsed and counted (at most
STRANGER_READS_PER_POLL read a poll, the rest dropped by the kernel and counted from the socket's
SO_RXQ_OVFL), the vehicle's keep coming through whatever the stranger sends, and a vehicle silent for
RELEARN_AFTER s that turns up at a new address (restarted) is followed there. Also udpout links.
"""

from __future__ import annotations

import secrets
import socket

from gcs.run.link import RELEARN_AFTER, STRANGER_READS_PER_POLL, Links
from protocol.camera import LensRange
from protocol.geodesy import GeoOrigin
from protocol.px4 import Px4Mode
from tests.simtools.mav import Attacker, Events, frame, packer
from tests.simtools.ports import free_udp_ports


def _hb(p, armed: bool = True) -> bytes:
    return frame(p, p.heartbeat_encode(2, 12, 1 | (128 if armed else 0), Px4Mode.OFFBOARD.custom_mode, 4, 3))


def _links(url: str, key: bytes, ev) -> Links:
    return Links([(0, 1, url)], tlog=None, autopilot=1, camera=100, lens=LensRange(4.0, 12.0), origin=GeoOrigin(),
                 events=ev, signing_keys=[key])


def _settle(links: Links, t: float, polls: int = 20) -> None:
    for _ in range(polls):
        links.poll(t)


def test_a_udpin_link_is_pinned_to_its_vehicle_and_a_flood_is_dropped_unparsed():
    key = secrets.token_bytes(32)
    port = free_udp_ports(1)[0]
    url = f"udpin:127.0.0.1:{port}"
    ev = Events()
    links = _links(url, key, ev)
    vehicle, stranger = Attacker(port), Attacker(port)
    S = packer(1, 1, signing_key=key)
    U = packer(1, 1)  # the stranger claims to be system 1, unsigned
    try:
        g = links.guards[url]
        stranger.send(*[_hb(U, armed=False) for _ in range(10)])
        _settle(links, 0.0)
        assert g.peer is None and links.rejected == 10 and links.strangers == 0  # parsed, rejected
        vehicle.send(_hb(S))
        _settle(links, 0.0)
        assert g.peer == vehicle.sock.getsockname() and links.vehicles[0].tel.armed
        pinned = ev.kinds("mavlink_pinned")
        assert len(pinned) == 1 and pinned[0][2]["peer"] == f"127.0.0.1:{vehicle.sock.getsockname()[1]}"
        assert links.conns[url].clients == {vehicle.sock.getsockname()}  # the supervisor answers it only
        # A flood: 20,000 datagrams, far more than the socket's buffer holds, then the vehicle's heartbeat.
        flood = _hb(U, armed=False)
        for _ in range(20_000):
            stranger.send(flood)
        vehicle.send(_hb(S, armed=False))
        links.poll(1.0)
        assert g.strangers <= STRANGER_READS_PER_POLL  # a poll reads a bounded number of them, unparsed
        assert links.vehicles[0].tel.heartbeat_t == 1.0 and not links.vehicles[0].tel.armed  # the vehicle's came
        # One more: the kernel's count of what it dropped (the buffer full) comes with the next datagram.
        stranger.send(flood)
        _settle(links, 1.0)
        assert links.rejected == 10  # not one of the flood was parsed
        # every datagram of the flood counted: read, or dropped by the kernel with the buffer full
        assert links.strangers == 20_001 and g.strangers < 20_001, (g.strangers, g.overflow)
        links.close()  # the last count is reported
        last = ev.kinds("mavlink_strangers")[-1][2]
        assert last["count"] == 20_001 and last["read"] + last["overflow"] == 20_001, last
    finally:
        links.close()
        vehicle.close()
        stranger.close()


def test_a_vehicle_that_moves_to_a_new_address_is_followed_after_it_went_silent():
    key = secrets.token_bytes(32)
    port = free_udp_ports(1)[0]
    url = f"udpin:127.0.0.1:{port}"
    ev = Events()
    links = _links(url, key, ev)
    old, new = Attacker(port), Attacker(port)
    S = packer(1, 1, signing_key=key)
    try:
        g = links.guards[url]
        old.send(_hb(S))
        _settle(links, 0.0)
        assert g.peer == old.sock.getsockname()
        new.send(_hb(S, armed=False))  # the vehicle restarted on a new port (signed: it is the vehicle)
        _settle(links, 0.5)
        assert g.peer == old.sock.getsockname() and links.vehicles[0].tel.armed  # not yet: it was heard 0.5 s ago
        new.send(_hb(S, armed=False))
        _settle(links, RELEARN_AFTER + 0.1)
        assert g.peer == new.sock.getsockname() and not links.vehicles[0].tel.armed
        assert [e[2]["moved"] for e in ev.kinds("mavlink_pinned")] == [False, True]
    finally:
        links.close()
        old.close()
        new.close()


def test_a_udpout_link_is_pinned_too():
    key = secrets.token_bytes(32)
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    vehicle.settimeout(2.0)
    port = vehicle.getsockname()[1]
    url = f"udpout:127.0.0.1:{port}"
    ev = Events()
    links = _links(url, key, ev)
    S = packer(1, 1, signing_key=key)
    U = packer(1, 1)
    try:
        links.send_heartbeats(0.0, force=True)  # udpout speaks first
        _, ours = vehicle.recvfrom(65535)
        vehicle.sendto(_hb(S), ours)
        _settle(links, 0.0)
        g = links.guards[url]
        assert g.peer == ("127.0.0.1", port) and links.vehicles[0].tel.armed
        stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        stranger.bind(("127.0.0.1", 0))
        for _ in range(50):
            stranger.sendto(_hb(U, armed=False), ours)
        vehicle.sendto(_hb(S, armed=False), ours)
        _settle(links, 0.1)
        assert links.strangers == 50 and links.rejected == 0 and not links.vehicles[0].tel.armed
        stranger.close()
    finally:
        links.close()
        vehicle.close()
