"""Windows that look past their delivery (issue 30): a clearing is solved over its delivery plus a
lookahead whose prices are advisory — in the run, marked, but never in the price curve, the
statements, OpenADR events, the run's settlement totals or its alerts (real app, real worker,
real solver, a fresh SQLite file per test)."""

from __future__ import annotations

from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from decimal import Decimal
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import solver
from service import clock
from service.web.routes.openadr import BASE

from .support import PAPER, AppClient, assert_problem, paper_agent, running_app

T0 = datetime(2027, 3, 1, 0, 0, tzinfo=UTC)
Q = timedelta(minutes=15)


@pytest.fixture
def client(db_path: Path) -> Iterator[AppClient]:
    previous = clock.use(clock.ManualClock(T0 - timedelta(hours=2)))  # every window is ahead: firm
    try:
        with running_app(db_path) as c:
            yield c
    finally:
        clock.use(previous)


def _supply(name: str, n: int) -> list[float]:
    a = next(x for x in PAPER["agents"] if x["name"] == name)
    return [float(v) for v in np.resize(np.asarray(a["supply"], dtype=float), n)]


def _community(client: AppClient, n: int, **extra: Any) -> tuple[int, dict[str, tuple[int, str]]]:
    """A PT15M community of the paper's buildings with ``n`` quarter-hours of PV from T0."""
    body = {
        "name": "ahead",
        "horizon": 4,
        "price_threshold": 20.0,
        "resolution": "PT15M",
        "start": T0.isoformat(),
        "terminal": "stage",  # the paper's finite horizon, which _market solves
    }
    r = client.post("/communities", json={**body, **extra})
    assert r.status_code == 201, r.text
    c = r.json()
    agents = {}
    for a in PAPER["agents"]:
        made = client.post(f"/communities/{c['id']}/agents", json=paper_agent(a["name"]), token=c["enrollment_key"])
        assert made.status_code == 201, made.text
        aid, token = made.json()["id"], made.json()["token"]
        series = {"start": T0.isoformat(), "values": _supply(a["name"], n)}
        assert client.put(f"/communities/{c['id']}/agents/{aid}/forecast", json=series, token=token).status_code == 200
        agents[a["name"]] = (aid, token)
    return int(c["id"]), agents


def _clear(client: AppClient, cid: int, **body: Any) -> dict[str, Any]:
    r = client.post("/clear?include=schedules", json={"community_id": cid, **body})
    assert r.status_code == 200, r.text
    run: dict[str, Any] = r.json()
    assert run["status"] == "succeeded", run
    return run


def _market(start: int, n: int, x0: dict[str, list[float]] | None = None) -> solver.Market:
    agents = [
        {**paper_agent(a["name"]), "supply": _supply(a["name"], start + n)[start:]}
        | ({"x0": x0[a["name"]]} if x0 else {})
        for a in PAPER["agents"]
    ]
    return solver.market_from_dict({"horizon": n, "agents": agents})


def test_a_window_is_solved_past_its_delivery_and_only_the_delivery_is_firm(client: AppClient) -> None:
    cid, _ = _community(client, 16, lookahead="PT1H", price_threshold=1e-3)
    run = _clear(client, cid, start=T0.isoformat())  # the community's horizon (4) and lookahead (PT1H)
    assert run["window"] == {
        "start": "2027-03-01T00:00:00Z",
        "end": "2027-03-01T02:00:00Z",
        "interval_count": 8,
        "resolution": "PT15M",
        "delivery_end": "2027-03-01T01:00:00Z",
        "delivery_intervals": 4,
        "lookahead": "PT1H",
    }
    assert [i["advisory"] for i in run["intervals"]] == [False] * 4 + [True] * 4
    # the solve is the 8-interval market: the lookahead's tail shapes the delivery's prices
    np.testing.assert_allclose(run["prices"], solver.clear(_market(0, 8)).prices, rtol=1e-9, atol=1e-12)
    assert not np.allclose(run["prices"][:4], solver.clear(_market(0, 4)).prices, rtol=1e-6)
    # the run's money is the delivery's: every total is the sum of its first four rows
    agents = run["agents"]
    for a in agents:
        assert Decimal(a["payment_total"]) == sum(Decimal(p) for p in a["payments"][:4])
    members = sum(Decimal(p) for a in agents for p in a["payments"][:4])
    assert Decimal(run["settlement"]["members_total"]) == members
    assert Decimal(run["settlement"]["community_balance"]) == -members
    # the price curve, statements and OpenADR events carry the delivery only
    span = {"from": T0.isoformat(), "to": (T0 + 8 * Q).isoformat()}
    curve = client.get(f"/communities/{cid}/prices", params=span).json()["intervals"]
    assert [(p["price"], p["run_id"]) for p in curve] == [(run["prices"][k], run["id"]) for k in range(4)] + [
        (None, None)
    ] * 4
    statement = client.get(f"/communities/{cid}/statements", params=span).json()
    assert statement["unsettled_intervals"] == 4
    (event,) = client.get(f"{BASE}/events", params={"programID": str(cid)}).json()
    assert len(event["intervals"]) == 4
    # above λ† everywhere, said for the delivery only: the lookahead's alerts come with its own run
    assert {o["t"] for o in run["over_threshold"]} >= {5, 6, 7}
    said = client.get(f"/communities/{cid}/alerts", params={"kind": "price_above_threshold"}).json()
    assert said and all(i["t"] < 4 for a in said for i in a["data"]["intervals"])
    # the next window starts at the delivery's end, from the state the run predicted there, and
    # makes the former lookahead firm with its own prices
    nxt = _clear(client, cid, start=(T0 + 4 * Q).isoformat())
    by_name = {a["name"]: a for a in run["agents"]}
    for a in nxt["agents"]:
        assert (a["x0_source"], a["x0_from"]) == ("previous_run", str(run["id"]))
        assert a["states"][0] == by_name[a["name"]]["states"][4]
    x0 = {a["name"]: a["states"][0] for a in nxt["agents"]}
    np.testing.assert_allclose(nxt["prices"], solver.clear(_market(4, 8, x0)).prices, rtol=1e-9, atol=1e-12)
    span2 = {"from": T0.isoformat(), "to": (T0 + 12 * Q).isoformat()}
    curve = client.get(f"/communities/{cid}/prices", params=span2).json()["intervals"]
    assert [p["run_id"] for p in curve] == [run["id"]] * 4 + [nxt["id"]] * 4 + [None] * 4
    assert [p["price"] for p in curve[4:8]] == nxt["prices"][:4]


def test_a_lookahead_is_set_per_request_per_community_or_per_schedule_and_checked(client: AppClient) -> None:
    cid, _ = _community(client, 6)
    assert client.get(f"/communities/{cid}").json()["lookahead"] == "PT0S"
    run = _clear(client, cid, start=T0.isoformat())
    assert run["window"]["interval_count"] == 4 and not any(i["advisory"] for i in run["intervals"])
    # the lookahead's forecasts must be there: refused naming the first interval without them
    body = assert_problem(
        client.post(
            "/clear?include=schedules", json={"community_id": cid, "start": T0.isoformat(), "lookahead": "PT45M"}
        ),
        422,
        "missing-forecast",
    )
    assert {a["first_missing"] for a in body["agents"]} == {"2027-03-01T01:30:00Z"}
    run = _clear(client, cid, start=T0.isoformat(), lookahead="PT15M")
    assert (run["window"]["interval_count"], run["window"]["delivery_intervals"]) == (5, 4)
    # a whole number of intervals, at most a week, ISO 8601
    for bad, rule in (("PT10M", "whole-intervals"), ("PT200H", None), ("P1D", None), ("-PT1H", None)):
        got = assert_problem(
            client.post(
                "/clear?include=schedules", json={"community_id": cid, "start": T0.isoformat(), "lookahead": bad}
            ),
            422,
            "validation",
        )
        assert "lookahead" in got["detail"], got
        if rule is not None:
            assert got["rule"] == rule
    r = client.patch(f"/communities/{cid}", json={"lookahead": "PT30M"})
    assert r.status_code == 200 and r.json()["lookahead"] == "PT30M"
    history = client.get(f"/communities/{cid}/history").json()
    assert [(h["old_value"], h["new_value"]) for h in history if h["field"] == "lookahead"] == [("PT0S", "PT30M")]
    assert_problem(client.patch(f"/communities/{cid}", json={"lookahead": "PT20M"}), 422, "validation")
    assert_problem(
        client.post(
            "/communities",
            json={"name": "x", "horizon": 4, "price_threshold": 1.0, "lookahead": "PT90M", "resolution": "PT1H"},
        ),
        422,
        "validation",
    )
    # a new community's window ends in its agents' cost-to-go unless it says otherwise
    made = client.post("/communities", json={"name": "defaults", "horizon": 4, "price_threshold": 1.0})
    assert made.status_code == 201 and made.json()["terminal"] == "cost_to_go" and made.json()["lookahead"] == "PT0S"
    schedule = {"kind": "rolling", "every": "PT15M", "lead": "PT5M", "window": "PT1H"}
    r = client.post(f"/communities/{cid}/schedules", json={**schedule, "lookahead": "PT45M"})
    assert r.status_code == 201 and r.json()["spec"]["lookahead"] == "PT45M"
    assert_problem(
        client.post(f"/communities/{cid}/schedules", json={**schedule, "lookahead": "PT5M"}), 422, "validation"
    )


def test_a_window_that_follows_a_run_starts_from_its_prices_of_the_same_intervals(client: AppClient) -> None:
    """Warm starts that line up (issue 32): a window one interval after a run starts the Newton engine
    from that run's prices of the same UTC intervals (its lookahead's too), the last one held; the
    hint is in the snapshot, so a replay solves the same, and the prices are the cold start's."""
    cid, _ = _community(client, 16, lookahead="PT1H")
    first = _clear(client, cid, start=T0.isoformat())
    snap = client.get(f"/clearings/{first['id']}/snapshot").json()
    assert snap["inputs"]["initial_prices"] is None  # nothing before it: a cold start
    nxt = _clear(client, cid, start=(T0 + Q).isoformat())
    snap = client.get(f"/clearings/{nxt['id']}/snapshot").json()
    assert snap["inputs"]["initial_prices"] == first["prices"][1:] + first["prices"][-1:]
    x0 = {a["name"]: a["states"][0] for a in nxt["agents"]}
    cold = solver.clear(_market(1, 8, x0))
    np.testing.assert_allclose(nxt["prices"], cold.prices, rtol=0.0, atol=1e-6 * cold.max_price)
    assert nxt["certificate"]["certified"] is True
    assert client.get(f"/clearings/{nxt['id']}/replay").json()["same"] is True
