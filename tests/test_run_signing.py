"""MAVLink 2 signing in `gcs run`: the key files of `[vehicles]`, the supervisor's links (everything sent
signed; unsigned, badly signed and replayed frames from vehicles rejected, counted, reported), and a signed
`gcs run --sim` flight during which an unsigned client's LAND, disarm, mode change, stream stop and
setpoints to the simulator, and its forged telemetry to the supervisor, change nothing.

The flight test prints one `SIGNING {...}` line with its figures (the attacker's frames, what of them was
obeyed, what it heard back, what the supervisor rejected)."""

from __future__ import annotations

import json
import math
import os
import re
import secrets
import subprocess
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as m

from gcs import load_mission
from gcs.mission import MissionError
from gcs.run.link import Links, signing_keys_for
from gcs.run.settings import run_settings
from gcs.run.tlog import read_tlog
from protocol.camera import LensRange
from protocol.geodesy import GeoOrigin
from protocol.mavlink import frame_is_signed, write_signing_key
from protocol.px4 import Px4Mode
from tests.simtools.mav import Attacker, Events, frame, packer
from tests.simtools.ports import free_udp_ports

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "missions" / "paper.toml"


def _mission(tmp_path: Path, vehicles: str = "") -> Path:
    text = PAPER.read_text()
    text = re.sub(r"(?m)^resolution = 0\.05.*$", "resolution = 0.1", text)  # a coarser grid: faster
    path = tmp_path / "mission.toml"
    path.write_text(text + ("\n[vehicles]\n" + vehicles if vehicles else ""))
    return path


# --- key files ---------------------------------------------------------------------------------------------
def test_key_files_are_checked_and_named(tmp_path):
    key = secrets.token_bytes(32)
    hexed = write_signing_key(tmp_path / "hex.key", key)
    assert (hexed.stat().st_mode & 0o777) == 0o600
    raw = tmp_path / "raw.key"
    raw.write_bytes(key)
    raw.chmod(0o600)
    for path in (hexed, raw):
        s = run_settings(load_mission(_mission(tmp_path, f"signing_key = {json.dumps(str(path))}\n")))
        assert s.signing_key == str(path) and key.hex() not in repr(s)
        assert signing_keys_for(s, 4) == [key] * 4
        assert signing_keys_for(s, 4, sim=True) == [key] * 4  # --sim flies the mission's key
        assert signing_keys_for(s, 4, sim=True, unsigned=True) is None
    raw.chmod(0o640)
    s = run_settings(load_mission(_mission(tmp_path, f"signing_key = {json.dumps(str(raw))}\n")))
    with pytest.raises(MissionError, match=r"vehicles.signing_key = .*group or others.*chmod 600"):
        signing_keys_for(s, 4)
    short = tmp_path / "short.key"
    short.write_text("00ff\n")
    short.chmod(0o600)
    s = run_settings(load_mission(_mission(tmp_path, f"signing_key = {json.dumps(str(short))}\n")))
    with pytest.raises(MissionError, match="not a signing key"):
        signing_keys_for(s, 4)
    s = run_settings(load_mission(_mission(tmp_path, f"signing_key = {json.dumps(str(tmp_path / 'none'))}\n")))
    with pytest.raises(MissionError, match="cannot read the key file"):
        signing_keys_for(s, 4)
    # One key file per agent.
    keys = [secrets.token_bytes(32) for _ in range(4)]
    paths = [str(write_signing_key(tmp_path / f"a{k}.key", keys[k])) for k in range(4)]
    s = run_settings(load_mission(_mission(tmp_path, f"signing_keys = {json.dumps(paths)}\n")))
    assert signing_keys_for(s, 4) == keys
    with pytest.raises(MissionError, match="vehicles.signing_keys"):
        run_settings(load_mission(_mission(tmp_path, f"signing_keys = {json.dumps(paths[:2])}\n")))
    # No key: signing off, except --sim, which makes a throw-away key for the run.
    s = run_settings(load_mission(_mission(tmp_path)))
    assert signing_keys_for(s, 4) is None
    throw = signing_keys_for(s, 4, sim=True)
    assert throw is not None and len(set(throw)) == 1 and len(throw[0]) == 32
    assert signing_keys_for(s, 4, sim=True) != throw


def test_signature_check_follows_the_signing_rules():
    """SignatureCheck (both sides use it): a genuine frame passes once; the same frame again is a replay;
    a frame of another key or with a changed byte is a bad signature; a new stream over a minute older than
    this side's clock is refused; a genuine frame raises this side's clock to its timestamp."""
    from protocol.mavlink import SignatureCheck, signing_timestamp

    key = secrets.token_bytes(32)
    p = packer(1, 1, signing_key=key, link_id=9)
    f1, f2 = _hb_frame(p), _hb_frame(p)
    check = SignatureCheck(key)
    assert check.verify(f1, 1, 1) is None and check.verify(f1, 1, 1) == "replay"
    assert check.verify(f2, 1, 1) is None and check.streams[(9, 1, 1)] == int.from_bytes(f2[-12:-6], "little")
    assert check.verify(_hb_frame(packer(1, 1, signing_key=secrets.token_bytes(32))), 1, 1) == "bad signature"
    tampered = bytearray(_hb_frame(p))
    tampered[12] ^= 1
    assert check.verify(bytes(tampered), 1, 1) == "bad signature"
    assert check.verify(_hb_frame(packer(1, 1)), 1, 1) == "not signed"
    old = packer(2, 1, signing_key=key, link_id=1)
    old.signing.timestamp = signing_timestamp() - 7_000_000  # 70 s ago: a stream that starts stale
    assert check.verify(_hb_frame(old), 2, 1) == "stale new stream"
    ahead = packer(3, 1, signing_key=key, link_id=1)
    ahead.signing.timestamp = signing_timestamp() + 100_000_000
    assert check.verify(_hb_frame(ahead), 3, 1) is None and check.timestamp >= ahead.signing.timestamp - 1


def test_control_requests_carry_the_token():
    from protocol.simctl import Unauthorized, decode_request, encode_request

    data = encode_request(1, "ping", token="a" * 32)
    assert decode_request(data, "a" * 32) == {"v": 1, "id": 1, "op": "ping"}
    assert decode_request(data)["op"] == "ping"  # a server without a token takes it (and drops the field)
    for bad in (encode_request(1, "ping"), encode_request(1, "ping", token="b" * 32), b"[]", b"\xff"):
        with pytest.raises(Unauthorized):
            decode_request(bad, "a" * 32)


# --- the supervisor's links --------------------------------------------------------------------------------
def _hb_frame(p, armed: bool = True, mode: Px4Mode = Px4Mode.OFFBOARD) -> bytes:
    return frame(p, p.heartbeat_encode(2, 12, 1 | (128 if armed else 0), mode.custom_mode, 4, 3))


def _poll(links, seconds: float = 0.05) -> None:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        links.poll(0.0)
        time.sleep(0.005)


def test_the_supervisor_rejects_unsigned_badly_signed_and_replayed_frames():
    key = secrets.token_bytes(32)
    port = free_udp_ports(1)[0]
    ev = Events()
    links = Links([(0, 1, f"udpin:127.0.0.1:{port}")], tlog=None, autopilot=1, camera=100, lens=LensRange(4.0, 12.0),
                  origin=GeoOrigin(), events=ev, signing_keys=[key])
    vehicle = Attacker(port)  # the genuine vehicle (system 1) holds the key
    forger = Attacker(port)  # someone else on the same machine, without it
    try:
        assert "signing on" in ev.kinds("signing")[0][1]
        v = links.vehicles[0]
        conn = links.conns[f"udpin:127.0.0.1:{port}"]
        U = packer(1, 1)  # unsigned, claiming to be the vehicle
        W = packer(1, 1, signing_key=secrets.token_bytes(32))  # signed with another key
        for _ in range(50):
            forger.send(_hb_frame(U, armed=False, mode=Px4Mode.AUTO_LAND), _hb_frame(W, armed=False))
            forger.send(frame(U, U.local_position_ned_encode(0, 100.0, 0.0, -3.0, 9.0, 0.0, 0.0)))
        _poll(links, 0.2)
        assert v.tel.heartbeat_t is None and v.tel.local_ned is None  # nothing of it was taken
        assert links.rejected == 150
        rejected = ev.kinds("mavlink_rejected")
        assert len(rejected) == 1 and rejected[0][2]["sysid"] == 1  # one event, not 150 (rate-limited)
        assert forger.sock.getsockname() not in conn.clients  # and the supervisor answers it nothing
        links.send_heartbeats(10.0, force=True)
        assert forger.received() == []
        # The genuine vehicle's signed frames are used; its address becomes the link's peer.
        S = packer(1, 1, signing_key=key, link_id=0)
        hb = _hb_frame(S)
        vehicle.send(hb)
        _poll(links)
        assert v.tel.heartbeat_t == 0.0 and v.tel.armed and v.tel.mode is Px4Mode.OFFBOARD
        assert vehicle.sock.getsockname() in conn.clients
        # What the supervisor sends is signed with the key.
        links.send_heartbeats(20.0, force=True)
        got = vehicle.received()
        assert got and all(frame_is_signed(f) for f in got)
        check = packer(255, 1, signing_key=key)
        for f in got:  # verifies with the key (and would not with another)
            assert check.parse_buffer(f)[0].get_type() == "HEARTBEAT"
        # From now on the link is pinned to the vehicle's address: the forger's datagrams are dropped
        # unparsed and counted as strangers' (issue 18), not rejected one by one.
        assert links.guards[f"udpin:127.0.0.1:{port}"].peer == vehicle.sock.getsockname()
        assert links.strangers == 0
        # A replay of the vehicle's signed heartbeat is rejected, from its own address; from any other one it
        # is not even parsed.
        v.tel.heartbeat_t = None
        vehicle.send(hb)
        forger.send(hb)
        _poll(links)
        assert v.tel.heartbeat_t is None and links.rejected == 151 and links.strangers == 1
        # A copy with a far-future timestamp and the old signature (from the vehicle's address: one who can
        # write from it): rejected, and it does not block the genuine stream (pymavlink's own check would
        # have recorded its timestamp before the signature).
        forged = bytearray(_hb_frame(S))
        forged[-12:-6] = (2**48 - 1).to_bytes(8, "little")[:6]
        vehicle.send(bytes(forged))
        _poll(links)
        assert links.rejected == 152
        vehicle.send(_hb_frame(S, armed=False))
        _poll(links)
        assert v.tel.heartbeat_t == 0.0 and not v.tel.armed
        # RADIO_STATUS, which a telemetry radio sends and cannot sign, is let through unsigned.
        R = packer(ord("3"), ord("D"))
        vehicle.send(frame(R, R.radio_status_encode(200, 190, 50, 40, 30, 0, 0)))
        _poll(links)
        assert links.rejected == 152 and links.strangers == 1
    finally:
        links.close()
        vehicle.close()
        forger.close()


def test_unsigned_links_say_so():
    port = free_udp_ports(1)[0]
    ev = Events()
    links = Links([(0, 1, f"udpin:127.0.0.1:{port}")], tlog=None, autopilot=1, camera=100, lens=LensRange(4.0, 12.0),
                  origin=GeoOrigin(), events=ev)
    try:
        assert "signing off" in ev.kinds("signing")[0][1]
        p = packer(1, 1)
        veh = Attacker(port)
        veh.send(_hb_frame(p))
        _poll(links)
        assert links.vehicles[0].tel.armed and links.rejected == 0
        veh.close()
    finally:
        links.close()


# --- a signed flight under an unsigned attacker ------------------------------------------------------------
def _events(log: Path) -> list[dict]:
    path = log / "mission.jsonl"
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue  # a line being written
        if rec.get("type") == "event":
            out.append(rec)
    return out


def _wait_event(log: Path, kind: str, proc: subprocess.Popen, timeout: float = 120.0) -> dict:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        for e in _events(log):
            if e["kind"] == kind:
                return e
        if proc.poll() is not None:
            raise AssertionError(f"gcs run exited ({proc.returncode}) before {kind}: {proc.stdout.read()}")
        time.sleep(0.02)
    raise AssertionError(f"no {kind} event within {timeout} s")


class UnsignedAttacker:
    """Sends unsigned frames (system 254) to every vehicle's own port, as a second ground station on the
    machine would: LAND, a forced disarm, AUTO.LOITER, LOCAL_POSITION_NED off, a slower speed limit and 4.6
    m/s setpoints; and forged telemetry of each vehicle (disarmed, landing, 100 m away) to the supervisor's
    own ports. Counts what it sends and what comes back."""

    def __init__(self, ready: dict):
        self.vehicles = [Attacker(p) for p in ready["local_ports"]]
        self.supervisor = [Attacker(p) for p in ready["client_ports"]]
        self.p = packer(254, 190)
        self.fakes = [packer(k + 1, 1) for k in range(len(self.vehicles))]
        self.stop = threading.Event()
        self.rounds = 0
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _round(self) -> None:
        p = self.p
        for k, a in enumerate(self.vehicles):
            s = k + 1
            a.send(frame(p, p.heartbeat_encode(6, 8, 0, 0, 4)),
                   frame(p, p.command_long_encode(s, 1, 21, 0, 0, 0, 0, 0, 0, 0, 0)),
                   frame(p, p.command_long_encode(s, 1, 400, 0, 0, 21196, 0, 0, 0, 0, 0)),
                   frame(p, p.command_long_encode(s, 1, 176, 0, 1, 4, 3, 0, 0, 0, 0)),
                   frame(p, p.command_long_encode(s, 1, 511, 0, 32, -1, 0, 0, 0, 0, 0)),
                   frame(p, p.param_set_encode(s, 1, b"MPC_XY_VEL_MAX", 0.5, 9)),
                   frame(p, p.set_position_target_local_ned_encode(0, s, 1, 1, 3527, 0, 0, 0, 0.0, 4.6, 0.0,
                                                                   0, 0, 0, 0, 0)))
        for k, a in enumerate(self.supervisor):
            f = self.fakes[k]
            a.send(_hb_frame(f, armed=False, mode=Px4Mode.AUTO_LAND),
                   frame(f, f.local_position_ned_encode(0, 100.0, 100.0, -3.0, 5.0, 0.0, 0.0)))

    def _run(self) -> None:
        while not self.stop.is_set():
            self._round()
            self.rounds += 1
            time.sleep(0.003)

    def heard(self) -> int:
        return sum(len(a.received_frames()) for a in self.vehicles + self.supervisor)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=5)
        for a in self.vehicles + self.supervisor:
            a.close()


def _decode(records):
    parser = m.MAVLink(None)  # no key: reads signed frames without checking them (they were checked live)
    parser.robust_parsing = True
    for stamp, raw in records:
        for msg in parser.parse_buffer(raw) or []:
            if msg.get_type() != "BAD_DATA":
                yield stamp * 1e-6, raw, msg


def test_a_signed_sim_flight_ignores_an_unsigned_client(tmp_path):
    key = secrets.token_bytes(32)
    key_file = write_signing_key(tmp_path / "mission.key", key)
    mission = _mission(tmp_path, f"signing_key = {json.dumps(str(key_file))}\n")
    log = tmp_path / "run"
    duration = 6.0
    proc = subprocess.Popen([sys.executable, "-m", "gcs.cli", "run", str(mission), "--sim", "--duration", str(duration),
                             "--log", str(log), "--quiet"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, env=dict(os.environ, PYTHONUNBUFFERED="1", COLUMNS="200"))
    attacker = None
    heard = -1
    try:
        ready = _wait_event(log, "sim_started", proc)["ready"]
        assert ready["signing"] is True and ready["control_token"] is True
        pid = int(re.search(r"agent-sim pid (\d+)", _wait_event(log, "sim_started", proc)["message"]).group(1))
        cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        assert key.hex() not in cmdline and "--signing-key-fd" in cmdline and "token" not in cmdline.lower()
        attacker = UnsignedAttacker(ready)
        _wait_event(log, "mission_start", proc)
        attacker.thread.start()
        out, _ = proc.communicate(timeout=240)
    finally:
        if attacker is not None:
            attacker.stop.set()
            attacker.thread.join(timeout=5)
            heard = attacker.heard()
            attacker.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, out
    events = _events(log)
    kinds = defaultdict(int)
    for e in events:
        kinds[e["kind"]] += 1
    # The vehicles' view, from the tlog: each vehicle OFFBOARD and armed from its first OFFBOARD heartbeat
    # until the supervisor's own hold at the end; LOCAL_POSITION_NED without a gap; no speed above the limit.
    records = read_tlog(log / "mission.tlog")
    hb: dict[int, list] = defaultdict(list)
    lpos: dict[int, list] = defaultdict(list)
    hold_at: dict[int, float] = {}
    fastest = 0.0
    unsigned_from_vehicles = 0
    for t, raw, msg in _decode(records):
        src, kind = msg.get_srcSystem(), msg.get_type()
        if src in (1, 2, 3, 4):
            unsigned_from_vehicles += not frame_is_signed(raw)
            if kind == "HEARTBEAT" and msg.get_srcComponent() == 1:
                hb[src].append((t, Px4Mode.from_custom_mode(msg.custom_mode), bool(msg.base_mode & 128)))
            elif kind == "LOCAL_POSITION_NED":
                lpos[src].append(t)
                fastest = max(fastest, math.hypot(msg.vx, msg.vy))
        elif src == 255 and kind == "COMMAND_LONG" and msg.command == 176 and msg.target_system not in hold_at:
            if Px4Mode.from_main_sub(int(msg.param2), int(msg.param3)) is Px4Mode.AUTO_LOITER:
                hold_at[msg.target_system] = t
    changed = {}
    for s in (1, 2, 3, 4):
        seq = hb[s]
        first = next(k for k, (_, mode, _) in enumerate(seq) if mode is Px4Mode.OFFBOARD)  # in arrival order
        during = [(mode, armed) for t, mode, armed in seq[first:] if t < hold_at[s]]
        changed[s] = [x for x in during if x != (Px4Mode.OFFBOARD, True)]
        gaps = [b - a for a, b in zip(lpos[s], lpos[s][1:], strict=False)]
        assert max(gaps) < 0.2, (s, max(gaps))  # 30 Hz throughout, never switched off
    limit = load_mission(mission).limits.speed
    fig = {"attack_rounds": attacker.rounds, "frames_to_vehicles": sum(a.sent for a in attacker.vehicles),
           "frames_to_supervisor": sum(a.sent for a in attacker.supervisor), "attacker_heard": heard,
           "mode_or_arming_changes": sum(len(c) for c in changed.values()), "fastest_m_s": round(fastest, 3),
           "limit_m_s": limit, "supervisor_rejected_events": kinds["mavlink_rejected"],
           "supervisor_strangers_events": kinds["mavlink_strangers"],
           "vehicle_frames_unsigned": unsigned_from_vehicles, "exit": proc.returncode}
    print("SIGNING " + json.dumps(fig))
    assert attacker.rounds >= 20 and fig["frames_to_vehicles"] >= 20 * 7 * 4, fig  # the attack did happen
    assert all(not c for c in changed.values()), changed  # no LAND, no disarm, no mode change
    assert fastest <= limit + 0.15, fig  # no 4.6 m/s hijack
    assert heard == 0, fig  # neither the vehicles nor the supervisor answered the attacker
    assert unsigned_from_vehicles == 0, fig  # every frame the vehicles sent was signed
    # The attacker's frames to the supervisor: rejected (unsigned) before its links are pinned to their
    # vehicles, dropped unparsed as strangers' after (issue 18).
    assert kinds["mavlink_rejected"] + kinds["mavlink_strangers"] >= 1, dict(kinds)
    assert kinds["vehicle_lost"] == 0 and kinds["error"] == 0, dict(kinds)
    assert kinds["signing"] == 1 and "signing on" in next(e for e in events if e["kind"] == "signing")["message"]
    sim_log = (log / "agent-sim.log").read_text()
    assert "unsigned COMMAND_LONG" in sim_log and "unsigned SET_POSITION_TARGET_LOCAL_NED" in sim_log
    # The key is in none of the run's files.
    for name in ("mission.jsonl", "mission.tlog", "agent-sim.log", "sim-mission.toml"):
        data = (log / name).read_bytes()
        assert key.hex().encode() not in data and key not in data, name
