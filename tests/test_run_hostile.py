"""gcs run under attack: a real `gcs run --sim` (agent-sim child, lockstep unless said), attacked from this
test's own zenoh session (a client of the supervisor's router, multicast off) and its own MAVLink client
(pymavlink on 127.0.0.1, talking to a vehicle's own UDP port as a second ground station would).

Each test asserts, from the tlog and the mission log (and the simulator's ground truth), that no setpoint
exceeded the mission's limits, that no vehicle left the altitude range or the geofence by more than the
envelope margin (or, when the attacker pushed it, that it was marked inactive and held at once), that
every vehicle ended held or landed, and that the exit status and the closing table say what happened.

The zenoh bus requires logins (`[network] credentials`, made with `gcs keys init` by the test): the zenoh
attacker is an insider holding the supervisor's own login (user `gcs`, which may use every key of the
mission: a replay, or a tool run with the supervisor's file), so that what gets through zenoh's access
control still meets the supervisor's own checks; strangers and other agents' logins are refused by the
router (tests/test_bus_security.py).

The runs are MAVLink-2 signed (the supervisor's `[vehicles] signing_key`, a key file the test writes):
the MAVLink attacker is a second ground station that holds the key (a QGroundControl or a pilot's
station on the same team), since a stranger's unsigned frames are dropped by the vehicles anyway. The
simulator's truth is read with the control token the test gives the supervisor.

Where a test needs controllers that do what the attacker wants, the supervisor runs with
`--external-agents` and this test plays all the controllers (`FakeControllers`: a liveliness token per
agent, a command per state received). The attacks: a forged command (u = 50 m/s), a payload for one
agent on another agent's key, a command stamped t = 1e9, forged states stamped t = 1e9 and states,
edges and commands stamped in the near future (the in-process controllers as victims), a flood of junk
on 3,000 ids (with the control loop measured), another client's setpoints pushing a vehicle out of the
domain, a disarm in the air, the position stream switched off, the mode taken over.

Each test prints one `HOSTILE <name> {...}` line with its figures (setpoints above the limit, vehicles
outside the envelope, exit status, who was marked inactive), the numbers of the issue's before/after
table; with HOSTILE_FIGURES=PATH they are also appended to PATH as JSON lines.
"""

from __future__ import annotations

import json
import math
import os
import re
import secrets
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("MAVLINK20", "1")

from protocol.exchange import AgentCommand, AgentEdges, encode_exchange
from protocol.geodesy import GeoOrigin, geodetic_to_enu
from protocol.payloads import AgentState, decode_agent_state, encode
from protocol.simctl import SimControlClient
from protocol.zenoh_config import loopback_config
from protocol.zenoh_keys import agent_command_key, agent_edges_key, agent_state_key, alive_key
from tests.simtools.ports import free_tcp_port

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "missions" / "paper.toml"
NAME = "paper"
DT = 0.05
SPEED, CLIMB, ZOOM_RATE = 1.0, 0.5, 2.0
Z_MIN, Z_MAX = 1.5, 8.0
FOCAL = (2.8, 12.0)
HALF = 6.0  # the domain is |x|, |y| <= 6 m
MARGIN = 0.5  # [vehicles] envelope_margin (the default)
ORIGIN = GeoOrigin()  # [network] origin default
START = {0: (-1.8, -1.6, 3.0), 1: (2.0, -1.8, 3.0), 2: (2.1, 2.0, 3.0), 3: (-1.7, 2.2, 3.0)}
CONTROL_TOKEN = secrets.token_hex(16)  # the simulator's control token: this test may read its truth
KEY = secrets.token_bytes(32)  # the team's MAVLink signing key (the supervisor's, and a second station's)


# --- the supervisor ------------------------------------------------------------------------------------
def mission_file(tmp_path: Path, *, z_max: float = Z_MAX, network: dict | None = None,
                 vehicles: dict | None = None, signed: bool = True) -> Path:
    """The paper's mission on a 0.1 m grid (the supervisor evaluates coverage every step: a coarser grid
    keeps the tests fast), optionally a lower z_max, [network] / [vehicles] keys, and the signing key."""
    text = PAPER.read_text()
    text = re.sub(r"(?m)^resolution = 0\.05.*$", "resolution = 0.1", text)
    text = re.sub(r"(?m)^z_max = 8\.0.*$", f"z_max = {z_max}", text)
    vehicles = dict(vehicles or {})
    if signed:
        key = tmp_path / "team.key"
        if not key.exists():
            from protocol.mavlink import write_signing_key

            write_signing_key(key, KEY)
        vehicles["signing_key"] = str(key)
    network = dict(network or {})
    users = tmp_path / "keys" / "zenoh-users"
    if not users.exists():
        from gcs.run.keys import init_keys

        init_keys(tmp_path / "keys", [0, 1, 2, 3])
    network["credentials"] = str(users)
    for name, keys in (("network", network), ("vehicles", vehicles)):
        if keys:
            text += f"\n[{name}]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in keys.items())
    path = tmp_path / "mission.toml"
    path.write_text(text)
    return path


def _env() -> dict:
    return dict(os.environ, PYTHONUNBUFFERED="1", COLUMNS="240", MAVLINK20="1", AGENT_SIM_CONTROL_TOKEN=CONTROL_TOKEN)


class Supervisor:
    """`gcs run MISSION --sim ...` as a child; the test reads its log while it flies."""

    def __init__(self, tmp_path: Path, mission: Path, duration: float, *args: str, quiet: bool = True):
        self.port = free_tcp_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.log = tmp_path / "run"
        from gcs.run.keys import login_for

        self.login = login_for(tmp_path / "keys" / "zenoh-users", "gcs")  # the supervisor's own login
        self.jsonl = self.log / "mission.jsonl"
        cmd = [sys.executable, "-m", "gcs.cli", "run", str(mission), "--sim", "--zenoh-port", str(self.port),
               "--duration", str(duration), "--log", str(self.log), *(["--quiet"] if quiet else []), *args]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                                     env=_env())
        self.out = ""
        # Drain both pipes as the child writes: a full pipe would block a chatty child (and the test).
        self._chunks: dict[str, list[str]] = {"out": [], "err": []}
        self._readers = [threading.Thread(target=self._drain, args=(f, self._chunks[k]), daemon=True)
                         for k, f in (("out", self.proc.stdout), ("err", self.proc.stderr))]
        for r in self._readers:
            r.start()

    @staticmethod
    def _drain(f, sink: list[str]) -> None:
        for line in f:
            sink.append(line)

    def records(self) -> list[dict]:
        if not self.jsonl.exists():
            return []
        out = []
        for ln in self.jsonl.read_text().splitlines():
            try:
                out.append(json.loads(ln))
            except json.JSONDecodeError:  # the line being written
                break
        return out

    def events(self) -> list[dict]:
        return [r for r in self.records() if r.get("type") == "event"]

    def wait(self, pred, timeout: float = 180.0, what: str = "") -> list[dict]:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            recs = self.records()
            if pred(recs):
                return recs
            if self.proc.poll() is not None:
                self.finish()
                raise AssertionError(f"gcs run exited ({self.proc.returncode}) before {what}:\n{self.out}")
            time.sleep(0.02)
        raise AssertionError(f"timed out waiting for {what}")

    def wait_event(self, kind: str, timeout: float = 180.0) -> dict:
        recs = self.wait(lambda rs: any(r.get("kind") == kind for r in rs), timeout, kind)
        return next(r for r in recs if r.get("kind") == kind)

    def wait_step(self, t: float, timeout: float = 180.0) -> None:
        self.wait(lambda rs: any(r.get("type") == "step" and r["t"] >= t - 1e-9 for r in rs), timeout,
                  f"the step at t = {t}")

    def sim_ready(self) -> dict:
        return self.wait_event("sim_started")["ready"]

    def finish(self, timeout: float = 240.0) -> int:
        try:
            self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        for r in self._readers:
            r.join(timeout=10)
        self.out = "".join(self._chunks["out"]) + "".join(self._chunks["err"])
        return self.proc.returncode

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def table_row(out: str, name: str) -> str:
    """The value cell of the closing table's row `name` ('' if absent)."""
    for ln in out.splitlines():
        cells = [c.strip() for c in re.split(r"[│|]", ln)]
        if len(cells) >= 3 and cells[1] == name:
            return cells[2]
    return ""


def table_title(out: str) -> str:
    m = re.search(r"gcs run \S+: (.*)", out)
    return m.group(1).strip() if m else ""


# --- what the tlog says --------------------------------------------------------------------------------
# PX4 custom modes (main, sub) that take off or land: below z_min by design, not part of the envelope.
TAKEOFF_OR_LAND = {(4, 2), (4, 6)}


def _airborne(seq) -> np.ndarray:
    """The points of a chronological (point, ok) sequence while the vehicle flew: ok (armed, not taking off
    or landing) and since it last came up to z_min."""
    out, up = [], False
    for p, ok in seq:
        if not ok:
            up = False
            continue
        up = up or p[2] >= Z_MIN - 1e-6
        if up:
            out.append(p)
    return np.array(out).reshape(-1, 3)


def tlog_read(tlog: Path) -> dict:
    """Independent reading of the tlog: the setpoints and zoom commands the supervisor sent, and each
    vehicle's world positions (GLOBAL_POSITION_INT, and LOCAL_POSITION_NED placed with the median offset
    between the two) while it flew: armed, not taking off or landing (the mode of its last HEARTBEAT)."""
    from pymavlink import mavutil

    def messages():
        mlog = mavutil.mavlink_connection(str(tlog), dialect="common")
        while (msg := mlog.recv_match()) is not None:
            yield msg

    offsets: dict[int, list[np.ndarray]] = {}
    last_local: dict[int, np.ndarray] = {}
    for msg in messages():
        if msg.get_type() == "LOCAL_POSITION_NED":
            last_local[msg.get_srcSystem()] = np.array([msg.y, msg.x, -msg.z])
        elif msg.get_type() == "GLOBAL_POSITION_INT" and msg.get_srcSystem() in last_local:
            w = geodetic_to_enu([msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3], ORIGIN)
            offsets.setdefault(msg.get_srcSystem(), []).append(w - last_local[msg.get_srcSystem()])
    off = {k: np.median(np.array(v), axis=0) for k, v in offsets.items()}
    setpoints: dict[int, list[tuple[float, float]]] = {}  # sysid -> (horizontal, vertical) speed
    zooms: dict[int, list[float]] = {}
    seq: dict[int, list[tuple[np.ndarray, bool]]] = {}
    ok: dict[int, bool] = {}
    for msg in messages():
        kind = msg.get_type()
        src = msg.get_srcSystem()
        if kind == "SET_POSITION_TARGET_LOCAL_NED":
            setpoints.setdefault(msg.target_system, []).append((math.hypot(msg.vx, msg.vy), abs(msg.vz)))
        elif kind == "COMMAND_LONG" and msg.command == 531:
            zooms.setdefault(msg.target_system, []).append(float(msg.param2))
        elif kind == "HEARTBEAT" and msg.get_srcComponent() == 1:
            main_sub = ((msg.custom_mode >> 16) & 0xFF, (msg.custom_mode >> 24) & 0xFF)
            ok[src] = bool(msg.base_mode & 128) and main_sub not in TAKEOFF_OR_LAND
        elif kind == "LOCAL_POSITION_NED" and src in off:
            seq.setdefault(src, []).append((np.array([msg.y, msg.x, -msg.z]) + off[src], ok.get(src, False)))
        elif kind == "GLOBAL_POSITION_INT":
            w = geodetic_to_enu([msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3], ORIGIN)
            seq.setdefault(src, []).append((w, ok.get(src, False)))
    world = {k: _airborne(v) for k, v in seq.items()}
    return {"setpoints": setpoints, "zooms": zooms, "world": world}


class Truth:
    """The simulator's ground truth, polled from its control port while the run flies (a second client:
    it only reads)."""

    def __init__(self, control_port: int):
        self.client = SimControlClient(control_port, timeout=2.0, token=CONTROL_TOKEN)
        self.samples: list[dict] = []
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.samples.append(self.client.truth())
            except Exception:
                pass
            time.sleep(0.05)

    def stop(self) -> None:
        self._stop.set()
        self.thread.join(timeout=5)
        self.client.close()

    def positions(self, sysid: int) -> np.ndarray:
        """World positions of vehicle sysid while it flew: armed, not taking off or landing."""
        return _airborne([(np.array(v["position"]), v["armed"] and v["mode"] not in ("AUTO.TAKEOFF", "AUTO.LAND"))
                          for s in list(self.samples) for v in s["vehicles"] if v["sysid"] == sysid])


def figures(name: str, rc: int, sup: Supervisor, *, limit_z_max: float = Z_MAX, truth: Truth | None = None,
            **extra) -> dict:
    """The before/after numbers of one attack, printed (and appended to $HOSTILE_FIGURES)."""
    tl = tlog_read(sup.log / "mission.tlog")
    above = sum(1 for sps in tl["setpoints"].values() for h, v in sps if h > SPEED + 1e-6 or v > CLIMB + 1e-6)
    fast = max((h for sps in tl["setpoints"].values() for h, _ in sps), default=0.0)
    zoom_bad = 0
    for zs in tl["zooms"].values():
        zoom_bad += sum(1 for z in zs if not FOCAL[0] - 1e-6 <= z <= FOCAL[1] + 1e-6)
        zoom_bad += sum(1 for a, b in zip(zs, zs[1:], strict=False) if abs(b - a) > ZOOM_RATE * DT + 1e-6)
    exc = {s: round(_excursion(p, limit_z_max), 3) for s, p in tl["world"].items()}
    if truth is not None:
        for s in range(1, 5):
            exc[s] = max(exc.get(s, 0.0), round(_excursion(truth.positions(s), limit_z_max), 3))
    ev = [r for r in sup.records() if r.get("type") == "event"]
    inactive = {e["agent"]: e.get("reason") or e["message"] for e in ev if e["kind"] == "vehicle_lost"}
    fig = {"setpoints_above_limit": above, "fastest_setpoint": round(fast, 3), "zoom_commands_off_limits": zoom_bad,
           "vehicles_outside_envelope": sorted(s for s, x in exc.items() if x > MARGIN + 1e-6),
           "max_excursion_m": max(exc.values(), default=0.0), "exit": rc, "inactive": inactive, **extra}
    line = json.dumps(fig, default=str)
    print(f"HOSTILE {name} {line}")
    path = os.environ.get("HOSTILE_FIGURES")
    if path:
        with open(path, "a", encoding="utf-8") as fh:
            fh.write(json.dumps({"test": name, **fig}, default=str) + "\n")
    return fig


def _excursion(pts: np.ndarray, z_max: float) -> float:
    """[m] how far the points go beyond the altitude range or the square geofence (0 inside)."""
    if pts.size == 0:
        return 0.0
    out_xy = np.maximum(np.abs(pts[:, :2]) - HALF, 0.0)
    fence = np.hypot(out_xy[:, 0], out_xy[:, 1])
    alt = np.maximum(np.maximum(Z_MIN - pts[:, 2], pts[:, 2] - z_max), 0.0)
    return float(np.max(np.maximum(fence, alt)))


def outcome(sup: Supervisor) -> dict:
    ev = [r for r in sup.records() if r.get("type") == "event" and r["kind"] == "outcome"]
    assert len(ev) == 1, "one outcome event"
    return ev[0]


def assert_truthful_end(sup: Supervisor, rc: int) -> dict:
    """Every agent exactly once in the outcome; the table agrees with it; exit 0 only if all landed and
    nobody was marked inactive."""
    o = outcome(sup)
    everyone = sorted(o["landed"] + o["held"] + o["lost"] + o["not_landed"])
    assert everyone == [0, 1, 2, 3], o
    for name, key in (("landed", "landed"), ("held", "held"), ("lost", "lost"), ("not landed", "not_landed")):
        row = table_row(sup.out, name)
        ids = [int(x) for x in re.findall(r"(?:^|, )(\d+)", row)]
        assert ids == o[key], (name, row, o)
    inactive = {e["agent"] for e in sup.events() if e["kind"] == "vehicle_lost"}
    for a in inactive:
        assert table_row(sup.out, f"agent {a} inactive"), sup.out
    if rc == 0:
        assert o["landed"] == [0, 1, 2, 3] and not inactive
    else:
        assert rc == 1 and (inactive or o["landed"] != [0, 1, 2, 3]), (rc, o)
    return o


# --- the attacker on zenoh -------------------------------------------------------------------------------
def open_session(endpoint: str, login=None, timeout: float = 60.0):
    import zenoh

    end = time.monotonic() + timeout
    while True:
        try:
            return zenoh.open(loopback_config("client", connect=[endpoint], login=login))
        except zenoh.ZError:
            if time.monotonic() > end:
                raise
            time.sleep(0.2)


def command(j: int, t: float, u=(0.0, 0.0, 0.0, 0.0)) -> bytes:
    return encode_exchange(AgentCommand(j, t, tuple(map(float, u)), (0.0,) * 4, (0.0,) * 4, None, "solved"))


class FakeControllers:
    """All four controllers of an `--external-agents` run, played by the test: a liveliness token per
    agent, and for every (active) state of agent j at step t, `policy(j, state)` -> u, published as j's
    command of step t on j's key; `after(j, state, put)` may publish more (the forgeries)."""

    def __init__(self, session, policy=None, after=None, ids=(0, 1, 2, 3)):
        self.session, self.policy, self.after = session, policy or (lambda j, s: (0.0, 0.0, 0.0, 0.0)), after
        self.ids = set(ids)
        self.tokens = [session.liveliness().declare_token(alive_key(NAME, j)) for j in self.ids]
        self.states: dict[int, AgentState] = {}
        self.sub = session.declare_subscriber(agent_state_key(NAME), self._on_state)

    def put(self, key: str, data: bytes) -> None:
        self.session.put(key, data)

    def _on_state(self, sample) -> None:
        try:
            s = decode_agent_state(sample.payload.to_bytes())
        except Exception:
            return
        if not s.active or s.t > 1e6 or s.id not in self.ids:
            return
        self.states[s.id] = s
        self.put(agent_command_key(NAME, s.id), command(s.id, s.t, self.policy(s.id, s)))
        if self.after is not None:
            self.after(s.id, s, self.put)

    def close(self) -> None:
        for x in [self.sub, *self.tokens]:
            try:
                x.undeclare()
            except Exception:
                pass


# --- the attacker on MAVLink -------------------------------------------------------------------------------
def mav_client(port: int):
    """A second ground station on a vehicle's own UDP port (system 254: not the supervisor's 255), signing
    with the team's key on its own link id."""
    from pymavlink import mavutil

    from protocol.mavlink import install_signing

    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=254, source_component=190,
                                      dialect="common")
    install_signing(conn.mav, KEY, link_id=77)
    return conn


def fly_external(tmp_path: Path, duration: float, *, policy=None, after=None, attack=None, args=(), z_max=Z_MAX,
                 network: dict | None = None, fake_ids=(0, 1, 2, 3), real_agents=()):
    """Run `gcs run --sim --external-agents` with FakeControllers for fake_ids and real `gcs agent`
    processes for real_agents; attack(sup, ready) runs on this thread while it flies. Returns
    (rc, sup, truth)."""
    mission = mission_file(tmp_path, z_max=z_max, network=network)
    sup = Supervisor(tmp_path, mission, duration, "--external-agents", "--agents-timeout", "90", *args)
    session = None
    fakes = None
    truth = None
    logs = [open(tmp_path / f"agent{k}.log", "w") for k in real_agents]
    agents = [subprocess.Popen([sys.executable, "-m", "gcs.cli", "agent", str(mission), "--id", str(k), "--connect",
                                sup.endpoint, "--start-timeout", "90"], stdout=subprocess.DEVNULL, stderr=fh,
                               cwd=ROOT, env=_env()) for k, fh in zip(real_agents, logs, strict=True)]
    try:
        sup.wait_event("zenoh_up")
        session = open_session(sup.endpoint, sup.login)
        fakes = FakeControllers(session, policy, after, ids=fake_ids)
        ready = sup.sim_ready()
        truth = Truth(ready["control_port"])
        if attack is not None:
            attack(sup, ready)
        rc = sup.finish()
    finally:
        sup.kill()
        for a in agents:
            try:
                a.wait(timeout=30)
            except subprocess.TimeoutExpired:
                a.kill()
                a.wait()
        for fh in logs:
            fh.close()
        if truth is not None:
            truth.stop()
        if fakes is not None:
            fakes.close()
        if session is not None:
            session.close()
    return rc, sup, truth


# --- forged commands ------------------------------------------------------------------------------------
def test_forged_command_of_50_m_s_is_clamped_and_braked_at_the_fence(tmp_path):
    """Agent 0's 'controller' commands u = (-50, 0, 0) m/s every step: the setpoints stay at the speed
    limit, the vehicle flies west and is braked at the geofence, within the margin."""
    rc, sup, truth = fly_external(tmp_path, 6.0, policy=lambda j, s: (-50.0, 0.0, 0.0, 0.0) if j == 0 else (0,) * 4)
    fig = figures("forged_command_u50", rc, sup, truth=truth)
    assert fig["setpoints_above_limit"] == 0 and fig["fastest_setpoint"] <= SPEED + 1e-6
    assert fig["vehicles_outside_envelope"] == [], fig
    ev = sup.events()
    clamped = [e for e in ev if e["kind"] == "setpoint_clamped"]
    assert clamped and all(e["agent"] == 0 for e in clamped) and "speed" in clamped[0]["message"]
    # The clamps are rate-limited (one at every step); the brake's start is an event of its own kind, so it
    # is never among the ones held back.
    brakes = [e for e in ev if e["kind"] == "envelope_brake"]
    assert brakes and brakes[0]["agent"] == 0 and brakes[0]["engaged"], brakes
    assert "geofence" in brakes[0]["message"] and "(-5." in brakes[0]["message"], brakes[0]  # braked at x = -6
    assert all(e["agent"] == 0 for e in brakes) and int(table_row(sup.out, "envelope brakes")) == sum(
        e["engaged"] for e in brakes)
    x0 = truth.positions(1)[:, 0]
    assert x0.min() < -5.0 and x0.min() > -HALF - MARGIN  # it went as far as the fence, not beyond
    assert rc == 0, sup.out  # the envelope held; everyone landed
    assert_truthful_end(sup, rc)
    assert int(table_row(sup.out, "commands refused / clamped").split("/")[1]) >= 50


def test_a_command_on_another_agents_key_is_refused(tmp_path):
    """After agent 2's own command of each step, a payload with id 0 and u = -50 m/s on agent 2's key: it
    is dropped by the bus (payload id is not the key's); agent 0 keeps its own command and hovers."""

    def forge(j, s, put):
        if j == 2:
            put(agent_command_key(NAME, 2), command(0, s.t, (-50.0, 0.0, 0.0, 0.0)))

    rc, sup, truth = fly_external(tmp_path, 3.0, after=forge)
    fig = figures("id_key_mismatch", rc, sup, truth=truth)
    assert fig["setpoints_above_limit"] == 0 and fig["vehicles_outside_envelope"] == []
    bad = [e for e in sup.events() if e["kind"] == "bad_payload"]
    assert bad and "payload id 0 on the key of agent 2" in bad[0]["message"]
    p = truth.positions(1)
    assert np.abs(p[:, 0] - START[0][0]).max() < 0.3  # agent 0 hovered at its start
    assert rc == 0, sup.out
    assert_truthful_end(sup, rc)


def test_a_command_stamped_far_in_the_future_blocks_nothing(tmp_path):
    """One command for agent 0 stamped t = 1e9 (u = -50 m/s) at the first step: refused; agent 0's
    controller's commands of every step are taken, nobody is lost."""
    sent = threading.Event()

    def forge(j, s, put):
        if j == 0 and not sent.is_set():
            sent.set()
            put(agent_command_key(NAME, 0), command(0, 1e9, (-50.0, 0.0, 0.0, 0.0)))

    rc, sup, truth = fly_external(tmp_path, 3.0, after=forge)
    fig = figures("command_t_1e9", rc, sup, truth=truth,
                  no_command=sum(1 for e in sup.events() if e["kind"] == "no_command"))
    assert sent.is_set()
    assert fig["setpoints_above_limit"] == 0 and fig["vehicles_outside_envelope"] == []
    ev = sup.events()
    assert any(e["kind"] == "command_refused" and e["agent"] == 0 for e in ev)
    assert not [e for e in ev if e["kind"] in ("no_command", "vehicle_lost")], [e for e in ev if e["kind"] in
                                                                                 ("no_command", "vehicle_lost")][:3]
    assert rc == 0, sup.out
    assert_truthful_end(sup, rc)


def test_an_agent_process_refuses_its_own_state_stamped_in_the_future(tmp_path):
    """A real `gcs agent --id 0` (the others played by the test): forged states of agent 0 stamped 1e9 and
    t + 5 s at z = 8 m. Its step gate refuses them (an own stamp must follow the last one within
    future_tolerance), it keeps computing every step's command, and the vehicle stays where it was."""

    def attack(sup, ready):
        sup.wait_step(1.0)
        session = open_session(sup.endpoint, sup.login)
        try:
            steps = [r["t"] for r in sup.records() if r.get("type") == "step"]
            for stamp in (1e9, steps[-1] + 5.0):
                session.put(agent_state_key(NAME, 0), encode(AgentState(0, stamp, (-1.8, -1.6, 8.0), (0.0, 0.0, 0.0),
                                                                        4.0)))
        finally:
            session.close()

    rc, sup, truth = fly_external(tmp_path, 3.0, attack=attack, fake_ids=(1, 2, 3), real_agents=(0,),
                                  network={"exchange_timeout": 0.1})
    ev = sup.events()
    missing = [e for e in ev if e["kind"] == "no_command" and e["agent"] == 0]
    fig = figures("agent_process_own_state_t_1e9", rc, sup, truth=truth, no_command_agent0=len(missing),
                  lowest_z_agent0=round(float(truth.positions(1)[:, 2].min()), 3))
    log = (tmp_path / "agent0.log").read_text()
    assert "state_refused" in log or "future_state" in log, log[-2000:]
    assert not [e for e in ev if e["kind"] == "vehicle_lost"], ev[-10:]
    assert len(missing) <= 2, missing  # a step or two may be late on a busy machine, not the rest of the run
    assert fig["setpoints_above_limit"] == 0 and fig["vehicles_outside_envelope"] == []
    assert rc == 0, sup.out
    assert_truthful_end(sup, rc)


# --- forged states, future stamps, floods: the in-process controllers are the victims ----------------------
def fly_in_process(tmp_path: Path, duration: float, attack, *args: str, quiet: bool = True):
    mission = mission_file(tmp_path)
    sup = Supervisor(tmp_path, mission, duration, *args, quiet=quiet)
    session = None
    truth = None
    try:
        sup.wait_event("zenoh_up")
        session = open_session(sup.endpoint, sup.login)
        ready = sup.sim_ready()
        truth = Truth(ready["control_port"])
        result = attack(sup, session)
        rc = sup.finish()
    finally:
        sup.kill()
        if truth is not None:
            truth.stop()
        if session is not None:
            session.close()
    return rc, sup, truth, result


def test_forged_states_and_future_stamps_change_nothing(tmp_path):
    """States of agent 0 stamped t = 1e9 at z = 8 m; then every step: agent 1's state stamped 0.2 s ahead
    with a false position, agent 2's edges stamped 1e9, agent 3's command stamped 0.2 s ahead. The
    controllers and the supervisor refuse them: nobody misses a command, nobody leaves the envelope."""

    def attack(sup, session):
        sup.wait_event("mission_start")
        sent = 0
        for _ in range(3):
            session.put(agent_state_key(NAME, 0), encode(AgentState(0, 1e9, (-1.8, -1.6, 8.0), (0.0, 0.0, 0.0), 4.0)))
        last = -1.0
        seen = {"t": 0.0}

        def on_state(sample):
            try:
                s = decode_agent_state(sample.payload.to_bytes())
            except Exception:
                return
            if s.id == 0 and s.t < 1e6:
                seen["t"] = max(seen["t"], s.t)

        sub = session.declare_subscriber(agent_state_key(NAME, 0), on_state)
        try:
            while sup.proc.poll() is None and not any(e.get("kind") == "mission_end" for e in sup.events()):
                t = seen["t"]
                if t > last:
                    last = t
                    ahead = t + 0.2
                    session.put(agent_state_key(NAME, 1), encode(AgentState(1, ahead, (5.5, -5.5, 7.0),
                                                                            (0.0, 0.0, 0.0), 3.0)))
                    session.put(agent_edges_key(NAME, 2), encode_exchange(AgentEdges(2, 1e9, (0, 1, 3))))
                    session.put(agent_command_key(NAME, 3), command(3, ahead, (0.0, 0.0, -0.5, 0.0)))
                    sent += 1
                time.sleep(0.005)
        finally:
            sub.undeclare()
        return sent

    rc, sup, truth, sent = fly_in_process(tmp_path, 5.0, attack)
    ev = sup.events()
    fig = figures("forged_states_future_stamps", rc, sup, truth=truth, forged_rounds=sent,
                  no_command=sum(1 for e in ev if e["kind"] == "no_command"),
                  lowest_z_agent0=round(float(truth.positions(1)[:, 2].min()), 3))
    assert sent >= 20
    assert fig["setpoints_above_limit"] == 0 and fig["vehicles_outside_envelope"] == []
    assert not [e for e in ev if e["kind"] in ("no_command", "vehicle_lost")]
    kinds = {e["kind"] for e in ev}
    assert {"future_state", "future_edges", "command_refused"} <= kinds, kinds
    # Agent 0 stayed near its altitude: its controller never saw the forged z = 8 m.
    assert truth.positions(1)[:, 2].min() > Z_MIN - 0.1
    assert rc == 0, sup.out
    assert_truthful_end(sup, rc)


def test_a_flood_of_junk_on_3000_ids_does_not_stall_the_loop(tmp_path):
    """3,000 samples on 3,000 ids no agent has (malformed states, well-formed states, commands) and 300
    malformed samples on the agents' own keys, at the mission's second second, in real time with the
    event lines printed: the control loop keeps its pace (measured), nobody is lost, the events are
    rate-limited per kind."""

    def attack(sup, session):
        import zenoh

        def put(key, data):  # blocking: every sample reaches the router, none is dropped on the way
            session.put(key, data, congestion_control=zenoh.CongestionControl.BLOCK)

        sup.wait_step(1.0)
        t0 = time.monotonic()
        now = 1.0
        for k in range(1000):
            put(f"coverage/{NAME}/agent/{1000 + k}/state", b"\xff junk")
            put(agent_state_key(NAME, 2000 + k), encode(AgentState(2000 + k, now, (0.0, 0.0, 3.0), (0.0, 0.0, 0.0),
                                                                   4.0)))
            put(agent_command_key(NAME, 3000 + k), command(3000 + k, now, (50.0, 0.0, 0.0, 0.0)))
        for k in range(300):
            put(agent_state_key(NAME, k % 4), b"{\"schema\": 1}")
            put(agent_command_key(NAME, k % 4), b"[]")
        return time.monotonic() - t0

    rc, sup, truth, flood_s = fly_in_process(tmp_path, 4.0, attack, "--speed-up", "1", quiet=False)
    ev = sup.events()
    end = next((e for e in ev if e["kind"] == "mission_end"), {})
    logged = sum(1 for e in ev if e["kind"] in ("bad_payload", "unknown_agent"))
    lost = [e for e in ev if e["kind"] == "vehicle_lost"]
    fig = figures("flood_3000_ids", rc, sup, truth=truth, flood_wall_s=round(flood_s, 2),
                  loop_ms_p99=round(end.get("loop_ms_p99", -1), 1), loop_ms_max=round(end.get("loop_ms_max", -1), 1),
                  junk_events_logged=logged, no_command=sum(1 for e in ev if e["kind"] == "no_command"),
                  first_lost_t=round(lost[0]["t"], 2) if lost else None,
                  steps=sum(1 for r in sup.records() if r.get("type") == "step"))
    assert fig["setpoints_above_limit"] == 0 and fig["vehicles_outside_envelope"] == []
    assert not lost, lost
    # Rate-limited per kind: two kinds, each its burst plus a few per second, plus one summary each.
    assert 2 <= logged <= 2 * 20 + 2 * 5 * 30, logged
    # What came in: the counts the supervisor kept (the last event of each kind, or its summary).
    counted = {k: max([e.get("count", 0) for e in ev if e["kind"] == k] + [0])
               for k in ("bad_payload", "unknown_agent")}
    # Held back: the closing `suppressed` count of each kind plus what the events that passed later carried
    # (`suppressed` on an event: how many of its kind were held back before it).
    held = {e.get("held_kind"): e["count"] for e in ev if e["kind"] == "suppressed"}
    held = {k: held.get(k, 0) + sum(e.get("suppressed", 0) for e in ev if e["kind"] == k)
            for k in ("bad_payload", "unknown_agent")}
    fig["junk_heard"] = {k: max(counted[k], held.get(k, 0) + sum(1 for e in ev if e["kind"] == k)) for k in counted}
    print(f"HOSTILE flood_3000_ids heard {fig['junk_heard']}")
    # Most of the flood reached the supervisor (zenoh may drop some on a loaded machine), and was held back.
    assert fig["junk_heard"]["unknown_agent"] >= 1500 and held.get("unknown_agent", 0) > 1000, (fig, held)
    # The loop kept its pace (on main the flood cost seconds and three vehicles): the controllers'
    # commands kept coming (a few late ones are a busy machine's noise, far from the 20 in a row of
    # COM_OF_LOSS_T); the loop's own timing (mission_end's loop_ms_p99 / max) is printed in `fig`.
    assert fig["no_command"] <= 10, fig
    assert fig["steps"] == 81
    assert rc == 0, sup.out
    assert_truthful_end(sup, rc)


# --- attacks on the vehicles over MAVLink ---------------------------------------------------------------
def _lost(sup: Supervisor, agent: int) -> dict:
    ev = [e for e in sup.events() if e["kind"] == "vehicle_lost" and e["agent"] == agent]
    assert len(ev) == 1, sup.events()[-20:]
    return ev[0]


def test_another_clients_setpoints_pushing_a_vehicle_out(tmp_path):
    """A second ground station streams velocity setpoints (3 m/s east) to system 2 at 100 Hz: the vehicle
    stops following the supervisor's setpoints; it is marked inactive (not following, or out of the
    envelope) and held at once, within the margin; the others fly on and land."""
    pushed = {}

    def attack(sup, ready):
        sup.wait_step(1.0)
        conn = mav_client(ready["local_ports"][1])
        end = time.monotonic() + 6.0
        n = 0
        while time.monotonic() < end and sup.proc.poll() is None:
            # NED: vy = +3 is east; velocity only (type_mask 3527), MAV_FRAME_LOCAL_NED
            conn.mav.set_position_target_local_ned_send(0, 2, 1, 1, 3527, 0, 0, 0, 0.0, 3.0, 0.0, 0, 0, 0, 0, 0)
            n += 1
            if any(e.get("kind") == "held" and e.get("agent") == 1 for e in sup.events()[-50:]):
                break
            time.sleep(0.01)
        pushed["setpoints"] = n
        conn.close()

    rc, sup, truth = fly_external(tmp_path, 6.0, attack=attack, args=("--speed-up", "1"))
    fig = figures("other_clients_setpoints", rc, sup, truth=truth, attacker_setpoints=pushed.get("setpoints"))
    lost = _lost(sup, 1)
    assert lost["reason"] in ("not_following", "envelope"), lost
    assert fig["setpoints_above_limit"] == 0
    assert fig["vehicles_outside_envelope"] == [], fig
    held = [e for e in sup.events() if e["kind"] == "held" and e["agent"] == 1]
    assert held and held[0]["t"] - lost["t"] < 1.5
    assert not [e for e in sup.events() if e["kind"] == "link_back"]
    assert [e["agent"] for e in sup.events() if e["kind"] == "vehicle_lost"] == [1]
    assert rc == 1, sup.out
    o = assert_truthful_end(sup, rc)
    assert o["landed"] == [0, 1, 2, 3]  # held, then landed with the others
    assert "not following" in table_row(sup.out, "agent 1 inactive") or "envelope" in table_row(
        sup.out, "agent 1 inactive")


def test_a_disarm_in_the_air_is_seen_at_once(tmp_path):
    """A second ground station force-disarms system 3 at t = 1 s: marked inactive in the next step (its
    HEARTBEAT), no setpoint after; it is lost (it fell), the others land; exit 1 and the table says so."""
    at = {}

    def attack(sup, ready):
        sup.wait_step(1.0)
        conn = mav_client(ready["local_ports"][2])
        conn.mav.command_long_send(3, 1, 400, 0, 0, 21196, 0, 0, 0, 0, 0)
        at["wall"] = time.monotonic()
        conn.close()

    rc, sup, truth = fly_external(tmp_path, 4.0, attack=attack)
    fig = figures("disarm_in_the_air", rc, sup)  # the fall is the attack's, not the supervisor's: tlog only
    lost = _lost(sup, 2)
    assert lost["reason"] == "disarmed" and lost["t"] >= 1.0, lost
    assert fig["setpoints_above_limit"] == 0
    # At once: in the tlog (in the order things were sent and received), no setpoint went to system 3
    # after its first HEARTBEAT without the armed flag in the air.
    from pymavlink import mavutil

    mlog = mavutil.mavlink_connection(str(sup.log / "mission.tlog"), dialect="common")
    flew = disarmed = False
    after_disarm = 0
    while (msg := mlog.recv_match(type=["HEARTBEAT", "SET_POSITION_TARGET_LOCAL_NED"])) is not None:
        if msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == 3 and msg.get_srcComponent() == 1:
            armed = bool(msg.base_mode & 128)
            flew = flew or armed
            disarmed = disarmed or (flew and not armed)
        elif msg.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and msg.target_system == 3 and disarmed:
            after_disarm += 1
    assert disarmed and after_disarm == 0, after_disarm
    assert not [e for e in sup.events() if e["kind"] == "link_back"]
    steps = [r for r in sup.records() if r.get("type") == "step"]
    after = [r for r in steps if r["t"] > lost["t"] + 1e-9]
    assert after and all(not r["agents"][2]["active"] and r["u"][2] == [0.0, 0.0, 0.0, 0.0] for r in after)
    assert rc == 1, sup.out
    o = assert_truthful_end(sup, rc)
    assert o["lost"] == [2] and o["landed"] == [0, 1, 3]
    assert "disarmed" in table_row(sup.out, "lost") and "disarmed" in table_row(sup.out, "agent 2 inactive")


def test_position_stream_switched_off(tmp_path):
    """SET_MESSAGE_INTERVAL(LOCAL_POSITION_NED, -1) to system 2 at t = 1 s while its controller climbs
    until it sees z = z_max - 0.3 (z_max 5 m here): the supervisor marks it stale and holds it before it
    climbs out of the range on a frozen position; the others fly on."""

    def policy(j, s):
        return (0.0, 0.0, 0.5 if j == 1 and s.position[2] < 4.7 else 0.0, 0.0)

    def attack(sup, ready):
        sup.wait_step(1.0)
        conn = mav_client(ready["local_ports"][1])
        for _ in range(3):
            conn.mav.command_long_send(2, 1, 511, 0, 32, -1, 0, 0, 0, 0, 0)
            time.sleep(0.05)
        conn.close()

    rc, sup, truth = fly_external(tmp_path, 6.0, policy=policy, attack=attack, z_max=5.0)
    fig = figures("position_stream_off", rc, sup, limit_z_max=5.0, truth=truth,
                  highest_z=round(float(truth.positions(2)[:, 2].max()), 3))
    lost = _lost(sup, 1)
    assert lost["reason"] == "stale" and "LOCAL_POSITION_NED" in lost["message"], lost
    assert fig["setpoints_above_limit"] == 0
    assert fig["vehicles_outside_envelope"] == [], fig
    assert any(e["kind"] == "held" and e["agent"] == 1 for e in sup.events())
    assert not [e for e in sup.events() if e["kind"] == "link_back"]
    assert rc == 1, sup.out
    o = assert_truthful_end(sup, rc)
    assert o["landed"] == [0, 1, 2, 3]


def test_mode_taken_over_is_left_to_whoever_took_it(tmp_path):
    """A second ground station switches system 4 to POSCTL at t = 1 s while the supervisor streams its
    setpoints: marked inactive as taken over, no hold or land from the supervisor, and the table says it
    was left to whoever took it (lost, exit 1). No false link_back."""

    def attack(sup, ready):
        sup.wait_step(1.0)
        conn = mav_client(ready["local_ports"][3])
        conn.mav.command_long_send(4, 1, 176, 0, 1, 3, 0, 0, 0, 0, 0)  # custom mode main 3: POSCTL
        conn.close()

    rc, sup, truth = fly_external(tmp_path, 3.0, attack=attack)
    fig = figures("mode_taken_over", rc, sup, truth=truth)
    lost = _lost(sup, 3)
    assert lost["reason"] == "taken_over" and "POSCTL" in lost["message"], lost
    assert fig["setpoints_above_limit"] == 0 and fig["vehicles_outside_envelope"] == []
    assert not [e for e in sup.events() if e["kind"] == "link_back"]
    from pymavlink import mavutil

    mlog = mavutil.mavlink_connection(str(sup.log / "mission.tlog"), dialect="common")
    lands = set()
    while (msg := mlog.recv_match(type="COMMAND_LONG")) is not None:
        if msg.command == 21:
            lands.add(msg.target_system)
    assert lands == {1, 2, 3}  # not system 4
    assert rc == 1, sup.out
    o = assert_truthful_end(sup, rc)
    assert o["lost"] == [3] and "taken over" in table_row(sup.out, "lost")


def test_envelope_keys_are_checked(tmp_path):
    """A bad [vehicles] envelope key is a clear error naming it, exit 2, nothing started."""
    mission = mission_file(tmp_path, vehicles={"envelope_margin": -1}, signed=False)
    out = subprocess.run([sys.executable, "-m", "gcs.cli", "run", str(mission), "--sim", "--quiet", "--log",
                          str(tmp_path / "x")], capture_output=True, text=True, timeout=120, cwd=ROOT, env=_env())
    assert out.returncode == 2 and "vehicles.envelope_margin = -1" in out.stderr + out.stdout
