"""solver.estimate_cost: the engine's peak memory from the dimensions alone, an upper bound on
what a clearing allocates (measured with tracemalloc) and not far above it; work scales as counted."""

from __future__ import annotations

import tracemalloc

import pytest

import solver

from .markets import random_market


@pytest.mark.parametrize(("n", "N", "shape"), [(40, 96, (8, 8)), (6, 200, (16, 12)), (3, 400, (3, 2))])
def test_estimate_bounds_the_measured_peak_of_a_clearing(n: int, N: int, shape: tuple[int, int]) -> None:
    market = random_market(3, n=n, N=N, shapes=(shape,))
    estimate = solver.estimate_cost(market)
    solver.warm_kernels()  # as a worker does when it starts: loading the compiled kernels is not the solve's
    tracemalloc.start()
    try:
        solver.clear(market)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak <= estimate.bytes <= 3 * peak, (peak, estimate.bytes)


def test_estimate_is_a_pure_function_of_the_dimensions() -> None:
    market = random_market(1, n=5, N=24, shapes=((3, 2), (4, 1)))
    by_market = solver.estimate_cost(market)
    shapes = [(a.d, a.m) for a in market.agents]
    assert solver.estimate_cost(shapes, 24) == by_market
    assert by_market.agents == 5 and by_market.d == 4 and by_market.m == 2 and by_market.horizon == 24
    # the case: 1,000 agents with d = m = 64 at N = 96 (each size allowed) needs tens of GB
    big = solver.estimate_cost([(64, 64)] * 1000, 96)
    assert big.bytes > 20 * 2**30
    # memory is one clearing's, work is summed over the solves
    thirty = solver.estimate_cost(shapes, 24, solves=30)
    assert thirty.bytes == by_market.bytes and thirty.flops == pytest.approx(30 * by_market.flops)
    # linear in the agents, but for the market's own N×N terms
    assert 1.9 * by_market.flops < solver.estimate_cost(shapes * 2, 24).flops < 2 * by_market.flops


def test_estimate_refuses_an_infinite_horizon() -> None:
    with pytest.raises(ValueError, match="finite horizon"):
        solver.estimate_cost([(3, 2)], None)
