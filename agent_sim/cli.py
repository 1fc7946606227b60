"""`agent-sim`: command line of the simulator. Every option is in the README (The simulator: agent-sim)."""

from __future__ import annotations

import argparse
import ctypes
import json
import logging
import os
import signal
import sys

from protocol.geodesy import GeoOrigin
from protocol.links import DEFAULT_BAUD, LinkSyntaxError, parse_link
from protocol.mavlink import SigningKeyError, load_signing_keys, parse_signing_keys
from protocol.simctl import TOKEN_ENV
from protocol.simfaults import FaultSpec, FaultSyntaxError, parse_fault

from .link import Link
from .mission import MissionError, default_mission, load_mission
from .params import parse_override
from .sim import Fault, SerialSpec, SimConfig, Simulator, install_signal_handlers

__all__ = ["build_parser", "main"]


def _fault(text: str) -> tuple[int, float]:
    try:
        sysid, at = text.split("@")
        s, t = int(sysid), float(at)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected SYSID@T (e.g. 2@30.5), got {text!r}") from None
    if t < 0 or t != t:
        raise argparse.ArgumentTypeError(f"fault time must be >= 0 s, got {text!r}")
    return s, t


def _fault_spec(text: str) -> FaultSpec:
    try:
        return parse_fault(text)
    except FaultSyntaxError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _seed(text: str) -> int:
    if not text.isdigit() or int(text) >= 2**63:
        raise argparse.ArgumentTypeError(f"expected a whole number 0..2**63-1, got {text!r}")
    return int(text)


def _param(text: str) -> tuple[str, float]:
    try:
        return parse_override(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _home(text: str) -> GeoOrigin:
    try:
        lat, lon, alt = (float(x) for x in text.split(","))
        return GeoOrigin(lat, lon, alt)
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"expected LAT,LON,ALT (deg, deg, m AMSL), got {text!r}: {e}") \
            from None


def _port(text: str) -> int:
    p = int(text)
    if not 0 <= p <= 65535:
        raise argparse.ArgumentTypeError(f"port must be within 0..65535, got {p}")
    return p


ALL = 0  # --serial-pty all[:BAUD]: every vehicle


def _baud(text: str, spec: str) -> int:
    if not text.isdigit() or not 50 <= int(text) <= 4_000_000:
        raise argparse.ArgumentTypeError(f"baud rate must be a number within 50..4000000, got {spec!r}")
    return int(text)


def _sysid(text: str, spec: str) -> int:
    if not text.isdigit() or not 1 <= int(text) <= 255:
        raise argparse.ArgumentTypeError(f"expected a system id 1..255, got {spec!r}")
    return int(text)


def _serial_pty(text: str) -> tuple[int, int]:
    """SYSID[:BAUD] or all[:BAUD] -> (sysid, or ALL, baud)."""
    who, _, baud = text.strip().partition(":")
    b = _baud(baud, text) if baud else DEFAULT_BAUD
    return (ALL if who.lower() == "all" else _sysid(who, text)), b


def _serial_device(text: str) -> tuple[int, str, int]:
    """SYSID=DEVICE[:BAUD] -> (sysid, device, baud); DEVICE as protocol.links reads a serial link."""
    who, sep, rest = text.strip().partition("=")
    if not sep or not rest:
        raise argparse.ArgumentTypeError(f"expected SYSID=DEVICE[:BAUD] (e.g. 1=/dev/ttyUSB0:57600), got {text!r}")
    try:
        link = parse_link(f"serial:{rest}")
    except LinkSyntaxError as e:
        raise argparse.ArgumentTypeError(f"{text!r}: {e.why}") from None
    assert link.device is not None and link.baud is not None
    return _sysid(who, text), link.device, link.baud


def serial_specs(args: argparse.Namespace, n: int) -> dict[int, SerialSpec]:
    """sysid -> SerialSpec from --serial-pty and --serial: `all` covers every vehicle not named otherwise;
    a vehicle named twice is an error."""
    named: dict[int, SerialSpec] = {}
    everyone: SerialSpec | None = None
    for sysid, baud in args.serial_pty:
        if sysid == ALL:
            if everyone is not None:
                raise ValueError("--serial-pty all given twice")
            everyone = SerialSpec(baud)
            continue
        if sysid in named:
            raise ValueError(f"vehicle {sysid} has two serial links (--serial-pty / --serial)")
        named[sysid] = SerialSpec(baud)
    for sysid, device, baud in args.serial:
        if sysid in named:
            raise ValueError(f"vehicle {sysid} has two serial links (--serial-pty / --serial)")
        named[sysid] = SerialSpec(baud, device)
    for sysid in named:
        if not 1 <= sysid <= n:
            raise ValueError(f"serial link for vehicle {sysid}: there are vehicles 1..{n}")
    if everyone is not None:
        for sysid in range(1, n + 1):
            named.setdefault(sysid, everyone)
    return dict(sorted(named.items()))


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="agent-sim", description="A team of PX4-like quadcopters with zoom "
                                 "cameras in one process, speaking MAVLink 2 over UDP on 127.0.0.1 or over serial "
                                 "devices.")
    ap.add_argument("--vehicles", "-n", type=int, help="number of vehicles (default 1, or the mission's)")
    ap.add_argument("--mission", help="mission TOML: start positions, lens, limits, client ports")
    ap.add_argument("--base-port", type=_port, default=14540,
                    help="vehicle i sends to the offboard client at 127.0.0.1:(BASE+i) (default 14540)")
    ap.add_argument("--gcs-port", type=_port, default=14550,
                    help="every vehicle also sends to a ground station here (default 14550; 0: none)")
    ap.add_argument("--local-base-port", type=_port, default=0,
                    help="vehicle i binds 127.0.0.1:(LOCAL+i) (default 0: ephemeral ports)")
    clock = ap.add_mutually_exclusive_group()
    clock.add_argument("--speed-up", type=float, default=1.0, help="run K times faster than real time")
    clock.add_argument("--lockstep", action="store_true",
                       help="advance only when a client steps the clock through the control port")
    ap.add_argument("--tick-hz", type=float, default=100.0, help="physics and scheduling rate [Hz] (100)")
    ap.add_argument("--control-port", type=_port, default=0,
                    help="UDP control port on 127.0.0.1 (JSON, protocol.simctl); required with --lockstep")
    ap.add_argument("--zenoh-port", type=_port, default=0,
                    help="publish camera zoom state on zenoh, listening on tcp/127.0.0.1:PORT (0: off)")
    ap.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT",
                    help="also connect the zenoh peer to ENDPOINT (e.g. tcp/127.0.0.1:7447); repeatable")
    ap.add_argument("--home", type=_home, default=GeoOrigin(),
                    help="geodetic position of world (0,0,0): LAT,LON,ALT (default PX4 SITL's Zurich)")
    ap.add_argument("--spacing", type=float, default=3.0, help="without --mission: metres between vehicles")
    ap.add_argument("--silence", type=_fault, action="append", default=[], metavar="SYSID@T",
                    help="at sim time T, vehicle SYSID's link goes dead (it flies on its failsafe); "
                    "repeatable")
    ap.add_argument("--remove", type=_fault, action="append", default=[], metavar="SYSID@T",
                    help="at sim time T, vehicle SYSID vanishes (link dead, motion frozen); repeatable")
    ap.add_argument("--fault", type=_fault_spec, action="append", default=[], metavar="WHO:WHAT@T",
                    help="at sim time T, a fault for vehicle WHO (a system id, or 'all'): silence, restore, remove, "
                    "clear, or settings NAME=VALUE[,...]: loss=20%%, latency=0.1, jitter=0.02 [s], noise=0.05, "
                    "bias=E/N/U [m], wind=3, dir=270 [deg from], gust=1, gust_tau=2, battery=50%%, "
                    "drain=10 [%%/min]; e.g. "
                    "'2:loss=20%%@30', 'all:wind=2,gust=1@0' (README: Faults); repeatable")
    ap.add_argument("--fault-seed", type=_seed, default=0, metavar="N",
                    help="seed of every random fault (default 0): the same seed, the same lockstep run")
    ap.add_argument("--param", type=_param, action="append", default=[], metavar="NAME=VALUE",
                    help="a PX4 parameter's value at boot, every vehicle (e.g. COM_LOW_BAT_ACT=3, NAV_DLL_ACT=3), "
                    "checked as a PARAM_SET; repeatable")
    ap.add_argument("--watch-fd", type=int, metavar="FD",
                    help="die with the parent: stop cleanly when FD (the read end of a pipe whose write end the "
                    "parent holds) reaches EOF; on Linux also SIGTERM when the parent dies (PR_SET_PDEATHSIG)")
    keys = ap.add_mutually_exclusive_group()
    keys.add_argument("--signing-key-file", metavar="PATH",
                      help="MAVLink 2 signing: the key file (32 raw bytes, or 64 hex digits per line: one key for all "
                      "vehicles or one per vehicle; mode 0600); unsigned commands and setpoints are then ignored")
    keys.add_argument("--signing-key-fd", type=int, metavar="FD",
                      help="the same keys read from FD until EOF (a pipe from the parent, as gcs run --sim gives)")
    ap.add_argument("--usb-base-port", type=_port, default=0,
                    help="vehicle i's USB link on 127.0.0.1:(P+i), where alone SETUP_SIGNING sets its key, as PX4 "
                    "takes it only over USB (default 0: no USB link)")
    ap.add_argument("--serial-pty", type=_serial_pty, action="append", default=[], metavar="SYSID[:BAUD]",
                    help="vehicle SYSID's MAVLink link on a new pseudo-terminal instead of UDP, at BAUD (default "
                    "57600; the radio's byte budget, baud / 10 bytes/s each way); its path (/dev/pts/N) is in the "
                    "ready line; 'all[:BAUD]' for every vehicle; repeatable")
    ap.add_argument("--serial", type=_serial_device, action="append", default=[], metavar="SYSID=DEVICE[:BAUD]",
                    help="vehicle SYSID's MAVLink link on an existing serial device (a USB-serial cable to a "
                    "ground station), at BAUD (default 57600); repeatable")
    ap.add_argument("--coalesce", action=argparse.BooleanOptionalAction, default=None,
                    help="several MAVLink frames per UDP datagram (at most 1472 bytes): a step's (a tick's in real "
                    "time) frames to one destination together (default: in lockstep only; PX4 sends one frame per "
                    "datagram)")
    ap.add_argument("--log-level", default="INFO", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    return ap


PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def die_with_parent() -> bool:
    """Linux: have the kernel send SIGTERM (a clean stop) when the parent thread that started us exits,
    whatever killed it. False where that is not available; the watch fd covers it there."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def _read_fd(fd: int) -> bytes:
    try:
        with os.fdopen(fd, "rb", closefd=True) as fh:
            return fh.read(64 * 1024)
    except OSError as e:
        raise SigningKeyError(f"--signing-key-fd {fd}: cannot read it ({e})") from None


def signing_keys(args: argparse.Namespace) -> list[bytes]:
    """The keys of --signing-key-file / --signing-key-fd (none without either)."""
    if args.signing_key_file:
        return load_signing_keys(args.signing_key_file)
    if args.signing_key_fd is not None:
        return parse_signing_keys(_read_fd(args.signing_key_fd), f"--signing-key-fd {args.signing_key_fd}")
    return []


def config_from_args(args: argparse.Namespace) -> SimConfig:
    if args.mission:
        mission = load_mission(args.mission)
        if args.vehicles is not None and args.vehicles != mission.n:
            raise MissionError(f"--vehicles {args.vehicles} contradicts the mission's {mission.n} agents")
    else:
        mission = default_mission(args.vehicles or 1, args.spacing)
    faults = [Fault(s, "silence", t) for s, t in args.silence]
    faults += [Fault(s, "remove", t) for s, t in args.remove]
    faults += [Fault.from_spec(spec) for spec in args.fault]
    # The control token comes in the environment (not on the command line, where `ps` shows it); it is
    # removed from it at once.
    token = os.environ.pop(TOKEN_ENV, None) or None
    serial = serial_specs(args, mission.n)
    return SimConfig(serial=serial, mission=mission, base_port=args.base_port, gcs_port=args.gcs_port,
                     local_base_port=args.local_base_port, speed_up=args.speed_up, lockstep=args.lockstep,
                     tick_hz=args.tick_hz, control_port=args.control_port, zenoh_port=args.zenoh_port,
                     zenoh_connect=args.zenoh_connect, origin=args.home, faults=faults, watch_fd=args.watch_fd,
                     signing_keys=signing_keys(args), usb_base_port=args.usb_base_port, control_token=token,
                     coalesce=args.coalesce, fault_seed=args.fault_seed,
                     params=dict(args.param))


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level, stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if args.watch_fd is not None:
        # First, before the slow start-up: a parent killed from here on takes us with it. One killed before
        # this call has closed the pipe already, which the main loop sees at its first wait.
        die_with_parent()
    try:
        cfg = config_from_args(args)
        sim = Simulator(cfg)
    except (MissionError, ValueError, OSError) as e:
        print(f"agent-sim: {e}", file=sys.stderr)
        return 2
    install_signal_handlers(sim)
    udp = [lk if isinstance(lk, Link) else None for lk in sim.links]
    serial = [{"sysid": lk.sysid, "device": lk.device, "baud": lk.baud, "pty": lk.pty, "link": lk.url}
              for lk in sim.serial_links]
    ready = {"vehicles": sim.n, "sysids": [i + 1 for i in range(sim.n)],
             "client_ports": [lk.default_dests[0][1] if lk else None for lk in udp],
             "local_ports": [lk.local_port if lk else None for lk in udp], "gcs_port": cfg.gcs_port or None,
             "control_port": sim.control.port if sim.control else None,
             "zenoh": f"tcp/127.0.0.1:{cfg.zenoh_port}" if cfg.zenoh_port else None,
             "mission": cfg.mission.name, "lockstep": cfg.lockstep, "speed_up": cfg.speed_up,
             "signing": bool(cfg.signing_keys), "usb_ports": [lk.local_port for lk in sim.usb] or None,
             "control_token": cfg.control_token is not None, "serial": serial or None,
             "coalesce": sim.coalesce}
    # One machine-readable line on stdout tells scripts and tests that every socket is bound.
    try:
        print("agent-sim ready " + json.dumps(ready), flush=True)
    except BrokenPipeError:  # whoever started us is gone already
        sim.close()
        return 0
    try:
        sim.run()
    finally:
        stats = sim.stats()
        sim.close()
        for st in stats["serial"] or ():
            logging.getLogger("agent_sim").info(
                "vehicle %d on %s at %d baud: sent %d frames, %d bytes (%.0f bytes/s of sim time, budget %d); "
                "dropped over budget %d frames (%d bytes), unread %d; received %d frames, %d bytes, %d frames "
                "dropped over budget", st["sysid"], st["device"], st["baud"], st["sent_frames"], st["sent_bytes"],
                st["sent_bytes_per_s"], st["budget_bytes_per_s"], st["dropped_frames"], st["dropped_bytes"],
                st["unread_frames"], st["received_frames"], st["received_bytes"], st["rx_dropped_frames"])
        logging.getLogger("agent_sim").info("stopped at t=%.2f s after %d ticks%s; %s", sim.t, sim.ticks,
                                            " (parent gone)" if sim.parent_gone else "", json.dumps(stats))
    return 0


if __name__ == "__main__":
    sys.exit(main())
