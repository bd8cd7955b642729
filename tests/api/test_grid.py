"""A community's grid connection through the API: its constants and series, frozen into a run,
the run's and the statement's grid money, and δ_max "not needed" (real app, worker and solver)."""

from __future__ import annotations

from collections.abc import Iterable
from datetime import timedelta
from decimal import Decimal
from pathlib import Path
from typing import Any, cast

import numpy as np
import pytest

import service.clock as clock

from . import clocked
from .clocked import T0, H
from .clocked import cleared as _clear
from .support import AppClient, assert_problem, paper_community, rendered_figures, row_counts

now, client = clocked.now, clocked.client  # the shared clocked fixtures

GRID = {"import_price": 15.0, "export_price": 2.0, "import_limit_kwh": None, "export_limit_kwh": None}


def _series(client: AppClient, cid: int, quantity: str, values: list[float], **extra: Any) -> Any:
    body = {"start": T0.isoformat(), "values": values, "unit": "EUR/kWh", **extra}
    return client.put(f"/communities/{cid}/grid/series/{quantity}", json=body)


def _budget(run: dict[str, Any]) -> tuple[float, float]:
    """Σ_t [Σ_i λ_t e_i(t) + π_t g_t − ρ_t y_t + merchandising surplus_t] (zero: budget balance) and the
    money the run moves, Σ_t [Σ_i |λ_t e_i(t)| + π_t g_t + ρ_t y_t], the scale it is relative to."""
    total, gross = 0.0, 0.0
    for iv in run["intervals"]:
        t = iv["t"]
        payments = [iv["price"] * a["trades"][t] for a in run["agents"]]
        bought, sold = iv["import_price"] * iv["import_kwh"], iv["export_price"] * iv["export_kwh"]
        total += sum(payments) + bought - sold + iv["merchandising_surplus"]
        gross += sum(abs(x) for x in payments) + bought + sold
    return total, gross


def test_grid_constants_are_set_at_creation_and_by_patch_and_kept_in_the_history(client: AppClient) -> None:
    c = paper_community(client, start=T0.isoformat(), grid=GRID)
    assert client.get(f"/communities/{c.id}").json()["grid"] == GRID
    # with a grid the imbalance prices may name its tariff
    body = {"imbalance_price": {"shortfall": "import_price", "surplus": "export_price"}}
    assert client.patch(f"/communities/{c.id}", json=body).status_code == 200
    new = {**GRID, "export_price": 1.0, "export_limit_kwh": 0.5}
    r = client.patch(f"/communities/{c.id}", json={"grid": new})
    assert r.status_code == 200 and r.json()["grid"] == new
    # removing the grid while the imbalance prices name its tariff is refused, naming the field
    problem = assert_problem(client.patch(f"/communities/{c.id}", json={"grid": None}), 422, "validation")
    assert problem["field"] == "imbalance_price.shortfall" and problem["rule"] == "needs-grid"
    r = client.patch(f"/communities/{c.id}", json={"grid": None, "imbalance_price": None})
    assert r.status_code == 200 and r.json()["grid"] is None
    history = [(h["field"], h["old_value"], h["new_value"]) for h in client.get(f"/communities/{c.id}/history").json()]
    assert ("grid", GRID, new) in history and ("grid", new, None) in history
    # ρ > π, a negative limit, an unknown field: 422 naming it, nothing written
    for bad, field in (
        ({**GRID, "export_price": 16.0}, "grid"),
        ({**GRID, "import_limit_kwh": -1.0}, "grid.import_limit_kwh"),
        ({**GRID, "import_price": -0.1, "export_price": -0.2}, "grid"),  # an unlimited import that pays
        ({**GRID, "feeder": 3}, "grid.feeder"),
    ):
        problem = assert_problem(client.patch(f"/communities/{c.id}", json={"grid": bad}), 422, "validation")
        assert problem["errors"][0]["loc"][:2] == ["body", "grid"] or field in problem["detail"], problem
    assert client.get(f"/communities/{c.id}").json()["grid"] is None


def test_grid_series_upload_in_units_with_belief_times_and_refusals(
    client: AppClient, db_path: Path, now: clock.ManualClock
) -> None:
    c = paper_community(client, start=T0.isoformat(), grid={**GRID, "import_price": None})
    url = f"/communities/{c.id}/grid/series"
    r = _series(client, c.id, "import_price", [16000.0, 14000.0], unit="EUR/MWh")
    assert r.status_code == 200, r.text
    assert (
        r.json()["values"] == [16.0, 14.0] and r.json()["unit"] == "EUR/MWh" and r.json()["quantity"] == "import_price"
    )
    csv = f"start,kW\n{T0.isoformat()},2.5\n{(T0 + H).isoformat()},1.0\n".encode()
    r = client.put(f"{url}/import_limit_kwh", content=csv, headers={"Content-Type": "text/csv"})
    assert r.status_code == 200 and r.json()["values"] == [2.5, 1.0]
    before = row_counts(db_path)
    # ρ_t ≤ π_t against the import price as known now: 2.5 > π = 2 at the second interval
    r = _series(client, c.id, "import_price", [3.0, 2.0])
    assert r.status_code == 200
    problem = assert_problem(_series(client, c.id, "export_price", [1.0, 2.5]), 422, "validation")
    assert problem["rule"] == "export_above_import" and problem["interval"] == "2027-03-01T09:00:00Z"
    off = (T0 + timedelta(minutes=20)).isoformat()
    for quantity, values, extra, slug in (
        ("import_price", [1.0, 1.0], {"unit": "USD/kWh"}, "validation"),  # not the community's currency
        ("import_limit_kwh", [1.0, -0.5], {"unit": "kWh"}, "validation"),
        ("import_price", [1.0, 1.0], {"start": off}, "off-grid"),
        ("feeder", [1.0], {}, "validation"),
    ):
        assert_problem(_series(client, c.id, quantity, values, **extra), 422, slug)
    body = {"start": T0.isoformat(), "values": [1.0], "unit": "EUR/kWh"}
    assert_problem(client.put(f"{url}/import_price", json=body, token=c.tokens["b1"]), 403, "forbidden")
    assert row_counts(db_path)["tariff"] == before["tariff"] + 1  # only the accepted [3, 2] upload
    listed = client.get(f"{url}/import_price", token=c.tokens["b1"]).json()  # a member may read them
    assert [t["values"] for t in listed] == [[16.0, 14.0], [3.0, 2.0]]
    # a community without a grid connection takes no series
    other = paper_community(client, "no-grid", start=T0.isoformat())
    problem = assert_problem(_series(client, other.id, "import_price", [1.0]), 422, "validation")
    assert problem["rule"] == "no-grid"


def test_grid_a_missing_tariff_interval_is_refused_naming_it_and_nothing_is_written(
    client: AppClient, db_path: Path
) -> None:
    c = paper_community(client, start=T0.isoformat(), grid={**GRID, "import_price": None})
    assert _series(client, c.id, "import_price", [16.0, 16.0, 16.0]).status_code == 200
    before = row_counts(db_path)
    problem = assert_problem(client.post("/clear", json={"community_id": c.id}), 422, "missing-tariff")
    assert problem["tariffs"] == [{"quantity": "import_price", "first_missing": "2027-03-01T11:00:00Z"}]
    assert row_counts(db_path) == before
    # a window the series covers clears
    run = _clear(client, c.id, intervals=3)
    assert [iv["import_price"] for iv in run["intervals"]] == [16.0, 16.0, 16.0]
    # a constant export price above the uploaded import price: the window is refused, naming the interval
    assert client.patch(f"/communities/{c.id}", json={"grid": {**GRID, "import_price": None, "export_price": 17.0}})
    before = row_counts(db_path)
    problem = assert_problem(client.post("/clear", json={"community_id": c.id, "intervals": 3}), 422, "validation")
    assert problem["rule"] == "export_above_import" and problem["interval"] == "2027-03-01T08:00:00Z"
    assert row_counts(db_path) == before


def test_grid_a_run_carries_the_exchange_its_cost_and_the_community_balance(client: AppClient) -> None:
    """Unlimited import at π_t caps every price at π_t; the run reports g, y, their cost, and the
    budget balances: Σ_i λ e_i + (π g − ρ y) + merchandising surplus = 0 (1e-9), exactly in decimals."""
    c = paper_community(client, start=T0.isoformat(), grid=GRID)
    assert _series(client, c.id, "import_price", [15.0, 12.0, 15.0, 11.0, 15.0, 15.0]).status_code == 200
    run = _clear(client, c.id)
    pi = [iv["import_price"] for iv in run["intervals"]]
    assert pi == [15.0, 12.0, 15.0, 11.0, 15.0, 15.0]
    assert all(p <= q * (1 + 1e-9) for p, q in zip(run["prices"], pi, strict=True))
    assert run["prices"][3] == pytest.approx(11.0, rel=1e-9)  # the paper's 19.99 is capped at the import price
    assert any(iv["import_kwh"] > 1e-6 for iv in run["intervals"])
    total, scale = _budget(run)
    assert abs(total) <= 1e-9 * scale
    s = run["settlement"]
    assert s["grid"]["method"] == "price_bounds"
    cents = [Decimal(iv["grid_cost"]) for iv in run["intervals"]]
    assert Decimal(s["grid"]["cost"]) == sum(cents)
    assert Decimal(s["members_total"]) + Decimal(s["grid"]["cost"]) + Decimal(s["community_balance"]) == 0
    assert sum(Decimal(iv["community_balance"]) for iv in run["intervals"]) == Decimal(s["community_balance"])
    # no limit binds: the merchandising surplus is zero, and the community keeps only the rounding
    assert abs(s["grid"]["merchandising_surplus"]) <= 1e-9 * scale
    assert abs(Decimal(s["community_balance"])) <= Decimal("0.01") * 4 * 6
    # the tariff is part of the snapshot: a replay reproduces the prices
    snap = client.get(f"/clearings/{run['id']}/snapshot").json()
    assert snap["inputs"]["grid"]["import_price"] == pi and snap["inputs"]["grid"]["import_limit_kwh"] == [None] * 6
    assert client.get(f"/clearings/{run['id']}/replay").json()["same"] is True
    # an agent sees the exchange, not the money
    own = client.get(f"/clearings/{run['id']}?include=schedules", token=c.tokens["b1"]).json()
    assert own["intervals"][0]["import_kwh"] == run["intervals"][0]["import_kwh"]
    assert own["intervals"][0]["grid_cost"] is None and own["settlement"]["grid"]["cost"] is None


def test_grid_a_binding_import_limit_leaves_a_merchandising_surplus_and_the_budget_still_balances(
    client: AppClient,
) -> None:
    c = paper_community(client, start=T0.isoformat(), grid={**GRID, "import_price": 5.0, "import_limit_kwh": 0.05})
    run = _clear(client, c.id)
    s = run["settlement"]
    binding = [iv for iv in run["intervals"] if iv["import_kwh"] >= 0.05 * (1 - 1e-9)]
    assert binding and all(iv["price"] > iv["import_price"] for iv in binding)  # λ leaves the band [ρ, π]
    assert s["grid"]["merchandising_surplus"] > 0
    total, scale = _budget(run)
    assert abs(total) <= 1e-9 * scale
    assert Decimal(s["members_total"]) + Decimal(s["grid"]["cost"]) + Decimal(s["community_balance"]) == 0
    # the community keeps the surplus, up to the rounding of the rows
    kept = Decimal(s["community_balance"])
    assert abs(kept - Decimal(s["grid"]["merchandising_surplus"])) <= Decimal("0.01") * 4 * 6
    # the stored summary: the full answer but for the schedules; a member's without the community's money
    summary = client.get(f"/clearings/{run['id']}").json()
    assert summary == {**run, "agents": None}
    member = client.get(f"/clearings/{run['id']}", token=c.tokens["b2"]).json()
    whole = client.get(f"/clearings/{run['id']}?include=schedules", token=c.tokens["b2"]).json()
    assert member == {**whole, "agents": None} and member["settlement"]["community_balance"] is None
    assert all(iv["grid_cost"] is None and iv["import_kwh"] is not None for iv in member["intervals"])


def test_grid_delta_max_is_not_needed_when_unlimited_import_bounds_every_price(client: AppClient) -> None:
    """π_t < λ† everywhere and no import limit: δ_max is reported as not needed, the cap applies to
    nobody, and no price exceeds π_t whatever the preferences."""
    c = paper_community(client, start=T0.isoformat(), grid=GRID)  # π = 15 < λ† = 20
    r = client.post(f"/admin/communities/{c.id}/delta-max", json={"method": "bisection"})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["delta_max"] is None and body["needed"] is False and "no cap is needed" in body["reason"]
    assert body["applied"] is True and body["result"]["needed"] is False
    cap = client.get(f"/communities/{c.id}").json()["shaping_cap"]
    assert cap["delta_max"] is None and cap["needed"] is False and cap["reason"] == body["reason"]
    # a preference of any size is accepted and cleared as submitted
    aid = c.agents["b1"]
    assert client.patch(f"/communities/{c.id}/agents/{aid}", json={"q": 50.0}, token=c.tokens["b1"]).status_code == 200
    run = _clear(client, c.id)
    assert run["shaping_cap"]["needed"] is False and run["shaping_cap"]["capped_agents"] == []
    assert run["max_price"] <= 15.0 * (1 + 1e-9)
    data = client.get(f"/communities/{c.id}/dashboard/data").json()
    assert data["community"]["shaping_cap"]["needed"] is False
    assert not any(a["above_shaping_cap"] for a in data["agents"])


def test_grid_a_tariff_change_makes_the_cap_stale(client: AppClient) -> None:
    c = paper_community(client, start=T0.isoformat(), grid={**GRID, "import_limit_kwh": 0.05})
    assert client.post(f"/admin/communities/{c.id}/delta-max", json={"method": "bisection"}).status_code == 200
    cap = client.get(f"/communities/{c.id}").json()["shaping_cap"]
    assert cap["needed"] is True and cap["delta_max"] > 0 and cap["stale"] is False
    assert _series(client, c.id, "import_price", [14.0] * 6).status_code == 200
    assert client.get(f"/communities/{c.id}").json()["shaping_cap"]["stale"] is True
    run = _clear(client, c.id)
    assert run["shaping_cap"]["recomputed"] is True


def test_grid_statement_settles_the_grid_lines_and_the_imbalance_at_its_tariff(
    client: AppClient, now: clock.ManualClock
) -> None:
    c = paper_community(client, start=T0.isoformat(), grid={**GRID, "import_price": 5.0, "import_limit_kwh": 0.05})
    run = _clear(client, c.id)
    now.current = T0 + 6 * H
    trades = {a["name"]: a["trades"] for a in run["agents"]}
    metered = [trades["b1"][0] - 0.1, trades["b1"][1] + 0.1]
    r = client.put(
        f"/communities/{c.id}/agents/{c.agents['b1']}/metered",
        json={"start": T0.isoformat(), "values": metered},
        token=c.tokens["b1"],
    )
    assert r.status_code == 200, r.text
    params = {"from": T0.isoformat(), "to": (T0 + 6 * H).isoformat()}
    s = client.get(f"/communities/{c.id}/statements", params=params).json()
    assert len(s["grid"]) == 6
    for row, iv in zip(s["grid"], run["intervals"], strict=True):
        assert (row["import_kwh"], row["export_kwh"], row["import_price"]) == (
            iv["import_kwh"],
            iv["export_kwh"],
            iv["import_price"],
        )
        assert Decimal(row["cost"]) == Decimal(row["import_cost"]) - Decimal(row["export_revenue"])
        assert Decimal(row["cost"]) == Decimal(iv["grid_cost"])
    # the default imbalance prices with a grid: π_t for a shortfall, ρ_t for a surplus
    (short, surplus) = s["imbalance"]
    assert (short["side"], short["basis"], short["price"]) == ("shortfall", "import_price", 5.0)
    assert (surplus["side"], surplus["basis"], surplus["price"]) == ("surplus", "export_price", 2.0)
    community = s["community"]
    assert Decimal(community["grid_cost"]) == sum(Decimal(r["cost"]) for r in s["grid"])
    assert Decimal(community["balance"]) == -(
        Decimal(community["payments"]) + Decimal(community["imbalance"]) + Decimal(community["grid_cost"])
    )
    # the run's community balance is the statement's without the imbalance
    assert Decimal(community["balance"]) + Decimal(community["imbalance"]) == Decimal(
        run["settlement"]["community_balance"]
    )
    # an agent sees no grid lines; the CSV has them as the community's lines
    assert client.get(f"/communities/{c.id}/statements", params=params, token=c.tokens["b2"]).json()["grid"] == []
    lines = client.get(f"/communities/{c.id}/statements", params={**params, "format": "csv"}).text.splitlines()
    kinds = [ln.split(",")[2] for ln in lines[1:]]
    assert kinds.count("grid_import") == 6 == kinds.count("grid_export") and kinds.count("imbalance") == 2
    first_import = next(ln for ln in lines if ",grid_import," in ln).split(",")
    assert Decimal(first_import[7]) == Decimal(s["grid"][0]["import_cost"])  # > 0: the community pays the grid
    assert np.isclose(float(first_import[6]), s["grid"][0]["import_kwh"])
    # one sign on every line, as the JSON's: the amounts sum to −(the community's balance)
    amounts = sum((Decimal(ln.split(",")[7]) for ln in lines[1:]), Decimal(0))
    assert amounts == -Decimal(community["balance"])


def test_grid_the_dashboard_shows_the_exchange_and_the_price_plot_the_tariff(
    client: AppClient, now: clock.ManualClock, monkeypatch: pytest.MonkeyPatch
) -> None:
    seen = rendered_figures(monkeypatch)
    c = paper_community(client, start=T0.isoformat(), grid={**GRID, "import_price": 5.0, "import_limit_kwh": 0.05})
    run = _clear(client, c.id)
    money = client.get(f"/communities/{c.id}/dashboard/data").json()["money"]
    g = run["settlement"]["grid"]
    assert money["last_run"]["grid"] == {
        "import_kwh": g["import_kwh"],
        "export_kwh": g["export_kwh"],
        "cost": g["cost"],
    }
    # today (1 March in UTC) holds the run's six hours: the same exchange, settled at the firm prices
    today = money["today"]["grid"]
    assert today["import_kwh"] == pytest.approx(g["import_kwh"]) and today["cost"] == g["cost"]
    own = client.get(f"/communities/{c.id}/dashboard/data", token=c.tokens["b1"]).json()["money"]
    assert own["last_run"]["grid"]["cost"] is None and own["today"]["grid"] is None
    # the price plot draws π_t and ρ_t beside λ*_t and λ†
    assert client.get(f"/clearings/{run['id']}/prices.svg").status_code == 200
    lines = {ln.get_gid(): ln for ln in seen[-1].axes[0].get_lines()}
    assert list(cast("Iterable[float]", lines["import"].get_ydata()))[:-1] == [
        iv["import_price"] for iv in run["intervals"]
    ]
    assert list(cast("Iterable[float]", lines["export"].get_ydata()))[:-1] == [
        iv["export_price"] for iv in run["intervals"]
    ]
    assert {"prices", "cap"} <= set(lines) and "EUR/kWh" in seen[-1].axes[0].get_ylabel()
