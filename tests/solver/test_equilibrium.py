"""Proposition 1 and 2, Lemma 1 and the equilibrium certificate on seeded random markets."""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest

import solver
from solver.lq import build
from solver.riccati import best_response
from tests.solver.markets import random_market

SEEDS = range(8)


@pytest.mark.parametrize("engine", solver.ENGINES)
@pytest.mark.parametrize("seed", SEEDS)
def test_clear_random_market_satisfies_lemma1_prop2(seed: int, engine: str) -> None:
    market = random_market(seed, n=3 + seed % 3, N=6 + seed, shapes=((3, 2), (2, 1), (4, 2)))
    r = solver.clear(market, engine=engine)
    C = market.total_supply()
    scale = max(1.0, r.max_price)
    # Lemma 1: prices are non-negative
    assert np.all(r.prices >= 0)
    # Proposition 2: positive price => demand equals supply
    pos = r.prices > 1e-4 * scale
    assert np.allclose(r.demand[pos], C[pos], rtol=1e-5, atol=1e-6)
    # feasibility: demand never exceeds supply
    assert np.all(r.demand <= C * (1 + 1e-6) + 1e-9)
    eq = r.equilibrium
    # the balance of the physical trades (Σ e = 0 where λ > 0): exact for the Newton engine, the
    # interior point's stopping rule (1e-10 of each residual's scale) and Clarabel's feasibility tolerance
    tol = {"newton": 1e-9, "interior": 1e-8, "cvxpy": 1e-5}[engine]
    assert eq.balance_residual < tol * float(np.max(C))
    assert eq.complementarity_residual < 1e-5
    tol = 1e-5 if engine == "cvxpy" else 1e-8
    assert eq.payoff_gap < tol
    assert eq.best_response_gap < (5e-4 if engine == "cvxpy" else 1e-8)
    assert r.kkt.max < (1e-3 if engine == "cvxpy" else 1e-8)
    assert r.solver.status == "optimal"


@pytest.mark.parametrize("engine", solver.ENGINES)
@pytest.mark.parametrize("seed", [42, 43, 44])
def test_trades_are_physical_and_pay_as_eq_e_3(seed: int, engine: str) -> None:
    market = random_market(seed, n=4, N=7)
    r = solver.clear(market, engine=engine)
    E = np.array([a.trades for a in r.agents])
    h = np.array([a.resource_use for a in r.agents])
    a = market.supply_matrix()
    zero = r.prices <= 1e-6 * max(1.0, r.max_price)
    assert np.any(zero) and not np.all(zero)  # both kinds of interval are covered
    # physical trades e_i = a_i − h_i; where λ_t = 0 the surplus Σ e_i(t) ≥ 0 is disposed of
    np.testing.assert_array_equal(E, a - h)
    assert np.all(E.sum(axis=0) >= -1e-9)
    # the payments are the ones of the paper's redistributed trades (eq. eq_e_3): where λ_t > 0
    # the balance binds, so (Σh − Σa)/n vanishes there, and where λ_t = 0 nothing is paid
    paper = a - h + (h.sum(0) - a.sum(0)) / market.n
    lam = r.prices
    P = np.array([o.payments for o in r.agents])
    np.testing.assert_allclose(P, E * lam, rtol=0, atol=0)
    np.testing.assert_allclose(P, paper * lam, rtol=0, atol=1e-5 * max(1.0, r.max_price) * float(a.sum(0).max()))
    assert [o.payment_total for o in r.agents] == pytest.approx(P.sum(axis=1).tolist(), rel=1e-12, abs=1e-15)
    # the payments cancel: total payoff = welfare
    assert sum(o.payoff for o in r.agents) == pytest.approx(r.welfare, rel=1e-7, abs=1e-7)
    assert r.equilibrium.balance_residual < (1e-5 if engine == "cvxpy" else 1e-9) * float(a.sum(0).max())


def test_abundant_supply_gives_zero_prices() -> None:
    market = random_market(3, n=3, N=5, supply_scale=1e6)
    r = solver.clear(market)
    assert r.max_price < 1e-6
    assert not np.any(r.binding)


@pytest.mark.parametrize("seed", range(4))
def test_riccati_best_response_matches_cvxpy(seed: int) -> None:
    """At fixed prices each agent's LQR solved by the Riccati recursion equals a direct cvxpy solve."""
    market = random_market(100 + seed, n=2, N=7, shapes=((3, 2), (2, 2)))
    rng = np.random.default_rng(seed)
    lam = rng.uniform(0.0, 5.0, size=7)
    lam[::3] = 0.0
    prob = build(market)
    br = best_response(prob, lam)
    for agent, (Xr, Ur) in zip(market.agents, br, strict=True):
        x = cp.Variable((8, agent.d))
        u = cp.Variable((7, agent.m))
        cost = cp.sum_squares(x @ np.linalg.cholesky(agent.Q))
        for t in range(7):
            cost += cp.quad_form(u[t], agent.R + lam[t] * agent.H)
        cons = [x[0] == agent.x0, x[1:] == x[:-1] @ agent.A.T + u @ agent.B.T]
        cp.Problem(cp.Minimize(cost), cons).solve(solver=cp.CLARABEL)
        assert np.allclose(Ur, u.value, atol=1e-5 * max(1.0, np.abs(Ur).max()))
        assert np.allclose(Xr, x.value, atol=1e-5 * max(1.0, np.abs(Xr).max()))


def test_clear_reports_solver_facts() -> None:
    r = solver.clear(random_market(5), engine="cvxpy")
    assert r.solver.engine == "cvxpy"
    assert r.solver.iterations > 0
    assert r.solver.seconds > 0
    d = r.to_dict()
    assert d["solver"]["status"] == "optimal"
    assert set(d["kkt"]) == {"stationarity", "primal", "dual", "complementarity", "max"}


def test_agents_of_different_shapes_in_one_market() -> None:
    market = random_market(9, n=3, N=4, shapes=((1, 1), (3, 2), (2, 3)))
    r = solver.clear(market)
    assert [o.inputs.shape for o in r.agents] == [(4, 1), (4, 2), (4, 3)]
    assert [o.states.shape for o in r.agents] == [(5, 1), (5, 3), (5, 2)]


@pytest.mark.parametrize("engine", solver.ENGINES)
def test_clear_time_limit_is_a_numerical_error_never_a_result(engine: str) -> None:
    market = random_market(11, n=40, N=48)
    with pytest.raises(solver.NumericalError) as exc:
        solver.clear(market, engine=engine, time_limit=1e-6)
    assert exc.value.status == "time_limit"
    assert solver.clear(market, engine=engine, time_limit=60.0).solver.status == "optimal"
