"""``solver.clear(market)``: the competitive equilibrium of any market — a finite horizon's LQ
problem by :func:`solver.clearing.solve_lq`, an infinite horizon's by
:func:`solver.infinite.clear_infinite` (which itself builds on ``solve_lq``).
"""

from __future__ import annotations

from collections.abc import Sequence

from numpy.typing import ArrayLike

from .clearing import checked_initial_prices, solve_lq
from .errors import InvalidMarketError
from .infinite import clear_infinite
from .lq import build
from .model import FloatArray, Market
from .result import ClearingResult


def clear(
    market: Market,
    *,
    engine: str | None = None,
    terminal: Sequence[FloatArray] | None = None,
    time_limit: float | None = None,
    initial_prices: ArrayLike | None = None,
) -> ClearingResult:
    """The competitive equilibrium (λ*, U*, E*) of a market.

    λ* are the balance-constraint multipliers of eq. ``opt_social_DLD_1``; the result
    carries the KKT residuals and the equilibrium certificate.  Infinite-horizon markets
    are cleared by :func:`solver.infinite.clear_infinite`.  ``time_limit`` bounds the wall
    time in seconds (``NumericalError`` with status ``"time_limit"`` beyond it).

    ``initial_prices``: a first iterate λ⁰ for the Newton engine (N values ≥ 0, currency per unit;
    e.g. the previous window's prices for the same intervals, :func:`solver.clearing.aligned_prices`).  Only where
    the dual's ascent starts: the answer is the same equilibrium to the engine's tolerance, and its
    certificate judges it as any other.  The reference engine ignores it.  A hint of the wrong
    length, or with a negative or non-finite value, raises :class:`InvalidMarketError` naming
    ``initial_prices``.
    """
    if market.infinite:
        if initial_prices is not None:
            raise InvalidMarketError(
                "initial_prices is for a finite horizon; an infinite-horizon market is cleared in closed form",
                field="initial_prices",
                rule="finite_horizon",
            )
        return clear_infinite(market, engine=engine, time_limit=time_limit)
    start = None if initial_prices is None else checked_initial_prices(initial_prices, market.horizon or 0)
    return solve_lq(
        build(market, terminal=terminal),
        engine=engine,
        price_threshold=market.price_threshold,
        time_limit=time_limit,
        warm_start=start,
    )


__all__ = ["clear"]
