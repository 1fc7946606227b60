"""Test selection: the core and protocol tests carry the `fast` marker (`make test-fast`, `pytest -m fast`)."""

from __future__ import annotations

from fnmatch import fnmatch

import pytest

# Test files whose tests are all `fast`, by file name.
FAST_FILES = ("test_core_*.py", "test_protocol_*.py", "test_mission.py")


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    for item in items:
        if any(fnmatch(item.path.name, pattern) for pattern in FAST_FILES):
            item.add_marker(pytest.mark.fast)
