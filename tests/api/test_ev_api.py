"""An EV over HTTP (docs/devices.md, docs/service.md "An EV"): registered with its charger, its
charging sessions uploaded as times, each window's matrices one state of charge per session, the
car charging only while plugged in and reaching each target by its departure (checked here from
the sessions, not by the service), and a session under way carried from one window to the next."""

from __future__ import annotations

import json
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from service import clock
from service.bridge import Snapshot

from .support import (
    ROOT,
    AppClient,
    Community,
    assert_problem,
    assert_run_certifies,
    create_community,
    rendered_figures,
    row_counts,
)

MICROGRID = json.loads((ROOT / "examples" / "microgrid.json").read_text(encoding="utf-8"))
EV = {"capacity_kwh": 60.0, "max_charge_kw": 7.4, "charge_efficiency": 0.9}
DAY = "2026-07-01T00:00:00Z"
#: plugged in the evening before the window until 07:00 (20 → 40 kWh), and again from 18:00 until
#: 06:00 the next day (25 → 45 kWh), UTC
SESSIONS = [
    {
        "arrival": "2026-06-30T20:00:00Z",
        "departure": "2026-07-01T07:00:00Z",
        "soc_at_arrival_kwh": 20.0,
        "target_soc_kwh": 40.0,
    },
    {
        "arrival": "2026-07-01T20:00:00+02:00",
        "departure": "2026-07-02T06:00:00Z",
        "soc_at_arrival_kwh": 25.0,
        "target_soc_kwh": 45.0,
    },
]


def _garage(client: AppClient) -> tuple[Community, int, str]:
    """Three days, hourly: an EV and a supplier of 12 kWh per hour."""
    c = create_community(client, "garage", horizon=24, price_threshold=5.0, start=DAY)
    r = client.post(f"/communities/{c.id}/agents", json={"name": "ev", "ev": EV}, token=c.enrollment_key)
    assert r.status_code == 201, r.text
    body = r.json()
    assert body["ev"]["capacity_kwh"] == 60.0 and body["battery"] is None and body["heat_pump"] is None
    assert body["A"] == [[1.0]] and body["B"] == [[0.9]] and body["x0"] == [0.0]  # the car away
    supplier = {k: MICROGRID["agents"][-1][k] for k in ("A", "B", "H", "R", "x0", "q")}
    r = client.post(f"/communities/{c.id}/agents", json={"name": "supplier", **supplier}, token=c.enrollment_key)
    assert r.status_code == 201, r.text
    series = {"start": DAY, "values": [12.0] * 72}
    put = client.put(f"/communities/{c.id}/agents/{r.json()['id']}/forecast", json=series, token=r.json()["token"])
    assert put.status_code == 200, put.text
    return c, int(body["id"]), str(body["token"])


def _ev(run: dict[str, Any]) -> dict[str, Any]:
    agent: dict[str, Any] = next(a for a in run["agents"] if a["name"] == "ev")
    return agent


def test_an_ev_charges_only_while_plugged_in_and_reaches_each_target_by_its_departure(client: AppClient) -> None:
    c, aid, token = _garage(client)
    r = client.put(f"/communities/{c.id}/agents/{aid}/sessions", json={"sessions": SESSIONS}, token=token)
    assert r.status_code == 200, r.text
    stored = r.json()
    assert [s["arrival"] for s in stored["sessions"]] == ["2026-06-30T20:00:00Z", "2026-07-01T18:00:00Z"]
    assert stored["replaced"] == 0

    r = client.post("/clear?include=schedules", json={"community_id": c.id, "start": DAY})
    assert r.status_code == 200, r.text
    run = r.json()
    assert run["status"] == "succeeded", run
    assert run["solver"]["engine"] == "interior" and run["certificate"]["certified"]
    ev = _ev(run)
    u, x = np.array(ev["inputs"]), np.array(ev["states"])
    assert u.shape == (24, 2) and x.shape == (25, 2)  # one input and one state of charge per session
    plugged = np.zeros((24, 2), dtype=bool)
    plugged[0:7, 0] = True  # until 07:00
    plugged[18:24, 1] = True  # from 18:00, past the window's end
    assert np.all(np.abs(u[~plugged]) <= 1e-7) and np.all(u >= -1e-7) and np.all(u <= 7.4 + 1e-7)
    np.testing.assert_allclose(np.diff(x, axis=0), 0.9 * u, atol=1e-9)
    np.testing.assert_allclose(x[0], [20.0, 25.0])
    assert x[7, 0] >= 40.0 - 1e-6  # the first session's target at its departure, 07:00
    assert np.all(x <= 60.0 + 1e-7)
    np.testing.assert_allclose(ev["resource_use"], u.sum(axis=1), atol=1e-9)  # the charger's kWh
    first, evening = ev["sessions"]  # each session met or missed, as a coordinator reads the run
    assert first["column"] == 0 and first["met"] is True and first["soc_at_departure_kwh"] == pytest.approx(x[7, 0])
    assert evening["departure"] == "2026-07-02T06:00:00Z" and evening["met"] is None  # after the window
    assert "sessions" not in next(a for a in run["agents"] if a["name"] == "supplier")
    snapshot = assert_run_certifies(client, run)
    mine = next(a for a in snapshot.inputs.agents if a.name == "ev")
    assert mine.x0_source == "session" and mine.x0 == [20.0, 25.0]
    assert mine.device is not None
    assert [(s["arrival"], s["departure"]) for s in mine.device["sessions"]] == [(-4, 7), (18, 30)]
    # it pays for what it draws, at the interval's price (kWh drawn > 0: its trade is −resource use)
    paid = sum(float(p) for p in ev["payments"])
    assert paid == pytest.approx(-float(np.dot(run["prices"], u.sum(axis=1))), abs=0.01 * 24)

    # the next day's window: the evening session is under way at its start and carries on from the
    # state of charge the first run predicted there; it must hold 45 kWh by 06:00
    second = client.post("/clear?include=schedules", json={"community_id": c.id, "start": "2026-07-02T00:00:00Z"})
    assert second.status_code == 200, second.text
    frozen = Snapshot.model_validate(client.get(f"/clearings/{second.json()['id']}/snapshot").json())
    carried = next(a for a in frozen.inputs.agents if a.name == "ev")
    assert carried.x0_source == "previous_run" and carried.x0_from == str(run["id"])
    assert carried.x0 == pytest.approx([x[24, 1]], abs=1e-9)
    x2 = np.array(_ev(second.json())["states"])
    assert x2.shape == (25, 1) and x2[6, 0] >= 45.0 - 1e-6
    assert np.all(np.abs(np.array(_ev(second.json())["inputs"])[6:]) <= 1e-7)  # gone from 06:00

    # a state of charge measured at 03:00 starts a window at 04:00, carried along the second run's charge
    measured = client.put(
        f"/communities/{c.id}/agents/{aid}/state", json={"at": "2026-07-02T03:00:00Z", "soc_kwh": 30.0}, token=token
    )
    assert measured.status_code == 200, measured.text
    third = client.post("/clear?include=schedules", json={"community_id": c.id, "start": "2026-07-02T04:00:00Z"})
    assert third.status_code == 200, third.text
    frozen = Snapshot.model_validate(client.get(f"/clearings/{third.json()['id']}/snapshot").json())
    latest = next(a for a in frozen.inputs.agents if a.name == "ev")
    charged = 0.9 * float(np.array(_ev(second.json())["inputs"])[3, 0])
    assert latest.x0_source == "measurement_predicted" and latest.x0 == pytest.approx([30.0 + charged], abs=1e-9)
    # 45 kWh by 06:00 is now out of reach: the car charges at full power to what it can reach
    assert latest.device is not None and latest.device["sessions"][0]["target_requested_kwh"] == 45.0
    u3 = np.array(_ev(third.json())["inputs"])[:, 0]
    np.testing.assert_allclose(u3[:2], 7.4, atol=2e-3)  # 1 Wh short of full
    (missed,) = _ev(third.json())["sessions"]
    assert missed["met"] is False and missed["target_requested_kwh"] == 45.0
    assert missed["soc_at_departure_kwh"] == pytest.approx(missed["target_soc_kwh"], abs=1e-6)
    assert third.json()["certificate"]["certified"]


def test_ev_sessions_are_replaced_by_span_and_a_cancelled_one_does_not_charge(client: AppClient) -> None:
    c, aid, token = _garage(client)
    first = client.put(f"/communities/{c.id}/agents/{aid}/sessions", json={"sessions": SESSIONS}, token=token)
    assert first.status_code == 200, first.text
    later = {**SESSIONS[1], "arrival": "2026-07-01T19:00:00Z", "target_soc_kwh": 50.0}
    r = client.put(f"/communities/{c.id}/agents/{aid}/sessions", json={"sessions": [later]}, token=token)
    assert r.status_code == 200 and r.json()["replaced"] == 1, r.text
    r = client.put(
        f"/communities/{c.id}/agents/{aid}/sessions",
        json={"from": "2026-06-30T00:00:00Z", "to": "2026-07-01T12:00:00Z", "sessions": []},
        token=token,
    )
    assert r.status_code == 200 and r.json()["replaced"] == 1 and r.json()["sessions"] == [], r.text
    r = client.post("/clear?include=schedules", json={"community_id": c.id, "start": DAY})
    assert r.status_code == 200, r.text
    ev = _ev(r.json())
    u = np.array(ev["inputs"])
    assert u.shape == (24, 1) and np.all(np.abs(u[:19]) <= 1e-7)  # only the new evening session charges
    frozen = Snapshot.model_validate(client.get(f"/clearings/{r.json()['id']}/snapshot").json())
    mine = next(a for a in frozen.inputs.agents if a.name == "ev")
    assert mine.device is not None and [s["target_soc_kwh"] for s in mine.device["sessions"]] == [50.0]
    assert client.get(f"/communities/{c.id}/agents/{aid}/sessions", token=token).json()["sessions"] == []  # all over
    # as recorded before the replacements, the same window has both first sessions
    as_of = first.json()["sessions"][1]["recorded_at"]
    r = client.post("/clear", json={"community_id": c.id, "start": DAY, "as_of": as_of})
    assert r.status_code == 200, r.text
    frozen = Snapshot.model_validate(client.get(f"/clearings/{r.json()['id']}/snapshot").json())
    mine = next(a for a in frozen.inputs.agents if a.name == "ev")
    assert mine.device is not None and [s["target_soc_kwh"] for s in mine.device["sessions"]] == [40.0, 45.0]


def test_ev_sessions_refuse_what_one_car_cannot_do(client: AppClient, db_path: Path) -> None:
    c, aid, token = _garage(client)
    before = row_counts(db_path)
    url = f"/communities/{c.id}/agents/{aid}/sessions"
    overlapping = [SESSIONS[0], {**SESSIONS[0], "arrival": "2026-07-01T06:00:00Z", "departure": "2026-07-01T09:00:00Z"}]
    r = client.put(url, json={"sessions": overlapping}, token=token)
    assert_problem(r, 422, "validation")
    assert r.json()["field"] == "sessions[1].arrival" and r.json()["rule"] == "overlap"
    # 3 whole hours at 7.4 kW × 0.9 add 19.98 kWh: 20 → 40 is out of reach
    short = {**SESSIONS[0], "arrival": "2026-07-01T00:30:00Z", "departure": "2026-07-01T04:00:00Z"}
    r = client.put(url, json={"sessions": [short]}, token=token)
    assert_problem(r, 422, "validation")
    assert r.json()["field"] == "sessions[0].target_soc_kwh" and r.json()["rule"] == "unreachable"
    assert "39.98" in r.json()["detail"]
    backwards = {**SESSIONS[0], "departure": "2026-06-30T19:00:00Z"}
    r = client.put(url, json={"sessions": [backwards]}, token=token)
    assert r.status_code == 422 and r.json()["field"] == "sessions[0].departure"
    too_full = {**SESSIONS[0], "target_soc_kwh": 61.0}
    r = client.put(url, json={"sessions": [too_full]}, token=token)
    assert r.status_code == 422 and r.json()["field"] == "sessions[0].target_soc_kwh"
    r = client.put(url, json={"sessions": []}, token=token)
    assert r.status_code == 422 and r.json()["field"] == "from"
    r = client.put(url, json={"to": "2026-07-01T00:00:00Z", "sessions": SESSIONS}, token=token)
    assert r.status_code == 422 and r.json()["rule"] == "range"
    agents = client.get(f"/communities/{c.id}/agents").json()
    other = next(a for a in agents if a["name"] == "supplier")
    r = client.put(f"/communities/{c.id}/agents/{other['id']}/sessions", json={"sessions": SESSIONS})
    assert r.status_code == 422 and r.json()["field"] == "agent"
    r = client.put(f"/communities/{c.id}/agents/{other['id']}/state", json={"at": DAY, "soc_kwh": 3.0})
    assert r.status_code == 422 and r.json()["field"] == "soc_kwh"
    r = client.put(f"/communities/{c.id}/agents/{aid}/state", json={"at": DAY, "soc_kwh": 61.0}, token=token)
    assert r.status_code == 422 and r.json()["rule"] == "range"
    assert row_counts(db_path) == before
    r = client.patch(f"/communities/{c.id}/agents/{aid}", json={"A": [[0.5]]}, token=token)
    assert r.status_code == 422 and "an EV" in r.json()["detail"]


def test_the_dashboard_says_what_each_agent_is_and_an_evs_next_session(client: AppClient) -> None:
    c, aid, token = _garage(client)
    assert client.put(f"/communities/{c.id}/agents/{aid}/sessions", json={"sessions": SESSIONS}, token=token).is_success
    noon = clock.ManualClock(datetime(2026, 7, 1, 12, 0, tzinfo=UTC))  # the morning session is over
    previous = clock.use(noon)
    try:
        data = client.get(f"/communities/{c.id}/dashboard/data").json()
    finally:
        clock.use(previous)
    kinds = {a["name"]: a["kind"] for a in data["agents"]}
    assert kinds == {"ev": "ev", "supplier": "matrices"}
    ev = next(a for a in data["agents"] if a["name"] == "ev")
    assert [s["arrival"] for s in ev["sessions"]] == ["2026-07-01T18:00:00Z"]
    assert next(a for a in data["agents"] if a["name"] == "supplier")["sessions"] is None


def test_the_schedule_plot_draws_the_cars_state_of_charge_while_plugged_in(
    client: AppClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The run's schedule.svg has a state-of-charge panel: the car's line is its session's column of
    x(t) while that session is plugged in (arrival ≤ edge ≤ departure) and a gap while it is away."""
    seen = rendered_figures(monkeypatch)
    c, aid, token = _garage(client)
    assert client.put(f"/communities/{c.id}/agents/{aid}/sessions", json={"sessions": SESSIONS}, token=token)
    run = client.post("/clear?include=schedules", json={"community_id": c.id, "start": DAY}).json()
    x = np.array(_ev(run)["states"])
    r = client.get(f"/clearings/{run['id']}/schedule.svg")
    assert r.status_code == 200, r.text
    (fig,) = seen
    assert len(fig.axes) == 3 and fig.axes[2].get_ylabel() == "state of charge xᵢ(t) (kWh)"
    lines = {ln.get_gid(): ln for ln in fig.axes[2].get_lines()}
    assert set(lines) == {"soc:ev"}  # the supplier stores nothing
    soc = np.asarray(lines["soc:ev"].get_ydata(), dtype=float)
    assert soc.shape == (25,)
    np.testing.assert_allclose(soc[:8], x[:8, 0])  # 00:00 … 07:00, the first session's departure
    assert np.all(np.isnan(soc[8:18]))  # away from 07:00 to 18:00
    np.testing.assert_allclose(soc[18:], x[18:, 1])  # from 18:00 UTC, the evening's session
    assert b"state of charge" in r.content
