"""λ̄ of a window's cost-to-go terminal from the window itself: the fixed point of its own mean price.

A window that ends in the cost-to-go xᵀP_i(λ̄)x + 2q_iᵀx (docs/terminal-cost.md) needs the price
λ̄ expected beyond it.  After a first run the service takes the previous run's mean firm price.
A community's first window has no such run. Its λ̄ is then the price the window itself expects:
the λ̄ at which the window, cleared with the terminal at λ̄, has the time-mean price λ̄,

    λ̄ = F(λ̄),   F(λ̄) = (1/N) Σ_{t<N} λ*_t(λ̄),

with λ*(λ̄) the equilibrium prices of the market with ``terminal_price = λ̄``.  A dearer future
makes each agent's state at N costlier (P_i(λ̄) grows with λ̄), so F is non-decreasing in the
markets measured.  F need not have a fixed point: an unstable agent (ρ(A_i) ≥ 1) must be
stabilised beyond the window at effort priced λ̄, so its terminal weight, and with it the window's
price, can grow as fast as λ̄ itself (on a short window of the paper's example, F(λ̄) > λ̄ for all
λ̄).  The price is therefore sought below the community's threshold λ†, the price it promises:

    λ̄ = min(F(λ̄), λ†),

found by the iteration λ̄_{k+1} = min(F(λ̄_k), λ†) from λ̄_0 = 0, each clearing started from the
last one's prices.  For a non-decreasing F it rises monotonically to the least fixed point of
min(F, λ†) on [0, λ†], which exists.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from .dispatch import clear
from .errors import InvalidMarketError, NumericalError
from .model import Market

#: |λ̄_{k+1} − λ̄_k| ≤ WINDOW_PRICE_TOL · max(1, λ̄_{k+1}) ends the iteration
WINDOW_PRICE_TOL = 1e-6
#: the iteration's limit; past it the last iterate is the answer, with ``converged`` false
WINDOW_PRICE_ITERATIONS = 60


@dataclass(frozen=True)
class WindowPrice:
    """λ̄ = min(F(λ̄), λ†) (module docstring): the price, the clearings it took, whether the
    iteration met its tolerance, the last step |λ̄_k − λ̄_{k−1}|, and whether λ† bounds it (F(λ̄) > λ†)."""

    price: float
    iterations: int
    converged: bool
    residual: float
    at_threshold: bool


def window_price(
    market: Market,
    *,
    engine: str | None = None,
    time_limit: float | None = None,
    tol: float = WINDOW_PRICE_TOL,
    max_iterations: int = WINDOW_PRICE_ITERATIONS,
) -> WindowPrice:
    """λ̄ with λ̄ = min((1/N) Σ_t λ*_t(λ̄), λ†) for ``market`` (its own ``terminal_price`` is
    replaced; λ† its ``price_threshold``, none: unbounded).

    ``time_limit`` bounds the wall time of all the clearings together (``NumericalError`` with
    status ``time_limit``); a clearing that is not optimal raises ``NumericalError`` with its
    status.  A market on an infinite horizon has no window end: ``InvalidMarketError``.
    """
    if market.infinite:
        raise InvalidMarketError(
            "an infinite-horizon market has no window end to price", field="terminal_price", rule="finite_horizon"
        )
    deadline = None if time_limit is None else time.monotonic() + time_limit
    upper = math.inf if market.price_threshold is None else float(market.price_threshold)
    lam, start, residual, bound = 0.0, None, math.inf, False
    for k in range(1, max_iterations + 1):
        left = None if deadline is None else deadline - time.monotonic()
        if left is not None and left <= 0:
            raise NumericalError("the terminal price's iteration ran out of time", status="time_limit")
        result = clear(market.with_terminal_price(lam), engine=engine, time_limit=left, initial_prices=start)
        if result.solver.status != "optimal":
            raise NumericalError(
                f"a clearing of the terminal price's iteration ended with status '{result.solver.status}'",
                status=result.solver.status,
            )
        prices = np.asarray(result.prices, dtype=float)
        mean = float(np.mean(prices))
        following, bound = min(mean, upper), mean > upper
        residual = abs(following - lam)
        lam, start = following, prices
        if residual <= tol * max(1.0, following):
            return WindowPrice(lam, k, True, residual, bound)
    return WindowPrice(lam, max_iterations, False, residual, bound)


__all__ = ["WINDOW_PRICE_ITERATIONS", "WINDOW_PRICE_TOL", "WindowPrice", "window_price"]
