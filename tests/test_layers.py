"""The layers of design.md: the core imports only numpy, scipy, numba (and its llvmlite), osqp, a few pure
standard modules and itself (import-linter checks the package contracts; this checks the core's whole allow-list)."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

CORE = Path(__file__).resolve().parents[1] / "gcs" / "core"
ALLOWED = {"numpy", "scipy", "numba", "osqp", "gcs", "__future__", "math", "dataclasses", "typing",
           "functools", "collections", "itertools", "heapq", "enum",
           "ctypes", "signal",  # qp.py: a Ctrl-C taken by OSQP's own handler, delivered again
           "llvmlite"}  # sensing.py: numba's own code generator, for exp_neg's one-instruction bit cast


def _imports(path: Path) -> list[str]:
    names = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            names.append("." if node.level else node.module or "")
    return names


@pytest.mark.parametrize("path", sorted(CORE.glob("*.py")), ids=lambda p: p.name)
def test_core_imports_only_the_allowed_modules(path):
    for name in _imports(path):
        top = name.split(".")[0]
        assert name == "." or top in ALLOWED, f"{path.name} imports {name}"
        if top == "gcs":
            assert name.startswith("gcs.core"), f"{path.name} imports {name} from the shell"


def test_the_allow_list_can_fail(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("import json\nfrom gcs.mission import Mission\n", encoding="utf-8")
    names = _imports(bad)
    assert names == ["json", "gcs.mission"]
    assert "json" not in ALLOWED
