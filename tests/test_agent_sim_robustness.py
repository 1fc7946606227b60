"""agent_sim under bad input, faults, CLI errors, signals and zenoh: real processes, real sockets."""

from __future__ import annotations

import json
import math
import os
import random
import signal
import subprocess
import sys
import time

import pytest

from protocol.payloads import decode_zoom_state
from protocol.px4 import Px4Mode
from protocol.simctl import SimControlError
from tests.simtools.mav import MavClient, packer, raw_socket_to
from tests.simtools.process import SimProcess

DT = 0.02


def _hb(msg, sysid=1):
    return msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == sysid and msg.get_srcComponent() == 1


def test_bad_input_is_logged_and_survived():
    with SimProcess(1, lockstep=True) as sim:
        cli = MavClient(sim.base_port)
        step = lambda: sim.ctl.step(DT)  # noqa: E731
        cli.wait(lambda m: _hb(m), 2, step)
        port = sim.ready["local_ports"]
        assert cli.command(1, 1, 400, 1, step=step).result == 0
        assert cli.command(1, 1, 22, 0, 0, 0, math.nan, math.nan, math.nan, math.nan, step=step).result == 0
        cli.wait(lambda m: _hb(m) and Px4Mode.from_custom_mode(m.custom_mode) is Px4Mode.AUTO_LOITER, 10,
                 step)

        def sp_step(vn=0.5):
            cli.setpoint_velocity_ned(1, vn, 0.0, 0.0)
            sim.ctl.step(DT)

        for _ in range(5):
            sp_step()
        assert cli.set_mode(1, Px4Mode.OFFBOARD, step=sp_step).result == 0
        # Random bytes, truncated frames and a frame with a broken CRC straight at the vehicle's socket.
        rng = random.Random(1)
        P = packer()
        good = P.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(P)
        for k in range(50):
            raw_socket_to(port, bytes(rng.getrandbits(8) for _ in range(rng.randint(1, 300))))
            raw_socket_to(port, good[: rng.randint(1, len(good) - 1)])
            if k % 10 == 0:
                raw_socket_to(port, good[:-1] + bytes([good[-1] ^ 0xFF]))
            sp_step()
        # A command with NaN parameters is answered (refused), not ignored, and not fatal.
        ack = cli.command(1, 1, 400, math.nan, math.nan, step=sp_step)
        assert ack.result == 2
        ack = cli.command(1, 1, 176, math.nan, math.nan, math.nan, step=sp_step)
        assert ack.result == 2
        # NaN and absurd setpoints are ignored: the last valid setpoint (0.5 m/s north) stays in force.
        before = sim.ctl.truth()["vehicles"][0]
        for bad in [(math.nan, 0.0, 0.0), (1e9, 0.0, 0.0), (0.0, math.inf, 0.0)]:
            cli.setpoint_velocity_ned(1, *bad)
            sp_step()
        for _ in range(int(1.0 / DT)):
            sp_step()
        after = sim.ctl.truth()["vehicles"][0]
        assert after["mode"] == "OFFBOARD" and after["armed"]
        assert after["velocity"][1] == pytest.approx(0.5, abs=0.01)  # world y = north
        assert after["position"][1] - before["position"][1] == pytest.approx(0.5 * 1.06, abs=0.05)
        # Still answering.
        assert cli.command(1, 1, 512, 148, step=sp_step).result == 0
        log = sim.log()
        assert "invalid MAVLink bytes" in log or "unparseable" in log
        assert "setpoint ignored" in log and "refused" in log
        assert "Traceback" not in log
        # Bad control requests get an error reply, not a crash.
        with pytest.raises(SimControlError):
            sim.ctl.request("fault", sysid=9, kind="silence", at=None)
        assert sim.stop() == 0
        cli.close()


def test_silence_and_remove_faults():
    with SimProcess(3, lockstep=True, zenoh=True, extra=["--silence", "2@1.0"]) as sim:
        clis = [MavClient(sim.base_port + k) for k in range(3)]
        try:
            import zenoh

            from protocol.zenoh_config import loopback_config
            from protocol.zenoh_keys import camera_alive_key

            with zenoh.open(loopback_config("client", connect=[sim.zenoh_port])) as z:
                alive = z.liveliness().declare_subscriber(camera_alive_key("default"),
                                                          zenoh.handlers.FifoChannel(64), history=True)
                time.sleep(0.3)
                sim.ctl.advance(1.5, 0.1)
                heard = [{m.get_srcSystem() for m in c.drain() if m.get_type() == "HEARTBEAT"} for c in clis]
                assert heard == [{1}, {2}, {3}]
                # From t = 1.0 vehicle 2 says nothing; the others go on.
                sim.ctl.fault(3, "remove")
                sim.ctl.advance(2.0, 0.1)
                got = [[m for m in c.drain() if m.get_type() == "HEARTBEAT"] for c in clis]
                assert got[0] and not got[1] and not got[2]
                samples = []
                while (s := alive.try_recv()) is not None:
                    samples.append((str(s.key_expr), s.kind))
                assert ("coverage/default/camera/2/alive", zenoh.SampleKind.DELETE) in samples
                assert ("coverage/default/camera/3/alive", zenoh.SampleKind.DELETE) in samples
                truth = {v["sysid"]: v["link"] for v in sim.ctl.truth()["vehicles"]}
                assert truth == {1: "up", 2: "silenced", 3: "removed"}
                sim.ctl.restore(2)
                sim.ctl.advance(1.5, 0.1)
                assert [m for m in clis[1].drain() if m.get_type() == "HEARTBEAT"]
                with pytest.raises(SimControlError, match="removed"):
                    sim.ctl.restore(3)
        finally:
            for c in clis:
                c.close()


def test_zoom_state_on_zenoh():
    with SimProcess(1, lockstep=True, zenoh=True) as sim:
        import zenoh

        from protocol.zenoh_config import loopback_config
        from protocol.zenoh_keys import camera_zoom_key

        cli = MavClient(sim.base_port)
        step = lambda: sim.ctl.step(DT)  # noqa: E731
        cli.wait(lambda m: _hb(m), 2, step)
        with zenoh.open(loopback_config("client", connect=[sim.zenoh_port])) as z:
            sub = z.declare_subscriber(camera_zoom_key("default", "*"), zenoh.handlers.FifoChannel(256))
            time.sleep(0.3)
            assert cli.command(1, 100, 531, 3, 9.0, step=step).result == 0
            sim.ctl.advance(1.0, 0.1)  # 4 -> 9 mm at 10 mm/s takes 0.5 s
            states = []
            deadline = time.monotonic() + 10.0  # zenoh delivers asynchronously: wait for the settled state
            while time.monotonic() < deadline and not (states and states[-1].focal_length == pytest.approx(9.0)):
                s = sub.try_recv()
                if s is None:
                    time.sleep(0.01)
                    continue
                assert str(s.key_expr) == "coverage/default/camera/1/zoom"
                states.append(decode_zoom_state(s.payload.to_bytes()))
            assert states and states[0].target_focal_length == 9.0
            assert states[-1].focal_length == pytest.approx(9.0)
            # 2 atan(6.4 / 18) for the default 4:3 sensor of r = 4 mm.
            assert states[-1].hfov_deg == pytest.approx(math.degrees(2 * math.atan(6.4 / 18.0)))
        cli.close()


def test_real_time_speed_up_and_clean_sigint():
    with SimProcess(1, speed_up=4.0) as sim:
        status = sim.ctl.status()
        assert status["speed_up"] == 4.0 and status["lockstep"] is False
        # Not in lockstep: sim time runs by itself, without any step request.
        t0 = sim.ctl.ping()["t"]
        time.sleep(0.5)
        assert sim.ctl.ping()["t"] > t0
        with pytest.raises(SimControlError, match="lockstep"):
            sim.ctl.step(0.1)
        assert sim.stop(signal.SIGINT) == 0
        assert "stopped at" in sim.log()


@pytest.mark.parametrize("body,needle", [
    ('[sensing]\nr = 5.0\n[limits]\nfocal_min = 4.0\nfocal_max = 2.0\nzoom_rate = 1.0\n'
     '[[agents]]\nposition = [0, 0, 10]\n', "focal_min"),
    ('[sensing]\nr = 5.0\n[limits]\nfocal_min = 4.0\nfocal_max = 12.0\nzoom_rate = 1.0\n'
     '[[agents]]\nposition = [0, "x", 10]\n', "agents[0].position"),
    ('[sensing]\nr = 5.0\n[limits]\nfocal_min = 4.0\nfocal_max = 12.0\nzoom_rate = 1.0\n'
     '[[agents]]\nposition = [0, 0, 10]\nmavlink = "udpin:10.0.0.5:14540"\n', "loopback"),
])
def test_bad_mission_names_the_key(tmp_path, body, needle):
    path = tmp_path / "bad.toml"
    path.write_text(body)
    r = subprocess.run([sys.executable, "-m", "agent_sim", "--mission", str(path), "--gcs-port", "0"],
                       capture_output=True, text=True, timeout=20, env=dict(os.environ))
    assert r.returncode == 2 and needle in r.stderr, r.stderr


def test_ready_line_describes_ports():
    with SimProcess(3, lockstep=True) as sim:
        r = sim.ready
        assert r["sysids"] == [1, 2, 3]
        assert r["client_ports"] == [sim.base_port + k for k in range(3)]
        assert r["control_port"] == sim.control_port and r["lockstep"] is True
        assert json.dumps(r)


# ----- dying with the parent, and a client that sees a dead simulator at once ---------------------------

def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] not in ("Z", "X")
    except (FileNotFoundError, IndexError):
        return False


def test_watch_fd_eof_stops_the_simulator_cleanly():
    """--watch-fd: the read end of a pipe; when its write end closes (the parent is gone, however it died)
    agent-sim stops cleanly at once, in lockstep too (it waits on the pipe with its sockets)."""
    r, w = os.pipe()
    try:
        with SimProcess(1, lockstep=True, extra=["--watch-fd", str(r), "--log-level", "INFO"],
                        pass_fds=(r,), watch=False) as sim:
            os.close(r)
            r = -1
            assert sim.ctl.step(0.1) == pytest.approx(0.1)
            os.close(w)
            w = -1
            assert sim.proc.wait(timeout=5) == 0  # it ends by itself, cleanly (no wall-time claim here)
            log = sim.log()
            assert "watch pipe closed" in log and "(parent gone)" in log and "Traceback" not in log, log
    finally:
        for fd in (r, w):
            if fd >= 0:
                os.close(fd)


def test_watch_fd_must_be_open():
    r = subprocess.run([sys.executable, "-m", "agent_sim", "--gcs-port", "0", "--watch-fd", "987"],
                       capture_output=True, text=True, timeout=30, env=dict(os.environ))
    assert r.returncode == 2 and "--watch-fd 987" in r.stderr, r.stderr


PARENT = """
import subprocess, sys, time
r = int(sys.argv[1])
child = subprocess.Popen([sys.executable, "-m", "agent_sim", "--gcs-port", "0", "--base-port", sys.argv[2],
                          "--watch-fd", str(r)], pass_fds=(r,), stdout=subprocess.PIPE,
                         stderr=open(sys.argv[3], "w"), text=True)
print(child.pid, child.stdout.readline().strip(), flush=True)
time.sleep(600)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_parent_death_signal_stops_the_simulator(tmp_path):
    """SIGKILL of the process that started agent-sim --watch-fd: the kernel's parent-death signal (SIGTERM)
    stops it cleanly, even while the pipe stays open elsewhere (here: this test holds the write end)."""
    from tests.simtools.ports import free_udp_block

    r, w = os.pipe()
    log = tmp_path / "child.log"
    parent = subprocess.Popen([sys.executable, "-c", PARENT, str(r), str(free_udp_block(1)), str(log)],
                              stdout=subprocess.PIPE, text=True, pass_fds=(r,), cwd=os.getcwd())
    try:
        os.close(r)
        line = parent.stdout.readline()
        pid = int(line.split()[0])
        assert "agent-sim ready" in line and _alive(pid), line
        t0 = time.monotonic()
        parent.kill()
        parent.wait()
        while _alive(pid) and time.monotonic() - t0 < 5:
            time.sleep(0.01)
        assert not _alive(pid), "agent-sim survived its parent (5 s)"
        text = log.read_text()
        assert "stopped at" in text and "Traceback" not in text, text
    finally:
        os.close(w)
        if parent.poll() is None:
            parent.kill()


def test_control_client_sees_a_dead_simulator_at_once():
    with SimProcess(1, lockstep=True) as sim:
        assert sim.ctl.step(0.1) == pytest.approx(0.1)
        sim.proc.kill()
        sim.proc.wait()
        # "connection refused" is the kernel's answer for a closed port: the client did not wait for its
        # timeouts (those end in "no answer"), it knew at once.
        with pytest.raises(SimControlError, match="connection refused"):
            sim.ctl.step(0.1)


# ----- the control port answers its parent only ----------------------------------------------------------

def test_control_port_ignores_requests_without_the_token():
    """Without the token (or with another one, or not JSON at all) a request is dropped unanswered and does
    nothing: no step, no fault, no truth; the token's holder is served as before."""
    import socket

    from protocol.simctl import SimControlClient, encode_request

    with SimProcess(2, lockstep=True) as sim:
        t0 = sim.ctl.step(0.1)
        raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        raw.settimeout(0.3)
        raw.bind(("127.0.0.1", 0))
        for data in (encode_request(1, "fault", sysid=1, kind="remove", at=None),
                     encode_request(2, "step", token="0" * 32, dt=5.0),
                     encode_request(3, "truth"), b"not json", b'{"v": 1, "id": 4, "op": "ping", "token": 7}'):
            raw.sendto(data, ("127.0.0.1", sim.control_port))
            with pytest.raises(TimeoutError):
                raw.recv(65535)
        raw.close()
        for token in ("", "f" * 32):  # "": no token (and none in the environment)
            with SimControlClient(sim.control_port, timeout=0.3, retries=0, token=token or None) as other:
                other.token = token or None
                with pytest.raises(SimControlError, match="no reply"):
                    other.truth()
        assert sim.ctl.ping()["t"] == pytest.approx(t0)  # nothing was stepped
        assert {v["link"] for v in sim.ctl.truth()["vehicles"]} == {"up"}  # nothing was faulted
        st = sim.ctl.status()["stats"]
        assert st["control_refused"] >= 5 + 2, st
        assert "control: request from" in sim.log() and "Traceback" not in sim.log()
