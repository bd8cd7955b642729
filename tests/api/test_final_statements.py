"""Statements become final (issue 30): a local day's lines are stored once its meter window closed
(``settle_after`` after the day ended) and never recomputed — a building deleted, a new rule or a
late meter changes nothing of a final day; meters missing then are an alert (real app, real
worker, real solver, a fresh SQLite file per test, a manual clock)."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta
from typing import Any

import service.clock as clock

from . import clocked
from .clocked import T0, H
from .clocked import cleared as _clear
from .support import AppClient, assert_problem, paper_community

now, client = clocked.now, clocked.client  # the shared clocked fixtures

DAY_END = datetime(2027, 3, 2, 0, 0, tzinfo=UTC)  # the run's window lies in 1 March (UTC)


def _statement(client: AppClient, cid: int, token: str | None = None) -> dict[str, Any]:
    span = {"from": T0.isoformat(), "to": (T0 + 6 * H).isoformat()}
    r = client.get(f"/communities/{cid}/statements", params=span, **({"token": token} if token else {}))
    assert r.status_code == 200, r.text
    body: dict[str, Any] = r.json()
    return body


def test_a_final_day_is_stored_and_nothing_changes_it_after(client: AppClient, now: clock.ManualClock) -> None:
    c = paper_community(client, start=T0.isoformat(), settle_after="PT24H")
    assert client.get(f"/communities/{c.id}").json()["settle_after"] == "PT24H"
    _clear(client, c.id)  # 08:00 – 14:00 on 1 March, firm
    now.current = T0 + 7 * H  # every interval has ended
    b1 = c.agents["b1"]
    meters = {"start": T0.isoformat(), "values": [0.5, 0.4, 0.1, 0.0]}  # four of the six hours
    r = client.put(f"/communities/{c.id}/agents/{b1}/metered", json=meters, token=c.tokens["b1"])
    assert r.status_code == 200, r.text
    live = _statement(client, c.id)
    assert (live["final_intervals"], live["final_until"]) == (0, "2027-02-28T00:00:00Z")
    assert live["unmetered"] == 2 + 6 + 6  # b1's last two hours, b2's and b3's six
    # before it is final, a day follows the rules as they are now
    patched = client.patch(f"/communities/{c.id}", json={"imbalance_price": {"shortfall": 5.0, "surplus": 5.0}})
    assert patched.status_code == 200, patched.text
    assert [b["amount"] for b in _statement(client, c.id)["imbalance"]] != [b["amount"] for b in live["imbalance"]]
    assert client.patch(f"/communities/{c.id}", json={"imbalance_price": None}).status_code == 200
    assert _statement(client, c.id)["imbalance"] == live["imbalance"]
    # a minute before the meter window closes nothing is final; at its close the day is
    now.current = DAY_END + timedelta(hours=24) - timedelta(minutes=1)
    assert _statement(client, c.id)["final_intervals"] == 0
    now.current = DAY_END + timedelta(hours=24)
    final = _statement(client, c.id)
    assert (final["final_intervals"], final["final_until"]) == (6, "2027-03-02T00:00:00Z")
    assert {k: final[k] for k in ("rows", "imbalance", "totals", "community")} == {
        k: live[k] for k in ("rows", "imbalance", "totals", "community")
    }
    (alert,) = client.get(f"/communities/{c.id}/alerts", params={"kind": "meters_missing"}).json()
    assert alert["at"] == "2027-03-01T00:00:00Z" and alert["data"]["day"] == "2027-03-01"
    assert alert["data"]["agents"] == [{"agent_id": b1, "name": "b1", "intervals": 2}]  # b2, b3 never meter
    # nothing changes a final day: a late meter is refused, new rules and a deleted building are not seen
    late = {"start": (T0 + 4 * H).isoformat(), "values": [0.2, 0.2]}
    got = assert_problem(
        client.put(f"/communities/{c.id}/agents/{b1}/metered", json=late, token=c.tokens["b1"]), 409, "conflict"
    )
    assert got["rule"] == "meter-window-closed"
    rules = {"imbalance_price": {"shortfall": 5.0, "surplus": 5.0}, "surplus": "return_equally"}
    assert client.patch(f"/communities/{c.id}", json=rules).status_code == 200
    r = client.delete(f"/communities/{c.id}/agents/{b1}", token=c.tokens["b1"])
    assert r.status_code == 204, r.text
    again = _statement(client, c.id)
    assert again == final
    assert len(client.get(f"/communities/{c.id}/alerts", params={"kind": "meters_missing"}).json()) == 1
    # a member still reads its own lines of the final day, and only them
    own = _statement(client, c.id, c.tokens["b2"])
    assert {r["name"] for r in own["rows"]} == {"b2"} and [t["name"] for t in own["totals"]] == ["b2"]
    assert own["rows"] == [r for r in final["rows"] if r["name"] == "b2"] and own["community"] is None


def test_settle_after_is_checked(client: AppClient) -> None:
    c = paper_community(client, start=T0.isoformat())
    assert client.get(f"/communities/{c.id}").json()["settle_after"] == "PT48H"
    for bad in ("P2D", "PT0M", "PT2161H", "soon"):
        body = assert_problem(client.patch(f"/communities/{c.id}", json={"settle_after": bad}), 422, "validation")
        assert "settle_after" in body["detail"], body


def test_a_delivery_that_has_begun_is_not_cleared_again(client: AppClient, now: clock.ManualClock) -> None:
    """A committed price is never re-cleared: 409 once a firm run's interval has begun; the next
    intervals, or an admin's rebuild ``as_of``, still clear."""
    c = paper_community(client, start=T0.isoformat())
    first = _clear(client, c.id, start=T0.isoformat())
    now.current = T0 + H + timedelta(minutes=30)  # the run's second interval is under way
    got = assert_problem(client.post("/clear", json={"community_id": c.id, "start": T0.isoformat()}), 409, "conflict")
    assert (got["rule"], got["run_id"], got["interval"]) == ("delivery-begun", first["id"], "2027-03-01T08:00:00Z")
    assert f"GET /clearings/{first['id']}/replay" in got["detail"]
    later = _clear(client, c.id, start=(T0 + 2 * H).isoformat(), intervals=4)
    assert later["window"]["start"] == "2027-03-01T10:00:00Z"
    rebuilt = _clear(client, c.id, start=T0.isoformat(), as_of=(T0 - H).isoformat())
    assert rebuilt["prices"] == first["prices"]  # the data as it was: the same clearing


def test_an_archived_community_keeps_its_data_and_does_nothing_new(client: AppClient, now: clock.ManualClock) -> None:
    c = paper_community(client, start=T0.isoformat())
    run = _clear(client, c.id)
    schedule = {"kind": "rolling", "every": "PT1H", "lead": "PT5M", "window": "PT6H"}
    sid = client.post(f"/communities/{c.id}/schedules", json=schedule).json()["id"]
    r = client.post(f"/communities/{c.id}/archive")
    assert r.status_code == 200, r.text
    assert r.json()["archived_at"] == (T0 - 2 * H).isoformat().replace("+00:00", "Z")
    # its tokens are revoked: the enrollment key and the agents' tokens open nothing
    b1 = c.agents["b1"]
    assert_problem(client.get(f"/communities/{c.id}/agents/{b1}", token=c.tokens["b1"]), 401, "unauthorized")
    join = {"name": "late", "A": [[1.0]], "B": [[1.0]], "H": [[1.0]], "R": [[1.0]], "x0": [0.0], "q": 0.01}
    assert_problem(client.post(f"/communities/{c.id}/agents", json=join, token=c.enrollment_key), 401, "unauthorized")
    # nothing new happens: no clearing, change, join or schedule; its schedules are stopped
    for r in (
        client.post("/clear", json={"community_id": c.id}),
        client.post(f"/admin/communities/{c.id}/delta-max", json={}),
        client.patch(f"/communities/{c.id}", json={"price_threshold": 30.0}),
        client.post(f"/communities/{c.id}/agents", json=join),
        client.post(f"/communities/{c.id}/schedules", json=schedule),
        client.patch(f"/communities/{c.id}/schedules/{sid}", json={"paused": False}),
        client.post(f"/communities/{c.id}/archive"),
    ):
        assert assert_problem(r, 409, "conflict")["rule"] == "archived"
    assert [s["paused"] for s in client.get(f"/communities/{c.id}/schedules").json()] == [True]
    # its data is kept and read as before
    assert client.get(f"/clearings/{run['id']}").json()["prices"] == run["prices"]
    assert (
        client.get(
            f"/communities/{c.id}/statements", params={"from": T0.isoformat(), "to": (T0 + 6 * H).isoformat()}
        ).status_code
        == 200
    )
    history = client.get(f"/communities/{c.id}/history").json()
    assert [h["field"] for h in history] == ["archived_at"]
