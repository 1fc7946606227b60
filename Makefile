# The two commands of the quick start: `make demo` and `make test`.
# Each creates .venv and installs the pinned dependencies on first use.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp
RUNS   ?= runs

.PHONY: demo test lint bench clean venv

venv: $(STAMP)

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade "pip>=24"
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

# The paper's mission flown with the barrier by `gcs run` on the built-in simulator (lockstep: faster
# than real time; mission log, tlog), the offline run without the barrier for Fig. 3's comparison,
# then Fig. 3 and Fig. 4.
demo: $(STAMP)
	$(BIN)/gcs run missions/paper.toml --sim --log $(RUNS)/paper-cbf --quiet
	$(BIN)/gcs simulate missions/paper.toml --no-cbf --log $(RUNS)/paper-nocbf --quiet
	$(BIN)/gcs plot $(RUNS)/paper-cbf $(RUNS)/paper-nocbf --out $(RUNS)/figures

lint: $(STAMP)
	$(BIN)/ruff check .

test: lint
	$(BIN)/python -m pytest

# The benchmarks of the core, the simulator and the supervisor (each prints a table; --json FILE too).
bench: $(STAMP)
	$(BIN)/python tools/bench_core.py
	$(BIN)/python tools/bench_sim.py
	$(BIN)/python tools/bench_run.py

clean:
	rm -rf $(VENV) $(RUNS) .pytest_cache .ruff_cache
