"""The run's clock: real time (PX4 SITL, real vehicles, agent-sim in real time or sped up) or the
simulator's lockstep time (agent-sim `--lockstep`, stepped by the supervisor over the control port).

Both give `now()` [s] on the mission clock and `wait(dt)`: sleep dt in real time, or advance the
simulator by dt in lockstep. Code that polls links calls `wait` between polls and runs unchanged on both.
"""

from __future__ import annotations

import time

from protocol.simctl import SimControlClient


class RealClock:
    """Wall time (monotonic), scaled by `speed_up` when the simulator runs faster than real time."""

    lockstep = False

    def __init__(self, speed_up: float = 1.0):
        self.speed_up = float(speed_up)
        self._t0 = time.monotonic()

    def now(self) -> float:
        return (time.monotonic() - self._t0) * self.speed_up

    def wait(self, dt: float) -> None:
        if dt > 0:
            time.sleep(dt / self.speed_up)

    def wait_until(self, t: float) -> None:
        self.wait(t - self.now())


class LockstepClock:
    """The simulator's time, advanced only by `wait` (control-port `step` requests)."""

    lockstep = True

    def __init__(self, control: SimControlClient):
        self.control = control
        self._t = float(control.ping()["t"])

    def now(self) -> float:
        return self._t

    def wait(self, dt: float) -> None:
        if dt > 1e-9:
            self._t = float(self.control.step(dt))

    def wait_until(self, t: float) -> None:
        if t - self._t > 1e-9:
            self.wait(t - self._t)
