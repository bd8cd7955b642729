"""The paper's finite-horizon example (Section VI.A), reproduced figure by figure."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import solver


@pytest.fixture(scope="module")
def market(paper_finite_path: Path) -> solver.Market:
    return solver.load_market(paper_finite_path)


def test_clear_paper_q0024_max_price_is_threshold_at_t3(market: solver.Market) -> None:
    r = solver.clear(market.with_uniform_q(0.024))
    assert r.argmax_t == 3
    assert r.max_price == pytest.approx(20.0, abs=0.05)
    assert np.all(r.prices >= 0)


def test_clear_paper_theorem3_cap_gives_price_008(market: solver.Market) -> None:
    r = solver.clear(market.with_uniform_q(0.00018))
    assert r.max_price == pytest.approx(0.08, abs=0.005)


def test_clear_paper_lambda_bar_at_one(market: solver.Market) -> None:
    r = solver.clear(market.with_uniform_q(1.0))
    assert r.max_price == pytest.approx(835.9, abs=0.1)


def test_delta_max_theorems_match_paper(market: solver.Market) -> None:
    assert solver.delta_max(market, method="theorem2").delta_max == pytest.approx(0.00017, abs=0.000005)
    assert solver.delta_max(market, method="theorem3").delta_max == pytest.approx(0.00018, abs=0.000005)
    assert solver.delta_max(market, "theorem3").delta_max > solver.delta_max(market, "theorem2").delta_max


def test_delta_max_bisection_30_steps_gives_0024(market: solver.Market) -> None:
    r = solver.delta_max(market, method="bisection", initial_upper=1.0, steps=30)
    assert r.delta_max == pytest.approx(0.024, abs=0.0001)
    assert r.initial_upper == 1.0
    assert r.iterations == 30
    assert r.lambda_bar is not None and r.lambda_bar <= 20.0
    assert r.lambda_bar == pytest.approx(20.0, rel=1e-3)
    b, d = r.bracket or (0.0, 0.0)
    assert b == r.delta_max and d - b <= 1.0 / 2**29
