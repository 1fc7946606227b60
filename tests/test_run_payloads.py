"""The controllers' exchange payloads (both ways, rejections), the run settings, the tlog format."""

from __future__ import annotations

import json
import math
import os
import struct

import numpy as np
import pytest

import protocol as p
from gcs import load_mission
from gcs.mission import MissionError
from gcs.run.settings import run_settings
from gcs.run.tlog import TlogWriter


def _cmd(**kw):
    base = dict(id=3, t=1.25, u=(0.1, -0.2, 0.0, 0.5), u_nom=(0.2, -0.2, 0.1, 0.5), grad=(1e3, -1e3, 5e2, 2.5e3),
                h_min=0.37, status="solved")
    base.update(kw)
    return p.AgentCommand(**base)


def test_keys_of_the_exchange():
    assert p.agent_edges_key("paper", 2) == "coverage/paper/agent/2/edges"
    assert p.agent_command_key("paper") == "coverage/paper/agent/*/command"
    assert p.id_from_key(p.agent_command_key("m", 7)) == "7"


def test_round_trips():
    e = p.AgentEdges(2, 0.5, (4, 1))
    assert p.decode_agent_edges(p.encode_exchange(e)) == p.AgentEdges(2, 0.5, (1, 4))
    g = p.AgentEdges(2, 0.5, (1,), (1.5, -2.0, 0.0, 3e4))  # with this step's gradient
    assert p.decode_agent_edges(p.encode_exchange(g)) == g
    assert "grad" not in json.loads(p.encode_exchange(e))
    with pytest.raises(p.PayloadError, match="grad"):
        p.encode_exchange(p.AgentEdges(2, 0.5, (1,), (float("nan"), 0.0, 0.0, 0.0)))
    c = _cmd()
    assert p.decode_agent_command(p.encode_exchange(c)) == c
    assert p.decode_agent_command(p.encode_exchange(_cmd(h_min=None))).h_min is None


@pytest.mark.parametrize("mutate,reason", [
    (lambda d: d.update(edges=[1, 1]), "repeated"),
    (lambda d: d.update(edges=[2]), "own neighbour"),
    (lambda d: d.update(edges=[-1]), "non-negative"),
    (lambda d: d.update(edges=[True]), "integer"),
    (lambda d: d.update(edges="1,2"), "list"),
    (lambda d: d.update(id="a"), "integer"),
    (lambda d: d.pop("t"), "missing"),
    (lambda d: d.update(v=2), "version"),
    (lambda d: d.update(grad=[0, 0, 0]), "grad"),
    (lambda d: d.update(grad=[0, 0, 0, None]), "grad"),
    (lambda d: d.update(grad=[0, 0, 0, 1e999]), "non-finite"),
])
def test_edges_rejections(mutate, reason):
    d = json.loads(p.encode_exchange(p.AgentEdges(2, 0.5, (1,))))
    mutate(d)
    with pytest.raises(p.PayloadError, match=reason):
        p.decode_agent_edges(json.dumps(d))


@pytest.mark.parametrize("mutate,reason", [
    (lambda d: d.update(u=[0, 0, 0]), "u"),
    (lambda d: d.update(grad=[0, 0, 0, "x"]), "grad"),
    (lambda d: d.update(h_min="0"), "h_min"),
    (lambda d: d.update(status=5), "status"),
    (lambda d: d.update(extra=1), "unexpected"),
    (lambda d: d.update(schema="coverage.agent_edges"), "schema"),
])
def test_command_rejections(mutate, reason):
    d = json.loads(p.encode_exchange(_cmd()))
    mutate(d)
    with pytest.raises(p.PayloadError, match=reason):
        p.decode_agent_command(json.dumps(d))


def test_command_refuses_nan_both_ways():
    with pytest.raises(p.PayloadError, match="finite"):
        p.encode_exchange(_cmd(u=(math.nan, 0, 0, 0)))
    good = p.encode_exchange(_cmd()).decode()
    with pytest.raises(p.PayloadError):
        p.decode_agent_command(good.replace('"t":1.25', '"t":NaN'))
    with pytest.raises(p.PayloadError):
        p.decode_agent_command(b"\xff\x00garbage")


def _mission(**sections):
    d = load_mission("missions/paper.toml").to_dict()
    d.update(sections)
    return load_mission(d)


def test_settings_defaults_and_overrides():
    s = run_settings(_mission())
    assert s.sysids == (1, 2, 3, 4) and s.camera_compid == 100 and s.link_timeout == 3.0
    assert s.exchange_wait(0.05, lockstep=False) == pytest.approx(0.015)
    assert s.command_wait(0.05, lockstep=False) == pytest.approx(0.045)  # both phases and a margin
    s = run_settings(_mission(network={"link_timeout": 1.5, "zenoh_port": 7447}, vehicles={"sysids": [5, 6, 7, 8]}))
    assert s.link_timeout == 1.5 and s.zenoh_port == 7447 and s.sysids == (5, 6, 7, 8)


@pytest.mark.parametrize("sections,match", [
    ({"network": {"link_timeout": -1}}, r"network.link_timeout = -1"),
    ({"network": {"bogus": 1}}, r"network.bogus = 1: unknown key"),
    ({"network": {"origin": [95, 0, 0]}}, r"network.origin"),
    ({"network": {"zenoh_port": 70000}}, r"network.zenoh_port = 70000"),
    ({"vehicles": {"sysids": [1, 2]}}, r"vehicles.sysids"),
    ({"vehicles": {"sysids": [1, 1, 2, 3]}}, r"unique"),
    ({"vehicles": {"camera_compid": "x"}}, r"vehicles.camera_compid = 'x'"),
    ({"vehicles": {"land_timeout": math.nan}}, r"vehicles.land_timeout = nan"),
])
def test_settings_errors_name_key_and_value(sections, match):
    with pytest.raises(MissionError, match=match):
        run_settings(_mission(**sections))


def test_tlog_format_is_read_by_pymavlink(tmp_path):
    """8-byte big-endian microseconds, then the frame; pymavlink reads it back with the stamps."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil
    from pymavlink.dialects.v20 import common as m

    packer = m.MAVLink(None, srcSystem=255, srcComponent=190)
    frames = [m.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3).pack(packer),
              m.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 3527, 0, 0, 0, 1.0, 2.0, -0.5, 0, 0, 0,
                                                              0, 0).pack(packer)]
    w = TlogWriter(tmp_path / "x.tlog")
    w.write(frames[0], stamp_us=1_700_000_000_000_000)
    w.write(frames[1], stamp_us=1_700_000_000_500_000)
    w.close()
    raw = (tmp_path / "x.tlog").read_bytes()
    assert struct.unpack(">Q", raw[:8])[0] == 1_700_000_000_000_000 and raw[8:8 + len(frames[0])] == frames[0]
    log = mavutil.mavlink_connection(str(tmp_path / "x.tlog"), dialect="common")
    a, b = log.recv_match(), log.recv_match()
    assert a.get_type() == "HEARTBEAT" and a._timestamp == pytest.approx(1_700_000_000.0)
    assert b.get_type() == "SET_POSITION_TARGET_LOCAL_NED" and (b.vx, b.vy, b.vz) == (1.0, 2.0, -0.5)
    assert b._timestamp == pytest.approx(1_700_000_000.5)


def test_encoders_refuse_exactly_what_their_decoders_refuse():
    """An encoder runs its decoder's checks on the payload it builds instead of parsing its bytes back
    (`_checks.dump_checked`): on random payloads, good and bad in every field, the verdict and the
    reason are the round trip's (encode the JSON, decode it), and what it accepts decodes to the same."""
    from protocol import _checks
    from protocol import payloads as pl

    rng = np.random.default_rng(8)
    numbers = [0.0, 1.5, -2.25, 7, 1e300, -1e-300, math.nan, math.inf, -math.inf, True, "1", None, 4.0]
    ids = [0, 3, 17, -1, True, 2.0, "a", "b-1.x", "*", "", "no spaces", "x" * 5000]

    def pick(pool):
        return pool[int(rng.integers(len(pool)))]

    def vec(n):
        return tuple(pick(numbers) if rng.random() < 0.15 else float(rng.normal()) for _ in range(n))

    def num(good):
        return pick(numbers) if rng.random() < 0.2 else good

    def made():
        kind = int(rng.integers(4))
        if kind == 0:
            return pl.AgentState(pick(ids), num(1.0), vec(3), vec(3), num(float(rng.uniform(-1, 9))),
                                 bool(rng.integers(2)))
        if kind == 1:
            lo = float(rng.uniform(-1, 10))
            return pl.ZoomState(pick(ids), num(0.5), num(8.0), num(9.0), lo, num(lo + float(rng.uniform(-2, 8))),
                                num(float(rng.uniform(-1, 3))), num(float(rng.uniform(-10, 200))))
        own = pick(ids)
        if kind == 2:
            edges = tuple(int(j) for j in rng.integers(-1, 6, size=int(rng.integers(0, 5))))
            if rng.random() < 0.05:
                edges = tuple(range(1000, 1000 + int(rng.integers(250, 600))))  # too many, or too long
            return p.AgentEdges(own, num(2.0), edges, vec(4) if rng.random() < 0.7 else None)
        status = pick(["solved", "fallback: x", "s" * 300, 5])
        return p.AgentCommand(own, num(2.0), vec(4), vec(4), vec(4), pick([None, 0.3, math.nan, "1", -2.0]),
                              status)

    decoders = {pl.AgentState: pl.decode_agent_state, pl.ZoomState: pl.decode_zoom_state,
                p.AgentEdges: p.decode_agent_edges, p.AgentCommand: p.decode_agent_command}
    verdicts = {"accepted": 0, "refused": 0}
    for _ in range(3000):
        obj = made()
        encoder = pl.encode if isinstance(obj, pl.AgentState | pl.ZoomState) else p.encode_exchange
        try:  # the round trip: to_json, the bytes, their decoder
            data = _checks.dumps_compact(obj.to_json())
            want: object = decoders[type(obj)](data)
        except (p.PayloadError, ValueError, TypeError) as e:
            want = (type(e), str(e))
        try:
            got_data: bytes | None = encoder(obj)
        except (p.PayloadError, ValueError, TypeError) as e:
            got_data, got = None, (type(e), str(e))
        if got_data is not None:  # accepted: the very bytes of the round trip, and they decode
            assert got_data == data
            got = decoders[type(obj)](got_data)
        assert got == want, obj
        verdicts["refused" if isinstance(want, tuple) else "accepted"] += 1
    assert min(verdicts.values()) > 300, verdicts


def test_dumps_compact_writes_json_values_and_refuses_non_finite():
    """The payloads' encoder (orjson when it takes the object) against json.dumps with the same options: the
    same values once parsed, float bits included, on random nested objects; NaN or inf anywhere refused as
    json refuses it; what orjson does not take (an int beyond 64 bits, a non-string key, a numpy scalar)
    written by json itself."""
    from protocol import _checks

    rng = np.random.default_rng(12)

    def value(depth: int) -> object:
        k = rng.integers(0, 9 if depth < 3 else 6)
        if k == 0:
            return float(struct.unpack("<d", rng.bytes(8))[0])  # any bits: subnormals, huge, tiny
        if k == 1:
            return float(rng.uniform(-1, 1) * 10.0 ** rng.integers(-30, 30))
        if k == 2:
            return int(rng.integers(-(2**62), 2**62))
        if k == 3:
            return ["null", "é\u2028\"\\", None, True, False][int(rng.integers(0, 5))]
        if k == 4:
            return -0.0
        if k == 5:
            return None
        if k in (6, 7):
            return [value(depth + 1) for _ in range(int(rng.integers(0, 5)))]
        return {f"k{j}": value(depth + 1) for j in range(int(rng.integers(0, 5)))}

    def bits(x: object) -> object:
        if isinstance(x, float):
            return struct.pack("<d", x)
        if isinstance(x, list):
            return [bits(v) for v in x]
        if isinstance(x, dict):
            return {k: bits(v) for k, v in x.items()}
        return x

    compared = 0
    for _ in range(3000):
        obj = {"a": value(0), "b": [value(1) for _ in range(3)]}
        try:
            want = json.dumps(obj, separators=(",", ":"), allow_nan=False)
        except ValueError:
            with pytest.raises(ValueError):
                _checks.dumps_compact(obj)
            continue
        got = _checks.dumps_compact(obj)
        assert bits(json.loads(got)) == bits(json.loads(want)) == bits(obj)
        compared += 1
    assert compared > 2000
    for bad in (math.nan, math.inf, -math.inf):
        with pytest.raises(ValueError):
            _checks.dumps_compact({"x": [1.0, {"y": bad}], "s": "null"})
    for odd in ({"n": 2**70}, {1: 2.5}, {"x": np.float64(0.1)}):
        assert _checks.dumps_compact(odd) == json.dumps(odd, separators=(",", ":"), allow_nan=False).encode()
