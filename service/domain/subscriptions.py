"""OpenADR 3 subscriptions: a VEN's callbacks for its program's PRICE events, notified at least once.

A VEN (an agent's token, or an access token of its VEN client with ``write_subscriptions``) or
the admin subscribes to a program (a community) with ``objectOperations``: for each, the objects
and operations to be told of and a ``callbackUrl`` (and the ``bearerToken`` the VTN sends back
there). This VTN notifies of ``EVENT`` objects, which change only when a clearing run finishes
(:mod:`service.domain.openadr`): the run's own new event is a ``POST``, each older event whose
intervals it took over a ``PUT``. Each notification is one ``notification_delivery`` per matching
callback, written in the transaction that records the run, and sent by the worker's periodic
task as alerts' webhooks are (:mod:`service.domain.webhooks`: the same timeout, backoff, attempts
and claim, at least once).

Who sees what: the admin every subscription; an agent (or its VEN) the ones it made, for its own
community's program only (another's is 403 whether or not it exists).
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable, Sequence

import httpx
from sqlalchemy.orm import Session

import service.store.repository as repo
from microclear_client.models import (
    NotificationRead,
    OpenADREvent,
    OpenADRNotification,
    OpenADRSubscription,
    OpenADRSubscriptionWrite,
)
from service.domain import webhooks
from service.domain.auth import Principal
from service.domain.openadr import decimal_id, program_events
from service.problems import ProblemError, forbidden, not_found
from service.store.db import SessionFactory, unit_of_work
from service.store.models import ClearingRun, Community, NotificationDelivery, VenSubscription, utcnow

#: the objects this VTN notifies of (a subscription may name others; they never change here)
NOTIFIED = frozenset({"EVENT"})
#: subscriptions one agent (or the admin, per program) may hold
MAX_PER_OWNER = 20
#: the notifications ``GET …/subscriptions/{id}/notifications`` lists, newest first
NOTIFICATIONS_LISTED = 100
#: a notification's columns that its read shows as they are (never its callback's bearer token)
NOTIFICATION_FIELDS = (
    "id",
    "subscription_id",
    "object_type",
    "operation",
    "url",
    "status",
    "attempts",
    "next_attempt_at",
    "last_error",
    "delivered_at",
    "created_at",
)


def read(sub: VenSubscription) -> OpenADRSubscription:
    return OpenADRSubscription.model_validate(
        {
            "id": str(sub.id),
            "createdDateTime": sub.created_at,
            "modificationDateTime": sub.modified_at,
            "clientName": sub.client_name,
            "programID": str(sub.community_id),
            "objectOperations": sub.object_operations,
        }
    )


def _writer(p: Principal) -> None:
    if p.role not in ("admin", "agent"):
        raise forbidden("this needs the admin token, an agent token or its VEN client's access token")


def _program(session: Session, p: Principal, program_id: str) -> Community:
    """The community a subscription names: the caller's own (an agent), or any (the admin)."""
    cid = decimal_id(program_id)
    if p.role != "admin" and (cid is None or cid != p.community_id):
        raise forbidden(f"an agent subscribes to its own community's program only, not {program_id[:128]!r}")
    community = None if cid is None else repo.get_community(session, cid)
    if community is None:
        raise not_found("program", program_id)
    return community


def _callbacks(body: OpenADRSubscriptionWrite, hosts: str | None) -> list[dict[str, object]]:
    """``objectOperations`` as stored, each callback an http(s) URL whose host the service may send
    to (``MICROCLEAR_WEBHOOK_HOSTS``), else 422 naming it."""
    out = []
    for k, op in enumerate(body.object_operations):
        where = f"objectOperations[{k}].callbackUrl"
        try:
            url = httpx.URL(op.callback_url)
        except httpx.InvalidURL as exc:
            raise ProblemError(422, "validation", f"{where}: not a URL ({exc})", field=where, rule="url") from None
        if url.scheme not in ("http", "https") or not url.host:
            raise ProblemError(
                422, "validation", f"{where}: an http(s) URL with a host is needed", field=where, rule="url"
            )
        if not webhooks.allowed(op.callback_url, hosts):
            raise ProblemError(
                422,
                "validation",
                f"{where}: the host of {op.callback_url} is not one this service may send to "
                f"(MICROCLEAR_WEBHOOK_HOSTS = {hosts})",
                field=where,
                rule="host",
            )
        out.append(op.model_dump(mode="json", by_alias=True))
    return out


def _visible(session: Session, p: Principal, subscription_id: str) -> VenSubscription:
    sid = decimal_id(subscription_id)
    sub = None if sid is None else repo.get_subscription(session, sid)
    if p.role != "admin" and (sub is None or sub.agent_id is None or sub.agent_id != p.agent_id):
        raise forbidden(f"this needs the admin token or the token of subscription {subscription_id[:128]}'s VEN")
    if sub is None:
        raise not_found("subscription", subscription_id)
    return sub


def list_subscriptions(
    session: Session,
    p: Principal,
    *,
    program_id: str | None,
    client_name: str | None,
    objects: Sequence[str],
    skip: int,
    limit: int,
) -> list[OpenADRSubscription]:
    """The caller's subscriptions (the admin: all), by id, filtered as the specification's query says."""
    _writer(p)
    cid = None
    if program_id is not None:
        cid = decimal_id(program_id)
        if cid is None:
            return []
    subs = repo.list_subscriptions(
        session, community_id=cid, agent_id=None if p.role == "admin" else p.agent_id, client_name=client_name
    )
    wanted = set(objects)
    out = [
        read(s) for s in subs if not wanted or any(wanted & set(op.get("objects", [])) for op in s.object_operations)
    ]
    return out[skip : skip + limit]


def create_subscription(
    session: Session, p: Principal, body: OpenADRSubscriptionWrite, *, hosts: str | None
) -> OpenADRSubscription:
    _writer(p)
    community = _program(session, p, body.program_id)
    operations = _callbacks(body, hosts)
    owner = None if p.role == "admin" else p.agent_id
    held = [s for s in repo.list_subscriptions(session, community_id=community.id) if s.agent_id == owner]
    if len(held) >= MAX_PER_OWNER:
        raise ProblemError(
            422,
            "limit-exceeded",
            f"at most {MAX_PER_OWNER} subscriptions per VEN and program: delete one first",
            limit="subscriptions",
        )
    now = utcnow()
    sub = VenSubscription(
        community_id=community.id,
        agent_id=owner,
        client_name=body.client_name,
        object_operations=operations,
        created_at=now,
        modified_at=now,
    )
    return read(repo.add_subscription(session, sub))


def get_subscription(session: Session, p: Principal, subscription_id: str) -> OpenADRSubscription:
    _writer(p)
    return read(_visible(session, p, subscription_id))


def replace_subscription(
    session: Session, p: Principal, subscription_id: str, body: OpenADRSubscriptionWrite, *, hosts: str | None
) -> OpenADRSubscription:
    """``PUT``: the subscription as sent (its program may not move to another community of an agent)."""
    _writer(p)
    sub = _visible(session, p, subscription_id)
    if body.id is not None and body.id != subscription_id:
        raise ProblemError(
            422, "validation", f"id: {body.id[:128]!r} is not the path's {subscription_id!r}", field="id", rule="path"
        )
    community = _program(session, p, body.program_id)
    sub.object_operations = _callbacks(body, hosts)
    sub.client_name = body.client_name
    sub.community_id = community.id
    sub.modified_at = utcnow()
    session.flush()
    return read(sub)


def delete_subscription(session: Session, p: Principal, subscription_id: str) -> OpenADRSubscription:
    """``DELETE``: the subscription as it was (its pending notifications go with it)."""
    _writer(p)
    sub = _visible(session, p, subscription_id)
    gone = read(sub)
    repo.delete_subscription(session, sub)
    return gone


def list_notifications(session: Session, p: Principal, subscription_id: str) -> list[NotificationRead]:
    """What was sent to the subscription's callbacks and how it went, newest first (its VEN, or the
    admin): the newest :data:`NOTIFICATIONS_LISTED`."""
    sub = _visible(session, p, subscription_id)
    out = []
    for d in repo.list_notifications(session, sub.id, limit=NOTIFICATIONS_LISTED):
        carried = json.loads(d.body).get("object")
        object_id = carried.get("id") if isinstance(carried, dict) else None
        out.append(
            NotificationRead.model_validate(
                {
                    **{k: getattr(d, k) for k in NOTIFICATION_FIELDS},
                    "object_id": None if object_id is None else str(object_id),
                }
            )
        )
    return out


def _notification(operation: str, event: OpenADREvent) -> str:
    body = OpenADRNotification(object_type="EVENT", operation=operation, object=event)
    return json.dumps(body.model_dump(mode="json", by_alias=True), separators=(",", ":"))


def changed_events(session: Session, community: Community, run: ClearingRun) -> list[tuple[str, OpenADREvent]]:
    """The events a run that just succeeded changed: its own (``POST``), if it has one, and each
    older event whose intervals it took over (``PUT``: its ``modificationDateTime`` is the run's
    finish)."""
    out: list[tuple[str, OpenADREvent]] = []
    # what a run changes lies in its window: the events of the runs that overlap it, not the history
    for event in program_events(session, community, around=(run.window_start, run.window_end)):
        if event.id == str(run.id):
            out.append(("POST", event))
        elif run.finished_at is not None and event.modification_date_time == run.finished_at:
            out.append(("PUT", event))
    return out


def for_run(session: Session, run: ClearingRun, community: Community) -> int:
    """One pending notification per subscription callback that asked for each event the run
    changed (:func:`changed_events`), due now; how many (nothing is computed without subscribers)."""
    subs = repo.list_subscriptions(session, community_id=community.id)
    if not subs:
        return 0
    changes = changed_events(session, community, run)
    deliveries = []
    for operation, event in changes:
        body = _notification(operation, event)
        for sub in subs:
            for op in sub.object_operations:
                if "EVENT" in op.get("objects", []) and operation in op.get("operations", []):
                    deliveries.append(
                        NotificationDelivery(
                            subscription_id=sub.id,
                            url=op["callbackUrl"],
                            bearer_token=op.get("bearerToken"),
                            object_type="EVENT",
                            operation=operation,
                            body=body,
                            next_attempt_at=utcnow(),
                        )
                    )
    repo.add_notifications(session, deliveries)
    return len(deliveries)


def deliver_due(
    factory: SessionFactory,
    *,
    hosts: str | None = None,
    post: webhooks.Post = webhooks.post,
    monotonic: Callable[[], float] = time.monotonic,
) -> int:
    """Send the due notifications once each, as :func:`service.domain.webhooks.deliver_due` sends
    alerts (at most its batch, for at most its tick budget); returns how many were delivered."""
    started = monotonic()
    now = utcnow()
    with unit_of_work(factory) as session:
        claimed = []
        for d in repo.due_notifications(session, now, limit=webhooks.BATCH):
            d.next_attempt_at = webhooks.claimed_until(now)
            headers = {
                "Content-Type": "application/json",
                "X-Microclear-Delivery": f"notification-{d.id}",
                "X-Microclear-Event": f"{d.object_type} {d.operation}",
            }
            if d.bearer_token:
                headers["Authorization"] = f"Bearer {d.bearer_token}"
            claimed.append(webhooks.Claimed(d.id, d.url, d.body.encode("utf-8"), headers))
    return webhooks.send_claimed(
        factory, NotificationDelivery, claimed, hosts=hosts, post=post, monotonic=monotonic, started=started
    )


__all__ = [
    "MAX_PER_OWNER",
    "NOTIFIED",
    "changed_events",
    "create_subscription",
    "delete_subscription",
    "deliver_due",
    "for_run",
    "get_subscription",
    "list_subscriptions",
    "read",
    "replace_subscription",
]
