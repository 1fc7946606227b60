"""agent-sim's MAVLink 2 signing, as PX4 does it: with a key, unsigned (and badly signed, and replayed)
commands and setpoints change nothing and are answered with nothing; keys are set with SETUP_SIGNING only
on the vehicle's USB link. Real processes in lockstep; the attacker writes raw frames at the vehicle's own
UDP port from its own socket (and so would see any answer)."""

from __future__ import annotations

import math
import os
import secrets
import struct
import time

import pytest

from protocol.px4 import Px4Mode
from tests.simtools.mav import Attacker, MavClient, packer
from tests.simtools.mav import frame as _frame
from tests.simtools.process import SimProcess

DT = 0.02
KEY = bytes(range(1, 33))
OTHER = bytes(range(101, 133))


def _hb(msg, sysid=1):
    return msg.get_type() == "HEARTBEAT" and msg.get_srcSystem() == sysid and msg.get_srcComponent() == 1


def _airborne(sim, cli, step):
    assert cli.command(1, 1, 400, 1, step=step).result == 0
    assert cli.command(1, 1, 22, 0, 0, 0, math.nan, math.nan, math.nan, math.nan, step=step).result == 0
    cli.wait(lambda m: _hb(m) and cli.mode_of(m) is Px4Mode.AUTO_LOITER, 10, step)


def test_unsigned_and_wrongly_signed_commands_change_nothing_and_get_no_answer():
    with SimProcess(1, lockstep=True, signing_key=KEY) as sim:
        assert sim.ready["signing"] is True
        cli = MavClient(sim.base_port, signing_key=KEY)
        step = lambda: sim.ctl.step(DT)  # noqa: E731
        hb = cli.wait(lambda m: _hb(m), 2, step)
        assert hb._signed  # what the vehicle sends is signed (and passed the client's check)
        _airborne(sim, cli, step)
        for _ in range(5):
            cli.setpoint_velocity_ned(1, 0.0, 0.0, 0.0)
            step()
        assert cli.set_mode(1, Px4Mode.OFFBOARD, step=step).result == 0

        att = Attacker(sim.ready["local_ports"][0])
        P = packer(254, 190)  # unsigned
        W = packer(254, 190, signing_key=OTHER)  # signed with another key
        frames = [
            _frame(P, P.heartbeat_encode(6, 8, 0, 0, 4)),  # unsigned GCS heartbeat: passes, but makes no peer
            _frame(P, P.command_long_encode(1, 1, 21, 0, 0, 0, 0, 0, 0, 0, 0)),  # LAND
            _frame(P, P.command_long_encode(1, 1, 400, 0, 0, 21196, 0, 0, 0, 0, 0)),  # forced disarm
            _frame(P, P.command_long_encode(1, 1, 176, 0, 1, 4, 3, 0, 0, 0, 0)),  # AUTO.LOITER
            _frame(P, P.command_long_encode(1, 1, 511, 0, 32, -1, 0, 0, 0, 0, 0)),  # stop LOCAL_POSITION_NED
            _frame(P, P.param_request_list_encode(1, 1)),
            _frame(P, P.param_set_encode(1, 1, b"MPC_XY_VEL_MAX", 1.0, 9)),
            _frame(W, W.command_long_encode(1, 1, 400, 0, 0, 21196, 0, 0, 0, 0, 0)),
            _frame(W, W.heartbeat_encode(6, 8, 0, 0, 4)),
        ]
        for _ in range(int(1.0 / DT)):
            att.send(*frames)
            att.send(_frame(P, P.set_position_target_local_ned_encode(0, 1, 1, 1, 3527, 0, 0, 0, 0.0, 4.6, 0,
                                                                      0, 0, 0, 0, 0)))
            cli.setpoint_velocity_ned(1, 0.0, 0.0, 0.0)
            step()
        v = sim.ctl.truth()["vehicles"][0]
        assert v["mode"] == "OFFBOARD" and v["armed"], v
        assert math.hypot(*v["velocity"][:2]) < 0.05, v  # the hijack to 4.6 m/s east did not happen
        got = cli.drain()
        assert [m for m in got if m.get_type() == "LOCAL_POSITION_NED"]  # the stream goes on
        assert not [m for m in got if m.get_type() in ("COMMAND_ACK", "PARAM_VALUE")]  # nothing was answered
        assert att.received() == []  # and the attacker heard nothing: not even telemetry
        stats = sim.ctl.status()["stats"]
        assert stats["rejected"]["unsigned"] >= 6 * 50 and stats["rejected"]["bad signature"] >= 2 * 50, stats
        log = sim.log()
        assert "unsigned COMMAND_LONG" in log and "signing is on" in log and "Traceback" not in log
        # The key holder is still obeyed.
        assert cli.command(1, 1, 21, step=step).result == 0
        cli.wait(lambda m: _hb(m) and cli.mode_of(m) is Px4Mode.AUTO_LAND, 2, step)
        att.close()
        cli.close()


def test_an_unsigned_gcs_heartbeat_is_not_the_data_link():
    """With signing on only the key holder is the ground station: an attacker's unsigned GCS heartbeats
    do not keep the data link up (and do not let it arm the vehicle)."""
    with SimProcess(1, lockstep=True, signing_key=KEY) as sim:
        cli = MavClient(sim.base_port, signing_key=KEY, gcs_heartbeat=False)
        step = lambda: sim.ctl.step(DT)  # noqa: E731
        cli.wait(lambda m: _hb(m), 2, step)
        att = Attacker(sim.ready["local_ports"][0])
        P = packer(254, 190)
        for _ in range(int(1.0 / DT)):
            att.send(_frame(P, P.heartbeat_encode(6, 8, 0, 0, 4)))
            step()
        ack = cli.command(1, 1, 400, 1, step=step)  # signed, but no data link: refused as PX4 does
        assert ack.result == 1
        assert any("No connection to the ground control station" in t for _, t in cli.statustexts(1))
        att.close()
        cli.close()


def test_a_replayed_signed_frame_is_rejected():
    with SimProcess(1, lockstep=True, signing_key=KEY) as sim:
        cli = MavClient(sim.base_port, signing_key=KEY)
        step = lambda: sim.ctl.step(DT)  # noqa: E731
        cli.wait(lambda m: _hb(m), 2, step)
        cli.heartbeat()
        step()
        # A second ground station with the key (its own link id: its own stream) arms, then disarms.
        G = packer(255, 190, signing_key=KEY, link_id=5)
        gcs = Attacker(sim.ready["local_ports"][0])
        arm = _frame(G, G.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
        gcs.send(arm)
        step()
        acks = [m for m in cli.drain() if m.get_type() == "COMMAND_ACK"]
        assert [a.result for a in acks] == [0] and sim.ctl.truth()["vehicles"][0]["armed"]
        gcs.send(_frame(G, G.command_long_encode(1, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0)))
        step()
        assert not sim.ctl.truth()["vehicles"][0]["armed"]
        cli.drain()
        # The captured arm frame, replayed from its own address and from another one: rejected, no answer.
        other = Attacker(sim.ready["local_ports"][0])
        gcs.send(arm)
        other.send(arm)
        for _ in range(3):
            step()
        assert not sim.ctl.truth()["vehicles"][0]["armed"]
        assert not [m for m in cli.drain() if m.get_type() == "COMMAND_ACK"]
        assert other.received() == []
        assert sim.ctl.status()["stats"]["rejected"]["replay"] == 2
        # A forged copy with a newer timestamp but the old signature: a bad signature, and it does not block
        # the genuine stream (pymavlink's own check would record the forged timestamp first).
        forged = bytearray(arm)
        forged[-12:-6] = struct.pack("<Q", (1 << 48) - 1)[:6]
        other.send(bytes(forged))
        step()
        assert sim.ctl.status()["stats"]["rejected"]["bad signature"] == 1
        gcs.send(_frame(G, G.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)))
        step()
        assert sim.ctl.truth()["vehicles"][0]["armed"]
        for s in (gcs, other):
            s.close()
        cli.close()


def _setup(p, key: bytes, ts: int | None = None) -> bytes:
    stamp = int((time.time() - 1420070400) * 1e5) if ts is None else ts
    return _frame(p, p.setup_signing_encode(1, 1, list(key), stamp))


def test_setup_signing_only_over_the_usb_link():
    with SimProcess(1, lockstep=True, usb=True) as sim:
        assert sim.ready["signing"] is False and len(sim.ready["usb_ports"]) == 1
        cli = MavClient(sim.base_port)
        step = lambda: sim.ctl.step(DT)  # noqa: E731
        cli.wait(lambda m: _hb(m), 2, step)
        net = Attacker(sim.ready["local_ports"][0])
        usb = Attacker(sim.ready["usb_ports"][0])
        P = packer(255, 190)
        # On the network link SETUP_SIGNING is ignored: the vehicle stays unsigned.
        net.send(_setup(P, KEY))
        step()
        assert "SETUP_SIGNING on the network link ignored" in sim.log()
        assert cli.command(1, 1, 400, 1, step=step).result == 0
        assert cli.command(1, 1, 400, 0, step=step).result == 0
        # On USB: a heartbeat makes the USB client a peer (it hears the vehicle's heartbeat there, as
        # MAVProxy and pymavlink's wait_heartbeat need), and the key is set.
        usb.send(_frame(P, P.heartbeat_encode(6, 8, 0, 0, 4)))
        sim.ctl.advance(1.1, 0.1)
        heard = usb.received_frames()
        assert heard and all(f[0] == 0xFD and f[7] == 0 for f in heard)  # heartbeats only
        usb.send(_setup(P, KEY))
        step()
        assert "signing key set over USB" in sim.log()
        cli.drain()
        # Now the unsigned client is ignored; a client with the key is obeyed (and arms).
        cli.conn.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
        for _ in range(5):
            step()
        assert not [m for m in cli.drain() if m.get_type() == "COMMAND_ACK"]
        cli.close()
        signed = MavClient(sim.base_port, signing_key=KEY)
        signed.wait(lambda m: _hb(m) and m._signed, 2, step)
        assert signed.command(1, 1, 400, 1, step=step).result == 0
        # While armed the key cannot change, even signed with it (PX4 refuses key changes when armed).
        S = packer(255, 190, signing_key=KEY, link_id=3)
        usb.send(_frame(S, S.heartbeat_encode(6, 8, 0, 0, 4)), _setup(S, OTHER))
        step()
        assert "SETUP_SIGNING refused: armed" in sim.log()
        assert signed.command(1, 1, 400, 0, step=step).result == 0
        # Disarmed: an unsigned SETUP_SIGNING is not taken once a key is set; one signed with the key is.
        usb.send(_setup(P, OTHER))
        step()
        assert signed.command(1, 1, 512, 148, step=step).result == 0  # still the first key
        usb.send(_setup(S, OTHER))
        step()
        with pytest.raises(TimeoutError):
            signed.command(1, 1, 512, 148, step=step, timeout=0.5)  # the old key no longer works
        signed.close()
        # A blank key signed with the current one turns signing off: unsigned clients are obeyed again.
        T = packer(255, 190, signing_key=OTHER, link_id=4)
        usb.send(_setup(T, bytes(32), 0))
        step()
        assert "signing turned off over USB" in sim.log()
        plain = MavClient(sim.base_port)
        plain.wait(lambda m: _hb(m) and not m._signed, 2, step)
        assert plain.command(1, 1, 512, 148, step=step).result == 0
        for s in (net, usb, plain):
            s.close()


def test_key_file_option_checks_permissions(tmp_path):
    import subprocess
    import sys

    path = tmp_path / "key"
    path.write_text(secrets.token_hex(32) + "\n")
    os.chmod(path, 0o644)
    r = subprocess.run([sys.executable, "-m", "agent_sim", "--gcs-port", "0", "--signing-key-file", str(path)],
                       capture_output=True, text=True, timeout=30, env=dict(os.environ))
    assert r.returncode == 2 and "chmod 600" in r.stderr, r.stderr
    os.chmod(path, 0o600)
    path.write_text("abc\n")
    r = subprocess.run([sys.executable, "-m", "agent_sim", "--gcs-port", "0", "--signing-key-file", str(path)],
                       capture_output=True, text=True, timeout=30, env=dict(os.environ))
    assert r.returncode == 2 and "not a signing key" in r.stderr, r.stderr
