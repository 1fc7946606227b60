"""The zenoh bus's authentication and access control, on real sessions (loopback, free ports).

The supervisor's router (`gcs.run.bus.router_config`: zenoh's usrpwd with a dictionary file, and
`access_control` with default deny, protocol.zenoh_config.bus_access_control) and the supervisor's own
command subscriber (`CommandInbox`): an anonymous session and one with a wrong password cannot connect;
an authenticated agent-1 session putting on agent 2's keys (and on the supervisor's) is never heard; the
same attacks against an open router (the bus before this change) are all heard: the before/after figures,
printed as `BUS_SECURITY ...` lines. Then the credential files (`gcs keys init`, 0600, refused when group
or others may read them, exit 2), the replay's router, and a `gcs run --sim --external-agents` flight with
authenticated `gcs agent` processes while an attacker holding agent 0's login puts agent 2's command of
every step on agent 2's key first: the flight completes and the supervisor never takes the forgery.
"""

from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from gcs.run.bus import Bus, router_config
from gcs.run.events import RunEvents
from gcs.run.keys import (
    USERS_FILE,
    CredentialsError,
    RunCredentials,
    agent_file,
    init_keys,
    login_for,
    read_credentials,
)
from gcs.run.step import CommandInbox
from protocol.exchange import AgentCommand, AgentEdges, encode_exchange
from protocol.payloads import AgentState, ZoomState, encode
from protocol.zenoh_config import SUPERVISOR_USER, UserPassword, agent_user, loopback_config
from protocol.zenoh_keys import agent_command_key, agent_edges_key, agent_state_key, alive_key, camera_zoom_key
from tests.simtools.ports import free_tcp_port

ROOT = Path(__file__).resolve().parents[1]
PAPER = ROOT / "missions" / "paper.toml"
NAME = "paper"
IDS = [0, 1, 2, 3]
N_FORGED = 20


def command(j: int, t: float, u=(0.0, 0.0, 0.0, 0.0)) -> bytes:
    return encode_exchange(AgentCommand(j, t, tuple(map(float, u)), (0.0,) * 4, (0.0,) * 4, None, "solved"))


def client(endpoint: str, login: UserPassword | None = None):
    return zenoh.open(loopback_config("client", connect=[endpoint], login=login))


class Supervisor:
    """The supervisor's side of the bus: its router (secured or open) and the subscribers `gcs run` has
    (the commands, through CommandInbox; the edges, the liveliness tokens), counting what they hear."""

    def __init__(self, users_file: Path | None):
        self.port = free_tcp_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.bus = Bus(router_config(NAME, IDS, [self.endpoint], str(users_file) if users_file else None),
                       lambda *a, **k: None)
        self.events = RunEvents(lambda s: None)
        self.inbox = CommandInbox(self.bus, NAME, self.events, ids=IDS)
        self.lock = threading.Lock()
        self.heard: list[tuple[str, object]] = []
        self.tokens: list[tuple[str, bool]] = []
        self.bus.subscribe(agent_edges_key(NAME), lambda b: b, self._raw("edges"))
        self.bus.subscribe(agent_state_key(NAME), lambda b: b, self._raw("state"))
        self.bus.subscribe(camera_zoom_key(NAME), lambda b: b, self._raw("zoom"))
        self.bus.liveliness(alive_key(NAME), lambda k, alive: self.tokens.append((k, alive)))
        self.bus.token(alive_key(NAME, "gcs"))

    def _raw(self, kind: str):
        def on(data) -> None:
            with self.lock:
                self.heard.append((kind, data))
        return on

    def commands_of_step(self, t: float) -> dict[int, AgentCommand]:
        with self.inbox.cond:
            return dict(self.inbox.commands) if self.inbox.step_t == t else {}

    def close(self) -> None:
        self.bus.close()
        self.events.close()


def _wait(pred, timeout: float = 5.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.02)
    return bool(pred())


def _forge_as(session, step_t: float) -> int:
    """Agent 2's command of the step (u = -50 m/s), agent 2's edges, a state and a zoom (the supervisor's
    keys), N_FORGED times each; agent 2's liveliness token and the supervisor's. Returns the puts made."""
    pub_cmd = session.declare_publisher(agent_command_key(NAME, 2))
    time.sleep(0.3)  # the publisher learns of the supervisor's subscriber (as a controller's would)
    tokens = [session.liveliness().declare_token(alive_key(NAME, 2)),
              session.liveliness().declare_token(alive_key(NAME, "gcs"))]
    n = 0
    for _ in range(N_FORGED):
        pub_cmd.put(command(2, step_t, (-50.0, 0.0, 0.0, 0.0)))
        session.put(agent_edges_key(NAME, 2), encode_exchange(AgentEdges(2, step_t, (0, 1, 3))))
        session.put(agent_state_key(NAME, 2), encode(AgentState(2, step_t, (5.0, 5.0, 7.0), (0.0, 0.0, 0.0), 4.0)))
        session.put(camera_zoom_key(NAME, 2), encode(ZoomState(2, step_t, 4.0, 12.0, 2.8, 12.0, 2.0, 60.0)))
        n += 4
        time.sleep(0.01)
    time.sleep(0.5)
    for tok in tokens:
        tok.undeclare()
    pub_cmd.undeclare()
    return n


def _attack(sup: Supervisor, session) -> dict:
    """Forge for agent 2 from `session`; what the supervisor heard of it."""
    sup.inbox.open_step(1.0)
    sent = _forge_as(session, 1.0)
    cmds = sup.commands_of_step(1.0)
    with sup.lock:
        heard = [k for k, _ in sup.heard]
    tokens = [k for k, alive in sup.tokens if alive and k in (alive_key(NAME, 2), )]
    return {"sent": sent, "commands_taken": int(2 in cmds), "command_samples": N_FORGED if 2 in cmds else 0,
            "edges": heard.count("edges"), "states": heard.count("state"), "zooms": heard.count("zoom"),
            "tokens": len(tokens), "refused": sup.inbox.refused,
            "accepted": heard.count("edges") + heard.count("state") + heard.count("zoom") + sup.inbox.refused
            + int(2 in cmds)}


@pytest.fixture
def keys(tmp_path) -> Path:
    init_keys(tmp_path / "keys", IDS)
    return tmp_path / "keys"


def test_anonymous_and_wrong_password_sessions_cannot_connect(keys):
    """Before: an anonymous session on the open router forges agent 2's command, edges, state, zoom and
    token, all heard. After: it cannot even open (nor with a wrong password, nor as a user the file does not
    have); the right login opens."""
    before = Supervisor(None)
    try:
        with client(before.endpoint) as anon:
            fig_before = _attack(before, anon)
    finally:
        before.close()
    sup = Supervisor(keys / USERS_FILE)
    try:
        refused = {}
        good = login_for(keys / agent_file(1), agent_user(1))
        for name, login in (("anonymous", None), ("wrong password", UserPassword(agent_user(1), "not-the-password")),
                            ("unknown user", UserPassword("agent-9", good.password)),
                            ("another user's password", UserPassword(agent_user(2), good.password))):
            t0 = time.monotonic()
            with pytest.raises(zenoh.ZError, match="Unable to connect"):
                client(sup.endpoint, login)
            refused[name] = round(time.monotonic() - t0, 3)
        with client(sup.endpoint, good) as s:
            assert s.info.zid()
        time.sleep(0.3)
        with sup.lock:
            assert sup.heard == []
        assert sup.inbox.refused == 0 and sup.commands_of_step(1.0) == {}
    finally:
        sup.close()
    fig = {"before": fig_before, "after": {"sessions_opened": 0, "accepted": 0}, "refused_in_s": refused}
    print("BUS_SECURITY unauthenticated", json.dumps(fig))
    assert fig_before["commands_taken"] == 1 and fig_before["edges"] == N_FORGED and fig_before["states"] == N_FORGED
    assert fig_before["tokens"] >= 1


def test_an_authenticated_agent_cannot_publish_for_another(keys):
    """Agent 1's login: its own command is taken; agent 2's command (u = -50 m/s, the right key and step),
    agent 2's edges, a state and a zoom (the supervisor's keys), agent 2's and the supervisor's tokens are
    never heard by the supervisor. It cannot read other agents' commands either. Before (open router):
    all of it heard."""
    users = read_credentials(keys / USERS_FILE)
    login1 = UserPassword(agent_user(1), users[agent_user(1)])
    before = Supervisor(None)
    try:
        with client(before.endpoint) as s:  # on an open bus every session is anyone (a login is refused there)
            fig_before = _attack(before, s)
    finally:
        before.close()
    sup = Supervisor(keys / USERS_FILE)
    try:
        login3 = UserPassword(agent_user(3), users[agent_user(3)])
        with client(sup.endpoint, login1) as s, client(sup.endpoint, login3) as spy:
            spied: list = []
            spy.declare_subscriber(agent_command_key(NAME), lambda smp: spied.append(str(smp.key_expr)))
            fig_after = _attack(sup, s)
            # Its own key works: the supervisor takes agent 1's command of the step.
            pub = s.declare_publisher(agent_command_key(NAME, 1))
            assert _wait(lambda: (pub.put(command(1, 1.0)), 1 in sup.commands_of_step(1.0))[1])
            # Its own token is seen.
            tok = s.liveliness().declare_token(alive_key(NAME, 1))
            assert _wait(lambda: (alive_key(NAME, 1), True) in sup.tokens)
            tok.undeclare()
            pub.undeclare()
        assert spied == []  # another controller may not read the commands (agent 1's own one included)
        assert sup.commands_of_step(1.0).keys() == {1}
    finally:
        sup.close()
    print("BUS_SECURITY agent1_for_agent2", json.dumps({"before": fig_before, "after": fig_after}))
    assert fig_before["commands_taken"] == 1 and fig_before["edges"] == N_FORGED
    assert fig_before["states"] == N_FORGED and fig_before["zooms"] == N_FORGED
    assert fig_after["accepted"] == 0 and fig_after["tokens"] == 0, fig_after
    assert fig_after["commands_taken"] == 0 and fig_after["refused"] == 0


def test_agents_hear_what_they_need_and_not_what_they_may_not(keys):
    """Agent 1 receives the supervisor's states and zoom, agent 2's edges and the supervisor's token; its
    own puts of another agent's keys never reach agent 2 either (ingress refused at the router)."""
    users = read_credentials(keys / USERS_FILE)
    sup = Supervisor(keys / USERS_FILE)
    got: dict[str, list[str]] = {"a1": [], "a2": []}
    try:
        with client(sup.endpoint, UserPassword(agent_user(1), users[agent_user(1)])) as a1, \
                client(sup.endpoint, UserPassword(agent_user(2), users[agent_user(2)])) as a2:
            for who, s in (("a1", a1), ("a2", a2)):
                for key in (agent_state_key(NAME), camera_zoom_key(NAME), agent_edges_key(NAME),
                            agent_command_key(NAME)):
                    s.declare_subscriber(key, lambda smp, w=who: got[w].append(str(smp.key_expr)))
                s.liveliness().declare_subscriber(alive_key(NAME), lambda smp, w=who: got[w].append(
                    f"alive:{smp.key_expr}"), history=True)
            time.sleep(0.3)
            e2 = a2.declare_publisher(agent_edges_key(NAME, 2))
            time.sleep(0.3)
            for _ in range(3):
                sup.bus.put(agent_state_key(NAME, 0), encode(AgentState(0, 1.0, (0.0, 0.0, 3.0), (0.0,) * 3, 4.0)))
                sup.bus.put(camera_zoom_key(NAME, 0), encode(ZoomState(0, 1.0, 4.0, 4.0, 2.8, 12.0, 2.0, 60.0)))
                e2.put(encode_exchange(AgentEdges(2, 1.0, (0, 1))))
                a1.put(agent_edges_key(NAME, 3), encode_exchange(AgentEdges(3, 1.0, (0,))))  # not its own
                a1.put(agent_state_key(NAME, 0), b"forged")
                time.sleep(0.05)
            assert _wait(lambda: got["a1"].count(agent_edges_key(NAME, 2)) == 3)
            time.sleep(0.3)
            e2.undeclare()
    finally:
        sup.close()
    a1, a2 = got["a1"], got["a2"]
    assert a1.count(agent_state_key(NAME, 0)) >= 3 and a1.count(camera_zoom_key(NAME, 0)) == 3
    assert f"alive:{alive_key(NAME, 'gcs')}" in a1
    assert agent_edges_key(NAME, 3) not in a2 and a2.count(agent_state_key(NAME, 0)) == 3  # no forged state


# --- credential files -------------------------------------------------------------------------------------
def test_keys_init_writes_private_files_and_never_overwrites(tmp_path):
    d = tmp_path / "k"
    proc = subprocess.run([sys.executable, "-m", "gcs.cli", "keys", "init", str(d), "--agents", "0,1", "--agents",
                           "2"], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert stat.S_IMODE(d.stat().st_mode) == 0o700
    files = sorted(p.name for p in d.iterdir())
    assert files == ["agent-0.cred", "agent-1.cred", "agent-2.cred", USERS_FILE]
    for p in d.iterdir():
        assert stat.S_IMODE(p.stat().st_mode) == 0o600
    users = read_credentials(d / USERS_FILE)
    assert sorted(users) == ["agent-0", "agent-1", "agent-2", SUPERVISOR_USER]
    assert len(set(users.values())) == 4 and all(len(pw) >= 32 for pw in users.values())
    assert read_credentials(d / "agent-1.cred") == {"agent-1": users["agent-1"]}
    for pw in users.values():  # what the command printed is paths and next steps, never a password
        assert pw not in proc.stdout + proc.stderr
    assert f'credentials = "{d / USERS_FILE}"' in proc.stdout
    again = subprocess.run([sys.executable, "-m", "gcs.cli", "keys", "init", str(d), "--agents", "0"],
                           capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert again.returncode == 2 and "not overwritten" in again.stderr
    assert read_credentials(d / USERS_FILE) == users
    with pytest.raises(CredentialsError, match="exist"):
        init_keys(d, [5])


@pytest.mark.parametrize("mode", [0o640, 0o604, 0o660])
def test_group_or_other_readable_credentials_are_refused_exit_2(tmp_path, mode):
    init_keys(tmp_path / "k", IDS)
    users = tmp_path / "k" / USERS_FILE
    users.chmod(mode)
    with pytest.raises(CredentialsError, match="chmod 600"):
        read_credentials(users)
    mission = tmp_path / "m.toml"
    mission.write_text(PAPER.read_text() + f'\n[network]\ncredentials = "{users}"\n')
    run = subprocess.run([sys.executable, "-m", "gcs.cli", "run", str(mission), "--sim", "--log",
                          str(tmp_path / "run"), "--quiet"], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert run.returncode == 2 and "chmod 600" in run.stderr and "network.credentials" in run.stderr, run.stderr
    assert not (tmp_path / "run" / "mission.jsonl").exists()  # nothing started
    cred = tmp_path / "k" / agent_file(0)
    cred.chmod(mode)
    agent = subprocess.run([sys.executable, "-m", "gcs.cli", "agent", str(PAPER), "--id", "0", "--credentials",
                            str(cred), "--start-timeout", "1"], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert agent.returncode == 2 and "chmod 600" in agent.stderr, agent.stderr


def test_malformed_credentials_are_refused(tmp_path):
    p = tmp_path / "c"
    for body, why in (("", "no user"), ("agent-0\n", "line 1"), ("a:b\n\nc:d\n", "line 2"), ("a:b\na:c\n", "twice"),
                      ("a b:c\n", "line 1")):
        if p.exists():
            p.unlink()
        fd = os.open(p, os.O_WRONLY | os.O_CREAT, 0o600)
        os.write(fd, body.encode())
        os.close(fd)
        with pytest.raises(CredentialsError, match=why):
            read_credentials(p)
    with pytest.raises(CredentialsError, match="no such file"):
        read_credentials(tmp_path / "missing")
    (tmp_path / "d").mkdir(mode=0o700)
    with pytest.raises(CredentialsError, match="regular file"):
        read_credentials(tmp_path / "d")


def test_throwaway_credentials_live_in_a_private_directory_for_the_run(tmp_path):
    creds = RunCredentials.make_throwaway(IDS)
    d = creds.users_file.parent
    assert stat.S_IMODE(d.stat().st_mode) == 0o700 and stat.S_IMODE(creds.users_file.stat().st_mode) == 0o600
    out = creds.write_agents_file(tmp_path / "zenoh-credentials", IDS)
    assert stat.S_IMODE(out.stat().st_mode) == 0o600
    assert SUPERVISOR_USER not in read_credentials(out) and len(read_credentials(out)) == 4
    # zenoh reads the users file once, when the router opens: the throw-away one leaves the disk then (a
    # killed run leaves nothing behind), and the logins still work.
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    with zenoh.open(router_config(NAME, IDS, [ep], str(creds.users_file))):
        creds.router_opened()
        assert not d.exists()
        with client(ep, login_for(out, agent_user(3))) as s:
            assert s.info.zid()
        with pytest.raises(zenoh.ZError):
            client(ep)
    creds.close()
    assert not out.exists()


def test_the_replay_is_the_supervisor_on_a_secured_bus(keys, tmp_path):
    """`gcs replay --zenoh` with a mission that names credentials: its router refuses anonymous sessions and
    holds agents to their keys; as a client it logs in as the supervisor's user."""
    from gcs.mission import load_mission
    from gcs.replay.zenoh_replay import session_config

    mission = tmp_path / "m.toml"
    mission.write_text(PAPER.read_text() + f'\n[network]\ncredentials = "{keys / USERS_FILE}"\n')
    m = load_mission(mission)
    port = free_tcp_port()
    cfg, mode, where = session_config(m, [f"tcp/127.0.0.1:{port}"], None)
    assert mode == "router"
    with zenoh.open(cfg) as router:
        heard: list[str] = []
        router.declare_subscriber(agent_state_key(NAME), lambda s: heard.append(str(s.key_expr)))
        with pytest.raises(zenoh.ZError):
            client(where)
        ccfg, cmode, _ = session_config(m, None, [where])
        assert cmode == "client"
        with zenoh.open(ccfg) as as_supervisor:
            time.sleep(0.3)
            as_supervisor.put(agent_state_key(NAME, 0), b"x")
            assert _wait(lambda: heard == [agent_state_key(NAME, 0)])


# --- a flight ------------------------------------------------------------------------------------------
def _env() -> dict:
    return dict(os.environ, PYTHONUNBUFFERED="1", COLUMNS="200", MAVLINK20="1")


def test_external_agents_flight_with_logins_and_a_forger_on_agent_2s_key(tmp_path, keys):
    """`gcs run --sim --external-agents` with the mission's credentials; four `gcs agent` processes log in
    with their own files. An attacker holding agent 0's login (a stolen or compromised controller) hears
    every state of agent 2 and puts agent 2's command of that very step (u = -50 m/s) on agent 2's key at
    once, before agent 2's controller can answer; an anonymous session tries to connect. The flight
    completes, every vehicle lands, and the supervisor never took, refused or clamped a command (the
    forgery never reached it; on an open bus it would have been the command taken for the step)."""
    from protocol.payloads import decode_agent_state

    mission = tmp_path / "m.toml"
    mission.write_text(PAPER.read_text() + f'\n[network]\ncredentials = "{keys / USERS_FILE}"\n')
    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    log = tmp_path / "run"
    sup = subprocess.Popen([sys.executable, "-m", "gcs.cli", "run", str(mission), "--sim", "--external-agents",
                            "--zenoh-port", str(port), "--duration", "4", "--log", str(log), "--quiet",
                            "--agents-timeout", "60"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                           cwd=ROOT, env=_env())
    agents = [subprocess.Popen([sys.executable, "-m", "gcs.cli", "agent", str(mission), "--id", str(k), "--connect",
                                endpoint, "--credentials", str(keys / agent_file(k)), "--start-timeout", "60"],
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=_env())
               for k in IDS]
    forged = {"n": 0, "anonymous_refused": 0}
    attacker = None
    try:
        login0 = login_for(keys / agent_file(0), agent_user(0))
        end = time.monotonic() + 120
        while attacker is None:
            try:
                attacker = client(endpoint, login0)
            except zenoh.ZError:
                assert time.monotonic() < end and sup.poll() is None
                time.sleep(0.2)
        pub = attacker.declare_publisher(agent_command_key(NAME, 2))

        def on_state(sample) -> None:
            try:
                s = decode_agent_state(sample.payload.to_bytes())
            except Exception:
                return
            if s.id == 2 and s.active:
                pub.put(command(2, s.t, (-50.0, 0.0, 0.0, 0.0)))
                forged["n"] += 1

        sub = attacker.declare_subscriber(agent_state_key(NAME, 2), on_state)
        while sup.poll() is None and forged["n"] < 20:
            time.sleep(0.1)
        for _ in range(3):
            try:
                client(endpoint).close()
            except zenoh.ZError:
                forged["anonymous_refused"] += 1
        out, err = sup.communicate(timeout=240)
        sub.undeclare()
        codes = [a.wait(timeout=60) for a in agents]
    finally:
        if attacker is not None:
            attacker.close()
        for p in [sup, *agents]:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
                try:
                    p.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait()
    text = (log / "mission.jsonl").read_text()
    events = [json.loads(ln) for ln in text.splitlines() if '"type":"event"' in ln]
    kinds = [e["kind"] for e in events]
    bad = [e for e in events if e["kind"] in ("setpoint_clamped", "duplicate_command", "command_refused",
                                              "late_command", "bad_payload", "no_command", "vehicle_lost")]
    print("BUS_SECURITY flight", json.dumps({"forged_commands_sent": forged["n"], "taken_refused_or_clamped": len(bad),
                                             "anonymous_refused": forged["anonymous_refused"], "exit": sup.returncode}))
    assert sup.returncode == 0, out + err
    assert codes == [0, 0, 0, 0]
    assert forged["n"] >= 20 and forged["anonymous_refused"] == 3
    assert "agents_up" in kinds and "landed" in kinds
    assert bad == [], bad[:5]
    # The credentials never reach the log: the path of the users file does (as the signing key's), no password.
    for pw in read_credentials(keys / USERS_FILE).values():
        assert pw not in text and pw not in out + err
        assert pw.encode() not in (log / "mission.tlog").read_bytes()


def test_gcs_agent_with_a_wrong_password_is_told_so(keys, tmp_path):
    """A `gcs agent` whose file holds another password: the router is up but refuses it; the agent says so
    (not 'cannot reach') within seconds, and exits 1; the supervisor never saw its token."""
    init_keys(tmp_path / "other", IDS)  # the same users, other passwords
    sup = Supervisor(keys / USERS_FILE)
    try:
        proc = subprocess.run([sys.executable, "-m", "gcs.cli", "agent", str(PAPER), "--id", "1", "--connect",
                               sup.endpoint, "--credentials", str(tmp_path / "other" / agent_file(1)),
                               "--start-timeout", "60"], capture_output=True, text=True, cwd=ROOT, timeout=120,
                              env=_env())
    finally:
        sup.close()
    assert proc.returncode == 1, proc.stderr
    assert "agent_refused" in proc.stderr and "as user 'agent-1'" in proc.stderr, proc.stderr[-2000:]
    assert not [k for k, alive in sup.tokens if k == alive_key(NAME, 1)]
    for pw in read_credentials(tmp_path / "other" / USERS_FILE).values():
        assert pw not in proc.stderr + proc.stdout
