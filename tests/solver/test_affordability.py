"""Why a price is above λ† (solver.affordability), and δ_max's refusal of a λ† no cap reaches.

Each cause is checked against the identity that defines it: ``tariff`` λ*_t at π_t; ``feeder_limit``
λ*_t above π_t with the import at its limit G_t; ``tracking`` the references' own use Σ_i ū_iᵀH_iū_i
above C(t); ``supply`` neither.  δ_max refuses a λ† when the clearing at q → 0 is above it, and the
refusal is right: a cap cannot keep the promise for the small q it admits.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import solver
from solver.affordability import over_threshold, reference_use
from solver.certificate import PRICE_TOL
from solver.lq import build

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


def short_of_its_references(factor: float = 0.1) -> solver.Market:
    """The example microgrid (tracking buildings, no grid) with a tenth of its PV: the references
    alone then need more than the supply at some intervals."""
    market = solver.load_market(EXAMPLES / "microgrid.json")
    return market.with_agents([replace(a, supply=np.asarray(a.supply) * factor) for a in market.agents])


def _assert_causes_hold(market: solver.Market, r: solver.ClearingResult) -> set[str]:
    """Every cause of ``r.over_threshold`` holds its defining identity; every interval above λ† is listed."""
    assert market.price_threshold is not None
    lam_dag = market.price_threshold
    listed = {o.t for o in r.over_threshold}
    assert listed == {t for t in range(r.horizon) if r.prices[t] > lam_dag * (1 + 1e-4) + 1e-9}
    use = reference_use(build(market))
    for o in r.over_threshold:
        assert o.price == r.prices[o.t] > lam_dag
        if o.cause in ("tariff", "feeder_limit"):
            assert market.grid is not None and r.grid is not None
            pi = market.grid.import_price[o.t]
            band = PRICE_TOL * max(float(np.max(np.abs(market.grid.import_price))), r.max_price)
            if o.cause == "tariff":
                assert abs(o.price - pi) <= band or abs(o.price - market.grid.export_price[o.t]) <= band
            else:
                assert o.price > pi + band
                assert r.grid.import_energy[o.t] == pytest.approx(market.grid.import_capacity[o.t], rel=1e-9)
        elif o.cause == "tracking":
            assert use[o.t] > r.supply[o.t]
        else:
            assert o.cause == "supply" and use[o.t] <= r.supply[o.t]
    return {o.cause for o in r.over_threshold}


def test_every_interval_above_the_threshold_has_its_cause() -> None:
    grid = solver.load_market(EXAMPLES / "microgrid_grid.json")
    causes = _assert_causes_hold(grid, solver.clear(grid))
    assert "feeder_limit" in causes
    assert _assert_causes_hold(grid.with_price_threshold(0.1), solver.clear(grid.with_price_threshold(0.1))) >= {
        "tariff"
    }
    plain = solver.load_market(EXAMPLES / "microgrid.json")
    assert _assert_causes_hold(plain, solver.clear(plain)) == {"supply"}
    short = short_of_its_references()
    assert "tracking" in _assert_causes_hold(short, solver.clear(short))


def test_a_clearing_within_the_threshold_lists_nothing_and_says_so_in_json() -> None:
    market = solver.load_market(EXAMPLES / "paper_finite.json")
    r = solver.clear(market)
    assert r.within_threshold and r.over_threshold == () and r.to_dict()["over_threshold"] == []
    low = solver.clear(market.with_price_threshold(1.0))
    out = low.to_dict()["over_threshold"]
    assert out and all(set(o) == {"t", "price", "cause"} for o in out)
    assert {o["cause"] for o in out} == {"supply"}  # a regulation market: a smaller q always lowers it


@pytest.mark.parametrize("method", ["safe", "bisection", "regula-falsi"])
def test_delta_max_refuses_a_threshold_no_cap_reaches_and_names_the_cause(method: str) -> None:
    """Short of its references, the microgrid's price at q → 0 stays positive where Σ h_i(ū_i) > C(t):
    a λ† below it is refused before any search, with the intervals and the cause; one above it is not."""
    market = short_of_its_references()
    floor = solver.clear(market.with_uniform_q(1e-9))
    assert floor.max_price > 0.0
    low = market.with_price_threshold(0.5 * floor.max_price)
    with pytest.raises(solver.ThresholdUnreachableError) as info:
        solver.delta_max(low, method=method)
    err = info.value
    assert err.status == "threshold_unreachable" and err.over
    assert {o.cause for o in err.over} == {"tracking"}
    first = err.over[0]
    assert f"first t = {first.t}" in str(err) and "'tracking'" in str(err)
    assert over_threshold(build(low), floor.prices, 0.5 * floor.max_price) == err.over
    # the refusal is right: the smallest q any cap admits clears above λ† at those intervals
    tiny = solver.clear(low.with_uniform_q(1e-6))
    assert tiny.prices[first.t] > 0.5 * floor.max_price
    high = market.with_price_threshold(2.0 * floor.max_price)
    result = solver.delta_max(high, method=method)
    assert solver.clear(high.with_uniform_q(result.delta_max)).max_price <= 2.0 * floor.max_price * (1 + 1e-6)


def test_the_refusal_crosses_process_boundaries_whole() -> None:
    import pickle

    market = short_of_its_references()
    floor = solver.clear(market.with_uniform_q(1e-9))
    with pytest.raises(solver.ThresholdUnreachableError) as info:
        solver.delta_max(market.with_price_threshold(0.5 * floor.max_price))
    again = pickle.loads(pickle.dumps(info.value))
    assert isinstance(again, solver.ThresholdUnreachableError) and again.over == info.value.over
    assert str(again) == str(info.value)


@pytest.mark.parametrize("method", ["safe", "bisection"])
def test_delta_max_can_exempt_what_no_cap_reaches_and_keeps_its_promise_on_the_rest(method: str) -> None:
    """The example microgrid behind its feeder with λ† = 0.15 below its night tariff π = 0.18: at
    q → 0 the night's 7 hours still import at π_t (cause ``tariff``), so no cap reaches λ† there.
    ``unreachable="exempt"`` leaves exactly those out and caps the rest: at δ_max every other
    interval is ≤ λ†, and the cap binds (above its bracket an other interval exceeds λ†)."""
    market = solver.load_market(EXAMPLES / "microgrid_grid.json").with_price_threshold(0.15)
    with pytest.raises(solver.ThresholdUnreachableError) as info:
        solver.delta_max(market, method=method)
    unreachable = info.value.over
    assert {o.cause for o in unreachable} == {"tariff"}
    result = solver.delta_max(market, method=method, unreachable="exempt")
    assert result.exempt == unreachable and np.isfinite(result.delta_max) and result.delta_max > 0
    exempt = {o.t for o in result.exempt}
    assert market.horizon is not None
    rest = [t for t in range(market.horizon) if t not in exempt]
    at_cap = solver.clear(market.with_uniform_q(result.delta_max))
    assert max(at_cap.prices[t] for t in rest) <= 0.15 * (1 + 1e-6)
    assert result.bracket is not None
    beyond = solver.clear(market.with_uniform_q(result.bracket[1]))
    assert max(beyond.prices[t] for t in rest) > 0.15
    out = result.to_dict()
    assert out["exempt"] == [o.to_dict() for o in unreachable]
    assert "Exempt: 7 intervals" in out["verification"]["statement"]
    with pytest.raises(solver.InvalidMarketError):
        solver.delta_max(market, method=method, unreachable="ignore")
