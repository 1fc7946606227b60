"""The MAVLink mapping both sides use: ids, ports, commands, setpoint type masks.

Conventions follow PX4 SITL: vehicle i (0-based) has system id i+1, its autopilot is component 1 and
its camera component 100; it sends to the offboard client at UDP 127.0.0.1:(14540 + i) and to a
ground station at 127.0.0.1:14550.
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import math
import os
import string
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .files import private_file_problem
from .frames import yaw_enu_to_ned

__all__ = [
    "AUTOPILOT_COMPID", "CAMERA_COMPID", "DEFAULT_BASE_PORT", "DEFAULT_GCS_PORT", "GCS_HEARTBEAT_PERIOD",
    "GCS_SYSID", "GcsHeartbeat", "MAV_AUTOPILOT_INVALID", "MAV_SEVERITY_CRITICAL", "MAV_SEVERITY_INFO",
    "MAV_SEVERITY_WARNING", "MAV_STATE_ACTIVE", "MAV_TYPE_GCS",
    "MAV_FRAME_BODY_NED", "MAV_FRAME_BODY_OFFSET_NED", "MAV_FRAME_LOCAL_NED", "MAV_FRAME_LOCAL_OFFSET_NED",
    "MavCmd", "MavResult", "TYPE_MASK_POSITION", "TYPE_MASK_VELOCITY", "TYPE_MASK_VELOCITY_YAW",
    "TypeMask", "VelocitySetpoint", "client_port", "interval_us", "sysid_for_index", "velocity_setpoint",
    "MAVLINK_IFLAG_SIGNED", "MSG_ID_SETUP_SIGNING", "SIGNING_KEY_BYTES", "SignatureCheck", "SigningKeyError",
    "UNSIGNED_ACCEPTED", "check_private_file", "frame_is_signed", "install_signing", "load_signing_keys",
    "parse_signing_keys", "signing_timestamp", "write_signing_key",
]

AUTOPILOT_COMPID = 1
CAMERA_COMPID = 100
GCS_SYSID = 255
DEFAULT_BASE_PORT = 14540
DEFAULT_GCS_PORT = 14550

# The ground station's HEARTBEAT (what QGroundControl sends): PX4 treats it as its data link. Without one
# it refuses to arm; when it stops for COM_DL_LOSS_T while armed it runs its NAV_DLL_ACT failsafe.
MAV_TYPE_GCS = 6
MAV_AUTOPILOT_INVALID = 8
MAV_STATE_ACTIVE = 4
GCS_HEARTBEAT_PERIOD = 1.0  # [s] 1 Hz, as QGroundControl and MAVSDK
# STATUSTEXT severities (MAV_SEVERITY) PX4 uses for its preflight and failsafe messages.
MAV_SEVERITY_CRITICAL = 2
MAV_SEVERITY_WARNING = 4
MAV_SEVERITY_INFO = 6

MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_LOCAL_OFFSET_NED = 7
MAV_FRAME_BODY_NED = 8
MAV_FRAME_BODY_OFFSET_NED = 9


@dataclass(frozen=True)
class GcsHeartbeat:
    """The fields of a ground station's HEARTBEAT, in pymavlink's `heartbeat_send` order."""

    type: int = MAV_TYPE_GCS
    autopilot: int = MAV_AUTOPILOT_INVALID
    base_mode: int = 0
    custom_mode: int = 0
    system_status: int = MAV_STATE_ACTIVE

    def as_args(self) -> tuple[int, int, int, int, int]:
        return self.type, self.autopilot, self.base_mode, self.custom_mode, self.system_status


def sysid_for_index(i: int) -> int:
    """0-based vehicle index -> MAVLink system id (1..254)."""
    if not 0 <= i <= 253:
        raise ValueError(f"vehicle index must be within [0, 253], got {i}")
    return i + 1


def client_port(i: int, base_port: int = DEFAULT_BASE_PORT) -> int:
    """UDP port where the offboard client of vehicle i listens (PX4 SITL convention)."""
    port = base_port + i
    if not 1 <= port <= 65535:
        raise ValueError(f"port {port} for vehicle {i} is outside 1..65535")
    return port


class MavCmd(enum.IntEnum):
    """The MAV_CMD values the project sends or answers."""

    NAV_RETURN_TO_LAUNCH = 20
    NAV_LAND = 21
    NAV_TAKEOFF = 22
    DO_SET_MODE = 176
    COMPONENT_ARM_DISARM = 400
    GET_MESSAGE_INTERVAL = 510
    SET_MESSAGE_INTERVAL = 511
    REQUEST_MESSAGE = 512
    REQUEST_AUTOPILOT_CAPABILITIES = 520
    REQUEST_CAMERA_INFORMATION = 521
    REQUEST_CAMERA_SETTINGS = 522
    REQUEST_CAMERA_CAPTURE_STATUS = 527
    SET_CAMERA_ZOOM = 531


class MavResult(enum.IntEnum):
    """MAV_RESULT of COMMAND_ACK."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5


class TypeMask(enum.IntFlag):
    """POSITION_TARGET_TYPEMASK bits of SET_POSITION_TARGET_LOCAL_NED: a set bit means 'ignore this field'."""

    X_IGNORE = 1
    Y_IGNORE = 2
    Z_IGNORE = 4
    VX_IGNORE = 8
    VY_IGNORE = 16
    VZ_IGNORE = 32
    AX_IGNORE = 64
    AY_IGNORE = 128
    AZ_IGNORE = 256
    FORCE_SET = 512
    YAW_IGNORE = 1024
    YAW_RATE_IGNORE = 2048


POSITION_BITS = TypeMask.X_IGNORE | TypeMask.Y_IGNORE | TypeMask.Z_IGNORE
VELOCITY_BITS = TypeMask.VX_IGNORE | TypeMask.VY_IGNORE | TypeMask.VZ_IGNORE
ACCEL_BITS = TypeMask.AX_IGNORE | TypeMask.AY_IGNORE | TypeMask.AZ_IGNORE

# Velocity only: position, acceleration, yaw and yaw rate ignored (0b110111000111).
TYPE_MASK_VELOCITY = int(POSITION_BITS | ACCEL_BITS | TypeMask.YAW_IGNORE | TypeMask.YAW_RATE_IGNORE)
# Velocity and yaw (what MAVSDK's set_velocity_ned sends, 0b100111000111).
TYPE_MASK_VELOCITY_YAW = int(POSITION_BITS | ACCEL_BITS | TypeMask.YAW_RATE_IGNORE)
# Position only, with yaw.
TYPE_MASK_POSITION = int(VELOCITY_BITS | ACCEL_BITS | TypeMask.YAW_RATE_IGNORE)
assert TYPE_MASK_VELOCITY == 3527 and TYPE_MASK_VELOCITY_YAW == 2503


def interval_us(rate_hz: float) -> int:
    """Stream rate [Hz] -> MAV_CMD_SET_MESSAGE_INTERVAL param2 [us]; rate 0 -> -1 (stop the stream)."""
    if not math.isfinite(rate_hz) or rate_hz < 0:
        raise ValueError(f"rate_hz must be finite and >= 0, got {rate_hz!r}")
    return -1 if rate_hz == 0 else round(1e6 / rate_hz)


@dataclass(frozen=True)
class VelocitySetpoint:
    """The fields of one velocity SET_POSITION_TARGET_LOCAL_NED, already in NED: [m/s], yaw [rad]."""

    type_mask: int
    coordinate_frame: int
    vx: float
    vy: float
    vz: float
    yaw: float

    def as_kwargs(self) -> dict[str, float | int]:
        """Keyword arguments for pymavlink's `set_position_target_local_ned_send` (targets excluded)."""
        return {"coordinate_frame": self.coordinate_frame, "type_mask": self.type_mask, "x": 0.0, "y": 0.0,
                "z": 0.0, "vx": self.vx, "vy": self.vy, "vz": self.vz, "afx": 0.0, "afy": 0.0, "afz": 0.0,
                "yaw": self.yaw, "yaw_rate": 0.0}


def velocity_setpoint(v_enu: ArrayLike, yaw_enu: float | None = None) -> VelocitySetpoint:
    """A world-frame velocity `v_enu: shape=(3,) [m/s]` (and optional ENU heading [rad]) -> NED setpoint.

    Raises ValueError for a non-finite component, so that a NaN from the controller never reaches a vehicle.
    """
    v = np.asarray(v_enu, dtype=np.float64)
    if v.shape != (3,):
        raise ValueError(f"v_enu must be 3 finite numbers, got {v_enu!r}")
    east, north, up = v.tolist()  # (enu_to_ned on three floats, without its arrays: once per vehicle a step)
    if not (math.isfinite(east) and math.isfinite(north) and math.isfinite(up)):
        raise ValueError(f"v_enu must be 3 finite numbers, got {v_enu!r}")
    if yaw_enu is None:
        return VelocitySetpoint(TYPE_MASK_VELOCITY, MAV_FRAME_LOCAL_NED, north, east, -up, 0.0)
    if not math.isfinite(yaw_enu):
        raise ValueError(f"yaw_enu must be finite, got {yaw_enu!r}")
    yaw = float(yaw_enu_to_ned(yaw_enu))
    return VelocitySetpoint(TYPE_MASK_VELOCITY_YAW, MAV_FRAME_LOCAL_NED, north, east, -up, yaw)


# ----- MAVLink 2 signing (https://mavlink.io/en/guide/message_signing.html) -------------------------------
# A signed frame carries 13 more bytes: link id (1), timestamp (6, 10 us units since 2015-01-01 GMT) and the
# first 6 bytes of sha256(secret key + the frame up to and including the timestamp). A receiver keeps the
# newest timestamp of each stream (link id, system, component) and rejects a frame that is not newer (a
# replay); a stream it has not seen yet is accepted if it is at most one minute behind its own timestamp.

SIGNING_KEY_BYTES = 32
SIGNING_EPOCH = 1420070400  # [s] 2015-01-01 00:00 GMT on the Unix clock
SIGNATURE_BYTES = 13
MAVLINK_IFLAG_SIGNED = 0x01
NEW_STREAM_WINDOW = 6_000_000  # [10 us] one minute: how far behind a new stream may start
MSG_ID_HEARTBEAT = 0
MSG_ID_RADIO_STATUS = 109
MSG_ID_SETUP_SIGNING = 256
# What PX4 accepts unsigned while signing is active, on every link (mavlink_sign_control.cpp, PX4 main):
# HEARTBEAT (link discovery) and RADIO_STATUS (a telemetry radio cannot sign).
UNSIGNED_ACCEPTED = frozenset({MSG_ID_HEARTBEAT, MSG_ID_RADIO_STATUS})
MAX_KEY_FILE_BYTES = 64 * 1024


class SigningKeyError(ValueError):
    """A signing key file that cannot be used (missing, readable by others, not a 32-byte key)."""


def signing_timestamp(now: float | None = None) -> int:
    """The signing clock: 10 us units since 2015-01-01 GMT (never negative)."""
    t = time.time() if now is None else now
    return max(0, int((t - SIGNING_EPOCH) * 100_000))


def parse_signing_keys(data: bytes, where: str = "key") -> list[bytes]:
    """Keys from a key file's bytes: exactly 32 raw bytes (one key), or text with one key per line as 64 hex
    digits (blank lines and `#` comments ignored). Raises SigningKeyError naming `where`."""
    if len(data) == SIGNING_KEY_BYTES:
        try:
            text = data.decode("ascii")
        except UnicodeDecodeError:
            return [bytes(data)]
        if not all(c in string.hexdigits + " \t\r\n#" for c in text):
            return [bytes(data)]  # 32 raw bytes that happen to be ASCII
    try:
        text = data.decode("ascii")
    except UnicodeDecodeError:
        raise SigningKeyError(f"{where}: not a signing key (expected 32 raw bytes or 64 hex digits per line, "
                              f"got {len(data)} bytes)") from None
    keys = []
    for n, line in enumerate(text.splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        if len(line) != 2 * SIGNING_KEY_BYTES or not all(c in string.hexdigits for c in line):
            raise SigningKeyError(f"{where}: line {n} is not a signing key (expected {2 * SIGNING_KEY_BYTES} hex "
                                  f"digits, got {len(line)} characters)")
        keys.append(bytes.fromhex(line))
    if not keys:
        raise SigningKeyError(f"{where}: no signing key in it")
    return keys


def check_private_file(path: Path) -> os.stat_result:
    """The stat of `path` if it is a regular file of this user that nobody else may read or write; else
    SigningKeyError with the reason (and the chmod that fixes it)."""
    st, why = private_file_problem(path)
    if st is None:
        raise SigningKeyError(f"{path}: cannot read the key file: {why}")
    if why is not None:
        raise SigningKeyError(f"{path}: a key file must be private: {why}")
    if st.st_size > MAX_KEY_FILE_BYTES:
        raise SigningKeyError(f"{path}: {st.st_size} bytes, too large for a key file")
    return st


def load_signing_keys(path: str | Path) -> list[bytes]:
    """The key(s) of a key file (see parse_signing_keys), after check_private_file."""
    p = Path(path).expanduser()
    check_private_file(p)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise SigningKeyError(f"{p}: cannot read the key file: {exc.strerror or exc}") from None
    return parse_signing_keys(data, str(p))


def write_signing_key(path: str | Path, key: bytes) -> Path:
    """Write `key` as 64 hex digits to a new file only this user may read (mode 0600). Refuses to overwrite."""
    if len(key) != SIGNING_KEY_BYTES:
        raise SigningKeyError(f"a signing key is {SIGNING_KEY_BYTES} bytes, got {len(key)}")
    p = Path(path).expanduser()
    fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w", encoding="ascii") as fh:
        fh.write(key.hex() + "\n")
    return p


def frame_is_signed(frame: bytes | bytearray) -> bool:
    """A MAVLink 2 frame with the signed flag (and room for the signature: 10 header bytes, the payload, which
    may be empty, 2 CRC bytes, 13 signature bytes)."""
    return len(frame) >= SIGNATURE_BYTES + 12 and frame[0] == 0xFD and bool(frame[2] & MAVLINK_IFLAG_SIGNED)


@dataclass
class SignatureCheck:
    """The receiving side of signing for one key: `verify` a signed frame, with per-stream replay state.

    Unlike pymavlink's own check (which records a stream's timestamp before comparing the signature, so one
    forged frame with a far-future timestamp blocks the genuine stream), the signature is verified first and
    only a genuine frame moves its stream's timestamp. `timestamp` is this side's signing clock, raised to the
    newest genuine timestamp seen, as the specification asks.
    """

    key: bytes | None = field(default=None, repr=False)
    timestamp: int = field(default_factory=signing_timestamp)
    streams: dict[tuple[int, int, int], int] = field(default_factory=dict, repr=False)

    def verify(self, frame: bytes | bytearray, src_system: int, src_component: int) -> str | None:
        """None if `frame` (a whole signed MAVLink 2 frame) is genuine and new; else why it is rejected
        ('bad signature', 'replay', 'stale new stream')."""
        if self.key is None or not frame_is_signed(frame):
            return "not signed"
        body, sig = bytes(frame[:-6]), bytes(frame[-6:])
        if not hmac.compare_digest(hashlib.sha256(self.key + body).digest()[:6], sig):
            return "bad signature"
        link_id = frame[-SIGNATURE_BYTES]
        ts = int.from_bytes(frame[-12:-6], "little")
        stream = (link_id, src_system, src_component)
        last = self.streams.get(stream)
        if last is not None:
            if ts <= last:
                return "replay"
        elif ts + NEW_STREAM_WINDOW < max(self.timestamp, signing_timestamp()):
            return "stale new stream"
        self.streams[stream] = ts
        self.timestamp = max(self.timestamp, ts)
        return None


def install_signing(mav: Any, key: bytes, link_id: int, *, sign_outgoing: bool = True,
                    accept_unsigned: frozenset[int] = frozenset()) -> SignatureCheck:
    """Turn signing on for a pymavlink `MAVLink` object (a connection's `.mav`): outgoing frames signed with
    `key` on `link_id` from the signing clock, incoming frames verified by a SignatureCheck (returned) that
    replaces pymavlink's own, unsigned frames rejected except the message ids in `accept_unsigned`. A
    rejected frame comes out of a robust parser as BAD_DATA 'Invalid signature' (why: `mav.signature_error`)."""
    if len(key) != SIGNING_KEY_BYTES:
        raise SigningKeyError(f"a signing key is {SIGNING_KEY_BYTES} bytes, got {len(key)}")
    if not 0 <= link_id <= 255:
        raise ValueError(f"link_id must be within 0..255, got {link_id}")
    check = SignatureCheck(bytes(key))
    s = mav.signing
    s.secret_key = bytes(key)
    s.link_id = link_id
    s.sign_outgoing = sign_outgoing
    s.timestamp = max(int(s.timestamp), signing_timestamp())

    pending = [False]  # a signed frame failed check_signature: pymavlink asks allow_unsigned next

    def check_signature(msgbuf: bytearray, src_system: int, src_component: int) -> bool:
        check.timestamp = max(check.timestamp, int(s.timestamp))
        why = check.verify(msgbuf, src_system, src_component)
        pending[0] = why is not None
        if why is None:
            s.timestamp = max(int(s.timestamp), check.timestamp)
        else:
            mav.signature_error = why
        return why is None

    def allow_unsigned(_mav: Any, msg_id: int) -> bool:
        checked, pending[0] = pending[0], False
        if msg_id in accept_unsigned and not checked:
            return True  # unsigned and allowed (a badly signed one never is)
        if not checked:
            mav.signature_error = "unsigned"
        return False

    mav.check_signature = check_signature
    s.allow_unsigned_callback = allow_unsigned
    mav.signature_error = None
    return check
