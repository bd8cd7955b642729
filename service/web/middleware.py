"""The ASGI guard in front of every route: request id, access log and latency, load shedding,
body size, per-token rate limit and ``Idempotency-Key``.

In order, for each HTTP request:

1. ``X-Request-ID``: the client's (when it is 1–128 of ``[A-Za-z0-9._-]``) or a new one; set
   in :data:`service.logs.request_id` and echoed in the response.
2. More than ``max_concurrent_requests`` in this process → 503 ``overloaded`` + Retry-After.
3. A body above ``max_body_bytes`` (by Content-Length, or counted while reading) → 413.
4. ``POST /clear``, agent registration, ``POST /communities`` and ``/admin/*`` take a token
   from the caller's bucket (``rate_limit_per_second``, ``rate_limit_burst``) → else 429 +
   Retry-After.
5. ``Idempotency-Key`` on ``POST /clear``, agent registration and forecast upload: see
   :mod:`service.web.idempotency`.

Every refusal is a problem+json body.  Nothing here logs a header or a body.
"""

from __future__ import annotations

import hashlib
import logging
import math
import re
import threading
import time
import uuid
from collections.abc import Awaitable, Callable, MutableMapping
from typing import Any

from anyio import to_thread
from sqlalchemy.exc import SQLAlchemyError
from starlette.responses import JSONResponse, Response

import service.web.idempotency as idempotency
from service.logs import request_id
from service.problems import MEDIA_TYPE, problem_body

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

log = logging.getLogger("microclear.http")

REQUEST_ID = re.compile(r"^[A-Za-z0-9._-]{1,128}$")
#: routes that are never shed (probes, metrics) or that stream for long (server-sent events)
UNGUARDED = re.compile(r"^/(healthz|readyz|metrics)$|/events$")
RATE_LIMITED = re.compile(r"^(POST /clear|POST /communities|POST /communities/[^/]+/agents|[A-Z]+ /admin/.*)$")
IDEMPOTENT = re.compile(r"^(POST /clear|POST /communities/[^/]+/agents|PUT /communities/[^/]+/agents/[^/]+/forecast)$")


def _problem(status: int, slug: str, detail: str, headers: dict[str, str] | None = None, **extra: Any) -> Response:
    return JSONResponse(
        problem_body(status, slug, detail, **extra), status_code=status, media_type=MEDIA_TYPE, headers=headers
    )


class TokenBuckets:
    """Per-caller token buckets (in this process): ``rate`` tokens a second, at most ``burst``."""

    def __init__(self, rate: float, burst: int) -> None:
        self.rate = rate
        self.burst = float(burst)
        self._buckets: dict[str, tuple[float, float]] = {}
        self._lock = threading.Lock()

    def take(self, who: str) -> float:
        """0 when a token was taken; else the seconds until one is available."""
        now = time.monotonic()
        with self._lock:
            tokens, last = self._buckets.get(who, (self.burst, now))
            tokens = min(self.burst, tokens + (now - last) * self.rate)
            if tokens >= 1.0:
                self._buckets[who] = (tokens - 1.0, now)
                wait = 0.0
            else:
                self._buckets[who] = (tokens, now)
                wait = (1.0 - tokens) / self.rate
            if len(self._buckets) > 10_000:  # forget callers whose bucket is full again
                horizon = self.burst / self.rate
                self._buckets = {k: v for k, v in self._buckets.items() if now - v[1] < horizon}
        return wait


def caller_scope(scope: Scope) -> str:
    """SHA-256 of the bearer token (the caller), or of the client address without one."""
    auth = b""
    for name, value in scope.get("headers", []):
        if name == b"authorization":
            auth = value
            break
    if auth:
        return hashlib.sha256(auth).hexdigest()
    client = scope.get("client") or ("?", 0)
    return hashlib.sha256(f"anonymous:{client[0]}".encode()).hexdigest()


def _header(scope: Scope, name: bytes) -> str | None:
    for k, v in scope.get("headers", []):
        if k == name:
            return str(v.decode("latin-1"))
    return None


class Guard:
    """The pure ASGI middleware (added once, in :func:`service.app.create_app`)."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app
        self._in_flight = 0
        self._lock = threading.Lock()
        self._buckets: TokenBuckets | None = None

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        runtime = getattr(scope["app"].state, "runtime", None) if "app" in scope else None
        incoming = _header(scope, b"x-request-id")
        rid = incoming if incoming and REQUEST_ID.match(incoming) else uuid.uuid4().hex
        token = request_id.set(rid)
        started = time.perf_counter()
        status_box = [500]

        async def send_with_id(message: Message) -> None:
            if message["type"] == "http.response.start":
                status_box[0] = int(message["status"])
                message.setdefault("headers", [])
                message["headers"] = [*message["headers"], (b"x-request-id", rid.encode())]
            await send(message)

        metrics = getattr(runtime, "metrics", None) if runtime is not None else None
        if metrics is not None:
            metrics.in_flight.inc()
        try:
            if runtime is None:
                await self.app(scope, receive, send_with_id)
            else:
                await self._guarded(runtime, scope, receive, send_with_id)
        finally:
            elapsed = time.perf_counter() - started
            route = scope.get("route")
            template = getattr(route, "path", None) or "unmatched"
            if metrics is not None:
                metrics.in_flight.dec()
                metrics.request_seconds.labels(scope["method"], template, str(status_box[0])).observe(elapsed)
            log.info(
                "%s %s %d %.1f ms",
                scope["method"],
                scope["path"],
                status_box[0],
                elapsed * 1000,
                extra={
                    "method": scope["method"],
                    "path": scope["path"],
                    "route": template,
                    "status": status_box[0],
                    "duration_ms": round(elapsed * 1000, 2),
                },
            )
            request_id.reset(token)

    def _shed(self, runtime: Any, reason: str) -> None:
        if runtime.metrics is not None:
            runtime.metrics.shed.labels(reason).inc()

    async def _guarded(self, runtime: Any, scope: Scope, receive: Receive, send: Send) -> None:
        settings = runtime.settings
        path, method = scope["path"], scope["method"]
        if UNGUARDED.search(path):
            await self.app(scope, receive, send)
            return
        with self._lock:
            if self._in_flight >= settings.max_concurrent_requests:
                busy = True
            else:
                busy = False
                self._in_flight += 1
        if busy:
            self._shed(runtime, "overloaded")
            await _problem(
                503,
                "overloaded",
                f"more than max_concurrent_requests = {settings.max_concurrent_requests} requests at once; retry",
                {"Retry-After": "1"},
                limit="max_concurrent_requests",
            )(scope, receive, send)
            return
        try:
            await self._limited(runtime, scope, receive, send, f"{method} {path}")
        finally:
            with self._lock:
                self._in_flight -= 1

    async def _read_body(self, limit: int, receive: Receive) -> bytes | None:
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] == "http.disconnect":
                return b"".join(chunks)
            chunk = message.get("body", b"")
            size += len(chunk)
            if size > limit:
                return None
            chunks.append(chunk)
            if not message.get("more_body", False):
                return b"".join(chunks)

    async def _limited(self, runtime: Any, scope: Scope, receive: Receive, send: Send, route: str) -> None:
        settings = runtime.settings
        limit = settings.max_body_bytes
        too_large = _problem(
            413,
            "payload-too-large",
            f"the request body is larger than max_body_bytes = {limit} bytes (MICROCLEAR_MAX_BODY_BYTES)",
            limit="max_body_bytes",
            max=limit,
        )
        length = _header(scope, b"content-length")
        if length is not None and length.isdigit() and int(length) > limit:
            self._shed(runtime, "too_large")
            await too_large(scope, receive, send)
            return
        body = b""
        if scope["method"] in ("POST", "PUT", "PATCH"):
            got = await self._read_body(limit, receive)
            if got is None:
                self._shed(runtime, "too_large")
                await too_large(scope, receive, send)
                return
            body = got
        who = caller_scope(scope)
        if RATE_LIMITED.match(route):
            if self._buckets is None:
                self._buckets = TokenBuckets(settings.rate_limit_per_second, settings.rate_limit_burst)
            wait = self._buckets.take(who)
            if wait > 0:
                self._shed(runtime, "rate_limited")
                await _problem(
                    429,
                    "rate-limited",
                    f"more than {settings.rate_limit_per_second:g} requests a second (burst "
                    f"{settings.rate_limit_burst}) on this route for this token; retry after {wait:.2f} s",
                    {"Retry-After": str(max(1, math.ceil(wait)))},
                    limit="rate_limit_per_second",
                )(scope, receive, send)
                return

        sent = False

        async def replay_receive() -> Message:
            nonlocal sent
            if not sent:
                sent = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        key = _header(scope, b"idempotency-key")
        if key is None or not IDEMPOTENT.match(route):
            await self.app(scope, replay_receive, send)
            return
        await self._idempotent(runtime, scope, replay_receive, send, who, key, body)

    async def _idempotent(
        self, runtime: Any, scope: Scope, receive: Receive, send: Send, who: str, key: str, body: bytes
    ) -> None:
        settings = runtime.settings
        if not idempotency.KEY_PATTERN.match(key):
            await _problem(
                422,
                "validation",
                "Idempotency-Key: 1 to 200 printable ASCII characters",
                errors=[{"loc": ["header", "Idempotency-Key"], "msg": "invalid key", "type": "value_error"}],
            )(scope, receive, send)
            return
        digest = idempotency.request_hash(scope["method"], scope["path"], body)
        try:
            outcome, stored = await to_thread.run_sync(
                lambda: idempotency.begin(
                    runtime.factory,
                    scope=who,
                    key=key,
                    method=scope["method"],
                    path=scope["path"],
                    digest=digest,
                    lock_seconds=max(settings.idempotency_lock_seconds, settings.wait_timeout_seconds + 30),
                    ttl_seconds=settings.idempotency_ttl_seconds,
                )
            )
        except SQLAlchemyError as exc:
            from service.web.errors import database_problem

            problem, headers = database_problem(exc)
            await JSONResponse(problem, status_code=problem["status"], media_type=MEDIA_TYPE, headers=headers)(
                scope, receive, send
            )
            return
        if outcome == "mismatch":
            await _problem(
                422,
                "idempotency-key-reused",
                f"Idempotency-Key {key!r} was used with another request (method, path or body differ)",
                field="Idempotency-Key",
            )(scope, receive, send)
            return
        if outcome == "in_flight":
            await _problem(
                409,
                "idempotency-in-flight",
                f"a request with Idempotency-Key {key!r} is still being processed; retry shortly",
                {"Retry-After": "1"},
            )(scope, receive, send)
            return
        if outcome == "replay" and stored is not None:
            headers = {**stored.headers, "Idempotent-Replayed": "true"}
            await Response(stored.body, status_code=stored.status, headers=headers)(scope, receive, send)
            return

        start: dict[str, Any] = {}
        chunks: list[bytes] = []

        async def recording_send(message: Message) -> None:
            if message["type"] == "http.response.start":
                start.update(message)
            elif message["type"] == "http.response.body":
                chunks.append(message.get("body", b""))
            await send(message)

        try:
            await self.app(scope, receive, recording_send)
        except BaseException:
            await to_thread.run_sync(lambda: idempotency.release(runtime.factory, scope=who, key=key))
            raise
        status = int(start.get("status", 500))
        keep = {"content-type", "location"}
        headers = {
            k.decode("latin-1"): v.decode("latin-1")
            for k, v in start.get("headers", [])
            if k.decode("latin-1").lower() in keep
        }

        def finish() -> None:
            if status >= 500 or status == 429:
                idempotency.release(runtime.factory, scope=who, key=key)
            else:
                idempotency.complete(
                    runtime.factory, scope=who, key=key, response=idempotency.Stored(status, headers, b"".join(chunks))
                )

        try:
            await to_thread.run_sync(finish)
        except SQLAlchemyError:
            log.warning("Idempotency-Key: the response could not be stored; the key expires after its lock")


__all__ = ["Guard", "TokenBuckets", "caller_scope"]
