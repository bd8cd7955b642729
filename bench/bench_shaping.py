"""δ_max, N = 24: Algorithm 1 (30 bisection steps) and the root finder on the newton engine vs Clarabel's DPP loop.

    .venv/bin/python bench/bench_shaping.py [--sizes 100,200,300] [--horizon 24] [--steps 30]
                                            [--classes binding,slack-heavy,mixed-shape]
    .venv/bin/python bench/bench_shaping.py --quick

The root finder (``solver.delta_max(method="regula-falsi")``) stops at the bisection's
bracket width; its δ_max is compared with the bisection's in units of that width (≤ 1:
the same δ_max), and its clearings (bracketing included) with the bisection's.

The reference compiles the social-welfare problem once with a cvxpy Parameter q ≥ 0
(Q_i = Q_T,i = q·I, DPP) and re-solves it with Clarabel at every bisection step; both
sides run the same bracketing (doubling from d_ϱ until λ̄* > λ†) and the same steps.
The paper's example runs with d_ϱ = 1 as in Section VI.A; the random markets of
bench/markets.py with d_ϱ = 0.5 and λ† = 0.6·λ̄*(0.5) (at q = 1 Clarabel fails outright
on the n = 300 market: "Solver 'CLARABEL' failed").
"""

from __future__ import annotations

import argparse
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import cvxpy as cp
import numpy as np
import scipy.sparse as sp
from common import peak_rss_mb, timed
from markets import ALLOCATOR, CLASSES, KERNELS, market_of

import solver
from solver.engine import solve_dual
from solver.lq import LQProblem, build

PAPER = Path(__file__).resolve().parent.parent / "examples" / "paper_finite.json"


def _blocks(problem: LQProblem, attr: str, chol: bool) -> sp.csr_matrix:
    mats: list[np.ndarray] = [np.zeros((0, 0))] * problem.n
    for g in problem.groups:
        M = np.linalg.cholesky(getattr(g, attr)) if chol else getattr(g, attr)
        for j, i in enumerate(g.index):
            mats[int(i)] = M[j]
    return sp.block_diag(mats, format="csr")


def _rows(problem: LQProblem, attr: str) -> np.ndarray:
    parts: list[np.ndarray] = [np.zeros(0)] * problem.n
    for g in problem.groups:
        for j, i in enumerate(g.index):
            parts[int(i)] = getattr(g, attr)[j]
    return np.concatenate(parts, axis=-1)


def dpp_price(market: solver.Market) -> tuple[Callable[[float], float], float]:
    """q ↦ max_t λ*_t by Clarabel on one problem compiled with a Parameter q; and the compile time."""
    t0 = time.perf_counter()
    problem = build(market)
    T = problem.T
    A, B = _blocks(problem, "A", False), _blocks(problem, "B", False)
    LR, LH = _blocks(problem, "R", True), _blocks(problem, "H", True)
    D, M = A.shape[0], B.shape[1]
    W = _rows(problem, "ubar") @ LH
    q = cp.Parameter(nonneg=True, value=1.0)
    X, U = cp.Variable((T + 1, D)), cp.Variable((T, M))
    cons = [X[0] == _rows(problem, "x0"), X[1:] == X[:-1] @ A.T + U @ B.T]
    balance = [cp.sum_squares(U[t] @ LH + W[t]) <= problem.supply[t] for t in range(T)]
    objective = q * (cp.sum_squares(X[:-1]) + cp.sum_squares(X[T])) + cp.sum_squares(U @ LR)
    prob = cp.Problem(cp.Minimize(objective), cons + balance)
    assert prob.is_dpp()

    def price(delta: float) -> float:
        q.value = delta
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            prob.solve(solver=cp.CLARABEL)
        if prob.status not in (cp.OPTIMAL, cp.OPTIMAL_INACCURATE):
            raise RuntimeError(f"Clarabel: {prob.status}")
        return max(float(np.ravel(c.dual_value)[0]) for c in balance)

    price(0.5)  # the first solve compiles the problem (canonicalisation cached for the re-solves)
    return price, time.perf_counter() - t0


class _Counted:
    """A price function that counts its calls and its completed calls."""

    def __init__(self, fn: Callable[[float], float]) -> None:
        self.fn, self.calls, self.done = fn, 0, 0

    def __call__(self, delta: float) -> float:
        self.calls += 1
        value = self.fn(delta)
        self.done += 1
        return value


def algorithm1(lam_bar: Callable[[float], float], cap: float, upper: float, steps: int) -> tuple[float, int]:
    """Algorithm 1 exactly as solver.shaping.bisection runs it: double d_ϱ, then bisect; (δ_max, solves)."""
    d, solves = upper, 1
    while lam_bar(d) <= cap:
        d *= 2.0
        solves += 1
    b = 0.0
    for _ in range(steps):
        L = 0.5 * (b + d)
        solves += 1
        if lam_bar(L) > cap:
            d = L
        else:
            b = L
    return b, solves


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="100,200,300")
    parser.add_argument("--horizon", type=int, default=24)
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument("--classes", default=",".join(CLASSES))
    parser.add_argument("--quick", action="store_true", help="n = 20, N = 12: a smoke run")
    args = parser.parse_args()
    if args.quick:
        args.sizes, args.horizon, args.repeat = "20", 12, 1
    N = args.horizon
    print(
        f"bench_shaping: δ_max, {args.steps} bisection steps or the root finder to the same bracket width "
        f"(newton: best of {args.repeat}; DPP: one run of Algorithm 1; kernels {KERNELS}, malloc {ALLOCATOR})"
    )
    print(
        f"{'market':>22} {'solves':>6} {'rf solves':>9} {'DPP s':>7} {'compile s':>9} {'bisect s':>8} {'rf s':>7} "
        f"{'DPP/bisect':>10} {'DPP/rf':>7} {'bisect/rf':>9} {'|Δδ|/width':>10} {'δ_max rf':>13} {'δ_max DPP':>13}"
    )
    cases: list[tuple[str, solver.Market, float]] = [("paper", solver.load_market(PAPER), 1.0)]
    for kind in args.classes.split(","):
        for n in (int(s) for s in args.sizes.split(",")):
            market = market_of(kind, n, N, seed=7 * n, price_threshold=None)
            top = float(np.max(solve_dual(build(market.with_uniform_q(0.5))).prices))
            cases.append((f"{kind} n={n} N={N}", market.with_price_threshold(0.6 * top), 0.5))
    cpu_rows: list[str] = []
    worst: tuple[float, float, str] | None = None
    for name, market, upper in cases:
        cap = float(market.price_threshold or 0.0)
        t_ours, c_ours, res = timed(
            args.repeat,
            lambda m=market, u=upper: solver.delta_max(m, method="bisection", initial_upper=u, steps=args.steps),
        )
        t_rf, c_rf, rf = timed(
            args.repeat,
            lambda m=market, u=upper: solver.delta_max(m, method="regula-falsi", initial_upper=u, steps=args.steps),
        )
        assert res.bracket is not None
        width = res.bracket[1] - res.bracket[0]
        moved = abs(rf.delta_max - res.delta_max) / width
        t0, c0 = time.perf_counter(), time.process_time()
        price, t_compile = dpp_price(market)
        counted = _Counted(price)
        try:
            delta_dpp, solves = algorithm1(counted, cap, upper, args.steps)
            shown = f"{delta_dpp:>13.9f}"
        except (cp.error.SolverError, RuntimeError) as exc:
            # Clarabel gave up part-way: extrapolate its time from the solves it finished
            solves = res.iterations + 1 + int(res.detail.get("doublings", 0))
            shown = f"{'failed@' + str(counted.calls):>13}"
            print(f"  ({name}: Clarabel failed at solve {counted.calls}: {exc}; DPP time extrapolated per solve)")
        t_dpp, c_dpp = time.perf_counter() - t0, time.process_time() - c0
        if counted.done < solves:
            if counted.done == 0:
                print(f"{name:>22} {solves:>6}  Clarabel failed before any bisection solve; no ratio")
                continue
            t_dpp = t_compile + (t_dpp - t_compile) * solves / counted.done
            c_dpp = c_dpp * solves / counted.done
        rf_solves = int(rf.detail["evaluations"])
        print(
            f"{name:>22} {solves:>6} {rf_solves:>9} {t_dpp:>7.2f} {t_compile:>9.2f} {t_ours:>8.3f} {t_rf:>7.3f} "
            f"{t_dpp / t_ours:>9.1f}x {t_dpp / t_rf:>6.1f}x {t_ours / t_rf:>8.1f}x {moved:>10.2f} "
            f"{rf.delta_max:>13.9f} {shown}"
        )
        cpu_rows.append(
            f"{name:>22} {c_dpp:>7.2f} {c_ours:>8.3f} {c_rf:>7.3f} {c_dpp / c_ours:>9.1f}x {c_dpp / c_rf:>6.1f}x "
            f"{c_ours / c_rf:>8.1f}x"
        )
        if name != "paper" and (worst is None or t_dpp / t_rf < worst[0]):
            worst = (t_dpp / t_rf, c_dpp / c_rf, name)
    print("the same runs in CPU time of this process (compile included):")
    print(f"{'market':>22} {'DPP s':>7} {'bisect s':>8} {'rf s':>7} {'DPP/bisect':>10} {'DPP/rf':>7} {'bisect/rf':>9}")
    print("\n".join(cpu_rows))
    if worst is not None:
        print(
            f"worst random market for the root finder: DPP/rf {worst[0]:.1f}x wall, {worst[1]:.1f}x CPU ({worst[2]}) "
            "[issue 15 target: ≥ 40x at n = 100–300, N = 24]"
        )
    print(f"peak RSS {peak_rss_mb():.0f} MiB")


if __name__ == "__main__":
    main()
