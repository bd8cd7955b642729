"""solver.certify: forged prices are refused, true prices of the battery are certified.

The forged cases are the audit's (issue 13): λ = 0 on a binding market, 3λ* on a market
whose prices are all ~1e-7, and λ_t halved at an interval whose C(t) is 1e-11 of the
largest.  Each passed the old per-result residuals (an absolute price floor, max C as the
energy scale, a best-response gap that compares two Riccati codes).
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import solver
from solver.certificate import CERT_TOL, _respond
from solver.engine import KKT_TOL
from solver.equilibrium import assemble
from solver.lq import build
from solver.riccati import best_response
from tests.solver.markets import GRID_KINDS, random_grid, random_market
from tests.solver.test_engine import tracking_market

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def binding_market(seed: int) -> solver.Market:
    """A random market whose balance binds at most intervals (supply a tenth of the usual)."""
    return random_market(seed, n=5, N=10, shapes=((3, 2), (2, 1)), supply_scale=0.1)


def money_scaled(market: solver.Market, factor: float) -> solver.Market:
    """The same market with Q and R in another unit of money: λ* scales by ``factor``."""
    return market.with_agents([replace(a, Q=a.Q * factor, R=a.R * factor) for a in market.agents])


def tiny_interval_market(seed: int, t: int = 3, ratio: float = 1e-11) -> solver.Market:
    """A market whose total supply C(t) at one interval is ``ratio`` of the largest."""
    base = binding_market(seed)
    agents = []
    for a in base.agents:
        s = np.array(a.supply, dtype=float)
        s[t] = ratio * float(np.max(base.total_supply())) / len(base.agents)
        agents.append(replace(a, supply=s))
    return base.with_agents(agents)


def battery() -> list[tuple[str, solver.Market]]:
    """The test battery: random shapes and supply scales, tracking, grids of every kind, the paper's examples."""
    out: list[tuple[str, solver.Market]] = []
    for seed in range(4):
        out.append((f"random{seed}", random_market(seed, n=6, N=12, shapes=((3, 2), (2, 1), (1, 1)))))
        for scale in (1e-3, 0.1, 10.0, 1e3):
            out.append((f"supply{scale:g}-{seed}", random_market(seed, supply_scale=scale)))
        out.append((f"tracking{seed}", tracking_market(seed)))
        out.append((f"tiny{seed}", tiny_interval_market(seed)))
        out.append((f"money1e-7-{seed}", money_scaled(binding_market(seed), 1e-7)))
        for kind in GRID_KINDS:
            out.append((f"{kind}{seed}", random_market(seed, N=10).with_grid(random_grid(seed, 10, 3.0, kind))))
    paper = solver.load_market(EXAMPLES / "paper_finite.json")
    out += [(f"paper-q{q:g}", paper.with_uniform_q(q)) for q in (0.00018, 0.024, 1.0)]
    for name in ("paper_infinite_s1", "paper_infinite_s2", "microgrid", "microgrid_grid"):
        out.append((name, solver.load_market(EXAMPLES / f"{name}.json")))
    return out


BATTERY = battery()


@pytest.mark.parametrize(("name", "market"), BATTERY, ids=[n for n, _ in BATTERY])
def test_certify_true_prices_of_the_battery(name: str, market: solver.Market) -> None:
    r = solver.clear(market)
    assert r.certificate.certified, r.certificate.summary()
    # the default engine is far inside the tolerance
    assert r.certificate.max_residual <= 1e3 * KKT_TOL, r.certificate.summary()
    again = solver.certify(market, r.prices)
    assert again.certified and again.max_residual == pytest.approx(r.certificate.max_residual, abs=1e-12)
    assert r.to_dict()["certificate"]["certified"] is True


@pytest.mark.parametrize("seed", range(4))
def test_certify_refuses_zero_prices_on_a_binding_market(seed: int) -> None:
    market = binding_market(seed)
    r = solver.clear(market)
    assert np.any(r.prices > 0)
    c = solver.certify(market, np.zeros(market.horizon or 0))
    assert not c.certified
    assert c.rule == "primal"
    assert c.worst_interval is not None and r.prices[c.worst_interval] > 0
    assert c.max_residual > 1e3 * CERT_TOL


@pytest.mark.parametrize("seed", range(4))
def test_certify_refuses_tripled_prices_of_order_1e_7(seed: int) -> None:
    market = money_scaled(binding_market(seed), 1e-7)
    r = solver.clear(market)
    assert 0 < r.max_price < 1e-5  # every price is below the old absolute floor 1e-6·max(1, max λ)
    assert r.certificate.certified
    c = solver.certify(market, 3.0 * r.prices)
    assert not c.certified
    assert c.rule in ("complementarity", "primal")  # higher prices leave supply unused (or shift demand)
    assert c.max_residual > 1e3 * CERT_TOL


@pytest.mark.parametrize("seed", range(4))
def test_certify_refuses_a_halved_price_where_supply_is_1e_11_of_the_largest(seed: int) -> None:
    t = 3
    market = tiny_interval_market(seed, t=t)
    C = market.total_supply()
    assert C[t] <= 1.0001e-11 * float(np.max(C))
    r = solver.clear(market)
    assert r.certificate.certified, r.certificate.summary()
    forged = r.prices.copy()
    forged[t] *= 0.5
    c = solver.certify(market, forged)
    assert not c.certified
    assert (c.worst_interval, c.rule) == (t, "primal")
    # relative to max C the violation is invisible — the interval's own scale sees it
    assert c.primal[t] * c.scale[t] / float(np.max(C)) < 1e-10


def test_certify_refuses_negative_and_out_of_box_prices() -> None:
    market = binding_market(0)
    r = solver.clear(market)
    forged = r.prices.copy()
    slack = int(np.flatnonzero(r.prices == 0)[0]) if np.any(r.prices == 0) else None
    if slack is not None:
        forged[slack] = -0.5 * r.max_price
        c = solver.certify(market, forged)
        assert not c.certified and c.rule == "sign" and c.worst_interval == slack
    nonfinite = r.prices.copy()
    nonfinite[1] = np.nan
    c = solver.certify(market, nonfinite)
    assert not c.certified and (c.worst_interval, c.rule) == (1, "non_finite")
    assert c.to_dict()["max_residual"] is None
    # unlimited import at π: a price above π is outside the dual's box
    grid = random_grid(0, 10, 3.0, "import")
    gm = random_market(0, N=10).with_grid(grid)
    rg = solver.clear(gm)
    above = rg.prices.copy()
    above[2] = 2.0 * grid.import_price[2]
    cg = solver.certify(gm, above)
    # outside the box; and with demand cut far below the unlimited supply, its complementarity fails too
    assert not cg.certified and cg.worst_interval == 2 and cg.price_bound[2] == pytest.approx(0.5)


def test_certify_accepts_rounding_level_prices_on_slack_intervals() -> None:
    """A price of 1e-12 of the market's price unit where supply is left over is zero to first order."""
    market = random_market(3, supply_scale=10.0)
    r = solver.clear(market)
    assert np.all(r.prices == 0)
    c = solver.certify(market, np.full(market.horizon or 0, 1e-12))
    assert c.certified, c.summary()
    c = solver.certify(market, np.full(market.horizon or 0, 1e-2))
    assert not c.certified and c.rule == "complementarity"


def test_certify_infinite_horizon_on_its_truncation() -> None:
    market = solver.load_market(EXAMPLES / "paper_infinite_s1.json")
    r = solver.clear(market)
    assert r.infinite is not None
    c = solver.certify(market, r.prices)
    assert c.certified and c.demand.shape == (r.infinite["horizon_used"],)
    assert not solver.certify(market, 0.5 * r.prices).certified


def test_certify_wrong_length_is_invalid() -> None:
    with pytest.raises(solver.InvalidMarketError):
        solver.certify(binding_market(0), np.zeros(3))


def spread_supply_market(seed: int, *, slack: bool) -> solver.Market:
    """Supply per interval spanning 1e-3..1e3 of the demand at λ = 0; ``slack``: most intervals slack."""
    base = random_market(seed, n=4, N=12, shapes=((2, 1), (3, 2)))
    rng = np.random.default_rng(500 + seed)
    free = solver.clear(base.with_agents([replace(a, supply=np.full(12, 1e6)) for a in base.agents]))
    demand = free.demand  # Σ_i h_i(t) at λ = 0
    ratio = 10.0 ** rng.uniform(-3.0, 3.0, 12)
    if slack:
        ratio[rng.random(12) < 0.7] = 1e3
    C = ratio * demand
    share = rng.dirichlet(np.ones(len(base.agents)), 12).T  # (n, N)
    return base.with_agents([replace(a, supply=share[i] * C) for i, a in enumerate(base.agents)])


@pytest.mark.parametrize("slack", [True, False], ids=["slack", "spread"])
@pytest.mark.parametrize("seed", range(6))
def test_reference_engine_never_returns_uncertified_prices(seed: int, slack: bool) -> None:
    """The cvxpy engine on slack and tiny-supply intervals: certified prices near the default's, or 'inaccurate'."""
    market = spread_supply_market(seed, slack=slack)
    ours = solver.clear(market)
    assert ours.certificate.certified, ours.certificate.summary()
    try:
        ref = solver.clear(market, engine="cvxpy")
    except solver.NumericalError as exc:
        assert exc.status == "inaccurate"
        return
    assert ref.certificate.certified and ref.solver.status == "optimal"
    # certified per interval: on the slack intervals of the default engine, no price of consequence
    slack_t = ours.prices == 0.0
    assert np.all(ref.certificate.complementarity[slack_t] <= solver.CERT_TOL)
    positive = ~slack_t
    np.testing.assert_allclose(ref.prices[positive], ours.prices[positive], rtol=1e-3)


@pytest.mark.parametrize("factor", [1e-8, 1e8])
def test_the_residuals_do_not_depend_on_the_unit_of_money(factor: float) -> None:
    """KKT and equilibrium residuals are relative to their own quantities (issue 13, point 3).

    Prices forged 0.1 % above λ* on one binding market, in its own units and with Q, R in a
    money unit 1e±8 times the size: λ, the schedules' costs and the forged excess all scale,
    so every residual must be the same number (they used max(1, ·) scales, which moved them
    by the factor).
    """
    base = binding_market(3)
    other = money_scaled(base, factor)
    results = []
    for market, unit in ((base, 1.0), (other, factor)):
        problem = build(market)
        lam = solver.clear(market).prices * 1.001
        states, inputs = zip(*best_response(problem, lam), strict=True)
        info = solver.SolverInfo(engine="forged", status="optimal", iterations=0, seconds=0.0)
        results.append(assemble(problem, list(states), list(inputs), lam, info))
        assert float(np.max(results[-1].prices)) == pytest.approx(unit * float(np.max(results[0].prices)), rel=1e-6)
    a, b = results
    for name in ("primal", "dual", "complementarity"):
        x, y = getattr(a.kkt, name), getattr(b.kkt, name)
        assert y == pytest.approx(x, rel=1e-5, abs=1e-13), name
    assert a.kkt.complementarity > 1e-6  # the forged excess shows, in both units
    assert b.equilibrium.payoff_gap == pytest.approx(a.equilibrium.payoff_gap, rel=1e-5, abs=1e-13)
    assert b.equilibrium.best_response_gap == pytest.approx(a.equilibrium.best_response_gap, rel=1e-5, abs=1e-13)


# --- upward forgeries on slack intervals (issue 29): the exact complementarity test ----------


def _first_order_price_scale(market: solver.Market, prices: np.ndarray) -> np.ndarray:
    """D_t / |∂D_t/∂λ_t| at λ: the price rise that, to first order, would take D_t to 0."""
    _, demand, sens = _respond(build(market), np.maximum(prices, 0.0))
    return np.where(sens > 0.0, demand / np.maximum(sens, 1e-300), 1.0)


@pytest.mark.parametrize("forged", ["x2000", "x1e4", "flat1e5"])
def test_certify_refuses_the_paper_markets_prices_scaled_up(forged: str) -> None:
    """λ*·s on the paper's finite market was certified for every s ≥ 2000 (and a flat 10⁵): the
    demand is ~5e-8 of the supply there, and its first-order effect λ_t|∂D_t/∂λ_t| ≈ 2D_t → 0."""
    market = solver.load_market(EXAMPLES / "paper_finite.json")
    r = solver.clear(market)
    assert r.certificate.certified and np.all(r.prices > 0)
    lam = np.full(r.prices.shape, 1e5) if forged == "flat1e5" else r.prices * float(forged[1:])
    c = solver.certify(market, lam)
    assert not c.certified and c.rule == "complementarity", c.summary()
    assert c.max_residual > 0.5  # nearly all the supply is unused
    assert c.demand_at_zero is not None and np.all(c.demand_at_zero > c.demand)


def test_certify_refuses_a_price_far_above_halving_demand_where_the_true_prices_are_zero() -> None:
    """A slack market whose true prices are all 0, forged at t = 0 to 10⁴× the price that halves
    D_0 (the audit's forgery, 10³× on its market): the first-order residual alone is below the
    tolerance there, which is how it was certified; the exact test, which lowers λ_0 back to 0,
    sees the demand come back."""
    market = random_market(1, supply_scale=10.0)
    r = solver.clear(market)
    assert np.all(r.prices == 0.0) and r.certificate.certified
    T = market.horizon or 0

    def demand0(price: float) -> float:
        lam = np.zeros(T)
        lam[0] = price
        return float(_respond(build(market), lam)[1][0])

    lo, hi = 0.0, 1.0
    while demand0(hi) > 0.5 * demand0(0.0):
        hi *= 2.0
    for _ in range(60):  # the price that halves D_0
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if demand0(mid) > 0.5 * demand0(0.0) else (lo, mid)
    forged = np.zeros(T)
    forged[0] = 1e4 * hi
    _, demand, sens = _respond(build(market), forged)
    c = solver.certify(market, forged)
    assert forged[0] * sens[0] / c.scale[0] <= CERT_TOL  # the first-order test alone would pass
    assert not c.certified and (c.worst_interval, c.rule) == (0, "complementarity"), c.summary()
    assert c.demand_at_zero is not None and c.demand_at_zero[0] > 1e4 * demand[0]


def _forgery_markets() -> list[tuple[str, solver.Market]]:
    """Every audit class (two seeds) and two slack markets whose true prices are all 0."""
    from tests.solver.audit import CLASSES, audit_market

    out = [(f"{kind}{seed}", audit_market(kind, seed)) for kind in CLASSES for seed in range(2)]
    return out + [(f"abundant{seed}", random_market(seed, supply_scale=10.0)) for seed in range(2)]


FORGERY_MARKETS = _forgery_markets()


@pytest.mark.parametrize(("name", "market"), FORGERY_MARKETS, ids=[n for n, _ in FORGERY_MARKETS])
def test_certify_refuses_upward_forgeries_on_slack_intervals(name: str, market: solver.Market) -> None:
    """On the slack intervals of a certified result (the first, or all at once; where every
    interval binds, the highest-priced one, which the forgery leaves slack, or all), λ_t raised by
    10 … 10⁶ times its first-order price scale D_t/|∂D_t/∂λ_t| is refused; the true prices stay
    certified."""
    r = solver.clear(market)
    assert r.certificate.certified, r.certificate.summary()
    cert = r.certificate
    slack = np.flatnonzero((cert.available - cert.demand) / cert.scale > 1e-3)
    if slack.size == 0:
        slack = np.array([int(np.argmax(r.prices))])
    scale = _first_order_price_scale(market, r.prices)
    everywhere = np.arange(r.prices.size)
    for factor in (10.0, 1e2, 1e4, 1e6):
        for where in (slack[:1], slack, everywhere):
            lam = r.prices.copy()
            lam[where] += factor * scale[where]
            c = solver.certify(market, lam)
            assert not c.certified, (factor, where.tolist(), c.summary())
