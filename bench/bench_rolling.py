"""Rolling windows warm-started from the previous window's prices of the same intervals (issue 32).

    .venv/bin/python bench/bench_rolling.py [--agents 300] [--window 96] [--steps 24] [--quick]

For each market class (bench/markets.py) a PT15M community is operated every interval with a
window of W intervals (``solver.simulate_rolling``), once cold (every window from λ⁰ = 0, the
baseline, same run) and once warm (``warm_start``: the previous window's prices shifted by one,
its last price held for the new interval).  Printed per class: mean Newton iterations per window
after the first, the solver's CPU per window, their ratios, and the largest price difference
between the two (the same equilibrium); the worst class is quoted against the target of at most
2.5 iterations per window on average.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from markets import CLASSES, KERNELS, market_of

import solver

TARGET = 2.5


def run(kind: str, n: int, W: int, S: int) -> dict[str, float]:
    market = market_of(kind, n, W + S - 1, seed=3)
    out: dict[str, float] = {}
    results = {}
    for warm in (False, True):
        t0 = time.process_time()
        r = solver.simulate_rolling(market, window=W, steps=S, warm_start=warm)
        cpu = time.process_time() - t0
        assert all(r.certified), f"{kind}: a window was not certified"
        key = "warm" if warm else "cold"
        out[f"{key}_iterations"] = float(np.mean(r.iterations[1:]))
        out[f"{key}_cpu"] = cpu / S
        results[key] = r
    scale = float(np.max(results["cold"].window_prices)) or 1.0
    difference = np.abs(results["warm"].window_prices - results["cold"].window_prices)
    out["price_difference"] = float(np.max(difference)) / scale
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, default=300)
    parser.add_argument("--window", type=int, default=96)
    parser.add_argument("--steps", type=int, default=24)
    parser.add_argument("--quick", action="store_true", help="30 agents, 8 steps")
    args = parser.parse_args()
    n, S = (30, 8) if args.quick else (args.agents, args.steps)
    W = args.window
    print(f"rolling windows: n = {n}, W = {W}, {S} steps, kernels {KERNELS}")
    head = ("cold it", "warm it", "ratio", "cold ms", "warm ms", "ratio", "Δλ/max")
    print(f"{'class':<12} " + " ".join(f"{h:>{6 if h == 'ratio' else 8}}" for h in head))
    worst = ("", 0.0)
    for kind in CLASSES:
        r = run(kind, n, W, S)
        it_ratio = f"{r['cold_iterations'] / r['warm_iterations']:5.1f}×" if r["warm_iterations"] else "    ∞"
        cpu_ratio = r["cold_cpu"] / r["warm_cpu"]
        print(
            f"{kind:<12} {r['cold_iterations']:8.2f} {r['warm_iterations']:8.2f} {it_ratio} "
            f"{1e3 * r['cold_cpu']:8.1f} {1e3 * r['warm_cpu']:8.1f} {cpu_ratio:5.1f}× {r['price_difference']:8.1e}"
        )
        if r["warm_iterations"] >= worst[1]:
            worst = (kind, r["warm_iterations"])
    verdict = "met" if worst[1] <= TARGET else "not met"
    print(f"worst class: {worst[0]}, {worst[1]:.2f} iterations per warm window (target ≤ {TARGET}): {verdict}")


if __name__ == "__main__":
    main()
