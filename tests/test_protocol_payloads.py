"""protocol/payloads.py against its documented wire format (the module docstring): the payloads as other
implementations read them, byte for byte, and the bounds of each field at their edges."""

from __future__ import annotations

import json

import pytest

from protocol.payloads import (
    AgentState,
    PayloadError,
    ZoomState,
    decode_agent_state,
    decode_zoom_state,
    encode,
)


def _zoom(**kw) -> ZoomState:
    base = dict(id=3, t=12.5, focal_length=8.0, target_focal_length=9.0, focal_min=4.0, focal_max=12.0,
                zoom_rate=2.0, hfov_deg=60.1)
    return ZoomState(**{**base, **kw})


def test_the_documented_examples_are_the_wire_format():
    # The docstring's two examples, as JSON objects: version 1 of each schema.
    state = AgentState(3, 12.5, (1.0, 2.0, 3.0), (0.1, 0.0, -0.2), 8.0)
    doc = {"schema": "coverage.agent_state", "v": 1, "id": 3, "t": 12.5, "position": [1.0, 2.0, 3.0],
           "velocity": [0.1, 0.0, -0.2], "focal_length": 8.0, "active": True}
    assert json.loads(encode(state)) == doc
    assert decode_agent_state(json.dumps(doc).encode()) == state
    zoom = {"schema": "coverage.camera_zoom", "v": 1, "id": 3, "t": 12.5, "focal_length": 8.0,
            "target_focal_length": 9.0, "focal_min": 4.0, "focal_max": 12.0, "zoom_rate": 2.0, "hfov_deg": 60.1}
    assert json.loads(encode(_zoom())) == zoom
    assert decode_zoom_state(json.dumps(zoom).encode()) == _zoom()
    for v in (0, 2, True, "1", 1.5):  # another version (or a bool that equals 1) is refused
        with pytest.raises(PayloadError, match="version"):
            decode_agent_state(json.dumps({**doc, "v": v}).encode())
        with pytest.raises(PayloadError, match="version"):
            decode_zoom_state(json.dumps({**zoom, "v": v}).encode())


@pytest.mark.parametrize(("field", "ok", "bad"), [
    ("hfov_deg", [0.0, 179.9, 180.0], [-1e-9, 180.0000001, 181.0]),
    ("zoom_rate", [0.0, 1e9], [-1e-12]),
    ("focal_length", [1e-12, 100.0], [0.0, -1.0]),
    ("target_focal_length", [1e-12], [0.0]),
])
def test_zoom_fields_at_the_edges_of_their_ranges(field, ok, bad):
    for value in ok:
        z = _zoom(**{field: value})
        assert decode_zoom_state(encode(z)) == z
    doc = json.loads(encode(_zoom()))
    for value in bad:
        with pytest.raises(PayloadError, match=field):
            decode_zoom_state(json.dumps({**doc, field: value}).encode())
