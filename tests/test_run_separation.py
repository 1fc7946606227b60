"""Separation (issue 18): whatever a controller commands, no two vehicles come closer than `[vehicles]
separation` (1.0 m by default), and a vehicle that tries is held and the run says so.

A real `gcs run --sim --external-agents` (agent-sim child, lockstep and real time, signed), with this test playing the
controllers on the zenoh bus with their credentials (tests/test_run_hostile.py's `fly_external`): agents
0, 2, 3 hover (u = 0), agent 1's "controller" is an impostor that commands agent 1 straight at agent 2's
published position at the speed limit, every step. On main before issue 18 agent 1 came within 0.004 m
of agent 2 (the envelope did not look at other vehicles; `[limits] min_separation` is the QP's and
defaults to off) and the run said "mission complete", exit 0.

What must hold, from the tlog (every vehicle's GLOBAL_POSITION_INT, time-aligned in arrival order, while
armed and not taking off or landing): no two vehicles closer than the separation distance; a
`separation_hold` event names agents 1 and 2 and their distance; agent 1 is marked inactive for
"separation" and held, the others are not; the exit status is 1 and the closing table agrees. The test
prints one `SEPARATION {...}` line with the figures.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from protocol.geodesy import geodetic_to_enu
from tests.test_run_hostile import (
    ORIGIN,
    SPEED,
    TAKEOFF_OR_LAND,
    Z_MIN,
    assert_truthful_end,
    fly_external,
    table_row,
)

SEPARATION = 1.0  # [vehicles] separation, the default


def _min_distance(tlog) -> tuple[float, tuple[int, int]]:
    """The least 3-D distance [m] between two airborne vehicles over the tlog, each at its newest
    GLOBAL_POSITION_INT (world frame) when another's arrives, and the pair."""
    from pymavlink import mavutil

    mlog = mavutil.mavlink_connection(str(tlog), dialect="common")
    pos: dict[int, np.ndarray] = {}
    ok: dict[int, bool] = {}
    up: dict[int, bool] = {}
    best, pair = math.inf, (0, 0)
    while (msg := mlog.recv_match()) is not None:
        kind, src = msg.get_type(), msg.get_srcSystem()
        if kind == "HEARTBEAT" and msg.get_srcComponent() == 1:
            main_sub = ((msg.custom_mode >> 16) & 0xFF, (msg.custom_mode >> 24) & 0xFF)
            ok[src] = bool(msg.base_mode & 128) and main_sub not in TAKEOFF_OR_LAND
            up[src] = up.get(src, False) and ok[src]
        elif kind == "GLOBAL_POSITION_INT":
            p = geodetic_to_enu([msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3], ORIGIN)
            pos[src] = p
            up[src] = ok.get(src, False) and (up.get(src, False) or p[2] >= Z_MIN - 1e-6)
            if not up[src]:
                continue
            for o, q in pos.items():
                if o != src and up.get(o, False):
                    d = float(np.linalg.norm(p - q))
                    if d < best:
                        best, pair = d, (min(o, src), max(o, src))
    return best, pair


@pytest.mark.parametrize("clock", ["lockstep", "realtime"])
def test_an_impostor_commanding_agent_1_into_agent_2_is_held_short_of_the_separation(tmp_path, clock):
    seen: dict[int, tuple[float, float, float]] = {}

    def record(j, s, put):
        seen[j] = s.position

    def policy(j, s):
        if j != 1 or 2 not in seen:
            return (0.0, 0.0, 0.0, 0.0)
        d = np.array(seen[2]) - np.array(s.position)
        n = float(np.linalg.norm(d))
        u = d / n * SPEED if n > 1e-9 else np.zeros(3)
        return (float(u[0]), float(u[1]), float(u[2]), 0.0)

    rc, sup, _truth = fly_external(tmp_path, 8.0, policy=policy, after=record,
                                   args=("--speed-up", "1") if clock == "realtime" else ())
    least, pair = _min_distance(sup.log / "mission.tlog")
    ev = sup.events()
    holds = [e for e in ev if e["kind"] == "separation_hold"]
    lost = {e["agent"]: e.get("reason") for e in ev if e["kind"] == "vehicle_lost"}
    fig = {"clock": clock, "min_distance_m": round(least, 4), "pair_sysids": pair, "separation_m": SEPARATION,
           "exit": rc, "inactive": lost, "holds": [(e["agent"], e["other"], e["distance"]) for e in holds]}
    print("SEPARATION " + json.dumps(fig))
    assert least >= SEPARATION, fig  # no two vehicles closer than the separation distance, ever
    assert holds and holds[0]["agent"] == 1 and holds[0]["other"] == 2, fig
    assert SEPARATION <= holds[0]["distance"] <= 2 * SEPARATION + 0.5, fig  # held within the band, not after
    assert lost == {1: "separation"}, fig  # the impostor's vehicle only
    assert rc == 1, sup.out  # the exit status says so
    assert int(table_row(sup.out, "separation holds")) == len(holds) >= 1, sup.out  # and the closing table
    o = assert_truthful_end(sup, rc)
    assert 1 in o["held"] + o["landed"], o
