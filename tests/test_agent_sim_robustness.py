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
            while (s := sub.try_recv()) is not None:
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
