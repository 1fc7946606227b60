"""The grammar of the simulator's faults, shared by `agent-sim --fault` and `gcs run --sim-fault`.

    FAULT    = WHO ":" WHAT "@" T
    WHO      = SYSID (1..254) | "all"
    WHAT     = "silence" | "remove" | "restore" | "clear" | SETTING ("," SETTING)*
    SETTING  = NAME "=" VALUE
    T        = sim time (agent-sim) or mission time (gcs run) [s], >= 0

`silence`: the vehicle's link goes dead (it flies on and runs its own failsafe); `restore`: a silenced link
comes back; `remove`: the vehicle vanishes (link dead, motion frozen). Settings (each applies from T on to
the vehicle, or to every vehicle with `all`, until set again; `clear` sets every one of them back to its
default, the battery excepted):

    loss=P        packet loss, each direction, P in [0, 100] % ("20%") or [0, 1] (0.2); default 0
    latency=S     one-way delay of every frame, each direction [s], 0..5; default 0
    jitter=S      the delay varies uniformly within latency +- S [s], 0..5 (never below 0); default 0
    noise=M       position estimate noise: std of each axis [m], 0..100
    noise_tau=S   its correlation time [s] (first-order Gauss-Markov), 0..600; default 0: white, drawn every tick
    bias=E/N[/U]  position estimate bias, world east/north/up [m], each within +-1000
    wind=V        mean wind speed [m/s], 0..50
    dir=DEG       where the wind blows from, degrees clockwise from north (meteorological); default 270 (west)
    gust=V        gusts: std of each horizontal wind component about its mean [m/s], 0..50
    gust_tau=S    the gusts' correlation time [s] (first-order Gauss-Markov), 0.1..600; default 2
    battery=P     the battery's remaining charge at T, [0, 100] % or [0, 1]
    drain=R       discharge while armed, % of capacity per minute of sim time, 0..6000; default 0

`parse_fault` returns a `FaultSpec`; `parse_what` the WHAT part alone, as the control port's `fault` op
carries it (`kind`, in the canonical form `FaultSpec.kind` gives). Errors are `FaultSyntaxError` with a
message that names the bad part.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable
from dataclasses import dataclass

__all__ = ["ACTIONS", "ALL", "SETTINGS", "FaultSpec", "FaultSyntaxError", "parse_fault", "parse_what"]

ALL = 0  # WHO "all": every vehicle
ACTIONS = ("silence", "remove", "restore", "clear")


class FaultSyntaxError(ValueError):
    pass


def _fraction(text: str) -> float:
    """'20%' -> 0.2; '0.2' -> 0.2 (a bare number is a fraction: '20' is out of range, not 20 %)."""
    if text.endswith("%"):
        return float(text[:-1]) / 100.0
    return float(text)


def _vector(text: str) -> tuple[float, float, float]:
    parts = [float(x) for x in text.split("/")]
    if len(parts) not in (2, 3):
        raise ValueError("expected E/N or E/N/U")
    return (parts[0], parts[1], parts[2] if len(parts) == 3 else 0.0)


def _drain(text: str) -> float:
    return float(text.removesuffix("%/min").removesuffix("%"))


# name -> (parse, lo, hi, unit): every number is checked finite and within [lo, hi].
SETTINGS: dict[str, tuple[Callable[[str], float | tuple[float, ...]], float, float, str]] = {
    "loss": (_fraction, 0.0, 1.0, ""),
    "latency": (float, 0.0, 5.0, "s"),
    "jitter": (float, 0.0, 5.0, "s"),
    "noise": (float, 0.0, 100.0, "m"),
    "noise_tau": (float, 0.0, 600.0, "s"),
    "bias": (_vector, -1000.0, 1000.0, "m"),
    "wind": (float, 0.0, 50.0, "m/s"),
    "dir": (float, 0.0, 360.0, "deg"),
    "gust": (float, 0.0, 50.0, "m/s"),
    "gust_tau": (float, 0.1, 600.0, "s"),
    "battery": (_fraction, 0.0, 1.0, ""),
    "drain": (_drain, 0.0, 6000.0, "%/min"),
}
_FORMAT = "SYSID:WHAT@T or all:WHAT@T, WHAT = silence, remove, restore, clear or NAME=VALUE[,NAME=VALUE...]"


@dataclass(frozen=True)
class FaultSpec:
    """One fault: `who` (a system id, or ALL), `action` ("silence", "remove", "restore", "clear", or "set"
    with `settings`), at time `at` [s]."""

    who: int
    action: str
    settings: tuple[tuple[str, float | tuple[float, ...]], ...] = ()
    at: float = 0.0

    @property
    def kind(self) -> str:
        """WHAT in canonical form (fractions as numbers, vectors with slashes): parse_what(kind) gives the same
        fault back. What the control port's `fault` op carries."""
        if self.action != "set":
            return self.action
        out = []
        for name, v in self.settings:
            text = "/".join(repr(float(x)) for x in v) if isinstance(v, tuple) else repr(float(v))
            out.append(f"{name}={text}")
        return ",".join(out)

    def as_dict(self) -> dict[str, float | tuple[float, ...]]:
        return dict(self.settings)


def parse_what(text: str) -> tuple[str, tuple[tuple[str, float | tuple[float, ...]], ...]]:
    """WHAT -> (action, settings). Raises FaultSyntaxError naming the bad setting."""
    what = text.strip()
    if what in ACTIONS:
        return what, ()
    if not what:
        raise FaultSyntaxError(f"empty fault; expected {_FORMAT}")
    settings: dict[str, float | tuple[float, ...]] = {}
    for item in what.split(","):
        name, sep, value = item.strip().partition("=")
        name = name.strip().lower()
        if not sep:
            raise FaultSyntaxError(f"{item.strip()!r}: expected silence, remove, restore, clear or NAME=VALUE "
                                   f"(NAME one of {', '.join(SETTINGS)})")
        if name not in SETTINGS:
            raise FaultSyntaxError(f"unknown fault setting {name!r}; known: {', '.join(SETTINGS)}")
        if name in settings:
            raise FaultSyntaxError(f"fault setting {name!r} given twice")
        parse, lo, hi, unit = SETTINGS[name]
        try:
            v = parse(value.strip())
        except ValueError:
            raise FaultSyntaxError(f"{name}={value.strip()!r}: not a number"
                                   + (" (expected E/N or E/N/U, metres)" if name == "bias" else "")) from None
        nums = v if isinstance(v, tuple) else (v,)
        if not all(math.isfinite(x) and lo <= x <= hi for x in nums):
            shown = f"{lo:g}..{hi:g}{(' ' + unit) if unit else ''}"
            if parse is _fraction:
                shown = "0..100 % (or 0..1)"
            raise FaultSyntaxError(f"{name}={value.strip()!r}: must be within {shown}")
        settings[name] = v
    return "set", tuple(settings.items())


def parse_fault(text: str) -> FaultSpec:
    """FAULT (module docstring) -> FaultSpec. Raises FaultSyntaxError."""
    mt = re.fullmatch(r"\s*([^:@\s]+)\s*:(.*)@\s*([^@]*?)\s*", text)
    if not mt:
        raise FaultSyntaxError(f"{text!r}: expected {_FORMAT} (e.g. 2:loss=20%@30, all:wind=2,gust=1@0)")
    who_s, what, at_s = mt.groups()
    if who_s.lower() == "all":
        who = ALL
    elif who_s.isdigit() and 1 <= int(who_s) <= 254:
        who = int(who_s)
    else:
        raise FaultSyntaxError(f"{text!r}: {who_s!r} is neither a system id 1..254 nor 'all'")
    try:
        at = float(at_s)
    except ValueError:
        raise FaultSyntaxError(f"{text!r}: the time {at_s!r} after @ is not a number of seconds") from None
    if not (math.isfinite(at) and at >= 0):
        raise FaultSyntaxError(f"{text!r}: the time must be >= 0 s")
    try:
        action, settings = parse_what(what)
    except FaultSyntaxError as e:
        raise FaultSyntaxError(f"{text!r}: {e}") from None
    if action in ("silence", "remove") and who == ALL:
        raise FaultSyntaxError(f"{text!r}: {action} takes one vehicle's system id, not all")
    return FaultSpec(who, action, settings, at)
