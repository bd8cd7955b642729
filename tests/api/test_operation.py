"""Operating a community over time: the grid, windows, time-stamped series, measured states,
the community's changes (real app, real worker, real solver, a fresh SQLite file per test)."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from dateutil.parser import isoparse

import solver
from service import clock

from .support import PAPER, AppClient, assert_problem, paper_agent, paper_community, register, row_counts

BERLIN_DAY = "2026-10-25T00:00:00+02:00"  # the October change: 25 hours, 100 quarter-hours
NEXT_DAY = "2026-10-26T00:00:00+01:00"
UTC0 = datetime(2026, 10, 24, 22, 0, tzinfo=UTC)
Q = timedelta(minutes=15)
N_DAY = 100


def _berlin(client: AppClient, **extra: Any) -> dict[str, Any]:
    body = {
        "name": "berlin",
        "horizon": 4,
        "price_threshold": 20.0,
        "resolution": "PT15M",
        "start": BERLIN_DAY,
        "timezone": "Europe/Berlin",
        "currency": "EUR",
        "terminal": "stage",  # the paper's finite horizon, which _expected solves
        **extra,
    }
    r = client.post("/communities", json=body)
    assert r.status_code == 201, r.text
    out: dict[str, Any] = r.json()
    return out


def _supply(name: str, n: int = N_DAY) -> list[float]:
    a = next(x for x in PAPER["agents"] if x["name"] == name)
    return [float(v) for v in np.resize(np.asarray(a["supply"], dtype=float), n)]


def _agents(client: AppClient, c: dict[str, Any]) -> dict[str, tuple[int, str]]:
    out = {}
    for name in ("b1", "b2", "b3"):
        r = client.post(f"/communities/{c['id']}/agents", json=paper_agent(name), token=c["enrollment_key"])
        assert r.status_code == 201, r.text
        out[name] = (r.json()["id"], r.json()["token"])
    return out


def _csv(unit: str, start: datetime, values: list[float]) -> bytes:
    rows = [f"start,{unit}"] + [f"{(start + k * Q).isoformat()},{v}" for k, v in enumerate(values)]
    return ("\n".join(rows) + "\n").encode()


def _expected(supplies: dict[str, list[float]], x0: dict[str, list[float]] | None = None) -> np.ndarray:
    agents = []
    for name, s in supplies.items():
        a = {**paper_agent(name), "supply": s}
        if x0 and name in x0:
            a["x0"] = x0[name]
        agents.append(a)
    market = solver.market_from_dict({"horizon": len(next(iter(supplies.values()))), "agents": agents})
    return np.asarray(solver.clear(market).prices)


def _day_uploads(client: AppClient, c: dict[str, Any], agents: dict[str, tuple[int, str]]) -> dict[str, list[float]]:
    """b1 as CSV in Wh, b2 as JSON in kWh, b3 as JSON in kW: the same energies once converted."""
    cid = c["id"]
    s = {n: _supply(n) for n in agents}
    (a1, t1), (a2, t2), (a3, t3) = agents["b1"], agents["b2"], agents["b3"]
    r = client.put(
        f"/communities/{cid}/agents/{a1}/forecast",
        content=_csv("Wh", UTC0, [v * 1000 for v in s["b1"]]),
        headers={"Content-Type": "text/csv"},
        token=t1,
    )
    assert r.status_code == 200, r.text
    assert r.json()["unit"] == "Wh" and np.allclose(r.json()["supply_kwh"], s["b1"])
    r = client.put(
        f"/communities/{cid}/agents/{a2}/forecast",
        json={"start": BERLIN_DAY, "resolution": "PT15M", "values": s["b2"], "unit": "kWh"},
        token=t2,
    )
    assert r.status_code == 200, r.text
    r = client.put(
        f"/communities/{cid}/agents/{a3}/forecast",
        json={"start": BERLIN_DAY, "values": [v * 4 for v in s["b3"]], "unit": "kW"},
        token=t3,
    )
    assert r.status_code == 200, r.text
    assert np.allclose(r.json()["supply_kwh"], s["b3"])
    assert r.json()["start"] == "2026-10-24T22:00:00Z" and r.json()["end"] == "2026-10-25T23:00:00Z"
    return s


def test_operation_a_dst_day_in_berlin_clears_100_quarter_hours_from_csv_and_json(client: AppClient) -> None:
    c = _berlin(client)
    assert c["resolution"] == "PT15M" and c["interval_minutes"] == 15 and c["currency"] == "EUR"
    agents = _agents(client, c)
    supplies = _day_uploads(client, c, agents)
    r = client.post("/clear?include=schedules", json={"community_id": c["id"], "start": BERLIN_DAY, "end": NEXT_DAY})
    assert r.status_code == 200, r.text
    run = r.json()
    assert run["window"] == {
        "start": "2026-10-24T22:00:00Z",
        "end": "2026-10-25T23:00:00Z",
        "interval_count": 100,
        "resolution": "PT15M",
        "delivery_end": "2026-10-25T23:00:00Z",
        "delivery_intervals": 100,
        "lookahead": "PT0S",
    }
    starts = [datetime.fromisoformat(i["start"]) for i in run["intervals"]]
    assert starts == [UTC0 + k * Q for k in range(N_DAY)]
    assert all(datetime.fromisoformat(i["end"]) - datetime.fromisoformat(i["start"]) == Q for i in run["intervals"])
    np.testing.assert_allclose(run["prices"], _expected(supplies), rtol=1e-9, atol=1e-12)
    assert {a["x0_source"] for a in run["agents"]} == {"registration"}
    listed = client.get(
        f"/communities/{c['id']}/clearings", params={"from": "2026-10-25T12:00:00+01:00", "to": NEXT_DAY}
    ).json()
    assert [x["id"] for x in listed] == [run["id"]]
    assert client.get(f"/communities/{c['id']}/clearings", params={"from": NEXT_DAY}).json() == []
    # the CSV price curve says each interval's local start with its offset: the fold's hour twice
    csv = client.get(
        f"/communities/{c['id']}/prices", params={"from": BERLIN_DAY, "to": NEXT_DAY, "format": "csv"}
    ).text.splitlines()
    assert csv[0].startswith("start,end,price_EUR_per_kWh,run_id,local_start,") and len(csv) == 1 + N_DAY
    rows = [line.split(",") for line in csv[1:]]
    local = [isoparse(row[4]) for row in rows]  # an independent ISO 8601 parser (python-dateutil)
    assert all(lt == isoparse(row[0]) for lt, row in zip(local, rows, strict=True))  # the same instants
    walls = [lt.strftime("%H:%M") for lt in local]
    assert walls.count("02:00") == 2 and walls[0] == "00:00" and walls[-1] == "23:45"
    assert {lt.utcoffset() for lt in local if lt.strftime("%H:%M") == "02:30"} == {
        timedelta(hours=2),
        timedelta(hours=1),
    }


def test_operation_overlapping_uploads_resolve_by_recorded_at_and_as_of_rebuilds_a_run(client: AppClient) -> None:
    c = _berlin(client)
    agents = _agents(client, c)
    supplies = _day_uploads(client, c, agents)
    window = {"community_id": c["id"], "start": BERLIN_DAY, "intervals": 8}
    first = client.post("/clear?include=schedules", json=window).json()
    snap = client.get(f"/clearings/{first['id']}/snapshot").json()
    as_of = snap["inputs"]["as_of"]
    # a later upload overlaps intervals 4.. of b1 (in kWh): it wins there, the first one elsewhere
    a1, t1 = agents["b1"]
    later = [3.0] * 6
    r = client.put(
        f"/communities/{c['id']}/agents/{a1}/forecast",
        json={"start": (UTC0 + 4 * Q).isoformat(), "values": later},
        token=t1,
    )
    assert r.status_code == 200, r.text
    second = client.post("/clear?include=schedules", json=window).json()
    now = {n: s[:8] for n, s in supplies.items()}
    now["b1"] = supplies["b1"][:4] + later[:4]
    np.testing.assert_allclose(second["prices"], _expected(now), rtol=1e-9, atol=1e-12)
    used = client.get(f"/clearings/{second['id']}/snapshot").json()["inputs"]["agents"][0]["forecast"]
    assert used["uploads"] == [1, 2] and used["version"] == 2
    # as of the first clearing, the later upload did not exist: the same prices, to the bit
    rebuilt = client.post("/clear?include=schedules", json={**window, "as_of": as_of}).json()
    assert rebuilt["prices"] == first["prices"]
    assert rebuilt["prices"] != second["prices"]
    # only the admin may clear as of the past
    _, t2 = agents["b2"]
    assert_problem(client.post("/clear", json={**window, "as_of": as_of}, token=t2), 403, "forbidden")


BAD = [
    # (what, method, path under the agent, body or CSV, status, slug, text the problem contains)
    ("naive start", "forecast", {"start": "2026-10-25T00:00:00", "values": [1.0]}, 422, "validation", "start"),
    (
        "off-grid start",
        "forecast",
        {"start": "2026-10-25T00:07:00+02:00", "values": [1.0]},
        422,
        "off-grid",
        "2026-10-25T00:07:00+02:00",
    ),
    (
        "a resolution neither a multiple nor a divisor",
        "forecast",
        {"start": BERLIN_DAY, "resolution": "PT10M", "values": [1.0]},
        422,
        "validation",
        "multiple or a divisor of PT15M",
    ),
    (
        "finer values that do not fill an interval",
        "forecast",
        {"start": BERLIN_DAY, "resolution": "PT5M", "values": [1.0, 1.0]},
        422,
        "validation",
        "multiple of 3",
    ),
    ("unknown unit", "forecast", {"start": BERLIN_DAY, "values": [1.0], "unit": "kJ"}, 422, "validation", "unit"),
    ("no start", "forecast", {"values": [1.0]}, 422, "validation", "start"),
    (
        "both forms",
        "forecast",
        {"start": BERLIN_DAY, "values": [1.0], "supply_kwh": [1.0] * 4},
        422,
        "validation",
        "either",
    ),
    ("csv header", "forecast", b"time,kWh\n2026-10-25T00:00:00+02:00,1\n", 422, "validation", "header"),
    (
        "csv rows unevenly spaced (the first two set the interval)",
        "forecast",
        b"start,kWh\n2026-10-25T00:00:00+02:00,1\n2026-10-25T00:30:00+02:00,1\n2026-10-25T00:45:00+02:00,1\n",
        422,
        "validation",
        "row 4",
    ),
    ("csv naive", "forecast", b"start,kWh\n2026-10-25T00:00:00,1\n", 422, "validation", "row 2"),
    ("ambient of a matrix agent", "ambient", {"start": BERLIN_DAY, "values": [20.0]}, 422, "validation", "building"),
    ("state of wrong size", "state", {"at": BERLIN_DAY, "x": [1.0, 2.0]}, 422, "validation", "d = 3"),
    ("naive state time", "state", {"at": "2026-10-25T00:00:00", "x": [1.0, 2.0, 3.0]}, 422, "validation", "at"),
]


@pytest.mark.parametrize(("what", "route", "body", "status", "slug", "needle"), BAD, ids=[b[0] for b in BAD])
def test_operation_bad_series_are_refused_naming_the_field_and_write_nothing(
    client: AppClient, db_path: Path, what: str, route: str, body: Any, status: int, slug: str, needle: str
) -> None:
    c = _berlin(client)
    aid, token = _agents(client, c)["b1"]
    before = row_counts(db_path)
    url = f"/communities/{c['id']}/agents/{aid}/{route}"
    if isinstance(body, bytes):
        r = client.put(url, content=body, headers={"Content-Type": "text/csv"}, token=token)
    else:
        r = client.put(url, json=body, token=token)
    problem = assert_problem(r, status, slug)
    assert needle in problem["detail"] or needle in str(problem.get("errors", "")), problem
    assert row_counts(db_path) == before


def test_operation_a_window_without_data_names_each_agent_and_its_first_missing_interval(
    client: AppClient, db_path: Path
) -> None:
    c = _berlin(client)
    agents = _agents(client, c)
    _day_uploads(client, c, agents)
    before = row_counts(db_path)
    late = "2026-10-25T23:00:00+01:00"  # 4 intervals before the uploads end (at 2026-10-25T23:00Z)
    problem = assert_problem(
        client.post("/clear?include=schedules", json={"community_id": c["id"], "start": late, "intervals": 8}),
        422,
        "missing-forecast",
    )
    assert {(a["name"], a["first_missing"]) for a in problem["agents"]} == {
        (n, "2026-10-25T23:00:00Z") for n in ("b1", "b2", "b3")
    }
    off = assert_problem(
        client.post("/clear?include=schedules", json={"community_id": c["id"], "start": "2026-10-25T00:05:00+02:00"}),
        422,
        "off-grid",
    )
    assert "PT15M" in off["detail"] and off["field"] == "start"
    assert_problem(
        client.post("/clear?include=schedules", json={"community_id": c["id"], "start": "2026-10-25T00:00:00"}),
        422,
        "validation",
    )
    assert row_counts(db_path) == before


def test_operation_x0_comes_from_a_measurement_else_the_previous_run_else_the_registration(
    client: AppClient,
) -> None:
    c = _berlin(client)
    agents = _agents(client, c)
    supplies = _day_uploads(client, c, agents)
    first = client.post(
        "/clear?include=schedules", json={"community_id": c["id"], "start": BERLIN_DAY, "intervals": 8}
    ).json()
    assert {a["name"]: a["x0_source"] for a in first["agents"]} == dict.fromkeys(("b1", "b2", "b3"), "registration")
    # b1 measures its state at the next window's start; b2 and b3 do not
    t2 = UTC0 + 2 * Q
    a1, tok1 = agents["b1"]
    measured = [24.0, 36.0, 70.0]
    r = client.put(f"/communities/{c['id']}/agents/{a1}/state", json={"at": t2.isoformat(), "x": measured}, token=tok1)
    assert r.status_code == 200, r.text
    assert client.get(f"/communities/{c['id']}/agents/{a1}/state", token=tok1).json()["x"] == measured
    second = client.post(
        "/clear?include=schedules", json={"community_id": c["id"], "start": t2.isoformat(), "intervals": 8}
    ).json()
    by = {a["name"]: a for a in second["agents"]}
    assert by["b1"]["x0_source"] == "measurement" and by["b1"]["states"][0] == measured
    assert by["b1"]["x0_from"] == "2026-10-24T22:30:00Z"  # 00:30 in Berlin (+02:00)
    prev = {a["name"]: a for a in first["agents"]}
    for name in ("b2", "b3"):
        assert by[name]["x0_source"] == "previous_run" and by[name]["x0_from"] == str(first["id"])
        assert by[name]["states"][0] == prev[name]["states"][2]  # what run 1 predicted for t2
    x0 = {"b1": measured, **{n: prev[n]["states"][2] for n in ("b2", "b3")}}
    np.testing.assert_allclose(
        second["prices"], _expected({n: s[2:10] for n, s in supplies.items()}, x0), rtol=1e-9, atol=1e-12
    )


def _carried(agent: dict[str, Any], schedule: dict[str, Any], x: list[float], first: int, last: int) -> np.ndarray:
    """x(last) from x(first) = x along a run's inputs, x(k+1) = A x(k) + B u(k) (the paper's agents
    track nothing: no offset)."""
    A, B = np.asarray(agent["A"], dtype=float), np.asarray(agent["B"], dtype=float)
    state = np.asarray(x, dtype=float)
    for k in range(first, last):
        state = A @ state + B @ np.asarray(schedule["inputs"][k], dtype=float)
    return state


def test_operation_a_measurement_is_carried_to_the_window_start_along_the_firm_schedule(client: AppClient) -> None:
    """x(0) is the newest information carried to T (issue 30): on the DST day in Berlin, b1 measures
    its state at 00:20 local, inside the first run's window; the next window, from 00:45, starts
    from that measurement predicted along run 1's inputs from the boundary 00:15 (two intervals),
    not from the measurement as it is (18 h stale in the day-ahead case) nor from run 1's own
    prediction.  b2 measured before run 1 began: run 1's prediction already started from it."""
    c = _berlin(client, max_state_deviation=0.5)
    agents = _agents(client, c)
    supplies = _day_uploads(client, c, agents)
    (a1, tok1), (a2, tok2) = agents["b1"], agents["b2"]
    early = [0.5, -0.5, 1.0]
    r = client.put(
        f"/communities/{c['id']}/agents/{a2}/state", json={"at": (UTC0 - Q).isoformat(), "x": early}, token=tok2
    )
    assert r.status_code == 200, r.text
    first = client.post(
        "/clear?include=schedules", json={"community_id": c["id"], "start": BERLIN_DAY, "intervals": 8}
    ).json()
    by1 = {a["name"]: a for a in first["agents"]}
    assert by1["b2"]["x0_source"] == "measurement" and by1["b2"]["states"][0] == early
    assert by1["b2"]["x0_age"] == "PT15M" and by1["b2"]["x0_stale"] is False
    measured_at = UTC0 + Q + timedelta(minutes=5)  # 00:20 in Berlin (+02:00), between two boundaries
    measured = [1.0, 2.0, -1.0]
    r = client.put(
        f"/communities/{c['id']}/agents/{a1}/state", json={"at": measured_at.isoformat(), "x": measured}, token=tok1
    )
    assert r.status_code == 200, r.text
    t3 = UTC0 + 3 * Q
    second = client.post(
        "/clear?include=schedules", json={"community_id": c["id"], "start": t3.isoformat(), "intervals": 8}
    ).json()
    by2 = {a["name"]: a for a in second["agents"]}
    b1 = by2["b1"]
    assert b1["x0_source"] == "measurement_predicted" and b1["x0_carried_by"] == str(first["id"])
    assert b1["x0_from"] == "2026-10-24T22:20:00Z" and b1["x0_age"] == "PT25M" and b1["x0_stale"] is False
    agent = paper_agent("b1")
    expected = _carried(agent, by1["b1"], measured, 1, 3)
    np.testing.assert_allclose(b1["states"][0], expected, rtol=1e-12, atol=1e-12)
    assert not np.allclose(b1["states"][0], by1["b1"]["states"][3])  # not run 1's own prediction
    np.testing.assert_allclose(b1["x0_deviation"], np.subtract(measured, by1["b1"]["states"][1]), atol=1e-12)
    # farther than the community's max_state_deviation (0.5) from the model: an alert names b1
    assert max(abs(v) for v in b1["x0_deviation"]) > 0.5
    said = client.get(f"/communities/{c['id']}/alerts", params={"kind": "state_contradiction"}).json()
    assert [(a["run_id"], [x["name"] for x in a["data"]["agents"]]) for a in said] == [(second["id"], ["b1"])]
    # carrying a run's own x(0) along its inputs gives its own predicted states: the same model
    np.testing.assert_allclose(
        _carried(agent, by1["b1"], by1["b1"]["states"][0], 0, 3), by1["b1"]["states"][3], rtol=1e-12, atol=1e-12
    )
    assert by2["b2"]["x0_source"] == "previous_run" and by2["b2"]["x0_from"] == str(first["id"])
    assert by2["b2"]["states"][0] == by1["b2"]["states"][3]
    x0 = {"b1": list(expected), **{n: by1[n]["states"][3] for n in ("b2", "b3")}}
    np.testing.assert_allclose(
        second["prices"], _expected({n: s[3:11] for n, s in supplies.items()}, x0), rtol=1e-8, atol=1e-12
    )


def test_operation_a_measurement_no_schedule_carries_is_used_as_it_is_and_marked_stale_past_max_state_age(
    client: AppClient, db_path: Path
) -> None:
    """With no run to carry it, the newest measurement is x(0) as it is; older than the community's
    max_state_age (PT6H by default, an ISO 8601 duration the admin may change, kept in the
    history) the run says it is stale."""
    c = _berlin(client)
    assert c["max_state_age"] == "PT6H"
    agents = _agents(client, c)
    _day_uploads(client, c, agents)
    a1, tok1 = agents["b1"]
    r = client.put(
        f"/communities/{c['id']}/agents/{a1}/state",
        json={"at": (UTC0 - timedelta(hours=7)).isoformat(), "x": [1.0, 1.0, 1.0]},
        token=tok1,
    )
    assert r.status_code == 200, r.text
    body = {"community_id": c["id"], "start": BERLIN_DAY, "intervals": 4}
    b1 = next(a for a in client.post("/clear?include=schedules", json=body).json()["agents"] if a["name"] == "b1")
    assert (b1["x0_source"], b1["x0_age"], b1["x0_stale"]) == ("measurement", "PT7H", True)
    assert b1["states"][0] == [1.0, 1.0, 1.0]
    body["start"] = (UTC0 + Q).isoformat()  # run 1 began after the measurement: its prediction wins
    b1 = next(a for a in client.post("/clear?include=schedules", json=body).json()["agents"] if a["name"] == "b1")
    assert b1["x0_source"] == "previous_run" and b1["x0_age"] is None and b1["x0_stale"] is False
    r = client.patch(f"/communities/{c['id']}", json={"max_state_age": "PT540M"})
    assert r.status_code == 200 and r.json()["max_state_age"] == "PT9H", r.text
    history = client.get(f"/communities/{c['id']}/history").json()
    assert any(h["field"] == "max_state_age" and h["new_value"] == "PT9H" for h in history)
    body["start"] = (UTC0 + 6 * Q).isoformat()  # no run reaches 01:30: the measurement as it is, 8½ h old
    b1 = next(a for a in client.post("/clear?include=schedules", json=body).json()["agents"] if a["name"] == "b1")
    assert (b1["x0_source"], b1["x0_age"], b1["x0_stale"]) == ("measurement", "PT8H30M", False)
    before = row_counts(db_path)
    for bad in ("6h", "PT0M", "P1D", "PT721H", "-PT1H"):
        r = client.patch(f"/communities/{c['id']}", json={"max_state_age": bad})
        problem = assert_problem(r, 422, "validation")
        assert "max_state_age" in problem["detail"], (bad, problem)
    assert row_counts(db_path) == before
    assert client.get(f"/communities/{c['id']}").json()["max_state_age"] == "PT9H"


def test_operation_the_next_window_reads_the_previous_run_once_whatever_the_number_of_agents(
    client: AppClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Carrying x(0) from the previous run reads its snapshot and outcome once per window, not once
    per agent (each holds every agent: per agent it was O(n²), 53 s at 300 buildings): the second
    window of a 33-agent community validates as many stored documents as that of a 3-agent one."""
    from service.bridge import ClearingOutcome, Snapshot

    reads: list[str] = []
    for model in (Snapshot, ClearingOutcome):
        real = model.model_validate

        def counting(obj: Any, *args: Any, _real: Any = real, _name: str = model.__name__, **kwargs: Any) -> Any:
            reads.append(_name)
            return _real(obj, *args, **kwargs)

        monkeypatch.setattr(model, "model_validate", counting)

    def second_window_reads(name: str, extra: int) -> int:
        c = paper_community(client, name)
        for i in range(extra):
            register(client, c, {**paper_agent("b1"), "name": f"x{i}"}, forecast=_supply("b1", PAPER["horizon"]))
        first = client.post("/clear?include=schedules", json={"community_id": c.id}).json()
        start = datetime.fromisoformat(first["window"]["start"].replace("Z", "+00:00")) + timedelta(hours=1)
        reads.clear()
        second = client.post(
            "/clear?include=schedules", json={"community_id": c.id, "start": start.isoformat(), "intervals": 4}
        )
        assert second.status_code == 200, second.text
        assert {a["x0_source"] for a in second.json()["agents"]} == {"previous_run"}
        return len(reads)

    few = second_window_reads("three", 0)
    assert second_window_reads("thirty-three", 30) == few


def test_operation_patching_the_threshold_is_kept_in_the_history_and_stales_the_cap(client: AppClient) -> None:
    c = paper_community(client)
    r = client.post(f"/admin/communities/{c.id}/delta-max", json={"method": "theorem3", "apply": True})
    assert r.status_code == 200, r.text
    assert client.get(f"/communities/{c.id}").json()["shaping_cap"]["stale"] is False
    r = client.patch(f"/communities/{c.id}", json={"price_threshold": 25.0})
    assert r.status_code == 200, r.text
    assert r.json()["price_threshold"] == 25.0 and r.json()["shaping_cap"]["stale"] is True
    history = client.get(f"/communities/{c.id}/history").json()
    assert [(h["field"], h["old_value"], h["new_value"], h["changed_by"]) for h in history] == [
        ("price_threshold", 20.0, 25.0, "admin")
    ]
    run = client.post("/clear?include=schedules", json={"community_id": c.id}).json()
    assert run["price_threshold"] == 25.0 and run["shaping_cap"]["recomputed"] is True
    assert client.get(f"/communities/{c.id}").json()["shaping_cap"]["stale"] is False
    # only the admin changes a community; nothing else may be null or unknown
    assert_problem(
        client.patch(f"/communities/{c.id}", json={"price_threshold": 1.0}, token=c.tokens["b1"]), 403, "forbidden"
    )
    assert_problem(client.patch(f"/communities/{c.id}", json={"price_threshold": None}), 422, "validation")
    assert_problem(client.patch(f"/communities/{c.id}", json={"start": BERLIN_DAY}), 422, "validation")


def test_operation_resolution_and_currency_are_checked(client: AppClient) -> None:
    base = {"name": "x", "horizon": 4, "price_threshold": 1.0}
    assert client.post("/communities", json={**base, "interval_minutes": 30}).json()["resolution"] == "PT30M"
    hourly = {**base, "name": "y", "resolution": "PT1H"}  # (names are unique)
    assert client.post("/communities", json=hourly).json()["interval_minutes"] == 60
    for bad, needle in (
        ({"resolution": "PT7M"}, "resolution"),
        ({"resolution": "P1D"}, "resolution"),
        ({"resolution": "PT15M", "interval_minutes": 30}, "disagree"),
        ({"interval_minutes": 7}, "interval"),
        ({"currency": "EURO"}, "currency"),
        ({"currency": "eur"}, "EUR"),
        ({"currency": "XYZ"}, "currency"),
    ):
        problem = assert_problem(client.post("/communities", json={**base, **bad}), 422, "validation")
        assert needle in problem["detail"] or needle in str(problem["errors"]), (bad, problem)


def test_operation_a_building_ambient_series_drives_its_offset(client: AppClient) -> None:
    c = _berlin(client)
    spec = {
        "thermal_resistance_c_per_kw": 3.0,
        "thermal_capacitance_kwh_per_c": 12.0,
        "cop": 3.5,
        "setpoint_c": 23.0,
        "ambient_c": 30.0,
        "comfort_weight": 0.1,
        "effort_weight": 0.05,
    }
    aid = register(client, client_community(c), {"name": "h1", "building": spec})
    grid = register(client, client_community(c), paper_agent("b1"))
    pv = [0.2] * 8
    for agent in (aid, grid):
        r = client.put(f"/communities/{c['id']}/agents/{agent}/forecast", json={"start": BERLIN_DAY, "values": pv})
        assert r.status_code == 200, r.text
    window = {"community_id": c["id"], "start": BERLIN_DAY, "intervals": 8}
    flat = client.post("/clear?include=schedules", json=window).json()
    hot = [30.0, 31.0, 33.0, 35.0, 36.0, 35.0, 33.0, 31.0]
    r = client.put(f"/communities/{c['id']}/agents/{aid}/ambient", json={"start": BERLIN_DAY, "values": hot})
    assert r.status_code == 200, r.text
    assert r.json()["ambient_c"] == hot and r.json()["unit"] == "°C"
    warm = client.post("/clear?include=schedules", json=window).json()
    # the building's matrices stay those of its registration (H calibrated on its 30 °C); only c(t) follows the upload
    (h,) = client.get(f"/communities/{c['id']}/agents/{aid}").json()["H"][0]
    described = {**spec, "ambient_c": hot, "supply_kwh": pv, "interval_minutes": 15, "resource_weight": h}
    expected = solver.clear(
        solver.market_from_dict(
            {
                "horizon": 8,
                "agents": [
                    {"name": "h1", "building": described},
                    {**paper_agent("b1"), "supply": pv},
                ],
            }
        )
    )
    np.testing.assert_allclose(warm["prices"], expected.prices, rtol=1e-9, atol=1e-12)
    assert warm["prices"] != flat["prices"]


def client_community(c: dict[str, Any]) -> Any:
    from .support import Community

    return Community(id=c["id"], enrollment_key=c["enrollment_key"])


def test_operation_the_price_curve_stitches_runs_and_never_changes_a_committed_price(client: AppClient) -> None:
    """For each interval: the price of the latest run that finished before it began."""
    hour = timedelta(hours=1)
    now = clock.now().replace(minute=0, second=0, microsecond=0)  # the service's clock, not the machine's
    origin = now - 4 * hour  # the grid starts in the past: its first intervals have begun
    c = paper_community(client, forecasts=False, start=origin.isoformat(), horizon=6)
    for name in ("b1", "b2", "b3"):
        r = client.put(
            f"/communities/{c.id}/agents/{c.agents[name]}/forecast",
            json={"start": origin.isoformat(), "values": _supply(name, 40)},
            token=c.tokens[name],
        )
        assert r.status_code == 200, r.text
    # A clears 8 hours from the origin: the 5 that began before A finished (the 5th began at the
    # current hour) get no price from it
    a = client.post(
        "/clear?include=schedules", json={"community_id": c.id, "start": origin.isoformat(), "intervals": 8}
    ).json()
    # B clears from the origin + 6 h with other data: later, so it wins where it is not yet committed
    b1 = c.agents["b1"]
    r = client.put(
        f"/communities/{c.id}/agents/{b1}/forecast",
        json={"start": (origin + 6 * hour).isoformat(), "values": [2.0] * 8},
        token=c.tokens["b1"],
    )
    assert r.status_code == 200, r.text
    b = client.post(
        "/clear?include=schedules",
        json={"community_id": c.id, "start": (origin + 6 * hour).isoformat(), "intervals": 8},
    ).json()
    url = f"/communities/{c.id}/prices"
    params = {"from": origin.isoformat(), "to": (origin + 14 * hour).isoformat()}
    curve = client.get(url, params=params).json()
    assert curve["currency"] == "EUR" and curve["resolution"] == "PT1H" and len(curve["intervals"]) == 14
    got = [(p["price"], p["run_id"]) for p in curve["intervals"]]
    assert got[:5] == [(None, None)] * 5  # they had begun before any run finished
    assert got[5] == (a["prices"][5], a["id"])
    assert got[6:14] == [(b["prices"][k], b["id"]) for k in range(8)]
    assert got[6][0] != a["prices"][6]  # B's new data changed a price that was not committed yet
    # the same as CSV, and an agent may read it
    text = client.get(url, params={**params, "format": "csv"}, token=c.tokens["b2"]).text.splitlines()
    assert text[0] == (
        "start,end,price_EUR_per_kWh,run_id,local_start,"
        "price_threshold_EUR_per_kWh,import_price_EUR_per_kWh,export_price_EUR_per_kWh"
    )
    assert len(text) == 15
    # the price, its run, and the λ† it was cleared against (no grid connection: no π, ρ)
    assert text[7].split(",")[2:4] == [repr(b["prices"][0]), str(b["id"])]
    assert text[7].split(",")[5:] == [repr(b["price_threshold"]), "", ""]
    assert text[0 + 1].split(",")[5:] == ["", "", ""]  # no run priced it: nothing to say
    assert_problem(
        client.get(url, params={**params, "from": (origin + timedelta(minutes=5)).isoformat()}), 422, "off-grid"
    )


def test_operation_schedules_are_managed_by_the_admin_over_http(client: AppClient) -> None:
    c = paper_community(client)
    url = f"/communities/{c.id}/schedules"
    r = client.post(url, json={"kind": "rolling", "every": "PT1H", "lead": "PT5M", "window": "PT6H"})
    assert r.status_code == 201, r.text
    sid = r.json()["id"]
    assert r.json()["paused"] is False and r.json()["spec"]["every"] == "PT1H"
    assert [s["id"] for s in client.get(url).json()] == [sid]
    assert client.patch(f"{url}/{sid}", json={"paused": True}).json()["paused"] is True
    assert client.get(f"{url}/{sid}/slots").json() == []
    assert_problem(client.get(url, token=c.tokens["b1"]), 403, "forbidden")
    assert_problem(client.post(url, json={"kind": "rolling", "every": "PT1H"}), 422, "validation")
    assert_problem(client.post(url, json={"kind": "weekly"}), 422, "validation")
    assert client.delete(f"{url}/{sid}").status_code == 204
    assert_problem(client.get(f"{url}/{sid}/slots"), 404, "not-found")


def test_operation_hold_last_fills_a_gap_with_the_last_value_and_records_it(client: AppClient) -> None:
    c = _berlin(client, missing_data="hold_last")
    assert c["missing_data"] == "hold_last"
    agents = _agents(client, c)
    first4 = {n: _supply(n, 4) for n in agents}
    for name, (aid, token) in agents.items():
        r = client.put(
            f"/communities/{c['id']}/agents/{aid}/forecast",
            json={"start": BERLIN_DAY, "values": first4[name]},
            token=token,
        )
        assert r.status_code == 200, r.text
    run = client.post(
        "/clear?include=schedules", json={"community_id": c["id"], "start": BERLIN_DAY, "intervals": 8}
    ).json()
    assert run["status"] == "succeeded", run
    assert {a["name"]: a["filled_intervals"] for a in run["agents"]} == {n: [4, 5, 6, 7] for n in agents}
    held = {n: s + [s[-1]] * 4 for n, s in first4.items()}
    np.testing.assert_allclose(run["prices"], _expected(held), rtol=1e-9, atol=1e-12)
    snap = client.get(f"/clearings/{run['id']}/snapshot").json()
    assert all(a["forecast"]["filled"] == [4, 5, 6, 7] for a in snap["inputs"]["agents"])
    # nothing before the window to hold: still refused, naming the interval
    early = (UTC0 - 4 * Q).isoformat()
    problem = assert_problem(
        client.post("/clear?include=schedules", json={"community_id": c["id"], "start": early, "intervals": 4}),
        422,
        "missing-forecast",
    )
    assert {a["first_missing"] for a in problem["agents"]} == {"2026-10-24T21:00:00Z"}
    # the policy is a setting of the community: changed by PATCH, kept in the history
    r = client.patch(f"/communities/{c['id']}", json={"missing_data": "refuse"})
    assert r.status_code == 200 and r.json()["missing_data"] == "refuse"
    assert client.get(f"/communities/{c['id']}/history").json()[-1]["field"] == "missing_data"
    assert_problem(
        client.post("/clear?include=schedules", json={"community_id": c["id"], "start": BERLIN_DAY, "intervals": 8}),
        422,
        "missing-forecast",
    )


def test_operation_a_two_day_statement_sums_exactly_at_the_firm_prices(client: AppClient) -> None:
    """Rows are λ·e at the firm price, rounded once to the cent; totals are exactly their sums."""
    from decimal import ROUND_HALF_EVEN, Decimal

    day1 = datetime(2027, 6, 1, 22, 0, tzinfo=UTC)  # 2 June 2027, 00:00 in Berlin (summer)
    c = _berlin(client, start=day1.isoformat())
    agents = _agents(client, c)
    for name, (aid, token) in agents.items():
        r = client.put(
            f"/communities/{c['id']}/agents/{aid}/forecast",
            json={"start": day1.isoformat(), "values": _supply(name, 192)},
            token=token,
        )
        assert r.status_code == 200, r.text
    runs_ = [
        client.post(
            "/clear?include=schedules",
            json={"community_id": c["id"], "start": (day1 + d * 96 * Q).isoformat(), "intervals": 96},
        ).json()
        for d in range(2)
    ]
    assert all(r["status"] == "succeeded" for r in runs_)
    params = {"from": day1.isoformat(), "to": (day1 + 192 * Q).isoformat()}
    s = client.get(f"/communities/{c['id']}/statements", params=params).json()
    assert s["currency"] == "EUR" and s["unsettled_intervals"] == 0 and len(s["rows"]) == 3 * 192
    # independently: each interval's firm run is the one clearing its day (both finished before)
    cent = Decimal("0.01")
    expected: dict[str, Decimal] = {}
    for run in runs_:
        for a in run["agents"]:
            for k in range(96):
                amount = (Decimal(run["prices"][k]) * Decimal(a["trades"][k])).quantize(cent, ROUND_HALF_EVEN)
                expected[a["name"]] = expected.get(a["name"], Decimal(0)) + amount
    totals = {t["name"]: Decimal(t["payment"]) for t in s["totals"]}
    assert totals == expected
    for t in s["totals"]:  # the rows sum exactly to the totals
        assert sum(Decimal(r["payment"]) for r in s["rows"] if r["agent_id"] == t["agent_id"]) == Decimal(t["payment"])
    assert Decimal(s["community"]["payments"]) == sum(totals.values())
    assert Decimal(s["community"]["balance"]) == -sum(totals.values())  # no metering, no grid
    assert abs(Decimal(s["community"]["balance"])) <= cent * len(s["rows"])  # the trades balance: only rounding
    # an agent sees its own rows and total, and no community balance; CSV has the same rows
    b1, t1 = agents["b1"]
    own = client.get(f"/communities/{c['id']}/statements", params=params, token=t1).json()
    assert {r["agent_id"] for r in own["rows"]} == {b1} and own["community"] is None
    assert own["totals"] == [t for t in s["totals"] if t["agent_id"] == b1]
    text = client.get(f"/communities/{c['id']}/statements", params={**params, "format": "csv"}).text.splitlines()
    assert text[0] == (
        "start,end,line,agent_id,name,price_EUR_per_kWh,energy_kWh,amount_EUR,run_id,local_start,household"
    )
    assert len(text) == 1 + 3 * 192 and text[1].split(",")[7] == s["rows"][0]["payment"]


def test_operation_the_default_window_starts_at_the_next_interval_boundary_after_now(client: AppClient) -> None:
    from service import clock

    manual = clock.ManualClock(datetime(2026, 10, 24, 21, 52, 30, tzinfo=UTC))
    previous = clock.use(manual)
    try:
        body = {"name": "now", "horizon": 4, "price_threshold": 20.0, "resolution": "PT15M", "terminal": "stage"}
        c = client.post("/communities", json=body).json()
        assert c["start"] == "2026-10-24T22:00:00Z"  # the next quarter-hour after 21:52:30
        agents = _agents(client, c)
        for name, (aid, tok) in agents.items():  # a day of quarter-hours as series from 22:00
            r = client.put(
                f"/communities/{c['id']}/agents/{aid}/forecast",
                json={"start": "2026-10-24T22:00:00Z", "values": _supply(name), "unit": "kWh"},
                token=tok,
            )
            assert r.status_code == 200, r.text
        first = client.post("/clear?include=schedules", json={"community_id": c["id"]}).json()
        assert first["window"]["start"] == "2026-10-24T22:00:00Z"  # the grid's origin, still ahead
        manual.advance(timedelta(minutes=20))  # 22:12:30: the interval from 22:00 has begun
        later = client.post("/clear?include=schedules", json={"community_id": c["id"]}).json()
        assert later["window"]["start"] == "2026-10-24T22:15:00Z" and later["window"]["interval_count"] == 4
        manual.advance(timedelta(minutes=2, seconds=30))  # exactly 22:15: that interval begins now
        r = client.post("/clear?include=schedules", json={"community_id": c["id"]})
        assert r.json()["window"]["start"] == "2026-10-24T22:30:00Z"
        # the short form of a forecast covers the default window as it is now
        aid, tok = agents["b1"]
        f = client.put(f"/communities/{c['id']}/agents/{aid}/forecast", json={"supply_kwh": [1.0] * 4}, token=tok)
        assert f.json()["start"] == "2026-10-24T22:30:00Z"
    finally:
        clock.use(previous)


def test_operation_a_cap_is_computed_for_a_window_and_never_applied_to_another(client: AppClient) -> None:
    c = _berlin(client)
    agents = _agents(client, c)
    _day_uploads(client, c, agents)
    cid = c["id"]
    first, second = "2026-10-25T00:00:00+02:00", "2026-10-25T01:00:00+02:00"
    r = client.post(f"/admin/communities/{cid}/delta-max", json={"method": "bisection", "start": first})
    assert r.status_code == 200, r.text
    shaping = r.json()
    assert shaping["result"]["window_start"] == "2026-10-24T22:00:00Z" and shaping["result"]["window_intervals"] == 4
    cap = client.get(f"/communities/{cid}").json()["shaping_cap"]
    assert cap["window_start"] == "2026-10-24T22:00:00Z" and cap["delta_max"] == shaping["delta_max"]
    # the window it was computed for: applied as computed
    run = client.post("/clear?include=schedules", json={"community_id": cid, "start": first}).json()
    assert run["shaping_cap"]["recomputed"] is False
    assert run["shaping_cap"]["computed_for"]["start"] == "2026-10-24T22:00:00Z"
    assert run["shaping_cap"]["fingerprint"] == cap["fingerprint"]
    # another window: δ_max is recomputed for it before it applies, and the run says so
    other = client.post("/clear?include=schedules", json={"community_id": cid, "start": second}).json()
    assert other["status"] == "succeeded", other
    assert other["shaping_cap"]["recomputed"] is True
    assert other["shaping_cap"]["computed_for"]["start"] == "2026-10-24T23:00:00Z"
    assert other["shaping_cap"]["fingerprint"] != cap["fingerprint"]
    assert client.get(f"/communities/{cid}").json()["shaping_cap"]["window_start"] == "2026-10-24T23:00:00Z"
    # a δ_max window off the grid is refused like a clearing's
    bad = client.post(f"/admin/communities/{cid}/delta-max", json={"start": "2026-10-25T00:07:00+02:00"})
    assert assert_problem(bad, 422, "off-grid")["field"] == "start"


def test_operation_a_window_ends_in_its_cost_to_go_at_the_previous_runs_mean_price(client: AppClient) -> None:
    """``terminal: cost_to_go`` (issue 30): the first window has no run before it and ends in the
    cost-to-go at its own price, λ̄ = min(mean_t λ*_t(λ̄), λ†) (solver.window_price), stored in its
    snapshot (its replay solves the same market); the next ends in the cost-to-go at the time-mean
    of the prices delivered over the day before it (here the first run's two intervals before it
    begins), recorded in the run and in its snapshot.  A stage community clears the same inputs to
    other prices."""
    c = _berlin(client, terminal="cost_to_go")
    assert c["terminal"] == "cost_to_go"
    agents = _agents(client, c)
    supplies = _day_uploads(client, c, agents)
    first = client.post(
        "/clear?include=schedules", json={"community_id": c["id"], "start": BERLIN_DAY, "intervals": 8}
    ).json()
    own = first["terminal"]
    assert own == {"kind": "cost_to_go", "price": own["price"], "from_run": None, "source": "own_window"}
    assert own["price"] == pytest.approx(min(float(np.mean(first["prices"])), c["price_threshold"]), rel=1e-5)
    assert client.get(f"/clearings/{first['id']}/replay").json()["same"] is True
    stored = client.get(f"/clearings/{first['id']}/snapshot").json()["inputs"]["community"]
    assert (stored["terminal_price"], stored["terminal_source"]) == (own["price"], "own_window")
    t2 = UTC0 + 2 * Q
    second = client.post(
        "/clear?include=schedules", json={"community_id": c["id"], "start": t2.isoformat(), "intervals": 8}
    ).json()
    lam_bar = float(np.mean(first["prices"][:2]))  # the day before t2: the first run delivered two intervals of it
    assert second["terminal"] == {
        "kind": "cost_to_go",
        "price": pytest.approx(lam_bar, rel=1e-12),
        "from_run": first["id"],
        "source": "previous_run",
    }
    replay = client.get(f"/clearings/{second['id']}/replay").json()
    assert replay["same"] is True
    x0 = {a["name"]: a["states"][0] for a in second["agents"]}
    agents_json = [{**paper_agent(n), "supply": s[2:10], "x0": x0[n]} for n, s in supplies.items()]
    market = solver.market_from_dict({"horizon": 8, "agents": agents_json, "terminal_price": lam_bar})
    np.testing.assert_allclose(second["prices"], solver.clear(market).prices, rtol=1e-9, atol=1e-12)
    stage = solver.clear(market.with_terminal_price(None)).prices
    assert not np.allclose(second["prices"], stage, rtol=1e-6)
    r = client.patch(f"/communities/{c['id']}", json={"terminal": "stage"})
    assert r.status_code == 200 and r.json()["terminal"] == "stage"
    assert_problem(client.patch(f"/communities/{c['id']}", json={"terminal": "forever"}), 422, "validation")


def test_operation_a_windows_end_is_priced_at_the_local_day_delivered_before_it_across_dst(client: AppClient) -> None:
    """λ̄ is the time-mean of the prices delivered over the local day before the window, each
    interval's from the latest run that delivers it: after the October change's 25-hour day, all 100
    of its quarter-hours; an hour later, 96 of them and the next run's first four."""
    c = _berlin(client, terminal="cost_to_go")
    agents = _agents(client, c)
    for name, (aid, token) in agents.items():
        body = {"start": BERLIN_DAY, "values": _supply(name, 2 * N_DAY), "unit": "kWh"}
        assert client.put(f"/communities/{c['id']}/agents/{aid}/forecast", json=body, token=token).status_code == 200
    day = client.post("/clear", json={"community_id": c["id"], "start": BERLIN_DAY, "end": NEXT_DAY}).json()
    assert day["status"] == "succeeded" and len(day["prices"]) == N_DAY
    after = client.post("/clear", json={"community_id": c["id"], "start": NEXT_DAY, "intervals": 8}).json()
    assert after["terminal"]["source"] == "previous_run" and after["terminal"]["from_run"] == day["id"]
    assert after["terminal"]["price"] == pytest.approx(float(np.mean(day["prices"])), rel=1e-12)
    hour_on = (datetime.fromisoformat(NEXT_DAY) + timedelta(hours=1)).isoformat()
    later = client.post("/clear", json={"community_id": c["id"], "start": hour_on, "intervals": 8}).json()
    delivered = day["prices"][4:] + after["prices"][:4]  # 01:00 (+02:00) on the 25th to 01:00 (+01:00) on the 26th
    assert later["terminal"]["from_run"] == after["id"]
    assert later["terminal"]["price"] == pytest.approx(float(np.mean(delivered)), rel=1e-12)


def test_operation_uploads_at_another_resolution_are_put_on_the_grid_by_their_declared_rule(
    client: AppClient,
) -> None:
    """Issue 35: an hourly PV forecast into a PT15M community is split (kWh: a quarter each) or held
    (kW: the same average power each quarter-hour), a CSV's rows say their own interval, a PT5M
    metered series is summed in threes; each upload records its conversion, and the window clears
    on the converted values as on the same energies uploaded at PT15M."""
    c = _berlin(client)
    agents = _agents(client, c)
    cid = c["id"]
    hourly = {n: [round(0.4 + 0.3 * k + 0.1 * j, 3) for k in range(2)] for j, n in enumerate(agents)}
    (a1, t1), (a2, t2), (a3, t3) = agents["b1"], agents["b2"], agents["b3"]
    split = client.put(
        f"/communities/{cid}/agents/{a1}/forecast",
        json={"start": BERLIN_DAY, "resolution": "PT1H", "values": hourly["b1"], "unit": "kWh"},
        token=t1,
    )
    assert split.status_code == 200, split.text
    assert split.json()["resolution"] == "PT15M" and split.json()["end"] == (UTC0 + 8 * Q).isoformat().replace(
        "+00:00", "Z"
    )
    assert split.json()["converted_from"] == {"resolution": "PT1H", "values": 2, "rule": "split"}
    np.testing.assert_allclose(split.json()["supply_kwh"], [v / 4 for v in hourly["b1"] for _ in range(4)])
    rows = ["start,kW"] + [f"{(UTC0 + k * 4 * Q).isoformat()},{v}" for k, v in enumerate(hourly["b2"])]
    held = client.put(
        f"/communities/{cid}/agents/{a2}/forecast",
        content=("\n".join(rows) + "\n").encode(),
        headers={"Content-Type": "text/csv"},
        token=t2,
    )
    assert held.status_code == 200, held.text
    assert held.json()["converted_from"] == {"resolution": "PT1H", "values": 2, "rule": "hold"}
    # v kW held for a quarter-hour is v/4 kWh: the same energy as the hourly v kWh split
    np.testing.assert_allclose(held.json()["supply_kwh"], [v / 4 for v in hourly["b2"] for _ in range(4)])
    same = [v / 4 for v in hourly["b3"] for _ in range(4)]
    plain = client.put(f"/communities/{cid}/agents/{a3}/forecast", json={"start": BERLIN_DAY, "values": same}, token=t3)
    assert plain.status_code == 200 and plain.json()["converted_from"] is None
    run = client.post("/clear", json={"community_id": cid, "start": BERLIN_DAY, "intervals": 8}).json()
    assert run["status"] == "succeeded", run
    expected = {n: [v / 4 for v in hourly[n] for _ in range(4)] for n in agents}
    np.testing.assert_allclose(run["prices"], _expected(expected), rtol=1e-9, atol=1e-12)
    # the October change: 25 hourly values from local midnight are the day's 100 quarter-hours, the
    # repeated hour's included, and end at the next local midnight
    day = client.put(
        f"/communities/{cid}/agents/{a3}/forecast",
        json={"start": BERLIN_DAY, "resolution": "PT1H", "values": [0.4] * 25},
        token=t3,
    )
    assert day.status_code == 200, day.text
    assert len(day.json()["supply_kwh"]) == N_DAY and day.json()["supply_kwh"] == pytest.approx([0.1] * N_DAY)
    assert datetime.fromisoformat(day.json()["end"].replace("Z", "+00:00")) == datetime.fromisoformat(NEXT_DAY)
    # a metered series at PT5M, in Wh: three values summed per quarter-hour
    now = datetime.now(UTC)
    start = now.replace(minute=0, second=0, microsecond=0) - timedelta(hours=2)
    fine = [10.0 * (k + 1) for k in range(12)]
    metered = client.put(
        f"/communities/{cid}/agents/{a1}/metered",
        json={"start": start.isoformat(), "resolution": "PT5M", "values": fine, "unit": "Wh"},
        token=t1,
    )
    assert metered.status_code == 200, metered.text
    assert metered.json()["converted_from"] == {"resolution": "PT5M", "values": 12, "rule": "sum"}
    np.testing.assert_allclose(metered.json()["metered_kwh"], [sum(fine[i : i + 3]) / 1000 for i in range(0, 12, 3)])


def test_operation_a_base_load_is_taken_from_the_agents_pv_in_every_window_it_covers(client: AppClient) -> None:
    """Issue 34: an agent's base load (here hourly, split into quarter-hours) is subtracted from its
    PV, a_i(t) = PV_i(t) − base_i(t), so the window clears as the same market with that net supply;
    the snapshot records both. Once uploaded, a window it does not cover is refused naming it, and a
    negative base load is refused."""
    c = _berlin(client)
    agents = _agents(client, c)
    supplies = _day_uploads(client, c, agents)
    cid, (a1, t1) = c["id"], agents["b1"]
    hourly = [0.2, 0.1]
    r = client.put(
        f"/communities/{cid}/agents/{a1}/base-load",
        json={"start": BERLIN_DAY, "resolution": "PT1H", "values": hourly},
        token=t1,
    )
    assert r.status_code == 200, r.text
    base = [v / 4 for v in hourly for _ in range(4)]
    assert r.json()["base_load_kwh"] == pytest.approx(base) and r.json()["converted_from"]["rule"] == "split"
    assert [u["version"] for u in client.get(f"/communities/{cid}/agents/{a1}/base-load", token=t1).json()] == [
        r.json()["version"]
    ]
    run = client.post("/clear", json={"community_id": cid, "start": BERLIN_DAY, "intervals": 8}).json()
    assert run["status"] == "succeeded", run
    net = {n: s[:8] for n, s in supplies.items()}
    net["b1"] = [s - b for s, b in zip(supplies["b1"][:8], base, strict=True)]
    np.testing.assert_allclose(run["prices"], _expected(net), rtol=1e-9, atol=1e-12)
    used = client.get(f"/clearings/{run['id']}/snapshot").json()["inputs"]["agents"]
    assert used[0]["forecast"]["base_load_kwh"] == pytest.approx(base)
    assert used[0]["forecast"]["supply_kwh"] == pytest.approx(net["b1"])
    assert "base_load_kwh" not in used[1]["forecast"]  # b2 has none: its snapshot entry is as before
    later = client.post("/clear", json={"community_id": cid, "start": (UTC0 + 8 * Q).isoformat(), "intervals": 4})
    problem = assert_problem(later, 422, "missing-forecast")
    assert "base_load_kwh" in problem["detail"] and problem["agents"][0]["name"] == "b1"
    negative = client.put(
        f"/communities/{cid}/agents/{a1}/base-load", json={"start": BERLIN_DAY, "values": [0.1, -0.1]}, token=t1
    )
    assert assert_problem(negative, 422, "validation")["field"] == "values[1]"
