"""The solver's public surface is exactly ``__all__``, and the solver stays pure numerics."""

from __future__ import annotations

import json
import subprocess
import sys

import solver


def test_public_api_all_matches_public_names() -> None:
    public = {name for name in vars(solver) if not name.startswith("_")}
    modules = {name for name in public if type(getattr(solver, name)).__name__ == "module"}
    assert set(solver.__all__) == public - modules
    assert len(solver.__all__) == len(set(solver.__all__))


def test_public_api_errors_subclass_builtins() -> None:
    assert issubclass(solver.InvalidMarketError, ValueError)
    assert issubclass(solver.InvalidMarketError, solver.SolverError)
    assert issubclass(solver.NumericalError, solver.SolverError)
    assert issubclass(solver.InfeasibleError, solver.SolverError)


def test_solver_imports_no_web_or_database_code() -> None:
    code = (
        "import json, sys, solver; solver.load_market('examples/paper_finite.json'); "
        "print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] in "
        "{'fastapi','starlette','sqlalchemy','pydantic','service','alembic','uvicorn','httpx'})))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120)
    assert json.loads(out.stdout) == []
