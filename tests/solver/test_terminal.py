"""The terminal cost-to-go (solver.terminal, Market.terminal_price): P_i(λ̄) solves the priced
DARE, and a window that ends with it acts as if the world went on at λ̄ (the principle of
optimality); markets with it clear, certify and agree with the reference; δ_max evaluates the
same markets it caps."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg as sla

import solver
from solver.lq import build
from solver.riccati import best_response
from solver.terminal import cost_to_go
from tests.solver.markets import random_market, tracking_market


@pytest.mark.parametrize("price", [0.0, 0.5, 10.0])
def test_cost_to_go_solves_the_priced_dare_for_every_agent(price: float) -> None:
    problem = build(random_market(7, n=40, N=3, shapes=((3, 2), (2, 1), (4, 3))))
    for g in problem.groups:
        P = cost_to_go(g.A, g.B, g.Q, g.R, g.H, price)
        for j in range(g.k):
            A, B, Q, R = g.A[j], g.B[j], g.Q[j], g.R[j] + price * g.H[j]
            S = R + B.T @ P[j] @ B
            residual = A.T @ P[j] @ A + Q - A.T @ P[j] @ B @ np.linalg.solve(S, B.T @ P[j] @ A) - P[j]
            assert np.max(np.abs(residual)) <= 1e-9 * np.max(np.abs(P[j]))
            K = -np.linalg.solve(S, B.T @ P[j] @ A)
            assert np.max(np.abs(np.linalg.eigvals(A + B @ K))) < 1.0  # the stabilising solution
            np.testing.assert_allclose(P[j], sla.solve_discrete_are(A, B, Q, R), rtol=1e-8, atol=0.0)
            np.testing.assert_allclose(P[j], P[j].T)


def test_cost_to_go_whose_batched_doubling_breaks_down_solves_each_agent_alone_or_names_it() -> None:
    """At λ̄ = 3·10¹⁸ the paper's agents' batched doubling meets a singular step (numpy's
    LinAlgError): each agent is then tried alone, and one that no method solves accurately is a
    NumericalError naming it, never an internal error."""
    g = build(solver.load_market("examples/paper_finite.json")).groups[0]
    with pytest.raises(solver.NumericalError) as info:
        cost_to_go(g.A, g.B, g.Q, g.R, g.H, 3e18, names=tuple(f"b{j + 1}" for j in range(g.k)))
    assert info.value.status in {"dare_failed", "dare_inaccurate"} and "agent 'b" in str(info.value)


def test_cost_to_go_does_not_depend_on_the_unit_of_money() -> None:
    g = build(random_market(8, n=10, N=2)).groups[0]
    base = cost_to_go(g.A, g.B, g.Q, g.R, g.H, 0.3)
    for f in (1e-6, 1e6):  # Q, R and λ̄ in a unit of money f times as large: P scales by f
        np.testing.assert_allclose(cost_to_go(g.A, g.B, f * g.Q, f * g.R, g.H, f * 0.3), f * base, rtol=1e-9)


@pytest.mark.parametrize("price", [0.0, 0.8])
def test_a_window_ending_in_its_cost_to_go_acts_as_if_the_world_went_on_at_that_price(price: float) -> None:
    """At prices λ̄ for ever, the best response over N = 8 with terminal P(λ̄) is the first 8
    intervals of the best response over N = 400 (the principle of optimality), to 1e-9; with the
    stage terminal Q it is not: the last interval's input is off (the window's end cuts the effort)."""
    base = random_market(3, n=5, N=8, shapes=((3, 2), (2, 1)))
    long = solver.Market(agents=tuple(replace(a, supply=np.resize(a.supply, 400)) for a in base.agents), horizon=400)
    far = best_response(build(long), np.full(400, price))
    carried = best_response(build(base.with_terminal_price(price)), np.full(8, price))
    stage = best_response(build(base), np.full(8, price))
    for (Xf, Uf), (Xc, Uc), (_, Us) in zip(far, carried, stage, strict=True):
        scale = float(np.max(np.abs(Uf[:8])))
        np.testing.assert_allclose(Uc, Uf[:8], rtol=0.0, atol=1e-9 * scale)
        np.testing.assert_allclose(Xc, Xf[:9], rtol=0.0, atol=1e-9 * float(np.max(np.abs(Xf[:9]))))
        assert np.max(np.abs(Us[-1] - Uf[7])) > 1e-5 * scale  # ≥ 10⁴ times the match above, at the end


@pytest.mark.parametrize("price", [0.3, 2.0])
def test_a_tracking_agent_ending_in_its_cost_to_go_acts_as_if_the_world_went_on_at_that_price(price: float) -> None:
    """Tracking agents (x̄ ≠ 0, constant ū): with the terminal cost xᵀP(λ̄)x + 2qᵀx the best response
    over N = 8 at prices λ̄ is the first 8 intervals of the one over N = 400, to 1e-9; without the
    linear term q (the quadratic part alone) the end of the window is off."""
    base = tracking_market(4, n=5, N=8)
    long = solver.Market(agents=tuple(replace(a, supply=np.resize(a.supply, 400)) for a in base.agents), horizon=400)
    far = best_response(build(long), np.full(400, price))
    problem = build(base.with_terminal_price(price))
    assert all(np.any(g.qT) for g in problem.groups)
    carried = best_response(problem, np.full(8, price))
    quadratic = replace(problem, groups=tuple(replace(g, qT=np.zeros_like(g.qT)) for g in problem.groups))
    without = best_response(quadratic, np.full(8, price))
    for (Xf, Uf), (Xc, Uc), (_, Uq) in zip(far, carried, without, strict=True):
        scale = float(np.max(np.abs(Uf[:8])))
        np.testing.assert_allclose(Uc, Uf[:8], rtol=0.0, atol=1e-9 * scale)
        np.testing.assert_allclose(Xc, Xf[:9], rtol=0.0, atol=1e-9 * float(np.max(np.abs(Xf[:9]))))
        assert np.max(np.abs(Uq - Uf[:8])) > 1e-5 * scale


def test_a_tracking_market_with_its_cost_to_go_clears_certified_and_agrees_with_the_reference() -> None:
    """The linear terminal term is in every path: the Newton engine (certified), the cvxpy + Clarabel
    reference and its KKT polish agree on the prices; dropping the term changes them."""
    market = tracking_market(6, n=6, N=10).with_terminal_price(0.8)
    ours = solver.clear(market)
    assert ours.certificate.certified and ours.solver.engine == "newton"
    ref = solver.clear(market, engine="cvxpy")  # Clarabel, then its KKT polish
    assert ref.certificate.certified
    np.testing.assert_allclose(ours.prices, ref.prices, rtol=1e-6, atol=1e-7 * ours.max_price)
    problem = build(market)
    quadratic = replace(problem, groups=tuple(replace(g, qT=np.zeros_like(g.qT)) for g in problem.groups))
    from solver.engine import solve_dual

    assert np.max(np.abs(solve_dual(quadratic).prices - ours.prices)) > 1e-4 * ours.max_price
    from solver.shaping import _uniform_q_price

    for delta in (0.05, 0.4):  # δ_max's λ̄*(δ) rebuilds P_i and q_i at Q_i = δ·I as build() does
        direct = solver.clear(market.with_uniform_q(delta)).max_price
        assert _uniform_q_price(market, None)(delta) == pytest.approx(direct, rel=1e-8)


def test_a_market_with_a_terminal_cost_to_go_clears_certified_and_agrees_with_the_reference() -> None:
    market = random_market(5, n=6, N=12, shapes=((3, 2), (2, 1)), supply_scale=0.1).with_terminal_price(0.4)
    ours = solver.clear(market)
    assert ours.certificate.certified and ours.solver.engine == "newton"
    ref = solver.clear(market, engine="cvxpy")
    assert ref.certificate.certified
    np.testing.assert_allclose(ours.prices, ref.prices, rtol=1e-5, atol=1e-6 * ours.max_price)
    stage = solver.clear(replace(market, terminal_price=None))
    assert not np.allclose(stage.prices, ours.prices)  # the terminal weight is in the problem solved


def test_delta_max_evaluates_the_market_it_caps_with_its_terminal_cost_to_go() -> None:
    """λ̄*(δ) inside the search (the Newton engine on the built problem, Q_i = δ·I) uses the cost-to-go
    at δ·I, as ``solver.clear`` of the market with q = δ does; Theorems 2 and 3 are stated for the
    stage terminal weight and refuse the market."""
    from solver.shaping import _uniform_q_price

    paper = solver.load_market("examples/paper_finite.json").with_terminal_price(2.0)
    # b3's A is unstable (spectral radius 1.076): its cost-to-go stabilises it at every q, so at q → 0
    # the price stays ~20.7 > λ† = 20: no cap reaches λ†, and the cause says it is the terminal cost
    with pytest.raises(solver.ThresholdUnreachableError) as unreachable:
        solver.delta_max(paper)
    assert {o.cause for o in unreachable.value.over} == {"terminal"}
    assert solver.delta_max(replace(paper, terminal_price=None), method="bisection").delta_max > 0  # the stage weight
    market = paper.with_price_threshold(40.0)
    for delta in (0.01, 0.05):
        direct = solver.clear(market.with_uniform_q(delta)).max_price
        assert _uniform_q_price(market, None)(delta) == pytest.approx(direct, rel=1e-9)
    result = solver.delta_max(market)
    assert solver.clear(market.with_uniform_q(result.delta_max)).max_price <= market.price_threshold * (1 + 1e-6)  # type: ignore[operator]
    for method in ("theorem2", "theorem3"):
        with pytest.raises(solver.InvalidMarketError, match="stage terminal weight") as info:
            solver.delta_max(market, method=method)
        assert info.value.field == "method" and info.value.rule == "terminal"


def test_terminal_price_is_checked_at_the_boundary_and_read_from_scenario_files() -> None:
    market = random_market(1, n=2, N=4)
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(solver.InvalidMarketError) as info:
            market.with_terminal_price(bad)
        assert info.value.field == "terminal_price" and info.value.rule == "range"
    infinite = solver.load_market("examples/paper_infinite_s1.json")
    with pytest.raises(solver.InvalidMarketError) as info:
        infinite.with_terminal_price(0.5)
    assert info.value.rule == "finite_horizon"
    import json

    data = json.loads(Path("examples/paper_finite.json").read_text(encoding="utf-8"))
    assert solver.market_from_dict({**data, "terminal_price": 1.5}).terminal_price == 1.5
    with pytest.raises(solver.InvalidMarketError) as info:
        solver.market_from_dict({**data, "terminal_price": "high"})
    assert info.value.field == "terminal_price"


@pytest.mark.parametrize("engine", ["newton", "cvxpy"])
def test_a_windows_own_terminal_price_is_a_fixed_point_of_its_mean_price(engine: str) -> None:
    """solver.window_price: cleared with its terminal at λ̄, the window's time-mean price is λ̄ again
    (to the iteration's tolerance), λ̄ lies below λ†, and it is not the zero-price cost-to-go's mean."""
    market = random_market(5, n=6, N=12, shapes=((3, 2), (2, 1)), supply_scale=0.1).with_price_threshold(50.0)
    own = solver.window_price(market, engine=engine)
    assert own.converged and not own.at_threshold and 0.0 < own.price < 50.0
    mean = float(np.mean(solver.clear(market.with_terminal_price(own.price), engine=engine).prices))
    assert mean == pytest.approx(own.price, rel=1e-5)
    zero = float(np.mean(solver.clear(market.with_terminal_price(0.0)).prices))
    assert abs(zero - own.price) > 1e-5 * own.price  # the terminal at λ̄ is in the problem solved
    tracking = tracking_market(2, N=10, price_threshold=100.0)
    found = solver.window_price(tracking, engine=engine)
    assert found.converged
    assert float(np.mean(solver.clear(tracking.with_terminal_price(found.price), engine=engine).prices)) == (
        pytest.approx(found.price, rel=1e-5, abs=1e-9)
    )


def test_a_windows_own_terminal_price_stops_at_the_threshold_where_the_end_price_outgrows_it() -> None:
    """The paper's b3 is unstable: stabilising it beyond a short window costs effort at λ̄, so the
    window's mean price grows at least as fast as λ̄ and F(λ̄) = λ̄ has no root below λ†; λ̄ = λ†,
    where the window's mean price is above λ†.  Without λ† the search is unbounded; on an infinite
    horizon there is no window end; a zero time limit stops it."""
    paper = solver.load_market("examples/paper_finite.json")
    short = replace(paper, agents=tuple(replace(a, supply=a.supply[:4]) for a in paper.agents), horizon=4)
    own = solver.window_price(short)
    threshold = short.price_threshold
    assert threshold is not None and own.at_threshold and own.converged and own.price == threshold
    assert float(np.mean(solver.clear(short.with_terminal_price(threshold)).prices)) > threshold
    with pytest.raises(solver.InvalidMarketError) as info:
        solver.window_price(solver.load_market("examples/paper_infinite_s1.json"))
    assert info.value.rule == "finite_horizon"
    with pytest.raises(solver.NumericalError) as limit:
        solver.window_price(short, time_limit=0.0)
    assert limit.value.status == "time_limit"
