"""Zoom camera mapping: MAV_CMD_SET_CAMERA_ZOOM (531) encoding, sensor size, field of view.

The lens is described by its focal length range [focal_min, focal_max] in mm. Zoom 'range' percent
is linear in focal length: 0 % = focal_min, 100 % = focal_max (CAMERA_SETTINGS.zoomLevel uses the same).
The sensing model's image-plane radius r (mm) is the sensor's half diagonal; the sensor is 4:3.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

__all__ = ["LensRange", "ZoomType", "decode_zoom", "encode_zoom", "hfov_rad", "sensor_size_mm", "vfov_rad"]


class ZoomType(enum.IntEnum):
    """CAMERA_ZOOM_TYPE, param1 of MAV_CMD_SET_CAMERA_ZOOM."""

    STEP = 0
    CONTINUOUS = 1  # param2: -1 zoom out, 0 stop, +1 zoom in
    RANGE = 2  # param2: percent of the focal length range, 0..100
    FOCAL_LENGTH = 3  # param2: focal length [mm]
    HORIZONTAL_FOV = 4  # param2: horizontal field of view [deg]


def sensor_size_mm(r_mm: float) -> tuple[float, float]:
    """Image-plane radius r [mm] (half diagonal) -> (width, height) [mm] of a 4:3 sensor: (1.6 r, 1.2 r)."""
    if not (math.isfinite(r_mm) and r_mm > 0):
        raise ValueError(f"r must be a finite positive length in mm, got {r_mm!r}")
    # Diagonal 2r split 4:3:5 -> width 2r*4/5, height 2r*3/5.
    return 1.6 * r_mm, 1.2 * r_mm


def hfov_rad(sensor_width_mm: float, focal_mm: float) -> float:
    """Horizontal field of view [rad] = 2 atan(w / 2f)."""
    return 2.0 * math.atan(sensor_width_mm / (2.0 * focal_mm))


def vfov_rad(sensor_height_mm: float, focal_mm: float) -> float:
    """Vertical field of view [rad] = 2 atan(h / 2f)."""
    return 2.0 * math.atan(sensor_height_mm / (2.0 * focal_mm))


@dataclass(frozen=True)
class LensRange:
    """Focal length range [mm] of a zoom lens, focal_min < focal_max, both finite and positive."""

    focal_min: float
    focal_max: float

    def __post_init__(self) -> None:
        if not (math.isfinite(self.focal_min) and math.isfinite(self.focal_max)):
            raise ValueError(f"focal_min and focal_max must be finite, got {self.focal_min}, "
                             f"{self.focal_max}")
        if not 0 < self.focal_min < self.focal_max:
            raise ValueError(f"need 0 < focal_min < focal_max, got focal_min={self.focal_min}, "
                             f"focal_max={self.focal_max}")

    def clamp(self, focal_mm: float) -> float:
        return min(max(focal_mm, self.focal_min), self.focal_max)

    def to_percent(self, focal_mm: float) -> float:
        """Focal length [mm] -> zoom level [%] (0 at focal_min, 100 at focal_max)."""
        return 100.0 * (focal_mm - self.focal_min) / (self.focal_max - self.focal_min)

    def from_percent(self, percent: float) -> float:
        """Zoom level [%] -> focal length [mm]; the percentage is clamped to 0..100."""
        p = min(max(percent, 0.0), 100.0)
        return self.focal_min + p / 100.0 * (self.focal_max - self.focal_min)


def encode_zoom(kind: ZoomType, value: float) -> tuple[float, float]:
    """(zoom type, value) -> (param1, param2) of MAV_CMD_SET_CAMERA_ZOOM. Rejects non-finite values."""
    if not math.isfinite(value):
        raise ValueError(f"zoom value must be finite, got {value!r}")
    kind = ZoomType(kind)
    if kind is ZoomType.CONTINUOUS and value not in (-1.0, 0.0, 1.0):
        raise ValueError(f"continuous zoom takes -1, 0 or 1, got {value}")
    if kind is ZoomType.RANGE and not 0.0 <= value <= 100.0:
        raise ValueError(f"range zoom takes 0..100 percent, got {value}")
    if kind in (ZoomType.FOCAL_LENGTH, ZoomType.HORIZONTAL_FOV) and value <= 0:
        raise ValueError(f"{kind.name.lower()} zoom takes a positive value, got {value}")
    return float(kind), float(value)


def decode_zoom(param1: float, param2: float) -> tuple[ZoomType, float]:
    """(param1, param2) of MAV_CMD_SET_CAMERA_ZOOM -> (zoom type, value). Raises ValueError if malformed."""
    if not (math.isfinite(param1) and math.isfinite(param2)):
        raise ValueError(f"zoom parameters must be finite, got param1={param1!r}, param2={param2!r}")
    if param1 != int(param1):
        raise ValueError(f"zoom type must be an integer, got {param1}")
    try:
        kind = ZoomType(int(param1))
    except ValueError:
        raise ValueError(f"unknown zoom type {int(param1)}") from None
    encode_zoom(kind, param2)  # same validation both ways
    return kind, float(param2)
