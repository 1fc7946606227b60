"""The run's clock: real time (PX4 SITL, real vehicles, agent-sim in real time or sped up) or the
simulator's lockstep time (agent-sim `--lockstep`, stepped by the supervisor over the control port).

Both give `now()` [s] on the mission clock and `wait(dt)`: sleep dt in real time, or advance the
simulator by dt in lockstep. Code that polls links calls `wait` between polls and runs unchanged on both.

`begin_until(t)` starts the advance to t without waiting for it (lockstep: the `step` request goes out
now, its reply is read by the next `wait`, `wait_until` or `finish`; real time: nothing to do), so that
the supervisor's own work that does not need the vehicles' next telemetry (the step's cost, holes and
log line) runs while the simulator computes. `now()` stays at the time before the advance until then,
as if the work had been done before the request.

With `--sim` each `wait` first asks the simulator child whether it is still there (`watch`, e.g.
`SimChild.check`, which raises `SimulatorDied`): every waiting loop of the run (connect, arm, take-off,
approach, the mission's steps, landing) notices a dead simulator at its next wait, in real time and in
lockstep, instead of waiting out its timeouts against vehicles that are gone. In lockstep a step that
fails (the control port refuses or does not answer) is `SimulatorDied` too.
"""

from __future__ import annotations

import time
from collections.abc import Callable

from protocol.simctl import PendingRequest, SimControlClient, SimControlError

from .simchild import SimulatorDied

Watch = Callable[..., None]  # watch(grace=0.0): raises SimulatorDied if the simulator is gone


class RealClock:
    """Wall time (monotonic), scaled by `speed_up` when the simulator runs faster than real time."""

    lockstep = False

    def __init__(self, speed_up: float = 1.0, watch: Watch | None = None):
        self.speed_up = float(speed_up)
        self.watch = watch
        self._t0 = time.monotonic()

    def now(self) -> float:
        return (time.monotonic() - self._t0) * self.speed_up

    def wait(self, dt: float) -> None:
        if self.watch is not None:
            self.watch()
        if dt > 0:
            time.sleep(dt / self.speed_up)

    def wait_until(self, t: float) -> None:
        self.wait(t - self.now())

    def begin_until(self, t: float) -> None:
        """Real time passes by itself: nothing to start."""

    def finish(self) -> None:
        """Nothing is pending in real time."""


class LockstepClock:
    """The simulator's time, advanced only by `wait` (control-port `step` requests)."""

    lockstep = True

    def __init__(self, control: SimControlClient, watch: Watch | None = None):
        self.control = control
        self.watch = watch
        self._t = 0.0
        self._pending: PendingRequest | None = None
        self._t = float(self._request(control.ping)["t"])

    def _request(self, call, *args, **kwargs):
        if self.watch is not None:
            self.watch()
        try:
            return call(*args, **kwargs)
        except SimControlError as exc:
            if self.watch is not None:
                self.watch(grace=1.0)  # it exited: say how (SimulatorDied)
            raise SimulatorDied(f"the simulator does not answer on its control port at t = {self._t:.2f} s "
                                f"({exc})") from None

    def now(self) -> float:
        return self._t

    def wait(self, dt: float) -> None:
        self.finish()
        if dt > 1e-9:
            self._t = float(self._request(self.control.step, dt))

    def wait_until(self, t: float) -> None:
        self.finish()
        if t - self._t > 1e-9:
            self.wait(t - self._t)

    def begin_until(self, t: float) -> None:
        """Send the `step` request that advances the simulator to t; its reply is read by the next `wait`,
        `wait_until` or `finish` (until then `now()` is the time before it)."""
        self.finish()
        if t - self._t > 1e-9:
            self._pending = self._request(self.control.send, "step", dt=float(t - self._t))

    def finish(self) -> None:
        """Wait for the reply of the step `begin_until` sent, if any."""
        pending, self._pending = self._pending, None
        if pending is not None:
            self._t = float(self._request(pending.reply)["t"])
