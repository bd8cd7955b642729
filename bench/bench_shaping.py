"""Algorithm 1 (bisection, 30 steps), N = 24: the newton engine against Clarabel re-solving one DPP problem.

    .venv/bin/python bench/bench_shaping.py [--sizes 100,200,300] [--horizon 24] [--steps 30]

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
from markets import random_market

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
    args = parser.parse_args()
    N = args.horizon
    print(f"bench_shaping: Algorithm 1, {args.steps} steps (engine: best of {args.repeat}; DPP: one run)")
    print(
        f"{'market':>10} {'d_ϱ':>4} {'solves':>6} {'DPP s':>7} {'compile s':>9} {'newton s':>9} {'ratio':>7} "
        f"{'ratio w/o compile':>17} {'δ_max newton':>14} {'δ_max DPP':>14}"
    )
    cases: list[tuple[str, solver.Market, float]] = [("paper", solver.load_market(PAPER), 1.0)]
    for n in (int(s) for s in args.sizes.split(",")):
        market = random_market(n, N, seed=7 * n, price_threshold=None)
        top = float(np.max(solve_dual(build(market.with_uniform_q(0.5))).prices))
        cases.append((f"n={n} N={N}", market.with_price_threshold(0.6 * top), 0.5))
    cpu_rows: list[str] = []
    for name, market, upper in cases:
        cap = float(market.price_threshold or 0.0)
        t_ours, c_ours, res = timed(
            args.repeat,
            lambda m=market, u=upper: solver.delta_max(m, method="bisection", initial_upper=u, steps=args.steps),
        )
        t0, c0 = time.perf_counter(), time.process_time()
        price, t_compile = dpp_price(market)
        counted = _Counted(price)
        try:
            delta_dpp, solves = algorithm1(counted, cap, upper, args.steps)
            shown = f"{delta_dpp:>14.9f}"
        except (cp.error.SolverError, RuntimeError) as exc:
            # Clarabel gave up part-way: extrapolate its time from the solves it finished
            solves = res.iterations + 1 + int(res.detail.get("doublings", 0))
            shown = f"{'failed@' + str(counted.calls):>14}"
            print(f"  ({name}: Clarabel failed at solve {counted.calls}: {exc}; DPP time extrapolated per solve)")
        t_dpp, c_dpp = time.perf_counter() - t0, time.process_time() - c0
        if counted.done < solves:
            if counted.done == 0:
                print(f"{name:>10} {upper:>4} {solves:>6}  Clarabel failed before any bisection solve; no ratio")
                continue
            t_dpp = t_compile + (t_dpp - t_compile) * solves / counted.done
            c_dpp = c_dpp * solves / counted.done
        print(
            f"{name:>10} {upper:>4} {solves:>6} {t_dpp:>7.2f} {t_compile:>9.2f} {t_ours:>9.3f} {t_dpp / t_ours:>6.1f}x "
            f"{(t_dpp - t_compile) / t_ours:>16.1f}x {res.delta_max:>14.9f} {shown}"
        )
        cpu_rows.append(f"{name:>10} {c_dpp:>7.2f} {c_ours:>9.3f} {c_dpp / c_ours:>6.1f}x")
    print("the same runs in CPU time of this process (compile included):")
    print(f"{'market':>10} {'DPP s':>7} {'newton s':>9} {'ratio':>7}")
    print("\n".join(cpu_rows))
    print(f"peak RSS {peak_rss_mb():.0f} MiB")


if __name__ == "__main__":
    main()
