"""Money through the API: each run's payments, metered energy, imbalance prices and the
statement's imbalance lines (real app, real worker, real solver, a fresh SQLite file per test;
the process clock is a manual one, so intervals end without waiting)."""

from __future__ import annotations

import csv
import io
from collections.abc import Iterable
from datetime import timedelta
from decimal import ROUND_HALF_EVEN, Decimal
from pathlib import Path
from typing import Any, cast

import pytest

import service.clock as clock

from . import clocked
from .clocked import T0, H
from .clocked import cleared as _clear
from .support import AppClient, assert_problem, paper_community, rendered_figures, row_counts

now, client = clocked.now, clocked.client  # the shared clocked fixtures

CENT = Decimal("0.01")


def _cents(price: float, energy: float) -> Decimal:
    """λ·e as the test computes it: the exact product of the two floats, rounded once to the cent."""
    return (Decimal(price) * Decimal(energy)).quantize(CENT, rounding=ROUND_HALF_EVEN)


def test_money_a_run_carries_each_members_payments_rounded_once(client: AppClient) -> None:
    c = paper_community(client, start=T0.isoformat())
    run = _clear(client, c.id)
    assert run["settlement"]["currency"] == "EUR"
    total = Decimal(0)
    for a in run["agents"]:
        expected = [_cents(p, e) for p, e in zip(run["prices"], a["trades"], strict=True)]
        assert [Decimal(x) for x in a["payments"]] == expected
        assert all(x == str(Decimal(x).quantize(CENT)) for x in a["payments"])  # decimal strings at the cent
        assert Decimal(a["payment_total"]) == sum(expected)
        total += sum(expected)
    assert Decimal(run["settlement"]["members_total"]) == total
    # without a grid connection the trades balance: the community keeps only the rounding
    assert Decimal(run["settlement"]["community_balance"]) == -total
    assert abs(total) <= CENT * 3 * 6
    # an agent sees its own payments and not the community's totals
    own = client.get(f"/clearings/{run['id']}?include=schedules", token=c.tokens["b2"]).json()
    assert [a["name"] for a in own["agents"]] == ["b2"]
    assert own["agents"][0]["payments"] == next(a for a in run["agents"] if a["name"] == "b2")["payments"]
    assert own["settlement"] == {"currency": "EUR", "members_total": None, "grid": None, "community_balance": None}


def test_money_payments_use_the_currencys_minor_unit(client: AppClient) -> None:
    c = paper_community(client, start=T0.isoformat(), currency="JPY")
    run = _clear(client, c.id)
    for a in run["agents"]:
        assert all("." not in x for x in a["payments"])  # yen have no minor unit
        assert Decimal(a["payment_total"]) == sum(Decimal(x) for x in a["payments"])


def test_money_metered_uploads_json_and_csv_convert_units_and_only_ended_intervals(
    client: AppClient, db_path: Path, now: clock.ManualClock
) -> None:
    c = paper_community(client, start=T0.isoformat())
    aid, token = c.agents["b1"], c.tokens["b1"]
    url = f"/communities/{c.id}/agents/{aid}/metered"
    before = row_counts(db_path)
    # at T0 − 2h nothing of the window has ended: refused, naming the first interval, nothing written
    problem = assert_problem(
        client.put(url, json={"start": T0.isoformat(), "values": [0.1, 0.2]}, token=token), 422, "validation"
    )
    assert problem["field"] == "values[0]" and problem["rule"] == "not-ended" and "08:00" in problem["detail"]
    now.current = T0 + 2 * H + timedelta(minutes=30)  # intervals 0 and 1 have ended, 2 has not
    problem = assert_problem(
        client.put(url, json={"start": T0.isoformat(), "values": [0.1, 0.2, 0.3]}, token=token), 422, "validation"
    )
    assert problem["field"] == "values[2]"
    assert row_counts(db_path) == before
    # JSON in Wh, CSV in kW (average power over the hour): both stored in kWh
    r = client.put(url, json={"start": T0.isoformat(), "values": [150, -420], "unit": "Wh"}, token=token)
    assert r.status_code == 200, r.text
    assert r.json()["metered_kwh"] == [0.15, -0.42] and r.json()["unit"] == "Wh"
    csv = f"start,kW\n{T0.isoformat()},0.5\n{(T0 + H).isoformat()},-0.25\n".encode()
    r = client.put(url, content=csv, headers={"Content-Type": "text/csv"}, token=token)
    assert r.status_code == 200, r.text
    assert r.json()["metered_kwh"] == [0.5, -0.25] and r.json()["resolution"] == "PT1H"
    listed = client.get(url, token=token).json()
    assert [m["metered_kwh"] for m in listed] == [[0.15, -0.42], [0.5, -0.25]]
    # metering is not a forecast: the forecast in use is unchanged
    assert client.get(f"/communities/{c.id}/agents/{aid}", token=token).json()["forecast_version"] == 1
    # another agent may neither upload nor read b1's meter; off-grid starts are refused
    assert_problem(
        client.put(url, json={"start": T0.isoformat(), "values": [1.0]}, token=c.tokens["b2"]), 403, "forbidden"
    )
    assert_problem(client.get(url, token=c.tokens["b2"]), 403, "forbidden")
    off = (T0 + timedelta(minutes=10)).isoformat()
    assert assert_problem(client.put(url, json={"start": off, "values": [1.0]}, token=token), 422, "off-grid")


def test_money_imbalance_prices_are_set_at_creation_and_by_patch_and_kept_in_the_history(client: AppClient) -> None:
    c = paper_community(client, start=T0.isoformat(), imbalance_price={"shortfall": 0.4, "surplus": "price"})
    read = client.get(f"/communities/{c.id}").json()
    assert read["imbalance_price"] == {"shortfall": 0.4, "surplus": "price"}
    r = client.patch(f"/communities/{c.id}", json={"imbalance_price": {"shortfall": "price", "surplus": 0.05}})
    assert r.status_code == 200 and r.json()["imbalance_price"] == {"shortfall": "price", "surplus": 0.05}
    r = client.patch(f"/communities/{c.id}", json={"imbalance_price": None})  # back to the default
    assert r.status_code == 200 and r.json()["imbalance_price"] is None
    history = [h for h in client.get(f"/communities/{c.id}/history").json() if h["field"] == "imbalance_price"]
    assert [(h["old_value"], h["new_value"]) for h in history] == [
        ({"shortfall": 0.4, "surplus": "price"}, {"shortfall": "price", "surplus": 0.05}),
        ({"shortfall": "price", "surplus": 0.05}, None),
    ]
    # the grid's tariffs need a grid connection; a negative or unknown price is refused
    problem = assert_problem(
        client.patch(f"/communities/{c.id}", json={"imbalance_price": {"shortfall": "import_price", "surplus": 0}}),
        422,
        "validation",
    )
    assert problem["field"] == "imbalance_price.shortfall" and problem["rule"] == "needs-grid"
    for bad in ({"shortfall": -0.1, "surplus": 0}, {"shortfall": "cheap", "surplus": 0}, {"shortfall": 0.1}):
        assert_problem(client.patch(f"/communities/{c.id}", json={"imbalance_price": bad}), 422, "validation")
    assert client.get(f"/communities/{c.id}").json()["imbalance_price"] is None


def test_money_a_statement_settles_metered_deviations_on_imbalance_lines(
    client: AppClient, now: clock.ManualClock
) -> None:
    """Metered − scheduled at the imbalance price where metered (default λ*_t, then the
    community's own prices); rows sum exactly to totals, and the community keeps the rest."""
    c = paper_community(client, start=T0.isoformat())
    run = _clear(client, c.id)
    trades = {a["name"]: a["trades"] for a in run["agents"]}
    now.current = T0 + 6 * H
    metered = {"b1": [t + 0.05 for t in trades["b1"][:4]], "b2": [t - 0.1 for t in trades["b2"][2:6]]}
    starts = {"b1": T0, "b2": T0 + 2 * H}
    for name, values in metered.items():
        r = client.put(
            f"/communities/{c.id}/agents/{c.agents[name]}/metered",
            json={"start": starts[name].isoformat(), "values": values},
            token=c.tokens[name],
        )
        assert r.status_code == 200, r.text
    params = {"from": T0.isoformat(), "to": (T0 + 6 * H).isoformat()}

    def check(s: dict[str, Any], price_of: Any) -> None:
        assert s["unsettled_intervals"] == 0 and len(s["rows"]) == 18
        rows = {(b["name"], b["start"]): b for b in s["imbalance"]}
        assert len(rows) == 8  # one per member and interval with a metered value
        expected: dict[str, Decimal] = {"b1": Decimal(0), "b2": Decimal(0), "b3": Decimal(0)}
        for name, values in metered.items():
            for j, m in enumerate(values):
                t = (starts[name] - T0) // H + j
                row = rows[(name, (T0 + t * H).isoformat().replace("+00:00", "Z"))]
                deviation = m - trades[name][t]
                assert row["deviation_kwh"] == pytest.approx(deviation, abs=1e-12)
                assert row["side"] == ("shortfall" if deviation < 0 else "surplus")
                price = price_of(row["side"], run["prices"][t])
                assert row["price"] == price and row["metered_kwh"] == m and row["run_id"] == run["id"]
                assert Decimal(row["amount"]) == _cents(price, row["deviation_kwh"])
                expected[name] += Decimal(row["amount"])
        for total in s["totals"]:
            own = [r for r in s["imbalance"] if r["agent_id"] == total["agent_id"]]
            assert Decimal(total["imbalance"]) == sum((Decimal(r["amount"]) for r in own), Decimal(0))
            assert Decimal(total["imbalance"]) == expected[total["name"]]
            assert Decimal(total["total"]) == Decimal(total["payment"]) + Decimal(total["imbalance"])
        community = s["community"]
        assert Decimal(community["imbalance"]) == sum(expected.values())
        assert Decimal(community["balance"]) == -Decimal(community["payments"]) - Decimal(community["imbalance"])

    url = f"/communities/{c.id}/statements"
    s = client.get(url, params=params).json()
    check(s, lambda side, lam: lam)  # no grid connection: the firm price for both sides
    assert {r["basis"] for r in s["imbalance"]} == {"price"}
    client.patch(f"/communities/{c.id}", json={"imbalance_price": {"shortfall": 0.4, "surplus": 0.05}})
    s = client.get(url, params=params).json()
    check(s, lambda side, lam: 0.4 if side == "shortfall" else 0.05)
    assert {(r["name"], r["side"], r["basis"]) for r in s["imbalance"]} == {
        ("b1", "surplus", "fixed"),
        ("b2", "shortfall", "fixed"),
    }
    # an agent sees its own imbalance lines only; the CSV carries them as lines of their own
    own = client.get(url, params=params, token=c.tokens["b2"]).json()
    assert {r["name"] for r in own["imbalance"]} == {"b2"} and own["community"] is None
    lines = client.get(url, params={**params, "format": "csv"}).text.splitlines()
    kinds = [ln.split(",")[2] for ln in lines[1:]]
    assert kinds.count("trade") == 18 and kinds.count("imbalance") == 8
    first_b2 = next(ln for ln in lines if ",imbalance," in ln and ",b2," in ln).split(",")
    assert first_b2[0] == "2027-03-01T10:00:00Z" and first_b2[7] == rows_amount(s, "b2", "2027-03-01T10:00:00Z")


def rows_amount(s: dict[str, Any], name: str, start: str) -> str:
    return str(next(r["amount"] for r in s["imbalance"] if r["name"] == name and r["start"] == start))


def test_money_the_dashboard_shows_the_last_run_and_todays_payments_per_building(
    client: AppClient, now: clock.ManualClock
) -> None:
    """Today is the community's local day by the clock: Berlin, 1 March 2027 (23:00 UTC to 23:00 UTC)."""
    c = paper_community(client, start=T0.isoformat(), timezone="Europe/Berlin")
    run = _clear(client, c.id)
    now.current = T0 + 7 * H  # the window has passed; b1 metered its first interval
    r = client.put(
        f"/communities/{c.id}/agents/{c.agents['b1']}/metered",
        json={"start": T0.isoformat(), "values": [run["agents"][0]["trades"][0] + 0.2]},
        token=c.tokens["b1"],
    )
    assert r.status_code == 200, r.text
    money = client.get(f"/communities/{c.id}/dashboard/data").json()["money"]
    assert money["currency"] == "EUR"
    last = money["last_run"]
    assert last["run_id"] == run["id"] and [b["name"] for b in last["buildings"]] == ["b1", "b2", "b3"]
    for b, a in zip(last["buildings"], run["agents"], strict=True):
        assert b["payment"] == a["payment_total"] == b["total"] and b["imbalance"] is None
        assert b["trade_kwh"] == pytest.approx(sum(a["trades"]), abs=1e-12)
    assert last["community_balance"] == run["settlement"]["community_balance"]
    today = money["today"]
    assert (today["start"], today["end"]) == ("2027-02-28T23:00:00Z", "2027-03-01T23:00:00Z")
    assert today["unsettled_intervals"] == 24 - 6  # only the run's six hours have firm prices
    statement = client.get(
        f"/communities/{c.id}/statements", params={"from": today["start"], "to": today["end"]}
    ).json()
    assert [(b["name"], b["payment"], b["imbalance"], b["total"]) for b in today["buildings"]] == [
        (t["name"], t["payment"], t["imbalance"], t["total"]) for t in statement["totals"]
    ]
    b1 = today["buildings"][0]
    assert Decimal(b1["imbalance"]) == _cents(run["prices"][0], 0.2) != 0
    assert today["community_balance"] == statement["community"]["balance"]
    # an agent sees its own building only, and no community balance
    own = client.get(f"/communities/{c.id}/dashboard/data", token=c.tokens["b3"]).json()["money"]
    assert [b["name"] for b in own["last_run"]["buildings"]] == ["b3"] == [b["name"] for b in own["today"]["buildings"]]
    assert own["last_run"]["community_balance"] is None and own["today"]["community_balance"] is None


def test_money_payments_svg_plots_each_visible_buildings_payments(
    client: AppClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    from matplotlib.patches import Rectangle

    seen = rendered_figures(monkeypatch)
    c = paper_community(client, start=T0.isoformat())
    run = _clear(client, c.id)
    r = client.get(f"/clearings/{run['id']}/payments.svg")
    assert r.status_code == 200 and r.headers["content-type"] == "image/svg+xml"
    (fig,) = seen
    for a in run["agents"]:
        (line,) = [ln for ln in fig.axes[0].get_lines() if ln.get_gid() == f"pay:{a['name']}"]
        assert list(cast("Iterable[float]", line.get_ydata()))[:-1] == [float(x) for x in a["payments"]]
    bars = {p.get_gid(): cast(Rectangle, p).get_height() for p in fig.axes[1].patches}  # the bars of the totals
    assert bars == {f"total:{a['name']}": pytest.approx(float(a["payment_total"])) for a in run["agents"]}
    assert "EUR" in fig.axes[0].get_ylabel()
    client.get(f"/clearings/{run['id']}/payments.svg", token=c.tokens["b2"])
    assert [ln.get_gid() for ln in seen[-1].axes[0].get_lines() if str(ln.get_gid()).startswith("pay:")] == ["pay:b2"]
    assert_problem(client.get(f"/clearings/{run['id']}/payments.svg", token=c.enrollment_key), 403, "forbidden")


def test_money_a_surplus_rule_returns_each_intervals_balance_so_the_community_keeps_zero(client: AppClient) -> None:
    """Behind a 0.05 kWh feeder at π = 1 the paper's prices are ~20: the feeder's congestion rent
    g_t(λ*_t − π_t) stays with the community (surplus keep).  With a return rule each interval's
    balance goes back to its members as lines that sum exactly to it, so payments + returns + grid
    cost = 0 to the cent; by consumption each share follows what the member bought, equally each is
    within a cent of the others; an agent sees its own lines; the CSV carries them."""
    grid = {"import_price": 1.0, "export_price": 0.0, "import_limit_kwh": 0.05}
    c = paper_community(client, start=T0.isoformat(), grid=grid)
    run = _clear(client, c.id)
    params = {"from": run["window"]["start"], "to": run["window"]["end"]}
    url = f"/communities/{c.id}/statements"
    kept = client.get(url, params=params).json()
    assert kept["returns"] == [] and Decimal(kept["community"]["balance"]) > 1  # the congestion rent
    trades = {(r["start"], r["name"]): r["trade_kwh"] for r in kept["rows"]}
    for rule in ("return_by_consumption", "return_equally"):
        assert client.patch(f"/communities/{c.id}", json={"surplus": rule}).status_code == 200
        s = client.get(url, params=params).json()
        community = s["community"]
        assert community["surplus"] == rule and Decimal(community["balance"]) == 0
        assert Decimal(community["payments"]) + Decimal(community["returned"]) + Decimal(community["grid_cost"]) == 0
        by_interval: dict[str, list[dict[str, Any]]] = {}
        for r in s["returns"]:
            by_interval.setdefault(r["start"], []).append(r)
        for start, lines in by_interval.items():
            paid = sum(Decimal(r["payment"]) for r in s["rows"] if r["start"] == start)
            cost = sum(Decimal(g["cost"]) for g in s["grid"] if g["start"] == start)
            assert sum(Decimal(r["amount"]) for r in lines) == -paid - cost  # the interval's balance, exactly
            for r in lines:
                bought = max(-trades[(start, r["name"])], 0.0)
                assert r["weight"] == (bought if rule == "return_by_consumption" else 1.0)
            if rule == "return_equally":
                amounts = [Decimal(r["amount"]) for r in lines]
                assert max(amounts) - min(amounts) <= CENT
            else:  # proportional to what each bought, to the cent
                total = sum(Decimal(r["amount"]) for r in lines)
                weights = sum(r["weight"] for r in lines)
                for r in lines:
                    exact = total * Decimal(r["weight"]) / Decimal(weights)
                    assert abs(Decimal(r["amount"]) - exact) < CENT
        for t in s["totals"]:
            own = sum((Decimal(r["amount"]) for r in s["returns"] if r["agent_id"] == t["agent_id"]), Decimal(0))
            assert Decimal(t["returned"]) == own
            assert Decimal(t["total"]) == Decimal(t["payment"]) + Decimal(t["imbalance"]) + own
        assert Decimal(community["return_rounding"]) < CENT * len(s["returns"])
    mine = client.get(url, params=params, token=c.tokens["b1"]).json()
    assert {r["name"] for r in mine["returns"]} == {"b1"} and mine["community"] is None
    kinds = [ln.split(",")[2] for ln in client.get(url, params={**params, "format": "csv"}).text.splitlines()[1:]]
    assert kinds.count("surplus_return") == len(s["returns"]) == 3 * 6
    assert_problem(client.patch(f"/communities/{c.id}", json={"surplus": "give_away"}), 422, "validation")


def test_money_a_household_settles_as_one_member_with_its_agents_lines_beside(
    client: AppClient, now: clock.ManualClock
) -> None:
    """Agents that name one household (a building and its battery, say) are one member of the
    statement: its total is exactly the sum of theirs, and each keeps its own lines and total."""
    c = paper_community(client, start=T0.isoformat())
    battery = {"capacity_kwh": 10.0, "max_charge_kw": 3.0, "max_discharge_kw": 3.0, "initial_soc_kwh": 5.0}
    r = client.post(
        f"/communities/{c.id}/agents",
        json={"name": "b1-battery", "battery": battery, "household": "Lindenstr. 4"},
        token=c.enrollment_key,
    )
    assert r.status_code == 201, r.text
    assert r.json()["household"] == "Lindenstr. 4"
    battery_id, battery_token = r.json()["id"], r.json()["token"]
    # the building joins it by PATCH (a device may change its household too), b3 stays a member by itself
    r = client.patch(
        f"/communities/{c.id}/agents/{c.agents['b1']}", json={"household": "Lindenstr. 4"}, token=c.tokens["b1"]
    )
    assert r.status_code == 200 and r.json()["household"] == "Lindenstr. 4", r.text
    r = client.patch(f"/communities/{c.id}/agents/{c.agents['b2']}", json={"household": "Ring 9"})
    assert r.status_code == 200, r.text
    r = client.patch(f"/communities/{c.id}/agents/{c.agents['b2']}", json={"household": ""})
    problem = assert_problem(r, 422, "validation")
    assert problem["errors"][0]["loc"] == ["body", "household"], problem
    run = _clear(client, c.id)
    now.current = T0 + 6 * H
    url = f"/communities/{c.id}/statements"
    params = {"from": T0.isoformat(), "to": (T0 + 6 * H).isoformat()}
    s = client.get(url, params=params).json()
    by_id = {t["agent_id"]: t for t in s["totals"]}
    assert {t["name"]: t["household"] for t in s["totals"]} == {
        "b1": "Lindenstr. 4",
        "b2": "Ring 9",
        "b3": None,
        "b1-battery": "Lindenstr. 4",
    }
    assert [h["household"] for h in s["households"]] == ["Lindenstr. 4", "Ring 9"]
    home = s["households"][0]
    assert sorted(home["agent_ids"]) == sorted([c.agents["b1"], battery_id])
    for key in ("payment", "imbalance", "returned", "total"):
        assert Decimal(home[key]) == sum(Decimal(by_id[a][key]) for a in home["agent_ids"]), key
    assert home["trade_kwh"] == pytest.approx(sum(by_id[a]["trade_kwh"] for a in home["agent_ids"]), abs=1e-12)
    # the trades the run scheduled are the household's: the battery's included
    scheduled = {a["agent_id"]: sum(a["trades"][:6]) for a in run["agents"]}
    assert home["trade_kwh"] == pytest.approx(scheduled[c.agents["b1"]] + scheduled[battery_id], abs=1e-9)
    # each line of the CSV says its agent's household
    lines = client.get(url, params={**params, "format": "csv"}).text.splitlines()
    assert lines[0].endswith(",local_start,household")
    for ln in lines[1:]:
        cells = ln.split(",")
        assert cells[-1] == (by_id[int(cells[3])]["household"] or "")
    # an agent's statement sums what it may see: its own part of its household
    own = client.get(url, params=params, token=battery_token).json()
    assert [t["agent_id"] for t in own["totals"]] == [battery_id]
    assert own["households"] == [
        {**home, "agent_ids": [battery_id], **{k: by_id[battery_id][k] for k in ("payment", "imbalance", "total")}}
        | {"trade_kwh": by_id[battery_id]["trade_kwh"], "imbalance_kwh": by_id[battery_id]["imbalance_kwh"]}
        | {"returned": by_id[battery_id]["returned"]}
    ]
    # leaving the household (null) makes the building a member by itself again
    r = client.patch(f"/communities/{c.id}/agents/{c.agents['b1']}", json={"household": None})
    assert r.status_code == 200 and r.json()["household"] is None
    s = client.get(url, params=params).json()
    assert [h["agent_ids"] for h in s["households"] if h["household"] == "Lindenstr. 4"] == [[battery_id]]


def test_money_a_name_that_looks_like_a_formula_is_text_in_the_statement_csv(
    client: AppClient, now: clock.ManualClock
) -> None:
    """A member chooses its own name and household; a spreadsheet opening the admin's statement CSV
    must show them, never evaluate them (OWASP's CSV injection): such a cell starts with ``'``,
    the JSON keeps the name as registered, and the numbers (negative ones too) stay numbers."""
    c = paper_community(client, start=T0.isoformat())
    r = client.patch(
        f"/communities/{c.id}/agents/{c.agents['b1']}",
        json={"name": '=HYPERLINK("http://x.example","b1")', "household": "@SUM(A1:A9)"},
    )
    assert r.status_code == 200, r.text
    _clear(client, c.id)
    now.current = T0 + 6 * H
    params = {"from": T0.isoformat(), "to": (T0 + 6 * H).isoformat()}
    url = f"/communities/{c.id}/statements"
    s = client.get(url, params=params).json()
    assert '=HYPERLINK("http://x.example","b1")' in {t["name"] for t in s["totals"]}
    rows = list(csv.DictReader(io.StringIO(client.get(url, params={**params, "format": "csv"}).text)))
    mine = [r for r in rows if r["agent_id"] == str(c.agents["b1"])]
    assert mine and {r["name"] for r in mine} == {'\'=HYPERLINK("http://x.example","b1")'}
    assert {r["household"] for r in mine} == {"'@SUM(A1:A9)"}
    assert any(r["amount_EUR"].startswith("-") for r in rows)  # amounts are written as they are
    assert all(not r["name"].startswith(("=", "+", "-", "@")) for r in rows)
