"""`gcs run --shadow` against real processes: a pymavlink script (the "pilot", a second ground station on
each vehicle's own port) flies agent-sim's vehicles while the supervisor follows them, runs every
controller on their telemetry, logs what it would command, and sends nothing; `gcs replay --rerun`
reproduces the logged commands. And `gcs run --sim` forwards its vehicles to a ground-station port.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil

from gcs.log import read_log
from gcs.mission import load_mission
from protocol.mavlink import GCS_SYSID, GcsHeartbeat
from protocol.px4 import Px4Mode
from tests.simtools.ports import free_udp_ports
from tests.simtools.process import SimProcess

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "missions" / "paper.toml"
PILOT_SYSID = 250  # the pilot's ground station: not the supervisor's 255
NAV_TAKEOFF, ARM_DISARM, DO_SET_MODE = 22, 400, 176
VELOCITY_MASK = 3527  # SET_POSITION_TARGET_LOCAL_NED: velocity only


def _gcs(*args: str, timeout: float = 240.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "gcs.cli", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout)


class Pilot:
    """A second ground station on every vehicle's own port (`udpout` to the port agent-sim reports): its
    heartbeats make it a peer, so it gets the vehicle's telemetry and its commands are obeyed. `fly()`
    arms, takes off and streams velocity setpoints in OFFBOARD from a thread until `close()`."""

    def __init__(self, ports: list[int], sysids: list[int]):
        self.conns = {s: mavutil.mavlink_connection(f"udpout:127.0.0.1:{p}", source_system=PILOT_SYSID,
                                                    source_component=190, dialect="common")
                      for s, p in zip(sysids, ports, strict=True)}
        self.velocity = {s: (0.0, 0.0, 0.0) for s in sysids}  # NED [m/s]
        self.last: dict[tuple[int, str], object] = {}
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None

    def _pump(self, sysid: int) -> None:
        conn = self.conns[sysid]
        while (msg := conn.recv_match(blocking=False)) is not None:
            if msg.get_type() != "BAD_DATA" and msg.get_srcSystem() == sysid and msg.get_srcComponent() == 1:
                self.last[(sysid, msg.get_type())] = msg

    def _beat(self) -> None:
        for conn in self.conns.values():
            conn.mav.heartbeat_send(*GcsHeartbeat().as_args())

    def wait(self, pred, timeout: float, what: str) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            with self._lock:
                if self._thread is None:
                    self._beat()
                    for s in self.conns:
                        self._pump(s)
                if pred():
                    return
            time.sleep(0.05)
        state = {s: (self.armed(s), self.mode(s), round(self.altitude(s), 2)) for s in self.conns}
        raise AssertionError(f"pilot: {what} not seen within {timeout} s (armed, mode, altitude: {state})")

    def command(self, sysid: int, cmd: int, *params: float) -> None:
        p = [float(x) for x in params] + [0.0] * 7
        with self._lock:
            self.conns[sysid].mav.command_long_send(sysid, 1, cmd, 0, *p[:7])

    def mode(self, sysid: int) -> Px4Mode | None:
        hb = self.last.get((sysid, "HEARTBEAT"))
        try:
            return None if hb is None else Px4Mode.from_custom_mode(hb.custom_mode)
        except ValueError:
            return None

    def armed(self, sysid: int) -> bool:
        hb = self.last.get((sysid, "HEARTBEAT"))
        return hb is not None and bool(hb.base_mode & 128)

    def altitude(self, sysid: int) -> float:
        lp = self.last.get((sysid, "LOCAL_POSITION_NED"))
        return -math.inf if lp is None else -lp.z

    def _stream(self) -> None:
        k = 0
        while not self._stop.is_set():
            with self._lock:
                for s, conn in self.conns.items():
                    vn, ve, vd = self.velocity[s]
                    conn.mav.set_position_target_local_ned_send(0, s, 1, 1, VELOCITY_MASK, 0, 0, 0, vn, ve, vd,
                                                                0, 0, 0, 0, 0)
                    self._pump(s)
                if k % 10 == 0:
                    self._beat()
            k += 1
            self._stop.wait(0.05)

    def fly(self, altitude: float) -> None:
        sysids = list(self.conns)
        self.wait(lambda: all((s, "HEARTBEAT") in self.last for s in sysids), 20.0, "a HEARTBEAT of every vehicle")
        for s in sysids:
            self.command(s, ARM_DISARM, 1)
        self.wait(lambda: all(self.armed(s) for s in sysids), 20.0, "every vehicle armed")
        self.wait(lambda: all((s, "GLOBAL_POSITION_INT") in self.last for s in sysids), 20.0, "positions")
        for s in sysids:  # param 7 is AMSL: the ground's, plus the altitude wanted
            gp = self.last[(s, "GLOBAL_POSITION_INT")]
            ground = (gp.alt - gp.relative_alt) * 1e-3
            self.command(s, NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan, ground + altitude)
        self.wait(lambda: all(self.altitude(s) > altitude - 0.4 for s in sysids), 60.0, "every vehicle up")
        self._thread = threading.Thread(target=self._stream, daemon=True)
        self._thread.start()
        time.sleep(0.5)  # PX4 takes OFFBOARD only with setpoints streaming
        for s in sysids:
            self.command(s, DO_SET_MODE, 1, Px4Mode.OFFBOARD.main, Px4Mode.OFFBOARD.sub)
        self.wait(lambda: all(self.mode(s) is Px4Mode.OFFBOARD for s in sysids), 20.0, "every vehicle in OFFBOARD")
        for k, s in enumerate(sysids):  # a slow drift of the pilot's own, different per vehicle
            a = 2 * math.pi * k / len(sysids)
            self.velocity[s] = (0.15 * math.cos(a), 0.15 * math.sin(a), 0.0)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        for conn in self.conns.values():
            conn.close()


def _shadow_mission(tmp: Path, base_port: int) -> Path:
    text = PAPER.read_text(encoding="utf-8")
    m = load_mission(PAPER)
    head, sep, agents = text.partition("[[agents]]")
    blocks = (sep + agents).split("[[agents]]")[1:]
    out = [head]
    for k, block in enumerate(blocks):
        assert k < m.n
        out.append(f'[[agents]]\nmavlink = "udpin://127.0.0.1:{base_port + k}"' + block)
    path = tmp / "shadow.toml"
    path.write_text("".join(out), encoding="utf-8")
    assert [a.mavlink for a in load_mission(path).agents] == [f"udpin://127.0.0.1:{base_port + k}"
                                                               for k in range(m.n)]
    return path


def _tlog_sources(path: Path) -> dict[int, int]:
    conn = mavutil.mavlink_connection(str(path), dialect="common")
    seen: dict[int, int] = {}
    while (msg := conn.recv_match()) is not None:
        if msg.get_type() != "BAD_DATA":
            seen[msg.get_srcSystem()] = seen.get(msg.get_srcSystem(), 0) + 1
    conn.close()
    return seen


def test_shadow_follows_a_pilots_flight_sends_nothing_and_rerun_reproduces(tmp_path: Path):
    m = load_mission(PAPER)
    sysids = list(range(1, m.n + 1))
    alt = float(m.agents[0].position[2])
    with SimProcess(n=m.n, mission=str(PAPER)) as sim:
        mission = _shadow_mission(tmp_path, sim.base_port)
        pilot = Pilot(sim.ready["local_ports"], sysids)
        try:
            pilot.fly(alt)
            log = tmp_path / "shadow"
            res = _gcs("run", str(mission), "--shadow", "--duration", "3", "--log", str(log))
            out = res.stdout + res.stderr
            assert res.returncode == 0, out
            # The pilot still has them: armed, in OFFBOARD, at altitude; the supervisor landed nothing.
            pilot.wait(lambda: all(pilot.armed(s) and pilot.mode(s) is Px4Mode.OFFBOARD
                                   and pilot.altitude(s) > alt - 1.0 for s in sysids), 10.0,
                       "every vehicle still flown by the pilot")
        finally:
            pilot.close()
    assert "watched" in out and "shadow" in out
    flown = read_log(log / "mission.jsonl")
    assert flown.header.get("shadow") is True
    steps = int(round(3.0 / m.dt)) + 1
    assert len(flown.t) == steps
    assert np.all(flown.active)
    # The controllers ran on the pilot's flight: a command per agent and step, not zero.
    assert np.all(np.linalg.norm(flown.u, axis=2).max(axis=0) > 0)
    # The logged states follow the pilot's drift (0.15 m/s for 3 s), not the supervisor's commands.
    moved = np.linalg.norm(flown.states[-1, :, :2] - flown.states[0, :, :2], axis=1)
    assert np.all((moved > 0.2) & (moved < 1.5)), moved
    kinds = [e["kind"] for e in flown.events]
    assert "shadow" in kinds
    for never in ("arm", "offboard", "takeoff_done", "hold", "land", "landed", "camera_information_request"):
        assert never not in kinds, never
    # Not one frame from the supervisor: every frame in the tlog came from a vehicle.
    sources = _tlog_sources(log / "mission.tlog")
    assert GCS_SYSID not in sources and PILOT_SYSID not in sources, sources
    assert set(sources) == set(sysids), sources
    # This build, open loop on the shadow's own log, commands what it logged.
    rr = _gcs("replay", str(log), "--rerun", "--check", "--quiet")
    assert rr.returncode == 0, rr.stdout + rr.stderr
    print(out[-2500:], rr.stdout[-1500:], f"tlog sources {sources}", sep="\n")


def test_shadow_refuses_the_built_in_simulator():
    res = _gcs("run", str(PAPER), "--shadow", "--sim", "--duration", "1", timeout=60)
    assert res.returncode == 2, res.stdout + res.stderr
    assert "--shadow" in res.stdout + res.stderr


def test_sim_forwards_every_vehicle_to_the_ground_station_port(tmp_path: Path):
    """`gcs run --sim --gcs-port P`: a ground station listening on P (QGroundControl's 14550 by default)
    sees every simulated vehicle's heartbeats and positions while the mission flies."""
    (port,) = free_udp_ports(1)
    watcher = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=PILOT_SYSID, dialect="common")
    seen: dict[int, set[str]] = {}
    stop = threading.Event()

    def listen() -> None:
        while not stop.is_set():
            msg = watcher.recv_match(blocking=True, timeout=0.2)
            if msg is not None and msg.get_type() != "BAD_DATA":
                seen.setdefault(msg.get_srcSystem(), set()).add(msg.get_type())

    th = threading.Thread(target=listen, daemon=True)
    th.start()
    try:
        res = _gcs("run", str(PAPER), "--sim", "--duration", "1", "--gcs-port", str(port), "--quiet",
                   "--log", str(tmp_path / "fwd"))
    finally:
        stop.set()
        th.join(timeout=5)
        watcher.close()
    assert res.returncode == 0, res.stdout + res.stderr
    for s in range(1, 5):
        assert {"HEARTBEAT", "LOCAL_POSITION_NED"} <= seen.get(s, set()), (s, sorted(seen))
    assert GCS_SYSID not in seen  # the supervisor's own frames go to the vehicles, not to the watcher
    started = next(e for e in read_log(tmp_path / "fwd" / "mission.jsonl").events if e["kind"] == "sim_started")
    assert started["ready"]["gcs_port"] == port


@pytest.mark.parametrize("bad", ["70000", "-1"])
def test_gcs_port_is_checked(bad: str):
    res = _gcs("run", str(PAPER), "--sim", "--gcs-port", bad, "--duration", "1", timeout=60)
    assert res.returncode == 2, res.stdout + res.stderr
    assert "--gcs-port" in res.stdout + res.stderr
