"""`gcs run` and `gcs agent`: the coverage mission flown over MAVLink, per-agent controllers on zenoh.

- `settings`: the mission's optional [network] and [vehicles] sections
- `link`: pymavlink links (heartbeat, telemetry with NaN rejection, commands with COMMAND_ACK and retries)
- `tlog`: the MAVLink telemetry log of everything sent and received
- `bus`: the zenoh session (decoded subscribers, liveliness), `agent`: one agent's controller on it
- `clock`: real time or the simulator's lockstep, `simchild`: agent-sim as a child (`--sim`)
- `runner`: the run's resources and its phases in order, from preflight to landed
- `flight`: the MAVLink flight procedure (connect, arm, take off, approach the start, land)
- `step`: one control step of the mission (states out, commands back, setpoints, the step's log line)
- `events`: the run's events, its stop request (SIGINT, SIGTERM) and its summary
"""

from gcs.run.runner import MissionRunner, PreflightError, RunOptions, RunSummary, preflight

__all__ = ["MissionRunner", "PreflightError", "RunOptions", "RunSummary", "preflight"]
