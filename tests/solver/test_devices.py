"""Devices (docs/devices.md): bounds, linear resource terms and fixed inputs, cleared by the interior
engine, checked against the cvxpy + Clarabel reference that models the same bounds, certified from
prices, schedules and bound multipliers, and every bound checked here on the returned schedules."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import solver
from solver.errors import InvalidMarketError, NumericalError
from solver.model import Agent, GridConnection, Market

N = 24


def _agent(**fields: Any) -> Agent:
    """An Agent from scenario-like input (lists, numbers), as a researcher writes it."""
    return Agent(**fields)


def _building(i: int, scale: float = 1.0) -> Agent:
    """A cooled building: x the indoor temperature deviation (°C), u ≥ 0 its cooling effort, x ≤ 3 °C."""
    return _agent(
        name=f"building{i}",
        A=[[0.9]],
        B=[[-0.5]],
        H=[[1.0]],
        R=[[0.2]],
        Q=[[0.3 + 0.1 * i]],
        x0=[2.0 + 0.1 * i],
        supply=list(scale * (1.0 + 0.9 * np.sin(np.arange(N) / 4.0) + 0.1 * i)),
        u_min=0.0,
        u_max=1.2,
        x_max=[3.0],
    )


def _battery(i: int) -> Agent:
    """A battery: SoC x (kWh), charge u_c and discharge u_d (kWh per interval), efficiencies 0.95,
    electricity linear in the input (H = 0, g = [1, −1]), SoC between 0.5 and 5 kWh."""
    return _agent(
        name=f"battery{i}",
        A=[[1.0]],
        B=[[0.95, -1.0 / 0.95]],
        H=[[0.0, 0.0], [0.0, 0.0]],
        R=[[0.01, 0.0], [0.0, 0.01]],
        Q=[[1e-4]],
        x0=[2.0 + 0.5 * i],
        supply=[0.0] * N,
        g=[1.0, -1.0],
        u_min=[0.0, 0.0],
        u_max=[1.0, 1.0],
        x_min=[0.5],
        x_max=[5.0],
    )


def _ev(i: int, target: float = 6.0) -> tuple[Agent, int, slice]:
    """An EV away over intervals 4+i..11 (input fixed at 0), SoC ≥ ``target`` when it leaves."""
    leave = 4 + i
    away = slice(leave, 12)
    u_max = np.full((N, 1), 2.0)
    u_max[away] = 0.0
    x_min = np.full((N, 1), -np.inf)
    x_min[leave - 1] = target  # row t bounds x(t+1): the SoC at the departure instant
    agent = _agent(
        name=f"ev{i}",
        A=[[1.0]],
        B=[[0.9]],
        H=[[0.05]],
        R=[[0.02]],
        Q=[[1e-4]],
        x0=[2.0],
        supply=[0.0] * N,
        g=[1.0],
        u_min=np.zeros((N, 1)),
        u_max=u_max,
        x_min=x_min,
        x_max=[10.0],
    )
    return agent, leave, away


def _market(*, grid: bool, scale: float = 1.0, buildings: int = 3, batteries: int = 2, evs: int = 2) -> Market:
    agents = [_building(i, scale) for i in range(buildings)]
    agents += [_battery(i) for i in range(batteries)]
    agents += [_ev(i)[0] for i in range(evs)]
    connection = None
    if grid:
        connection = GridConnection(
            import_price=np.full(N, 0.3),
            export_price=np.full(N, 0.05),
            import_limit=np.full(N, 0.5),
            export_limit=np.full(N, 1.0),
        )
    return Market(agents=tuple(agents), horizon=N, grid=connection)


def _check_bounds(market: Market, result: solver.ClearingResult) -> None:
    """Every schedule within its agent's bounds, and its states the dynamics of its inputs (checked here)."""
    for agent, out in zip(market.agents, result.agents, strict=True):
        u_lo, u_hi, x_lo, x_hi = agent.bounds_over(N)
        x = np.asarray(agent.x0, dtype=float)
        for t in range(N):
            x = agent.A @ x + agent.B @ out.inputs[t]
            assert np.allclose(out.states[t + 1], x, atol=1e-9)
        tol = 1e-7
        assert np.all(out.inputs >= u_lo - tol) and np.all(out.inputs <= u_hi + tol), agent.name
        assert np.all(out.states[1:] >= x_lo - tol) and np.all(out.states[1:] <= x_hi + tol), agent.name


@pytest.mark.parametrize(
    "grid,scale",
    [(False, 1.0), (False, 0.5), (True, 0.6), (True, 0.3)],
    ids=["islanded", "short", "grid", "grid-short"],
)
def test_interior_matches_the_reference_and_certifies(grid: bool, scale: float) -> None:
    market = _market(grid=grid, scale=scale)
    result = solver.clear(market)
    reference = solver.clear(market, engine="cvxpy")
    assert result.solver.engine == "interior" and result.solver.status == "optimal"
    assert result.certificate.certified and reference.certificate.certified
    scale_price = max(float(np.max(reference.prices)), 1e-9)
    assert np.max(np.abs(result.prices - reference.prices)) <= 1e-6 * scale_price
    assert np.max(result.prices) > 0.0  # a market where prices bind somewhere
    _check_bounds(market, result)
    _check_bounds(market, reference)


def test_ev_sessions_hold_their_inputs_and_meet_their_targets() -> None:
    market = _market(grid=True, scale=0.6)
    result = solver.clear(market)
    for i in range(2):
        _, leave, away = _ev(i)
        out = next(a for a in result.agents if a.name == f"ev{i}")
        assert np.all(out.inputs[away] == 0.0)  # away: exactly nothing
        assert out.states[leave, 0] >= 6.0 - 1e-7
        assert out.bound_multipliers is not None and np.all(out.bound_multipliers["x_lo"] >= 0.0)
    batteries = [a for a in result.agents if a.name.startswith("battery")]
    # a battery's electricity is charge − discharge: it can deliver energy to the community
    assert any(np.min(b.resource_use) < -1e-3 for b in batteries)


def test_an_unreachable_target_is_infeasible() -> None:
    agents = [_building(0), _ev(0, target=9.5)[0]]  # 2 + 4 × 1.8 = 9.2 < 9.5 at full power
    market = Market(agents=tuple(agents), horizon=N)
    with pytest.raises(NumericalError) as err:
        solver.clear(market)
    assert err.value.status == "infeasible"


def test_interior_without_bounds_matches_newton() -> None:
    """On agents without bounds (only a linear resource term's absence) the interior engine's steps
    are the agents' plain Riccati recursions: the same prices as the Newton engine."""
    plain = [
        _agent(
            name=f"b{i}",
            A=[[0.9, 0.1], [0.0, 0.8]],
            B=[[0.5], [0.3]],
            H=[[1.0 + 0.2 * i]],
            R=[[0.1]],
            Q=[[1.0, 0.0], [0.0, 0.5]],
            x0=[1.0 + i, -0.5],
            supply=list(0.4 + 0.2 * np.cos(np.arange(N) / 3.0)),
        )
        for i in range(4)
    ]
    market = Market(agents=tuple(plain), horizon=N)
    newton = solver.clear(market)
    interior = solver.clear(market, engine="interior")
    assert interior.certificate.certified
    assert np.max(np.abs(newton.prices - interior.prices)) <= 1e-6 * float(np.max(newton.prices))


def _outcome_inputs(result: solver.ClearingResult) -> tuple[list[np.ndarray], list[dict[str, np.ndarray] | None]]:
    return [a.inputs for a in result.agents], [a.bound_multipliers for a in result.agents]


def test_the_certificate_refuses_forgeries() -> None:
    market = _market(grid=True, scale=0.6)
    result = solver.clear(market)
    schedules, multipliers = _outcome_inputs(result)
    assert solver.certify(market, result.prices, schedules=schedules, multipliers=multipliers).certified
    # a forged price
    forged = solver.certify(market, 1.1 * result.prices, schedules=schedules, multipliers=multipliers)
    assert not forged.certified
    # a schedule that violates a bound: a building cooling beyond its rating
    over = [s.copy() for s in schedules]
    over[0][5] = 1.5
    verdict = solver.certify(market, result.prices, schedules=over, multipliers=multipliers)
    assert not verdict.certified and verdict.residual("bound")[5] > 1e-3
    # a bound multiplier of the wrong sign
    flipped = [None if m is None else {k: v.copy() for k, v in m.items()} for m in multipliers]
    ev = next(j for j, a in enumerate(result.agents) if a.name == "ev0")
    entry = flipped[ev]
    assert entry is not None
    t = int(np.argmax(entry["x_lo"][:, 0]))
    assert entry["x_lo"][t, 0] > 1e-6
    entry["x_lo"][t, 0] = -entry["x_lo"][t, 0]
    verdict = solver.certify(market, result.prices, schedules=schedules, multipliers=flipped)
    assert not verdict.certified and verdict.residual("bound_sign")[t] > 1e-3
    # a multiplier on a bound the agent does not have (a battery's SoC has no bound at... every t it has;
    # a building has no lower bound on its temperature)
    stray = [None if m is None else {k: v.copy() for k, v in m.items()} for m in multipliers]
    first = stray[0]
    assert first is not None
    first["x_lo"][3, 0] = 0.5
    assert not solver.certify(market, result.prices, schedules=schedules, multipliers=stray).certified
    # the certificate needs the schedules of a market with devices
    with pytest.raises(InvalidMarketError) as err:
        solver.certify(market, result.prices)
    assert err.value.field == "schedules"


def test_results_carry_multipliers_only_for_bounded_agents() -> None:
    market = _market(grid=False, buildings=2, batteries=1, evs=0)
    result = solver.clear(market)
    as_json = json.loads(json.dumps(result.agents[0].to_dict()))
    assert set(as_json["bound_multipliers"]) == {"u_lo", "u_hi", "x_lo", "x_hi"}
    assert result.certificate.devices is not None
    assert set(result.certificate.to_dict()["residuals"]) >= {"stationarity", "bound", "bound_sign"}


@pytest.mark.parametrize(
    "change,field,rule",
    [
        ({"u_min": 2.0}, "u_min", "bounds_crossed"),
        ({"x_min": np.full((N - 1, 1), 0.0)}, "x_min", "length"),
        ({"u_max": [[1.0, 2.0]]}, "u_max", "shape"),
        ({"u_max": [float("nan")]}, "u_max", "finite"),
        ({"g": [1.0, 2.0]}, "g", "shape"),
    ],
)
def test_bounds_are_validated(change: dict[str, object], field: str, rule: str) -> None:
    base = {
        "name": "dev",
        "A": [[1.0]],
        "B": [[1.0]],
        "H": [[0.0]],
        "R": [[0.1]],
        "Q": [[1e-3]],
        "x0": [1.0],
        "supply": [1.0] * N,
        "u_min": 0.0,
        "u_max": 1.0,
        "g": [1.0],
    }
    with pytest.raises(InvalidMarketError) as err:
        Market(agents=(_agent(**{**base, **change}),), horizon=N)
    assert err.value.field == field and err.value.rule == rule
    assert "'dev'" in str(err.value)


def test_where_devices_are_not_modelled_the_solver_says_so() -> None:
    device = _battery(0)
    with pytest.raises(InvalidMarketError) as err:
        _agent(name="plain", A=[[1.0]], B=[[1.0]], H=[[0.0]], R=[[0.1]], Q=[[1.0]], x0=[0.0], supply=[1.0])
    assert err.value.rule == "positive_definite"  # an agent without bounds keeps H ≻ 0
    with pytest.raises(InvalidMarketError) as err:
        Market(agents=(device,), horizon=None)
    assert err.value.rule == "finite_horizon"
    market = Market(agents=(_building(0), device), horizon=N)
    with pytest.raises(InvalidMarketError) as err:
        solver.clear(market, engine="newton")
    assert err.value.rule == "devices"


def test_a_scenario_file_describes_devices(tmp_path: Path) -> None:
    """A researcher's scenario: null is "no bound" in a per-interval series."""
    leave = 3
    x_min: list[float | None] = [None] * N
    x_min[leave - 1] = 4.0
    scenario = {
        "horizon": N,
        "agents": [
            {
                "name": "ev",
                "A": [[1.0]],
                "B": [[0.9]],
                "H": [[0.05]],
                "R": [[0.02]],
                "Q": [[1e-4]],
                "x0": [1.0],
                "supply": [0.0] * N,
                "g": [1.0],
                "u_min": [0.0],
                "u_max": [2.0],
                "x_min": [[v] for v in x_min],
            },
            {
                "name": "pv",
                "A": [[0.5]],
                "B": [[1.0]],
                "H": [[1.0]],
                "R": [[1.0]],
                "q": 1.0,
                "x0": [0.0],
                "supply": [2.0] * N,
            },
        ],
    }
    path = tmp_path / "ev.json"
    path.write_text(json.dumps(scenario))
    market = solver.load_market(path)
    result = solver.clear(market)
    assert result.certificate.certified
    assert result.agents[0].states[leave, 0] >= 4.0 - 1e-7


# --- the builders, in honest units ---------------------------------------------------------


def test_a_battery_conserves_its_energy_and_pays_its_wear() -> None:
    from solver.devices import battery_agent

    bat = battery_agent(
        "bat",
        horizon=N,
        capacity_kwh=10.0,
        max_charge_kw=4.0,
        max_discharge_kw=3.0,
        initial_soc_kwh=5.0,
        charge_efficiency=0.9,
        discharge_efficiency=0.8,
        soc_min_kwh=1.0,
        cycle_cost_per_kwh=0.01,
        interval_minutes=15.0,
    )
    market = Market(agents=(bat, _building(0), _building(1)), horizon=N)
    result = solver.clear(market)
    assert result.certificate.certified
    out = result.agents[0]
    charge, discharge = out.inputs[:, 0], out.inputs[:, 1]
    assert np.all(charge <= 4.0 * 0.25 + 1e-9) and np.all(discharge <= 3.0 * 0.25 + 1e-9)
    assert np.allclose(np.diff(out.states[:, 0]), 0.9 * charge - discharge / 0.8, atol=1e-12)
    assert np.allclose(out.resource_use, charge - discharge, atol=1e-12)  # the meter's kWh, no quadratic
    assert np.all(out.states[1:, 0] >= 1.0 - 1e-7) and np.all(out.states[1:, 0] <= 10.0 + 1e-7)
    reference = solver.clear(market, engine="cvxpy")
    assert abs(result.welfare - reference.welfare) <= 1e-7 * abs(reference.welfare)


def test_an_ev_session_refuses_a_target_it_cannot_reach() -> None:
    from solver.devices import ev_session_agent

    with pytest.raises(InvalidMarketError) as err:
        ev_session_agent(
            "ev",
            horizon=N,
            capacity_kwh=60.0,
            max_charge_kw=7.4,
            arrival=2,
            departure=6,
            soc_at_arrival_kwh=20.0,
            target_soc_kwh=50.0,  # 20 + 4 h × 7.4 kW × 0.9 = 46.6 kWh
            interval_minutes=60.0,
            session="sessions[3]",
        )
    assert err.value.field == "sessions[3].target_soc_kwh" and err.value.rule == "unreachable"
    assert "sessions[3]" in str(err.value) and "46.6" in str(err.value)


def test_an_ev_session_charges_only_while_plugged_in() -> None:
    from solver.devices import ev_session_agent

    ev = ev_session_agent(
        "ev",
        horizon=N,
        capacity_kwh=60.0,
        max_charge_kw=7.4,
        arrival=2,
        departure=10,
        soc_at_arrival_kwh=20.0,
        target_soc_kwh=45.0,
        interval_minutes=60.0,
    )
    market = Market(agents=(ev, _building(0, scale=6.0)), horizon=N)
    result = solver.clear(market)
    assert result.certificate.certified
    u = result.agents[0].inputs[:, 0]
    assert np.all(u[:2] == 0.0) and np.all(u[10:] == 0.0)
    assert result.agents[0].states[10, 0] >= 45.0 - 1e-7
    assert np.all(u <= 7.4 + 1e-9)


def test_an_ev_with_two_sessions_clears_as_its_two_sessions_side_by_side() -> None:
    """solver.ev_agent: one car's sessions in one agent, one state of charge per session: the same
    market as the sessions as separate agents (the same prices, to the certificate's tolerance),
    each session charging only while plugged in and meeting its target at its departure."""
    common: dict[str, Any] = {"horizon": N, "capacity_kwh": 60.0, "max_charge_kw": 7.4, "interval_minutes": 60.0}
    sessions: list[dict[str, Any]] = [
        {"arrival": -3, "departure": 7, "soc_at_arrival_kwh": 20.0, "target_soc_kwh": 40.0},
        {"arrival": 18, "departure": 30, "soc_at_arrival_kwh": 25.0, "target_soc_kwh": 45.0},
        {"arrival": 9, "departure": 14, "soc_at_arrival_kwh": 30.0, "target_soc_kwh": 38.0},
    ]
    ordered = [sessions[0], sessions[2], sessions[1]]
    ev = solver.ev_agent("ev", sessions=ordered, **common)
    assert ev.A.shape == (3, 3) and ev.B.shape == (3, 3) and list(ev.x0) == [20.0, 30.0, 25.0]
    parts = [solver.ev_session_agent(f"ev{k}", **s, **common) for k, s in enumerate(ordered)]
    buildings = tuple(_building(i, scale=6.0) for i in range(2))
    one = solver.clear(Market(agents=(ev, *buildings), horizon=N), engine="interior")
    apart = solver.clear(Market(agents=(*parts, *buildings), horizon=N), engine="interior")
    assert one.certificate.certified and apart.certificate.certified
    np.testing.assert_allclose(one.prices, apart.prices, rtol=1e-6, atol=1e-8)
    u, x = one.agents[0].inputs, one.agents[0].states
    for k, s in enumerate(ordered):
        start, stop = max(0, s["arrival"]), min(N, s["departure"])
        outside = np.ones(N, dtype=bool)
        outside[start:stop] = False
        assert np.all(u[outside, k] == 0.0)
        if s["departure"] <= N:
            assert x[s["departure"], k] >= s["target_soc_kwh"] - 1e-7
    np.testing.assert_allclose(one.agents[0].resource_use, u.sum(axis=1), atol=1e-12)
    # a scenario file's "ev" object is the same agent
    from solver.devices import device_from_dict

    described = {k: v for k, v in common.items() if k != "horizon"} | {"sessions": ordered}
    same = device_from_dict("ev", "ev", described, horizon=N)
    np.testing.assert_array_equal(same.B, ev.B)
    np.testing.assert_array_equal(same.u_max, ev.u_max)
    # away all window: one state, nothing drawn
    away = solver.ev_agent("ev", sessions=[], **common)
    idle = solver.clear(Market(agents=(away, *buildings), horizon=N), engine="interior")
    assert idle.certificate.certified and np.all(idle.agents[0].inputs == 0.0)


def test_an_ev_refuses_two_sessions_at_once_naming_the_later() -> None:
    common: dict[str, Any] = {"horizon": N, "capacity_kwh": 60.0, "max_charge_kw": 7.4, "interval_minutes": 60.0}
    first: dict[str, Any] = {"arrival": 0, "departure": 8, "soc_at_arrival_kwh": 20.0, "target_soc_kwh": 40.0}
    second: dict[str, Any] = {
        "arrival": 6,
        "departure": 12,
        "soc_at_arrival_kwh": 20.0,
        "target_soc_kwh": 30.0,
        "label": "s-9",
    }
    with pytest.raises(InvalidMarketError) as err:
        solver.ev_agent("ev", sessions=[first, second], **common)
    assert err.value.field == "s-9.arrival" and err.value.rule == "overlap"
    with pytest.raises(InvalidMarketError) as err:
        solver.ev_agent("ev", sessions=[{**first, "kwh": 3.0}], **common)
    assert err.value.rule == "unknown_field" and err.value.field == "kwh"
    with pytest.raises(InvalidMarketError) as err:
        solver.ev_agent("ev", sessions=[{"arrival": 0, "departure": 8, "soc_at_arrival_kwh": 2.0}], **common)
    assert err.value.field == "sessions[0].target_soc_kwh" and err.value.rule == "required"


def test_a_heat_pump_draws_its_heat_over_its_cop() -> None:
    from solver.devices import heat_pump_agent

    cop = np.linspace(2.5, 3.5, N)
    hp = heat_pump_agent(
        "hp",
        horizon=N,
        thermal_resistance_c_per_kw=5.0,
        thermal_capacitance_kwh_per_c=4.0,
        cop=cop,
        rated_kw=2.0,
        setpoint_c=21.0,
        ambient_c=2.0,
        initial_c=20.0,
        comfort_weight=0.1,
        comfort_band_c=(19.0, 23.0),
        supply_kwh=1.5,
        interval_minutes=60.0,
    )
    market = Market(agents=(hp,), horizon=N)
    result = solver.clear(market)
    assert result.certificate.certified
    out = result.agents[0]
    heat = out.inputs[:, 0]
    assert np.allclose(out.resource_use, heat / cop, atol=1e-12)
    assert np.all(heat >= -1e-9) and np.all(heat / cop <= 2.0 + 1e-9)
    assert np.all(out.states[1:, 0] >= 19.0 - 1e-7) and np.all(out.states[1:, 0] <= 23.0 + 1e-7)
    assert np.max(result.prices) > 0.0  # 1.5 kWh of PV cannot hold 21 °C against 2 °C outside


def test_a_mixed_community_clears_certified_with_its_welfare_the_references() -> None:
    """Heat pumps, batteries and EV sessions on a feeder-limited grid: where the devices' demand is
    flat in λ the price of an interval need not be unique, so the engines are compared on the welfare,
    and each answer's prices certified."""
    import importlib.util

    path = Path(__file__).resolve().parents[2] / "bench" / "devices_market.py"
    spec = importlib.util.spec_from_file_location("devices_market", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    mixed_market = module.mixed_market

    market = mixed_market(15, horizon=48)
    result = solver.clear(market)
    reference = solver.clear(market, engine="cvxpy")
    assert result.certificate.certified and reference.certificate.certified
    assert abs(result.welfare - reference.welfare) <= 1e-7 * abs(reference.welfare)
    _check_bounds_any(market, result)


def _check_bounds_any(market: Market, result: solver.ClearingResult) -> None:
    T = market.horizon
    assert T is not None
    for agent, out in zip(market.agents, result.agents, strict=True):
        u_lo, u_hi, x_lo, x_hi = agent.bounds_over(T)
        assert np.all(out.inputs >= u_lo - 1e-7) and np.all(out.inputs <= u_hi + 1e-7), agent.name
        assert np.all(out.states[1:] >= x_lo - 1e-7) and np.all(out.states[1:] <= x_hi + 1e-7), agent.name


def test_delta_max_on_devices_is_the_safe_search_with_its_box_checked() -> None:
    """No theorem states δ_max with bounds: the safe search is offered (on the interior engine), with
    the box (0, δ_max]ⁿ sampled as for tracking markets, and it keeps its promise at the corner and
    at other preferences below the cap; the methods that rest on a theorem or on monotonicity are
    refused naming the safe search."""
    market = _market(grid=False, buildings=2, batteries=1, evs=1).with_price_threshold(0.01)
    result = solver.delta_max(market, box=2)
    assert result.delta_max is not None and result.delta_max > 0
    assert result.verification is not None and "box points" in result.verification.statement
    assert solver.clear(market.with_uniform_q(result.delta_max)).max_price <= 0.01 * (1 + 1e-6)
    rng = np.random.default_rng(3)
    for _ in range(3):  # preferences of their own, each ≤ δ_max
        qs = result.delta_max * rng.uniform(0.05, 1.0, len(market.agents))
        capped = Market(
            agents=tuple(replace(a, Q=q * np.eye(a.d)) for a, q in zip(market.agents, qs, strict=True)),
            horizon=market.horizon,
            price_threshold=market.price_threshold,
        )
        assert solver.clear(capped).max_price <= 0.01 * (1 + 1e-4)
    for method in ("theorem2", "theorem3", "bisection", "regula-falsi"):
        with pytest.raises(InvalidMarketError) as err:
            solver.delta_max(market, method=method)
        assert err.value.rule == "devices" and "safe" in str(err.value)


def test_a_device_resting_at_its_bound_in_a_market_without_price() -> None:
    """Every input at its lower bound, supply left over: λ* = 0 and the bound multipliers carry the
    whole gradient (2Q Σ x): the engine judges its stationarity against them, not against 2Ru + λJ,
    which vanish there."""
    agent = _agent(
        name="rest",
        A=[[1.0]],
        B=[[1.0]],
        H=[[0.0]],
        R=[[1.0]],
        Q=[[1.0]],
        x0=[0.5],
        supply=[1.0] * 3,
        g=[1.0],
        u_min=[0.0],
        u_max=[1.0],
    )
    result = solver.clear(Market(agents=(agent,), horizon=3))
    assert result.certificate.certified
    assert np.max(result.prices) <= 1e-9
    assert np.max(np.abs(result.agents[0].inputs)) <= 1e-9
    nu = result.agents[0].bound_multipliers
    assert nu is not None
    # ν_lo(t) = 2Q Σ_{s>t} x(s) with x ≡ 0.5: 3, 2, 1 (terminal weight Q: 2·0.5 at N)
    np.testing.assert_allclose(nu["u_lo"][:, 0], [3.0, 2.0, 1.0], rtol=1e-6)


@pytest.mark.parametrize("grid", [False, True])
def test_compiled_and_numpy_kernels_give_the_same_step(grid: bool, monkeypatch: pytest.MonkeyPatch) -> None:
    import solver.kernels

    market = _market(grid=grid, scale=0.6)
    compiled = solver.clear(market)
    monkeypatch.setattr(solver.kernels, "KERNELS", "numpy")
    plain = solver.clear(market)
    assert compiled.certificate.certified and plain.certificate.certified
    assert np.max(np.abs(compiled.prices - plain.prices)) <= 1e-7 * float(np.max(plain.prices))


def test_the_devices_example_clears_as_the_docs_say(capsys: pytest.CaptureFixture[str]) -> None:
    """docs/devices.md, "Try it": examples/devices.json through the CLI, as written."""
    from service.cli.scenarios import main as cli_main

    example = Path(__file__).resolve().parents[2] / "examples" / "devices.json"
    assert cli_main(["clear", str(example), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["certificate"]["certified"] and out["solver"]["engine"] == "interior"
    prices = np.array(out["prices"])
    # the night: the EV and the heat pumps import to the feeder's limit, priced at or just above the tariff
    assert np.all(prices[:7] >= 0.27 - 1e-6) and np.all(prices[:7] <= 0.28)
    assert np.all(prices <= out["price_threshold"])
    agents = {a["name"]: a for a in out["agents"]}
    # the EV leaves at 07:00 with its target, having charged only while plugged in
    ev = agents["ev-b"]
    assert ev["states"][7][0] >= 45.0 - 1e-6 and all(u[0] == 0.0 for u in ev["inputs"][7:])
    # midday PV is more than the street uses: the price falls to the export price
    assert np.min(prices[10:14]) == pytest.approx(0.08, abs=1e-6)
    # nothing is imported at the 0.39 peak: the battery, charged from the midday PV, covers the houses
    street = np.sum([a["resource_use"] for a in out["agents"]], axis=0)
    assert np.max(np.abs(street[17:21])) <= 1e-6
    assert np.all(np.array(agents["battery-a"]["resource_use"][17:21]) < -0.5)
    assert np.all(np.array(agents["battery-a"]["resource_use"][10:15]) > 0.5)


@pytest.mark.parametrize(
    "device,field,rule",
    [
        ({"battery": {"capacity": 10.0}}, "capacity", "unknown_field"),
        (
            {"battery": {"capacity_kwh": 10.0, "max_charge_kw": 4.0, "max_discharge_kw": 4.0}},
            "battery.initial_soc_kwh",
            "required",
        ),
        (
            {"battery": {"capacity_kwh": -1.0, "max_charge_kw": 4.0, "max_discharge_kw": 4.0, "initial_soc_kwh": 1.0}},
            "capacity_kwh",
            "range",
        ),
        (
            {
                "ev_session": {
                    "capacity_kwh": 60,
                    "max_charge_kw": 7.4,
                    "arrival": 0,
                    "departure": 2,
                    "soc_at_arrival_kwh": 10,
                    "target_soc_kwh": 40,
                }
            },
            "sessions[0].target_soc_kwh",
            "unreachable",
        ),
        ({"battery": {}, "A": [[1.0]]}, "A", "unknown_field"),
    ],
)
def test_a_scenario_device_names_the_field_it_refuses(device: dict[str, Any], field: str, rule: str) -> None:
    scenario = {"horizon": 4, "agents": [{"name": "dev", **device}]}
    with pytest.raises(InvalidMarketError) as err:
        solver.market_from_dict(scenario)
    assert err.value.field == field and err.value.rule == rule and "'dev'" in str(err.value)


def test_the_cli_refuses_a_bad_device_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from service.cli.scenarios import main as cli_main

    path = tmp_path / "bad.json"
    path.write_text(json.dumps({"horizon": 4, "agents": [{"name": "dev", "battery": {"capacity": 10}}]}))
    assert cli_main(["clear", str(path)]) != 0
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "capacity" in err and "Traceback" not in err


@pytest.mark.parametrize("q", [1.0, 10.0])
def test_batteries_with_a_strong_state_of_charge_weight_clear_certified_within_their_bounds(q: float) -> None:
    """With every Q_i = q·I (what δ_max's search asks) the batteries hold their state of charge at
    its lower bound with charge and discharge both at 0 — a degenerate corner. The market still
    clears to certified prices inside every bound (by the interior engine, or by the reference it
    falls back to when the interior iteration does not converge; which one is not asserted)."""
    market = _market(grid=False, evs=0).with_uniform_q(q)
    result = solver.clear(market)
    assert result.certificate.certified
    _check_bounds_any(market, result)


def test_a_block_singular_to_rounding_is_solved_with_a_ridge() -> None:
    from solver.interior_system import _solve_guarded

    a = 5.47e14  # charge and discharge with the same barrier weight: an exactly singular block
    S = np.array([[[a, -a], [-a, a]], [[2.0, 0.5], [0.5, 1.0]]])
    rhs = np.array([[[1.0], [-1.0]], [[1.0], [2.0]]])
    out = _solve_guarded(S, rhs)
    assert np.all(np.isfinite(out))
    ridge = 1e-13 * a
    np.testing.assert_allclose((S[0] + ridge * np.eye(2)) @ out[0], rhs[0], rtol=1e-9)
    np.testing.assert_allclose(out[1], np.linalg.solve(S[1], rhs[1]), rtol=1e-12, atol=1e-12)
