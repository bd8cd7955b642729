"""The step-rule battery of issue 15 (point 3): failures, iterations and evaluations per class.

    .venv/bin/python scripts/measure_step_rule.py [--seeds 12] [--n 8] [--horizon 24]

Solves ``--seeds`` seeded markets of every class of tests/solver/battery.py with
solver.engine.solve_dual from λ = 0 and certifies each result with solver.certify.
"""

from __future__ import annotations

import argparse
import os
import sys

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

import numpy as np

import solver
from solver.engine import solve_dual
from solver.lq import build
from tests.solver.battery import CLASSES, battery_market


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--seeds", type=int, default=12)
    parser.add_argument("--n", type=int, default=8)
    parser.add_argument("--horizon", type=int, default=24)
    args = parser.parse_args()
    print(
        f"{'class':>8} {'markets':>7} {'failed':>6} {'uncert':>6} {'iters':>6} "
        f"{'evals':>6} {'max ev':>6} {'binding':>7}"
    )
    totals = [0, 0, 0, 0, 0]
    for kind in CLASSES:
        failed = uncertified = iters = evals = worst = 0
        binding = 0.0
        for seed in range(args.seeds):
            market = battery_market(kind, seed, n=args.n, N=args.horizon)
            try:
                sol = solve_dual(build(market))
            except solver.NumericalError:
                failed += 1
                continue
            iters += sol.iterations
            evals += sol.evaluations
            worst = max(worst, sol.evaluations)
            binding += float(np.mean(sol.prices > 0)) / args.seeds
            if not solver.certify(market, sol.prices).certified:
                uncertified += 1
        for i, v in enumerate((args.seeds, failed, uncertified, iters, evals)):
            totals[i] += v
        print(
            f"{kind:>8} {args.seeds:>7} {failed:>6} {uncertified:>6} {iters:>6} {evals:>6} {worst:>6} {binding:>7.0%}"
        )
    print(f"{'total':>8} {totals[0]:>7} {totals[1]:>6} {totals[2]:>6} {totals[3]:>6} {totals[4]:>6}")


if __name__ == "__main__":
    main()
