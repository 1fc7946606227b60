"""`gcs run` and `gcs agent`: the coverage mission flown over MAVLink, per-agent controllers on zenoh.

- `settings`: the mission's optional [network] and [vehicles] sections
- `link`: pymavlink links (heartbeat, telemetry with NaN rejection, commands with COMMAND_ACK and retries)
- `tlog`: the MAVLink telemetry log of everything sent and received
- `bus`: the zenoh session (decoded subscribers, liveliness), `agent`: one agent's controller on it
- `clock`: real time or the simulator's lockstep, `simchild`: agent-sim as a child (`--sim`)
- `runner`: the mission's phases, from preflight to landed
"""

from gcs.run.runner import MissionRunner, PreflightError, RunOptions, RunSummary, preflight

__all__ = ["MissionRunner", "PreflightError", "RunOptions", "RunSummary", "preflight"]
