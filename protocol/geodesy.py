"""World ENU metres <-> geodetic (lat, lon, alt) about an origin, for GLOBAL_POSITION_INT and HOME_POSITION.

A local tangent plane with the equirectangular approximation, as PX4's own `map_projection` uses for
short ranges: good to centimetres within a few kilometres of the origin, which is the scale of a
coverage mission. The two functions are exact inverses of each other (up to float rounding).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["EARTH_RADIUS_M", "GeoOrigin", "enu_to_geodetic", "geodetic_to_enu"]

EARTH_RADIUS_M = 6371000.0


@dataclass(frozen=True)
class GeoOrigin:
    """Where world (0, 0, 0) is: latitude and longitude [deg, WGS84], altitude [m above mean sea level].

    The default is PX4 SITL's default home (Zurich), so tools that expect it see familiar numbers.
    """

    lat_deg: float = 47.397742
    lon_deg: float = 8.545594
    alt_m: float = 488.0

    def __post_init__(self) -> None:
        for name in ("lat_deg", "lon_deg", "alt_m"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"GeoOrigin.{name} must be finite, got {getattr(self, name)!r}")
        if not -89.0 <= self.lat_deg <= 89.0:
            raise ValueError(f"GeoOrigin.lat_deg must be within [-89, 89], got {self.lat_deg}")
        if not -180.0 <= self.lon_deg <= 180.0:
            raise ValueError(f"GeoOrigin.lon_deg must be within [-180, 180], got {self.lon_deg}")


def enu_to_geodetic(enu: ArrayLike, origin: GeoOrigin) -> NDArray[np.float64]:
    """World ENU `shape=(..., 3) [m]` -> `shape=(..., 3)` (lat [deg], lon [deg], alt [m AMSL])."""
    p = np.asarray(enu, dtype=np.float64)
    if p.shape[-1:] != (3,):
        raise ValueError(f"expected shape=(..., 3), got shape={p.shape}")
    lat0 = math.radians(origin.lat_deg)
    out = np.empty_like(p)
    out[..., 0] = origin.lat_deg + np.degrees(p[..., 1] / EARTH_RADIUS_M)
    out[..., 1] = origin.lon_deg + np.degrees(p[..., 0] / (EARTH_RADIUS_M * math.cos(lat0)))
    out[..., 2] = origin.alt_m + p[..., 2]
    return out


def geodetic_to_enu(lla: ArrayLike, origin: GeoOrigin) -> NDArray[np.float64]:
    """`shape=(..., 3)` (lat [deg], lon [deg], alt [m AMSL]) -> world ENU `shape=(..., 3) [m]`."""
    g = np.asarray(lla, dtype=np.float64)
    if g.shape[-1:] != (3,):
        raise ValueError(f"expected shape=(..., 3), got shape={g.shape}")
    lat0 = math.radians(origin.lat_deg)
    out = np.empty_like(g)
    out[..., 0] = np.radians(g[..., 1] - origin.lon_deg) * EARTH_RADIUS_M * math.cos(lat0)
    out[..., 1] = np.radians(g[..., 0] - origin.lat_deg) * EARTH_RADIUS_M
    out[..., 2] = g[..., 2] - origin.alt_m
    return out
