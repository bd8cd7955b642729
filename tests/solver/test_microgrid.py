"""The community microgrid (Section II): building builder, scenario support, the 20-building example."""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import solver
from solver.infinite import clear_infinite
from solver.lq import steady_input
from solver.microgrid import building_agent, building_from_dict, pv_bell, thermal_model

EXAMPLE = Path(__file__).resolve().parents[2] / "examples" / "microgrid.json"

HOUSE: dict[str, Any] = {
    "thermal_resistance_c_per_kw": 2.0,
    "thermal_capacitance_kwh_per_c": 10.0,
    "cop": 2.5,
    "setpoint_c": 24.0,
    "ambient_c": [30.0, 32.0, 34.0, 33.0],
    "initial_c": 26.0,
    "comfort_weight": 0.2,
    "effort_weight": 0.05,
    "supply_kwh": [0.5, 2.0, 3.0, 1.0],
    "interval_minutes": 30,
}


def test_thermal_model_is_exact_discretisation() -> None:
    """x(t+1) equals the ODE C dx/dt = (θ − x)/R − ηP solved over Δt with P held constant."""
    R, C, eta, minutes = 2.0, 10.0, 2.5, 30.0
    A, B = thermal_model(thermal_resistance=R, thermal_capacitance=C, cop=eta, interval_minutes=minutes)
    dt = minutes / 60.0
    x0, theta, P = 26.0, 33.0, 1.8  # °C, °C, kW
    exact = theta - eta * R * P + (x0 - theta + eta * R * P) * np.exp(-dt / (R * C))
    agent = building_agent(
        "b",
        thermal_resistance=R,
        thermal_capacitance=C,
        cop=eta,
        setpoint=24.0,
        ambient=theta,
        pv_excess=1.0,
        comfort_weight=0.1,
        effort_weight=0.1,
        interval_minutes=minutes,
    )
    assert agent.A[0, 0] == pytest.approx(A) and agent.B[0, 0] == pytest.approx(B)
    u = P * dt  # kWh
    assert float(agent.A[0, 0] * x0 + agent.B[0, 0] * u + agent.offset_over(1)[0, 0]) == pytest.approx(exact, rel=1e-12)


def test_building_steady_input_holds_setpoint() -> None:
    agent = building_from_dict("h1", HOUSE)
    ubar = steady_input(agent, 4)[:, 0]
    theta = np.array(HOUSE["ambient_c"])
    dt = HOUSE["interval_minutes"] / 60.0
    # ū = (θ − x̄)Δt/(η R_th): the cooling energy that balances the heat gain
    np.testing.assert_allclose(ubar, (theta - 24.0) * dt / (2.5 * 2.0), rtol=1e-12)
    assert agent.x_ref is not None and agent.x_ref[0] == 24.0
    assert agent.x0[0] == 26.0
    np.testing.assert_array_equal(agent.supply, HOUSE["supply_kwh"])


def test_building_resource_use_is_the_electricity_drawn_on_its_operating_schedule() -> None:
    """h(u) = H u² is kWh: holding the setpoint, Σ_t h(ū(t)) is the electricity Σ_t ū(t) (any
    interval length), and h(ū) = ū exactly under a constant ambient."""
    for minutes in (15, 30, 60):
        agent = building_from_dict("h1", {**HOUSE, "interval_minutes": minutes})
        ubar = steady_input(agent, 4)[:, 0]
        assert np.all(ubar > 0)  # it cools
        h = agent.H[0, 0] * ubar**2
        assert float(np.sum(h)) == pytest.approx(float(np.sum(ubar)), rel=1e-12)
    flat = building_from_dict("h1", {**HOUSE, "ambient_c": 31.0, "supply_kwh": 1.0})
    (u,) = steady_input(flat, 1)[:, 0]
    assert u == pytest.approx(7.0 * 0.5 / (2.5 * 2.0)) and flat.H[0, 0] * u**2 == pytest.approx(u, rel=1e-12)
    # a given resource_weight is kept; no operating point to calibrate at is refused, naming the field
    assert building_from_dict("h1", {**HOUSE, "resource_weight": 1.0}).H[0, 0] == 1.0
    with pytest.raises(solver.InvalidMarketError, match="resource_weight") as info:
        building_from_dict("h1", {**HOUSE, "ambient_c": 24.0})
    assert info.value.field == "resource_weight" and info.value.rule == "operating_point"


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"cop": -1.0}, "agent 'h1': cop must be positive"),
        ({"colour": "red"}, "agent 'h1': unknown building field"),
        ({"supply_kwh": [1.0, -1.0, 0.0, 0.0]}, "agent 'h1': supply_kwh must be ≥ 0"),
        ({"thermal_resistance_c_per_kw": True}, "agent 'h1': thermal_resistance_c_per_kw must contain numbers"),
    ],
)
def test_building_from_dict_names_the_culprit(change: dict[str, Any], match: str) -> None:
    data = {**HOUSE, **change}
    with pytest.raises(solver.InvalidMarketError, match=match):
        building_from_dict("h1", data)


def test_building_missing_field_is_named() -> None:
    data = {k: v for k, v in HOUSE.items() if k != "cop"}
    with pytest.raises(solver.InvalidMarketError, match="agent 'h1': building is missing cop"):
        building_from_dict("h1", data)


def test_scenario_building_agents_load_and_reject_mixed_fields() -> None:
    scen: dict[str, Any] = {
        "horizon": 4,
        "agents": [{"name": "h1", "building": HOUSE}, {"name": "h2", "building": HOUSE}],
    }
    market = solver.market_from_dict(scen)
    assert market.n == 2 and all(a.tracking for a in market.agents)
    bad = copy.deepcopy(scen)
    bad["agents"][0]["q"] = 1.0
    with pytest.raises(solver.InvalidMarketError, match="agent 'h1': a building agent takes only name and building"):
        solver.market_from_dict(bad)


@pytest.fixture(scope="module")
def example() -> solver.Market:
    return solver.load_market(EXAMPLE)


@pytest.fixture(scope="module")
def example_result(example: solver.Market) -> solver.ClearingResult:
    return solver.clear(example)


def test_microgrid_example_shape_and_supply(example: solver.Market) -> None:
    data = json.loads(EXAMPLE.read_text(encoding="utf-8"))
    buildings = [a for a in data["agents"] if "building" in a]
    assert len(buildings) >= 20
    assert example.horizon == 24
    ambient = np.array(buildings[0]["building"]["ambient_c"])
    assert 12 <= int(np.argmax(ambient)) <= 17 and ambient.max() >= 34.0  # a hot afternoon
    pv = np.sum([b["building"]["supply_kwh"] for b in buildings], axis=0)
    assert pv[0] == 0.0 and pv[12] > 0.5 * pv.max()  # no sun at midnight, a PV curve at noon
    # tracking is feasible: the supply covers Σ ū(t)ᵀHū(t) at every hour
    steady = np.zeros(24)
    for a in example.agents:
        u = steady_input(a, 24)
        steady += np.einsum("ti,ij,tj->t", u, a.H, u)
    assert np.all(example.total_supply() > 1.1 * steady)


def test_microgrid_example_clears_with_certificate(example_result: solver.ClearingResult) -> None:
    r = example_result
    assert r.equilibrium.best_response_gap < 1e-5
    assert r.equilibrium.balance_residual < 1e-10 * float(np.max(r.supply))  # kWh: the engine's KKT tolerance
    assert r.kkt.primal < 1e-6
    # the warm night start is expensive, the midday PV surplus is free
    assert r.argmax_t == 0 and r.max_price > r.price_threshold  # type: ignore[operator]
    assert np.all(r.prices[14:16] <= 1e-9)
    # buildings end close to their setpoints
    for a, agent in zip(r.agents, solver.load_market(EXAMPLE).agents, strict=True):
        if agent.x_ref is not None:
            assert abs(a.states[-1, 0] - agent.x_ref[0]) < 1.0


def test_microgrid_example_engines_agree(example: solver.Market, example_result: solver.ClearingResult) -> None:
    other = solver.clear(example, engine="cvxpy" if example_result.solver.engine != "cvxpy" else "newton")
    np.testing.assert_allclose(other.prices, example_result.prices, atol=1e-4 * example_result.max_price)


def test_microgrid_example_shaping_brings_price_to_cap(example: solver.Market) -> None:
    s = solver.delta_max(example, method="bisection", initial_upper=1.0, steps=30)
    assert s.lambda_bar is not None and s.lambda_bar <= 0.30 * (1 + 1e-6)
    shaped = solver.clear(example.with_uniform_q(s.delta_max))
    assert shaped.max_price == pytest.approx(0.30, rel=1e-4)
    assert shaped.within_threshold


def test_microgrid_infinite_horizon_constant_weather() -> None:
    houses = [
        building_agent(
            f"h{i}",
            thermal_resistance=2.0 + i,
            thermal_capacitance=10.0,
            cop=3.0,
            setpoint=24.0,
            ambient=32.0,
            pv_excess=1.5,  # ū = 8/(3 R_th) kWh: Σ ū² ≈ 3.01 < 4.5
            comfort_weight=0.2,
            effort_weight=0.05,
            initial=27.0,
        )
        for i in range(3)
    ]
    r = clear_infinite(solver.Market(agents=tuple(houses), horizon=None))
    assert r.infinite is not None and r.infinite["certified"] is True
    assert r.infinite["zero_after"] >= 0  # cooling down from 27 °C costs something
    for a in r.agents:
        assert abs(a.states[-1, 0] - 24.0) < 0.05


def test_synthetic_days_is_seeded_and_repeats_the_example_day_without_variation() -> None:
    data = json.loads(EXAMPLE.read_text())
    day = np.array(data["agents"][0]["building"]["ambient_c"])
    w = solver.synthetic_days(3, pv_peak_kwh=[1.0, 2.0], drift_c=0.0, min_clearness=1.0)
    assert w.ambient_c.shape == (72,) and w.pv_excess_kwh.shape == (2, 72) and w.intervals_per_day == 24
    np.testing.assert_allclose(np.round(w.ambient_c, 2), np.tile(day, 3), rtol=0, atol=1e-12)
    np.testing.assert_allclose(w.pv_excess_kwh[1], 2.0 * w.pv_excess_kwh[0], rtol=1e-15)
    np.testing.assert_array_equal(w.pv_excess_kwh[:, :24], w.pv_excess_kwh[:, 24:48])
    again = solver.synthetic_days(3, pv_peak_kwh=[1.0, 2.0])
    other = solver.synthetic_days(3, pv_peak_kwh=[1.0, 2.0], seed=7)
    assert np.array_equal(again.ambient_c, solver.synthetic_days(3, pv_peak_kwh=[1.0, 2.0]).ambient_c)
    assert not np.array_equal(again.ambient_c, other.ambient_c)


def test_synthetic_days_pv_is_a_clouded_bell_and_the_ambient_drifts() -> None:
    w = solver.synthetic_days(7, pv_peak_kwh=[3.0], interval_minutes=30, min_clearness=0.4, seed=1)
    K = w.intervals_per_day
    assert K == 48 and w.ambient_c.shape == (7 * K,)
    pv = w.pv_excess_kwh[0].reshape(7, K)
    assert np.all(pv >= 0.0) and np.all(pv[:, :12] == 0.0) and np.all(pv[:, 38:] == 0.0)  # night: 00-06, 19-24
    np.testing.assert_allclose(pv.max(axis=1), 3.0 * w.clearness * pv_bell(np.array([12.0]), interval_hours=0.5))
    assert np.all((w.clearness >= 0.4) & (w.clearness <= 1.0)) and np.ptp(w.clearness) > 0.1
    daily = w.ambient_c.reshape(7, K)
    swing = (daily.max(axis=1) - daily.min(axis=1)) / 2
    assert np.all(np.abs(swing - 6.0) < 1.0)  # the diurnal cycle, give or take the drift within a day
    assert np.ptp(daily.mean(axis=1)) > 0.3  # the daily mean moves


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"days": 0}, "days"),
        ({"days": 2, "interval_minutes": 7}, "interval_minutes"),
        ({"days": 2, "pv_peak_kwh": [-1.0]}, "pv_peak_kwh"),
        ({"days": 2, "min_clearness": 0.0}, "min_clearness"),
    ],
)
def test_synthetic_days_bad_input_names_the_field(kwargs: dict[str, Any], field: str) -> None:
    kwargs = {"pv_peak_kwh": [1.0], **kwargs}
    with pytest.raises(solver.InvalidMarketError) as info:
        solver.synthetic_days(**kwargs)
    assert info.value.field == field
