# The two commands of the quick start: `make demo` and `make test`.
# Each creates .venv and installs the pinned dependencies on first use.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed-stamp
RUNS   ?= runs

.PHONY: demo test test-fast lint bench clean venv mutation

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

# Style (ruff), the layers (import-linter contracts in pyproject.toml) and the types (mypy: gcs/core and
# protocol strict, the rest on a ratchet, tools/typecheck.py).
lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/lint-imports --no-cache
	$(BIN)/python tools/typecheck.py

test: lint
	$(BIN)/python -m pytest

# The core and protocol tests only (the `fast` marker, tests/conftest.py): no simulator, no flight.
test-fast: lint
	$(BIN)/python -m pytest -m fast -q

# The benchmarks of the core, the simulator and the supervisor (each prints a table; --json FILE too).
bench: $(STAMP)
	mkdir -p $(RUNS)
	$(BIN)/python tools/bench_core.py --json $(RUNS)/bench_core.json
	$(BIN)/python tools/bench_scaling.py --json $(RUNS)/bench_scaling.json
	$(BIN)/python tools/bench_sim.py --json $(RUNS)/bench_sim.json
	$(BIN)/python tools/bench_wire.py --json $(RUNS)/bench_wire.json
	$(BIN)/python tools/bench_run.py --json $(RUNS)/bench_run.json
	$(BIN)/python tools/campaign.py --missions 300 --jobs 2 --json $(RUNS)/campaign.json
	$(BIN)/python tools/faulted_campaign.py --missions 300 --jobs 2 --json $(RUNS)/faulted_campaign.json

clean:
	rm -rf $(VENV) $(RUNS) .pytest_cache .ruff_cache

# Mutation testing of gcs/core and protocol (cosmic-ray, tools/mutation.py): does `pytest -m fast` notice a
# changed line? Not part of `make test` (hours for every mutant). A subset: `make mutation
# MUTATE="gcs/core/grid.py protocol/wire.py" SAMPLE=20`; sessions persist in .mutation/ and carry on.
MUTATE ?=
SAMPLE ?=
mutation: $(STAMP)
	$(BIN)/python tools/mutation.py issue
	$(BIN)/python tools/mutation.py run $(MUTATE) $(if $(SAMPLE),--sample $(SAMPLE))
