"""OpenADR 3 subscriptions in process: a VEN subscribes to its program's events with a callback (a
real HTTP receiver on loopback), a clearing that makes a new event and takes over an older one's
intervals is a POST and a PUT notification carrying those events exactly as ``GET …/events``
shows them, sent with the VEN's bearer token, retried while the callback is down and never again
once delivered; who may see and change which subscription; each refusal names its field."""

from __future__ import annotations

import json
from collections.abc import Iterator
from datetime import timedelta
from pathlib import Path
from typing import Any

import pytest

import service.domain.openadr as openadr
import service.domain.subscriptions as subscriptions
import service.domain.webhooks as webhooks
import service.store.repository as repo
from service import clock
from service.store import db
from service.web.routes.openadr import BASE

from ..service.test_webhooks import Receiver
from .clocked import T0, H
from .support import PAPER, AppClient, assert_problem, paper_community, running_app, sqlite_url, ven_token

SUBS = f"{BASE}/subscriptions"


@pytest.fixture
def now() -> Iterator[clock.ManualClock]:
    manual = clock.ManualClock(T0 - 2 * H)  # before the window: every run is firm for all of it
    previous = clock.use(manual)
    yield manual
    clock.use(previous)


@pytest.fixture
def client(db_path: Path, now: clock.ManualClock) -> Iterator[AppClient]:
    with running_app(db_path, schedule_tick_seconds=3600) as c:  # the test sends the notifications, not the worker
        yield c


@pytest.fixture
def receiver() -> Iterator[Receiver]:
    r = Receiver()
    yield r
    r.stop()


def _subscription(program: int, url: str, **op: Any) -> dict[str, Any]:
    callback = {"objects": ["EVENT"], "operations": ["POST", "PUT"], "callbackUrl": url, "bearerToken": "cb-secret"}
    return {"clientName": "b1-ems", "programID": str(program), "objectOperations": [callback | op]}


def _send(db_path: Path) -> int:
    engine = db.make_engine(sqlite_url(db_path))
    try:
        return subscriptions.deliver_due(db.make_session_factory(engine), hosts="127.0.0.1")
    finally:
        engine.dispose()


def test_a_ven_is_notified_of_a_new_and_a_changed_event_with_its_token_at_least_once(
    client: AppClient, now: clock.ManualClock, receiver: Receiver, db_path: Path
) -> None:
    elm = paper_community(client, "Elm Street", start=T0.isoformat(), forecasts=False)
    for a in PAPER["agents"]:  # twelve hours of PV: two overlapping windows of six
        series = {"start": T0.isoformat(), "resolution": "PT1H", "unit": "kWh", "values": a["supply"] * 2}
        r = client.put(f"/communities/{elm.id}/agents/{elm.agents[a['name']]}/forecast", json=series)
        assert r.status_code == 200, r.text
    ven = ven_token(client, elm, "b1")
    created = client.post(SUBS, token=ven, json=_subscription(elm.id, receiver.url))
    assert created.status_code == 201, created.text
    sub = created.json()
    assert sub["objectType"] == "SUBSCRIPTION" and sub["programID"] == str(elm.id) and sub["clientName"] == "b1-ems"
    assert client.get(f"{SUBS}/{sub['id']}", token=ven).json() == sub

    window = {"start": T0.isoformat(), "end": (T0 + 6 * H).isoformat()}
    first = client.post("/clear", json={"community_id": elm.id, **window}).json()
    receiver.stop()  # the callback is down when the notification is due
    assert _send(db_path) == 0
    # what was sent and how it went, for the VEN (and the admin) to read: tried once, pending
    notifications = f"{SUBS}/{sub['id']}/notifications"
    (pending,) = client.get(notifications, token=ven).json()
    assert pending["status"] == "pending" and pending["attempts"] == 1 and pending["last_error"]
    assert (pending["operation"], pending["object_id"], pending["url"]) == ("POST", str(first["id"]), receiver.url)
    assert "cb-secret" not in json.dumps(pending)  # the callback's bearer token is never shown
    assert_problem(client.get(notifications, token=elm.tokens["b2"]), 403, "forbidden")
    assert_problem(client.get(f"{SUBS}/999999/notifications"), 404, "not-found")
    receiver.start()
    assert _send(db_path) == 0  # not due until its backoff has passed
    now.advance(webhooks.backoff(1))
    assert _send(db_path) == 1
    (done,) = client.get(notifications).json()
    assert done["status"] == "delivered" and done["attempts"] == 2 and done["delivered_at"] is not None
    ((headers, body),) = receiver.seen
    assert headers["authorization"] == "Bearer cb-secret" and headers["content-type"] == "application/json"
    note = json.loads(body)
    (event,) = client.get(f"{BASE}/events", token=ven).json()
    assert note == {"objectType": "EVENT", "operation": "POST", "object": event}
    assert event["id"] == str(first["id"])

    # a later run clears the last three hours again: its event is new (POST), the first run's
    # event lost those intervals (PUT), each exactly as GET …/events now shows it
    later = {"start": (T0 + 3 * H).isoformat(), "end": (T0 + 9 * H).isoformat()}
    second = client.post("/clear", json={"community_id": elm.id, **later})
    assert second.status_code == 200, second.text
    assert _send(db_path) == 2
    notes = [json.loads(b) for _, b in receiver.seen[1:]]
    events = {e["id"]: e for e in client.get(f"{BASE}/events", token=ven).json()}
    assert sorted((n["operation"], n["object"]["id"]) for n in notes) == [
        ("POST", str(second.json()["id"])),
        ("PUT", str(first["id"])),
    ]
    for n in notes:
        assert n["object"] == events[n["object"]["id"]]
    assert len(events[str(first["id"])]["intervals"]) == 3
    now.advance(timedelta(hours=3))
    assert _send(db_path) == 0 and len(receiver.seen) == 3  # delivered: never sent again

    # deleted (by the building's own token: the VEN's expired meanwhile): the answer is the
    # subscription as it was; no more notifications
    gone = client.delete(f"{SUBS}/{sub['id']}", token=elm.tokens["b1"])
    assert gone.status_code == 200 and gone.json()["id"] == sub["id"]
    assert client.post("/clear", json={"community_id": elm.id, **later}).status_code == 200
    assert _send(db_path) == 0 and len(receiver.seen) == 3
    assert_problem(client.get(f"{SUBS}/{sub['id']}"), 404, "not-found")


def test_subscriptions_are_their_vens_own_and_refusals_name_the_field(client: AppClient, receiver: Receiver) -> None:
    elm = paper_community(client, "Elm Street", start=T0.isoformat(), forecasts=False)
    oak = paper_community(client, "Oak Lane", start=T0.isoformat(), forecasts=False)
    b1 = ven_token(client, elm, "b1")
    body = _subscription(elm.id, receiver.url)
    # reading is not writing: a token granted read_all only may not subscribe
    reader = ven_token(client, elm, "b3", scope="read_all")
    detail = assert_problem(client.post(SUBS, token=reader, json=body), 403, "forbidden")["detail"]
    assert "write_subscriptions" in detail
    # an agent subscribes to its own program only
    assert_problem(client.post(SUBS, token=b1, json=_subscription(oak.id, receiver.url)), 403, "forbidden")
    sub = client.post(SUBS, token=b1, json=body).json()
    # its own agent token works as well as its VEN's; another building of the community sees nothing of it
    assert [s["id"] for s in client.get(SUBS, token=elm.tokens["b1"]).json()] == [sub["id"]]
    assert client.get(SUBS, token=elm.tokens["b2"]).json() == []
    assert_problem(client.get(f"{SUBS}/{sub['id']}", token=elm.tokens["b2"]), 403, "forbidden")
    assert_problem(client.delete(f"{SUBS}/{sub['id']}", token=elm.tokens["b2"]), 403, "forbidden")
    assert_problem(client.get(f"{SUBS}/999", token=b1), 403, "forbidden")  # whether or not it exists
    # the admin sees every subscription, filtered as the specification's query says
    admin = client.post(SUBS, json=_subscription(oak.id, receiver.url) | {"clientName": "operator"}).json()
    assert [s["id"] for s in client.get(SUBS).json()] == [sub["id"], admin["id"]]
    assert [s["id"] for s in client.get(SUBS, params={"clientName": "operator"}).json()] == [admin["id"]]
    assert [s["id"] for s in client.get(SUBS, params={"programID": str(elm.id)}).json()] == [sub["id"]]
    assert client.get(SUBS, params={"objects": "REPORT"}).json() == []
    assert_problem(client.post(SUBS, json=_subscription(999, receiver.url)), 404, "not-found")

    # PUT replaces it (openadr3-client sends back the object it read: id and times included)
    changed = sub | {"objectOperations": [body["objectOperations"][0] | {"operations": ["POST"]}]}
    put = client.put(f"{SUBS}/{sub['id']}", token=b1, json=changed)
    assert put.status_code == 200, put.text
    assert put.json()["objectOperations"][0]["operations"] == ["POST"]
    assert put.json()["modificationDateTime"] >= sub["modificationDateTime"]
    p = assert_problem(client.put(f"{SUBS}/{sub['id']}", token=b1, json=changed | {"id": "7"}), 422, "validation")
    assert p["field"] == "id"

    def refused(op: dict[str, Any], field: str, **extra: Any) -> None:
        p = assert_problem(
            client.post(SUBS, token=b1, json=_subscription(elm.id, receiver.url, **op) | extra), 422, "validation"
        )
        assert field in json.dumps(p), (field, p)

    refused({"callbackUrl": "ftp://127.0.0.1/x"}, "objectOperations[0].callbackUrl")
    refused({"callbackUrl": "not a url"}, "objectOperations[0].callbackUrl")
    refused({"callbackUrl": "https://example.org/hook"}, "MICROCLEAR_WEBHOOK_HOSTS")
    refused({"objects": []}, "objects")
    refused({"objects": ["INVOICE"]}, "objects")
    refused({"operations": ["PATCH"]}, "operations")
    refused({}, "targets", targets=[{"type": "GROUP", "values": ["a"]}])
    refused({}, "colour", colour="blue")


def test_a_runs_changed_events_are_found_in_its_window_not_the_whole_history(
    client: AppClient, now: clock.ManualClock, db_path: Path
) -> None:
    """openadr.program_events(around=…) gives the events of the runs overlapping a window, each
    exactly as the whole list has it: what a run's notifications are computed from, so their cost
    does not grow with the community's history."""
    elm = paper_community(client, "Elm Street", start=T0.isoformat(), forecasts=False)
    for a in PAPER["agents"]:
        series = {"start": T0.isoformat(), "resolution": "PT1H", "unit": "kWh", "values": a["supply"] * 2}
        r = client.put(f"/communities/{elm.id}/agents/{elm.agents[a['name']]}/forecast", json=series)
        assert r.status_code == 200, r.text
    windows = [(0, 4), (6, 12), (3, 9), (0, 6)]  # two apart, then two that take intervals from both
    ids = []
    for a, b in windows:
        now.advance(timedelta(minutes=1))  # each run finishes at its own instant, all before T0
        body = {"community_id": elm.id, "start": (T0 + a * H).isoformat(), "end": (T0 + b * H).isoformat()}
        r = client.post("/clear", json=body)
        assert r.status_code == 200 and r.json()["status"] == "succeeded", r.text
        ids.append(r.json()["id"])
    engine = db.make_engine(sqlite_url(db_path))
    try:
        with db.make_session_factory(engine)() as session:
            community = repo.get_community(session, elm.id)
            assert community is not None
            every = {e.id: e for e in openadr.program_events(session, community)}
            for (a, b), run_id in zip(windows, ids, strict=True):
                near = openadr.program_events(session, community, around=(T0 + a * H, T0 + b * H))
                overlapping = {str(i) for (c, d), i in zip(windows, ids, strict=True) if c < b and d > a}
                assert {e.id for e in near} == overlapping & set(every), (a, b)
                for e in near:
                    assert e == every[e.id]
                run = repo.get_run(session, run_id, results=False)
                assert run is not None
                # and what a run's notifications carry is the same found either way
                changed = subscriptions.changed_events(session, community, run)
                by_history = [
                    ("POST", e) if e.id == str(run_id) else ("PUT", e)
                    for e in every.values()
                    if e.id == str(run_id) or e.modification_date_time == run.finished_at
                ]
                assert sorted((o, e.id) for o, e in changed) == sorted((o, e.id) for o, e in by_history)
    finally:
        engine.dispose()
