# The two set-up commands: `make demo` and `make test`. Both create .venv/ when missing or
# stale (pyproject.toml newer than the install stamp) and install navtest editable with dev extras.
PY ?= python3
VENV := .venv
STAMP := $(VENV)/.installed
BIN := $(VENV)/bin
DEMO_ARGS ?=

.PHONY: demo test test-fast fuzz lint typecheck bench clean test-deps

$(STAMP): pyproject.toml
	@test -x $(BIN)/python || $(PY) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -e '.[dev]'
	@touch $(STAMP)

demo: $(STAMP)
	$(BIN)/navtest demo $(DEMO_ARGS)

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

typecheck: $(STAMP)
	$(BIN)/mypy

test-deps: $(STAMP)
	@bash scripts/install-test-deps.sh

# Everything CI runs: lint, types, the whole suite (slow soak/fault tests included).
# Integration tests drive real processes on a shared 2-core machine: a failed test is rerun at
# most twice (pytest-rerunfailures), and every rerun is listed in the summary.
RERUNS := --reruns 2 --reruns-delay 2

test: lint typecheck test-deps
	$(BIN)/python -m pytest -q -m "not slow and not fuzz_long" $(RERUNS) tests
	$(BIN)/python -m pytest -q -m "slow and not fuzz_long" $(RERUNS) tests

# The fast default run while developing.
test-fast: $(STAMP)
	$(BIN)/python -m pytest -q -m "not slow and not fuzz_long" tests

# The long fuzz runs: >= 100,000 inputs per target, in shards (hours on 2 cores; not in CI).
fuzz: $(STAMP)
	$(BIN)/python -m pytest -q -s -m fuzz_long tests/fuzz

bench: $(STAMP)
	@for b in bench/bench_*.py; do echo "== $$b"; $(BIN)/python $$b || exit 1; done

clean:
	rm -rf $(VENV) build *.egg-info .mypy_cache .ruff_cache .pytest_cache
