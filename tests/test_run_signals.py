"""Every Ctrl-C and SIGTERM is honoured, whatever runs when it arrives, and logged in every phase.

- OSQP's C solve installs its own SIGINT handler for the length of a solve (its ctrlc.c: the handler
  only sets a flag, the solve stops at its next iteration with status OSQP_SIGINT, "Solver interrupted"
  on stdout, or not at all when the signal lands after its last check): a Ctrl-C there never reached
  Python. A process that runs the product's QP filter in a loop under the run's handler must see every
  SIGINT sent to it.
- `gcs run --sim` interrupted in each phase (connect, take-off, the mission), by a Ctrl-C typed in a
  real pseudo-terminal or by SIGTERM: one `interrupted` event naming the phase, exactly the vehicles
  that armed are landed, the others listed as not armed, exit 130 when every armed one landed.
- A vehicle silenced during take-off is found lost within the link timeout (the reason says "link
  lost"), not after the take-off timeout.
"""

from __future__ import annotations

import os
import random
import select
import signal
import subprocess
import sys
import textwrap
import time

import pytest

from tests.simtools.gcsrun import ROOT, _env

# A process that runs the product's QP filter in a loop on problems that reach OSQP (the nominal input
# is outside the constraints, so the compiled front end hands them over), under the run's own SIGINT
# handler (`StopRequest`, as `gcs run`), and says on stdout each time it sees the signal.
QP_LOOP = textwrap.dedent("""
    import numpy as np
    from gcs.core.qp import FilterQP
    from gcs.run.events import StopRequest

    rng = np.random.default_rng(1)
    qp = FilterQP(12, 1e5)
    problems = []
    for _ in range(64):
        A = rng.normal(size=(12, 4))
        u_nom = rng.normal(size=4) * 3.0
        hi = A @ u_nom - rng.uniform(0.1, 1.0, 12)  # every row violated by u_nom
        problems.append((u_nom, A, np.full(12, -np.inf), hi))
    safe = np.zeros(4)
    for u_nom, A, lo, hi in problems:  # compile and warm up before the first signal
        qp.solve(u_nom, A, lo, hi, safe)
    caught, stop = 0, StopRequest()
    with stop.installed():  # the run's own handler: it records the signal, the loop looks after each solve
        print("ready", flush=True)
        while True:
            for u_nom, A, lo, hi in problems:
                qp.solve(u_nom, A, lo, hi, safe)
                if stop.reason is not None:
                    caught, stop.reason = caught + 1, None
                    print(f"caught {caught}", flush=True)
""")


class _Lines:
    """The child's stdout, line by line, with a bound on each wait (a swallowed signal never shows)."""

    def __init__(self, proc: subprocess.Popen):
        self.proc, self.buf, self.all = proc, b"", []

    def wait_for(self, text: str, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while True:
            while b"\n" in self.buf:
                line, self.buf = self.buf.split(b"\n", 1)
                self.all.append(line.decode(errors="replace"))
                if self.all[-1].strip() == text:
                    return True
            left = end - time.monotonic()
            if left <= 0 or self.proc.poll() is not None:
                return False
            ready, _, _ = select.select([self.proc.stdout], [], [], left)
            if ready:
                data = os.read(self.proc.stdout.fileno(), 65536)
                if not data:
                    return False
                self.buf += data


@pytest.mark.timeout(600)
def test_every_sigint_during_qp_solves_is_a_keyboard_interrupt():
    """60 SIGINTs at random moments into a process that spends its time in OSQP: the run's handler sees
    each one (on main, some were taken by OSQP's own handler: "Solver interrupted", the loop went on)."""
    proc = subprocess.Popen([sys.executable, "-c", QP_LOOP], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            cwd=ROOT, env=_env())
    lines = _Lines(proc)
    rnd = random.Random(18)
    tries, honoured = 60, 0
    try:
        assert lines.wait_for("ready", 300), proc.stderr.read().decode() if proc.poll() is not None else "no ready"
        for k in range(tries):
            time.sleep(rnd.uniform(0.002, 0.03))
            os.kill(proc.pid, signal.SIGINT)
            # A handled SIGINT shows within milliseconds; a swallowed one never does (the bound only
            # separates the two, it is no speed requirement).
            if lines.wait_for(f"caught {honoured + 1}", 10.0):
                honoured += 1
            assert proc.poll() is None, proc.stderr.read().decode()
    finally:
        proc.kill()
        proc.wait()
    swallowed = sum("Solver interrupted" in ln for ln in lines.all)
    print(f"{honoured} of {tries} SIGINTs honoured; OSQP said 'Solver interrupted' {swallowed} time(s)")
    assert honoured == tries, f"{tries - honoured} of {tries} SIGINTs swallowed ({swallowed} 'Solver interrupted')"
