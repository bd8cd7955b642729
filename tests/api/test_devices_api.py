"""A home battery registered over HTTP (docs/devices.md): its matrices derived, its bounds for each
window, cleared by the interior engine next to the community's buildings, certified, and each
schedule within the battery's limits (checked here, not by the service)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from service.bridge import Snapshot

from .support import (
    PAPER,
    ROOT,
    AppClient,
    Community,
    assert_problem,
    assert_run_certifies,
    create_community,
    paper_community,
    rendered_figures,
    row_counts,
)

MICROGRID = json.loads((ROOT / "examples" / "microgrid.json").read_text(encoding="utf-8"))
BATTERY = {
    "capacity_kwh": 10.0,
    "max_charge_kw": 3.0,
    "max_discharge_kw": 3.0,
    "initial_soc_kwh": 5.0,
    "charge_efficiency": 0.9,
    "discharge_efficiency": 0.9,
    "soc_min_kwh": 1.0,
    "cycle_cost_per_kwh": 0.01,
}


def _street(client: AppClient) -> Community:
    """The heatwave microgrid's three buildings and its grid supplier, as the building tests register them."""
    c = create_community(
        client, "street", horizon=24, price_threshold=MICROGRID["price_threshold"], start="2026-07-01T00:00:00Z"
    )
    for agent in MICROGRID["agents"]:
        if "building" in agent:
            body = {
                "name": agent["name"],
                "building": {k: v for k, v in agent["building"].items() if k != "interval_minutes"},
            }
        else:
            body = {k: agent[k] for k in ("name", "A", "B", "H", "R", "x0", "q")}
        r = client.post(f"/communities/{c.id}/agents", json=body, token=c.enrollment_key)
        assert r.status_code == 201, r.text
        c.agents[agent["name"]], c.tokens[agent["name"]] = r.json()["id"], r.json()["token"]
        if "building" not in agent:
            put = client.put(
                f"/communities/{c.id}/agents/{c.agents[agent['name']]}/forecast",
                json={"supply_kwh": agent["supply"]},
                token=c.tokens[agent["name"]],
            )
            assert put.status_code == 200, put.text
    return c


def test_a_battery_registers_and_clears_within_its_limits(client: AppClient, monkeypatch: pytest.MonkeyPatch) -> None:
    c = _street(client)
    r = client.post(
        f"/communities/{c.id}/agents", json={"name": "home-battery", "battery": BATTERY}, token=c.enrollment_key
    )
    assert r.status_code == 201, r.text
    body = r.json()
    assert body["battery"]["capacity_kwh"] == 10.0 and body["building"] is None
    assert body["A"] == [[1.0]] and body["B"] == [[0.9, pytest.approx(-1 / 0.9)]] and body["x0"] == [5.0]
    assert body["forecast_version"] is None  # no PV of its own: it clears without a forecast

    r = client.post("/clear?include=schedules", json={"community_id": c.id})
    assert r.status_code == 200, r.text
    run = r.json()
    assert run["status"] == "succeeded", run
    assert run["solver"]["engine"] == "interior"
    assert run["certificate"]["certified"]
    battery = next(a for a in run["agents"] if a["name"] == "home-battery")
    u = np.array(battery["inputs"])
    x = np.array(battery["states"])[:, 0]
    dt = 1.0  # the community's hourly intervals
    assert np.all(u >= -1e-7) and np.all(u <= 3.0 * dt + 1e-7)
    assert np.all(x[1:] >= 1.0 - 1e-7) and np.all(x[1:] <= 10.0 + 1e-7)
    np.testing.assert_allclose(np.diff(x), 0.9 * u[:, 0] - u[:, 1] / 0.9, atol=1e-9)
    np.testing.assert_allclose(battery["resource_use"], u[:, 0] - u[:, 1], atol=1e-9)
    assert set(battery["bound_multipliers"]) == {"u_lo", "u_hi", "x_lo", "x_hi"}
    # the run's own snapshot through the solver directly: the service solved what it says it solved
    assert_run_certifies(client, run)
    # its schedule plot draws its state of charge at every interval edge, in a panel of its own
    seen = rendered_figures(monkeypatch)
    assert client.get(f"/clearings/{run['id']}/schedule.svg").status_code == 200
    (soc,) = [ln for ln in seen[0].axes[2].get_lines() if ln.get_gid() == "soc:home-battery"]
    np.testing.assert_allclose(np.asarray(soc.get_ydata(), dtype=float), x)
    # what a coordinator then reads: the dashboard, the statement (the battery its own line), the events
    assert client.get(f"/communities/{c.id}/dashboard/data").status_code == 200
    span = {"from": run["window"]["start"], "to": run["window"]["end"]}
    statement = client.get(f"/communities/{c.id}/statements", params=span)
    assert statement.status_code == 200, statement.text
    assert "home-battery" in statement.text
    mine = client.get(f"/communities/{c.id}/agents/{body['id']}", token=body["token"])
    assert mine.status_code == 200 and mine.json()["battery"]["soc_min_kwh"] == 1.0
    assert client.get("/openadr3/3.0.1/events").status_code == 200


def test_a_battery_refuses_what_it_cannot_be(client: AppClient, db_path: Path) -> None:
    c = _street(client)
    before = row_counts(db_path)
    bad = {**BATTERY, "charge_efficiency": 1.5}
    r = client.post(f"/communities/{c.id}/agents", json={"name": "b", "battery": bad}, token=c.enrollment_key)
    assert_problem(r, 422, "validation")
    assert "charge_efficiency" in r.text
    bad = {**BATTERY, "soc_min_kwh": 11.0}
    r = client.post(f"/communities/{c.id}/agents", json={"name": "b", "battery": bad}, token=c.enrollment_key)
    assert r.status_code == 422 and "soc_min_kwh" in r.text
    r = client.post(
        f"/communities/{c.id}/agents", json={"name": "b", "battery": BATTERY, "A": [[1.0]]}, token=c.enrollment_key
    )
    assert r.status_code == 422
    assert row_counts(db_path) == before
    ok = client.post(f"/communities/{c.id}/agents", json={"name": "b", "battery": BATTERY}, token=c.enrollment_key)
    assert ok.status_code == 201
    aid, token = ok.json()["id"], ok.json()["token"]
    r = client.patch(f"/communities/{c.id}/agents/{aid}", json={"A": [[0.5]]}, token=token)
    assert r.status_code == 422 and "battery" in r.json()["detail"]
    r = client.patch(f"/communities/{c.id}/agents/{aid}", json={"name": "b2"}, token=token)
    assert r.status_code == 200 and r.json()["name"] == "b2"


def test_delta_max_of_a_battery_community_is_the_safe_search_and_its_cap_keeps_the_threshold(
    client: AppClient,
) -> None:
    """δ_max on a community with a battery (issue 34): the safe search, its box sampled, applied as the
    cap; the next clearing applies it unchanged and keeps λ†. The methods that rest on a theorem or on
    monotonicity are refused naming the safe search."""
    c = _street(client)
    r = client.post(
        f"/communities/{c.id}/agents", json={"name": "home-battery", "battery": BATTERY}, token=c.enrollment_key
    )
    assert r.status_code == 201
    for method in ("theorem2", "bisection"):
        r = client.post(f"/admin/communities/{c.id}/delta-max", json={"method": method})
        problem = assert_problem(r, 422, "invalid-market")
        assert problem.get("rule") == "devices" and "safe" in problem["detail"]
    r = client.post(f"/admin/communities/{c.id}/delta-max", json={"box": 2})
    assert r.status_code == 200, r.text
    cap = r.json()
    assert cap["applied"] is True and cap["delta_max"] is not None and cap["delta_max"] > 0
    assert "box points" in cap["result"]["verification"]["statement"]
    run = client.post("/clear", json={"community_id": c.id}).json()
    assert run["status"] == "succeeded", run
    assert run["shaping_cap"]["recomputed"] is False
    threshold = MICROGRID["price_threshold"]
    assert max(run["prices"]) <= threshold * (1 + 1e-6)


def test_a_bisection_cap_is_found_again_by_the_safe_search_when_a_battery_joins(client: AppClient) -> None:
    """A community's cap computed by bisection before any device: once a battery joins, the next
    clearing recomputes the stale cap by the safe search (the one method stated for bounds) instead
    of refusing to clear, says so in the run, and keeps λ†; the community's cap is the new one."""
    c = paper_community(client)
    r = client.post(f"/admin/communities/{c.id}/delta-max", json={"method": "bisection"})
    assert r.status_code == 200 and r.json()["applied"] is True, r.text
    r = client.post(f"/communities/{c.id}/agents", json={"name": "battery", "battery": BATTERY}, token=c.enrollment_key)
    assert r.status_code == 201, r.text
    run = client.post("/clear", json={"community_id": c.id}).json()
    assert run["status"] == "succeeded", run
    cap = run["shaping_cap"]
    assert cap["recomputed"] is True and cap["method"] == "safe" and cap["delta_max"] is not None
    assert max(run["prices"]) <= PAPER["price_threshold"] * (1 + 1e-6) and run["within_threshold"] is True
    community = client.get(f"/communities/{c.id}").json()
    assert community["shaping_cap"]["method"] == "safe"
    assert community["shaping_cap"]["delta_max"] == pytest.approx(cap["delta_max"])


HEAT_PUMP = {
    "thermal_resistance_c_per_kw": 4.0,
    "thermal_capacitance_kwh_per_c": 12.0,
    "cop": 3.5,
    "cop_per_c": 0.08,
    "rated_kw": 2.5,
    "setpoint_c": 21.0,
    "initial_c": 20.0,
    "comfort_weight": 0.05,
    "comfort_band_c": [19.0, 23.0],
}
WINTER = [-3.0 + 6.0 * np.sin(np.pi * (t - 8) / 12) ** 2 for t in range(24)]


def _winter(client: AppClient) -> tuple[Community, int, str]:
    """A winter day, hourly: a heat-pump house with its own PV and a supplier of the rest."""
    c = create_community(client, "winter", horizon=24, price_threshold=5.0, start="2027-01-20T00:00:00Z")
    r = client.post(f"/communities/{c.id}/agents", json={"name": "hp", "heat_pump": HEAT_PUMP}, token=c.enrollment_key)
    assert r.status_code == 201, r.text
    aid, token = r.json()["id"], r.json()["token"]
    assert r.json()["heat_pump"]["rated_kw"] == 2.5 and r.json()["H"] == [[0.0]] and r.json()["x0"] == [20.0]
    ambient = client.put(
        f"/communities/{c.id}/agents/{aid}/ambient",
        json={"start": "2027-01-20T00:00:00Z", "values": [float(v) for v in WINTER] * 2},
        token=token,
    )
    assert ambient.status_code == 200, ambient.text
    supplier = {k: MICROGRID["agents"][-1][k] for k in ("A", "B", "H", "R", "x0", "q")}
    r = client.post(f"/communities/{c.id}/agents", json={"name": "supplier", **supplier}, token=c.enrollment_key)
    assert r.status_code == 201, r.text
    series = {"start": "2027-01-20T00:00:00Z", "values": [1.5] * 48}
    put = client.put(f"/communities/{c.id}/agents/{r.json()['id']}/forecast", json=series, token=r.json()["token"])
    assert put.status_code == 200, put.text
    return c, aid, token


def test_a_heat_pump_registers_and_clears_within_its_rating_and_comfort_band(client: AppClient) -> None:
    """Issue 34: a heat-pump building over HTTP. Its COP follows the ambient it uploaded, COP(t) =
    max(1, cop + cop_per_c (θ(t) − 7)); its heat stays within 0 ≤ u ≤ COP(t)·P·Δt, its temperature in
    its comfort band and on its thermal model, and its electricity is u/COP(t) (all checked here
    from the spec); the run is certified and replays; the next window starts where it left."""
    c, aid, token = _winter(client)
    r = client.post("/clear?include=schedules", json={"community_id": c.id})
    assert r.status_code == 200, r.text
    run = r.json()
    assert run["status"] == "succeeded", run
    assert run["solver"]["engine"] == "interior" and run["certificate"]["certified"]
    hp = next(a for a in run["agents"] if a["name"] == "hp")
    u, x = np.array(hp["inputs"])[:, 0], np.array(hp["states"])[:, 0]
    theta = np.array(WINTER)
    cop = np.maximum(1.0, 3.5 + 0.08 * (theta - 7.0))
    assert np.all(u >= -1e-7) and np.all(u <= cop * 2.5 + 1e-7)
    assert np.all(x[1:] >= 19.0 - 1e-7) and np.all(x[1:] <= 23.0 + 1e-7)
    a = np.exp(-1.0 / (4.0 * 12.0))
    np.testing.assert_allclose(x[1:], a * x[:-1] + (1 - a) * (theta + 4.0 * u), atol=1e-8)
    np.testing.assert_allclose(hp["resource_use"], u / cop, atol=1e-9)
    assert float(np.sum(u)) > 1.0  # it heats: the winter day is far below the setpoint
    assert_run_certifies(client, run)
    # a window six hours in starts from the state this run predicted there, along the ambient's drift
    later = client.post("/clear?include=schedules", json={"community_id": c.id, "start": "2027-01-20T06:00:00Z"})
    assert later.status_code == 200, later.text
    frozen = Snapshot.model_validate(client.get(f"/clearings/{later.json()['id']}/snapshot").json())
    mine = next(s for s in frozen.inputs.agents if s.name == "hp")
    assert mine.x0_source == "previous_run" and mine.x0 == pytest.approx([x[6]], abs=1e-9)
    # a configured Newton engine, which has no bounds, does not clear a market with devices
    assert frozen.engine == "interior" and frozen.inputs.engine_for("newton") == "interior"
    assert frozen.inputs.engine_for("cvxpy") == "cvxpy"
    # an indoor temperature measured at 08:00, half a degree off the plan, starts a window at 10:00:
    # carried there along the heat of the latest run clearing 10:00 (the 06:00 one) and the ambient
    measured = client.put(
        f"/communities/{c.id}/agents/{aid}/state",
        json={"at": "2027-01-20T08:00:00Z", "indoor_c": float(x[8]) + 0.5},
        token=token,
    )
    assert measured.status_code == 200, measured.text
    third = client.post("/clear", json={"community_id": c.id, "start": "2027-01-20T10:00:00Z"})
    assert third.status_code == 200, third.text
    carried = Snapshot.model_validate(client.get(f"/clearings/{third.json()['id']}/snapshot").json())
    hp3 = next(s for s in carried.inputs.agents if s.name == "hp")
    assert hp3.x0_source == "measurement_predicted"
    firm = next(s for s in later.json()["agents"] if s["name"] == "hp")
    u6 = np.array(firm["inputs"])[:, 0]  # the 06:00 run's heat: its interval k is 06:00 + k h
    state = float(x[8]) + 0.5
    for k in (2, 3):  # 08:00 and 09:00, to 10:00
        state = a * state + (1 - a) * (theta[6 + k] + 4.0 * u6[k])
    assert hp3.x0 == pytest.approx([state], abs=1e-9)


def test_a_heat_pump_refuses_what_it_cannot_be_and_needs_its_ambient(client: AppClient, db_path: Path) -> None:
    c = create_community(client, "cold", horizon=24, price_threshold=5.0, start="2027-01-20T00:00:00Z")
    before = row_counts(db_path)
    for bad, field in (({"comfort_band_c": [23.0, 19.0]}, "comfort_band_c"), ({"rated_kw": 0.0}, "rated_kw")):
        r = client.post(
            f"/communities/{c.id}/agents",
            json={"name": "hp", "heat_pump": {**HEAT_PUMP, **bad}},
            token=c.enrollment_key,
        )
        assert r.status_code == 422 and field in r.text, r.text
    assert row_counts(db_path) == before
    r = client.post(f"/communities/{c.id}/agents", json={"name": "hp", "heat_pump": HEAT_PUMP}, token=c.enrollment_key)
    assert r.status_code == 201, r.text
    missing = assert_problem(client.post("/clear", json={"community_id": c.id}), 422, "missing-forecast")
    assert "ambient_c" in missing["detail"] and missing["agents"][0]["name"] == "hp"
    fixed = client.patch(f"/communities/{c.id}/agents/{r.json()['id']}", json={"A": [[0.5]]}, token=r.json()["token"])
    assert fixed.status_code == 422 and "heat pump" in fixed.json()["detail"]
