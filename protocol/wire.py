"""MAVLink 2 frames on the wire, encoded and decoded byte for byte as pymavlink does, at a fraction of its cost.

Both sides read and write thousands of frames a second through pymavlink, whose pure-Python parser walks a
byte buffer twice per frame before it decodes one. What is here does the same work the short way, with
pymavlink's own generated code where it matters (the payload's struct, the message classes, the CRC extra):

- `encode(msg, mav)` / `frame(cls, payload, mav)`: the frame `msg.pack(mav)` makes (header, CRC, and the
  signature when `mav.signing.sign_outgoing`), from the payload pymavlink's generated `pack` produces;
  mav's sequence number is not advanced (as `pack`), its signing timestamp is (as `pack`).
- `send(mav, msg)`: what `mav.send(msg)` does (the frame written, the message and the encoder's state
  left as pymavlink leaves them), with `encode`'s frame.
- `decode_frame(parser, data)`: what `parser.decode(bytearray(data))` returns for one whole MAVLink 2 frame
  (or the MAVError it raises), signature check, signing counters and all; messages without arrays or
  strings are unpacked here, the others by pymavlink's decode.
- `parse_datagram(parser, data)`: what `parser.parse_buffer(data) or []` returns for a robust parser, with
  a shortcut for the usual datagram, nothing but whole MAVLink 2 frames with nothing left in the parser
  from an earlier one (the parser's counters and callback as parse_buffer leaves them); anything else
  (MAVLink 1, a torn frame, garbage) takes pymavlink's long way.

Where the short way cannot tell (a CRC that does not match, a frame it does not know), it hands the frame
to pymavlink's decode before anything has changed, so the error and the BAD_DATA reason are pymavlink's.
"""

from __future__ import annotations

import hashlib
import struct
import sys
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

__all__ = ["decode_frame", "encode", "frame", "parse_datagram", "payload_of", "send"]

_HEADER = struct.Struct("<BBBBBBHB")  # a MAVLink 2 header after its start byte (0xFD)
_SIGNATURE_HEAD = struct.Struct("<BQ")  # link id, then the 48-bit timestamp: the first 7 bytes of this
_CRC_EXTRA = [bytes((k,)) for k in range(256)]
_SIGNATURE = mavlink2.MAVLINK_SIGNATURE_BLOCK_LEN  # 13 bytes: link id, 6 of timestamp, 6 of SHA-256
_mcrf4xx = getattr(mavlink2, "mcrf4xx", None)  # fastcrc's CRC-16/MCRF4XX (a pymavlink dependency), or None


def _crc(data: bytes | bytearray) -> int:
    if _mcrf4xx is not None:
        return int(_mcrf4xx(bytes(data), 0xFFFF))
    return int(mavlink2.x25crc(data).crc)  # pymavlink's pure-Python CRC when fastcrc is missing


def _payload_only(mav: Any, crc_extra: int, payload: bytes, force_mavlink1: bool = False) -> bytes:
    """Stands in for MAVLink_message._pack during `payload_of`: pymavlink's generated `pack` hands it the
    payload."""
    return payload


def payload_of(msg: Any) -> bytes:
    """The full payload of `msg` (a pymavlink message object), made by pymavlink's own generated `pack` code
    (its struct, its field order), before the trailing zeros are cut."""
    msg._pack = _payload_only
    try:
        return bytes(msg.pack(None))
    finally:
        del msg._pack


def encode(msg: Any, mav: Any) -> bytes:
    """`msg` (a pymavlink message object) as the MAVLink 2 frame pymavlink's `msg.pack(mav)` makes, byte for
    byte (see `frame`)."""
    return frame(type(msg), payload_of(msg), mav)


def frame(cls: Any, payload: bytes, mav: Any) -> bytes:
    """The MAVLink 2 frame of a message of class `cls` (pymavlink's) with this full payload, from `mav` (a
    pymavlink MAVLink encoder), byte for byte what pymavlink's pack makes: mav's sequence number (not
    advanced, as pack), system and component ids, trailing zero bytes of the payload cut (keeping one), CRC
    with the message's CRC_EXTRA, and when `mav.signing.sign_outgoing` the 13-byte signature (link id,
    timestamp, the first 6 bytes of SHA-256(key + frame)), the timestamp then advanced by 1."""
    body = payload.rstrip(b"\0") or payload[:1]
    mid = cls.id
    sg = mav.signing
    sign = sg.sign_outgoing
    head = _HEADER.pack(len(body), 1 if sign else 0, 0, mav.seq, mav.srcSystem, mav.srcComponent, mid & 0xFFFF,
                        mid >> 16) + body
    out = b"\xfd" + head + _crc(head + _CRC_EXTRA[cls.crc_extra]).to_bytes(2, "little")
    if sign:
        out += _SIGNATURE_HEAD.pack(sg.link_id, sg.timestamp)[:7]
        out += hashlib.sha256(sg.secret_key + out).digest()[:6]
        sg.timestamp += 1
    return out


def send(mav: Any, msg: Any) -> bytes:
    """What pymavlink's `mav.send(msg)` does, with the frame `encode` makes (the same bytes): written to
    `mav.file`, msg's header, payload, buffer and CRC left as pack leaves them (a send callback reading
    `msg.get_msgbuf()` sees the frame), the sequence number advanced, the counters moved, the send
    callback called. Returns the frame. A MAVLink 1 encoder (pymavlink's v10 dialects) is left to `mav.send`."""
    dialect = sys.modules[type(mav).__module__]
    if dialect.WIRE_PROTOCOL_VERSION != "2.0":
        mav.send(msg)
        return bytes(msg.get_msgbuf())
    buf = encode(msg, mav)
    body = buf[10:10 + buf[1]]  # the payload as the frame carries it, its trailing zeros cut
    msg._payload = body
    msg._header = dialect.MAVLink_header(msg._header.msgId, incompat_flags=buf[2], compat_flags=0, mlen=len(body),
                                          seq=mav.seq, srcSystem=mav.srcSystem, srcComponent=mav.srcComponent)
    msg._msgbuf = bytearray(buf)
    msg._crc = buf[10 + len(body)] | buf[11 + len(body)] << 8
    mav.file.write(buf)
    mav.seq = (mav.seq + 1) % 256
    mav.total_packets_sent += 1
    mav.total_bytes_sent += len(buf)
    if mav.send_callback is not None and mav.send_callback_args is not None and mav.send_callback_kwargs is not None:
        mav.send_callback(msg, *mav.send_callback_args, **mav.send_callback_kwargs)
    return buf


def _plain(cls: Any) -> bool:
    """A message class without arrays or strings: its fields are its struct's values, in its own order."""
    return not any(cls.array_lengths) and "char" not in cls.fieldtypes


_PLAIN = {mid: cls for mid, cls in mavlink2.mavlink_map.items() if _plain(cls)}


def _accept(parser: Any, mid: int, signed: bool, buf: bytearray, sysid: int, compid: int) -> bool:
    """pymavlink's decode on a parser with a signing key: the signature checked (`parser.check_signature`,
    which install_signing replaces), else the allow-unsigned callback asked; its counters moved the same.
    Returns whether the signature was good; raises MAVError('Invalid signature') if the frame is refused."""
    s = parser.signing
    sig_ok = accept = False
    if signed:
        sig_ok = accept = bool(parser.check_signature(buf, sysid, compid))
        if sig_ok:
            s.goodsig_count += 1
        else:
            s.badsig_count += 1
    if not accept and s.allow_unsigned_callback is not None:
        accept = bool(s.allow_unsigned_callback(parser, mid))
        if accept:
            s.unsigned_count += 1
        else:
            s.reject_count += 1
    if not accept:
        raise mavlink2.MAVError("Invalid signature")
    return sig_ok


def decode_frame(parser: Any, data: bytes | bytearray) -> Any:
    """What `parser.decode(bytearray(data))` returns for `data`, one whole MAVLink 2 frame (its length
    already checked against its header), or raises: the same message object (fields, header, buffer, CRC,
    signed flag and link id), the parser's signing state and counters moved the same. Messages with arrays
    or strings, unknown ids and a CRC that does not match go to pymavlink's own decode."""
    mlen, incompat, compat, seq, sysid, compid, lo, hi = _HEADER.unpack_from(data, 1)
    mid = lo | hi << 16
    cls = _PLAIN.get(mid)
    end = 10 + mlen
    if cls is None or data[end] | data[end + 1] << 8 != _crc(data[1:end] + _CRC_EXTRA[cls.crc_extra]):
        return parser.decode(bytearray(data))
    signed = bool(incompat & 1)
    buf = bytearray(data)
    if signed:
        parser.signing.sig_count += 1
    sig_ok = False
    if parser.signing.secret_key is not None:
        sig_ok = _accept(parser, mid, signed, buf, sysid, compid)
    size = cls.unpacker.size
    payload = data[10:end]
    payload = payload[:size] if len(payload) >= size else payload + bytes(size - len(payload))
    t = cls.unpacker.unpack(payload)
    msg = cls(*[t[k] for k in cls.orders])
    msg._signed = sig_ok
    if sig_ok:
        msg._link_id = buf[-_SIGNATURE]
    msg._msgbuf = buf
    msg._payload = buf[6:-(2 + (_SIGNATURE if signed else 0))]  # (what decode stores, offset and all)
    msg._crc = data[end] | data[end + 1] << 8
    msg._header = mavlink2.MAVLink_header(mid, incompat, compat, mlen, seq, sysid, compid)
    return msg


def _whole_frames(data: bytes | bytearray) -> list[tuple[int, int]] | None:
    """(start, end) of each frame if `data` is nothing but whole MAVLink 2 frames with valid incompat flags
    (what a robust parser would cut it into, frame by frame), else None."""
    n, pos, out = len(data), 0, []
    while pos < n:
        if n - pos < 12 or data[pos] != mavlink2.PROTOCOL_MARKER_V2 or data[pos + 2] & ~1:
            return None
        end = pos + 12 + data[pos + 1] + (_SIGNATURE if data[pos + 2] & 1 else 0)
        if end > n:
            return None
        out.append((pos, end))
        pos = end
    return out or None


def parse_datagram(parser: Any, data: bytes | bytearray) -> list[Any]:
    """`parser.parse_buffer(data) or []` for one datagram: the same messages (BAD_DATA for what a robust
    parser refuses, with pymavlink's reason), the parser's counters and callback as parse_buffer leaves them.
    A datagram of whole MAVLink 2 frames (one, as PX4 sends, or several, as agent-sim does in lockstep) on
    a robust parser with nothing buffered is decoded frame by frame at once (`decode_frame`); anything else
    goes through the parser's byte buffer."""
    spans = (_whole_frames(data) if parser.robust_parsing and len(parser.buf) == parser.buf_index else None)
    if spans is None:
        return parser.parse_buffer(data) or []
    parser.total_bytes_received += len(data)
    cb = parser.callback is not None and parser.callback_args is not None and parser.callback_kwargs is not None
    out = []
    for a, b in spans:
        one = data if len(spans) == 1 else data[a:b]
        try:
            msg = decode_frame(parser, one)
        except mavlink2.MAVError as reason:
            msg = mavlink2.MAVLink_bad_data(bytearray(one), reason.message)
            parser.total_receive_errors += 1
        parser.total_packets_received += 1
        if cb:
            parser.callback(msg, *parser.callback_args, **parser.callback_kwargs)
        out.append(msg)
    parser.have_prefix_error = False
    parser.buf, parser.buf_index = bytearray(), 0
    parser.expected_length = mavlink2.HEADER_LEN_V2 + 2
    return out
