"""protocol: zenoh keys, payload codec (all-or-nothing decoding), loopback config on a real zenoh."""

import json
import math
import time

import pytest

import protocol as p
from tests.simtools.ports import free_tcp_port


def test_keys():
    assert p.agent_state_key("paper", 3) == "coverage/paper/agent/3/state"
    assert p.camera_zoom_key("paper", 3) == "coverage/paper/camera/3/zoom"
    assert p.alive_key("paper", "*") == "coverage/paper/alive/*"
    assert p.camera_alive_key("m", 2) == "coverage/m/camera/2/alive"
    assert p.id_from_key("coverage/m/alive/7") == "7"
    for bad in ["a/b", "", "x*", "$", True, -1]:
        with pytest.raises(ValueError):
            p.agent_state_key(bad, 1) if isinstance(bad, str) else p.agent_state_key("m", bad)


def _agent():
    return p.AgentState(id=2, t=1.5, position=(1.0, 2.0, 10.0), velocity=(0.1, 0.0, -0.2), focal_length=8.0)


def test_payload_round_trip():
    a = _agent()
    assert p.decode_agent_state(p.encode(a)) == a
    z = p.ZoomState(id="a1", t=0.0, focal_length=4.0, target_focal_length=9.0, focal_min=4.0, focal_max=12.0,
                    zoom_rate=2.0, hfov_deg=90.0)
    assert p.decode_zoom_state(p.encode(z)) == z


@pytest.mark.parametrize("mutate,reason", [
    (lambda d: d.pop("t"), "missing"),
    (lambda d: d.update(extra=1), "unexpected"),
    (lambda d: d.update(v=2), "version"),
    (lambda d: d.update(schema="coverage.camera_zoom"), "schema"),
    (lambda d: d.update(position=[1.0, 2.0]), "position"),
    (lambda d: d.update(position=[1.0, "2", 3.0]), "position"),
    (lambda d: d.update(focal_length=True), "focal_length"),
    (lambda d: d.update(focal_length=-1.0), "focal_length"),
    (lambda d: d.update(active=1), "active"),
    (lambda d: d.update(id="a/b"), "id"),
])
def test_payload_rejections_name_the_reason(mutate, reason):
    d = json.loads(p.encode(_agent()))
    mutate(d)
    with pytest.raises(p.PayloadError, match=reason):
        p.decode_agent_state(json.dumps(d).encode())


def test_payload_rejects_nan_inf_garbage():
    good = p.encode(_agent()).decode()
    for text in [good.replace('"t":1.5', '"t":NaN'), good.replace('"t":1.5', '"t":Infinity'),
                 good[:-5], "[1,2]", "\xff\xfe", "x" * 5000]:
        with pytest.raises(p.PayloadError):
            p.decode_agent_state(text.encode("utf-8", "surrogateescape") if isinstance(text, str) else text)
    with pytest.raises(p.PayloadError):
        p.decode_agent_state(b"\xff\xfe\x00")
    with pytest.raises(p.PayloadError, match="finite"):
        p.encode(p.AgentState(id=1, t=math.nan, position=(0, 0, 0), velocity=(0, 0, 0), focal_length=1.0))


def test_config_dict_rules():
    d = p.config_dict("peer", listen=[7447], connect=["tcp/127.0.0.1:7448"])
    assert d == {"mode": "peer", "listen/endpoints": ["tcp/127.0.0.1:7447"],
                 "connect/endpoints": ["tcp/127.0.0.1:7448"], "scouting/multicast/enabled": False}
    with pytest.raises(ValueError, match="listen"):
        p.config_dict("peer")
    with pytest.raises(ValueError):
        p.config_dict("client", listen=[1], connect=[2])
    with pytest.raises(ValueError):
        p.config_dict("bogus", listen=[1])
    with pytest.raises(ValueError):
        p.endpoint(70000)


def test_loopback_config_on_real_zenoh():
    """Two peers on loopback with multicast off exchange a payload, and a liveliness token comes and goes."""
    import zenoh

    port = free_tcp_port()
    cfg = p.loopback_config("peer", listen=[port])
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    assert json.loads(cfg.get_json("listen/endpoints")) == [f"tcp/127.0.0.1:{port}"]
    with zenoh.open(cfg) as a, zenoh.open(p.loopback_config("client", connect=[port])) as b:
        sub = b.declare_subscriber(p.agent_state_key("m"), zenoh.handlers.FifoChannel(16))
        live = b.liveliness().declare_subscriber(p.alive_key("m"), zenoh.handlers.FifoChannel(16),
                                                 history=True)
        time.sleep(0.3)
        token = a.liveliness().declare_token(p.alive_key("m", 2))
        a.put(p.agent_state_key("m", 2), p.encode(_agent()))
        sample = sub.recv()
        assert p.decode_agent_state(sample.payload.to_bytes()) == _agent()
        s = live.recv()
        assert p.id_from_key(str(s.key_expr)) == "2" and s.kind == zenoh.SampleKind.PUT
        token.undeclare()
        s = live.recv()
        assert s.kind == zenoh.SampleKind.DELETE
