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
