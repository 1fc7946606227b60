"""PX4 flight modes as they travel in HEARTBEAT.custom_mode: `main << 16 | sub << 24`.

Values from PX4's `px4_custom_mode.h` (main modes MANUAL 1, ALTCTL 2, POSCTL 3, AUTO 4, OFFBOARD 6;
AUTO sub modes TAKEOFF 2, LOITER 3, RTL 5, LAND 6). MAV_CMD_DO_SET_MODE (176) carries the same pair as
param2 = main, param3 = sub, with param1 = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.
"""

from __future__ import annotations

import enum

__all__ = ["MAV_MODE_FLAG_CUSTOM_MODE_ENABLED", "MAV_MODE_FLAG_SAFETY_ARMED", "Px4Mode",
           "decode_custom_mode", "encode_custom_mode", "set_mode_params"]

MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_SAFETY_ARMED = 128


def encode_custom_mode(main: int, sub: int = 0) -> int:
    """PX4 (main, sub) -> the 32-bit custom_mode of HEARTBEAT."""
    if not (0 <= main <= 255 and 0 <= sub <= 255):
        raise ValueError(f"PX4 main and sub modes are bytes, got main={main}, sub={sub}")
    return (main << 16) | (sub << 24)


def decode_custom_mode(custom_mode: int) -> tuple[int, int]:
    """HEARTBEAT custom_mode -> PX4 (main, sub)."""
    if not 0 <= custom_mode <= 0xFFFFFFFF:
        raise ValueError(f"custom_mode is a uint32, got {custom_mode}")
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


class Px4Mode(enum.Enum):
    """The PX4 modes the project uses; value = (main, sub). `Px4Mode.OFFBOARD.custom_mode == 6 << 16`."""

    MANUAL = (1, 0)
    ALTCTL = (2, 0)
    POSCTL = (3, 0)
    AUTO_TAKEOFF = (4, 2)
    AUTO_LOITER = (4, 3)
    AUTO_RTL = (4, 5)
    AUTO_LAND = (4, 6)
    OFFBOARD = (6, 0)

    @property
    def main(self) -> int:
        return self.value[0]

    @property
    def sub(self) -> int:
        return self.value[1]

    @property
    def custom_mode(self) -> int:
        return encode_custom_mode(*self.value)

    @property
    def label(self) -> str:
        """PX4's own spelling, e.g. 'AUTO.LOITER'."""
        return self.name.replace("AUTO_", "AUTO.")

    @classmethod
    def from_main_sub(cls, main: int, sub: int = 0) -> Px4Mode:
        """(main, sub) -> mode; sub is ignored outside AUTO (PX4 sends 0 there). Raises ValueError."""
        key = (int(main), int(sub) if int(main) == 4 else 0)
        for mode in cls:
            if mode.value == key:
                return mode
        raise ValueError(f"no PX4 mode with main={main}, sub={sub} in Px4Mode")

    @classmethod
    def from_custom_mode(cls, custom_mode: int) -> Px4Mode:
        """HEARTBEAT custom_mode -> mode. Raises ValueError for a mode outside this enum."""
        return cls.from_main_sub(*decode_custom_mode(custom_mode))


def set_mode_params(mode: Px4Mode) -> tuple[int, int, int]:
    """MAV_CMD_DO_SET_MODE param1..3 that switch PX4 to `mode`: (custom mode enabled, main, sub)."""
    return MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode.main, mode.sub
