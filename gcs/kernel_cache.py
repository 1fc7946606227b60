"""Whether numba's on-disk cache holds the core's compiled kernels for this version of the code.

The first command after an install or an update of the core compiles them, which takes a minute or two
on a small machine (measured: 85 s before `gcs run --sim` printed its first line, on two cores), and
then loads them from the cache in a fraction of a second. The commands that compute (`gcs run`,
`simulate`, `agent`, `replay`) say so before they start, instead of sitting silent.

A kernel's entry is numba's index file for it (`__pycache__` beside the module, or under
NUMBA_CACHE_DIR); numba treats an index written for another version of the source as empty, and so
does `cold_kernels`.
"""

from __future__ import annotations

from collections.abc import Iterable

# The kernels a control step and the start checks call from Python: the perception, the decision, the
# filter, the team's grid passes, the hole counter. (numba compiles what they call along with them.)
ENTRY_KERNELS = (
    ("gcs.core.controller", "_perceive_nb"),
    ("gcs.core.controller", "_decide_nb"),
    ("gcs.core.qp", "_front"),
    ("gcs.core.qp", "_relaxed"),
    ("gcs.core.coverage", "_team_fields"),
    ("gcs.core.coverage", "_team_gradients"),
    ("gcs.core.holes", "_holes"),
)

COLD_NOTE = ("first run of this version of the code on this machine: compiling its numeric kernels (numba); "
             "that takes a minute or two, once: later runs load them from the cache")


def cold_kernels(kernels: Iterable[tuple[str, str]] = ENTRY_KERNELS) -> list[str]:
    """The kernels among `kernels` (module, name) that have no cache entry for the current source; []
    when every one has (or when this numba's cache cannot be inspected: then nothing is claimed)."""
    import importlib

    cold = []
    for module, name in kernels:
        try:
            index = getattr(importlib.import_module(module), name)._cache._cache_file
            entries = index._load_index()
        except (AttributeError, ImportError, OSError):
            return []
        if not entries:
            cold.append(f"{module}.{name}")
    return cold
