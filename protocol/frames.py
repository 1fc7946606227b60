"""World frame (ENU) <-> MAVLink local frame (NED), for positions and velocities alike.

World: x east, y north, z up, metres (the paper's frame). MAVLink LOCAL_NED: x north, y east, z down.
The map swaps the first two axes and negates the third, so it is its own inverse; two names keep call
sites readable. Every function works on one vector `shape=(3,)` or on a stack `shape=(..., 3)`.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = ["enu_to_ned", "ned_to_enu", "yaw_enu_to_ned", "yaw_ned_to_enu"]


def _swap(v: ArrayLike) -> NDArray[np.float64]:
    a = np.asarray(v, dtype=np.float64)
    if a.shape[-1:] != (3,):
        raise ValueError(f"expected a vector of 3 components or a stack shape=(..., 3), got shape={a.shape}")
    out = np.empty_like(a)
    out[..., 0] = a[..., 1]
    out[..., 1] = a[..., 0]
    out[..., 2] = -a[..., 2]
    return out


def enu_to_ned(v: ArrayLike) -> NDArray[np.float64]:
    """World ENU -> NED. `v: shape=(..., 3) [m] or [m/s]`, (east, north, up) -> (north, east, down)."""
    return _swap(v)


def ned_to_enu(v: ArrayLike) -> NDArray[np.float64]:
    """NED -> world ENU. `v: shape=(..., 3) [m] or [m/s]`, (north, east, down) -> (east, north, up)."""
    return _swap(v)


def _wrap(a: ArrayLike) -> NDArray[np.float64]:
    """Wrap an angle or array of angles to [-pi, pi)."""
    out: NDArray[np.float64] = (np.asarray(a, dtype=np.float64) + math.pi) % (2.0 * math.pi) - math.pi
    return out


def yaw_enu_to_ned(yaw: ArrayLike) -> NDArray[np.float64]:
    """Heading in ENU (rad, from east, counter-clockwise) -> NED yaw (rad, from north, clockwise), wrapped."""
    return _wrap(math.pi / 2.0 - np.asarray(yaw, dtype=np.float64))


def yaw_ned_to_enu(yaw: ArrayLike) -> NDArray[np.float64]:
    """NED yaw (rad, from north, clockwise) -> ENU heading (rad, from east, counter-clockwise), wrapped."""
    return _wrap(math.pi / 2.0 - np.asarray(yaw, dtype=np.float64))
