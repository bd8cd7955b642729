"""Webhooks: every new alert of a community POSTed to the admin's endpoints, signed, at least once.

The admin registers an HTTP(S) URL and a secret (``POST /communities/{cid}/webhooks``; the secret
is kept to sign with and never shown again).  Each alert written for the community
(:mod:`service.domain.alerts`) gets one ``alert_delivery`` per webhook, in the same transaction.
The worker's periodic task (:func:`deliver_due`) sends the due ones:

* the body is the alert as ``GET …/alerts`` shows it (JSON, UTF-8);
* ``X-Microclear-Signature: sha256=<hex>`` is HMAC-SHA256 of those exact bytes under the secret
  (verify with a constant-time comparison); ``X-Microclear-Delivery`` is the delivery's id (the
  same on every retry, so a receiver can drop a repeat) and ``X-Microclear-Event`` the alert's kind;
* a 2xx answer within :data:`TIMEOUT_SECONDS` delivers it; anything else (another status, a
  refused or reset connection, a timeout) is retried after :data:`FIRST_RETRY_SECONDS` · 2^(k−1)
  (at most :data:`MAX_BACKOFF_SECONDS`), until :data:`MAX_ATTEMPTS` attempts have failed;
* a delivery is claimed for :data:`CLAIM_SECONDS` before it is sent, so another worker does not
  send it at the same time; a worker that dies mid-send leaves it to be sent again when the claim
  lapses — at least once, never silently dropped.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import logging
import time
from collections.abc import Callable
from datetime import datetime, timedelta
from typing import NamedTuple, Protocol

import httpx
from sqlalchemy.orm import Session

import service.store.repository as repo
from microclear_client.models import AlertRead, DeliveryRead, WebhookCreate, WebhookRead
from service.domain.auth import Principal, require_admin
from service.domain.communities import community_or_404
from service.problems import ProblemError, not_found
from service.store.db import SessionFactory, unit_of_work
from service.store.models import Alert, AlertDelivery, Webhook, utcnow

log = logging.getLogger("microclear.webhooks")

#: an answer must come within this many seconds
TIMEOUT_SECONDS = 5.0
#: the first retry's delay; each later one doubles it
FIRST_RETRY_SECONDS = 5.0
#: the longest delay between two attempts
MAX_BACKOFF_SECONDS = 3600.0
#: attempts before a delivery is marked failed (about 2 h 25 min of retries at the defaults)
MAX_ATTEMPTS = 12
#: how long a worker holds a delivery it is sending
CLAIM_SECONDS = 60.0
#: deliveries claimed per tick
BATCH = 50
#: seconds a tick may spend sending (it shares the worker's periodic thread with the schedules):
#: what is left is released, due at once, for the next tick
TICK_BUDGET_SECONDS = 2.0

#: (url, body, headers) → the HTTP status; raises httpx.HTTPError when no answer came
Post = Callable[[str, bytes, dict[str, str]], int]


def signature(secret: str, body: bytes) -> str:
    """``sha256=<hex>``: HMAC-SHA256 of ``body`` under ``secret``."""
    return "sha256=" + hmac.new(secret.encode("utf-8"), body, hashlib.sha256).hexdigest()


def backoff(attempts: int) -> timedelta:
    """The delay before the next attempt after ``attempts`` failed ones."""
    return timedelta(seconds=min(MAX_BACKOFF_SECONDS, FIRST_RETRY_SECONDS * 2.0 ** max(attempts - 1, 0)))


def post(url: str, body: bytes, headers: dict[str, str]) -> int:
    """POST ``body`` to ``url`` (no redirects, :data:`TIMEOUT_SECONDS`): the answer's status."""
    with httpx.Client(timeout=TIMEOUT_SECONDS, follow_redirects=False) as client:
        return client.post(url, content=body, headers=headers).status_code


def claimed_until(now: datetime) -> datetime:
    """When a delivery claimed at ``now`` is due again if its sender died (:data:`CLAIM_SECONDS`)."""
    return now + timedelta(seconds=CLAIM_SECONDS)


class Claimed(NamedTuple):
    """A delivery claimed for sending: its row's id, where and what to POST."""

    id: int
    url: str
    body: bytes
    headers: dict[str, str]


class _Outbox(Protocol):
    """A delivery row (``alert_delivery``, ``notification_delivery``): its attempts and state."""

    id: int
    status: str
    attempts: int
    next_attempt_at: datetime
    last_error: str | None
    delivered_at: datetime | None


def allowed(url: str, hosts: str | None) -> bool:
    """Whether ``url``'s host is one of ``hosts`` (comma-separated; None: any)."""
    if hosts is None:
        return True
    host = (httpx.URL(url).host or "").strip("[]").lower()
    return host in {h.strip().strip("[]").lower() for h in hosts.split(",") if h.strip()}


def enqueue(session: Session, alert: Alert) -> None:
    """One pending delivery of ``alert`` per webhook of its community, due now."""
    for hook in repo.list_webhooks(session, alert.community_id):
        session.add(AlertDelivery(alert_id=alert.id, webhook_id=hook.id, next_attempt_at=utcnow()))
    session.flush()


def deliver_due(
    factory: SessionFactory,
    *,
    hosts: str | None = None,
    post: Post = post,
    monotonic: Callable[[], float] = time.monotonic,
) -> int:
    """Send the due deliveries (at most :data:`BATCH`, for at most :data:`TICK_BUDGET_SECONDS` of
    ``monotonic``) once each, to webhooks whose host is in ``hosts`` (None: any; one outside them
    fails without a request: ``MICROCLEAR_WEBHOOK_HOSTS`` was narrowed since it was registered);
    returns how many were delivered."""
    started = monotonic()
    now = utcnow()
    with unit_of_work(factory) as session:
        claimed = []
        for d in repo.due_deliveries(session, now, limit=BATCH):
            alert, hook = session.get(Alert, d.alert_id), session.get(Webhook, d.webhook_id)
            if alert is None or hook is None:
                continue
            d.next_attempt_at = claimed_until(now)
            body = json.dumps(AlertRead.model_validate(alert).model_dump(mode="json"), separators=(",", ":")).encode()
            headers = {
                "Content-Type": "application/json",
                "X-Microclear-Signature": signature(hook.secret, body),
                "X-Microclear-Delivery": str(d.id),
                "X-Microclear-Event": alert.kind,
            }
            claimed.append(Claimed(d.id, hook.url, body, headers))
    return send_claimed(factory, AlertDelivery, claimed, hosts=hosts, post=post, monotonic=monotonic, started=started)


def send_claimed(
    factory: SessionFactory,
    model: type[_Outbox],
    claimed: list[Claimed],
    *,
    hosts: str | None,
    post: Post,
    monotonic: Callable[[], float],
    started: float,
) -> int:
    """POST each claimed delivery (rows of ``model``) once and record the attempt: delivered on a
    2xx, else retried after :func:`backoff` until :data:`MAX_ATTEMPTS`; past the tick's budget the
    rest is released, due at once.  How many were delivered."""
    delivered = 0
    for k, (delivery_id, url, body, headers) in enumerate(claimed):
        if monotonic() - started > TICK_BUDGET_SECONDS:
            _release(factory, model, [c.id for c in claimed[k:]])
            break
        error: str | None = None
        if not allowed(url, hosts):
            error = "the callback's host is not in MICROCLEAR_WEBHOOK_HOSTS"
        else:
            try:
                status = post(url, body, headers)
                if not 200 <= status < 300:
                    error = f"HTTP {status}"
            except httpx.HTTPError as exc:
                error = f"{type(exc).__name__}: {exc}"
        with unit_of_work(factory) as session:
            sent = session.get(model, delivery_id)
            if sent is None:  # its webhook or subscription was deleted meanwhile
                continue
            sent.attempts += 1
            if error is None:
                sent.status, sent.delivered_at, sent.last_error = "delivered", utcnow(), None
                delivered += 1
            elif sent.attempts >= MAX_ATTEMPTS:
                sent.status, sent.last_error = "failed", error
                log.warning("%s %d failed for good: %s", getattr(model, "__tablename__", "delivery"), sent.id, error)
            else:
                sent.last_error, sent.next_attempt_at = error, utcnow() + backoff(sent.attempts)
    return delivered


def _release(factory: SessionFactory, model: type[_Outbox], delivery_ids: list[int]) -> None:
    """Claimed deliveries not sent this tick: due again at once."""
    with unit_of_work(factory) as session:
        for delivery_id in delivery_ids:
            d = session.get(model, delivery_id)
            if d is not None and d.status == "pending":
                d.next_attempt_at = utcnow()


def create_webhook(
    session: Session, p: Principal, community_id: int, body: WebhookCreate, *, hosts: str | None = None
) -> WebhookRead:
    """Register an endpoint for the community's new alerts (admin); 422 naming ``url`` when its host
    is not one of ``hosts`` (``MICROCLEAR_WEBHOOK_HOSTS``; None: any)."""
    require_admin(p)
    community_or_404(session, community_id)
    if not allowed(str(body.url), hosts):
        raise ProblemError(
            422,
            "validation",
            f"url: the host of {body.url} is not one this service may send to (MICROCLEAR_WEBHOOK_HOSTS = {hosts})",
            field="url",
            rule="host",
        )
    hook = repo.add_webhook(session, Webhook(community_id=community_id, url=str(body.url), secret=body.secret))
    return WebhookRead.model_validate(hook)


def list_webhooks(session: Session, p: Principal, community_id: int) -> list[WebhookRead]:
    require_admin(p)
    community_or_404(session, community_id)
    return [WebhookRead.model_validate(h) for h in repo.list_webhooks(session, community_id)]


def _webhook(session: Session, community_id: int, webhook_id: int) -> Webhook:
    community_or_404(session, community_id)
    hook = repo.get_webhook(session, community_id, webhook_id)
    if hook is None:
        raise not_found("webhook", webhook_id)
    return hook


def delete_webhook(session: Session, p: Principal, community_id: int, webhook_id: int) -> None:
    """Stop sending to it; its pending deliveries go with it (admin)."""
    require_admin(p)
    session.delete(_webhook(session, community_id, webhook_id))
    session.flush()


def list_deliveries(session: Session, p: Principal, community_id: int, webhook_id: int) -> list[DeliveryRead]:
    """What was sent to the webhook and how it went, newest first (admin)."""
    require_admin(p)
    hook = _webhook(session, community_id, webhook_id)
    return [DeliveryRead.model_validate(d) for d in repo.list_deliveries(session, hook.id)]


__all__ = [
    "MAX_ATTEMPTS",
    "allowed",
    "backoff",
    "create_webhook",
    "delete_webhook",
    "deliver_due",
    "enqueue",
    "list_deliveries",
    "list_webhooks",
    "signature",
]
