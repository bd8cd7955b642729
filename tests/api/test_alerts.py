"""Alerts (issue 30): a promise not kept is said when it happens, with its cause — a price above λ†,
a stale state, a failed run — listed by kind, time and acknowledgement, acknowledged by the admin
(real app, worker and solver; a fresh SQLite file per test)."""

from __future__ import annotations

from datetime import datetime, timedelta
from typing import Any

from .support import AppClient, assert_problem
from .test_affordability import _short_microgrid


def _alerts(client: AppClient, cid: int, **params: Any) -> list[dict[str, Any]]:
    r = client.get(f"/communities/{cid}/alerts", params=params)
    assert r.status_code == 200, r.text
    out: list[dict[str, Any]] = r.json()
    return out


def test_alerts_a_price_above_the_threshold_is_an_alert_per_cause_with_its_intervals(client: AppClient) -> None:
    c = _short_microgrid(client, price_threshold=0.01)
    assert _alerts(client, c.id) == []
    run = client.post("/clear", json={"community_id": c.id}).json()
    assert run["status"] == "succeeded" and run["over_threshold"]
    said = _alerts(client, c.id, kind="price_above_threshold")
    by_cause: dict[str, list[dict[str, Any]]] = {}
    for o in run["over_threshold"]:
        by_cause.setdefault(o["cause"], []).append({"t": o["t"], "start": o["start"], "price": o["price"]})
    assert {a["data"]["cause"]: a["data"]["intervals"] for a in said} == by_cause
    for a in said:
        assert a["run_id"] == run["id"] and a["at"] == a["data"]["intervals"][0]["start"]
        assert a["data"]["price_threshold"] == 0.01 and "above λ† = 0.01" in a["detail"]
        assert a["acknowledged_at"] is None
    # filtered by time: only the alerts whose first interval is at or after `since`
    last = max(a["at"] for a in said)
    assert [a["at"] for a in _alerts(client, c.id, since=last)] == [last]
    assert _alerts(client, c.id, until=min(a["at"] for a in said)) == []


def test_alerts_say_an_interval_above_the_threshold_once_per_cause_across_overlapping_runs(
    client: AppClient,
) -> None:
    c = _short_microgrid(client, price_threshold=0.01)
    first = client.post("/clear", json={"community_id": c.id, "intervals": 12}).json()
    later = first["intervals"][4]["start"]  # a window four intervals on, overlapping the first's and longer
    second = client.post("/clear", json={"community_id": c.id, "start": later, "intervals": 20}).json()
    again = client.post("/clear", json={"community_id": c.id, "start": later, "intervals": 20}).json()
    runs = (first, second, again)
    assert all(r["status"] == "succeeded" for r in runs)
    above = [{(o["cause"], o["start"]) for o in r["over_threshold"]} for r in runs]
    assert above[0] & above[1] and above[1] - above[0], "the windows must share and not share intervals above λ†"
    said = _alerts(client, c.id, kind="price_above_threshold")
    pairs = [(a["data"]["cause"], i["start"]) for a in said for i in a["data"]["intervals"]]
    assert len(pairs) == len(set(pairs))  # each interval and cause once
    assert set(pairs) == above[0] | above[1] | above[2]
    by_run: dict[int, list[dict[str, Any]]] = {}
    for a in said:
        by_run.setdefault(a["run_id"], []).append(a)
    assert again["id"] not in by_run  # the same window cleared again: nothing new to say
    first_said = {(a["data"]["cause"], i["start"]) for a in by_run[first["id"]] for i in a["data"]["intervals"]}
    assert first_said == above[0] and all(a["data"]["already_reported"] == 0 for a in by_run[first["id"]])
    repeated = sum(a["data"]["already_reported"] for a in by_run.get(second["id"], []))
    new = above[1] - above[0]
    assert {
        (a["data"]["cause"], i["start"]) for a in by_run.get(second["id"], []) for i in a["data"]["intervals"]
    } == new
    assert repeated == len(above[1] & above[0])  # what it left out, counted


def test_alerts_are_acknowledged_once_by_the_admin_and_filtered_by_it(client: AppClient) -> None:
    c = _short_microgrid(client, price_threshold=0.01)
    client.post("/clear", json={"community_id": c.id})
    first, *rest = _alerts(client, c.id)
    r = client.post(f"/communities/{c.id}/alerts/{first['id']}/acknowledge")
    assert r.status_code == 200, r.text
    done = r.json()
    assert done["acknowledged_at"] is not None and done["acknowledged_by"] == "admin"
    again = client.post(f"/communities/{c.id}/alerts/{first['id']}/acknowledge").json()
    assert again["acknowledged_at"] == done["acknowledged_at"]  # the first acknowledgement stands
    assert [a["id"] for a in _alerts(client, c.id, acknowledged="true")] == [first["id"]]
    assert [a["id"] for a in _alerts(client, c.id, acknowledged="false")] == [a["id"] for a in rest]
    # what is refused: another community's alert, an unknown kind, an agent's token
    assert_problem(client.post(f"/communities/{c.id}/alerts/999/acknowledge"), 404, "not-found")
    assert_problem(client.get(f"/communities/{c.id}/alerts", params={"kind": "weather"}), 422, "validation")
    token = next(iter(c.tokens.values()))
    assert_problem(client.get(f"/communities/{c.id}/alerts", token=token), 403, "forbidden")
    assert_problem(client.get("/communities/999/alerts"), 404, "not-found")


def test_alerts_a_stale_state_and_a_failed_run_say_so(client: AppClient) -> None:
    c = _short_microgrid(client, price_threshold=5.0)
    aid, token = c.agents["grid"], c.tokens["grid"]  # the night supply, registered with its matrices
    start = datetime.fromisoformat("2027-01-20T00:00:00+11:00")
    r = client.put(
        f"/communities/{c.id}/agents/{aid}/state",
        json={"at": (start - timedelta(hours=9)).isoformat(), "x": [0.0]},
        token=token,
    )
    assert r.status_code == 200, r.text
    run = client.post("/clear", json={"community_id": c.id}).json()
    assert run["status"] == "succeeded"
    (stale,) = _alerts(client, c.id, kind="stale_state")
    assert stale["run_id"] == run["id"] and stale["data"]["agents"][0]["agent_id"] == aid
    assert stale["data"]["agents"][0]["age"] == "PT9H" and "stale" in stale["detail"]
    # a cap for λ† = 5, then λ† lowered below the price at q → 0: the next clearing recomputes the
    # stale cap, no cap reaches the new λ†, and the failed run is an alert with its problem
    assert client.post(f"/admin/communities/{c.id}/delta-max", json={}).status_code == 200
    assert client.patch(f"/communities/{c.id}", json={"price_threshold": 0.01}).status_code == 200
    later = {"community_id": c.id, "start": (start + timedelta(hours=1)).isoformat(), "intervals": 23}
    problem = assert_problem(client.post("/clear", json=later), 422, "threshold-unreachable")
    assert client.get(f"/clearings/{problem['run_id']}").json()["status"] == "failed"
    (alert,) = _alerts(client, c.id, kind="run_failed")
    assert alert["run_id"] == problem["run_id"] and alert["data"]["problem"]["type"].endswith("threshold-unreachable")
    assert alert["data"]["problem"]["cause"] == "tracking" and "no shaping cap reaches" in alert["detail"]


def test_alerts_a_feeder_binding_in_more_than_its_share_of_a_run(client: AppClient) -> None:
    """The paper's community behind a 0.05 kWh feeder at π = 1 (its prices are ~20): the import is at
    its limit in every interval, above the default share 0.5; at share 1 the same run is no alert."""
    from .support import paper_community

    grid = {"import_price": 1.0, "export_price": 0.0, "import_limit_kwh": 0.05}
    c = paper_community(client, "feeder", grid=grid)
    assert client.get(f"/communities/{c.id}").json()["feeder_alert_share"] == 0.5
    run = client.post("/clear", json={"community_id": c.id}).json()
    assert run["status"] == "succeeded"
    assert all(i["import_kwh"] == 0.05 for i in run["intervals"])
    (alert,) = _alerts(client, c.id, kind="feeder_binding")
    assert alert["run_id"] == run["id"] and alert["data"]["share"] == 1.0
    assert alert["data"]["intervals"] == [i["start"].replace("+00:00", "Z") for i in run["intervals"]]
    assert alert["at"] == alert["data"]["intervals"][0]
    assert client.patch(f"/communities/{c.id}", json={"feeder_alert_share": 1.0}).status_code == 200
    later = client.post("/clear", json={"community_id": c.id, "intervals": 5}).json()
    assert later["status"] == "succeeded"
    assert [a["run_id"] for a in _alerts(client, c.id, kind="feeder_binding")] == [run["id"]]
    for bad in (1.5, -0.1, "half", True):
        r = client.patch(f"/communities/{c.id}", json={"feeder_alert_share": bad})
        assert_problem(r, 422, "validation")


def test_alerts_webhooks_are_registered_listed_without_their_secret_and_deleted(client: AppClient) -> None:
    """``POST /communities/{cid}/webhooks``: an http(s) URL and a secret of 16+ characters; the secret
    is never shown again; each new alert gets a pending delivery to it (sent by the worker's
    periodic task: tests/service/test_webhooks.py); deleting the webhook takes its deliveries."""
    c = _short_microgrid(client, price_threshold=0.01)
    secret = "s3cret-s3cret-s3cret"
    r = client.post(f"/communities/{c.id}/webhooks", json={"url": "https://127.0.0.1:9/hook", "secret": secret})
    assert r.status_code == 201, r.text
    hook = r.json()
    assert set(hook) == {"id", "community_id", "url", "created_at"} and secret not in r.text
    listed = client.get(f"/communities/{c.id}/webhooks")
    assert [h["id"] for h in listed.json()] == [hook["id"]] and secret not in listed.text
    for bad in (
        {"url": "ftp://x/hook", "secret": secret},
        {"url": "not a url", "secret": secret},
        {"url": "http://127.0.0.1/hook", "secret": "short"},
    ):
        assert_problem(client.post(f"/communities/{c.id}/webhooks", json=bad), 422, "validation")
    # a host outside MICROCLEAR_WEBHOOK_HOSTS (these tests' apps: this machine only) is refused, naming url
    far = client.post(f"/communities/{c.id}/webhooks", json={"url": "https://example.com/hook", "secret": secret})
    problem = assert_problem(far, 422, "validation")
    assert problem["field"] == "url" and problem["rule"] == "host"
    client.post("/clear", json={"community_id": c.id})
    said = _alerts(client, c.id)
    deliveries = client.get(f"/communities/{c.id}/webhooks/{hook['id']}/deliveries").json()
    assert sorted(d["alert_id"] for d in deliveries) == sorted(a["id"] for a in said)
    assert all(d["status"] == "pending" and d["attempts"] == 0 for d in deliveries)
    token = next(iter(c.tokens.values()))
    assert_problem(client.get(f"/communities/{c.id}/webhooks", token=token), 403, "forbidden")
    assert client.delete(f"/communities/{c.id}/webhooks/{hook['id']}").status_code == 204
    assert client.get(f"/communities/{c.id}/webhooks").json() == []
    assert_problem(client.get(f"/communities/{c.id}/webhooks/{hook['id']}/deliveries"), 404, "not-found")


def test_alerts_the_dashboard_shows_the_admin_its_open_alerts(client: AppClient) -> None:
    c = _short_microgrid(client, price_threshold=0.01)
    client.post("/clear", json={"community_id": c.id})
    said = _alerts(client, c.id, acknowledged="false")
    data = client.get(f"/communities/{c.id}/dashboard/data").json()
    assert [a["id"] for a in data["alerts"]] == [a["id"] for a in said] and said
    client.post(f"/communities/{c.id}/alerts/{said[0]['id']}/acknowledge")
    data = client.get(f"/communities/{c.id}/dashboard/data").json()
    assert [a["id"] for a in data["alerts"]] == [a["id"] for a in said[1:]]  # acknowledged: off the dashboard
    mine = client.get(f"/communities/{c.id}/dashboard/data", token=next(iter(c.tokens.values()))).json()
    assert mine["alerts"] == []  # the community's alerts are the admin's
