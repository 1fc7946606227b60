"""protocol/_checks.py's field checks and protocol/geodesy.py's origin, each at the edges of what it accepts
(the shared checks every payload's decoder is built from)."""

from __future__ import annotations

import pytest

from protocol import _checks as c
from protocol.geodesy import GeoOrigin


class _Bad(ValueError):
    pass


@pytest.mark.parametrize("v", [0, 1, 254, 2**53])
def test_integer_accepts_the_integers_in_range(v):
    assert c.integer({"k": v}, "k", _Bad, "w", lo=0, hi=2**53) == v


@pytest.mark.parametrize("v", [-1, 2**53 + 1, True, False, 1.0, "1", None, [1]])
def test_integer_refuses_the_rest_naming_the_field(v):
    with pytest.raises(_Bad, match=r"^w\.k must be"):
        c.integer({"k": v}, "k", _Bad, "w", lo=0, hi=2**53)


@pytest.mark.parametrize(("lat", "lon"), [(-89.0, 0.0), (89.0, 0.0), (0.0, -180.0), (0.0, 180.0), (47.4, 8.5)])
def test_the_geodetic_origin_takes_the_closed_ranges(lat, lon):
    o = GeoOrigin(lat, lon, 488.0)
    assert (o.lat_deg, o.lon_deg) == (lat, lon)


@pytest.mark.parametrize(("lat", "lon", "name"), [(-89.0001, 0.0, "lat_deg"), (89.0001, 0.0, "lat_deg"),
                                                   (0.0, -180.0001, "lon_deg"), (0.0, 180.0001, "lon_deg"),
                                                   (float("nan"), 0.0, "lat_deg"), (0.0, float("inf"), "lon_deg")])
def test_the_geodetic_origin_refuses_beyond_them(lat, lon, name):
    with pytest.raises(ValueError, match=f"GeoOrigin.{name}"):
        GeoOrigin(lat, lon, 488.0)


def test_fields_of_view_are_their_closed_forms():
    import math

    from protocol.camera import hfov_rad, vfov_rad

    # 2 atan(s / 2f): a sensor side equal to 2 f sees a right angle; equal to f, 2 atan(1/2).
    assert hfov_rad(24.0, 12.0) == pytest.approx(math.pi / 2, rel=1e-15)
    assert vfov_rad(24.0, 12.0) == pytest.approx(math.pi / 2, rel=1e-15)
    assert vfov_rad(6.0, 6.0) == pytest.approx(2 * math.atan(0.5), rel=1e-15)


def test_zoom_percent_is_clamped_to_the_lens_range():
    from protocol.camera import LensRange

    lens = LensRange(2.8, 12.0)
    assert lens.from_percent(0.0) == 2.8 and lens.from_percent(100.0) == 12.0
    assert lens.from_percent(150.0) == 12.0 and lens.from_percent(100.5) == 12.0 and lens.from_percent(-5.0) == 2.8
    assert lens.from_percent(50.0) == pytest.approx(7.4, rel=1e-15)


def test_key_chunks_and_ids():
    from protocol.zenoh_keys import alive_key, chunk, id_from_key

    assert chunk("".join(["*"])) == "*"  # the wildcard
    assert chunk(7) == "7" and chunk("a.b-c_1") == "a.b-c_1"
    for bad in ("a/b", "", "**", True, -1):
        with pytest.raises(ValueError):
            chunk(bad)
    assert id_from_key(alive_key("m", 3)) == "3"
    for bad in ("coverage/m/alive", "coverage/m", "other/m/alive/3", "coverage/m/grid/3"):
        with pytest.raises(ValueError, match="not a coverage key"):
            id_from_key(bad)


def test_px4_custom_mode_round_trips_over_the_whole_uint32():
    from protocol.px4 import decode_custom_mode, encode_custom_mode

    assert decode_custom_mode(0) == (0, 0)  # a HEARTBEAT before any mode is set
    assert decode_custom_mode(0xFFFFFFFF) == (255, 255)
    for main, sub in ((0, 0), (6, 0), (4, 3), (255, 255)):
        assert decode_custom_mode(encode_custom_mode(main, sub)) == (main, sub)
    for bad in (-1, 2**32):
        with pytest.raises(ValueError, match="uint32"):
            decode_custom_mode(bad)
