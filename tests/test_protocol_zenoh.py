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


def test_config_dict_security_keys_never_hold_the_password():
    from protocol.zenoh_config import TlsFiles, UserPassword, bus_access_control

    acl = bus_access_control("m", [0, 1])
    d = p.config_dict("router", listen=[7447], dictionary_file="/k/zenoh-users", access_control=acl)
    assert d["transport/auth/usrpwd/dictionary_file"] == "/k/zenoh-users" and d["access_control"] is acl
    c = p.config_dict("client", connect=[7447], user="agent-1")
    assert c["transport/auth/usrpwd/user"] == "agent-1" and "transport/auth/usrpwd/password" not in c
    login = UserPassword("agent-1", "s3cret-pw")
    assert "s3cret-pw" not in repr(login)
    cfg = p.loopback_config("client", connect=[7447], login=login)
    assert json.loads(cfg.get_json("transport/auth/usrpwd/user")) == "agent-1"
    with pytest.raises(ValueError, match="empty password"):
        p.loopback_config("client", connect=[7447], login=UserPassword("agent-1", ""))
    with pytest.raises(ValueError, match="user name"):
        p.config_dict("client", connect=[7447], user="a:b")
    # TLS: a tls/ endpoint needs its files; the router's certificate and key, the client's root CA.
    with pytest.raises(ValueError, match="certificate"):
        p.config_dict("router", listen=["tls/127.0.0.1:7447"])
    t = p.config_dict("router", listen=["tls/127.0.0.1:7447"], tls=TlsFiles("r.pem", "r.key"))
    assert t["transport/link/tls/listen_certificate"] == "r.pem"
    assert t["transport/link/tls/listen_private_key"] == "r.key"
    t = p.config_dict("client", connect=["tls/127.0.0.1:7447"], tls=TlsFiles(root_ca="ca.pem"))
    assert t["transport/link/tls/root_ca_certificate"] == "ca.pem"
    with pytest.raises(ValueError, match="root CA"):
        p.config_dict("client", connect=["tls/127.0.0.1:7447"], tls=TlsFiles("r.pem", "r.key"))
    assert p.endpoint(7447, scheme="tls") == "tls/127.0.0.1:7447"
    with pytest.raises(ValueError):
        p.config_dict("client", connect=["udp/127.0.0.1:7447"])


def test_bus_access_control_gives_each_agent_its_own_keys():
    import numpy as np

    from protocol.zenoh_config import SUPERVISOR_USER, agent_user, bus_access_control

    acl = bus_access_control("m", np.array([0, 7]))  # the mission's ids, numpy or not
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    assert rules["agent-7-publish"]["key_exprs"] == ["coverage/m/agent/7/edges", "coverage/m/agent/7/command"]
    assert rules["agent-7-publish"]["flows"] == ["ingress"] and rules["agent-7-publish"]["messages"] == ["put"]
    assert rules["agent-7-token"]["key_exprs"] == ["coverage/m/alive/7"]
    assert rules["supervisor-all"]["key_exprs"] == ["coverage/m/**"]
    # Agents put nothing else: every other rule that allows a put is egress only (what they receive).
    for r in acl["rules"]:
        if "put" in r["messages"] and "ingress" in r["flows"]:
            assert r["id"] in ("agent-0-publish", "agent-7-publish", "supervisor-all")
        if "declare_subscriber" in r["messages"] and "ingress" in r["flows"]:
            assert not any(k.endswith("/command") for k in r["key_exprs"]) or r["id"] == "supervisor-all"
    subjects = {s["id"]: s["usernames"] for s in acl["subjects"]}
    assert subjects == {"supervisor": [SUPERVISOR_USER], "agent-0": ["agent-0"], "agent-7": ["agent-7"]}
    policies = {pol["id"]: pol for pol in acl["policies"]}
    assert "agent-0-publish" not in policies["agent-7"]["rules"] and policies["agent-7"]["subjects"] == ["agent-7"]
    assert agent_user(np.int64(3)) == "agent-3"
    for bad in ("a/b", "*", True):
        with pytest.raises(ValueError):
            agent_user(bad)
