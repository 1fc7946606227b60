"""gcs run behind a MAVLink router, watched by a second ground station: real processes only.

    agent-sim (4 vehicles, real time)  --udp-->  MAVProxy  --udp-->  gcs run (every agent: one shared link)
      vehicle i sends to 127.0.0.1:B+i       --master=udpin:127.0.0.1:B+i (one per vehicle)
                                             --out=udpout:127.0.0.1:S    gcs run: mavlink = "udpin:127.0.0.1:S"
                                             --out=udpout:127.0.0.1:W    a pymavlink watcher (QGroundControl's place)

MAVProxy (a dev dependency, pyproject.toml) routes every vehicle's messages to both outputs and each
output's messages to the vehicle they target (by system id; untargeted ones to its first link). The
supervisor sees the whole team on one connection, sorted by system id; the watcher records what it sees
while the mission is flown. Flown twice: unsigned (no key anywhere, as the external-vehicle tests of
tests/test_check.py fly), and signed (one key for the vehicles, the supervisor and MAVProxy; the watcher
has none). Everything listens and sends on 127.0.0.1 only, on free ports; MAVProxy's home and state
directories are the test's own, and it dies with the test process (PR_SET_PDEATHSIG).
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import secrets
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

from gcs import load_mission, read_log
from gcs.run.simchild import sim_mission_text
from protocol.mavlink import write_signing_key
from protocol.px4 import Px4Mode
from tests.simtools.ports import free_udp_block
from tests.simtools.process import SimProcess

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "missions" / "paper.toml"
DURATION = 4.0  # [s] of mission: 81 steps at the paper's dt = 0.05 s
HOST = "127.0.0.1"
ARMED = mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED
SIGNED = mavutil.mavlink.MAVLINK_IFLAG_SIGNED
POSITION = ("LOCAL_POSITION_NED", "GLOBAL_POSITION_INT")
WATCHER_SYSID = 254  # a second ground station (the supervisor is 255, as QGroundControl and MAVProxy are)
REQUEST_MESSAGE = mavutil.mavlink.MAV_CMD_REQUEST_MESSAGE
AUTOPILOT_VERSION = mavutil.mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION


def router_command(vehicle_ports: list[int], outs: list[int], state: Path, *, signed: bool) -> list[str]:
    """MAVProxy as a pure router: one --master per vehicle (it sends to B+i, MAVProxy listens there), one --out
    per ground station (MAVProxy sends there, the station listens), no interactive shell, no telemetry logs
    (--no-state; --state-basedir keeps anything else in the test's directory), no REQUEST_DATA_STREAM of its
    own (--streamrate=-1: the supervisor sets the rates it needs), and of its modules only `signing` (no
    parameter, mission or terrain fetching of its own, no console, no map: nothing needs a display or the
    network beyond 127.0.0.1). Its own GCS HEARTBEAT stays on (the default 1 Hz): it forwards a station's
    untargeted frames, the supervisor's HEARTBEAT among them, to its first --master only, so vehicles 2..4
    take MAVProxy's as their data link (with --heartbeat-rate=0 they refuse to arm). Signed (the key from
    ~/.mavproxy/signing.keys): `mavfwd_signing` off, so MAVProxy does not sign on a station's behalf what it
    forwards unsigned (the watcher, which holds no key, gets no authority over the vehicles)."""
    return ([sys.executable, "-m", "MAVProxy.mavproxy"]
            + [f"--master=udpin:{HOST}:{p}" for p in vehicle_ports]
            + [f"--out=udpout:{HOST}:{p}" for p in outs]
            + ["--daemon", "--no-state", f"--state-basedir={state}", "--streamrate=-1", "--default-modules=signing"]
            + (["--cmd=set mavfwd_signing 0"] if signed else []))


@dataclass
class Seen:
    """What the watcher received: every message in order (sysid, compid, type, a few fields)."""

    messages: list[tuple[int, int, str, dict]] = field(default_factory=list)
    signed: Counter = field(default_factory=Counter)  # frames by signed (True) / unsigned (False)
    sent_heartbeats: int = 0
    requested: set[int] = field(default_factory=set)  # vehicles sent a REQUEST_MESSAGE by the watcher

    def of(self, sysid: int, kind: str, compid: int | None = None) -> list[tuple[int, dict]]:
        return [(k, f) for k, (s, c, t, f) in enumerate(self.messages)
                if s == sysid and t == kind and (compid is None or c == compid)]


class Watcher(threading.Thread):
    """A ground station on the router's second output, as QGroundControl is: it listens on udpin W, sends a
    GCS HEARTBEAT once a second (system 254) and records everything the router gives it."""

    def __init__(self, port: int):
        super().__init__(name="watcher", daemon=True)
        self.conn = mavutil.mavlink_connection(f"udpin:{HOST}:{port}", source_system=WATCHER_SYSID,
                                               source_component=mavutil.mavlink.MAV_COMP_ID_MISSIONPLANNER,
                                               dialect="common")
        self.seen = Seen()
        self.stop_event = threading.Event()
        self.error: BaseException | None = None

    def run(self) -> None:
        try:
            last_hb = 0.0
            while not self.stop_event.is_set():
                msg = self.conn.recv_match(blocking=True, timeout=0.2)
                now = time.monotonic()
                if now - last_hb >= 1.0 and self.conn.clients:  # the router's address, once it has sent
                    self.conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID,
                                                 0, 0, 0)
                    self.seen.sent_heartbeats += 1
                    last_hb = now
                if msg is None or msg.get_type() == "BAD_DATA":
                    continue
                kind = msg.get_type()
                fields: dict = {}
                if kind == "HEARTBEAT":
                    fields = {"type": msg.type, "base_mode": msg.base_mode, "custom_mode": msg.custom_mode}
                    sysid = msg.get_srcSystem()
                    if (msg.get_srcComponent() == 1 and msg.base_mode & ARMED and sysid not in self.seen.requested
                            and msg.custom_mode == Px4Mode.OFFBOARD.custom_mode):
                        # What a ground station asks a vehicle it watches (QGroundControl does at connect).
                        self.conn.mav.command_long_send(sysid, 1, REQUEST_MESSAGE, 0, AUTOPILOT_VERSION,
                                                        0, 0, 0, 0, 0, 0)
                        self.seen.requested.add(sysid)
                elif kind == "COMMAND_ACK":
                    fields = {"command": msg.command, "result": msg.result, "target_system": msg.target_system}
                elif kind == "LOCAL_POSITION_NED":
                    fields = {"z": msg.z}
                elif kind == "GLOBAL_POSITION_INT":
                    fields = {"relative_alt": msg.relative_alt}
                elif kind == "EXTENDED_SYS_STATE":
                    fields = {"landed_state": msg.landed_state}
                self.seen.messages.append((msg.get_srcSystem(), msg.get_srcComponent(), kind, fields))
                header = getattr(msg, "_header", None)
                self.seen.signed[bool(header is not None and header.incompat_flags & SIGNED)] += 1
        except BaseException as exc:  # reported by the test, not lost in a thread
            self.error = exc

    def stop(self) -> Seen:
        self.stop_event.set()
        self.join(timeout=10)
        self.conn.close()
        return self.seen


def _with_parent(argv: list[str]) -> list[str]:
    """argv run so that it gets SIGTERM when this process dies, however (Linux's PR_SET_PDEATHSIG, kept across
    exec): a killed test run leaves no router behind. The simulator has its own (`agent-sim --watch-fd`)."""
    code = ("import ctypes, os, signal, sys; ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM); "
            "os.execv(sys.argv[1], sys.argv[1:])")
    return [sys.executable, "-c", code, *argv]


def _stop(proc: subprocess.Popen | None, timeout: float = 15.0) -> None:
    """SIGTERM, then SIGKILL after `timeout`: the process this test started, by its own handle."""
    if proc is None or proc.poll() is not None:
        return
    proc.send_signal(signal.SIGTERM)
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(timeout=timeout)


def _gcs_mission(path: Path, link: str, key_file: Path | None) -> None:
    """The paper mission with every agent on the one router output (a coarser grid, as in
    tests/test_run_signing.py: the control loop keeps its period on a loaded machine), signed with `key_file`."""
    out = []
    for line in PAPER.read_text().splitlines():
        out.append(re.sub(r"^resolution = 0\.05.*$", "resolution = 0.1", line))
        if line.startswith("focal_length"):
            out.append(f'mavlink = "{link}"')
    if key_file is not None:
        out += ["[vehicles]", f"signing_key = {json.dumps(str(key_file))}"]
    path.write_text("\n".join(out) + "\n")


@dataclass
class Flight:
    signed: bool
    proc: subprocess.CompletedProcess
    log: Path
    seen: Seen
    router_out: str
    router_up: bool
    directory: Path


@pytest.fixture(scope="module", params=["unsigned", "signed"])
def flight(request, tmp_path_factory):
    """The whole setup, flown once per signing mode. Signed: the vehicles, the supervisor and MAVProxy hold
    the key (MAVProxy as its passphrase, from ~/.mavproxy/signing.keys, one line per --master: never on a
    command line; it must sign its own HEARTBEAT, the data link of vehicles 2..4, which agent-sim does not
    take unsigned); the watcher holds none."""
    signed = request.param == "signed"
    d = tmp_path_factory.mktemp(f"router-{request.param}")
    m = load_mission(PAPER)
    (d / "sim.toml").write_text(sim_mission_text(m))  # no mavlink keys: vehicle i sends to base + i
    block = free_udp_block(2)  # below the ephemeral range, where MAVProxy's own sockets are bound
    supervisor_port, watcher_port = block, block + 1
    link = f"udpin:{HOST}:{supervisor_port}"  # what a MAVProxy user writes for the station behind --out
    home, state = d / "home", d / "mavproxy-state"
    (home / ".mavproxy").mkdir(parents=True)
    state.mkdir()
    passphrase = secrets.token_hex(16)
    key = hashlib.sha256(passphrase.encode()).digest() if signed else None  # MAVProxy's passphrase -> key
    key_file = write_signing_key(d / "fleet.key", key) if key else None
    _gcs_mission(d / "mission.toml", link, key_file)
    router_log = open(d / "mavproxy.log", "w+")
    router: subprocess.Popen | None = None
    watcher: Watcher | None = None
    err: BaseException | None = None
    with SimProcess(m.n, mission=str(d / "sim.toml"), signing_key=key) as sim:  # real time: gcs flies on the wall clock
        try:
            ports = [sim.base_port + k for k in range(m.n)]
            if signed:
                keys = home / ".mavproxy" / "signing.keys"
                keys.write_text("".join(f"udpin:{HOST}:{p} {passphrase}\n" for p in ports))
                keys.chmod(0o600)
            watcher = Watcher(watcher_port)
            watcher.start()
            env = dict(os.environ, HOME=str(home), PYTHONUNBUFFERED="1")  # MAVProxy writes ~/.mavproxy etc.
            env.pop("DISPLAY", None)
            argv = router_command(ports, [supervisor_port, watcher_port], state, signed=signed)
            router = subprocess.Popen(_with_parent(argv),
                                      stdin=subprocess.DEVNULL, stdout=router_log, stderr=subprocess.STDOUT,
                                      cwd=d, env=env, start_new_session=True)
            proc = subprocess.run([sys.executable, "-m", "gcs.cli", "run", str(d / "mission.toml"), "--duration",
                                   str(DURATION), "--log", str(d / "run"), "--zenoh-port", "0", "--quiet"],
                                  capture_output=True, text=True, timeout=400, cwd=ROOT,
                                  env=dict(os.environ, PYTHONUNBUFFERED="1", COLUMNS="200"))
            time.sleep(1.0)  # the landed heartbeats on their way through the router
            router_up = router.poll() is None
            seen = watcher.stop()
            err = watcher.error
            watcher = None
        finally:
            if watcher is not None:
                watcher.stop()
            _stop(router)
            router_log.seek(0)
            router_out = router_log.read()
            router_log.close()
    if err is not None:
        raise err
    yield Flight(signed, proc, d / "run", seen, router_out, router_up, d)


def test_mission_completes_behind_the_router(flight):
    f = flight
    assert f.proc.returncode == 0, f.proc.stdout + f.proc.stderr + "\n--- MAVProxy:\n" + f.router_out
    assert "mission complete" in f.proc.stdout
    assert f.router_up, f.router_out  # the router ran the whole flight
    run = read_log(f.log)
    steps = round(DURATION / 0.05) + 1
    assert run.t.size == steps and run.active.all()  # every step logged, every agent flown to the end
    events = run.events
    kinds = Counter(e["kind"] for e in events)
    assert kinds["connected"] == 4 and kinds["mission_end"] == 1 and kinds["landed"] == 1, kinds
    # (`no_command`, a controller late for a step, is the machine's load on the wall clock, not the router's.)
    for k in ("vehicle_lost", "error", "land_timeout", "not_landed", "mavlink_rejected", "bad_telemetry"):
        assert kinds[k] == 0, (k, [e for e in events if e["kind"] == k])
    outcome = next(e for e in events if e["kind"] == "outcome")
    assert sorted(outcome["landed"]) == [0, 1, 2, 3]
    assert not (outcome["held"] or outcome["lost"] or outcome["not_landed"]), outcome
    signing = next(e for e in events if e["kind"] == "signing")["message"]
    assert ("signing on" if f.signed else "signing off") in signing, signing
    # MAVProxy saw the four vehicles, one per link.
    for sysid in (1, 2, 3, 4):
        assert f"Detected vehicle {sysid}:1 on link {sysid - 1}" in f.router_out, f.router_out


def test_watcher_sees_every_vehicle_through_the_flight(flight):
    seen = flight.seen
    counts = Counter((s, t) for s, _, t, _ in seen.messages)
    print(f"watcher ({'signed' if flight.signed else 'unsigned'} flight): {len(seen.messages)} messages "
          f"({seen.signed[True]} signed), {seen.sent_heartbeats} heartbeats sent;", dict(sorted(counts.items())))
    assert seen.sent_heartbeats >= 3
    assert {s for s, _, _, _ in seen.messages} == {1, 2, 3, 4}, counts  # the vehicles only: no router, no gcs
    # The router forwards the vehicles' frames as they are: signed end to end when the team signs.
    assert seen.signed[not flight.signed] == 0, seen.signed
    offboard = Px4Mode.OFFBOARD.custom_mode
    for sysid in (1, 2, 3, 4):
        hbs = seen.of(sysid, "HEARTBEAT", compid=1)
        assert hbs, (sysid, counts)
        assert seen.of(sysid, "HEARTBEAT", compid=100), sysid  # the camera too
        flying = [k for k, f in hbs if f["base_mode"] & ARMED and f["custom_mode"] == offboard]
        assert flying, (sysid, [Px4Mode.from_custom_mode(f["custom_mode"]).label for _, f in hbs])
        # Position telemetry all through the OFFBOARD part, from the air (start altitude 3 m: local z -3).
        first, last = flying[0], flying[-1]
        for kind in POSITION:
            assert seen.of(sysid, kind), (sysid, kind)
        during = [f["z"] for k, f in seen.of(sysid, "LOCAL_POSITION_NED") if first <= k <= last]
        assert len(during) >= 10 and min(during) < -2.5, (sysid, len(during))
        assert [k for k, _ in seen.of(sysid, "GLOBAL_POSITION_INT") if first <= k <= last], sysid
        # ... and the landing: the last landed state is on the ground.
        landed = seen.of(sysid, "EXTENDED_SYS_STATE")
        assert landed and landed[-1][1]["landed_state"] == mavutil.mavlink.MAV_LANDED_STATE_ON_GROUND, sysid


def test_router_leaves_no_state_behind(flight):
    """MAVProxy ran in the test's directory with the test's HOME and state directory, and wrote no telemetry
    log (--no-state) there nor in the working tree."""
    d = flight.directory
    for where in (d / "home", d / "mavproxy-state"):
        assert not list(where.rglob("*.tlog")), list(where.rglob("*.tlog"))
    assert not list(d.glob("mav.tlog*")) and not list(ROOT.glob("mav.tlog*"))


def test_other_stations_acks_reach_the_supervisor_and_are_not_taken(flight):
    """The watcher asked each flying vehicle for AUTOPILOT_VERSION (unsigned: it holds no key). Unsigned team:
    each vehicle answered, and MAVProxy gave that ack, addressed to system 254, to the supervisor too (its
    tlog has it), which did not take it for one of its own (gcs.run.link._ack_is_ours; the flight is clean).
    Signed team: the vehicles dropped the unsigned command and MAVProxy (mavfwd_signing 0) did not sign it:
    no answer, the watcher has no authority."""
    seen = flight.seen
    assert seen.requested == {1, 2, 3, 4}, seen.requested
    to_watcher = {k for k in (1, 2, 3, 4) if any(f["target_system"] == WATCHER_SYSID and f["command"] == REQUEST_MESSAGE
                                                 for _, f in seen.of(k, "COMMAND_ACK"))}
    tlog = mavutil.mavlink_connection(str(flight.log / "mission.tlog"), dialect="common")
    in_tlog = set()
    try:
        while (m := tlog.recv_match(type="COMMAND_ACK")) is not None:
            if m.target_system == WATCHER_SYSID:
                in_tlog.add(m.get_srcSystem())
    finally:
        tlog.close()
    if flight.signed:
        assert to_watcher == set() and in_tlog == set(), (to_watcher, in_tlog)
    else:
        assert to_watcher == {1, 2, 3, 4} and in_tlog == {1, 2, 3, 4}, (to_watcher, in_tlog)


def _ack(target_system: int, target_component: int, command: int = 176) -> object:
    """A COMMAND_ACK from vehicle 1's autopilot, as received (packed and parsed by pymavlink)."""
    packer = mavutil.mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    frame = packer.command_ack_encode(command, 0, 0, 0, target_system, target_component).pack(packer)
    return mavutil.mavlink.MAVLink(None).parse_buffer(frame)[0]


@pytest.mark.fast
def test_a_vehicle_takes_only_the_acks_addressed_to_the_supervisor():
    """On a shared router output every station's acks arrive: only ours (255:190) or unaddressed ones (0:0,
    MAVLink 1 or an autopilot that leaves the fields out) answer the supervisor's commands."""
    from gcs.run.link import GCS_COMPID, Vehicle
    from protocol.camera import LensRange
    from protocol.geodesy import GeoOrigin
    from protocol.mavlink import GCS_SYSID

    v = Vehicle(0, 0, 1, "udpin:127.0.0.1:14540", None, autopilot=1, camera=100, lens=LensRange(2.8, 12.0),
                origin=GeoOrigin(), events=lambda *a, **k: None)
    marker = v.ack_marker(1, 176)
    for target in ((WATCHER_SYSID, GCS_COMPID), (GCS_SYSID, 230)):  # another GCS, MAVProxy
        v.on_message(_ack(*target), 0.0)
        assert v.ack_marker(1, 176) == marker, target
    v.on_message(_ack(GCS_SYSID, GCS_COMPID), 0.0)
    assert v.ack_marker(1, 176) > marker and v.acks[(1, 176)][0] == 0
    marker = v.ack_marker(1, 176)
    v.on_message(_ack(0, 0), 0.0)
    assert v.ack_marker(1, 176) > marker
