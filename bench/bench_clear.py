"""One clearing, n agents, N = 96, every market class: the newton engine against cvxpy + Clarabel, same run.

    .venv/bin/python bench/bench_clear.py [--sizes 300,1000] [--horizon 96] [--repeat 3]
                                          [--classes binding,slack-heavy,mixed-shape] [--reference-max 300]
                                          [--reference-repeat 2] [--processes 1]
    .venv/bin/python bench/bench_clear.py --quick

Random well-posed markets of each class of bench/markets.py (binding at ~80 % of the
intervals; slack-heavy, ~1/4 binding; mixed shapes d ≤ 6, m ≤ 4).  The reference is
solver.welfare.solve_welfare: the vectorised sparse cvxpy build (one second-order cone per
interval) and the Clarabel solve, the best of ``--reference-repeat`` runs (2) per market for
n ≤ ``--reference-max`` (at n = 1000 it takes a minute per market): timing it once, against
the engine's best of ``--repeat``, favoured the engine by the reference's run-to-run spread
(the first run also imported cvxpy).  "engine" is solver.engine.solve_dual (prices and
schedules, KKT residual ≤ 1e-10·max C); "clear" is solver.clearing.solve_lq, which adds
solver.equilibrium.assemble (trades, payoffs, KKT residuals and the certificate,
solver.certify), as solver.clear does.  "cert/it" is the certificate's cost
(solver.certificate.certify_problem at λ*) in engine Newton iterations (engine time /
iterations); "cert %" its share of the clear's CPU time, and "cert+Z %" the same share when
every unpriced interval carries a rounding-level price (10⁻¹² of the largest), so the
certificate's exact complementarity test makes its one extra evaluation (its worst case; the
Newton engine's zeros never need it).  Ratios are reported in wall time and in CPU time of this process; the last
lines give the worst class at each size and the issue-15 targets.  With ``--processes P`` the
engine and the clear are timed in this process and in P − 1 fresh ones (``make bench``: 3), and
the median of their best times is reported, with the spread: the same code runs up to ~40 %
apart from one process to the next on these cores, which one process cannot average out.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time

import numpy as np
from common import peak_rss_mb, timed
from markets import ALLOCATOR, CLASSES, KERNELS, market_of

from solver.certificate import certify_problem
from solver.clearing import solve_lq
from solver.engine import NewtonSolution, solve_dual
from solver.errors import NumericalError
from solver.lq import LQProblem, build
from solver.result import ClearingResult
from solver.welfare import solve_welfare


def _timings(problem: LQProblem, repeat: int) -> tuple[dict[str, list[float]], NewtonSolution, ClearingResult]:
    """The engine's and the clear's best (wall, CPU) of ``repeat`` on ``problem``, and their last results."""
    t_engine, c_engine, sol = timed(repeat, lambda: solve_dual(problem))
    t_clear, c_clear, res = timed(repeat, lambda: solve_lq(problem, engine="newton"))
    return {"engine": [t_engine, c_engine], "clear": [t_clear, c_clear]}, sol, res


def _in_fresh_processes(kind: str, n: int, N: int, repeat: int, count: int) -> list[dict[str, list[float]]]:
    """:func:`_timings` in ``count`` fresh processes, one after another (each loads the kernels, as a
    worker's solve process does when it starts, before it times anything)."""
    out = []
    for _ in range(count):
        done = subprocess.run(
            [sys.executable, __file__, "--child", f"{kind},{n},{N},{repeat}"],
            capture_output=True,
            text=True,
            check=True,
        )
        out.append(json.loads(done.stdout.strip().splitlines()[-1]))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="300,1000", help="comma-separated numbers of agents")
    parser.add_argument("--horizon", type=int, default=96)
    parser.add_argument("--repeat", type=int, default=3, help="best of this many runs of the engine")
    parser.add_argument("--classes", default=",".join(CLASSES), help="comma-separated market classes")
    parser.add_argument("--reference-max", type=int, default=300, help="run cvxpy + Clarabel up to this n")
    parser.add_argument(
        "--reference-repeat", type=int, default=2, help="best of this many runs of cvxpy + Clarabel (one: a smoke run)"
    )
    parser.add_argument(
        "--processes",
        type=int,
        default=1,
        help="time the engine and the clear in this many processes, this one and fresh ones, and report "
        "the median of their best times (the same code runs up to ~40 %% apart from one process to the next)",
    )
    parser.add_argument("--quick", action="store_true", help="n = 50, N = 24, one run: a smoke run")
    parser.add_argument("--child", help=argparse.SUPPRESS)  # kind,n,N,repeat: one process's timings, as JSON
    args = parser.parse_args()
    if args.child:
        kind, n_s, N_s, repeat_s = args.child.split(",")
        print(json.dumps(_timings(build(market_of(kind, int(n_s), int(N_s), seed=int(n_s))), int(repeat_s))[0]))
        return
    if args.quick:
        args.sizes, args.horizon, args.repeat, args.reference_repeat = "50", 24, 1, 1
    N = args.horizon
    classes = args.classes.split(",")
    print(
        f"bench_clear: one clearing, N = {N}, classes {', '.join(classes)} "
        f"(best of {args.repeat} for the engine, of {args.reference_repeat} for cvxpy up to n = {args.reference_max}; "
        f"kernels {KERNELS}, malloc {ALLOCATOR})"
        + (f"; engine and clear: the median of {args.processes} processes' best" if args.processes > 1 else "")
    )
    print(
        f"{'class':>11} {'n':>5} {'binding':>7} {'iters':>5} {'evals':>5} {'cvxpy s':>8} {'engine s':>8} "
        f"{'clear s':>7} {'cert/it':>7} {'cvxpy/engine':>12} {'cvxpy/clear':>11} {'max|Δλ|/maxλ':>13}"
    )
    cpu_rows: list[str] = []
    ratios: dict[int, list[tuple[float, float, str]]] = {}
    clear_cpu: dict[tuple[str, int], float] = {}
    spread: dict[tuple[str, int], tuple[float, float]] = {}  # the processes' clear CPU s, lowest and highest
    shares: list[tuple[float, float, str, int]] = []  # the certificate's share of a clear: at λ*, with Z
    for n in (int(s) for s in args.sizes.split(",")):
        for kind in classes:
            problem = build(market_of(kind, n, N, seed=n))
            own, sol, res = _timings(problem, args.repeat)
            assert res.equilibrium.best_response_gap < 1e-8 and res.certificate.certified
            runs = [own, *_in_fresh_processes(kind, n, N, args.repeat, args.processes - 1)]
            t_engine, c_engine, t_clear, c_clear = (
                statistics.median(r[part][i] for r in runs) for part in ("engine", "clear") for i in (0, 1)
            )
            if len(runs) > 1:
                spread[(kind, n)] = (min(r["clear"][1] for r in runs), max(r["clear"][1] for r in runs))
            _, c_cert, _ = timed(args.repeat, lambda p=problem, lam=sol.prices: certify_problem(p, lam))
            cert_per_it = c_cert / (c_engine / max(sol.iterations, 1))
            rounding = np.where(sol.prices > 0.0, sol.prices, 1e-12 * float(np.max(sol.prices)))
            _, c_cert_z, (cert_z, _) = timed(args.repeat, lambda p=problem, lam=rounding: certify_problem(p, lam))
            assert cert_z.certified, cert_z.summary()
            share = (c_cert / c_clear, c_cert_z / (c_clear - c_cert + c_cert_z))
            shares.append((*share, kind, n))
            clear_cpu[(kind, n)] = c_clear
            t_cvx = c_cvx = float("nan")
            agree = f"{'-':>13}"
            if n <= args.reference_max:
                t_cvx = c_cvx = float("inf")
                for _ in range(max(1, args.reference_repeat)):  # the best of R, as the engine's best of --repeat
                    t0, c0 = time.perf_counter(), time.process_time()
                    try:
                        ref = solve_welfare(problem)
                        agree = f"{float(np.max(np.abs(ref.prices - sol.prices))) / float(np.max(sol.prices)):>13.1e}"
                    except NumericalError as exc:  # Clarabel does not always reach 'optimal' at these sizes
                        agree = f"{exc.status:>13}"
                    t_cvx, c_cvx = min(t_cvx, time.perf_counter() - t0), min(c_cvx, time.process_time() - c0)
                ratios.setdefault(n, []).append((t_cvx / t_clear, c_cvx / c_clear, kind))
            ran = n <= args.reference_max

            def ratio(a: float, b: float, w: int, ran: bool = ran) -> str:
                return f"{a / b:>{w - 1}.1f}x" if ran else f"{'-':>{w}}"

            cvx_w = f"{t_cvx:>8.2f}" if ran else f"{'-':>8}"
            cvx_c = f"{c_cvx:>8.2f}" if ran else f"{'-':>8}"
            print(
                f"{kind:>11} {n:>5} {int(np.sum(sol.prices > 0)):>3}/{N:<3} {sol.iterations:>5} {sol.evaluations:>5} "
                f"{cvx_w} {t_engine:>8.3f} {t_clear:>7.3f} {cert_per_it:>7.2f} "
                f"{ratio(t_cvx, t_engine, 12)} {ratio(t_cvx, t_clear, 11)} {agree}"
            )
            cpu_rows.append(
                f"{kind:>11} {n:>5} {cvx_c} {c_engine:>8.3f} {c_clear:>7.3f} {c_cert:>7.3f} "
                f"{100 * share[0]:>6.1f} {100 * share[1]:>8.1f} "
                f"{ratio(c_cvx, c_engine, 12)} {ratio(c_cvx, c_clear, 11)}"
            )
    print(
        "the same runs in CPU time of this process (less sensitive to other jobs on the cores):"
        if args.processes <= 1
        else f"the same runs in CPU time of each process (less sensitive to other jobs on the cores; "
        f"engine and clear: the median of {args.processes} processes):"
    )
    print(
        f"{'class':>11} {'n':>5} {'cvxpy s':>8} {'engine s':>8} {'clear s':>7} {'cert s':>7} "
        f"{'cert %':>6} {'cert+Z %':>8} {'cvxpy/engine':>12} {'cvxpy/clear':>11}"
    )
    print("\n".join(cpu_rows))
    if spread:
        print(
            f"clear CPU s, lowest–highest of the {args.processes} processes: "
            + ", ".join(f"{kind} n = {n} {lo:.3f}–{hi:.3f}" for (kind, n), (lo, hi) in spread.items())
        )
    # the targets of issue 15 for the kernels this run used (markets.KERNELS)
    compiled = KERNELS != "numpy"
    ratio_target = "≥ 150x every class with the compiled kernels" if compiled else "≥ 50x every class (numpy)"
    time_target = "≤ 0.15 s with the compiled kernels" if compiled else "≤ 0.35 s numpy"
    for n, rows in ratios.items():
        wall = min(rows)
        cpu = min(rows, key=lambda r: r[1])
        print(
            f"worst class at n = {n}: cvxpy/clear {wall[0]:.1f}x wall ({wall[2]}), {cpu[1]:.1f}x CPU ({cpu[2]}) "
            f"[issue 15 target: {ratio_target} at n = 300, N = 96]"
        )
    at, z = max(shares), max(shares, key=lambda r: r[1])
    print(
        f"certificate's share of a clear (CPU), worst class: {100 * at[0]:.1f} % at λ* ({at[2]} n = {at[3]}), "
        f"{100 * z[1]:.1f} % with the exact test's extra evaluation ({z[2]} n = {z[3]}) [issue 29 target: ≤ 25 %]"
    )
    for (kind, n), c in clear_cpu.items():
        if kind == "slack-heavy" and n == 1000:
            print(f"slack-heavy n = 1000: clear {c:.3f} s CPU [issue 15 target: {time_target}]")
    print(f"peak RSS {peak_rss_mb():.0f} MiB")


if __name__ == "__main__":
    main()
