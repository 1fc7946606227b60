#!/usr/bin/env python3
"""mypy as `make test` runs it: the core (gcs/core) and protocol strict with no error at all, the rest of
the shell held to a ratchet, never more errors than BUDGET (the count when type checking was introduced;
lower it whenever a change fixes some, never raise it).

    python tools/typecheck.py          # exit 1 on any strict error or on more shell errors than BUDGET
"""

from __future__ import annotations

import re
import subprocess
import sys
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
STRICT = ("gcs/core/", "protocol/")
BUDGET = 21
_ERROR = re.compile(r"^(?P<path>[^:]+):\d+: error:")


def main() -> int:
    proc = subprocess.run([sys.executable, "-m", "mypy"], cwd=ROOT, capture_output=True, text=True)
    lines = proc.stdout.splitlines()
    errors = [(m.group("path"), line) for line in lines if (m := _ERROR.match(line))]
    strict = [line for path, line in errors if path.startswith(STRICT)]
    shell = Counter(path for path, _ in errors if not path.startswith(STRICT))
    if proc.returncode not in (0, 1) or (proc.returncode == 1 and not errors):
        print(proc.stdout + proc.stderr)
        print("typecheck: mypy did not run")
        return 1
    for line in strict:
        print(line)
    total = sum(shell.values())
    print(f"typecheck: strict (gcs/core, protocol): {len(strict)} errors (must be 0); "
          f"shell: {total} errors (budget {BUDGET})")
    if total > BUDGET:
        for path, n in shell.most_common():
            print(f"  {n:4d}  {path}")
    return 0 if not strict and total <= BUDGET else 1


if __name__ == "__main__":
    sys.exit(main())
