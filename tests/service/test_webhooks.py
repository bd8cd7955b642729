"""Webhooks (issue 30): every new alert POSTed to the admin's endpoint — a real HTTP receiver on
loopback — signed with HMAC-SHA256, retried with backoff while the receiver is down, delivered
at least once and never again once delivered, on SQLite and PostgreSQL (injected clock)."""

from __future__ import annotations

import hashlib
import hmac
import json
import threading
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any

import pytest

import service.clock as clock
import service.domain.webhooks as webhooks
from microclear_client.models import ScheduleCreate, WebhookCreate
from service.domain import alerts, schedules
from service.store import db
from service.store import repository as repo

from .conftest import ADMIN, manual_clock, worker_settings
from .test_schedules import _berlin

SECRET = "a-long-shared-secret-for-tests"


class Receiver:
    """A real HTTP server on 127.0.0.1 that records each POST and answers ``status``; it can be
    stopped (the port then refuses connections) and started again on the same port."""

    def __init__(self, port: int = 0) -> None:
        self.seen: list[tuple[dict[str, str], bytes]] = []
        self.status = 204
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self) -> None:
                body = self.rfile.read(int(self.headers["Content-Length"]))
                outer.seen.append(({k.lower(): v for k, v in self.headers.items()}, body))
                self.send_response(outer.status)
                self.send_header("Content-Length", "0")
                self.end_headers()

            def log_message(self, *args: Any) -> None:
                pass

        self._handler = Handler
        self.port = port
        self.start()

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}/hooks/microclear"

    def stop(self) -> None:
        self._server.shutdown()
        self._server.server_close()

    def start(self) -> None:
        """Serve on ``port`` (0 at first: a free one, kept for every restart)."""
        self._server = ThreadingHTTPServer(("127.0.0.1", self.port), self._handler)
        self.port = self._server.server_address[1]
        self._thread = threading.Thread(target=self._server.serve_forever, daemon=True)
        self._thread.start()


@pytest.fixture
def now() -> Iterator[clock.ManualClock]:
    yield from manual_clock(datetime(2026, 11, 1, 23, 55, tzinfo=UTC))


@pytest.fixture
def receiver() -> Iterator[Receiver]:
    r = Receiver()
    yield r
    r.stop()


def _failed_slot_alert(store: db.SessionFactory, cid: int, now: clock.ManualClock) -> None:
    """A rolling schedule whose first window (2 h) outruns the community's PV (1 h): its slot, due
    at 23:55, fails, and that is an alert."""
    spec = ScheduleCreate(kind="rolling", every="PT15M", lead="PT5M", window="PT2H")
    due = now.current
    now.current = datetime(2026, 11, 1, 23, 52, tzinfo=UTC)  # the schedule exists just before its first slot
    with db.unit_of_work(store) as s:
        schedules.create_schedule(s, ADMIN, cid, spec)
    now.current = due
    assert schedules.tick(store, worker_settings()) == 0


def test_webhooks_an_alert_reaches_the_receiver_signed_after_it_was_down_and_only_once(
    store: db.SessionFactory, now: clock.ManualClock, receiver: Receiver
) -> None:
    cid = _berlin(store, datetime(2026, 11, 2, tzinfo=UTC), 4)
    with db.unit_of_work(store) as s:
        hook = webhooks.create_webhook(s, ADMIN, cid, WebhookCreate(url=receiver.url, secret=SECRET))
    receiver.stop()  # down when the alert happens
    _failed_slot_alert(store, cid, now)
    with db.unit_of_work(store) as s:
        (alert,) = alerts.list_alerts(s, ADMIN, cid, repo.AlertQuery())
    assert alert.kind == "slot_failed"
    assert webhooks.deliver_due(store) == 0
    with db.unit_of_work(store) as s:
        (d,) = webhooks.list_deliveries(s, ADMIN, cid, hook.id)
    assert (d.status, d.attempts, d.alert_id) == ("pending", 1, alert.id) and "Connect" in (d.last_error or "")
    assert d.next_attempt_at == now.current + webhooks.backoff(1)
    now.advance(webhooks.backoff(1) / 2)
    assert webhooks.deliver_due(store) == 0  # not due yet: no attempt
    with db.unit_of_work(store) as s:
        assert webhooks.list_deliveries(s, ADMIN, cid, hook.id)[0].attempts == 1
    receiver.start()  # back, on the same port
    now.advance(webhooks.backoff(1))
    assert webhooks.deliver_due(store) == 1
    ((headers, body),) = receiver.seen
    expected = "sha256=" + hmac.new(SECRET.encode(), body, hashlib.sha256).hexdigest()
    assert hmac.compare_digest(headers["x-microclear-signature"], expected)
    assert headers["x-microclear-event"] == "slot_failed" and headers["x-microclear-delivery"] == str(d.id)
    sent = json.loads(body)
    assert (sent["id"], sent["kind"], sent["community_id"]) == (alert.id, "slot_failed", cid)
    with db.unit_of_work(store) as s:
        (d,) = webhooks.list_deliveries(s, ADMIN, cid, hook.id)
    assert (d.status, d.attempts, d.delivered_at) == ("delivered", 2, now.current)
    now.advance(timedelta(hours=2))
    assert webhooks.deliver_due(store) == 0 and len(receiver.seen) == 1  # delivered: never sent again


def test_webhooks_a_receiver_that_keeps_failing_is_given_up_on_after_its_attempts(
    store: db.SessionFactory, now: clock.ManualClock, receiver: Receiver, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(webhooks, "MAX_ATTEMPTS", 3)
    receiver.status = 500
    cid = _berlin(store, datetime(2026, 11, 2, tzinfo=UTC), 4)
    with db.unit_of_work(store) as s:
        hook = webhooks.create_webhook(s, ADMIN, cid, WebhookCreate(url=receiver.url, secret=SECRET))
    _failed_slot_alert(store, cid, now)
    for k in range(1, 4):
        assert webhooks.deliver_due(store) == 0
        now.advance(webhooks.backoff(k))
    with db.unit_of_work(store) as s:
        (d,) = webhooks.list_deliveries(s, ADMIN, cid, hook.id)
    assert (d.status, d.attempts, d.last_error) == ("failed", 3, "HTTP 500") and len(receiver.seen) == 3
    assert len({h["x-microclear-delivery"] for h, _ in receiver.seen}) == 1  # one delivery id on every retry
    now.advance(timedelta(days=1))
    assert webhooks.deliver_due(store) == 0 and len(receiver.seen) == 3


def test_webhooks_backoff_doubles_up_to_an_hour() -> None:
    assert [webhooks.backoff(k).total_seconds() for k in range(1, 5)] == [5.0, 10.0, 20.0, 40.0]
    assert webhooks.backoff(30) == timedelta(hours=1)


def test_webhooks_a_tick_sends_for_at_most_its_budget_and_releases_the_rest(
    store: db.SessionFactory, now: clock.ManualClock
) -> None:
    """A receiver that takes its time does not hold the worker's periodic thread (the schedules run
    on it too): past the tick's budget the claimed deliveries are released, due at once."""
    cid = _berlin(store, datetime(2026, 11, 2, tzinfo=UTC), 4)
    with db.unit_of_work(store) as s:
        for k in range(3):
            webhooks.create_webhook(s, ADMIN, cid, WebhookCreate(url=f"http://127.0.0.1:9/{k}", secret=SECRET))
    _failed_slot_alert(store, cid, now)
    sent: list[str] = []
    ticks = iter([0.0, 0.0, 10.0])  # the start, the first send, the second: past the budget

    def post(url: str, body: bytes, headers: dict[str, str]) -> int:
        sent.append(url)
        return 200

    assert webhooks.deliver_due(store, post=post, monotonic=lambda: next(ticks)) == 1 and len(sent) == 1
    assert webhooks.deliver_due(store, post=post) == 2  # the released two, at the next tick, same instant
    assert sorted(sent) == [f"http://127.0.0.1:9/{k}" for k in range(3)]


def test_webhooks_a_host_outside_the_allowed_ones_gets_no_request(
    store: db.SessionFactory, now: clock.ManualClock
) -> None:
    """A webhook registered before MICROCLEAR_WEBHOOK_HOSTS was narrowed: its deliveries fail
    without a request being made (the hosts are checked before every delivery, not only at registration)."""
    cid = _berlin(store, datetime(2026, 11, 2, tzinfo=UTC), 4)
    with db.unit_of_work(store) as s:
        hook = webhooks.create_webhook(s, ADMIN, cid, WebhookCreate(url="http://192.0.2.1/hook", secret=SECRET))
    _failed_slot_alert(store, cid, now)
    requests: list[str] = []

    def post(url: str, body: bytes, headers: dict[str, str]) -> int:
        requests.append(url)
        return 200

    assert webhooks.deliver_due(store, hosts="127.0.0.1,localhost", post=post) == 0 and requests == []
    with db.unit_of_work(store) as s:
        (d,) = webhooks.list_deliveries(s, ADMIN, cid, hook.id)
    assert d.status == "pending" and d.attempts == 1 and "MICROCLEAR_WEBHOOK_HOSTS" in (d.last_error or "")
    assert webhooks.allowed("http://[::1]:8080/x", "127.0.0.1,::1") and not webhooks.allowed(
        "http://LOCALHOST.evil/x", "localhost"
    )
