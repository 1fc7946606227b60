"""One vehicle's MAVLink 2 link over UDP on loopback, PX4 SITL style, and what it lets in and out.

The vehicle binds its own socket (127.0.0.1, ephemeral port or a fixed one) and sends everything to its
configured destinations (the offboard client at base+i, the ground station port) and to at most MAX_PEERS
other peers, each one that has sent it a valid HEARTBEAT (signed, when signing is on) within PEER_TIMEOUT
of sim time; a peer that only sends other messages, or whose heartbeats stop, gets nothing. Each peer
address gets its own parser, so garbage from one peer cannot corrupt another's frames.

Bounded work and output, whatever arrives:
- input: every source address has a budget of INPUT_RATE datagrams per second of sim time (burst
  INPUT_BURST); addresses that are neither configured nor heartbeat peers share one such budget. Beyond
  it datagrams are dropped unparsed (a recvfrom each, so a flood costs little and a known peer's frames
  are still read and obeyed);
- replies: everything the vehicle sends because of an incoming message (acks, parameter values, requested
  messages, status texts) is drawn from a budget of REPLY_RATE messages per second of sim time (burst
  REPLY_BURST); beyond it replies are dropped. Telemetry streams are not replies and keep their rates.

Signing (MAVLink 2, as PX4): with a key (`VehicleSigning`, shared by the vehicle's links) every frame it
sends is signed, and of what it receives only frames signed with the key, newer than the last of their
stream (link id, system, component), are used; unsigned HEARTBEAT and RADIO_STATUS pass as in PX4, but an
unsigned heartbeat neither makes its sender a peer nor counts as the ground station's data link. Anything
else is dropped without an answer, counted by reason and warned about at most every 5 s.

The USB link (`usb=True`): the stand-in of PX4's USB port, where alone SETUP_SIGNING is taken. It has
no configured destination: it answers only its heartbeat peers, and only with heartbeats (the simulator
handles nothing but HEARTBEAT and SETUP_SIGNING on it).

The serial link (`SerialLink`): the vehicle's MAVLink link on a serial device instead of UDP, as a
telemetry radio or a USB-serial cable carries it: a pseudo-terminal that agent-sim creates (the client opens
its slave end, e.g. /dev/pts/7) or an existing device opened with pyserial. Point to point: whoever is on
the other end is the one peer, and everything goes to it; one parser for the byte stream (frames may
arrive in any pieces). The radio's byte budget: at most baud / 10 bytes per second of sim time (8N1: 10
bits a byte) in each direction, a token bucket with a burst of SERIAL_BURST_S worth (at least one
largest frame). What the vehicle sends beyond it is dropped as whole frames, never half of one, and
counted; of what arrives, whole parsed frames beyond it are dropped and counted, as a real radio would lose
them. Signing, the reply budget and the handlers above it are those of the UDP link. Reads and writes
never block: a frame that the other end has not read (the device's buffer full and SERIAL_PENDING_MAX
bytes queued here) is dropped whole and counted as unread.

Datagrams (`Link(coalesce=True)`, what the simulator does in lockstep): the frames a vehicle sends between
two `flush()` calls (the simulator flushes at the end of every step, tick in real time, and after answering
what it read) go out together, as few datagrams as DATAGRAM_MAX allows, whole frames only, in the order they
were sent. Without it (real time, by default) every frame is its own datagram, as PX4 and ArduPilot send
them. Receivers that parse a datagram as a byte stream (pymavlink, MAVSDK, QGroundControl, MAVProxy, the
supervisor) read every frame either way.

Encoding and decoding: protocol.wire's `encode` builds each MAVLink 2 frame (header, CRC, signature) from
the payload pymavlink's own generated `pack` code produces, byte for byte what pymavlink's `msg.pack(mav)`
would send, at a third of its cost (sequence numbers and the signing clock are those of the link's
pymavlink encoders); its `parse_datagram` reads a datagram of whole frames (one, or a supervisor's
setpoint and zoom command together) without pymavlink's byte-by-byte buffer (the same messages out).
"""

from __future__ import annotations

import errno
import logging
import os
import socket
import termios
import time
import tty
from collections import Counter, OrderedDict, deque
from collections.abc import Callable

from pymavlink.dialects.v20 import common as mavlink2

from protocol.mavlink import (
    AUTOPILOT_COMPID,
    CAMERA_COMPID,
    MSG_ID_HEARTBEAT,
    SIGNING_KEY_BYTES,
    UNSIGNED_ACCEPTED,
    SignatureCheck,
    frame_is_signed,
    signing_timestamp,
)
from protocol.wire import frame, parse_datagram, payload_of

from .faults import LinkFaults

__all__ = ["DATAGRAM_MAX", "Link", "LinkBase", "RateLimitedLog", "SerialLink", "TokenBucket", "VehicleSigning"]

MAX_PEERS = 4  # heartbeat peers answered besides the configured destinations
PEER_TIMEOUT = 10.0  # [s sim] a peer without a valid HEARTBEAT for this long is answered no more
MAX_PARSERS = 16  # per-address parsers kept (least recently used dropped)
MAX_DATAGRAMS_PER_READ = 256
INPUT_RATE = 1000.0  # [datagrams / s sim] parsed per source address (strangers: all of them together)
INPUT_BURST = 1000.0
REPLY_RATE = 400.0  # [messages / s sim] sent in answer to incoming messages, per vehicle link
REPLY_BURST = 200.0
SERIAL_BURST_S = 0.1  # [s] a serial link's burst: this much of its byte rate saved up (at least MAX_FRAME)
MAX_FRAME = 280  # [bytes] the largest MAVLink 2 frame: 10 header + 255 payload + 2 CRC + 13 signature
SERIAL_PENDING_MAX = 4096  # [bytes] queued here while the device's own buffer is full (the other end not reading)
SERIAL_READ = 4096  # [bytes] per read of a serial device
SERIAL_READS_PER_POLL = 16  # reads per poll: a flood cannot hold the simulator in one link
# [bytes] The most a coalesced datagram carries: an Ethernet MTU (1500) less the IPv4 (20) and UDP (8)
# headers, so that a datagram is never fragmented on any path. (PX4's mavlink module sends one frame per
# datagram: Mavlink::send_finish() sends its _buf[MAVLINK_MAX_PACKET_LEN] once per message; ArduPilot's
# mavlink_packetise() sends "just 1 packet at a time (so MAVLink packets are aligned on UDP boundaries)".
# Neither has a bigger network buffer to copy: coalescing is agent-sim's own, for lockstep speed.)
DATAGRAM_MAX = 1472
STRANGERS = ("strangers", 0)  # the shared input budget of addresses that are neither configured nor peers
log = logging.getLogger("agent_sim")


class RateLimitedLog:
    """Warnings that cannot flood the log: the first of each kind, then at most one per `period` s."""

    def __init__(self, period: float = 5.0):
        self.period = period
        self._last: dict[tuple, float] = {}
        self._suppressed: dict[tuple, int] = {}

    def warning(self, key: tuple, msg: str, *args: object) -> None:
        now = time.monotonic()
        last = self._last.get(key)
        if last is not None and now - last < self.period:
            self._suppressed[key] = self._suppressed.get(key, 0) + 1
            return
        n = self._suppressed.pop(key, 0)
        self._last[key] = now
        log.warning(msg + (f" ({n} more like it suppressed)" if n else ""), *args)


class TokenBucket:
    """`rate` tokens per second of the clock given to `take`, at most `burst` saved up."""

    __slots__ = ("rate", "burst", "tokens", "t")

    def __init__(self, rate: float, burst: float, t: float = 0.0):
        self.rate, self.burst, self.tokens, self.t = rate, burst, burst, t

    def take(self, t: float, n: float = 1.0) -> bool:
        if t > self.t:
            self.tokens = min(self.burst, self.tokens + (t - self.t) * self.rate)
            self.t = t
        if self.tokens < n:
            return False
        self.tokens -= n
        return True


class VehicleSigning:
    """One vehicle's signing: its key (None: signing off, everything accepted) and the replay state of the
    streams it has heard, shared by all its links (PX4 shares them between its MAVLink instances, so a
    frame cannot be replayed on another link). Kept in memory only."""

    def __init__(self, key: bytes | None = None):
        if key is not None and len(key) != SIGNING_KEY_BYTES:
            raise ValueError(f"a signing key is {SIGNING_KEY_BYTES} bytes, got {len(key)}")
        self.check = SignatureCheck(key)
        self.rejected: Counter[str] = Counter()  # reason -> frames dropped
        self.version = 0  # bumped at every key change (links re-arm their encoders)

    @property
    def key(self) -> bytes | None:
        return self.check.key

    @property
    def active(self) -> bool:
        return self.check.key is not None

    def set_key(self, key: bytes | None, initial_timestamp: int = 0) -> None:
        """A new key (SETUP_SIGNING), or None to turn signing off."""
        self.check.key = key
        self.check.timestamp = max(self.check.timestamp, int(initial_timestamp), signing_timestamp())
        self.version += 1

    def __repr__(self) -> str:  # never the key
        return f"VehicleSigning(active={self.active}, rejected={dict(self.rejected)})"


class LinkBase:
    """What every vehicle link has, whatever carries it: encoders for the autopilot (compid 1) and the camera
    (compid 100), the vehicle's signing, the reply budget and the counters. `send` and `receive` are the
    transport's."""

    kind = "base"

    def __init__(self, sysid: int, *, signing: VehicleSigning | None = None, link_id: int = 0, usb: bool = False):
        self.sysid = sysid
        self.usb = usb
        self.link_id = link_id
        self.signing = signing if signing is not None else VehicleSigning()
        self._signing_version = -1
        self.replies = TokenBucket(REPLY_RATE, REPLY_BURST)
        self._replying = False
        self._reply_t = 0.0
        self.ap = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=AUTOPILOT_COMPID)
        self.cam = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=CAMERA_COMPID)
        self.enabled = True  # False while the link is silenced by a fault
        self.sent = 0
        self.sent_bytes = 0
        self.received = 0
        self.bad = 0
        self.dropped = 0  # input over its budget (datagrams on UDP, frames on serial)
        self.replies_dropped = 0
        self.peers_refused = 0

    # ----- sending --------------------------------------------------------------------------------------
    def _arm_signing(self) -> None:
        """Point both encoders at the vehicle's current key (or none)."""
        key = self.signing.key
        for mav in (self.ap, self.cam):
            s = mav.signing
            s.secret_key = key
            s.sign_outgoing = key is not None
            s.link_id = self.link_id
            s.timestamp = max(int(s.timestamp), self.signing.check.timestamp, signing_timestamp())
        self._signing_version = self.signing.version

    def begin_reply(self, t: float) -> None:
        """What is sent until end_reply() answers an incoming message: drawn from the reply budget (sim
        time t)."""
        self._replying = True
        self._reply_t = t

    def end_reply(self) -> None:
        self._replying = False

    def _pack(self, cls, payload: bytes, camera: bool) -> bytes | None:
        """A message (pymavlink class `cls`, its full payload) framed from the autopilot or the camera, signed
        when the vehicle has a key; None when a reply is over the reply budget (counted)."""
        if self._replying and not self.replies.take(self._reply_t):
            self.replies_dropped += 1
            return None
        if self._signing_version != self.signing.version:
            self._arm_signing()
        mav = self.cam if camera else self.ap
        if mav.signing.sign_outgoing:
            # The signing clock follows the wall clock (pymavlink adds only 1 per frame): a receiver that
            # starts listening later must not find the stream more than a minute old.
            mav.signing.timestamp = max(int(mav.signing.timestamp), signing_timestamp())
        buf = frame(cls, payload, mav)
        mav.seq = (mav.seq + 1) % 256  # (pymavlink's pack() does not advance the sequence number either)
        return buf

    def send(self, msg, camera: bool = False) -> None:
        """Send `msg` (a pymavlink message object) from the autopilot or the camera (signed when the vehicle
        has a key). During a reply, only within the reply budget."""
        if self._open():
            self._send(type(msg), payload_of(msg), camera)

    def send_payload(self, cls, payload: bytes, camera: bool = False) -> None:
        """send() of a message given as its pymavlink class and full payload (cls.unpacker.pack of its fields in
        wire order): the periodic telemetry, without building a message object."""
        if self._open():
            self._send(cls, payload, camera)

    def _open(self) -> bool:
        raise NotImplementedError

    def _send(self, cls, payload: bytes, camera: bool) -> None:
        raise NotImplementedError

    def flush(self) -> None:
        """Send what is held back for coalescing (nothing on links that do not coalesce)."""

    def receive(self, warn: RateLimitedLog, t: float = 0.0) -> list:
        raise NotImplementedError

    def expire_peers(self, t: float) -> None:
        """Forget heartbeat peers silent for PEER_TIMEOUT (a point-to-point link has none)."""

    def fileno(self) -> int:
        raise NotImplementedError

    # ----- receiving ------------------------------------------------------------------------------------
    def _reject(self, warn: RateLimitedLog, why: str, m, addr: object) -> None:
        self.signing.rejected[why] += 1
        warn.warning((self.sysid, "auth", why, m.get_msgId()), "vehicle %d: %s %s from %s (system %d) ignored: "
                     "signing is on",
                     self.sysid, why, m.get_type(), addr, m.get_srcSystem())

    def _admit(self, m, warn: RateLimitedLog, addr: object) -> bool:
        """Signing policy for one parsed message; sets m.trusted (a genuine signed frame, or signing off)."""
        sg = self.signing
        if not sg.active:
            m.trusted = True
            return True
        frame = m.get_msgbuf()
        if frame_is_signed(frame):
            why = sg.check.verify(frame, m.get_srcSystem(), m.get_srcComponent())
            if why is None:
                m.trusted = True
                return True
            self._reject(warn, why, m, addr)
            return False
        if m.get_msgId() in UNSIGNED_ACCEPTED:
            m.trusted = False
            return True
        self._reject(warn, "unsigned", m, addr)
        return False

    def close(self) -> None:
        pass


class Link(LinkBase):
    """sysid's UDP socket, its configured destinations and its heartbeat peers."""

    kind = "udp"

    def __init__(self, sysid: int, dests: list[tuple[str, int]], local_port: int = 0,
                 host: str = "127.0.0.1", *, signing: VehicleSigning | None = None, link_id: int = 0,
                 usb: bool = False, coalesce: bool = False):
        super().__init__(sysid, signing=signing, link_id=link_id, usb=usb)
        self.coalesce = coalesce
        self._held: list[bytes] = []  # frames waiting for flush() (coalesce)
        self._held_bytes = 0
        self.datagrams = 0  # datagrams sent (one per destination)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.bind((host, local_port))
        self.sock.setblocking(False)
        self.default_dests = list(dict.fromkeys(dests))
        self.parsers: OrderedDict[tuple[str, int], mavlink2.MAVLink] = OrderedDict()
        self.talkers: dict[tuple[str, int], float] = {}  # heartbeat peer -> sim time of its last valid heartbeat
        self.targets = list(self.default_dests)
        self.inputs: dict[tuple[str, int], TokenBucket] = {STRANGERS: TokenBucket(INPUT_RATE, INPUT_BURST)}
        self.faults: LinkFaults | None = None  # loss and delay (agent_sim.faults), set by the simulator

    @property
    def local_port(self) -> int:
        return self.sock.getsockname()[1]

    def fileno(self) -> int:
        return self.sock.fileno()

    # ----- sending --------------------------------------------------------------------------------------
    def _open(self) -> bool:
        return self.enabled and bool(self.targets)

    def _send(self, cls, payload: bytes, camera: bool) -> None:
        """Frame the message and send it to every target. With `coalesce`, the frame waits for flush() (or
        goes out with those before it once DATAGRAM_MAX would be exceeded)."""
        buf = self._pack(cls, payload, camera)
        if buf is None:
            return
        if self.faults is not None and self.faults.active and not self.faults.out(buf):
            return  # lost, or on its way (release_due sends it)
        self._emit(buf)

    def release_due(self, t: float) -> None:
        """Send the frames delayed by the link's faults that are due by sim time t."""
        if self.faults is not None:
            for buf in self.faults.due("out", t):
                if self.enabled:
                    self._emit(buf)

    def _emit(self, buf: bytes) -> None:
        if self.coalesce:
            if self._held_bytes + len(buf) > DATAGRAM_MAX:
                self.flush()
            self._held.append(buf)
            self._held_bytes += len(buf)
            return
        self._sendto(buf, 1)

    def flush(self) -> None:
        """Send the frames held back (coalesce), in one datagram per target."""
        if not self._held:
            return
        held = self._held
        self._held, self._held_bytes = [], 0
        self._sendto(held[0] if len(held) == 1 else b"".join(held), len(held))

    def _sendto(self, data: bytes, frames: int) -> None:
        for dest in self.targets:
            try:
                self.sock.sendto(data, dest)
                self.sent += frames
                self.sent_bytes += len(data)
                self.datagrams += 1
            except OSError:
                # Nobody listening yet (ICMP port unreachable) or a full buffer: UDP semantics, drop it.
                pass

    # ----- peers ----------------------------------------------------------------------------------------
    def _parser_for(self, addr: tuple[str, int]) -> mavlink2.MAVLink:
        p = self.parsers.get(addr)
        if p is None:
            # No key on the parser: signatures are checked here (VehicleSigning), not by pymavlink.
            p = mavlink2.MAVLink(None, srcSystem=self.sysid, srcComponent=AUTOPILOT_COMPID)
            p.robust_parsing = True
            self.parsers[addr] = p
            if len(self.parsers) > MAX_PARSERS:
                self.parsers.popitem(last=False)
        else:
            self.parsers.move_to_end(addr)
        return p

    def _retarget(self) -> None:
        self.flush()  # what was sent before the change goes to those it was sent to
        self.targets = list(dict.fromkeys(self.default_dests + list(self.talkers)))

    def expire_peers(self, t: float) -> None:
        gone = [a for a, seen in self.talkers.items() if t - seen > PEER_TIMEOUT]
        for a in gone:
            del self.talkers[a]
            self.inputs.pop(a, None)
        if gone:
            self._retarget()

    def _learn(self, addr: tuple[str, int], t: float, warn: RateLimitedLog) -> None:
        """A valid HEARTBEAT from addr: answer it from now on (at most MAX_PEERS peers besides the configured
        destinations; when full, a new peer waits until one falls silent for PEER_TIMEOUT)."""
        if addr in self.talkers or addr in self.default_dests:
            if addr in self.talkers:
                self.talkers[addr] = t
            return
        self.expire_peers(t)
        if len(self.talkers) >= MAX_PEERS:
            self.peers_refused += 1
            warn.warning((self.sysid, "peers", self.usb), "vehicle %d: %d peers already answered; %s is not "
                         "(it is answered once one of them has sent no HEARTBEAT for %g s)", self.sysid,
                         MAX_PEERS, addr, PEER_TIMEOUT)
            return
        self.talkers[addr] = t
        self.inputs[addr] = TokenBucket(INPUT_RATE, INPUT_BURST, t)
        self._retarget()

    def _budget(self, addr: tuple[str, int]) -> TokenBucket:
        b = self.inputs.get(addr)
        if b is None:
            if addr in self.default_dests:
                b = self.inputs[addr] = TokenBucket(INPUT_RATE, INPUT_BURST)
            else:
                b = self.inputs[STRANGERS]
        return b

    # ----- receiving ------------------------------------------------------------------------------------
    def receive(self, warn: RateLimitedLog, t: float = 0.0) -> list:
        """Read what is waiting (non-blocking), within the input budgets at sim time t. Returns the valid,
        admitted messages (each with `.trusted`); warns about invalid input, counts what it drops."""
        out: list = []
        for _ in range(MAX_DATAGRAMS_PER_READ):
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                continue  # e.g. ECONNREFUSED reported for an earlier send
            if not self.enabled:
                continue  # a silenced vehicle hears nothing
            if not self._budget(addr).take(t):
                self.dropped += 1
                continue
            if self.faults is not None and self.faults.active and not self.faults.inbound((data, addr)):
                continue  # lost, or on its way (handled once due, below)
            self._parse(data, addr, t, warn, out)
        if self.faults is not None and self.enabled:
            for data, addr in self.faults.due("in", t):
                self._parse(data, addr, t, warn, out)
        return out

    def _parse(self, data: bytes, addr: tuple[str, int], t: float, warn: RateLimitedLog, out: list) -> None:
        """Parse one datagram from addr, admit its messages (signing) into `out`."""
        parser = self._parser_for(addr)
        try:
            msgs = parse_datagram(parser, data)
        except Exception as e:  # pymavlink raises a variety of errors on hostile input
            self.bad += 1
            warn.warning((self.sysid, "parse"), "vehicle %d: unparseable datagram from %s: %s",
                         self.sysid, addr, e)
            parser.buf = bytearray()
            parser.buf_index = 0
            return
        good = False
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                self.bad += 1
                warn.warning((self.sysid, "bad"), "vehicle %d: invalid MAVLink bytes from %s (%s)",
                             self.sysid, addr, getattr(m, "reason", "bad data"))
                continue
            if not self._admit(m, warn, addr):
                continue
            good = True
            out.append(m)
            if m.get_msgId() == MSG_ID_HEARTBEAT and m.trusted:
                self._learn(addr, t, warn)
        if good:
            self.received += 1

    def close(self) -> None:
        self._held.clear()
        self.sock.close()


def _set_speed(fd: int, baud: int) -> None:
    """Record the baud rate in a terminal's settings (a pseudo-terminal ignores it; `stty -F` shows it)."""
    speed = getattr(termios, f"B{baud}", None)
    if speed is None:
        return
    attrs = termios.tcgetattr(fd)
    attrs[4] = attrs[5] = speed
    termios.tcsetattr(fd, termios.TCSANOW, attrs)


class SerialLink(LinkBase):
    """sysid's MAVLink link on a serial device at `baud` (8N1), with the radio's byte budget in each
    direction (module docstring). `device` None: a new pseudo-terminal pair, the master end kept as the
    vehicle's radio and the slave end (`self.device`, e.g. /dev/pts/7) left for the client to open; the
    simulator holds the slave open too, so the master never sees a hang-up when a client closes it. Else
    an existing device (a USB-serial cable), opened with pyserial, exclusively. `clock()` is the sim time
    the outgoing budget is drawn at; `warn` gets the rate-limited drop warnings."""

    kind = "serial"

    def __init__(self, sysid: int, baud: int, device: str | None = None, *, clock: Callable[[], float],
                 warn: RateLimitedLog | None = None, signing: VehicleSigning | None = None, link_id: int = 0):
        super().__init__(sysid, signing=signing, link_id=link_id)
        if not 50 <= baud <= 4_000_000:
            raise ValueError(f"vehicle {sysid}: baud rate {baud} outside 50..4000000")
        self.baud = baud
        self.capacity = baud / 10.0  # [bytes / s sim] 8N1: a start bit, 8 data bits, a stop bit
        self.burst = max(self.capacity * SERIAL_BURST_S, float(MAX_FRAME))
        self.tx_budget = TokenBucket(self.capacity, self.burst)
        self.rx_budget = TokenBucket(self.capacity, self.burst)
        self._clock = clock
        self._warn = warn if warn is not None else RateLimitedLog()
        self.pty = device is None
        self._port = None  # the pyserial port of an existing device
        self._slave = -1
        self.fd = -1
        if device is None:
            master, slave = os.openpty()
            try:
                tty.setraw(master)
                tty.setraw(slave)
                _set_speed(slave, baud)
                os.set_blocking(master, False)
                os.set_inheritable(master, False)
                os.set_inheritable(slave, False)
                self.device = os.ttyname(slave)
            except BaseException:
                os.close(master)
                os.close(slave)
                raise
            self.fd, self._slave = master, slave
        else:
            import serial  # pyserial: a dependency, needed only for real devices

            try:
                self._port = serial.Serial(device, baud, timeout=0, write_timeout=0, exclusive=True)
            except (serial.SerialException, ValueError) as e:
                raise OSError(f"vehicle {sysid}: cannot open serial device {device}: {e}") from None
            self.device = device
            self.fd = self._port.fileno()
            os.set_blocking(self.fd, False)
            # VMIN 1 (pyserial sets 0 for timeout=0): a read with nothing waiting is EAGAIN, so an empty read
            # means the device hung up (unplugged).
            attrs = termios.tcgetattr(self.fd)
            attrs[6][termios.VMIN], attrs[6][termios.VTIME] = 1, 0
            termios.tcsetattr(self.fd, termios.TCSANOW, attrs)
        self.parser = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=AUTOPILOT_COMPID)
        self.parser.robust_parsing = True  # one byte stream: a bad byte costs a resync, not the link
        self._out: deque[bytes] = deque()  # whole frames not yet written (the device's buffer was full)
        self._out_off = 0  # bytes of _out[0] already written
        self._out_bytes = 0
        self.broken: str | None = None  # why the device is unusable (unplugged), None while it works
        self.tx_dropped = 0  # frames over the outgoing byte budget, dropped whole
        self.tx_dropped_types: Counter[str] = Counter()  # of them, by message name
        self.tx_dropped_bytes = 0
        self.unread = 0  # frames dropped because the other end does not read (device buffer and queue full)
        self.unread_bytes = 0
        self.rx_bytes = 0  # bytes read from the device
        self.rx_frames = 0  # frames within the incoming budget and admitted
        self.rx_dropped_bytes = 0  # of the frames over the incoming budget (counted in `dropped`)

    @property
    def url(self) -> str:
        """The link string a client opens: serial:DEVICE:BAUD (protocol.links)."""
        return f"serial:{self.device}:{self.baud}"

    def fileno(self) -> int:
        return self.fd

    # ----- sending --------------------------------------------------------------------------------------
    def _open(self) -> bool:
        return self.enabled and not self.broken

    def _send(self, cls, payload: bytes, camera: bool) -> None:
        """Frame the message and write it to the device if it fits the outgoing byte budget at the current sim
        time; beyond it the frame is dropped whole and counted (a radio has no more air time)."""
        buf = self._pack(cls, payload, camera)
        if buf is None:
            return
        n = len(buf)
        if not self.tx_budget.take(self._clock(), n):
            self.tx_dropped += 1
            self.tx_dropped_bytes += n
            self.tx_dropped_types[cls.msgname] += 1
            self._warn.warning((self.sysid, "serial budget"), "vehicle %d: %s carries %d bytes/s: frames beyond it "
                               "dropped (%d frames, %d bytes so far)", self.sysid, self.url, int(self.capacity),
                               self.tx_dropped, self.tx_dropped_bytes)
            return
        if self._out_bytes + n > SERIAL_PENDING_MAX:
            self._flush()
            if self._out_bytes + n > SERIAL_PENDING_MAX:
                self.unread += 1
                self.unread_bytes += n
                return
        self._out.append(buf)
        self._out_bytes += n
        self.sent += 1
        self.sent_bytes += n
        self._flush()

    def _flush(self) -> None:
        """Write queued frames until the device takes no more (never blocks; a frame written in part is
        finished first next time, so the byte stream only ever holds whole frames)."""
        while self._out:
            head = self._out[0]
            try:
                n = os.write(self.fd, memoryview(head)[self._out_off:])
            except (BlockingIOError, InterruptedError):
                return
            except OSError as e:
                self._fail(f"write failed: {e}")
                return
            self._out_off += n
            self._out_bytes -= n
            if self._out_off >= len(head):
                self._out.popleft()
                self._out_off = 0

    def _fail(self, why: str) -> None:
        if self.broken is None:
            self.broken = why
            log.warning("vehicle %d: serial device %s unusable (%s): its link is dead", self.sysid, self.device, why)
        self._out.clear()
        self._out_off = self._out_bytes = 0

    # ----- receiving ------------------------------------------------------------------------------------
    def receive(self, warn: RateLimitedLog, t: float = 0.0) -> list:
        """Write what is queued, then read what is waiting (non-blocking) and parse it; frames beyond the
        incoming byte budget at sim time t are dropped whole and counted. Returns the valid, admitted
        messages (each with `.trusted`)."""
        if self.broken:
            return []
        self._flush()
        out = []
        for _ in range(SERIAL_READS_PER_POLL):
            try:
                data = os.read(self.fd, SERIAL_READ)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as e:
                if e.errno == errno.EAGAIN:
                    break
                self._fail(f"read failed: {e}")
                break
            if not data:
                self._fail("end of file: the device hung up")
                break
            if not self.enabled:
                continue  # a silenced vehicle hears nothing
            self.rx_bytes += len(data)
            try:
                msgs = self.parser.parse_buffer(data) or []
            except Exception as e:  # pymavlink raises a variety of errors on hostile input
                self.bad += 1
                warn.warning((self.sysid, "parse"), "vehicle %d: unparseable bytes on %s: %s", self.sysid,
                             self.device, e)
                self.parser.buf = bytearray()
                self.parser.buf_index = 0
                continue
            for m in msgs:
                if m.get_type() == "BAD_DATA":
                    self.bad += 1
                    warn.warning((self.sysid, "bad"), "vehicle %d: invalid MAVLink bytes on %s (%s)",
                                 self.sysid, self.device, getattr(m, "reason", "bad data"))
                    continue
                n = len(m.get_msgbuf())
                if not self.rx_budget.take(t, n):
                    self.dropped += 1
                    self.rx_dropped_bytes += n
                    warn.warning((self.sysid, "serial rx budget"), "vehicle %d: more arrives on %s than %d bytes/s: "
                                 "frames beyond it lost (%d frames, %d bytes so far)", self.sysid, self.url,
                                 int(self.capacity), self.dropped, self.rx_dropped_bytes)
                    continue
                if not self._admit(m, warn, self.device):
                    continue
                self.rx_frames += 1
                self.received += 1
                out.append(m)
        return out

    def stats(self, t: float) -> dict:
        """Counters and rates of this link (bytes per second of sim time t)."""
        per_s = 1.0 / t if t > 0 else 0.0
        return {"sysid": self.sysid, "device": self.device, "pty": self.pty, "baud": self.baud,
                "budget_bytes_per_s": self.capacity, "burst_bytes": self.burst,
                "sent_frames": self.sent, "sent_bytes": self.sent_bytes, "sent_bytes_per_s": self.sent_bytes * per_s,
                "dropped_frames": self.tx_dropped, "dropped_bytes": self.tx_dropped_bytes,
                "dropped_types": dict(self.tx_dropped_types.most_common()),
                "unread_frames": self.unread, "unread_bytes": self.unread_bytes,
                "received_frames": self.rx_frames, "received_bytes": self.rx_bytes,
                "received_bytes_per_s": self.rx_bytes * per_s, "rx_dropped_frames": self.dropped,
                "rx_dropped_bytes": self.rx_dropped_bytes, "bad": self.bad, "broken": self.broken}

    def close(self) -> None:
        if self._port is not None:
            try:
                self._port.close()
            except OSError:
                pass
            self._port = None
            self.fd = -1
        for attr in ("fd", "_slave"):
            fd = getattr(self, attr)
            if fd >= 0:
                try:
                    os.close(fd)
                except OSError:
                    pass
                setattr(self, attr, -1)
