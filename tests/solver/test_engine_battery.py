"""The step rule on a battery of 72 seeded markets of six classes (issue 15, point 3).

Slack-heavy (supply a small fraction of the λ = 0 demand early, far above it later; also over
strongly coupled agents), 30 / 80 / 100 % binding, and mixed agent shapes (m up to 3): the
Newton engine solves every one from λ = 0 on its own (no fallback), and solver.certify
certifies its prices.  ``scripts/measure_step_rule.py`` prints the evaluations per class.
"""

from __future__ import annotations

import pytest

import solver
from solver.engine import KKT_TOL, solve_dual
from solver.lq import build
from tests.solver.battery import CLASSES, battery_market

SEEDS = range(12)


@pytest.mark.parametrize("kind", CLASSES)
def test_engine_battery_every_market_solved_and_certified(kind: str) -> None:
    evaluations = []
    for seed in SEEDS:
        market = battery_market(kind, seed)
        sol = solve_dual(build(market))
        assert sol.status == "optimal" and sol.residual <= KKT_TOL
        cert = solver.certify(market, sol.prices)
        assert cert.certified, f"{kind} seed {seed}: {cert.summary()}"
        evaluations.append(sol.evaluations)
    # the slack intervals are not priced by the first step: no class needs more than a
    # handful of sweeps from a cold start on these sizes (n = 8, N = 24)
    assert max(evaluations) <= 12, evaluations
