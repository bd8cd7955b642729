"""Engine kernels and solves on the issue-15 classes, n = 300, N = 96 (wall and CPU, best of a few).

    .venv/bin/python scripts/measure_engine.py [--n 300] [--horizon 96] [--repeat 3] [--classes slack,bind80]

Prints per class: iterations, evaluations (backward sweeps), solve_dual and solve_lq (engine +
certificate) wall/CPU time, and one backward sweep / rollout+resource / Hessian at λ* (CPU ms).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from solver.clearing import solve_lq
from solver.engine import _Dual, solve_dual
from solver.lq import build
from tests.solver.battery import battery_market


def timed(repeat, fn):
    wall = cpu = float("inf")
    for _ in range(repeat):
        w0, c0 = time.perf_counter(), time.process_time()
        value = fn()
        wall = min(wall, time.perf_counter() - w0)
        cpu = min(cpu, time.process_time() - c0)
    return wall, cpu, value


def measure(kind: str, n: int, N: int, repeat: int) -> str:
    """One row of the table for the class ``kind`` (tests/solver/battery.py), seed 1."""
    problem = build(battery_market(kind, 1, n=n, N=N))
    wd, cd, sol = timed(repeat, lambda: solve_dual(problem))
    wc, cc, _ = timed(repeat, lambda: solve_lq(problem, engine="newton"))
    dual = _Dual(problem)
    _, ws, pt = timed(repeat, lambda: dual.at(sol.prices))

    def roll():
        pt.grad = None
        return dual.primal(pt)

    _, wr, _ = timed(repeat, roll)
    _, wh, _ = timed(repeat, lambda: dual.hessian(pt))
    return (
        f"{kind:>8} {sol.iterations:>3} {sol.evaluations:>3} {wd:>9.3f} {cd:>9.3f} {wc:>10.3f} {cc:>9.3f} "
        f"{1e3 * ws:>8.2f} {1e3 * wr:>8.2f} {1e3 * wh:>8.2f}"
    )


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--n", type=int, default=300)
    parser.add_argument("--horizon", type=int, default=96)
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--classes", default="slack,bind80")
    args = parser.parse_args()
    print(f"n = {args.n}, N = {args.horizon}; load {os.getloadavg()[0]:.2f}")
    print(
        f"{'class':>8} {'it':>3} {'ev':>3} {'dual wall':>9} {'dual cpu':>9} {'clear wall':>10} {'clear cpu':>9} "
        f"{'sweep ms':>8} {'roll ms':>8} {'hess ms':>8}"
    )
    for kind in args.classes.split(","):
        print(measure(kind, args.n, args.horizon, args.repeat))


if __name__ == "__main__":
    main()
