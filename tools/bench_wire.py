"""Benchmark of protocol.wire against pymavlink: the cost of each MAVLink 2 frame the supervisor reads and
writes, the same frames through both, alternated in the same run.

    python tools/bench_wire.py [--repeat 15] [--json FILE]

Receive: a vehicle's telemetry as the supervisor gets it (HEARTBEAT, LOCAL_POSITION_NED, ATTITUDE,
EXTENDED_SYS_STATE, COMMAND_ACK, CAMERA_SETTINGS), unsigned and signed (the receiver with
`install_signing`), one frame per datagram (PX4, agent-sim in real time) and a lockstep step's 16 frames
in one datagram (agent-sim coalesces them): pymavlink's `parse_buffer` against `wire.parse_datagram`, per
frame. Send: a control step's two frames (SET_POSITION_TARGET_LOCAL_NED, COMMAND_LONG), unsigned and
signed: pymavlink's `MAVLink.send` against `wire.send`, per frame. Every figure is the median over
`--repeat` rounds of the two alternated (the garbage collector off while timed); the ratio is pymavlink /
wire, in the same round. Both sides
produce the same messages and bytes (tests/test_protocol_wire.py holds them to it); this measures only time.
"""

from __future__ import annotations

import argparse
import gc
import itertools
import json
import statistics
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pymavlink.dialects.v20 import common as mavlink2
from rich.console import Console
from rich.table import Table

from protocol import wire
from protocol.mavlink import install_signing

KEY = bytes(range(32))
FRAMES_PER_DATAGRAM = 16  # a lockstep step's frames from one vehicle (tools/README.md, the supervisor)


class _Sink:
    def write(self, data: bytes) -> None:
        pass


def telemetry(n: int, key: bytes | None, *, seq0: int = 0) -> list[bytes]:
    """n frames of a vehicle's telemetry from system 1 (autopilot, and the camera's), signed with key if given."""
    ap = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    cam = mavlink2.MAVLink(None, srcSystem=1, srcComponent=100)
    for enc in (ap, cam):
        enc.seq = seq0
        if key is not None:
            enc.signing.secret_key, enc.signing.sign_outgoing, enc.signing.link_id = key, True, 0
            enc.signing.timestamp = 40_000_000_000_000 + seq0 * 1000
    makers = [
        lambda k: ap.heartbeat_encode(2, 12, 157, 393216, 4),
        lambda k: ap.local_position_ned_encode(k * 20, 1.0 + k * 1e-3, -2.0, -3.0, 0.1, -0.2, 0.01),
        lambda k: ap.attitude_encode(k * 20, 0.01, -0.02, 1.5, 0.0, 0.0, 0.1),
        lambda k: ap.extended_sys_state_encode(0, 2),
        lambda k: ap.command_ack_encode(511, 0, 0, 0, 255, 190),
        lambda k: cam.camera_settings_encode(k * 20, 0, 35.0, 4.0),
    ]
    out = []
    for k in range(n):
        i = k % len(makers)
        enc = cam if i == 5 else ap
        out.append(bytes(makers[i](k).pack(enc)))
        enc.seq = (enc.seq + 1) % 256
    return out


def receiver(key: bytes | None) -> Any:
    p = mavlink2.MAVLink(None)
    p.robust_parsing = True
    if key is not None:
        install_signing(p, key, 0, sign_outgoing=False)
    return p


def time_receive(datagrams: list[bytes], key: bytes | None, frames: int, use_wire: bool) -> float:
    """[us per frame] one fresh receiver reading every datagram, the parser reset after each as the supervisor
    does (a datagram's leftover does not continue in the next)."""
    p = receiver(key)
    t0 = time.perf_counter_ns()
    for d in datagrams:
        msgs = wire.parse_datagram(p, d) if use_wire else (p.parse_buffer(d) or [])
        assert msgs and msgs[-1].get_type() != "BAD_DATA"
        p.buf, p.buf_index, p.expected_length = bytearray(), 0, 8
    return (time.perf_counter_ns() - t0) / 1e3 / frames


def time_send(n: int, key: bytes | None, use_wire: bool) -> float:
    """[us per frame] n control steps' setpoint and zoom command from a fresh encoder."""
    mav = mavlink2.MAVLink(_Sink(), srcSystem=255, srcComponent=190)
    if key is not None:
        install_signing(mav, key, 0)
    t0 = time.perf_counter_ns()
    for k in range(n):
        sp = mav.set_position_target_local_ned_encode(k, 1, 1, 1, 0b110111000111, 0, 0, 0, 0.3, -0.2, 0.0, 0, 0, 0,
                                                      0, 0)
        cmd = mav.command_long_encode(1, 100, 531, 0, 3.0, 4.0 + k * 1e-4, 0, 0, 0, 0, 0)
        if use_wire:
            wire.send(mav, sp)
            wire.send(mav, cmd)
        else:
            mav.send(sp)
            mav.send(cmd)
    return (time.perf_counter_ns() - t0) / 1e3 / (2 * n)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=15, help="rounds, each both ways alternated")
    ap.add_argument("--frames", type=int, default=2400, help="frames per round and case")
    ap.add_argument("--json", help="write the results there")
    args = ap.parse_args()
    cases: list[tuple[str, str, Any]] = []
    n = args.frames
    for key, signed in ((None, "unsigned"), (KEY, "signed")):
        frames = telemetry(n, key)
        one = frames
        coalesced = [b"".join(frames[i:i + FRAMES_PER_DATAGRAM]) for i in range(0, len(frames), FRAMES_PER_DATAGRAM)]
        cases.append(("receive, 1 frame a datagram", signed,
                      lambda w, d=one, k=key: time_receive(d, k, len(d), w)))
        cases.append((f"receive, {FRAMES_PER_DATAGRAM} frames a datagram", signed,
                      lambda w, d=coalesced, k=key: time_receive(d, k, n, w)))
        cases.append(("send (setpoint + zoom command)", signed,
                      lambda w, k=key: time_send(n // 2, k, w)))
    rows = []
    for what, signed, fn in cases:
        fn(False), fn(True)  # warm
        py, wi, ratio = [], [], []
        for _, first in zip(range(args.repeat), itertools.cycle((False, True)), strict=False):
            gc.collect()
            gc.disable()  # a collection of the other case's garbage is neither side's cost
            try:
                a = fn(first)
                b = fn(not first)
            finally:
                gc.enable()
            p_, w_ = (a, b) if not first else (b, a)
            py.append(p_)
            wi.append(w_)
            ratio.append(p_ / w_)
        rows.append({"case": what, "signing": signed, "pymavlink_us": statistics.median(py),
                     "wire_us": statistics.median(wi), "ratio": statistics.median(ratio)})
    t = Table(title="Per MAVLink 2 frame: pymavlink against protocol.wire (median of the rounds; ratio in the "
                    "same round)")
    for c in ("case", "signing", "pymavlink us", "wire us", "pymavlink / wire"):
        t.add_column(c, justify="left" if c in ("case", "signing") else "right")
    for r in rows:
        t.add_row(r["case"], r["signing"], f"{r['pymavlink_us']:.2f}", f"{r['wire_us']:.2f}", f"{r['ratio']:.2f}x")
    Console(width=130).print(t)
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "repeat": args.repeat, "frames": args.frames}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
