"""Mutation testing of gcs/core and protocol with cosmic-ray (pinned in pyproject's dev dependencies): does the
fast test set (`pytest -m fast`) notice when the code it holds is changed? `make mutation` runs it; it is no
part of `make test`.

    python tools/mutation.py run [MODULE ...] [--sample N] [--seed S]   mutate, test, report (default: all)
    python tools/mutation.py report [MODULE ...]                       the score of the sessions run so far
    python tools/mutation.py retest [MODULE ...]                       the survivors again (after a test was added)
    python tools/mutation.py issue                                     issue 22's two mutants, each tested
    python tools/mutation.py test MODULE                               (cosmic-ray's test command, per mutant)

MODULE is a path (gcs/core/grid.py). Each module has its own session under .mutation/ (cosmic-ray's
sqlite work database): `run` on a module that has one carries on where it stopped, so a long run can be
done a module (and a sample) at a time. --sample N tests N mutants drawn at random (seed S) of the module's
pending ones and marks the others skipped (a later `run` without --sample does not take them up again;
delete .mutation/<module>.sqlite to start over).

numba: a compiled caller keeps the compiled copy of a callee in its own cache entry, so a mutant needs the
cache of its module and of every module that imports it (within gcs/core, transitively) thrown away, and
only those: each mutant runs on a copy of a warm cache (.mutation/numba, filled once from the unmutated
code) with those entries deleted. The module itself is recompiled anyway (numba keys its entries on the
source's time stamp). With the JIT disabled the fast set does not finish in useful time (the grid kernels
in Python).

The score is killed / (killed + survived) over the mutants tested, less those listed as equivalent in
tools/mutation_equivalent.txt (one `module operator occurrence  # why` a line); the target is 90 %.
"""

from __future__ import annotations

import argparse
import os
import random
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
STATE = ROOT / ".mutation"
WARM = STATE / "numba"
EQUIVALENT = ROOT / "tools" / "mutation_equivalent.txt"
TARGET = 0.90
TIMEOUT = 900.0  # [s] per mutant: the fast set with the mutated module's kernels recompiled, on a busy machine
MODULES = sorted(str(p.relative_to(ROOT)) for d in ("gcs/core", "protocol") for p in (ROOT / d).glob("*.py")
                 if p.name != "__init__.py")
# The test files that hold each module most directly run first (then the rest of the fast set): with -x a
# mutant they catch is killed in seconds.
FIRST = {
    "gcs/core/grid.py": ["tests/test_core_grid.py", "tests/test_core_coverage.py"],
    "gcs/core/sensing.py": ["tests/test_core_sensing.py", "tests/test_core_coverage.py"],
    "gcs/core/coverage.py": ["tests/test_core_coverage.py"],
    "gcs/core/barrier.py": ["tests/test_core_barrier.py"],
    "gcs/core/holes.py": ["tests/test_core_holes.py"],
    "gcs/core/neighbours.py": ["tests/test_core_neighbours.py"],
    "gcs/core/qp.py": ["tests/test_core_qp_accept.py", "tests/test_core_qp.py"],
    "gcs/core/controller.py": ["tests/test_core_controller.py", "tests/test_core_guarantee.py"],
    "gcs/core/team.py": ["tests/test_core_guarantee.py"],
}
# Operators left out: the integer-only replacements of binary operators (shifts, bitwise, floor division,
# modulo) turn this float arithmetic into a TypeError at the first call (or are a float-for-float swap of
# little meaning), and make up more than half of cosmic-ray's mutants here: kept out so that a sample is
# spent on mutants a test could plausibly miss.
EXCLUDE = re.compile(r"core/ReplaceBinaryOperator_(\w+_)?(RShift|LShift|BitOr|BitAnd|BitXor|FloorDiv|Mod)(_\w+)?$")
# Issue 22's two mutants that nothing caught on main: (file, text, mutated text).
ISSUE = [
    ("gcs/core/grid.py", "ny = max(int(np.ceil((hi[1] - lo[1]) / resolution)), 1)",
     "ny = max(int(np.ceil((hi[1] - lo[1]) / resolution)) - 1, 1)"),
    ("gcs/core/qp.py", "ACCEPT = 1e-7", "ACCEPT = 1e-1"),
]


def _slug(module: str) -> str:
    return module.replace("/", "_").removesuffix(".py")


def _dependents(module: str) -> set[str]:
    """The gcs/core module names whose numba cache entries a change of `module` makes stale: itself and
    every gcs/core module that imports it, transitively."""
    name = Path(module).stem
    if not module.startswith("gcs/core/") or "njit" not in (ROOT / module).read_text():
        return set()  # no compiled code: nothing of it in any cache entry
    imports = {p.stem: set(re.findall(r"^from gcs\.core\.(\w+) import", p.read_text(), re.M))
               for p in (ROOT / "gcs" / "core").glob("*.py")}
    out, todo = {name}, [name]
    while todo:
        m = todo.pop()
        for k, deps in imports.items():
            if m in deps and k not in out:
                out.add(k)
                todo.append(k)
    return out


def _pytest(module: str | None, cache: Path, extra: list[str]) -> int:
    # PYTHONPATH: this tree's gcs and protocol, ahead of the editable install's (a copy of the checkout can
    # be mutated while the checkout itself is worked on: `cp -r` it, without .venv, and run its tool).
    env = dict(os.environ, NUMBA_CACHE_DIR=str(cache), PYTHONDONTWRITEBYTECODE="1", PYTHONPATH=str(ROOT))
    first = FIRST.get(module or "", [])
    cmd = [sys.executable, "-m", "pytest", "-m", "fast", "-x", "-q", "-p", "no:cacheprovider", "--timeout=600",
           *extra, *first, "tests"]
    return subprocess.call(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL if not extra else None)


def warm() -> None:
    """Fill .mutation/numba from the unmutated code (the fast set once; a minute or two with a warm one)."""
    if not (WARM / ".complete").exists():
        WARM.mkdir(parents=True, exist_ok=True)
        print("mutation: filling the numba cache from the unmutated code (the fast set once) ...", flush=True)
        if _pytest(None, WARM, []) != 0:
            sys.exit("mutation: the fast set fails on the unmutated code: fix that first")
        (WARM / ".complete").touch()


def test(module: str) -> int:
    """cosmic-ray's test command: the fast set on a copy of the warm cache without `module`'s dependents."""
    stale = _dependents(module)
    with tempfile.TemporaryDirectory(prefix="mutant-numba-") as tmp:
        cache = Path(tmp) / "numba"
        shutil.copytree(WARM, cache)
        for f in cache.rglob("*.nb[ic]"):
            if f.name.split(".", 1)[0] in stale:
                f.unlink()
        return _pytest(module, cache, [])


def _config(module: str) -> Path:
    cfg = STATE / f"{_slug(module)}.toml"
    cfg.write_text(f"""[cosmic-ray]
module-path = "{module}"
timeout = {TIMEOUT}
excluded-modules = []
test-command = "{sys.executable} tools/mutation.py test {module}"

[cosmic-ray.distributor]
name = "local"
""")
    return cfg


def _cr(*args: str) -> None:
    subprocess.check_call([str(Path(sys.executable).parent / "cosmic-ray"), *args], cwd=ROOT)


def run(modules: list[str], sample: int | None, seed: int) -> None:
    from cosmic_ray.work_db import WorkDB, use_db
    from cosmic_ray.work_item import WorkerOutcome, WorkResult

    STATE.mkdir(exist_ok=True)
    warm()
    for module in modules:
        cfg, session = _config(module), STATE / f"{_slug(module)}.sqlite"
        if not session.exists():
            _cr("init", str(cfg), str(session))
            with use_db(str(session), WorkDB.Mode.open) as db:
                items = sorted(db.pending_work_items, key=lambda w: w.job_id)
                pending = [w.job_id for w in items if not EXCLUDE.match(w.mutations[0].operator_name)]
                keep = set(pending)
                if sample is not None:
                    keep = set(random.Random(seed).sample(pending, min(sample, len(pending))))
                skip = [w.job_id for w in items if w.job_id not in keep]
                if skip:
                    db.set_multiple_results(skip, WorkResult(worker_outcome=WorkerOutcome.SKIPPED))
        print(f"mutation: {module} ...", flush=True)
        _cr("exec", str(cfg), str(session))
    report(modules)


def retest(modules: list[str]) -> None:
    """Forget the survivors' results (only theirs) and run them again: after tests were added for them."""
    import sqlite3

    warm()
    for module in modules:
        session = STATE / f"{_slug(module)}.sqlite"
        if not session.exists():
            continue
        with sqlite3.connect(session) as db:
            n = db.execute("DELETE FROM work_results WHERE test_outcome = 'SURVIVED'").rowcount
        print(f"mutation: {module}: {n} survivors again ...", flush=True)
        if n:
            _cr("exec", str(_config(module)), str(session))
    report(modules)


def _equivalent() -> set[tuple[str, str, int]]:
    out = set()
    if EQUIVALENT.exists():
        for line in EQUIVALENT.read_text().splitlines():
            parts = line.split("#", 1)[0].split()
            if len(parts) == 3:
                out.add((parts[0], parts[1], int(parts[2])))
    return out


def report(modules: list[str]) -> None:
    from cosmic_ray.work_db import WorkDB, use_db
    from cosmic_ray.work_item import TestOutcome, WorkerOutcome

    equivalent = _equivalent()
    total_killed = total_survived = 0
    print(f"{'module':28} {'tested':>6} {'killed':>6} {'survived':>8} {'equiv.':>6} {'score':>6}")
    for module in modules:
        session = STATE / f"{_slug(module)}.sqlite"
        if not session.exists():
            continue
        killed = survived = equiv = 0
        survivors = []
        with use_db(str(session), WorkDB.Mode.open) as db:
            for item, result in db.completed_work_items:
                if result.worker_outcome == WorkerOutcome.SKIPPED:
                    continue
                m = item.mutations[0]
                key = (str(m.module_path), m.operator_name, m.occurrence)
                if key in equivalent:
                    equiv += 1
                elif result.test_outcome == TestOutcome.SURVIVED:
                    survived += 1
                    survivors.append(f"  survived: {key[0]}:{m.start_pos[0]} {key[1]} {key[2]}")
                else:
                    killed += 1
        total_killed += killed
        total_survived += survived
        n = killed + survived
        score = f"{killed / n:.0%}" if n else "-"
        print(f"{module:28} {n + equiv:6d} {killed:6d} {survived:8d} {equiv:6d} {score:>6}")
        for s in survivors:
            print(s)
    n = total_killed + total_survived
    if n:
        verdict = "met" if total_killed / n >= TARGET else "NOT met"
        print(f"mutation score: {total_killed}/{n} = {total_killed / n:.1%} of the non-equivalent mutants tested "
              f"killed by `pytest -m fast` (target >= {TARGET:.0%}): {verdict}")


def issue() -> None:
    """Issue 22's two mutants, each applied to the source, the fast set run on it, the source restored."""
    warm()
    for path, text, mutated in ISSUE:
        f = ROOT / path
        source = f.read_text()
        assert source.count(text) == 1, f"{path}: {text!r} not found once"
        try:
            f.write_text(source.replace(text, mutated))
            code = test(path)
        finally:
            f.write_text(source)
        print(f"mutation: {path}: {text!r} -> {mutated!r}: {'killed' if code else 'SURVIVED'}", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("modules", nargs="*")
    r.add_argument("--sample", type=int)
    r.add_argument("--seed", type=int, default=22)
    sub.add_parser("report").add_argument("modules", nargs="*")
    sub.add_parser("retest").add_argument("modules", nargs="*")
    sub.add_parser("issue")
    sub.add_parser("test").add_argument("module")
    a = ap.parse_args()
    if a.cmd == "run":
        run(a.modules or MODULES, a.sample, a.seed)
    elif a.cmd == "report":
        report(a.modules or MODULES)
    elif a.cmd == "retest":
        retest(a.modules or MODULES)
    elif a.cmd == "issue":
        issue()
    else:
        sys.exit(test(a.module))


if __name__ == "__main__":
    main()
