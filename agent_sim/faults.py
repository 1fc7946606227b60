"""Realistic faults, per vehicle and from a time on, in sim time: the link's packet loss, latency and jitter,
the position estimate's noise and bias, wind with gusts, and the battery with PX4's low-battery failsafe.

The grammar (`2:loss=20%@30`, `all:wind=2,gust=1@0`) is protocol.simfaults'; `Impairments.apply` takes its
settings. Everything random is drawn from numpy generators seeded with (seed, stream[, sysid]), each stream
its own generator, so a lockstep run given the same input repeats bit for bit, and one vehicle's link
traffic cannot shift another's draws or the noise and the gusts.

- Link (`LinkFaults`, on each UDP link): every frame the vehicle sends, and every datagram it receives, is
  lost with probability `loss`; the rest are delayed by latency + jitter * u, u uniform in [-1, 1] (never
  below 0), but kept in order: a frame waits at least until the one before it is due (a radio link does not
  reorder, and a signed MAVLink stream would drop an overtaken frame as a replay), so the delay lies within
  latency +- jitter and is sometimes a little longer than the draw. A frame is sent, and a datagram handled,
  at the first tick at or after its due time (in lockstep: sent with the step's other frames, at the end of
  the step).
- Position estimate (`Impairments.err`, shape=(N, 3) world ENU [m]): bias + e, e of standard deviation
  `noise` per axis: white (n standard normal drawn every tick for the whole fleet), or with `noise_tau` > 0 a
  first-order Gauss-Markov process of that correlation time (as a GPS error wanders), stepped exactly as the
  gusts below. What the vehicle reports (LOCAL_POSITION_NED, GLOBAL_POSITION_INT,
  GPS_RAW_INT, CAMERA_FOV_STATUS) is truth + err; the vehicle itself flies on truth (its hold and landing
  control do not see the error).
- Wind (`Impairments.wind_enu`, shape=(N, 3) [m/s]): the mean, `wind` from `dir` (meteorological), plus
  gusts, each horizontal component a first-order Gauss-Markov process of standard deviation `gust` and
  correlation time `gust_tau` (exact discretisation: g <- a g + gust sqrt(1 - a^2) n, a = exp(-dt/tau),
  started from its stationary law). It acts as linear drag on the airframe, a = WIND_DRAG (w - v)
  (dynamics), which the simulator's velocity loop (no integrator) resists: in a steady wind a hovering
  vehicle holds WIND_DRAG * SIM_VEL_TAU * w / KP_POS metres downwind of its hold point.
- Battery (`Impairments.battery`, fraction of capacity): drains at `drain` while armed; PX4's warning levels
  by BAT_LOW_THR, BAT_CRIT_THR, BAT_EMERGEN_THR (remaining below each), each reached once per flight and
  acted on as PX4's commander (failsafe.cpp, fromBatteryWarningActParam) does by COM_LOW_BAT_ACT: low: a
  warning; critical: 0 warning, 1 Return, 2 Land, 3 Return; emergency: 0 warning, 1 Return, 2 and 3 Land.
  Reported in SYS_STATUS (battery_remaining, voltage) and BATTERY_STATUS (charge_state).
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable

import numpy as np

from protocol.mavlink import MAV_SEVERITY_CRITICAL, MAV_SEVERITY_WARNING
from protocol.px4 import Px4Mode

__all__ = ["BATTERY_LEVELS", "WIND_DRAG", "Impairments", "LinkFaults", "battery_failsafe"]

MAV_SEVERITY_EMERGENCY = 0
WIND_DRAG = 0.5  # [1/s] linear drag of the airframe: acceleration per m/s of air speed
DEFAULT_DIR = 270.0  # [deg] the wind blows from the west (toward +x, east)
DEFAULT_GUST_TAU = 2.0  # [s]
CELLS, V_EMPTY, V_CHARGED = 4, 3.6, 4.05  # the reported pack: PX4's BAT1_V_EMPTY, BAT1_V_CHARGED defaults, 4S
# Streams of random numbers: (seed, stream) for the fleet's, (seed, stream, sysid) for a link's.
NOISE_STREAM, GUST_STREAM, LINK_OUT_STREAM, LINK_IN_STREAM = 1, 2, 3, 4
NONE, LOW, CRITICAL, EMERGENCY = 0, 1, 2, 3  # PX4's battery_status warning levels
BATTERY_LEVELS = ("ok", "low", "critical", "emergency")
LINK_KEYS = ("loss", "latency", "jitter")
UNIFORM_BLOCK = 2048  # uniforms drawn at once for a link direction (an even number: two per frame)


def _rng(*key: int) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(list(key))))


class LinkFaults:
    """One vehicle link's loss and delay, in each direction. `out(buf)`: None (lost, or queued for later) or
    the frame to send now; `due_out(t)`: the queued frames due by t. The same for datagrams in."""

    def __init__(self, seed: int, sysid: int, clock: Callable[[], float]):
        self.loss = self.latency = self.jitter = 0.0
        self.clock = clock
        self._rng = {"out": _rng(seed, LINK_OUT_STREAM, sysid), "in": _rng(seed, LINK_IN_STREAM, sysid)}
        self._q: dict[str, list] = {"out": [], "in": []}
        self._seq = 0
        self._u: dict[str, list[float]] = {"out": [], "in": []}
        self._k = {"out": 0, "in": 0}
        self._last = {"out": -math.inf, "in": -math.inf}  # the latest due time given, each way
        self.lost = {"out": 0, "in": 0}
        self.delayed = {"out": 0, "in": 0}

    @property
    def active(self) -> bool:
        return self.loss > 0 or self.latency > 0 or self.jitter > 0 or bool(self._q["out"]) or bool(self._q["in"])

    def _decide(self, way: str, item: object) -> bool:
        """True: pass `item` on now; False: lost or queued (it comes back from `due`)."""
        u = self._uniforms(way)  # two numbers for every frame whatever the settings: streams stay aligned
        if u[0] < self.loss:
            self.lost[way] += 1
            return False
        now = self.clock()
        # In order: a frame never overtakes an earlier one (as on a radio link; and a signed stream would
        # reject an overtaken frame as a replay), so its due time is at least the previous one's.
        due = max(now + max(self.latency + self.jitter * (2.0 * u[1] - 1.0), 0.0), self._last[way])
        self._last[way] = due
        q = self._q[way]
        if due <= now and not q:
            return True
        self._seq += 1
        heapq.heappush(q, (due, self._seq, item))
        self.delayed[way] += 1
        return False

    def _uniforms(self, way: str) -> tuple[float, float]:
        """The next two uniforms of the direction's stream (drawn UNIFORM_BLOCK at a time: one numpy call per
        thousand frames; the same numbers as drawn one by one)."""
        k = self._k[way]
        block = self._u[way]
        if k + 2 > len(block):
            block = self._u[way] = self._rng[way].random(UNIFORM_BLOCK).tolist()
            k = 0
        self._k[way] = k + 2
        return block[k], block[k + 1]

    def out(self, buf: bytes) -> bool:
        return self._decide("out", buf)

    def inbound(self, datagram: tuple[bytes, tuple[str, int]]) -> bool:
        return self._decide("in", datagram)

    def due(self, way: str, t: float) -> list:
        q = self._q[way]
        got = []
        while q and q[0][0] <= t + 1e-9:
            got.append(heapq.heappop(q)[2])
        return got

    def pending(self, way: str, t: float) -> bool:
        q = self._q[way]
        return bool(q) and q[0][0] <= t + 1e-9

    def drop_queued(self) -> None:
        """The link went dead (silence): what was on its way is gone."""
        for q in self._q.values():
            q.clear()

    def stats(self) -> dict:
        return {"loss": self.loss, "latency": self.latency, "jitter": self.jitter, "lost_out": self.lost["out"],
                "lost_in": self.lost["in"], "delayed_out": self.delayed["out"], "delayed_in": self.delayed["in"],
                "queued": len(self._q["out"]) + len(self._q["in"])}


class Impairments:
    """The fleet's estimate error, wind and battery, arrays over the vehicles (shapes in the module docstring)."""

    def __init__(self, n: int, seed: int = 0):
        self.n = n
        self.seed = seed
        self.noise = np.zeros(n)  # [m] std per axis
        self.noise_tau = np.zeros(n)  # [s] correlation time; 0: white
        self._noise_state = np.zeros((n, 3))
        self.bias = np.zeros((n, 3))  # [m] world ENU
        self.err = np.zeros((n, 3))  # [m] this tick's estimate error
        self.wind = np.zeros(n)  # [m/s] mean speed
        self.wind_dir = np.full(n, DEFAULT_DIR)  # [deg] from, clockwise from north
        self.gust = np.zeros(n)  # [m/s] std per horizontal component
        self.gust_tau = np.full(n, DEFAULT_GUST_TAU)  # [s]
        self._gust_state = np.zeros((n, 2))
        self.wind_enu = np.zeros((n, 3))  # [m/s] this tick's wind
        self.battery = np.ones(n)  # remaining, fraction of capacity
        self.drain = np.zeros(n)  # [fraction / s] while armed
        self.level = np.zeros(n, dtype=np.int8)  # PX4's warning level reached this flight
        self._noise_rng = _rng(seed, NOISE_STREAM)
        self._gust_rng = _rng(seed, GUST_STREAM)
        self.any_noise = self.any_wind = self.any_battery = False
        self._coeffs_dt = -1.0

    def apply(self, idx: list[int], settings: dict) -> None:
        """Set `settings` (protocol.simfaults names) for the vehicles `idx` (0-based)."""
        for name, v in settings.items():
            if name == "noise":
                self.noise[idx] = v
                self._noise_state[idx] = v * self._noise_rng.standard_normal((len(idx), 3))  # stationary at once
            elif name == "noise_tau":
                self.noise_tau[idx] = v
            elif name == "bias":
                self.bias[idx] = v
            elif name == "wind":
                self.wind[idx] = v
            elif name == "dir":
                self.wind_dir[idx] = v
            elif name == "gust":
                self.gust[idx] = v
                # from the stationary law at once, so that the gusts' statistics hold from T on
                self._gust_state[idx] = v * self._gust_rng.standard_normal((len(idx), 2))
            elif name == "gust_tau":
                self.gust_tau[idx] = v
            elif name == "battery":
                self.battery[idx] = v
            elif name == "drain":
                self.drain[idx] = v / 100.0 / 60.0
        self._update_flags()
        self.err[idx] = self.bias[idx] + self._noise_state[idx]
        self._mean_wind()

    def clear(self, idx: list[int]) -> None:
        """Every setting but the battery back to its default."""
        self.noise[idx] = 0.0
        self.noise_tau[idx] = 0.0
        self._noise_state[idx] = 0.0
        self.bias[idx] = 0.0
        self.err[idx] = 0.0
        self.wind[idx] = 0.0
        self.wind_dir[idx] = DEFAULT_DIR
        self.gust[idx] = 0.0
        self.gust_tau[idx] = DEFAULT_GUST_TAU
        self._gust_state[idx] = 0.0
        self._update_flags()
        self._mean_wind()

    def _coeffs(self, dt: float) -> None:
        """The Gauss-Markov steps' coefficients for tick dt, shape=(N, 1): a = exp(-dt / tau), s = std sqrt(1 - a^2)
        (a = 0 where noise_tau is 0: white noise)."""
        a = np.exp(-dt / np.maximum(self.noise_tau, 1e-300))
        self._noise_a, self._noise_s = a[:, None], (self.noise * np.sqrt(1.0 - a * a))[:, None]
        a = np.exp(-dt / self.gust_tau)
        self._gust_a, self._gust_s = a[:, None], (self.gust * np.sqrt(1.0 - a * a))[:, None]
        self._gusty = bool((self.gust > 0).any())
        self._coeffs_dt = dt

    def _update_flags(self) -> None:
        self._coeffs_dt = -1.0  # the settings changed: recompute the coefficients at the next tick
        self.any_noise = bool((self.noise > 0).any() or (self.bias != 0).any())
        self.any_wind = bool((self.wind > 0).any() or (self.gust > 0).any())
        self.any_battery = bool((self.drain > 0).any() or (self.battery < 1).any())

    def _mean_wind(self) -> None:
        th = np.radians(self.wind_dir)
        # blowing from th (clockwise from north) means toward th + 180 deg: east -V sin th, north -V cos th
        self.wind_enu[:, 0] = -self.wind * np.sin(th) + self._gust_state[:, 0]
        self.wind_enu[:, 1] = -self.wind * np.cos(th) + self._gust_state[:, 1]

    def tick(self, dt: float, armed: np.ndarray) -> None:
        """Advance by one tick dt [s]: new estimate noise, the gusts, the battery's drain (armed vehicles)."""
        if self._coeffs_dt != dt:
            self._coeffs(dt)
        if self.any_noise:
            # white where noise_tau is 0 (a = 0), Gauss-Markov elsewhere: e <- a e + noise sqrt(1 - a^2) n
            self._noise_state = self._noise_a * self._noise_state + self._noise_s * self._noise_rng.standard_normal(
                (self.n, 3))
            self.err = self.bias + self._noise_state
        if self.any_wind:
            if self._gusty:
                self._gust_state = self._gust_a * self._gust_state + self._gust_s * self._gust_rng.standard_normal(
                    (self.n, 2))
            self._mean_wind()
        if self.any_battery:
            self.battery = np.where(armed, np.maximum(self.battery - self.drain * dt, 0.0), self.battery)

    def voltage(self, i: int) -> float:
        """[V] the pack's voltage at its remaining charge (linear between PX4's empty and charged cells)."""
        return CELLS * (V_EMPTY + float(self.battery[i]) * (V_CHARGED - V_EMPTY))

    def truth(self, i: int) -> dict:
        return {"wind": self.wind_enu[i].tolist(), "position_error": self.err[i].tolist(),
                "battery": float(self.battery[i]), "battery_level": BATTERY_LEVELS[int(self.level[i])]}


# COM_LOW_BAT_ACT -> the mode at (critical, emergency); None = a warning only (PX4 failsafe.cpp).
_ACTIONS = {0: (None, None), 1: (Px4Mode.AUTO_RTL, Px4Mode.AUTO_RTL), 2: (Px4Mode.AUTO_LAND, Px4Mode.AUTO_LAND),
            3: (Px4Mode.AUTO_RTL, Px4Mode.AUTO_LAND)}
_TEXTS = {LOW: (MAV_SEVERITY_WARNING, "Low battery level"),
          CRITICAL: (MAV_SEVERITY_CRITICAL, "Critical battery level"),
          EMERGENCY: (MAV_SEVERITY_EMERGENCY, "Emergency battery level")}


def battery_failsafe(imp: Impairments, params, armed: np.ndarray, landed: np.ndarray, mode_of, t: float
                     ) -> list[tuple[int, Px4Mode | None, int, str]]:
    """The warning levels newly reached this tick and what PX4 does about them: (vehicle, mode to switch
    to or None, severity, text) for each. A level is reached once per flight (the level is kept until the
    vehicle disarms, as PX4 does not clear a battery failsafe); Land is never turned into Return."""
    rem = imp.battery
    level = np.where(rem < params["BAT_EMERGEN_THR"], EMERGENCY,
                     np.where(rem < params["BAT_CRIT_THR"], CRITICAL,
                              np.where(rem < params["BAT_LOW_THR"], LOW, NONE))).astype(np.int8)
    level = np.where(armed, np.maximum(level, imp.level), level)
    new = level > imp.level
    imp.level = level
    out: list[tuple[int, Px4Mode | None, int, str]] = []
    for i in np.flatnonzero(new).tolist():
        lv = int(level[i])
        act = int(params["COM_LOW_BAT_ACT"][i])
        mode = None
        if lv >= CRITICAL and armed[i] and not landed[i]:
            mode = _ACTIONS.get(act, (None, None))[lv - CRITICAL]
            current = mode_of(i)
            if mode is not None and (current is mode or current is Px4Mode.AUTO_LAND):
                mode = None
        sev, text = _TEXTS[lv]
        pct = math.floor(float(rem[i]) * 100.0 + 0.5)
        what = {LOW: "", CRITICAL: ", Return advised" if mode is None and act == 0 else "",
                EMERGENCY: ", land now" if mode is None and act == 0 else ""}[lv]
        out.append((i, mode, sev, f"{text}: {pct}% remaining{what}"))
    return out
