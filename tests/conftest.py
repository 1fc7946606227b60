"""Test selection: the core and protocol tests carry the `fast` marker (`make test-fast`, `pytest -m fast`).
Before any test, the core's compiled kernels are compiled once (`pytest_sessionstart`)."""

from __future__ import annotations

from fnmatch import fnmatch
from pathlib import Path

import pytest

# Test files whose tests are all `fast`, by file name.
FAST_FILES = ("test_core_*.py", "test_protocol_*.py", "test_mission.py")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if any(fnmatch(item.path.name, pattern) for pattern in FAST_FILES):
            item.add_marker(pytest.mark.fast)


def pytest_sessionstart(session: pytest.Session) -> None:
    """Compile the coverage core's kernels once, in this process, before the tests start processes. numba
    caches them beside the sources; on a fresh checkout the first flight test would otherwise compile them
    in every process it starts at the same moment (the supervisor and four `gcs agent`s: about 40 s of
    compiling each, minutes on two cores), long enough to trip those processes' start-up timeouts. With
    the cache warm this takes about a second. The team's path (a short offline flight with its log figures)
    and one agent's own (its coverage from its neighbours' fields, perceive, decide)."""
    from gcs.core.controller import GuardMemory, decide, perceive
    from gcs.mission import load_mission
    from gcs.simulate import simulate

    mission = load_mission(Path(__file__).resolve().parents[1] / "missions" / "paper.toml")
    simulate(mission, duration=0.2)
    cfg, grid, s = mission.controller_config(), mission.grid(), mission.initial_states()
    seen = perceive(int(mission.ids[0]), s[0], mission.ids[1:], s[1:], grid, cfg)
    decide(int(mission.ids[0]), s[0], seen, mission.ids[1:], s[1:], {}, cfg, cfg.make_qp(), GuardMemory())
