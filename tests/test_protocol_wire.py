"""protocol.wire against pymavlink itself: the short way must be pymavlink's long way, byte for byte.

What is tested, and against what:

- `parse_datagram(parser, data)` against `parser.parse_buffer(data) or []` on a twin robust pymavlink parser
  (`common.MAVLink(None)`, configured identically): after every datagram the same messages (class, type,
  fields NaN-aware, header, buffer, CRC, signed flag, link id, payload, BAD_DATA reason and data, every
  instance attribute), the same parser state (byte, packet and error counters, the signing counters and
  timestamps, what is left in the buffer) and, with `install_signing`, the same `SignatureCheck` streams and
  timestamp and `signature_error`; the callback sees the same messages in the same order.
- `decode_frame(parser, data)` against `parser.decode(bytearray(data))` for whole MAVLink 2 frames: the same
  message, or the same MAVError message, and the same parser state.
- `encode(msg, mav)` / `frame(cls, payload_of(msg), mav)` against `msg.pack(mav2)` on an identical encoder:
  the same bytes, `mav.seq` not advanced, the signing timestamps equal afterwards.

The datagrams: every message class of the common dialect (random field values, all-zero payloads), unsigned
and signed, to receivers with and without a key; the signing cases (genuine, another key, replay, a stale
new stream, unsigned frames allowed or not); hostile bytes (bad CRC, flipped bits, unknown ids, bad incompat
flags, truncation, two frames, garbage, MAVLink 1, empty, torn datagrams); and a seeded fuzz of mutated
frames. The signing clock (`protocol.mavlink.signing_timestamp`) is fixed so that the runs are reproducible.
"""

from __future__ import annotations

import hashlib
import math
import random
import struct
from collections import Counter
from collections.abc import Callable
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink2

import protocol.mavlink as mavlink_proto
from protocol import wire
from protocol.mavlink import NEW_STREAM_WINDOW, UNSIGNED_ACCEPTED, install_signing
from protocol.wire import decode_frame, encode, frame, parse_datagram, payload_of

pytestmark = pytest.mark.fast

KEY = bytes(range(1, 33))
OTHER_KEY = bytes(range(101, 133))
NOW = 40_000_000_000_000  # [10 us] the receivers' (fixed) signing clock: early 2027 (48 bits on the wire)
LINK_ID = 7  # the receivers' own link id (they do not sign: sign_outgoing=False)

CLASSES = [mavlink2.mavlink_map[k] for k in sorted(mavlink2.mavlink_map)]
HEARTBEAT = mavlink2.MAVLink_heartbeat_message
ATTITUDE = mavlink2.MAVLink_attitude_message
STATUSTEXT = mavlink2.MAVLink_statustext_message

_INT_RANGES = {
    "uint8_t": (0, 0xFF), "int8_t": (-0x80, 0x7F), "uint16_t": (0, 0xFFFF), "int16_t": (-0x8000, 0x7FFF),
    "uint32_t": (0, 0xFFFF_FFFF), "int32_t": (-0x8000_0000, 0x7FFF_FFFF),
    "uint64_t": (0, 0xFFFF_FFFF_FFFF_FFFF), "int64_t": (-0x8000_0000_0000_0000, 0x7FFF_FFFF_FFFF_FFFF),
}


@pytest.fixture(autouse=True)
def fixed_clock(monkeypatch: pytest.MonkeyPatch) -> None:
    """The signing clock install_signing and SignatureCheck.verify read, fixed at NOW."""
    monkeypatch.setattr(mavlink_proto, "signing_timestamp", lambda now=None: NOW)


@pytest.fixture
def shortcuts(monkeypatch: pytest.MonkeyPatch) -> list[bytes]:
    """The datagrams parse_datagram decoded the short way (through decode_frame), in order."""
    taken: list[bytes] = []
    real = wire.decode_frame

    def counting(parser: Any, data: bytes | bytearray) -> Any:
        taken.append(bytes(data))
        return real(parser, data)

    monkeypatch.setattr(wire, "decode_frame", counting)
    return taken


# ----- random messages and frames --------------------------------------------------------------------------

def _rand_int(rng: random.Random, ctype: str) -> int:
    lo, hi = _INT_RANGES[ctype]
    r = rng.random()
    if r < 0.2:
        return 0
    if r < 0.3:
        return lo
    if r < 0.4:
        return hi
    return rng.randint(lo, hi)


def _rand_float(rng: random.Random, ctype: str) -> float:
    r = rng.random()
    if r < 0.2:
        return 0.0
    if r < 0.4:
        return rng.choice([-0.0, math.inf, -math.inf, math.nan, -math.nan, 1.0, -1.5])
    if r < 0.6:
        return rng.uniform(-1e4, 1e4)
    fmt = "<f" if ctype == "float" else "<d"  # any bit pattern: NaN payloads, denormals, huge values
    return struct.unpack(fmt, rng.randbytes(struct.calcsize(fmt)))[0]


def _rand_chars(rng: random.Random, n: int) -> bytes:
    size = rng.choice([0, n, rng.randint(0, n)])
    r = rng.random()
    if r < 0.7:
        return bytes(rng.randint(32, 126) for _ in range(size))  # printable ASCII
    if r < 0.9:
        return bytes(rng.randint(1, 255) for _ in range(size))
    return rng.randbytes(size)  # zeros inside too


def _rand_scalar(rng: random.Random, ctype: str, zero: bool) -> Any:
    if ctype in ("float", "double"):
        return 0.0 if zero else _rand_float(rng, ctype)
    return 0 if zero else _rand_int(rng, ctype)


def _rand_value(rng: random.Random, ctype: str, n: int, zero: bool) -> Any:
    if ctype == "char":
        return b"" if zero else _rand_chars(rng, n)
    return [_rand_scalar(rng, ctype, zero) for _ in range(n)] if n else _rand_scalar(rng, ctype, zero)


def random_message(cls: Any, rng: random.Random, zero: bool = False) -> Any:
    """An instance of `cls` with random field values of the right types (all zero if `zero`)."""
    types = dict(zip(cls.fieldnames, cls.fieldtypes, strict=True))  # fieldtypes: in fieldnames order
    lengths = dict(zip(cls.ordered_fieldnames, cls.array_lengths, strict=True))  # in wire order
    return cls(**{name: _rand_value(rng, types[name], lengths[name], zero) for name in cls.fieldnames})


def encoder(sysid: int = 1, compid: int = 1, seq: int = 0, key: bytes | None = None, link_id: int = 0,
            timestamp: int = NOW) -> Any:
    """A pymavlink encoder; signing with `key` on `link_id` from `timestamp` if a key is given."""
    enc = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    enc.seq = seq
    if key is not None:
        enc.signing.secret_key = key
        enc.signing.sign_outgoing = True
        enc.signing.link_id = link_id
        enc.signing.timestamp = timestamp
    return enc


def raw_frame(mid: int, payload: bytes, *, seq: int = 0, sysid: int = 1, compid: int = 1, compat: int = 0,
              incompat: int | None = None, mlen: int | None = None, crc_extra: int | None = None,
              key: bytes | None = None, link_id: int = 0, timestamp: int = NOW) -> bytes:
    """A MAVLink 2 frame built here (not by pymavlink's pack nor wire): any header, any payload, a right CRC
    (with the message's CRC_EXTRA unless told), signed with `key` if given."""
    if incompat is None:
        incompat = 1 if key is not None else 0
    if crc_extra is None:
        crc_extra = mavlink2.mavlink_map[mid].crc_extra if mid in mavlink2.mavlink_map else 0
    body = struct.pack("<BBBBBBBHB", 0xFD, len(payload) if mlen is None else mlen, incompat, compat, seq, sysid,
                       compid, mid & 0xFFFF, mid >> 16) + payload
    out = body + struct.pack("<H", mavlink2.x25crc(body[1:] + bytes((crc_extra,))).crc)
    if key is not None:
        out += struct.pack("<BQ", link_id, timestamp)[:7]
        out += hashlib.sha256(key + out).digest()[:6]
    return out


# ----- comparing what the twins return and hold -------------------------------------------------------------

def _norm(v: Any) -> Any:
    """A value made comparable with ==, NaN-aware (floats by bit pattern), types kept."""
    if isinstance(v, float):
        return ("float", struct.pack("<d", v).hex())
    if isinstance(v, (bytes, bytearray)):
        return (type(v).__name__, bytes(v).hex())
    if isinstance(v, (list, tuple)):
        return (type(v).__name__, [_norm(x) for x in v])
    if isinstance(v, dict):
        return {k: _norm(x) for k, x in v.items()}
    if isinstance(v, mavlink2.MAVLink_header):
        return ("header", _header(v))
    if v is None or isinstance(v, (bool, int, str)):
        return (type(v).__name__, v)
    raise TypeError(f"cannot compare a {type(v).__name__}")


def _header(h: Any) -> tuple[int, ...]:
    return (h.msgId, h.incompat_flags, h.compat_flags, h.mlen, h.seq, h.srcSystem, h.srcComponent)


def message_state(m: Any) -> dict[str, Any]:
    """All a message carries: what the brief names, then every instance attribute."""
    bad = m.get_type() == "BAD_DATA"
    return {
        "class": type(m).__name__,
        "type": m.get_type(),
        "dict": _norm(m.to_dict()),
        "header": _header(m.get_header()),
        "msgbuf": _norm(m.get_msgbuf()),
        "crc": m._crc,
        "signed": m._signed,
        "link_id": m._link_id,
        "payload": _norm(m._payload),
        "bad_data": (m.reason, _norm(m.data)) if bad else None,
        "vars": _norm(dict(vars(m))),
    }


def parser_state(p: Any, check: Any) -> dict[str, Any]:
    s = p.signing
    return {
        "bytes": p.total_bytes_received,
        "packets": p.total_packets_received,
        "errors": p.total_receive_errors,
        "signing": (s.sig_count, s.goodsig_count, s.badsig_count, s.unsigned_count, s.reject_count),
        "signing_timestamp": s.timestamp,
        "stream_timestamps": dict(s.stream_timestamps),
        "left": bytes(p.buf[p.buf_index:]),
        "buf_len": p.buf_len(),
        "buf": (len(p.buf), p.buf_index),
        "expected_length": p.expected_length,
        "have_prefix_error": p.have_prefix_error,
        "signature_error": getattr(p, "signature_error", None),
        "check": None if check is None else (dict(check.streams), check.timestamp),
    }


def receiver(robust: bool = True) -> Any:
    p = mavlink2.MAVLink(None)
    p.robust_parsing = robust
    return p


def signing_receiver(p: Any, key: bytes, accept_unsigned: frozenset[int]) -> Any:
    check = install_signing(p, key, LINK_ID, sign_outgoing=False, accept_unsigned=accept_unsigned)
    check.timestamp = p.signing.timestamp = NOW
    return check


def _record(msg: Any, seen: list[Any], *, tag: str) -> None:
    assert tag == "twin"
    seen.append(msg)


def _run(fn: Callable[[], list[Any]]) -> tuple[Any, ...]:
    try:
        return ("ok", fn())
    except Exception as exc:  # pymavlink raises a variety of errors on hostile input: the twin must too
        return ("raised", type(exc).__name__, str(exc))


class Twin:
    """Two receivers configured alike: A reads with pymavlink's parse_buffer, B with parse_datagram."""

    def __init__(self, *, key: bytes | None = None, accept_unsigned: frozenset[int] = UNSIGNED_ACCEPTED,
                 native_key: bytes | None = None, callback: bool = True, reset: bool = False,
                 robust: bool = True) -> None:
        self.a, self.b = receiver(robust), receiver(robust)
        self.checks: tuple[Any, Any] = (None, None)
        if key is not None:
            self.checks = (signing_receiver(self.a, key, accept_unsigned),
                           signing_receiver(self.b, key, accept_unsigned))
        if native_key is not None:  # pymavlink's own check_signature, no allow-unsigned callback
            for p in (self.a, self.b):
                p.signing.secret_key = native_key
                p.signing.timestamp = NOW
        self.seen: tuple[list[Any], list[Any]] = ([], [])
        self.callback = callback
        if callback:
            self.a.set_callback(_record, self.seen[0], tag="twin")
            self.b.set_callback(_record, self.seen[1], tag="twin")
        self.reset = reset  # as the supervisor: a datagram's leftover does not continue in the next

    def feed(self, data: bytes) -> list[Any]:
        """Both receivers read `data`; everything compared; pymavlink's messages returned."""
        ra = _run(lambda: self.a.parse_buffer(data) or [])
        rb = _run(lambda: parse_datagram(self.b, data))
        where = f"datagram {data.hex()}"
        if ra[0] == "raised" or rb[0] == "raised":
            assert ra == rb, where
            msgs_a: list[Any] = []
        else:
            msgs_a, msgs_b = ra[1], rb[1]
            assert isinstance(msgs_b, list), where
            assert [message_state(m) for m in msgs_b] == [message_state(m) for m in msgs_a], where
        assert parser_state(self.b, self.checks[1]) == parser_state(self.a, self.checks[0]), where
        seen_a, seen_b = self.seen
        assert [m.get_type() for m in seen_b] == [m.get_type() for m in seen_a], where
        if self.callback and ra[0] == "ok":
            assert [id(m) for m in seen_a] == [id(m) for m in msgs_a]  # the callback saw what was returned
            assert [id(m) for m in seen_b] == [id(m) for m in rb[1]], where
        seen_a.clear()
        seen_b.clear()
        if self.reset:
            for p in (self.a, self.b):
                p.buf, p.buf_index, p.expected_length = bytearray(), 0, 8
        return msgs_a


def same_decode(pa: Any, pb: Any, data: bytes, checks: tuple[Any, Any] = (None, None)) -> Any:
    """decode_frame(pb, data) against pa.decode(bytearray(data)): same message or MAVError, same state."""
    def run(fn: Callable[[], Any]) -> tuple[Any, ...]:
        try:
            return ("ok", fn())
        except mavlink2.MAVError as exc:
            return ("MAVError", exc.message)

    ra = run(lambda: pa.decode(bytearray(data)))
    rb = run(lambda: decode_frame(pb, data))
    where = f"frame {data.hex()}"
    if ra[0] == "ok" and rb[0] == "ok":
        assert message_state(rb[1]) == message_state(ra[1]), where
    else:
        assert rb == ra, where
    assert parser_state(pb, checks[1]) == parser_state(pa, checks[0]), where
    return ra[1]


def whole_v2(data: bytes) -> bool:
    return len(data) >= 12 and data[0] == 0xFD and len(data) == 12 + data[1] + (13 if data[2] & 1 else 0)


def _types(msgs: list[Any]) -> list[str]:
    return [m.get_type() for m in msgs]


# ----- 1. every message class ---------------------------------------------------------------------------------

def _class_frames(seed: int) -> list[tuple[Any, bytes, bool]]:
    """(class, frame, signed) for every class: two random instances and an all-zero one, each packed unsigned
    and signed (with KEY, on several streams), by pymavlink's own pack."""
    rng = random.Random(seed)
    signers = [encoder(sysid=s, compid=c, key=KEY, link_id=lk, timestamp=NOW + 1000 * s)
               for s, c, lk in ((1, 1, 0), (2, 100, 3), (200, 190, 255))]
    out = []
    for cls in CLASSES:
        for zero in (False, False, True):
            msg = random_message(cls, rng, zero)
            plain = encoder(sysid=rng.randint(0, 255), compid=rng.randint(0, 255), seq=rng.randint(0, 255))
            out.append((cls, msg.pack(plain), False))
            enc = rng.choice(signers)
            enc.seq = rng.randint(0, 255)
            out.append((cls, msg.pack(enc), True))
    return out


def test_every_message_class_unsigned_and_signed(shortcuts: list[bytes]) -> None:
    frames = _class_frames(1)
    assert {cls for cls, _, _ in frames} == set(CLASSES) and len(CLASSES) > 200
    open_twin = Twin()  # no key
    keyed = Twin(key=KEY)  # install_signing, HEARTBEAT and RADIO_STATUS accepted unsigned
    native = Twin(native_key=KEY, callback=False, reset=True)  # pymavlink's own signature check
    for cls, data, signed in frames:
        n = len(shortcuts)
        (m,) = open_twin.feed(data)
        assert m.get_type() == cls.msgname and not m._signed
        assert len(shortcuts) == n + 1  # one whole frame: the short way
        (m,) = keyed.feed(data)
        if signed:
            assert m.get_type() == cls.msgname and m._signed and m._link_id == data[-13]
        elif cls.id in UNSIGNED_ACCEPTED:
            assert m.get_type() == cls.msgname and not m._signed
        else:
            assert m.get_type() == "BAD_DATA" and m.reason == "Invalid signature"
            assert keyed.b.signature_error == "unsigned"
        (m,) = native.feed(data)
        assert m.get_type() == (cls.msgname if signed else "BAD_DATA")
        assert open_twin.a.buf_len() == keyed.a.buf_len() == native.a.buf_len() == 0
    s = keyed.b.signing
    assert s.goodsig_count == len(frames) // 2 and s.badsig_count == 0
    assert s.unsigned_count == 3 * len(UNSIGNED_ACCEPTED) and s.reject_count == len(frames) // 2 - s.unsigned_count


def test_coalesced_datagrams_frame_by_frame(shortcuts: list[bytes]) -> None:
    """Datagrams of several whole frames, as agent-sim sends a lockstep step's frames (up to 1472 bytes, any
    classes, signed and unsigned, a bad CRC or an unknown id among them): every frame the short way, and
    everything as pymavlink's byte buffer gives it."""
    frames = _class_frames(9)
    rng = random.Random(9)
    twins = (Twin(), Twin(key=KEY), Twin(native_key=KEY, callback=False, reset=True))
    taken = 0
    for _ in range(300):
        parts: list[bytes] = []
        while True:
            _, data, _ = rng.choice(frames)
            if rng.random() < 0.05:
                data = data[:-1] + bytes((data[-1] ^ 0x10,))  # a bad CRC or signature
            elif rng.random() < 0.03:
                data = raw_frame(60000, rng.randbytes(rng.randint(0, 40)))
            if sum(map(len, parts)) + len(data) > 1472:
                break
            parts.append(data)
        datagram = b"".join(parts)
        for t in twins:
            n = len(shortcuts)
            assert len(t.feed(datagram)) == len(parts)
            assert len(shortcuts) - n == len(parts)  # frame by frame, none through the byte buffer
            taken += len(parts)
    assert taken > 3000


def test_trailing_zeros_and_short_payloads() -> None:
    """All-zero payloads (one byte on the wire) and payloads cut anywhere: zero padding on decode."""
    twin, keyed = Twin(), Twin(key=KEY)
    ts = NOW
    for cls in CLASSES:
        size = cls.unpacker.size
        for cut in sorted({0, 1, size // 2, size - 1, size, min(255, size + 3)}):
            payload = bytes(k % 255 + 1 for k in range(cut))  # no zeros: the cut is where the frame ends
            (m,) = twin.feed(raw_frame(cls.id, payload))
            assert m.get_type() == cls.msgname and m.get_header().mlen == cut
            ts += 1
            (m,) = keyed.feed(raw_frame(cls.id, payload, key=KEY, timestamp=ts, sysid=9))
            assert m.get_type() == cls.msgname and m._signed  # (an empty payload too: a 25-byte signed frame)


def test_decode_frame_is_decode() -> None:
    """decode_frame against parser.decode, frame by frame, with and without a key."""
    frames = _class_frames(2)
    rng = random.Random(3)
    for cls, data, signed in list(frames):  # same length, other bits: a bad CRC, a bad signature, odd flags
        d = bytearray(data)
        d[rng.randrange(10, len(d))] ^= 1 << rng.randrange(8)
        frames.append((cls, bytes(d), signed))
        frames.append((cls, raw_frame(cls.id, data[10:10 + data[1]], compat=rng.randint(0, 255),
                                      seq=rng.randint(0, 255), key=KEY if signed else None,
                                      timestamp=NOW + 5_000_000 + len(frames)), signed))
    for key in (None, KEY):
        pa, pb = receiver(), receiver()
        checks = (None, None)
        if key is not None:
            checks = (signing_receiver(pa, key, frozenset({0})), signing_receiver(pb, key, frozenset({0})))
        for _, data, _ in frames:
            assert whole_v2(data)
            same_decode(pa, pb, data, checks)
    # pymavlink's own check_signature (a key and nothing else) and an unknown id
    pa, pb = receiver(), receiver()
    for p in (pa, pb):
        p.signing.secret_key, p.signing.timestamp = KEY, NOW
    for _, data, _ in frames[:200]:
        same_decode(pa, pb, data)
    m = same_decode(pa, pb, raw_frame(60000, bytes(20)))
    assert m.get_type() == "UNKNOWN_60000"


# ----- 2. signing -----------------------------------------------------------------------------------------------

def test_signing_cases() -> None:
    rng = random.Random(4)
    twins = [Twin(key=KEY, accept_unsigned=frozenset({0})), Twin(key=KEY, accept_unsigned=frozenset(), reset=True),
             Twin(native_key=KEY), Twin(native_key=KEY, callback=False)]
    hb, att = random_message(HEARTBEAT, rng), random_message(ATTITUDE, rng)
    text = random_message(STATUSTEXT, rng)
    good = encoder(sysid=5, compid=1, key=KEY, link_id=2, timestamp=NOW + 10)
    forged = encoder(sysid=5, compid=1, key=OTHER_KEY, link_id=2, timestamp=NOW + 1_000_000)
    stale = encoder(sysid=6, compid=1, key=KEY, link_id=2, timestamp=NOW - NEW_STREAM_WINDOW - 1)
    edge = encoder(sysid=7, compid=1, key=KEY, link_id=2, timestamp=NOW - NEW_STREAM_WINDOW)
    unsigned = encoder(sysid=5, compid=1)

    def feed(data: bytes) -> list[list[Any]]:
        return [t.feed(data) for t in twins]

    (m,), _, _, _ = feed(att.pack(edge))  # a new stream exactly one window behind: still taken
    assert m._signed
    first = att.pack(good)
    (a1,), (b1,), _, _ = feed(first)
    assert a1._signed and b1._signed and a1._link_id == 2
    (a2,), (b2,), _, _ = feed(first)  # the same datagram again: a replay
    assert a2.reason == b2.reason == "Invalid signature" and twins[0].b.signature_error == "replay"
    (m,), _, _, _ = feed(text.pack(good))  # arrays and strings: pymavlink's own decode
    assert m._signed and m.get_type() == "STATUSTEXT"
    (m,), _, _, _ = feed(att.pack(forged))
    assert m.reason == "Invalid signature" and twins[0].b.signature_error == "bad signature"
    (m,), _, _, _ = feed(hb.pack(forged))  # a badly signed HEARTBEAT is never taken as unsigned
    assert m.reason == "Invalid signature"
    (m,), _, _, _ = feed(att.pack(stale))
    assert m.reason == "Invalid signature" and twins[0].b.signature_error == "stale new stream"
    (m,), (n,), _, _ = feed(hb.pack(unsigned))  # allowed unsigned on the first, not on the second
    assert not m._signed and m.get_type() == "HEARTBEAT" and n.reason == "Invalid signature"
    (m,), _, _, _ = feed(att.pack(unsigned))
    assert m.reason == "Invalid signature" and twins[0].b.signature_error == "unsigned"
    (m,), _, _, _ = feed(att.pack(good))  # the genuine stream goes on
    assert m._signed
    s = twins[0].b.signing
    assert (s.sig_count, s.goodsig_count, s.badsig_count, s.unsigned_count, s.reject_count) == (8, 4, 4, 1, 5)
    assert twins[0].checks[1].streams == {(2, 5, 1): NOW + 12, (2, 7, 1): NOW - NEW_STREAM_WINDOW}


def test_receiver_without_key_takes_signed_frames() -> None:
    rng = random.Random(5)
    twins = [Twin(), Twin(callback=False, reset=True)]
    for k, key in enumerate((KEY, OTHER_KEY, KEY)):
        enc = encoder(sysid=k, compid=k, key=key, link_id=k, timestamp=NOW - 10 * NEW_STREAM_WINDOW)
        for cls in (HEARTBEAT, ATTITUDE, STATUSTEXT):
            data = random_message(cls, rng).pack(enc)
            for t in twins:
                (m,) = t.feed(data)
                assert m.get_type() == cls.msgname and not m._signed and m._link_id is None
                t.feed(data)  # no replay check without a key
    assert twins[0].b.signing.sig_count == 18 and twins[0].b.signing.goodsig_count == 0


# ----- 3. hostile bytes ------------------------------------------------------------------------------------------

def _hostile_twins() -> list[Twin]:
    return [Twin(), Twin(reset=True), Twin(key=KEY, accept_unsigned=frozenset({0})),
            Twin(key=KEY, reset=True, callback=False), Twin(native_key=KEY, reset=True)]


def test_hostile_datagrams(shortcuts: list[bytes]) -> None:
    rng = random.Random(6)
    att = random_message(ATTITUDE, rng)
    text = random_message(STATUSTEXT, rng)
    unsigned = encoder(sysid=3, compid=1, seq=9)
    ts = [NOW]

    def signed_enc() -> Any:
        ts[0] += 100
        return encoder(sysid=3, compid=1, key=KEY, link_id=1, timestamp=ts[0])

    def flip(data: bytes, index: int, bit: int) -> bytes:
        d = bytearray(data)
        d[index] ^= 1 << bit
        return bytes(d)

    twins = _hostile_twins()

    def feed(data: bytes) -> list[Any]:
        out = [t.feed(data) for t in twins]
        return out[1]  # the unkeyed supervisor-style receiver

    for msg in (att, text):
        for enc in (unsigned, signed_enc()):
            data = msg.pack(enc)
            end = 10 + data[1]
            (m,) = feed(flip(data, end, 3))  # the CRC
            assert m.reason.startswith("invalid MAVLink CRC")
            (m,) = feed(flip(data, 10, 0))  # the payload
            assert m.reason.startswith("invalid MAVLink CRC")
            for bit in range(8):
                feed(flip(data, 1, bit))  # the length byte: not one whole frame any more
            (m,) = feed(flip(data, 2, 1))  # incompat flags 0x02
            assert m.reason.startswith("invalid incompat_flags")
            feed(flip(data, 2, 0))  # the signed flag
            feed(flip(data, 0, 0))  # the start byte
            for cut in range(len(data)):
                feed(data[:cut])  # truncated
                feed(data[cut:])
            assert _types(feed(data + data)) == [msg.msgname] * 2  # two frames in one datagram
            ms = feed(data + b"\x01garbage")
            assert ms[0].get_type() == msg.msgname and ms[1].reason == "Bad prefix"
            feed(b"\x00" + data)
    signed = att.pack(signed_enc())
    (m,) = feed(raw_frame(60000, bytes(20)))  # an unknown message id, CRC anything
    assert m.get_type() == "UNKNOWN_60000"
    feed(raw_frame(60000, rng.randbytes(30), key=KEY, timestamp=NOW))
    assert feed(b"") == []
    for _ in range(20):
        feed(rng.randbytes(rng.randint(1, 300)))  # pure garbage (with the odd start byte)
    feed(bytes(rng.randint(0, 0xFC) for _ in range(40)))
    v1 = random_message(HEARTBEAT, rng).pack(encoder(sysid=4), force_mavlink1=True)
    assert v1[0] == 0xFE
    (m,) = feed(v1)  # MAVLink 1: pymavlink's long way
    assert m.get_type() == "HEARTBEAT"
    feed(v1 + signed)
    feed(signed + v1)

    # A torn datagram, then a whole frame: the parser holds leftover bytes, the short way must not apply.
    for t in twins:
        t.reset = False
    whole = att.pack(unsigned)
    feed(whole[:15])
    n = len(shortcuts)
    ms = twins[0].feed(whole)
    assert len(shortcuts) == n  # the long way
    assert ms[0].get_type() == "BAD_DATA"  # the torn frame's start and this one's: a bad CRC
    for p in (twins[1].a, twins[1].b):  # as the supervisor does after every datagram
        p.buf, p.buf_index, p.expected_length = bytearray(), 0, 8
    (m,) = twins[1].feed(whole)  # nothing left: the short way again
    assert m.get_type() == "ATTITUDE" and len(shortcuts) == n + 1


def test_non_robust_parser_takes_the_long_way(shortcuts: list[bytes]) -> None:
    twin = Twin(robust=False)
    data = random_message(ATTITUDE, random.Random(7)).pack(encoder())
    (m,) = twin.feed(data)
    assert m.get_type() == "ATTITUDE"
    bad = bytearray(data)
    bad[-1] ^= 0xFF
    twin.feed(bytes(bad))  # pymavlink raises the MAVError: so must parse_datagram
    twin.feed(b"\x00\x01")
    twin.feed(data)
    assert shortcuts == []


def _fuzz_base(rng: random.Random, ts: list[int]) -> bytes:
    """A valid-looking frame: packed by pymavlink from a random message, or built here with any header."""
    ts[0] += 1 + rng.randint(0, 3)
    key = rng.choice([None, None, KEY, KEY, OTHER_KEY])
    timestamp = rng.choice([ts[0]] * 8 + [NOW - 2 * NEW_STREAM_WINDOW, ts[0] - 50])
    sysid, compid, link_id = rng.choice([(1, 1, 0), (2, 1, 0), (1, 1, 1), (rng.randint(0, 255), 100, 2)])
    if rng.random() < 0.4:
        cls = rng.choice(CLASSES)
        enc = encoder(sysid, compid, rng.randint(0, 255), key, link_id, timestamp)
        return random_message(cls, rng, zero=rng.random() < 0.1).pack(enc)
    mid = rng.choice(CLASSES).id if rng.random() < 0.95 else rng.choice([60000, 0xFFFFFF, 1000, 77])
    size = mavlink2.mavlink_map[mid].unpacker.size if mid in mavlink2.mavlink_map else 20
    length = min(255, max(0, rng.choice([size, size, rng.randint(0, 255), size - rng.randint(1, 5), size + 2])))
    payload = rng.randbytes(length)
    incompat = 1 if key is not None else 0
    if rng.random() < 0.05:
        incompat |= rng.choice([2, 4, 0x80])
    return raw_frame(mid, payload, seq=rng.randint(0, 255), sysid=sysid, compid=compid,
                     compat=rng.choice([0, 0, rng.randint(0, 255)]), incompat=incompat,
                     crc_extra=None if rng.random() < 0.9 else rng.randint(0, 255), key=key, link_id=link_id,
                     timestamp=timestamp)


def _mutate(rng: random.Random, data: bytes, pool: list[bytes]) -> bytes:
    d = bytearray(data)
    kind = rng.randrange(9)
    if kind == 0:
        return bytes(d)
    if kind == 1:  # bit flips
        for _ in range(rng.randint(1, 3)):
            d[rng.randrange(len(d))] ^= 1 << rng.randrange(8)
    elif kind == 2:  # a flip in the header
        d[rng.randrange(min(10, len(d)))] ^= 1 << rng.randrange(8)
    elif kind == 3:  # truncation, at either end
        cut = rng.randrange(len(d))
        d = d[:cut] if rng.random() < 0.7 else d[cut:]
    elif kind == 4:  # insertion
        at = rng.randint(0, len(d))
        d[at:at] = rng.randbytes(rng.randint(1, 8))
    elif kind == 5:  # two frames, or a replay of an earlier datagram
        return bytes(d) + rng.choice(pool) if rng.random() < 0.5 else rng.choice(pool)
    elif kind == 6:  # garbage after
        d += rng.randbytes(rng.randint(1, 20))
    elif kind == 7:  # the length byte set to anything
        d[1] = rng.randrange(256)
    else:  # a byte anywhere set to anything
        d[rng.randrange(len(d))] = rng.randrange(256)
    return bytes(d)


_REASONS = ("Bad prefix", "Invalid signature", "invalid MAVLink CRC", "invalid incompat_flags")


def _outcome(m: Any) -> str:
    if m.get_type() == "BAD_DATA":
        return next((r for r in _REASONS if m.reason.startswith(r)), m.reason)
    if m.get_type().startswith("UNKNOWN_"):
        return "unknown"
    return "signed" if m._signed else "message"


def test_fuzz_mutated_frames(shortcuts: list[bytes]) -> None:
    rng = random.Random(8)
    twins = _hostile_twins() + [Twin(key=KEY, accept_unsigned=UNSIGNED_ACCEPTED, callback=False)]
    pa, pb = receiver(), receiver()
    checks = (signing_receiver(pa, KEY, frozenset({0})), signing_receiver(pb, KEY, frozenset({0})))
    ts = [NOW]
    pool: list[bytes] = []
    outcomes: Counter[str] = Counter()
    decoded = 0
    for _ in range(2000):
        data = _mutate(rng, _fuzz_base(rng, ts), pool or [b"\xfd"])
        pool.append(data)
        for t in twins:
            outcomes.update(_outcome(m) for m in t.feed(data))
        if whole_v2(data):
            same_decode(pa, pb, data, checks)
            decoded += 1
    # the fuzz reached every outcome, the short way included
    for outcome in ("signed", "message", "unknown", *_REASONS):
        assert outcomes[outcome] > 0, outcomes
    assert len(shortcuts) > 2000 and decoded > 500, (len(shortcuts), decoded)


# ----- 4. encoding -------------------------------------------------------------------------------------------------

def _twin_encoders(rng: random.Random, signed: bool) -> tuple[Any, Any]:
    seq, sysid, compid = rng.randint(0, 255), rng.randint(0, 255), rng.randint(0, 255)
    link_id = rng.randint(0, 255)
    timestamp = rng.choice([0, NOW, rng.randint(0, 2**48 - 1), 2**48 - 1, 2**48 + 5])
    return tuple(encoder(sysid, compid, seq, KEY if signed else None, link_id, timestamp) for _ in range(2))


def test_encode_is_pack() -> None:
    rng = random.Random(9)
    count = 0
    for cls in CLASSES:
        for zero in (False, False, False, True):
            for signed in (False, True):
                msg = random_message(cls, rng, zero)
                mav, mav2 = _twin_encoders(rng, signed)
                before = _norm(dict(vars(msg)))
                ours = encode(msg, mav)
                assert _norm(dict(vars(msg))) == before  # encode leaves the message as it was
                theirs = msg.pack(mav2)
                assert ours == theirs, (cls.msgname, ours.hex(), theirs.hex())
                assert mav.seq == mav2.seq and mav.signing.timestamp == mav2.signing.timestamp
                payload = payload_of(msg)
                assert len(payload) == cls.unpacker.size
                assert frame(cls, payload, mav) == msg.pack(mav2)  # again, after pack: the clocks moved on
                assert mav.seq == mav2.seq and mav.signing.timestamp == mav2.signing.timestamp
                count += 1
    assert count == 8 * len(CLASSES)


def test_encode_never_advances_seq_and_signs_from_the_clock() -> None:
    msg = random_message(HEARTBEAT, random.Random(10))
    mav = encoder(sysid=1, compid=1, seq=254, key=KEY, link_id=3, timestamp=NOW)
    frames = [encode(msg, mav) for _ in range(3)]
    assert mav.seq == 254 and mav.signing.timestamp == NOW + 3
    assert len(set(frames)) == 3 and all(f[4] == 254 for f in frames)
    keyed = Twin(key=KEY)
    for f in frames:
        (m,) = keyed.feed(f)
        assert m._signed and m._link_id == 3


class _File:
    """What an encoder writes to (a connection's `write`)."""

    def __init__(self) -> None:
        self.frames: list[bytes] = []

    def write(self, data: bytes) -> None:
        self.frames.append(bytes(data))


def _sent_state(mav: Any) -> tuple[Any, ...]:
    return (mav.seq, mav.total_packets_sent, mav.total_bytes_sent, mav.signing.timestamp, mav.file.frames)


def test_send_is_pymavlinks_send() -> None:
    """send(mav, msg) against mav2.send(msg2) on identical encoders, every class, unsigned and signed: the same
    bytes written, the same encoder state (sequence wrapping at 256, counters, signing clock), the message's
    pack state (header, payload, buffer, CRC), and the send callback called with the same messages."""
    rng = random.Random(11)
    for key in (None, KEY):
        mav, mav2 = (encoder(sysid=7, compid=190, seq=250, key=key, link_id=2) for _ in range(2))
        seen: tuple[list[Any], list[Any]] = ([], [])
        for m, s in zip((mav, mav2), seen, strict=True):
            m.file = _File()
            m.set_send_callback(lambda msg, sink, tag: sink.append((tag, msg)), s, tag="sent")
        for cls in CLASSES:
            for zero in (False, True):
                state = rng.getstate()
                msg = random_message(cls, rng, zero)
                rng.setstate(state)
                msg2 = random_message(cls, rng, zero)
                out = wire.send(mav, msg)
                mav2.send(msg2)
                assert out == mav2.file.frames[-1]
                assert _sent_state(mav) == _sent_state(mav2), cls.msgname
                assert message_state(msg) == message_state(msg2), cls.msgname
                assert msg.get_msgbuf() == msg2.get_msgbuf()
        assert [(t, message_state(m)) for t, m in seen[0]] == [(t, message_state(m)) for t, m in seen[1]]
        assert len(seen[0]) == 2 * len(CLASSES) and mav.seq == (250 + 2 * len(CLASSES)) % 256


def test_send_leaves_a_mavlink1_encoder_to_pymavlink() -> None:
    """An encoder of a MAVLink 1 dialect (pymavlink's v10 modules) sends what pymavlink sends."""
    from pymavlink.dialects.v10 import common as mavlink1

    mav, mav2 = mavlink1.MAVLink(_File(), srcSystem=3), mavlink1.MAVLink(_File(), srcSystem=3)
    for m in (mav, mav2):
        m.file = _File()
    wire.send(mav, mav.heartbeat_encode(6, 8, 0, 0, 4))
    mav2.send(mav2.heartbeat_encode(6, 8, 0, 0, 4))
    assert mav.file.frames == mav2.file.frames and mav.file.frames[0][0] == 0xFE and mav.seq == mav2.seq == 1
