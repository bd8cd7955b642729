"""Start-up cost: what importing the API and the CLI loads.

Every server, worker and CLI run imports :mod:`service.app` or :mod:`service.cli`; cvxpy
(the reference engine, ~0.4 s) and matplotlib (the plots, ~0.5 s) are imported where they
are first used, so a process that never uses them never pays for them.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"

HEAVY = ["cvxpy", "matplotlib"]


@pytest.mark.parametrize("module", ["service.app", "service.cli"])
def test_importing_the_service_loads_neither_cvxpy_nor_matplotlib(module: str) -> None:
    code = f"import sys, json, {module}; print(json.dumps([m for m in {HEAVY!r} if m in sys.modules]))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert json.loads(out.stdout) == []


def test_the_reference_engine_imports_cvxpy_when_first_asked_for() -> None:
    """A fresh process: importing the solver leaves cvxpy out; the reference engine then clears
    the paper's market to the Newton engine's prices."""
    code = (
        "import sys, json, solver;"
        "loaded = 'cvxpy' in sys.modules;"
        f"m = solver.load_market({str(EXAMPLES / 'paper_finite.json')!r});"
        "a = solver.clear(m, engine='cvxpy'); b = solver.clear(m, engine='newton');"
        "print(json.dumps([loaded, 'cvxpy' in sys.modules, a.solver.engine, list(a.prices), list(b.prices)]))"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    before, after, engine, reference, newton = json.loads(out.stdout)
    assert (before, after, engine) == (False, True, "cvxpy")
    assert reference == pytest.approx(newton, rel=1e-5, abs=1e-6)
