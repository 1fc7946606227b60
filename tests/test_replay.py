"""gcs replay: re-streaming a flight's tlog to a pymavlink client, rerunning logged steps through the
controllers (offline log exactly, a `gcs run --sim` log within the envelope's tolerance), flying a log
again (offline and on agent-sim), publishing a log on zenoh to a real subscriber session; `gcs simulate`
and `gcs run` from a run directory; tlog stamps in mission time for lockstep flights."""

from __future__ import annotations

import csv
import os
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from gcs import load_mission, read_log, simulate
from gcs.mission import MissionError
from gcs.replay import apply_sets, load_source, locate, parse_sets
from gcs.replay.rerun import default_tolerance, rerun
from gcs.run.tlog import TlogWriter, frame_msgid, frame_source, read_tlog
from tests.simtools.ports import free_tcp_port, free_udp_ports

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "missions" / "paper.toml"
OFFLINE_S = 0.5  # [s] of the offline log (11 steps)
FLOWN_S = 1.0  # [s] of the gcs run --sim log (21 steps)


def gcs(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONUNBUFFERED="1", COLUMNS="200")
    return subprocess.run([sys.executable, "-m", "gcs.cli", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT, env=env)


def gcs_bg(*args: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONUNBUFFERED="1", COLUMNS="200")
    return subprocess.Popen([sys.executable, "-m", "gcs.cli", *map(str, args)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env)


@pytest.fixture(scope="module")
def offline(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("replay") / "offline"
    simulate(load_mission(PAPER), duration=OFFLINE_S, log_dir=d)
    return d


@pytest.fixture(scope="module")
def flown(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("replay") / "flown"
    proc = gcs("run", PAPER, "--sim", "--duration", FLOWN_S, "--log", d, "--quiet")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    return d


# --- the mission of a run directory ----------------------------------------------------------------------
def test_load_source_takes_the_logged_mission(offline, tmp_path):
    m = load_source(offline)
    assert m.to_dict() == read_log(offline).mission
    assert load_source(offline / "mission.jsonl").to_dict() == m.to_dict()
    assert load_source(PAPER).name == "paper"
    with pytest.raises(MissionError, match="directory without a mission log"):
        load_source(tmp_path)
    (tmp_path / "mission.jsonl").write_text('{"type": "step"}\n')
    with pytest.raises(MissionError, match="not a mission log"):
        load_source(tmp_path)
    assert locate(offline).tlog is None and locate(offline).jsonl == offline / "mission.jsonl"


def test_simulate_accepts_a_run_directory(offline, tmp_path):
    out = tmp_path / "again"
    proc = gcs("simulate", offline, "--duration", "0.1", "--log", out, "--quiet")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    again = read_log(out)
    assert again.t.size == 3 and np.array_equal(again.states[0], read_log(offline).states[0])
    proc = gcs("simulate", tmp_path / "nothing-here")
    assert proc.returncode == 2 and "no such mission file" in proc.stderr, proc.stderr
    empty = tmp_path / "empty"
    empty.mkdir()
    for cmd in ("simulate", "run"):
        proc = gcs(cmd, empty)
        assert proc.returncode == 2 and "directory without a mission log" in proc.stderr, (cmd, proc.stderr)
    proc = gcs("simulate", offline, "--log", offline)  # would overwrite the log it reads
    assert proc.returncode == 2 and "overwritten" in proc.stderr, proc.stderr


def test_set_values_are_checked_as_the_mission_file():
    m = load_mission(PAPER)
    sets = parse_sets(["cbf.M=0.3", "controller.gain=1e-4", "cbf.enabled=false"])
    assert sets == {"cbf": {"M": 0.3, "enabled": False}, "controller": {"gain": 1e-4}}
    m2 = apply_sets(m, sets)
    assert m2.cbf.M == 0.3 and m2.controller.gain == 1e-4 and not m2.cbf.enabled
    for bad, what in (("cbf.M", "SECTION.KEY=VALUE"), ("M=0.3", "SECTION.KEY=VALUE"), ("agents.id=3", "agents")):
        with pytest.raises(MissionError, match=what):
            parse_sets([bad])
    with pytest.raises(MissionError, match="cbf.M"):
        apply_sets(m, parse_sets(["cbf.M=-1"]))
    with pytest.raises(MissionError, match="bogus"):
        apply_sets(m, parse_sets(["bogus.x=1"]))


# --- rerun -----------------------------------------------------------------------------------------------
def test_rerun_reproduces_an_offline_log_exactly(offline):
    log = read_log(offline)
    res = rerun(log, load_source(offline))
    print(f"offline rerun: {int(res.compared.sum())} commands, max |du| {res.max_abs:.3g}")
    assert res.producer == "team"
    assert res.compared.all() and not res.skipped
    assert res.max_abs <= 1e-12, res.max_abs  # in practice 0: the same arithmetic in the same order
    assert default_tolerance(log, res.mission) == 1e-12
    assert not res.differing(1e-12).any()
    h = res.h_new[np.isfinite(res.h_new)]
    assert h.size and np.isclose(h.min(), np.nanmin(log.h_min), rtol=0, atol=1e-12)


def test_rerun_with_a_wider_margin_tables_the_differences(offline, tmp_path):
    out, table = tmp_path / "rerun", tmp_path / "rerun.csv"
    proc = gcs("replay", offline, "--rerun", "--set", "cbf.M=0.3", "--log", out, "--csv", table, "--rows", "3")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "commands that differ" in proc.stdout and "cbf.M=0.3" in proc.stdout
    assert "reproduced" in proc.stdout and "would have seen a hole" in proc.stdout
    log, new = read_log(offline), read_log(out)
    assert new.header["source"] == "gcs replay --rerun" and new.mission["cbf"]["M"] == 0.3
    assert new.header["overrides"] == ["cbf.M=0.3"]
    assert np.array_equal(new.states, log.states)  # open loop: the logged states
    assert np.abs(new.u - log.u).max() > 1e-3
    # A wider margin leaves less of it: every barrier is lower, (Delta - 0.3)^2 < (Delta - 0.2)^2.
    assert np.nanmax(new.h_min - log.h_min) < 0
    rows = list(csv.DictReader(table.open()))
    assert len(rows) == log.t.size * log.ids.size
    d = np.array([[float(r[f"d_{c}"]) for c in ("vx", "vy", "vz", "zoom")] for r in rows])
    assert np.allclose(d.reshape(new.u.shape), new.u - log.u, atol=0, rtol=0)
    proc = gcs("replay", offline, "--rerun", "--set", "cbf.M=-1")
    assert proc.returncode == 2 and "cbf.M" in proc.stderr, proc.stderr
    proc = gcs("replay", offline, "--rerun", "--speed", "2")
    assert proc.returncode == 2 and "does not apply" in proc.stderr, proc.stderr


def test_rerun_reproduces_a_flight_log(flown):
    log = read_log(flown)
    res = rerun(log, load_source(flown))
    assert res.producer == "inprocess"
    tol = default_tolerance(log, res.mission)
    assert tol == pytest.approx(2e-6)  # the envelope's silent clamp: 1e-6 of zoom_rate = 2
    # Every command whose inputs are in the log is compared (a lockstep flight has no late data).
    assert res.compared.sum() >= 0.9 * log.active.sum(), res.skipped
    assert res.max_abs <= tol, (res.max_abs, res.argmax(), res.first_heard)
    print(f"flight rerun: {int(res.compared.sum())} commands, max |du| {res.max_abs:.3g}; first step heard: "
          f"{res.first_heard or 'every agent'}")
    proc = gcs("replay", flown, "--rerun", "--check")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "controllers: inprocess" in proc.stdout


# --- stream ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("speed,until", [(1.0, 3.0), (10.0, None)])
def test_stream_sends_the_tlog_at_its_pace(flown, speed, until):
    records = read_tlog(flown / "mission.tlog")
    if until is not None:
        records = [r for r in records if (r[0] - records[0][0]) / 1e6 <= until + 1e-9]
    (port,) = free_udp_ports(1)
    args = ["replay", flown, "--stream", "--speed", speed, "--to", f"udpout:127.0.0.1:{port}", "--quiet"]
    if until is not None:
        args += ["--until", until]
    from pymavlink import mavutil

    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", dialect="common")
    try:
        try:  # room for bursts while the parser catches up on a loaded machine
            conn.port.setsockopt(socket.SOL_SOCKET, getattr(socket, "SO_RCVBUFFORCE", 33), 8 << 20)
        except OSError:
            conn.port.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 8 << 20)
        proc = gcs_bg(*args)
        got: list[tuple[float, object]] = []
        deadline = time.monotonic() + 120
        while len(got) < len(records) and time.monotonic() < deadline:
            m = conn.recv_match(blocking=True, timeout=1.0)
            if m is not None:
                got.append((time.monotonic(), m))
            elif proc.poll() is not None:
                break
        out, err = proc.communicate(timeout=60)
    finally:
        conn.close()
    assert proc.returncode == 0, out + err
    # The same messages in the same order, byte for byte: every vehicle's, with its system id.
    assert len(got) == len(records)
    assert [bytes(m.get_msgbuf()) for _, m in got] == [f for _, f in records]
    sources = Counter(m.get_srcSystem() for _, m in got)
    assert set(sources) >= {1, 2, 3, 4, 255}
    beats = Counter(m.get_srcSystem() for _, m in got if m.get_type() == "HEARTBEAT")
    assert beats == Counter(frame_source(f)[0] for _, f in records if frame_msgid(f) == 0)
    assert all(beats[s] >= 1 for s in (1, 2, 3, 4))
    # The recorded spacing, K times faster: median error of the gaps between distinct stamps, and the
    # span of the whole stream.
    arrived = np.array([t for t, _ in got])
    stamps = np.array([us for us, _ in records]) / 1e6
    want = np.diff(stamps) / speed
    have = np.diff(arrived)
    step = want > 0
    typical = float(np.median(want[step]))
    err = float(np.median(np.abs(have[step] - want[step])))
    assert err < 0.4 * typical, (err, typical)
    span, rec_span = arrived[-1] - arrived[0], (stamps[-1] - stamps[0]) / speed
    assert 0.85 * rec_span < span < 1.3 * rec_span + 0.05, (span, rec_span)
    print(f"K = {speed:g}: {len(got)} messages, median spacing error {err * 1e3:.2f} ms "
          f"(typical gap {typical * 1e3:.1f} ms), span {span:.3f} s of {rec_span:.3f} s")


def test_tlog_stamps_are_mission_time_in_lockstep(flown):
    """In lockstep the stamps follow the simulator's clock: the vehicles' own time_boot_ms stays at a
    fixed offset from them over the whole flight (wall-clock stamps drift from it as fast as lockstep runs
    ahead of, or behind, real time); the mission log keeps the wall clock (`tlog_clock`)."""
    from pymavlink import mavutil

    tl = mavutil.mavlink_connection(str(flown / "mission.tlog"), dialect="common")
    offsets, setpoints = [], []
    while (m := tl.recv_match(type=["LOCAL_POSITION_NED", "SET_POSITION_TARGET_LOCAL_NED"])) is not None:
        if m.get_type() == "LOCAL_POSITION_NED" and m.get_srcSystem() == 1:
            offsets.append(m._timestamp - m.time_boot_ms / 1e3)
        elif m.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and m.target_system == 1 and m.time_boot_ms:
            setpoints.append((m._timestamp, m.time_boot_ms / 1e3))
    tl.close()
    offsets_a = np.array(offsets)
    assert offsets_a.size > 50 and np.ptp(offsets_a) < 0.1, np.ptp(offsets_a)
    sp = np.array(setpoints)
    assert np.abs(np.diff(sp[:, 0]) - np.diff(sp[:, 1])).max() < 2e-3  # stamp gaps = the supervisor's clock
    assert np.ptp(sp[:, 0]) >= FLOWN_S
    log = read_log(flown)
    clock = [e for e in log.events if e["kind"] == "tlog_clock"]
    assert len(clock) == 1 and clock[0]["wall"] >= clock[0]["epoch"] > 1.6e9


def test_tlog_writer_clock(tmp_path):
    class Clock:
        t = 5.0

        def now(self) -> float:
            return self.t

    clk, events = Clock(), []
    w = TlogWriter(tmp_path / "x.tlog", lambda kind, message, **extra: events.append((kind, extra)),
                   clock=lambda: clk)
    frame = bytes([0xFE, 0, 0, 1, 1, 0, 0, 0])
    w.write(frame)
    clk.t = 7.25
    w.write(frame)
    w.close()
    recs = read_tlog(tmp_path / "x.tlog")
    assert [f for _, f in recs] == [frame, frame]
    assert recs[1][0] - recs[0][0] == 2_250_000
    assert [k for k, _ in events] == ["tlog_clock", "tlog_end"] and events[0][1]["sim_t"] == 5.0
    w2 = TlogWriter(tmp_path / "y.tlog")  # wall clock
    before = time.time()
    w2.write(frame)
    w2.close()
    assert abs(read_tlog(tmp_path / "y.tlog")[0][0] / 1e6 - before) < 5


# --- resim -----------------------------------------------------------------------------------------------
def test_resim_offline_flies_the_log_again(offline, tmp_path):
    out = tmp_path / "resim"
    proc = gcs("replay", offline, "--resim", "--log", out, "--quiet")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    old, new = read_log(offline), read_log(out)
    assert new.header["resim_of"] == str(offline / "mission.jsonl") and new.header["source"] == "gcs simulate"
    assert np.array_equal(new.states, old.states) and np.array_equal(new.u, old.u)  # deterministic
    proc = gcs("plot", offline, out, "--out", tmp_path / "fig")
    assert proc.returncode == 0 and (tmp_path / "fig" / "fig3_cost.png").is_file(), proc.stderr


def test_resim_on_agent_sim_from_the_logged_start(flown, tmp_path):
    out = tmp_path / "resim-sim"
    proc = gcs("replay", flown, "--resim", "--sim", "--set", "controller.gain=1e-4", "--log", out, "--quiet")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    old, new = read_log(flown), read_log(out)
    assert new.header["source"] == "gcs run" and new.header["overrides"] == ["controller.gain=0.0001"]
    assert new.mission["controller"]["gain"] == 1e-4
    assert new.t.size == old.t.size
    # It started from where the flight's first step had each vehicle (within the start tolerance).
    assert np.abs(new.states[0, :, :3] - old.states[0, :, :3]).max() < 0.16
    assert (out / "mission.tlog").is_file()


# --- zenoh -----------------------------------------------------------------------------------------------
def test_zenoh_publishes_the_logged_states(offline):
    import zenoh

    from protocol.payloads import decode_agent_state, decode_zoom_state
    from protocol.zenoh_config import loopback_config
    from protocol.zenoh_keys import agent_state_key, alive_key, camera_zoom_key

    log = read_log(offline)
    port = free_tcp_port()
    states: list[tuple[float, object]] = []
    zooms: list[object] = []
    tokens: list[tuple[str, bool]] = []
    lock = threading.Lock()

    def on_state(sample) -> None:
        with lock:
            states.append((time.monotonic(), decode_agent_state(sample.payload.to_bytes())))

    def on_zoom(sample) -> None:
        with lock:
            zooms.append(decode_zoom_state(sample.payload.to_bytes()))

    def on_token(sample) -> None:
        with lock:
            tokens.append((str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT))

    speed = 2.0
    with zenoh.open(loopback_config("router", listen=[port])) as session:
        session.declare_subscriber(agent_state_key("paper"), on_state)
        session.declare_subscriber(camera_zoom_key("paper"), on_zoom)
        session.liveliness().declare_subscriber(alive_key("paper"), on_token, history=True)
        proc = gcs("replay", offline, "--zenoh", "--zenoh-connect", f"tcp/127.0.0.1:{port}", "--speed", speed,
                   "--quiet", timeout=120)
        time.sleep(0.3)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    T, n = log.states.shape[:2]
    assert len(states) == T * n and len(zooms) == T * n
    got = {(s.id, round(s.t / log.t[1])): s for _, s in states}
    for k in range(T):
        for a, i in enumerate(log.ids.tolist()):
            s = got[(i, k)]
            assert s.t == log.t[k] and s.active
            assert (*s.position, s.focal_length) == tuple(log.states[k, a])
            assert s.velocity == tuple(log.u[k, a, :3])
    per_agent = [[s.t for _, s in states if s.id == i] for i in log.ids.tolist()]
    assert all(ts == sorted(ts) for ts in per_agent)
    assert {z.focal_length for z in zooms} == set(log.states[..., 3].ravel())
    assert ("coverage/paper/alive/gcs", True) in tokens and ("coverage/paper/alive/gcs", False) in tokens
    arrived = np.array([t for t, _ in states])
    want = (log.t[-1] - log.t[0]) / speed
    assert 0.7 * want < arrived[-1] - arrived[0] < 1.5 * want + 0.1


def test_gcs_agents_run_against_a_zenoh_replay(flown):
    """Four `gcs agent` processes on the replay's router compute every step of the recorded flight; their
    commands, heard over zenoh, are the logged ones (from the second step on: at the first step an agent
    has heard of no neighbour yet, so if its own state arrives first it computes alone, as in a flight
    with external agents)."""
    from gcs.replay.zenoh_replay import publish

    log, mission = read_log(flown), load_source(flown)
    port = free_tcp_port()
    out: dict[str, object] = {}

    def replay() -> None:
        # Half the recorded pace: 100 ms a step, room for four controller processes on a loaded machine (an
        # agent that falls behind skips to its newest state, as in a flight).
        out["stats"] = publish(log, mission, speed=0.5, listen=[f"tcp/127.0.0.1:{port}"], wait_agents=180,
                               say=lambda s: None)

    th = threading.Thread(target=replay)
    th.start()
    agents = [gcs_bg("agent", flown, "--id", k, "--connect", f"tcp/127.0.0.1:{port}") for k in log.ids.tolist()]
    th.join(timeout=400)
    for p in agents:
        p.communicate(timeout=60)
    st = out["stats"]
    assert st.agents_seen == log.ids.tolist()
    assert all(p.returncode == 0 for p in agents)
    assert st.commands == log.active.sum()
    tol = default_tolerance(log, mission)
    late = [(t, i, d) for t, i, d in st.diffs if t > 0 and d > tol]
    assert not late, late
    print(f"{st.commands} commands over zenoh; max |u - logged| from the second step: "
          f"{max(d for t, _, d in st.diffs if t > 0):.3g}; at the first: {[d for t, _, d in st.diffs if t == 0]}")
