# The checks `make test` starts with, before each commit: `pre-commit install` (pre-commit is not
# a dependency of the project; the hooks use the repository's .venv, which `make test` creates).
repos:
  - repo: local
    hooks:
      - id: ruff
        name: ruff check
        entry: .venv/bin/ruff check --force-exclude
        language: system
        types: [python]
      - id: ruff-format
        name: ruff format
        entry: .venv/bin/ruff format --check --force-exclude
        language: system
        types: [python]
      - id: mypy
        name: mypy solver service client tests
        entry: .venv/bin/mypy solver service client/microclear_client tests
        language: system
        pass_filenames: false
        types: [python]
      - id: import-graph
        name: import graph (no circle in solver/, no upward import in service/, the client on its own)
        entry: .venv/bin/python scripts/import_graph.py
        language: system
        pass_filenames: false
        types: [python]
