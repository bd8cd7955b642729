"""Agents registered from a physical building description instead of matrices."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import solver

from .support import ROOT, AppClient, Community, assert_problem, create_community, register, row_counts

MICROGRID = json.loads((ROOT / "examples" / "microgrid.json").read_text(encoding="utf-8"))


def _scenario_agent(name: str) -> dict[str, Any]:
    return dict(next(a for a in MICROGRID["agents"] if a["name"] == name))


def _building(name: str, *, with_pv: bool = True) -> dict[str, Any]:
    b = {k: v for k, v in _scenario_agent(name)["building"].items() if k != "interval_minutes"}
    if not with_pv:
        b.pop("supply_kwh")
    return {"name": name, "building": b}


def _microgrid(client: AppClient, name: str = "heatwave") -> Community:
    return create_community(
        client, name, horizon=24, price_threshold=MICROGRID["price_threshold"], start="2026-07-01T00:00:00Z"
    )


def test_building_registers_clears_and_matches_solver_clear(client: AppClient) -> None:
    """Three buildings through HTTP (two with their PV at registration, one with a separate PUT) and the
    grid supplier as matrices: the prices equal ``solver.clear`` on the same scenario."""
    c = _microgrid(client)
    names = ["h01", "h02", "h03"]
    for n in names[:2]:
        r = client.post(f"/communities/{c.id}/agents", json=_building(n), token=c.enrollment_key)
        assert r.status_code == 201, r.text
        body = r.json()
        c.agents[n], c.tokens[n] = body["id"], body["token"]
        assert body["forecast_version"] == 1  # the PV excess became the first forecast
        assert body["building"]["setpoint_c"] == _scenario_agent(n)["building"]["setpoint_c"]
        assert body["building"]["supply_kwh"] is None  # kept as a forecast, not in the description
        assert body["Q"] is None and body["q"] == body["q_norm"] == _scenario_agent(n)["building"]["comfort_weight"]
        assert len(body["A"]) == 1 and 0 < body["A"][0][0] < 1 and body["B"][0][0] < 0
    r = client.post(f"/communities/{c.id}/agents", json=_building("h03", with_pv=False), token=c.enrollment_key)
    assert r.status_code == 201, r.text
    c.agents["h03"], c.tokens["h03"] = r.json()["id"], r.json()["token"]
    assert r.json()["forecast_version"] is None
    assert_problem(client.post("/clear", json={"community_id": c.id}), 422, "missing-forecast")
    pv = _scenario_agent("h03")["building"]["supply_kwh"]
    put = client.put(
        f"/communities/{c.id}/agents/{c.agents['h03']}/forecast", json={"supply_kwh": pv}, token=c.tokens["h03"]
    )
    assert put.status_code == 200, put.text
    grid = _scenario_agent("grid")
    register(client, c, {k: grid[k] for k in ("name", "A", "B", "H", "R", "x0", "q")}, forecast=grid["supply"])

    r = client.post("/clear?include=schedules", json={"community_id": c.id})
    assert r.status_code == 200, r.text
    run = r.json()

    scenario = {
        "horizon": 24,
        "price_threshold": MICROGRID["price_threshold"],
        "agents": [_scenario_agent(n) for n in [*names, "grid"]],
    }
    expected = solver.clear(solver.market_from_dict(scenario))
    assert np.allclose(run["prices"], expected.prices, rtol=1e-9, atol=1e-12)
    assert max(run["prices"]) > 0  # the afternoon heat makes the price bind
    got = {a["name"]: a for a in run["agents"]}
    for n in names:
        assert np.allclose(np.ravel(got[n]["states"]), np.ravel(expected.agent(n).states), atol=1e-6)
    # the snapshot carries the tracking terms, so a replay re-solves the same market
    snap = client.get(f"/clearings/{run['id']}/snapshot").json()
    h01 = next(a for a in snap["inputs"]["agents"] if a["name"] == "h01")
    tracking = h01["tracking"]
    assert tracking["x_ref"] == [_scenario_agent("h01")["building"]["setpoint_c"]] and len(tracking["offset"]) == 24
    assert client.get(f"/clearings/{run['id']}/replay").json()["same"] is True
    # and the agent reads itself back with its description
    me = client.get(f"/communities/{c.id}/agents/{c.agents['h01']}", token=c.tokens["h01"]).json()
    assert (
        me["building"]["thermal_resistance_c_per_kw"]
        == _scenario_agent("h01")["building"]["thermal_resistance_c_per_kw"]
    )


def test_building_q_can_change_its_dynamics_cannot(client: AppClient) -> None:
    c = _microgrid(client)
    aid = register(client, c, _building("h01"))
    url = f"/communities/{c.id}/agents/{aid}"
    r = client.patch(url, json={"q": 0.05}, token=c.tokens["h01"])
    assert r.status_code == 200, r.text
    assert r.json()["q"] == 0.05 and r.json()["building"]["comfort_weight"] == 0.05
    body = assert_problem(client.patch(url, json={"A": [[0.5]]}, token=c.tokens["h01"]), 422, "validation")
    assert "building description" in body["detail"]
    assert client.get(url).json()["A"] == r.json()["A"]


BAD_BUILDINGS = [
    # (what to merge into h01's registration, status, problem slug, text the problem contains)
    ({"A": [[0.5]]}, 422, "validation", "either building or the matrices"),
    ({"building": {"color": "red"}}, 422, "validation", "color"),
    ({"building": {"thermal_resistance_c_per_kw": -1.0}}, 422, "validation", "thermal_resistance_c_per_kw"),
    ({"building": {"ambient_c": [30.0, 31.0]}}, 422, "invalid-market", "N = 24"),
    ({"building": {"supply_kwh": [-1.0] * 24}}, 422, "invalid-market", "≥ 0"),
]


@pytest.mark.parametrize(("change", "status", "slug", "needle"), BAD_BUILDINGS)
def test_bad_buildings_are_rejected_and_write_nothing(
    client: AppClient, db_path: Path, change: dict[str, Any], status: int, slug: str, needle: str
) -> None:
    c = _microgrid(client)
    body = _building("h01")
    body.update({k: {**body[k], **v} if k == "building" else v for k, v in change.items()})
    before = row_counts(db_path)
    r = client.post(f"/communities/{c.id}/agents", json=body, token=c.enrollment_key)
    problem = assert_problem(r, status, slug)
    assert needle in json.dumps(problem, ensure_ascii=False), problem
    assert row_counts(db_path) == before


def test_incomplete_building_names_the_missing_field(client: AppClient) -> None:
    c = _microgrid(client)
    r = client.post(f"/communities/{c.id}/agents", json={"name": "x", "building": {"cop": 3.0}}, token=c.enrollment_key)
    assert "thermal_resistance_c_per_kw" in assert_problem(r, 422, "validation")["detail"]


def test_building_above_the_cap_is_refused(client: AppClient) -> None:
    c = _microgrid(client)
    for n in ("h01", "h02"):
        register(client, c, _building(n))
    grid = _scenario_agent("grid")
    register(client, c, {k: grid[k] for k in ("name", "A", "B", "H", "R", "x0", "q")}, forecast=grid["supply"])
    r = client.post(f"/admin/communities/{c.id}/delta-max", json={"method": "bisection"})
    assert r.status_code == 200, r.text
    cap = r.json()["delta_max"]
    too_much = _building("h03")
    too_much["building"]["comfort_weight"] = cap * 2
    problem = assert_problem(
        client.post(f"/communities/{c.id}/agents", json=too_much, token=c.enrollment_key), 422, "shaping-cap-exceeded"
    )
    assert problem["delta_max"] == pytest.approx(cap)


def test_building_with_one_ambient_temperature_and_no_pv_registers_and_clears(client: AppClient) -> None:
    """One number for ambient_c is held over the N intervals (it was refused with an error about
    a `supply` the user never sent); the PV comes later as a forecast."""
    c = _microgrid(client)
    body = _building("h01", with_pv=False)
    body["building"]["ambient_c"] = 30.0
    r = client.post(f"/communities/{c.id}/agents", json=body, token=c.enrollment_key)
    assert r.status_code == 201, r.text
    aid = r.json()["id"]
    assert r.json()["forecast_version"] is None and r.json()["building"]["ambient_c"] == 30.0
    pv = [0.2] * 8 + [2.0] * 8 + [0.5] * 8
    put = client.put(f"/communities/{c.id}/agents/{aid}/forecast", json={"supply_kwh": pv}, token=r.json()["token"])
    assert put.status_code == 200, put.text
    run = client.post("/clear?include=schedules", json={"community_id": c.id})
    assert run.status_code == 200, run.text
    spec = {**body["building"], "supply_kwh": pv}
    expected = solver.clear(solver.market_from_dict({"horizon": 24, "agents": [{"name": "h01", "building": spec}]}))
    assert np.allclose(run.json()["prices"], expected.prices, rtol=1e-9, atol=1e-12)


def test_a_buildings_pv_forecast_is_supply_kwh_like_every_forecast_and_the_old_name_is_still_read(
    client: AppClient,
) -> None:
    """One name for a_i(t) on every surface (issue 16): a building's PV forecast is ``supply_kwh``, as in
    ``PUT …/forecast`` and a scenario agent's ``supply_kwh``; ``pv_excess_kwh`` (its old name) is still
    accepted, both at once are refused naming the field."""
    c = _microgrid(client, "one name")
    pv = _scenario_agent("h01")["building"]["supply_kwh"]
    old = _building("h01", with_pv=False)
    old["building"]["pv_excess_kwh"] = pv
    r = client.post(f"/communities/{c.id}/agents", json=old, token=c.enrollment_key)
    assert r.status_code == 201, r.text
    forecast = client.get(f"/communities/{c.id}/agents/{r.json()['id']}/forecast", token=r.json()["token"])
    assert forecast.json()["supply_kwh"] == pv  # the old name's values, under the one name
    both = _building("h02")
    both["building"]["pv_excess_kwh"] = pv
    refused = client.post(f"/communities/{c.id}/agents", json=both, token=c.enrollment_key)
    assert refused.status_code == 422 and "supply_kwh only" in refused.text
    # and a scenario file says the same: building_from_dict reads both names, refuses both at once
    spec = {k: v for k, v in _scenario_agent("h01")["building"].items()}
    np.testing.assert_array_equal(solver.building_from_dict("h", spec).supply, pv)
    spec_old = {k: v for k, v in spec.items() if k != "supply_kwh"} | {"pv_excess_kwh": pv}
    np.testing.assert_array_equal(solver.building_from_dict("h", spec_old).supply, pv)
    with pytest.raises(solver.InvalidMarketError, match="supply_kwh only"):
        solver.building_from_dict("h", spec | {"pv_excess_kwh": pv})


def test_a_buildings_physical_parameters_change_for_later_windows_and_are_kept_in_its_history(
    client: AppClient,
) -> None:
    """Issue 30: PATCH ``building`` derives the matrices again; the windows cleared after it use them,
    a run before it keeps its snapshot, and each changed field is in the agent's history."""
    c = _microgrid(client)
    body = _building("h01", with_pv=False)
    body["building"]["ambient_c"] = 30.0
    aid = register(client, c, body)
    pv = [0.2] * 8 + [2.0] * 8 + [0.5] * 8
    url = f"/communities/{c.id}/agents/{aid}"
    assert client.put(f"{url}/forecast", json={"supply_kwh": pv}, token=c.tokens["h01"]).status_code == 200
    before = client.post("/clear?include=schedules", json={"community_id": c.id}).json()
    old = client.get(url).json()
    r = client.patch(url, json={"building": {"cop": 4.5, "setpoint_c": 24.5}}, token=c.tokens["h01"])
    assert r.status_code == 200, r.text
    new = r.json()
    assert (new["building"]["cop"], new["building"]["setpoint_c"]) == (4.5, 24.5)
    assert new["A"] == old["A"] and new["B"] != old["B"]  # a = exp(−Δt/(R C)) stays, B scales with 1/η
    history = client.get(f"{url}/history", token=c.tokens["h01"]).json()
    assert [(h["field"], h["old_value"], h["new_value"]) for h in history] == [
        ("building.cop", body["building"]["cop"], 4.5),
        ("building.setpoint_c", body["building"]["setpoint_c"], 24.5),
    ]
    after = client.post("/clear?include=schedules", json={"community_id": c.id}).json()
    spec = {**body["building"], "cop": 4.5, "setpoint_c": 24.5, "supply_kwh": pv}
    expected = solver.clear(solver.market_from_dict({"horizon": 24, "agents": [{"name": "h01", "building": spec}]}))
    np.testing.assert_allclose(after["prices"], expected.prices, rtol=1e-9, atol=1e-12)
    assert not np.allclose(after["prices"], before["prices"], rtol=1e-6)
    assert client.get(f"/clearings/{before['id']}/replay").json()["same"] is True  # its snapshot is its own
    # bad changes name the field; a matrix agent has no building to change
    for bad in ({"cop": -1.0}, {}, {"supply_kwh": [1.0] * 24}, {"cop": None}):
        assert_problem(client.patch(url, json={"building": bad}, token=c.tokens["h01"]), 422, "validation")
    grid = register(client, c, {k: _scenario_agent("grid")[k] for k in ("A", "B", "H", "R", "x0", "q")} | {"name": "g"})
    got = assert_problem(
        client.patch(f"/communities/{c.id}/agents/{grid}", json={"building": {"cop": 3.0}}), 422, "validation"
    )
    assert got["field"] == "building"
    assert len(client.get(f"{url}/history").json()) == 2  # nothing refused was kept
