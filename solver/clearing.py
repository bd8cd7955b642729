"""``clear(market)``: the competitive equilibrium of a market (Proposition 1).

Engines: ``"newton"`` (the default) maximises the dual by projected Newton with the exact
Hessian, vectorised Riccati recursions per agent group (:mod:`solver.engine`);
``"cvxpy"`` solves the social-welfare problem with cvxpy + Clarabel (:mod:`solver.welfare`),
the reference.  Every engine ends in
:func:`solver.equilibrium.assemble`, so every result carries the same residuals.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

from .engine import solve_dual
from .equilibrium import assemble
from .errors import InvalidMarketError
from .lq import LQProblem, build
from .model import FloatArray, Market
from .result import ClearingResult, SolverInfo
from .welfare import solve_welfare

ENGINES = ("newton", "cvxpy")
DEFAULT_ENGINE = "newton"


def solve_lq(
    problem: LQProblem,
    *,
    engine: str | None = None,
    price_threshold: float | None = None,
    warm_start: FloatArray | None = None,
    time_limit: float | None = None,
) -> ClearingResult:
    """Clear a canonical LQ problem with the named engine (``None``: the default).

    ``warm_start``: initial prices λ for the ``"newton"`` engine (ignored by ``"cvxpy"``).
    ``time_limit``: wall-time limit in seconds; exceeding it raises ``NumericalError`` with
    status ``"time_limit"``.
    """
    engine = engine or DEFAULT_ENGINE
    if engine not in ENGINES:
        raise InvalidMarketError(
            f"unknown engine '{engine}'; choose one of {', '.join(ENGINES)}", field="engine", rule="choice"
        )
    t0 = time.perf_counter()
    if engine == "newton":
        dual = solve_dual(problem, warm_start=warm_start, time_limit=time_limit)
        info = SolverInfo(
            engine="newton",
            status=dual.status,
            iterations=dual.iterations,
            seconds=time.perf_counter() - t0,
            detail={"dual_evaluations": dual.evaluations, "dual_kkt_residual": dual.residual},
        )
        return assemble(problem, dual.states, dual.inputs, dual.prices, info, price_threshold=price_threshold)
    sol = solve_welfare(problem, time_limit=time_limit)
    info = SolverInfo(
        engine="cvxpy",
        status=sol.status,
        iterations=sol.iterations,
        seconds=time.perf_counter() - t0,
        detail={"solver": "CLARABEL", "setup_seconds": sol.setup_seconds},
    )
    return assemble(problem, sol.states, sol.inputs, sol.prices, info, price_threshold=price_threshold)


def clear(
    market: Market,
    *,
    engine: str | None = None,
    terminal: Sequence[FloatArray] | None = None,
    time_limit: float | None = None,
) -> ClearingResult:
    """The competitive equilibrium (λ*, U*, E*) of a market.

    λ* are the balance-constraint multipliers of eq. ``opt_social_DLD_1``; the result
    carries the KKT residuals and the equilibrium certificate.  Infinite-horizon markets
    are cleared by :func:`solver.infinite.clear_infinite`.  ``time_limit`` bounds the wall
    time in seconds (``NumericalError`` with status ``"time_limit"`` beyond it).
    """
    if market.infinite:
        from .infinite import clear_infinite  # infinite.py builds on solve_lq

        return clear_infinite(market, engine=engine, time_limit=time_limit)
    return solve_lq(
        build(market, terminal=terminal), engine=engine, price_threshold=market.price_threshold, time_limit=time_limit
    )
