"""Cost against n and N: time per agent at n = 100, 1000, 10 000 (N = 96) with peak memory, and N = 288 vs 96.

    .venv/bin/python bench/bench_scaling.py [--sizes 100,1000,10000] [--horizon 96] [--repeat 2]
                                            [--classes binding,slack-heavy,mixed-shape]
                                            [--horizon-n 300] [--horizons 96,288]
    .venv/bin/python bench/bench_scaling.py --quick

Each (class, size) runs in a fresh subprocess so that its peak RSS is its own (market
generation included).  The cvxpy + Clarabel time is measured at the smallest size, in the
same run, for the ratio.  The second table clears n = ``--horizon-n`` agents at each of
``--horizons`` and reports the cost per interval² and its exponent, log(t_288/t_96)/log 3
(2 = cost per interval² unchanged; issue 15 asks for no worse than N = 96's).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time

import numpy as np
from common import best_of, peak_rss_mb
from markets import ALLOCATOR, CLASSES, KERNELS, market_of

from solver.clearing import solve_lq
from solver.engine import solve_dual
from solver.errors import NumericalError
from solver.lq import build
from solver.welfare import solve_welfare


def one(kind: str, n: int, N: int, repeat: int, reference: bool) -> dict[str, float]:
    t0 = time.perf_counter()
    market = market_of(kind, n, N, seed=n)
    t_market = time.perf_counter() - t0
    t_build, problem = best_of(1, lambda: build(market))
    t_engine, sol = best_of(repeat, lambda: solve_dual(problem))
    c0 = time.process_time()
    t_clear, res = best_of(repeat, lambda: solve_lq(problem, engine="newton"))
    c_clear = (time.process_time() - c0) / max(1, repeat)
    assert res.equilibrium.best_response_gap < 1e-8
    out = {
        "clear_cpu_s": c_clear,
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


def _run(kind: str, n: int, N: int, repeat: int, reference: bool) -> dict[str, float]:
    cmd = [sys.executable, __file__, "--one", str(n), "--kind", kind, "--horizon", str(N), "--repeat", str(repeat)]
    if reference:
        cmd.append("--reference")
    out = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.splitlines()[-1]
    row: dict[str, float] = json.loads(out)
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="100,1000,10000")
    parser.add_argument("--horizon", type=int, default=96)
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument("--classes", default=",".join(CLASSES))
    parser.add_argument("--horizon-n", type=int, default=300, help="agents for the N = 288 vs 96 comparison")
    parser.add_argument("--horizons", default="96,288")
    parser.add_argument("--quick", action="store_true", help="small sizes and horizons: a smoke run")
    parser.add_argument("--one", type=int, help=argparse.SUPPRESS)
    parser.add_argument("--kind", default="binding", help=argparse.SUPPRESS)
    parser.add_argument("--reference", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one is not None:
        print(json.dumps(one(args.kind, args.one, args.horizon, args.repeat, args.reference)))
        return
    if args.quick:
        args.sizes, args.horizon, args.repeat, args.horizon_n, args.horizons = "20,200", 24, 1, 50, "24,72"
    sizes = [int(s) for s in args.sizes.split(",")]
    N = args.horizon
    print(
        f"bench_scaling: N = {N}; each class and n in its own process (best of {args.repeat}; "
        f"kernels {KERNELS}, malloc {ALLOCATOR})"
    )
    print(
        f"{'class':>11} {'n':>6} {'iters':>5} {'engine s':>9} {'µs/agent':>9} {'clear s':>8} {'µs/agent':>9} "
        f"{'clear CPU s':>11} {'build s':>8} {'peak RSS MiB':>12}"
    )
    notes = []
    for kind in args.classes.split(","):
        rows = []
        for k, n in enumerate(sizes):
            row = _run(kind, n, N, args.repeat, k == 0)
            rows.append(row)
            print(
                f"{kind:>11} {n:>6} {row['iterations']:>5} {row['engine_s']:>9.3f} {1e6 * row['engine_s'] / n:>9.0f} "
                f"{row['clear_s']:>8.3f} {1e6 * row['clear_s'] / n:>9.0f} {row['clear_cpu_s']:>11.3f} "
                f"{row['build_s']:>8.2f} {row['peak_rss_mb']:>12.0f}"
            )
        first, last = rows[0], rows[-1]
        growth = (last["clear_s"] / last["n"]) / (first["clear_s"] / first["n"])
        growth_cpu = (last["clear_cpu_s"] / last["n"]) / (first["clear_cpu_s"] / first["n"])
        notes.append(
            f"{kind}: time per agent, n = {last['n']} vs n = {first['n']}: ×{growth:.2f} wall, ×{growth_cpu:.2f} CPU "
            f"(clear), ×{(last['engine_s'] / last['n']) / (first['engine_s'] / first['n']):.2f} (engine); "
            f"1.0 = linear; peak RSS {last['peak_rss_mb']:.0f} MiB at n = {last['n']}"
        )
        if "cvxpy_s" in first:
            notes.append(
                f"{kind}: n = {first['n']}: cvxpy + Clarabel {first['cvxpy_s']:.2f} s, "
                f"{first['cvxpy_s'] / first['clear_s']:.1f}x the newton clear "
                + (
                    f"(max |Δλ|/max λ = {first['dlam']:.1e})"
                    if "dlam" in first
                    else f"(cvxpy: {first['cvxpy_status']})"
                )
            )
    print("\n".join(notes))
    horizons = [int(h) for h in args.horizons.split(",")]
    n = args.horizon_n
    print(f"cost against N at n = {n} (clear, CPU s; per interval² in µs)")
    print(
        f"{'class':>11} " + " ".join(f"{'N=' + str(h):>8} {'iters':>5} {'µs/N²':>7}" for h in horizons) + "  exponent"
    )
    for kind in args.classes.split(","):
        rows = [_run(kind, n, h, args.repeat, False) for h in horizons]
        cells = " ".join(
            f"{r['clear_cpu_s']:>8.3f} {r['iterations']:>5} {1e6 * r['clear_cpu_s'] / h**2:>7.2f}"
            for r, h in zip(rows, horizons, strict=True)
        )
        a, b = rows[0]["clear_cpu_s"], rows[-1]["clear_cpu_s"]
        exponent = float(np.log(b / a) / np.log(horizons[-1] / horizons[0]))
        print(f"{kind:>11} {cells}  {exponent:>8.2f}")


if __name__ == "__main__":
    main()
