"""Cost against the number of agents: time per agent at n = 100, 1000, 10 000 (N = 96), and peak memory.

    .venv/bin/python bench/bench_scaling.py [--sizes 100,1000,10000] [--horizon 96] [--repeat 2]

Each size runs in a fresh subprocess so that its peak RSS is its own (market generation
included).  The cvxpy + Clarabel time is measured at the smallest size, in the same run,
for the ratio.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

import numpy as np
from common import best_of, peak_rss_mb
from markets import random_market

from solver.clearing import solve_lq
from solver.engine import solve_dual
from solver.errors import NumericalError
from solver.lq import build
from solver.welfare import solve_welfare


def one(n: int, N: int, repeat: int, reference: bool) -> dict[str, float]:
    t0 = time.perf_counter()
    market = random_market(n, N, seed=n)
    t_market = time.perf_counter() - t0
    t_build, problem = best_of(1, lambda: build(market))
    t_engine, sol = best_of(repeat, lambda: solve_dual(problem))
    t_clear, res = best_of(repeat, lambda: solve_lq(problem, engine="newton"))
    assert res.equilibrium.best_response_gap < 1e-8
    out = {
        "n": n,
        "market_s": t_market,
        "build_s": t_build,
        "engine_s": t_engine,
        "clear_s": t_clear,
        "iterations": sol.iterations,
        "binding": int(np.sum(sol.prices > 0)),
        "residual": sol.residual,
        "peak_rss_mb": peak_rss_mb(),
    }
    if reference:
        t0 = time.perf_counter()
        try:
            ref = solve_welfare(problem)
            out["dlam"] = float(np.max(np.abs(ref.prices - sol.prices)) / np.max(sol.prices))
        except NumericalError as exc:
            out["cvxpy_status"] = exc.status
        out["cvxpy_s"] = time.perf_counter() - t0
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="100,1000,10000")
    parser.add_argument("--horizon", type=int, default=96)
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument("--one", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--reference", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one is not None:
        print(json.dumps(one(args.one, args.horizon, args.repeat, args.reference)))
        return
    sizes = [int(s) for s in args.sizes.split(",")]
    N = args.horizon
    print(f"bench_scaling: N = {N}, d = 3, m = 2; each n in its own process (best of {args.repeat})")
    print(
        f"{'n':>6} {'iters':>5} {'engine s':>9} {'µs/agent':>9} {'clear s':>8} {'µs/agent':>9} "
        f"{'build s':>8} {'peak RSS MiB':>12}"
    )
    rows = []
    for k, n in enumerate(sizes):
        cmd = [sys.executable, __file__, "--one", str(n), "--horizon", str(N), "--repeat", str(args.repeat)]
        if k == 0:
            cmd.append("--reference")
        row = json.loads(subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.splitlines()[-1])
        rows.append(row)
        print(
            f"{n:>6} {row['iterations']:>5} {row['engine_s']:>9.3f} {1e6 * row['engine_s'] / n:>9.0f} "
            f"{row['clear_s']:>8.3f} {1e6 * row['clear_s'] / n:>9.0f} {row['build_s']:>8.2f} "
            f"{row['peak_rss_mb']:>12.0f}"
        )
    first, last = rows[0], rows[-1]
    growth = (last["clear_s"] / last["n"]) / (first["clear_s"] / first["n"])
    print(
        f"time per agent, n = {last['n']} vs n = {first['n']}: ×{growth:.2f} (clear), "
        f"×{(last['engine_s'] / last['n']) / (first['engine_s'] / first['n']):.2f} (engine); 1.0 = linear"
    )
    if "cvxpy_s" in first:
        print(
            f"n = {first['n']}: cvxpy + Clarabel {first['cvxpy_s']:.2f} s, {first['cvxpy_s'] / first['clear_s']:.1f}x "
            "the newton clear "
            + (f"(max |Δλ|/max λ = {first['dlam']:.1e})" if "dlam" in first else f"(cvxpy: {first['cvxpy_status']})")
        )


if __name__ == "__main__":
    main()
