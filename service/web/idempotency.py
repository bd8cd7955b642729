"""``Idempotency-Key``: the first request's response, stored in the database, replayed to repeats.

A key is scoped to the caller (the SHA-256 of its bearer token) and bound to the request
(method, path and the canonical JSON of the body).  :func:`begin` runs in its own unit
of work before the route, :func:`complete` or :func:`release` after it:

* new key → the request runs, its response is stored (``done``);
* same key, same request, done → the stored status, headers and body (no work);
* same key, another request → 422 ``idempotency-key-reused``;
* same key while the first request still runs → 409 ``idempotency-in-flight``.

Because the key row is inserted under a unique constraint (``scope, key``), concurrent
requests in any number of API processes agree on one owner: 50 identical requests make
one job.  Responses of 5xx and 429 are not stored (the key is released so the client can
retry).  An in-flight key whose request never finished (its process died) is taken over
after ``idempotency_lock_seconds``.
"""

from __future__ import annotations

import hashlib
import json
import re
from dataclasses import dataclass
from datetime import timedelta
from typing import Literal

from sqlalchemy import delete, select
from sqlalchemy.exc import IntegrityError

from service.store.db import SessionFactory, unit_of_work
from service.store.models import IdempotencyKey, utcnow

KEY_PATTERN = re.compile(r"^[\x21-\x7e]{1,200}$")

Outcome = Literal["new", "replay", "mismatch", "in_flight"]


@dataclass(frozen=True)
class Stored:
    status: int
    headers: dict[str, str]
    body: bytes


def request_hash(method: str, path: str, body: bytes) -> str:
    """SHA-256 of the request; a JSON body is canonicalised (key order and spacing do not matter)."""
    try:
        canonical = json.dumps(json.loads(body), sort_keys=True, separators=(",", ":")).encode() if body else b""
    except (ValueError, UnicodeDecodeError):
        canonical = body
    return hashlib.sha256(method.encode() + b" " + path.encode() + b"\n" + canonical).hexdigest()


def begin(
    factory: SessionFactory,
    *,
    scope: str,
    key: str,
    method: str,
    path: str,
    digest: str,
    lock_seconds: float,
    ttl_seconds: float,
) -> tuple[Outcome, Stored | None]:
    """Claim ``key`` for this request, or say why not (with the stored response to replay)."""
    for _ in range(3):
        try:
            with unit_of_work(factory) as session:
                now = utcnow()
                session.execute(delete(IdempotencyKey).where(IdempotencyKey.expires_at < now))
                row = session.scalars(
                    select(IdempotencyKey)
                    .where(IdempotencyKey.scope == scope, IdempotencyKey.key == key)
                    .with_for_update()
                ).first()
                if row is None:
                    session.add(
                        IdempotencyKey(
                            scope=scope,
                            key=key,
                            method=method,
                            path=path,
                            request_hash=digest,
                            state="in_flight",
                            locked_until=now + timedelta(seconds=lock_seconds),
                            expires_at=now + timedelta(seconds=ttl_seconds),
                        )
                    )
                    session.flush()
                    return "new", None
                if row.request_hash != digest:
                    return "mismatch", None
                if row.state == "done" and row.response_status is not None:
                    return "replay", Stored(
                        row.response_status, dict(row.response_headers or {}), (row.response_body or "").encode()
                    )
                if row.locked_until < now:  # the first request's process died: take the key over
                    row.locked_until = now + timedelta(seconds=lock_seconds)
                    return "new", None
                return "in_flight", None
        except IntegrityError:  # another request inserted the key first: look again
            continue
    return "in_flight", None


def complete(factory: SessionFactory, *, scope: str, key: str, response: Stored) -> None:
    """Store the response of the request that owns ``key``."""
    with unit_of_work(factory) as session:
        row = session.scalars(
            select(IdempotencyKey).where(IdempotencyKey.scope == scope, IdempotencyKey.key == key)
        ).first()
        if row is None:
            return
        row.state = "done"
        row.response_status = response.status
        row.response_headers = response.headers
        row.response_body = response.body.decode("utf-8", errors="replace")


def release(factory: SessionFactory, *, scope: str, key: str) -> None:
    """Forget ``key`` (the request failed in a way worth retrying)."""
    with unit_of_work(factory) as session:
        session.execute(delete(IdempotencyKey).where(IdempotencyKey.scope == scope, IdempotencyKey.key == key))


__all__ = ["KEY_PATTERN", "Stored", "begin", "complete", "release", "request_hash"]
