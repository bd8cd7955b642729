"""The reference's polish (solver/polish.py): Newton on the KKT system of Clarabel's active set.

Properties: on random markets (plain, tracking, mixed shapes) the polished reference is
accepted and agrees with the default engine far below Clarabel's own accuracy; Newton's basin
covers a start well away from the answer; and a start whose active set is wrong is either
corrected to the equilibrium or returned unchanged with the reason — never accepted wrong.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

import solver
from solver.lq import build
from solver.polish import polish
from solver.welfare import solve_welfare
from tests.solver.markets import random_market, tracking_market

MARKETS = [
    *(("plain", s) for s in range(6)),
    *(("mixed", s) for s in range(4)),
    *(("tracking", s) for s in range(3)),
]


def market_of(kind: str, seed: int) -> solver.Market:
    if kind == "plain":
        return random_market(900 + seed, n=3 + seed % 3, N=6 + seed)
    if kind == "mixed":
        return random_market(950 + seed, n=5, N=8, shapes=((3, 2), (2, 1), (4, 3), (1, 1)))
    return tracking_market(980 + seed, N=8)


@pytest.mark.parametrize(("kind", "seed"), MARKETS)
def test_polished_reference_matches_the_engine(kind: str, seed: int) -> None:
    market = market_of(kind, seed)
    ours = solver.clear(market)
    problem = build(market)
    raw = solve_welfare(problem)
    ref = solve_welfare(problem, polish=True)
    assert ref.polish == "accepted", ref.polish
    scale = max(float(np.max(ours.prices)), 1e-12)
    polished_gap = float(np.max(np.abs(ref.prices - ours.prices))) / scale
    raw_gap = float(np.max(np.abs(np.maximum(raw.prices, 0.0) - ours.prices))) / scale
    assert polished_gap <= 1e-8, (polished_gap, raw_gap)
    assert polished_gap <= raw_gap or raw_gap <= 1e-8
    assert solver.certify(market, ref.prices).certified


def test_polish_converges_from_a_start_well_away_from_the_answer() -> None:
    market = random_market(901, n=4, N=8)
    ours = solver.clear(market)
    problem = build(market)
    raw = solve_welfare(problem)
    start = replace(raw, prices=raw.prices * 1.2, inputs=[1.05 * u for u in raw.inputs])
    polished, why = polish(problem, start)
    assert why is None
    np.testing.assert_allclose(polished.prices, ours.prices, rtol=0, atol=1e-8 * float(np.max(ours.prices)))


def test_a_wrong_active_set_is_corrected_or_refused_never_accepted_wrong() -> None:
    market = random_market(903, n=4, N=8, supply_scale=0.5)
    ours = solver.clear(market)
    assert np.count_nonzero(ours.prices > 0) >= 2
    problem = build(market)
    raw = solve_welfare(problem)
    # claim that the first priced interval is slack and that a slack one (if any) binds
    wrong = np.maximum(raw.prices, 0.0).copy()
    first = int(np.flatnonzero(ours.prices > 0)[0])
    wrong[first] = 0.0
    slack = np.flatnonzero(ours.prices == 0)
    if slack.size:
        wrong[int(slack[0])] = float(np.max(raw.prices))
    polished, why = polish(problem, replace(raw, prices=wrong))
    if why is None:
        np.testing.assert_allclose(polished.prices, ours.prices, rtol=0, atol=1e-8 * float(np.max(ours.prices)))
    else:
        assert polished.prices is wrong or np.array_equal(polished.prices, wrong)
        assert "after polishing" in why or "Newton" in why or "singular" in why
