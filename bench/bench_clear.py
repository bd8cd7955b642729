"""One clearing, n agents, N = 96: the newton engine against cvxpy + Clarabel, measured in the same run.

    .venv/bin/python bench/bench_clear.py [--sizes 300,1000] [--horizon 96] [--repeat 3]

Random well-posed markets (d = 3, m = 2, tracking agents, the balance binding at about 80 %
of the intervals; bench/markets.py).  The reference is solver.welfare.solve_welfare: the
vectorised sparse cvxpy build (one second-order cone per interval) and the Clarabel solve.
"engine" is solver.engine.solve_dual (prices and schedules, KKT residual ≤ 1e-10·max C);
"clear" adds solver.equilibrium.assemble (trades, payoffs, KKT residuals and the
independent best-response certificate), as solver.clear does for either engine.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from common import peak_rss_mb, timed
from markets import random_market

from solver.clearing import solve_lq
from solver.engine import solve_dual
from solver.errors import NumericalError
from solver.lq import build
from solver.welfare import solve_welfare


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="300,1000", help="comma-separated numbers of agents")
    parser.add_argument("--horizon", type=int, default=96)
    parser.add_argument("--repeat", type=int, default=3, help="best of this many runs of the engine")
    args = parser.parse_args()
    N = args.horizon
    print(f"bench_clear: one clearing, N = {N}, d = 3, m = 2 (best of {args.repeat} for the engine, one cvxpy run)")
    header = (
        f"{'n':>6} {'binding':>8} {'cvxpy s':>9} {'engine s':>9} {'clear s':>8} {'iters':>5} "
        f"{'cvxpy/engine':>12} {'cvxpy/clear':>11} {'max|Δλ|/maxλ':>13} {'KKT resid':>10}"
    )
    print(header)
    cpu_rows: list[str] = []
    for n in (int(s) for s in args.sizes.split(",")):
        problem = build(random_market(n, N, seed=n))
        t_engine, c_engine, sol = timed(args.repeat, lambda p=problem: solve_dual(p))
        t_clear, c_clear, res = timed(args.repeat, lambda p=problem: solve_lq(p, engine="newton"))
        assert res.equilibrium.best_response_gap < 1e-8
        t0, c0 = time.perf_counter(), time.process_time()
        try:
            ref = solve_welfare(problem)
            agree = f"{float(np.max(np.abs(ref.prices - sol.prices))) / float(np.max(sol.prices)):>13.1e}"
        except NumericalError as exc:  # Clarabel does not always reach 'optimal' at these sizes
            agree = f"{exc.status:>13}"
        t_cvx, c_cvx = time.perf_counter() - t0, time.process_time() - c0
        print(
            f"{n:>6} {int(np.sum(sol.prices > 0)):>4}/{N:<3} {t_cvx:>9.2f} {t_engine:>9.3f} {t_clear:>8.3f} "
            f"{sol.iterations:>5} {t_cvx / t_engine:>11.1f}x {t_cvx / t_clear:>10.1f}x {agree} {sol.residual:>10.1e}"
        )
        cpu_rows.append(
            f"{n:>6} {c_cvx:>9.2f} {c_engine:>9.3f} {c_clear:>8.3f} "
            f"{c_cvx / c_engine:>11.1f}x {c_cvx / c_clear:>10.1f}x"
        )
    print("the same runs in CPU time of this process (less sensitive to other jobs on the cores):")
    print(f"{'n':>6} {'cvxpy s':>9} {'engine s':>9} {'clear s':>8} {'cvxpy/engine':>12} {'cvxpy/clear':>11}")
    print("\n".join(cpu_rows))
    print(f"peak RSS {peak_rss_mb():.0f} MiB")


if __name__ == "__main__":
    main()
