"""MAVLink link strings as users write them: one pure parser for every form MAVSDK, pymavlink and MAVProxy
users paste, and the pymavlink connection each one means.

`parse_link(text)` returns a `Link(kind, host, port, device, baud)`; `str(link)` is the project's own
canonical form, `link.pymavlink()` the `mavutil.mavlink_connection` string. A string that is not a link,
or that names a link this supervisor cannot open, raises `LinkSyntaxError` (a ValueError) saying why and
what to write instead. Nothing is opened or resolved here.

Kinds (who opens the socket, and where the vehicle's messages go):

    udpin    we listen on HOST:PORT (UDP); the vehicle (PX4 SITL, mavlink-router) sends there, we answer the
             address it sends from. HOST 0.0.0.0 listens on every interface.
    udpout   we send to HOST:PORT (UDP) first; the vehicle answers us.
    tcp      we connect to a TCP server at HOST:PORT (PX4 SITL's 4560 is the simulator's, not this: a
             mavlink-router or a companion computer's TCP server, e.g. 5760).
    tcpin    we are the TCP server on HOST:PORT; the vehicle side connects.
    serial   a serial device (a telemetry radio, a USB cable) at BAUD bits/s, 8N1. Without a baud: 57600,
             the telemetry radios' default.

Forms accepted (left: what users paste; right: the kind and its canonical form):

    MAVSDK (connection URLs, `add_any_connection`, `System.connect(system_address=...)`):
      udpin://0.0.0.0:14540      udpin  udpin:0.0.0.0:14540         (listen; MAVSDK 2 and 3)
      udpin://:14540             udpin  udpin:0.0.0.0:14540         (empty host: every interface)
      udp://:14540               udpin  udpin:0.0.0.0:14540         (MAVSDK's old form, empty host or 0.0.0.0:
      udp://0.0.0.0:14540        udpin  udpin:0.0.0.0:14540          listen)
      udpout://HOST:PORT         udpout udpout:HOST:PORT            (send; 0.0.0.0 is refused, as MAVSDK does)
      tcp://HOST:PORT            tcp    tcp:HOST:PORT               (connect; MAVSDK's old form)
      tcpout://HOST:PORT         tcp    tcp:HOST:PORT
      tcpin://HOST:PORT          tcpin  tcpin:HOST:PORT             (tcp://:PORT and tcp://0.0.0.0:PORT too)
      serial:///dev/ttyUSB0:57600          serial  serial:/dev/ttyUSB0:57600
      serial_flowcontrol:///dev/ttyUSB0:57600  serial with RTS/CTS (flow_control = True)
    pymavlink (`mavutil.mavlink_connection`) and MAVProxy (`--master`, `--out`):
      udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT   as themselves
      udp:HOST:PORT              udpin  (pymavlink's legacy form listens: `--master=udp:127.0.0.1:14550`)
      tcpout:HOST:PORT           tcp    (MAVProxy's connect form)
      HOST:PORT                  udpin  (a bare address: pymavlink listens on it)
      /dev/ttyACM0               serial serial:/dev/ttyACM0:57600   (a bare device: MAVProxy, pymavlink)
      /dev/ttyUSB0,57600         serial serial:/dev/ttyUSB0:57600   (MAVProxy's DEVICE,BAUD)
      /dev/ttyUSB0:57600         serial serial:/dev/ttyUSB0:57600   (MAVROS' DEVICE:BAUD)
    this project's own:
      serial:/dev/ttyUSB0:57600, serial:/dev/ttyUSB0 (57600), serial:/dev/ttyUSB0,57600

Refused, with the reason: `udp://HOST:PORT` with any other host (MAVSDK 1 and 2 listen on HOST, MAVSDK 3
sends to it: write udpin:// or udpout://), Windows port names (`COM3`, `serial://COM3:57600`: this is a
Linux program; a USB radio is /dev/ttyUSB0 or /dev/ttyACM0), MAVROS' `udp://BIND@REMOTE`, broadcast and
multicast (`udpbcast:`, `mcast:`, `udp-b://`), IPv6 addresses (pymavlink splits on ':'), files and logs,
websockets and unix sockets, a port outside 1..65535, a baud outside 50..4000000, a relative device path.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

__all__ = ["DEFAULT_BAUD", "KINDS", "Link", "LinkSyntaxError", "parse_link"]

DEFAULT_BAUD = 57600  # telemetry radios (SiK) ship at 57600 8N1
MAX_BAUD = 4_000_000  # what Linux serial drivers accept at most
MIN_BAUD = 50
KINDS = ("udpin", "udpout", "tcp", "tcpin", "serial")

_FORMS = ("udpin://HOST:PORT, udp://:PORT, udpout://HOST:PORT, tcp://HOST:PORT, tcpin://HOST:PORT, "
          "serial:///dev/ttyUSB0:57600 (MAVSDK); udpin:HOST:PORT, udpout:HOST:PORT, tcp:HOST:PORT, "
          "tcpin:HOST:PORT, /dev/ttyUSB0,57600 (pymavlink, MAVProxy); serial:/dev/ttyUSB0:57600")
_HOST = re.compile(r"[A-Za-z0-9_]([A-Za-z0-9_.-]*[A-Za-z0-9_])?")
_WINDOWS = re.compile(r"(?i)com\d+([,:]\d*)?")
# Prefixes pymavlink or other tools know that this supervisor does not open, and why.
_UNSUPPORTED = {
    "udpbcast": "UDP broadcast", "mcast": "UDP multicast", "udp-b": "UDP broadcast (MAVROS)",
    "udp-pb": "UDP broadcast (MAVROS)", "tcp-l": "a MAVROS TCP server (write tcpin:HOST:PORT)",
    "serial-hwfc": "MAVROS' serial with flow control (write serial_flowcontrol:///dev/X:BAUD)",
    "uds": "a unix domain socket", "unix": "a unix domain socket", "ws": "a websocket", "wss": "a websocket",
    "wsserver": "a websocket server", "csv": "a CSV log", "file": "a log file",
}


class LinkSyntaxError(ValueError):
    """A link string that is not a link this supervisor can open: `text` (the string) and `why` (the reason and
    what to write instead); str() is both."""

    def __init__(self, why: str, text: str | None = None):
        self.text, self.why = text, why
        super().__init__(why if text is None else f"{text!r} is not a MAVLink link this supervisor can open: {why}")


@dataclass(frozen=True)
class Link:
    """One MAVLink link. kind: one of KINDS. host/port for the network kinds, device/baud for serial."""

    kind: str
    host: str | None = None
    port: int | None = None
    device: str | None = None
    baud: int | None = None
    flow_control: bool = False  # serial only: RTS/CTS (MAVSDK's serial_flowcontrol://)

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise LinkSyntaxError(f"link kind {self.kind!r} is not one of {', '.join(KINDS)}")
        if self.kind == "serial":
            if not self.device or self.baud is None or self.host is not None or self.port is not None:
                raise LinkSyntaxError("a serial link has a device and a baud rate, no host or port")
        elif not self.host or self.port is None or self.device is not None or self.baud is not None:
            raise LinkSyntaxError(f"a {self.kind} link has a host and a port, no device or baud rate")

    @property
    def is_serial(self) -> bool:
        return self.kind == "serial"

    @property
    def listens(self) -> bool:
        """We wait for the other side (udpin, tcpin)."""
        return self.kind in ("udpin", "tcpin")

    @property
    def key(self) -> str:
        """What identifies the physical link: agents whose links have the same key share one connection
        (a serial device is one radio whatever its spelling; a network link is its canonical string)."""
        return f"serial:{self.device}" if self.is_serial else str(self)

    def pymavlink(self) -> str:
        """The `mavutil.mavlink_connection` string. Serial links give MAVProxy's `DEVICE,BAUD`, which
        pymavlink's serial class splits; a device path with ':' in it (some /dev/serial/by-path names) is
        read as UDP by mavlink_connection, so open those with `mavutil.mavserial(device, baud)`."""
        if self.is_serial:
            return f"{self.device},{self.baud}"
        return f"{self.kind}:{self.host}:{self.port}"

    def __str__(self) -> str:
        if self.is_serial:
            return f"serial:{self.device}:{self.baud}"
        return f"{self.kind}:{self.host}:{self.port}"


def _fail(text: str, why: str) -> LinkSyntaxError:
    return LinkSyntaxError(why, text)


def _port(text: str, value: str) -> int:
    if not value.isdigit() or not 1 <= int(value) <= 65535:
        raise _fail(text, f"port {value!r} must be a number within 1..65535")
    return int(value)


def _baud(text: str, value: str) -> int:
    if not value.isdigit() or not MIN_BAUD <= int(value) <= MAX_BAUD:
        raise _fail(text, f"baud rate {value!r} must be a number within {MIN_BAUD}..{MAX_BAUD}")
    return int(value)


def _host_port(text: str, rest: str, kind: str) -> tuple[str, int]:
    """HOST:PORT (HOST may be empty for the listening kinds: every interface)."""
    if "@" in rest:
        raise _fail(text, "MAVROS' BIND@REMOTE form is not supported: write udpin://BIND:PORT (we listen) or "
                    "udpout://REMOTE:PORT (we send)")
    if rest.startswith("[") or rest.count(":") > 1:
        raise _fail(text, "IPv6 addresses are not supported (pymavlink splits HOST:PORT at ':'): use an IPv4 "
                    "address or a host name")
    host, sep, port = rest.rpartition(":")
    if not sep:
        raise _fail(text, f"expected HOST:PORT after the {kind} prefix")
    if not host:
        if kind not in ("udpin", "tcpin"):
            raise _fail(text, f"a {kind} link needs the host to reach (HOST:PORT)")
        host = "0.0.0.0"
    if not _HOST.fullmatch(host):
        raise _fail(text, f"host {host!r} is not an IPv4 address or a host name")
    if host == "0.0.0.0" and kind in ("udpout", "tcp"):
        raise _fail(text, "0.0.0.0 is where one listens, not an address to send to: write the vehicle's "
                    "address (127.0.0.1 for this machine), or udpin/tcpin to listen")
    return host, _port(text, port)


def _serial(text: str, rest: str, *, flow_control: bool = False) -> Link:
    """DEVICE, DEVICE:BAUD or DEVICE,BAUD; DEVICE an absolute path."""
    if _WINDOWS.fullmatch(rest):
        raise _fail(text, f"{rest.split(',')[0].split(':')[0]} is a Windows serial port name; this supervisor "
                    "runs on Linux, where a USB telemetry radio is /dev/ttyUSB0 (FTDI) or /dev/ttyACM0 (USB CDC, "
                    "e.g. an autopilot's own USB port): serial:/dev/ttyUSB0:57600")
    device, baud = rest, str(DEFAULT_BAUD)
    for sep in (",", ":"):
        head, found, tail = rest.rpartition(sep)
        if found and head and (tail.isdigit() or (sep == "," and tail)):
            device, baud = head, tail
            break
    if not device.startswith("/"):
        raise _fail(text, f"serial device {device!r} must be an absolute path such as /dev/ttyUSB0")
    if any(ch.isspace() for ch in device) or "," in device or device.endswith(("/", ":")):
        raise _fail(text, f"serial device {device!r} is not a device path (a space, a ',' or a trailing '/' "
                    "or ':')")
    return Link("serial", device=device, baud=_baud(text, baud), flow_control=flow_control)


def parse_link(text: str) -> Link:
    """The link a MAVLink connection string means (the forms are in the module docstring).
    Raises LinkSyntaxError saying why a string is refused."""
    if not isinstance(text, str):
        raise LinkSyntaxError(f"a link is a string, got {type(text).__name__}")
    s = text.strip()
    if not s:
        raise _fail(text, f"it is empty; expected one of: {_FORMS}")
    if _WINDOWS.fullmatch(s):
        return _serial(text, s)  # raises: a Windows port name
    if s.startswith("["):
        raise _fail(text, "IPv6 addresses are not supported (pymavlink splits HOST:PORT at ':'): use an IPv4 "
                    "address or a host name")
    if "://" in s:
        scheme, _, rest = s.partition("://")
        scheme = scheme.lower()
        if scheme in ("serial", "serial_flowcontrol"):
            return _serial(text, rest, flow_control=scheme == "serial_flowcontrol")
        if scheme == "udp":
            host = rest.rpartition(":")[0] if ":" in rest else rest
            if host not in ("", "0.0.0.0") and "@" not in rest:
                raise _fail(text, "udp://HOST:PORT listens on HOST in MAVSDK 1 and 2 but sends to HOST in MAVSDK 3: "
                            "write udpin://HOST:PORT (we listen) or udpout://HOST:PORT (we send)")
            return Link("udpin", *_host_port(text, rest, "udpin"))
        if scheme == "tcp":
            host = rest.rpartition(":")[0]
            kind = "tcpin" if host in ("", "0.0.0.0") else "tcp"
            return Link(kind, *_host_port(text, rest, kind))
        mapped = {"udpin": "udpin", "udpout": "udpout", "tcpin": "tcpin", "tcpout": "tcp"}.get(scheme)
        if mapped is None:
            what = _UNSUPPORTED.get(scheme)
            why = f"{scheme}:// is {what}, which this supervisor does not open" if what else \
                f"unknown scheme {scheme}://"
            raise _fail(text, f"{why}; expected one of: {_FORMS}")
        return Link(mapped, *_host_port(text, rest, mapped))
    if s.startswith("/"):
        return _serial(text, s)
    prefix, sep, rest = s.partition(":")
    low = prefix.lower()
    if sep and low == "serial":
        return _serial(text, rest)
    if sep and low in ("udpin", "udpout", "udp", "tcp", "tcpin", "tcpout"):
        kind = {"udp": "udpin", "tcpout": "tcp"}.get(low, low)
        return Link(kind, *_host_port(text, rest, kind))
    if sep and low in _UNSUPPORTED:
        raise _fail(text, f"{low}: is {_UNSUPPORTED[low]}, which this supervisor does not open; expected one of: "
                    f"{_FORMS}")
    if sep and _HOST.fullmatch(prefix) and rest.isdigit():
        return Link("udpin", *_host_port(text, s, "udpin"))  # pymavlink: a bare HOST:PORT listens
    if s.lower().endswith((".tlog", ".bin", ".log", ".px4log")):
        raise _fail(text, "a log file is not a vehicle link (gcs replay reads logs)")
    raise _fail(text, f"expected one of: {_FORMS}")
