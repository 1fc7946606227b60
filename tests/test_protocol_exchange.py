"""protocol/exchange.py against its documented wire format (the module docstring): the controllers' edges and
commands as other implementations read them, and each field's checks at their edges."""

from __future__ import annotations

import json

import pytest

from protocol.exchange import AgentCommand, AgentEdges, decode_agent_command, decode_agent_edges, encode_exchange
from protocol.payloads import PayloadError

CMD = {"schema": "coverage.agent_command", "v": 1, "id": 3, "t": 12.5, "u": [0.1, 0.2, 0.3, 0.4],
       "u_nom": [1.0, 2.0, 3.0, 4.0], "grad": [5.0, 6.0, 7.0, 8.0], "h_min": 0.4, "status": "solved"}


def _cmd(**kw) -> AgentCommand:
    base = dict(id=3, t=12.5, u=(0.1, 0.2, 0.3, 0.4), u_nom=(1.0, 2.0, 3.0, 4.0), grad=(5.0, 6.0, 7.0, 8.0),
                h_min=0.4, status="solved")
    return AgentCommand(**{**base, **kw})


def test_edges_on_the_wire_with_and_without_the_gradient():
    # The docstring's example: no "grad" key when there is none; with one, its 4 numbers.
    doc = {"schema": "coverage.agent_edges", "v": 1, "id": 3, "t": 12.5, "edges": [1, 4]}
    assert json.loads(encode_exchange(AgentEdges(3, 12.5, (4, 1)))) == doc
    assert decode_agent_edges(json.dumps(doc).encode()) == AgentEdges(3, 12.5, (1, 4))
    with_grad = AgentEdges(3, 12.5, (1, 4), (1.0, -2.0, 3.0, 0.5))
    assert json.loads(encode_exchange(with_grad)) == {**doc, "grad": [1.0, -2.0, 3.0, 0.5]}
    assert decode_agent_edges(encode_exchange(with_grad)) == with_grad


def test_edges_ids_at_the_edges_of_their_range():
    # Agent 0 is an agent like any other; negative ids, its own id, repeats, bools are refused.
    assert decode_agent_edges(encode_exchange(AgentEdges(3, 0.0, (0, 2)))).edges == (0, 2)
    doc = {"schema": "coverage.agent_edges", "v": 1, "id": 3, "t": 0.0, "edges": [0, 2]}
    for bad in ([-1], [3], [1, 1], [True], [1.0], list(range(4, 4 + 255))):
        with pytest.raises(PayloadError, match="edges"):
            decode_agent_edges(json.dumps({**doc, "edges": bad}).encode())
    assert len(decode_agent_edges(json.dumps({**doc, "edges": list(range(4, 4 + 254))}).encode()).edges) == 254
    for n in (3, 5):
        with pytest.raises(PayloadError, match="grad"):
            decode_agent_edges(json.dumps({**doc, "grad": [1.0] * n}).encode())


def test_commands_on_the_wire():
    assert json.loads(encode_exchange(_cmd())) == CMD
    assert decode_agent_command(json.dumps(CMD).encode()) == _cmd()
    assert decode_agent_command(json.dumps({**CMD, "h_min": None}).encode()) == _cmd(h_min=None)
    for name in ("u", "u_nom", "grad"):
        for n in (3, 5):  # each vector has exactly 4 numbers, both ways
            with pytest.raises(PayloadError, match=name):
                decode_agent_command(json.dumps({**CMD, name: [1.0] * n}).encode())
            with pytest.raises(PayloadError, match=name):
                encode_exchange(_cmd(**{name: (1.0,) * n}))
