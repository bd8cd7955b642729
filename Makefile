# The README's two commands: `make demo` (the main job) and `make test` (lint, types, the suite);
# `make test-fast` skips the tests marked slow. How each step works and why: docs/testing.md.
PYTHON ?= python3
# the demo's TCP port (microclear demo --port)
PORT ?= 8000
# pytest-xdist workers: more than the cores, as most tests wait on servers and subprocesses
PYTEST_WORKERS ?= 4
VENV := .venv
BIN := $(VENV)/bin
# before the tests, beside mypy: the bytecode, numba's kernel cache and one collection, which
# every test process then loads instead of making its own (docs/testing.md)
WARM_UP := $(BIN)/python -m compileall -q service solver migrations client/microclear_client \
	&& { $(BIN)/python -c "import solver; solver.warm_kernels()" & kernels=$$!; \
	     $(BIN)/python -m pytest --collect-only -q >/dev/null; collected=$$?; wait $$kernels && exit $$collected; }
# the files with tests marked serial (wall-clock bounds: run alone, after the parallel run)
SERIAL_FILES := $(shell grep -rl --include='test_*.py' 'mark\.serial' tests)
# microclear with its test extra, installed without compiling every module (what is imported is
# compiled on first import)
STAMP := $(VENV)/.installed
# microclear with its runtime dependencies only (make demo): no playwright, schemathesis, mypy
DEMO_STAMP := $(VENV)/.installed-demo
# every package's pinned version (pip constraints; `make lock` resolves them again)
LOCK := requirements/constraints.txt

.PHONY: demo test test-fast coverage lint typecheck pytest bench bench-service bench-closed-loop bench-devices lock clean

$(STAMP): pyproject.toml client/pyproject.toml $(LOCK)
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet --no-compile -c $(LOCK) -e ./client -e '.[test]'
	touch $(STAMP)

$(DEMO_STAMP): pyproject.toml client/pyproject.toml $(LOCK)
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -c $(LOCK) -e ./client -e .
	touch $(DEMO_STAMP)

# the newest versions pyproject.toml's ranges allow, resolved in a fresh venv, written to $(LOCK)
lock:
	rm -rf .lock-venv && $(PYTHON) -m venv .lock-venv
	.lock-venv/bin/python -m pip install --quiet --upgrade pip
	.lock-venv/bin/python -m pip install --quiet ./client '.[test,postgres,fast]'
	{ sed -n '/^#/p' $(LOCK); .lock-venv/bin/python -m pip freeze --exclude microclear --exclude microclear-client; } > $(LOCK).new
	mv $(LOCK).new $(LOCK) && rm -rf .lock-venv

# these write bytecode even where PYTHONDONTWRITEBYTECODE=1 (the warm-up's caches need it)
test test-fast bench demo: export PYTHONDONTWRITEBYTECODE =

demo: $(DEMO_STAMP)
	$(BIN)/microclear demo --port $(PORT)

test: $(STAMP)
	scripts/ensure-services.sh
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	($(WARM_UP)) & warming=$$!; $(BIN)/mypy solver service client/microclear_client tests; typed=$$?; wait $$warming && exit $$typed
	$(BIN)/python -m pytest -q -n $(PYTEST_WORKERS) --dist worksteal -m "not serial" --durations=20
	$(BIN)/python -m pytest -q -m serial --durations=20 $(SERIAL_FILES)

test-fast: $(STAMP)
	scripts/ensure-services.sh
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	($(WARM_UP)) & warming=$$!; $(BIN)/mypy solver service client/microclear_client tests; typed=$$?; wait $$warming && exit $$typed
	$(BIN)/python -m pytest -q -n $(PYTEST_WORKERS) --dist worksteal -m "not slow and not serial" --durations=20
	$(BIN)/python -m pytest -q -m "serial and not slow" --durations=20 $(SERIAL_FILES)

# line coverage of solver/ and service/ by the in-process tests, held to pyproject.toml's floor
coverage: $(STAMP)
	$(BIN)/python -m pytest -q -n $(PYTEST_WORKERS) --dist worksteal -m "not serial" --cov --cov-report=term \
	    tests/solver tests/service tests/api

bench: $(STAMP)
	$(BIN)/python bench/run_all.py

# the service around the solve: server CPU per clearing and δ_max against the solver's (bench/README.md)
bench-service: $(STAMP)
	$(BIN)/python bench/bench_service.py

# the closed loop: a plant against the service's schedules for 7 days, intraday and devices too (bench/README.md)
bench-closed-loop: $(STAMP)
	$(BIN)/python bench/closed_loop.py

# markets with devices: the interior engine against cvxpy + Clarabel (bench/README.md, "Devices")
bench-devices: $(STAMP)
	$(BIN)/python bench/bench_devices.py

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
