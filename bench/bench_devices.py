"""Markets with devices (docs/devices.md): the interior engine against cvxpy + Clarabel, same run.

    .venv/bin/python bench/bench_devices.py [--sizes 300] [--horizon 96] [--classes mixed,heat-pumps,...]
                                            [--repeat 2] [--reference-repeat 1] [--reference-max 300]
    .venv/bin/python bench/bench_devices.py --quick

Classes (bench/devices_market.py, one winter day of quarter-hours with a feeder-limited grid):
``mixed`` (2/3 heat-pump buildings, 1/5 batteries, 2/15 EV sessions: 200/60/40 at n = 300),
``heat-pumps`` (all heat pumps), ``storage-heavy`` (1/3 heat pumps, 1/3 batteries, 1/3 EVs).
"interior" is solver.clear (the engine, the result and its certificate); "cvxpy" is solver.clear
with engine="cvxpy" (the build, Clarabel at tolerance 1e-10 and the certificate), its best of
``--reference-repeat``.  Both in CPU seconds of this process.  The ratio is cvxpy / interior;
the last line quotes the worst class.  Prices of devices need not be unique (docs/devices.md), so
the engines are compared on the welfare, and each answer is certified.
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np
from common import machine, timed
from devices_market import mixed_market

import solver

CLASSES = {
    "mixed": (2 / 3, 0.2, 2 / 15),
    "heat-pumps": (1.0, 0.0, 0.0),
    "storage-heavy": (1 / 3, 1 / 3, 1 / 3),
}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="300")
    parser.add_argument("--horizon", type=int, default=96)
    parser.add_argument("--classes", default=",".join(CLASSES))
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument("--reference-repeat", type=int, default=1)
    parser.add_argument("--reference-max", type=int, default=300)
    parser.add_argument("--quick", action="store_true", help="n = 30, N = 48, one repeat")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    sizes = [int(s) for s in args.sizes.split(",")]
    horizon = args.horizon
    if args.quick:
        sizes, horizon, args.repeat = [30], 48, 1
    rows = []
    for n in sizes:
        for name in args.classes.split(","):
            market = mixed_market(n, horizon=horizon, shares=CLASSES[name])
            _, cpu, result = timed(args.repeat, lambda market=market: solver.clear(market))
            row: dict[str, object] = {
                "class": name,
                "n": n,
                "N": horizon,
                "interior_cpu": cpu,
                "iterations": result.solver.iterations,
                "certified": result.certificate.certified,
                "max_price": float(np.max(result.prices)),
            }
            if n <= args.reference_max:
                _, rcpu, ref = timed(args.reference_repeat, lambda market=market: solver.clear(market, engine="cvxpy"))
                row.update(
                    cvxpy_cpu=rcpu,
                    ratio=rcpu / cpu,
                    reference_certified=ref.certificate.certified,
                    welfare_gap=abs(result.welfare - ref.welfare) / max(abs(ref.welfare), 1e-300),
                    price_gap=float(np.max(np.abs(result.prices - ref.prices)))
                    / max(float(np.max(ref.prices)), 1e-300),
                )
            rows.append(row)
            print(
                f"{name:>14} n={n:<5} N={horizon:<3} interior {cpu:7.2f} s ({row['iterations']} it, "
                f"certified {row['certified']})"
                + (
                    f"  cvxpy {row['cvxpy_cpu']:7.2f} s  ratio {row['ratio']:6.2f}x  welfare gap "
                    f"{row['welfare_gap']:.1e}  price gap {row['price_gap']:.1e}"
                    if "ratio" in row
                    else ""
                ),
                flush=True,
            )
    ratios = [(float(str(r["ratio"])), r) for r in rows if "ratio" in r]
    if ratios:
        ratio, worst = min(ratios, key=lambda item: item[0])
        print(f"worst class: {worst['class']} at n = {worst['n']}: {ratio:.2f}x cvxpy + Clarabel (target ≥ 20x)")
    if args.json:
        print(json.dumps({"machine": machine(), "rows": rows}, indent=2))
    return 0 if all(r["certified"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
