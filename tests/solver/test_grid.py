"""A grid connection (docs/grid.md): the extended welfare problem, its dual and its settlement.

Seeded random markets with and without a grid (unlimited and finite limits, import-only,
export-only, both): the Newton engine against the cvxpy reference, the engine's own KKT
residual, every identity of the settlement, the grid-capped and the night cases, and the
measurement of Theorems 2 and 3 with import.
"""

from __future__ import annotations

import json
import math
from dataclasses import replace
from typing import Any

import numpy as np
import pytest

import solver
from solver.engine import KKT_TOL, _Dual, grid_residual, kkt_residual, solve_dual
from solver.errors import NumericalError
from solver.lq import LQProblem, build
from solver.welfare import solve_welfare
from tests.conftest import EXAMPLES
from tests.solver.fields import as_field
from tests.solver.markets import GRID_KINDS, random_grid, random_market

#: (seed, kind): 8 markets without a grid and 8 of each grid kind, 64 in all
CASES = [(seed, kind) for kind in (None, *GRID_KINDS) for seed in range(8)]


def grid_market(seed: int, kind: str | None) -> solver.Market:
    """A random market (random_market) with a random grid of ``kind`` priced around its own prices."""
    N = 5 + seed % 6
    market = random_market(500 + seed, n=2 + seed % 4, N=N, shapes=((3, 2), (2, 1)))
    if kind is None:
        return market
    scale = max(solver.clear(market).max_price, 0.1)
    return market.with_grid(random_grid(seed, N, scale, kind))


@pytest.fixture(scope="module")
def cleared() -> dict[tuple[int, str | None], tuple[solver.Market, solver.ClearingResult]]:
    """Every case cleared once by the default engine."""
    out = {}
    for seed, kind in CASES:
        market = grid_market(seed, kind)
        out[seed, kind] = (market, solver.clear(market))
    return out


def reference(problem: LQProblem) -> Any:
    """The cvxpy reference at tight tolerances (Clarabel's default where it cannot reach them), polished."""
    try:
        return solve_welfare(problem, accuracy=1e-9, polish=True)
    except NumericalError:
        return solve_welfare(problem, polish=True)


@pytest.mark.parametrize(("seed", "kind"), CASES)
def test_grid_engine_matches_reference_to_1e_6(seed: int, kind: str | None, cleared: Any) -> None:
    """Newton and the cvxpy reference agree on λ* to 1e-6 relative (issue 12's figure).

    Clarabel's duals alone are off by 1e-6..1e-4 (a raw comparison fails on most of these
    markets); the reference is therefore polished on its own active set (solver.polish: Newton
    on the primal–dual KKT system, a different algorithm from the engine's dual Newton), and the
    polish must be accepted on every market.
    """
    market, ours = cleared[seed, kind]
    problem = build(market)
    ref = reference(problem)
    assert ref.polish == "accepted", ref.polish
    lam, lam_ref = ours.prices, ref.prices
    scale = float(np.max(lam))
    assert scale > 0.0  # every case prices something, so the comparison is relative to a real price
    assert np.max(np.abs(lam - lam_ref)) <= 1e-6 * scale, (lam, lam_ref)
    # the polished reference's prices are certified on their own, with the schedule they imply
    assert solver.certify(market, lam_ref).certified
    # and the engine is the better point of the dual: its value is at least the reference's
    if kind is None or market.grid is None:
        return
    grid = market.grid
    G, E = grid.import_capacity, grid.export_capacity
    Gf, Ef = np.where(np.isfinite(G), G, 0.0), np.where(np.isfinite(E), E, 0.0)
    dual = _Dual(problem, np.zeros(problem.T), np.full(problem.T, np.inf))

    def extended(x: np.ndarray) -> float:
        """d(λ) − Σ G_t (λ_t − π_t)⁺ − Σ E_t (ρ_t − λ_t)⁺ on the box (the infinite limits are the box)."""
        up = Gf * np.maximum(x - grid.import_price, 0.0)
        down = Ef * np.maximum(grid.export_price - x, 0.0)
        return dual.at(x).value - float(up.sum() + down.sum())

    lo, hi = grid.price_bounds()
    assert extended(lam) >= extended(np.clip(lam_ref, lo, hi)) - 1e-9 * max(1.0, abs(extended(lam)))


@pytest.mark.parametrize(("seed", "kind"), CASES)
def test_grid_engine_kkt_residual_within_1e_10(seed: int, kind: str | None, cleared: Any) -> None:
    market, r = cleared[seed, kind]
    problem = build(market)
    assert r.solver.engine == "newton" and r.solver.status == "optimal"
    if market.grid is None:
        assert "grid_method" not in r.solver.detail and r.grid is None
    else:
        method = "price_bounds" if market.grid.box_dual else "extended_dual"
        assert r.solver.detail["grid_method"] == method and r.grid is not None and r.grid.method == method
    # the engine's own residual, and recomputed here from the prices (independent of its loop)
    assert r.solver.detail["dual_kkt_residual"] <= KKT_TOL
    dual = _Dual(problem)
    imbalance = dual.primal(dual.at(r.prices))
    demand0 = dual.primal(dual.at(np.zeros(problem.T))) + problem.supply
    finite = problem.grid.import_capacity[np.isfinite(problem.grid.import_capacity)] if problem.grid else np.zeros(1)
    scale = max(float(np.max(problem.supply)), float(np.max(demand0)), float(np.max(finite, initial=0.0)))
    assert float(np.max(grid_residual(r.prices, imbalance, problem))) <= KKT_TOL * scale
    assert r.kkt.max < 1e-8 and r.equilibrium.best_response_gap < 1e-8


def assert_identities(market: solver.Market, r: solver.ClearingResult, tol: float) -> None:
    """Every identity of docs/grid.md at a clearing, to ``tol`` relative."""
    lam = r.prices
    T = market.horizon
    assert T is not None
    grid = market.grid
    if grid is None:
        g = y = np.zeros(T)
        pi, rho = np.full(T, 1e300), np.full(T, -1e300)
        G = E = np.zeros(T)
        assert r.grid is None
    else:
        assert r.grid is not None
        g, y = r.grid.import_energy, r.grid.export_energy
        pi, rho = grid.import_price, grid.export_price
        G, E = grid.import_capacity, grid.export_capacity
    e = np.array([a.trades for a in r.agents])
    a_supply = market.supply_matrix()
    h = np.array([a.resource_use for a in r.agents])
    escale = max(float(np.max(market.total_supply())), float(np.max(r.demand)), float(np.max(g)), float(np.max(y)))
    pscale = max(1.0, float(np.max(lam)))
    # physical trades and payments
    np.testing.assert_array_equal(e, a_supply - h)
    np.testing.assert_array_equal(np.array([a.payments for a in r.agents]), e * lam)
    # bounds of g and y
    assert np.all(g >= 0.0) and np.all(g <= G) and np.all(y >= 0.0) and np.all(y <= E)
    # balance: Σe + g − y ≥ 0 everywhere, = 0 where λ > 0
    balance = e.sum(axis=0) + g - y
    assert np.all(balance >= -tol * escale)
    positive = lam > 1e-6 * pscale
    assert np.all(np.abs(balance[positive]) <= tol * escale)
    # the price band: λ ≤ π where the import is unlimited, λ ≥ max(0, ρ) where the export is
    assert np.all(lam >= 0.0)
    assert np.all(lam[np.isinf(G)] <= pi[np.isinf(G)] * (1 + tol) + tol)
    assert np.all(lam[np.isinf(E)] >= np.maximum(rho[np.isinf(E)], 0.0) * (1 - tol) - tol)
    # complementarity of each bound of g and y
    band = tol * pscale * escale
    assert np.all(g * np.maximum(pi - lam, 0.0) <= band)  # g > 0 only at λ ≥ π
    headroom_g = np.where(np.isfinite(G), G - g, 0.0)  # where G = ∞ the band above holds λ ≤ π
    headroom_y = np.where(np.isfinite(E), E - y, 0.0)
    assert np.all(headroom_g * np.maximum(lam - pi, 0.0) <= band)  # λ > π ⇒ g = G
    assert np.all(y * np.maximum(lam - rho, 0.0) <= band)  # y > 0 only at λ ≤ ρ
    assert np.all(headroom_y * np.maximum(rho - lam, 0.0) <= band)  # λ < ρ ⇒ y = E
    # budget balance: the members' payments in = the grid's cost + the merchandising surplus
    members = -(e * lam).sum(axis=0)
    if r.grid is not None:
        cost, surplus = r.grid.cost, r.grid.merchandising_surplus
        np.testing.assert_allclose(cost, pi * g - rho * y, rtol=0, atol=1e-15 * pscale * escale)
        size = float(np.sum(np.abs(e * lam)) + np.sum(np.abs(cost)) + np.sum(np.abs(surplus)))
        assert abs(float(np.sum(members - cost - surplus))) <= 1e-9 * max(size, 1e-300) + band
        assert np.all(np.abs(members - cost - surplus) <= tol * max(size, 1.0))
        binds = ((g >= G - tol * escale) & (G > 0)) | ((y >= E - tol * escale) & (E > 0))
        assert np.all(np.abs(surplus[~binds]) <= band)  # zero unless a limit binds
        assert np.all(surplus >= -band)
        assert r.grid.total_cost == pytest.approx(float(cost.sum()), rel=1e-12, abs=1e-15)
        assert r.grid.total_merchandising_surplus == pytest.approx(float(surplus.sum()), rel=1e-12, abs=1e-15)
    else:
        assert abs(float(members.sum())) <= tol * pscale * escale * T


@pytest.mark.parametrize(("seed", "kind"), CASES)
def test_grid_identities_hold_for_the_engine(seed: int, kind: str | None, cleared: Any) -> None:
    market, r = cleared[seed, kind]
    assert_identities(market, r, 1e-9)
    assert r.equilibrium.balance_residual <= 1e-9 * float(max(np.max(market.total_supply()), np.max(r.demand)))
    json.dumps(r.to_dict(), allow_nan=False)  # JSON-safe with payments and the grid exchange


@pytest.mark.parametrize(("seed", "kind"), CASES[::4])
def test_grid_identities_hold_for_the_reference(seed: int, kind: str | None) -> None:
    market = grid_market(seed, kind)
    r = solver.clear(market, engine="cvxpy")
    assert r.solver.engine == "cvxpy"
    if market.grid is not None:
        assert r.solver.detail["grid_method"] == "reference"
    assert_identities(market, r, 1e-5)


def single_agent(supply: list[float], *, x0: float = 4.0) -> solver.Market:
    """One scalar agent: x(t+1) = 0.9 x + u, h = u², R = 0.1, Q = 1, supply a(t)."""
    agent = solver.Agent(
        name="a",
        A=as_field([[0.9]]),
        B=as_field([[1.0]]),
        H=as_field([[1.0]]),
        R=as_field([[0.1]]),
        Q=as_field(1.0),
        x0=as_field([x0]),
        supply=np.array(supply, dtype=float),
    )
    return solver.Market(agents=(agent,), horizon=len(supply), price_threshold=1.0)


@pytest.mark.parametrize("engine", solver.ENGINES)
def test_grid_surplus_positive_where_the_import_limit_binds(engine: str) -> None:
    market = single_agent([0.05, 0.05, 0.05])
    alone = solver.clear(market)
    G = 0.2
    grid = solver.GridConnection(np.full(3, 0.01 * alone.prices[0]), np.zeros(3), np.full(3, G), np.zeros(3))
    r = solver.clear(market.with_grid(grid), engine=engine)
    assert r.grid is not None
    # the import is cheap but too small: the limit binds at t = 0, the price stays above π
    assert r.grid.import_energy[0] == pytest.approx(G, rel=1e-6)
    assert r.prices[0] > 10 * grid.import_price[0]
    surplus = r.grid.merchandising_surplus[0]
    assert surplus == pytest.approx(G * (r.prices[0] - grid.import_price[0]), rel=1e-6)
    assert surplus > 0.0 and r.grid.total_merchandising_surplus > 0.0
    members = -sum(float(a.payments[0]) for a in r.agents)
    assert members == pytest.approx(r.grid.cost[0] + surplus, rel=1e-6)
    assert (
        r.solver.detail["grid_method"]
        == {"newton": "extended_dual", "cvxpy": "reference", "interior": "interior"}[engine]
    )
    # (the engine's tolerance is relative to the demand at λ = 0, here 20 times the supply)
    assert_identities(market.with_grid(grid), r, 1e-8 if engine == "newton" else 1e-5)


def test_grid_capped_case_needs_no_cap_and_no_price_exceeds_pi() -> None:
    """π_t < λ† everywhere and no import limit: δ_max is not needed, and no price exceeds π_t."""
    market = random_market(7, n=4, N=8)
    cap = market.price_threshold
    assert cap is not None
    pi = np.linspace(0.2, 0.9, 8) * cap
    grid = solver.GridConnection(import_price=pi, export_price=0.1 * pi)
    capped = market.with_grid(grid)
    for method in solver.METHODS:
        result = solver.delta_max(capped, method=method)
        assert result.needed is False and result.delta_max == math.inf
        assert "no cap is needed" in result.detail["reason"]
        out = result.to_dict()
        assert out["delta_max"] is None and out["needed"] is False
        assert out["verification"]["basis"] == "grid" and not out["verification"]["assumes_monotone"]
        assert "nothing to evaluate" in out["verification"]["statement"]
        json.dumps(out, allow_nan=False)
    assert solver.delta_max(market).needed is True  # without the grid the cap is needed
    check = solver.check_cap(math.inf, q=1e9)
    assert check.accepted and "no shaping cap is needed" in check.reason
    with pytest.raises(solver.InvalidMarketError) as info:
        solver.corner_check(capped, math.inf)
    assert info.value.rule == "finite"
    # whatever the preferences: no price exceeds π_t
    for q in (1e-3, 1.0, 1e3, 1e6):
        r = solver.clear(capped.with_uniform_q(q))
        assert np.all(r.prices <= pi * (1 + 1e-12))
    assert solver.clear(market.with_uniform_q(1e3)).max_price > cap  # it would without the grid


def test_grid_limited_import_runs_algorithm_1_on_the_extended_market() -> None:
    market = random_market(7, n=4, N=8)
    cap = market.price_threshold
    assert cap is not None
    pi = np.full(8, 0.5 * cap)
    limited = market.with_grid(solver.GridConnection(pi, np.zeros(8), np.full(8, 0.3), None))
    result = solver.delta_max(limited, method="bisection", steps=20)
    assert result.needed is True and math.isfinite(result.delta_max) and "grid" in result.detail
    at_cap = solver.clear(limited.with_uniform_q(result.delta_max))
    assert at_cap.max_price <= cap * (1 + 1e-9)
    assert result.delta_max > solver.delta_max(market, method="bisection", steps=20).delta_max  # the import helps
    # the default, the safe search, clears the extended market too, and says so
    safe = solver.delta_max(limited, steps=20)
    assert safe.method == "safe" and "grid" in safe.detail
    assert solver.clear(limited.with_uniform_q(safe.delta_max)).max_price <= cap * (1 + 1e-9)


def test_grid_export_floor_above_threshold_refuses_shaping() -> None:
    market = random_market(7, n=4, N=8)
    cap = market.price_threshold
    assert cap is not None
    rho = np.full(8, 0.5 * cap)
    rho[5] = 1.5 * cap
    floored = market.with_grid(solver.GridConnection(np.full(8, 2.0 * cap), rho))
    with pytest.raises(solver.InfeasibleError, match="interval 5") as info:
        solver.delta_max(floored)
    assert info.value.status == "export_floor_above_threshold"
    r = solver.clear(floored.with_uniform_q(1e-6))
    assert np.all(r.prices >= rho * (1 - 1e-12))  # the floor holds for any preference


@pytest.mark.parametrize("engine", solver.ENGINES)
def test_grid_night_without_supply_clears_at_the_import_price(engine: str) -> None:
    market = random_market(11, n=3, N=8)
    night = [0, 1, 6, 7]
    agents = []
    for a in market.agents:
        s = a.supply.copy()
        s[night] = 0.0
        agents.append(replace(a, supply=s))
    with pytest.raises(solver.InvalidMarketError) as info:
        solver.Market(agents=tuple(agents), horizon=8)
    assert info.value.rule == "assumption_1"
    pi = np.full(8, 0.5)
    dark = solver.Market(agents=tuple(agents), horizon=8, grid=solver.GridConnection(pi, np.full(8, 0.05)))
    r = solver.clear(dark, engine=engine)
    assert r.grid is not None
    np.testing.assert_allclose(r.prices[night], pi[night], rtol=1e-12 if engine == "newton" else 1e-5)
    np.testing.assert_allclose(r.grid.import_energy[night], r.demand[night], rtol=1e-5)
    assert np.all(r.grid.import_energy[night] > 0.0)
    if engine == "newton":
        assert r.solver.detail["dual_kkt_residual"] <= KKT_TOL
    # no supply and no import at a night interval: refused
    G = np.full(8, np.inf)
    G[0] = 0.0
    with pytest.raises(solver.InvalidMarketError, match="C\\(t\\) \\+ G_t") as info:
        dark.with_grid(solver.GridConnection(pi, np.zeros(8), G))
    assert info.value.rule == "assumption_1"


def test_grid_zero_limits_stay_on_the_newton_box() -> None:
    """A limit of 0 removes its side (no import, or no export, there): still d(λ) on a box."""
    market = random_market(3, n=3, N=6)
    G = np.array([0.0, np.inf, 0.0, np.inf, 0.0, np.inf])
    grid = solver.GridConnection(np.full(6, 0.2), np.full(6, 0.1), G, np.zeros(6))
    assert grid.box_dual and grid.has_limits and not grid.unlimited_import and not grid.unlimited_export
    r = solver.clear(market.with_grid(grid))
    assert r.solver.detail["grid_method"] == "price_bounds" and r.solver.detail["dual_pieces"] == 1
    assert r.grid is not None and np.all(r.grid.import_energy[G == 0.0] == 0.0)


def test_grid_extended_dual_passes_end_and_warm_start_helps() -> None:
    market = grid_market(3, "both_limited")
    problem = build(market)
    cold = solve_dual(problem)
    warm = solve_dual(problem, warm_start=cold.prices)
    assert cold.passes >= 2  # the kinks were crossed
    assert warm.passes == 1 and warm.iterations <= 1
    np.testing.assert_allclose(warm.prices, cold.prices, rtol=1e-9, atol=1e-12)


def test_grid_connection_validation_names_the_field() -> None:
    def refused(rule: str, field: str, **kwargs: Any) -> None:
        args = {"import_price": [0.3, 0.3], "export_price": [0.1, 0.1], **kwargs}
        with pytest.raises(solver.InvalidMarketError) as info:
            solver.GridConnection(**args)
        assert (info.value.rule, info.value.field) == (rule, field), str(info.value)

    refused("finite", "grid.import_price", import_price=[0.3, math.nan])
    refused("finite", "grid.export_price", export_price=[0.1, math.inf])
    refused("export_above_import", "grid.export_price", export_price=[0.1, 0.4])
    refused("negative", "grid.import_limit", import_limit=[1.0, -1.0])
    refused("finite", "grid.export_limit", export_limit=[1.0, math.nan])
    refused("length", "grid.export_price", export_price=[0.1])
    refused("length", "grid.import_limit", import_limit=[1.0, 1.0, 1.0])
    refused("shape", "grid.import_price", import_price=[[0.3, 0.3]])
    refused("numeric", "grid.import_price", import_price=[True, 0.3])
    refused("unbounded", "grid.import_price", import_price=[-0.1, 0.3], export_price=[-0.2, 0.1])
    # a negative import price is fine where the import is limited
    solver.GridConnection(as_field([-0.1, 0.3]), as_field([-0.2, 0.1]), import_limit=as_field([1.0, math.inf]))
    market = random_market(1, n=2, N=3)
    with pytest.raises(solver.InvalidMarketError) as info:
        market.with_grid(solver.GridConnection(as_field([0.3, 0.3]), as_field([0.1, 0.1])))
    assert (info.value.field, info.value.rule) == ("grid.import_price", "length")
    with pytest.raises(solver.InvalidMarketError) as info:
        market.with_grid({"import_price": [0.3] * 3})  # type: ignore[arg-type]
    assert info.value.rule == "type"
    infinite = solver.load_market(EXAMPLES / "paper_infinite_s1.json")
    with pytest.raises(solver.InvalidMarketError) as info:
        infinite.with_grid(solver.GridConnection(as_field([0.3]), as_field([0.1])))
    assert (info.value.field, info.value.rule) == ("grid", "finite_horizon")


def test_grid_rolling_clears_each_window_with_its_slice() -> None:
    market = random_market(5, n=3, N=4)
    S, W = 5, 4
    L = S + W - 1
    rng = np.random.default_rng(5)
    pi = rng.uniform(0.05, 0.4, L)
    grid = solver.GridConnection(pi, 0.2 * pi)
    rolled = solver.simulate_rolling(
        market, window=W, steps=S, supply={a.name: np.full(L, 0.1) for a in market.agents}, grid=grid
    )
    assert rolled.all_certified
    assert np.all(rolled.window_prices <= np.array([pi[s : s + W] for s in range(S)]) * (1 + 1e-12))
    assert np.any(rolled.prices >= pi[:S] * (1 - 1e-9))  # the import caps some committed prices
    with pytest.raises(solver.InvalidMarketError) as info:
        solver.simulate_rolling(
            market,
            window=W,
            steps=S,
            supply={a.name: np.full(L, 0.1) for a in market.agents},
            grid=grid.window(0, L - 1),
        )
    assert (info.value.field, info.value.rule) == ("grid.import_price", "length")


def test_grid_import_can_raise_another_interval_s_price() -> None:
    """Adding supply is not monotone over time: cheap import at t = 1 raises λ*_0 (docs/grid.md).

    The dynamics couple the intervals, so cheap input at t = 1 changes what input at t = 0 is
    worth — here it makes it worth more.  This is why the sufficiency of Theorems 2 and 3 with
    a grid is measured, not derived from "more supply, lower prices".
    """
    market = random_market(2022, n=4, N=10, shapes=((3, 2), (2, 1)))
    market = market.with_uniform_q(1e6 * solver.delta_max(market, method="theorem2").delta_max)
    alone = solver.clear(market)
    G = np.zeros(10)
    G[1] = 0.06
    grid = solver.GridConnection(np.full(10, 0.1), np.zeros(10), G, np.zeros(10))
    r = solver.clear(market.with_grid(grid))
    assert r.grid is not None and r.grid.import_energy[1] > 0.0
    assert r.prices[1] < alone.prices[1]  # the import lowers its own interval's price
    assert r.prices[0] > alone.prices[0] * (1 + 1e-4)  # and raises the one before


#: seeds of the Theorem 2/3 measurement (docs/grid.md): 50 markets
THEOREM_SEEDS = range(50)


def test_grid_theorem_bounds_without_the_grid_stay_sufficient_with_import_only_grids() -> None:
    """Measured: δ_max of Theorems 2 and 3 computed without the grid keeps max λ* ≤ λ† with import.

    50 seeded random markets, each bound at the corner q_i = δ and at a random q ∈ (0, δ]ⁿ,
    each with an unlimited and a limited import-only grid (E = 0) whose π_t spans 0.1..2
    times the grid-free prices at that q (so the grid changes them), and an export-only grid
    (the proved case).  Records the largest max λ* / λ† seen.
    """
    worst = 0.0
    cases = 0
    for seed in THEOREM_SEEDS:
        rng = np.random.default_rng(3000 + seed)
        N = 5 + seed % 6
        market = random_market(2000 + seed, n=3 + seed % 3, N=N, shapes=((3, 2), (2, 1)))
        cap = market.price_threshold
        assert cap is not None
        for method in ("theorem2", "theorem3"):
            delta = solver.delta_max(market, method=method).delta_max
            for qs in ([delta] * market.n, rng.uniform(1e-3, 1.0, market.n) * delta):
                shaped = market.with_q(list(qs))
                scale = max(solver.clear(shaped).max_price, 1e-6 * cap)
                pi = rng.uniform(0.1, 2.0, N) * scale
                grids = (
                    solver.GridConnection(pi, np.zeros(N), None, np.zeros(N)),
                    solver.GridConnection(pi, np.zeros(N), rng.uniform(0.0, 1.0, N), np.zeros(N)),
                    solver.GridConnection(pi, 0.9 * pi, np.zeros(N), rng.uniform(0.0, 1.0, N)),
                )
                for grid in grids:
                    r = solver.clear(shaped.with_grid(grid))
                    assert r.max_price <= cap, (seed, method, r.max_price)
                    worst = max(worst, r.max_price / cap)
                    cases += 1
    assert cases == 50 * 2 * 2 * 3
    assert worst < 0.1  # measured 0.018: the closed forms are conservative by far (docs/grid.md)


def test_grid_example_scenario_clears_with_its_feeder_limits() -> None:
    market = solver.load_market(EXAMPLES / "microgrid_grid.json")
    assert market.grid is not None and not market.grid.box_dual
    assert np.any(market.total_supply() == 0.0)  # nights without PV: supplied by the grid only
    r = solver.clear(market)
    assert r.grid is not None and r.solver.detail["grid_method"] == "extended_dual"
    assert r.grid.total_merchandising_surplus > 0.0  # the 15 kWh/h feeder binds at night and at noon
    assert_identities(market, r, 1e-9)
    assert r.equilibrium.best_response_gap < 1e-8


def test_grid_kkt_residual_on_a_box_and_with_kinks() -> None:
    """The projected-gradient residual: |·| inside, (·)⁺ at lo, (−·)⁺ at hi, 0 where lo = hi;
    with finite limits the distance from the imbalances the grid can take at λ."""
    lo = np.array([0.0, 0.0, 0.1, 0.2, 0.3])
    hi = np.array([np.inf, 1.0, 1.0, 1.0, 0.3])
    lam = np.array([0.5, 1.0, 0.1, 1.0, 0.3])
    imbalance = np.array([-2e-3, -4e-3, -5.0, 7e-3, 9.0])
    # inside: 2e-3; at hi with a surplus: 4e-3; at lo with a surplus: 0; at hi with a deficit: 0; lo = hi: 0
    assert kkt_residual(lam, imbalance, lo, hi) == pytest.approx(4e-3)
    assert kkt_residual(lam, np.array([0.0, 0.0, 6e-3, 0.0, 0.0]), lo, hi) == pytest.approx(6e-3)
    market = random_market(1, n=2, N=3)
    grid = solver.GridConnection(
        as_field([0.5, 0.5, 0.5]),
        as_field([0.1, 0.1, 0.1]),
        import_limit=as_field([2.0, 2.0, np.inf]),
        export_limit=as_field([1.0, 0.0, 0.0]),
    )
    problem = build(market.with_grid(grid))
    lam = np.array([0.5, 0.8, 0.5])
    # t = 0 at the kink π with 0 ≤ Σh − C = 3 ≤ G = 2 violated by 1; t = 1 above π: Σh − C must be G = 2;
    # t = 2 at the unlimited import's bound: any deficit is imported
    r = grid_residual(lam, np.array([3.0, 2.5, 40.0]), problem)
    np.testing.assert_allclose(r, [1.0, 0.5, 0.0])
    # at λ = ρ with an export limit: −E ≤ Σh − C ≤ 0
    r = grid_residual(np.array([0.1, 0.3, 0.3]), np.array([-1.5, 0.0, 0.0]), problem)
    np.testing.assert_allclose(r, [0.5, 0.0, 0.0])
    # without a grid it is the λ ≥ 0 residual
    plain = build(market)
    lam, imbalance = np.array([0.0, 1.0, 0.0]), np.array([-3.0, 1e-3, 2e-3])
    assert float(np.max(grid_residual(lam, imbalance, plain))) == kkt_residual(lam, imbalance) == pytest.approx(2e-3)
