"""Zoom cameras of all vehicles as arrays: focal length moves toward its target at a bounded rate."""

from __future__ import annotations

import math

import numpy as np

from protocol.camera import LensRange, ZoomType, hfov_rad, sensor_size_mm, vfov_rad

__all__ = ["CameraBank"]


class CameraBank:
    """focal, target: shape=(N,) [mm]; zoom_rate [mm/s]; lens range shared by the team."""

    def __init__(self, focal0: np.ndarray, lens: LensRange, zoom_rate: float, r_mm: float):
        self.lens = lens
        self.zoom_rate = float(zoom_rate)
        self.sensor_w, self.sensor_h = sensor_size_mm(r_mm)
        self.focal = np.clip(np.asarray(focal0, dtype=np.float64), lens.focal_min, lens.focal_max)
        self.target = self.focal.copy()
        self.direction = np.zeros(len(self.focal))  # continuous zoom: -1 out, 0 none, +1 in
        self._still = np.zeros(len(self.focal), dtype=bool)
        self._still.flags.writeable = False

    def command(self, i: int, kind: ZoomType, value: float) -> None:
        """Apply a decoded MAV_CMD_SET_CAMERA_ZOOM to camera i (value already validated as finite)."""
        lens = self.lens
        self.direction[i] = 0.0
        if kind is ZoomType.FOCAL_LENGTH:
            self.target[i] = lens.clamp(value)
        elif kind is ZoomType.RANGE:
            self.target[i] = lens.from_percent(value)
        elif kind is ZoomType.HORIZONTAL_FOV:
            f = self.sensor_w / (2.0 * math.tan(math.radians(min(max(value, 1e-3), 179.0)) / 2.0))
            self.target[i] = lens.clamp(f)
        elif kind is ZoomType.CONTINUOUS:
            self.direction[i] = float(np.sign(value))
            end = lens.focal_max if value > 0 else lens.focal_min
            self.target[i] = end if value != 0 else self.focal[i]
        else:
            raise ValueError(f"zoom type {kind.name} is not supported")

    def step(self, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Move every focal length by at most zoom_rate * dt. Returns (changed, settled) masks: the
        focal length moved in this step / it reached its target in this step (the same two arrays, all
        False, whenever no camera moves: do not modify them)."""
        if self.target.tolist() == self.focal.tolist():  # (cheaper than numpy on a handful of cameras)
            return self._still, self._still
        delta = np.clip(self.target - self.focal, -self.zoom_rate * dt, self.zoom_rate * dt)
        changed = delta != 0.0
        self.focal = self.focal + delta
        settled = changed & (np.abs(self.target - self.focal) < 1e-9)
        self.focal[settled] = self.target[settled]
        self.direction[settled] = 0.0
        return changed, settled

    def percent(self, i: int) -> float:
        return self.lens.to_percent(float(self.focal[i]))

    def hfov_deg(self, i: int) -> float:
        return math.degrees(hfov_rad(self.sensor_w, float(self.focal[i])))

    def vfov_deg(self, i: int) -> float:
        return math.degrees(vfov_rad(self.sensor_h, float(self.focal[i])))
