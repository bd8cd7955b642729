# The two commands of the README:
#   make demo   set up .venv and run the main job (the service with the paper's community);
#               make demo PORT=8001 listens on another port
#   make test   set up .venv and run the whole test suite (lint, types, tests; the 20 slowest listed)
#   make test-fast  the same without the tests marked slow (@pytest.mark.slow)
PYTHON ?= python3
# the demo's TCP port (microclear demo --port)
PORT ?= 8000
VENV := .venv
BIN := $(VENV)/bin
# microclear with its test extra (make test, make bench)
STAMP := $(VENV)/.installed
# microclear with its runtime dependencies only (make demo): no playwright, schemathesis, mypy
DEMO_STAMP := $(VENV)/.installed-demo

.PHONY: demo test test-fast lint typecheck pytest bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[test]'
	touch $(STAMP)

$(DEMO_STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e .
	touch $(DEMO_STAMP)

demo: $(DEMO_STAMP)
	$(BIN)/microclear demo --port $(PORT)

test: $(STAMP)
	scripts/ensure-services.sh
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy solver service
	$(BIN)/python -m pytest -q --durations=20

test-fast: $(STAMP)
	scripts/ensure-services.sh
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy solver service
	$(BIN)/python -m pytest -q -m "not slow" --durations=20

bench: $(STAMP)
	$(BIN)/python bench/run_all.py

clean:
	rm -rf $(VENV) .pytest_cache .mypy_cache .ruff_cache
