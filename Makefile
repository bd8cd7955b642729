# The two commands of the README:
#   make demo   set up .venv and run the main job (the service with the paper's community);
#               make demo PORT=8001 listens on another port
#   make test   set up .venv and run the whole test suite (lint, types, tests; the 20 slowest listed):
#               the tests on $(PYTEST_WORKERS) parallel pytest-xdist workers, then the ones marked
#               serial (wall-clock bounds: a time limit, a p99) alone; make test PYTEST_WORKERS=2
#   make test-fast  the same without the tests marked slow (@pytest.mark.slow)
PYTHON ?= python3
# the demo's TCP port (microclear demo --port)
PORT ?= 8000
# make test's parallel pytest workers (pytest -n): more than the cores, as most tests wait on
# servers and subprocesses (measured on 2 cores: 4 beat 2). --dist worksteal: a worker that runs
# out of tests takes some of another's (with the default --dist load, two of four workers sat idle
# for the last 250 s while the other two worked through the integration tests queued on them)
PYTEST_WORKERS ?= 4
VENV := .venv
BIN := $(VENV)/bin
# Done once, beside mypy, before the tests, for the hundreds of Python processes they start:
# the bytecode of the project's modules (compileall writes it even under PYTHONDONTWRITEBYTECODE=1,
# which otherwise leaves every server and CLI run of a fresh clone compiling them again), then
# numba's disk cache of the compiled kernels (solver/__pycache__): in a fresh clone every pytest
# worker and every server they start compiled the kernels itself (~27 s of CPU each) until one
# had written the cache; with it they load them in ~1 s; last one collection of the tests, which
# leaves pytest's cache of the assertion-rewritten test and plugin modules (schemathesis,
# hypothesis...) in __pycache__, where each worker loads them instead of rewriting ~440 modules
# (a collection took 17 s of CPU without the cache, 8 s with it).  make test and test-fast write
# bytecode even where the environment says not to (PYTHONDONTWRITEBYTECODE=1 on this machine,
# which kept pytest from keeping that cache; see the target-specific export below); it goes to
# __pycache__ (git-ignored) and .venv
# numba's compile (~25 s, one core) and the collection (~20 s) run side by side, after the bytecode
WARM_UP := $(BIN)/python -m compileall -q service solver migrations \
	&& { $(BIN)/python -c "import solver; solver.warm_kernels()" & kernels=$$!; \
	     $(BIN)/python -m pytest --collect-only -q >/dev/null; collected=$$?; wait $$kernels && exit $$collected; }
# the test files with tests marked serial: the serial run collects only these (collecting the
# whole suite to deselect all but a few of its 1540 tests took 9 s); the parallel run's
# -m "not serial" leaves out every serial test wherever it is, and a mark.serial is in its file
SERIAL_FILES := $(shell grep -rl --include='test_*.py' 'mark\.serial' tests)
# microclear with its test extra (make test, make bench), installed without compiling every
# installed module to bytecode (pip's default: 35 → 14 s in a fresh clone, most of it scipy's,
# playwright's and the test tools' modules that no test imports): what is imported is compiled
# and written on first import, as make test and make bench let every process write bytecode
STAMP := $(VENV)/.installed
# microclear with its runtime dependencies only (make demo): no playwright, schemathesis, mypy
DEMO_STAMP := $(VENV)/.installed-demo

.PHONY: demo test test-fast lint typecheck pytest bench bench-closed-loop clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet --no-compile -e '.[test]'
	touch $(STAMP)

$(DEMO_STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e .
	touch $(DEMO_STAMP)

# the tests, their warm-up, the benchmarks, the demo and every process they start write bytecode
# (WARM_UP above; the demo too: in a venv that make test installed without compiling, its server
# would otherwise compile what it imports anew at every start)
test test-fast bench demo: export PYTHONDONTWRITEBYTECODE =

demo: $(DEMO_STAMP)
	$(BIN)/microclear demo --port $(PORT)

test: $(STAMP)
	scripts/ensure-services.sh
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	($(WARM_UP)) & warming=$$!; $(BIN)/mypy solver service; typed=$$?; wait $$warming && exit $$typed
	$(BIN)/python -m pytest -q -n $(PYTEST_WORKERS) --dist worksteal -m "not serial" --durations=20
	$(BIN)/python -m pytest -q -m serial --durations=20 $(SERIAL_FILES)

test-fast: $(STAMP)
	scripts/ensure-services.sh
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	($(WARM_UP)) & warming=$$!; $(BIN)/mypy solver service; typed=$$?; wait $$warming && exit $$typed
	$(BIN)/python -m pytest -q -n $(PYTEST_WORKERS) --dist worksteal -m "not slow and not serial" --durations=20
	$(BIN)/python -m pytest -q -m "serial and not slow" --durations=20 $(SERIAL_FILES)

bench: $(STAMP)
	$(BIN)/python bench/run_all.py

# issue 30's closed loop: a plant simulator against the service's day-ahead schedule for 7 days on a
# file clock, compared with the perfect-foresight optimum (about 2 minutes; bench/README.md)
bench-closed-loop: $(STAMP)
	$(BIN)/python bench/closed_loop.py

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
