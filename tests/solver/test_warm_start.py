"""Warm starts that line up (issue 32): ``solver.clear(market, initial_prices=…)`` and the rolling
windows that start from the previous window's prices of the same intervals
(``solver.aligned_prices``).  The hint only moves where Newton starts: the same certified
equilibrium, never more than one iteration worse than a cold start, on every market class."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

import solver
from tests.solver.battery import CLASSES, battery_market
from tests.solver.markets import random_grid


def _rolling_market(kind: str, L: int) -> solver.Market:
    if kind == "grid":  # the extended dual's pieces: finite import and export limits
        base = battery_market("bind80", 11, n=8, N=L)
        return replace(base, grid=random_grid(11, L, 1.0, "both_limited"))
    return battery_market(kind, 5, n=8, N=L)


@pytest.mark.parametrize("kind", [*CLASSES, "grid"])
def test_rolling_windows_warm_started_reach_the_same_certified_prices_at_most_one_iteration_worse(kind: str) -> None:
    W, S = 24, 10
    market = _rolling_market(kind, W + S - 1)
    cold = solver.simulate_rolling(market, window=W, steps=S, warm_start=False)
    warm = solver.simulate_rolling(market, window=W, steps=S)
    assert all(warm.certified) and all(cold.certified)
    scale = float(np.max(cold.window_prices))
    np.testing.assert_allclose(warm.window_prices, cold.window_prices, rtol=0.0, atol=1e-6 * max(scale, 1e-12))
    assert np.all(warm.iterations <= cold.iterations + 1), (warm.iterations, cold.iterations)
    assert warm.iterations[0] == cold.iterations[0]  # the first window has nothing to start from
    if kind.startswith("slack"):  # unpriced windows: the aligned prices are already the answer
        assert warm.iterations[1:].sum() < cold.iterations[1:].sum()


def test_aligned_prices_are_the_previous_windows_prices_of_the_same_intervals() -> None:
    prev = np.array([0.1, 0.2, 0.3, 0.4])
    np.testing.assert_array_equal(solver.aligned_prices(prev, 1, 4), [0.2, 0.3, 0.4, 0.4])  # the new one held
    np.testing.assert_array_equal(solver.aligned_prices(prev, 2, 3), [0.3, 0.4, 0.4])
    np.testing.assert_array_equal(solver.aligned_prices(prev, 0, 2), [0.1, 0.2])
    np.testing.assert_array_equal(solver.aligned_prices(prev, 4, 3), [0.0, 0.0, 0.0])  # nothing in common: cold
    with pytest.raises(ValueError):
        solver.aligned_prices(prev, -1, 3)


def test_a_hint_never_decides_the_answer() -> None:
    """Hints far from the equilibrium (10³ × its prices, all zero, random) give the same certified prices."""
    market = battery_market("bind80", 2, n=10, N=30)
    ref = solver.clear(market)
    rng = np.random.default_rng(0)
    for hint in (1e3 * ref.prices, np.zeros(30), rng.uniform(0.0, 5.0 * ref.max_price, 30), ref.prices):
        got = solver.clear(market, initial_prices=hint)
        assert got.certificate.certified
        np.testing.assert_allclose(got.prices, ref.prices, rtol=0.0, atol=1e-6 * ref.max_price)


@pytest.mark.parametrize(
    ("hint", "rule"),
    [([0.1] * 29, "length"), ([0.1] * 29 + [-0.2], "range"), ([0.1] * 29 + [float("nan")], "range"), ("x", "numeric")],
)
def test_a_bad_hint_is_refused_naming_the_field(hint: object, rule: str) -> None:
    market = battery_market("bind80", 2, n=3, N=30)
    with pytest.raises(solver.InvalidMarketError) as info:
        solver.clear(market, initial_prices=hint)  # type: ignore[arg-type]
    assert info.value.field == "initial_prices" and info.value.rule == rule


def test_an_infinite_market_takes_no_hint() -> None:
    infinite = solver.load_market("examples/paper_infinite_s1.json")
    with pytest.raises(solver.InvalidMarketError) as info:
        solver.clear(infinite, initial_prices=[0.1])
    assert info.value.rule == "finite_horizon"
