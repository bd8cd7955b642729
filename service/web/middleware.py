"""The pure ASGI middlewares in front of every route, each doing one thing.

:data:`STACK` lists them outermost first, as :func:`service.app.create_app` installs them;
for each HTTP request:

1. :class:`RequestId` — ``X-Request-ID``: the client's (when it is 1–128 of
   ``[A-Za-z0-9._-]``) or a new one; set in :data:`service.logs.request_id`, echoed in the
   response, and one access-log line when the request ends (method, path, route, status,
   duration) — at debug for a route declared polled (``service.web.deps.POLLED``: the
   dashboard's data, fetched every 2 s) unless it refused the request.
2. :class:`RecordMetrics` — ``microclear_http_requests_in_flight`` and the latency
   histogram by method, route template and status.
3. :class:`Authenticate` — the caller, from the ``Authorization`` header alone, before any
   body is read: a POST, PUT or PATCH to a route without a valid bearer token is refused at
   once (401 ``unauthorized``, 403 ``forbidden``; ``Connection: close``), so nobody without a
   token can make the service wait for a body.  The principal goes to the scope
   (:data:`PRINCIPAL`); routes still authorise in their own unit of work.
4. :class:`LimitBody` — a body above ``max_body_bytes`` (by Content-Length, or counted
   while reading) → 413 ``payload-too-large``; a body not whole within
   ``body_timeout_seconds`` → 408 ``request-timeout``.  It reads the body before
   :class:`ShedLoad` counts the request, so a client trickling a body holds no slot.
5. :class:`OneValueQuery` — a query parameter that takes one value given more than once
   (``?eventID=1&eventID=2``; FastAPI silently took the last) → 422 ``validation`` naming it.
6. :class:`RequireMediaType` — a body whose ``Content-Type`` the route does not read (by the
   route's ``requestBody`` in the OpenAPI document: ``application/json``, and ``text/csv`` on
   series uploads) → 415 ``unsupported-media-type`` naming the types it accepts (and
   ``Accept-Post`` / ``Accept-Patch``) with a hint for curl; without it FastAPI answered 422 "Input should be
   a valid dictionary".  A body with no ``Content-Type`` is refused the same way.
7. :class:`ShedLoad` — more than ``max_concurrent_requests`` authenticated requests in this
   process → 503 ``overloaded`` + Retry-After.  Only requests :class:`Authenticate` found a
   principal for are counted: unauthenticated ones are cheap refusals or public pages and
   never take a caller's slot (probes, ``/metrics`` and event streams are never shed).

Then FastAPI routes the request.  Per-route policies are declared on the route, not here:
the rate limit is a dependency (:mod:`service.web.ratelimit`), ``Idempotency-Key`` a route
class (:mod:`service.web.idempotency`); the exception handlers (:mod:`service.web.errors`)
turn errors into problems.  Every refusal here is a problem+json body.  Nothing here logs
a header or a body.
"""

from __future__ import annotations

import asyncio
import logging
import re
import threading
import time
import uuid
from collections import Counter
from collections.abc import Sequence
from types import UnionType
from typing import Annotated, Any, Union, get_args, get_origin
from urllib.parse import parse_qsl

from fastapi.routing import APIRoute, iter_route_contexts
from sqlalchemy.exc import SQLAlchemyError
from starlette.concurrency import run_in_threadpool
from starlette.responses import JSONResponse
from starlette.routing import BaseRoute, Match
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.logs import request_id
from service.problems import MEDIA_TYPE, problem_body
from service.web.errors import database_problem
from service.web.ratelimit import bearer_credentials

log = logging.getLogger("microclear.http")

#: the scope key a route sets to log its access lines at another level (service.web.deps.POLLED)
ACCESS_LOG_LEVEL = "microclear.access_log_level"

REQUEST_ID = re.compile(r"^[A-Za-z0-9._-]{1,128}$")
#: never shed: the probes and metrics (they must answer under load) and event streams (they last)
NEVER_SHED = re.compile(r"^/(healthz|readyz|metrics)$|/events$")
#: routes whose callers authenticate in the body, not with a bearer token (OAuth 2.0's token endpoint)
OWN_CREDENTIALS = re.compile(r"^/openadr3/3\.0\.1/auth/token$")


def _header(scope: Scope, name: bytes) -> str | None:
    for k, v in scope.get("headers", []):
        if k == name:
            return str(v.decode("latin-1"))
    return None


def _runtime(scope: Scope) -> Any:
    """The app's :class:`~service.web.runtime.Runtime` (None before the lifespan built it)."""
    return getattr(scope["app"].state, "runtime", None) if "app" in scope else None


#: request methods that get their own metrics label; any other (made up) method counts as "other"
KNOWN_METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"})


def _route_template(scope: Scope) -> str:
    """The matched route's path template (after the request), e.g. ``/clearings/{run_id}``."""
    return getattr(scope.get("route"), "path", None) or "unmatched"


def _shed(runtime: Any, reason: str) -> None:
    if runtime.metrics is not None:
        runtime.metrics.shed.labels(reason).inc()


def _refuse(status: int, slug: str, detail: str, headers: dict[str, str] | None = None, **extra: Any) -> JSONResponse:
    return JSONResponse(
        problem_body(status, slug, detail, **extra), status_code=status, media_type=MEDIA_TYPE, headers=headers
    )


class _StatusSend:
    """A ``send`` that remembers the response status (500 until a response starts) and may add headers."""

    def __init__(self, send: Send, headers: list[tuple[bytes, bytes]] | None = None) -> None:
        self.status = 500
        self._send = send
        self._headers = headers or []

    async def __call__(self, message: Message) -> None:
        if message["type"] == "http.response.start":
            self.status = int(message["status"])
            if self._headers:
                message["headers"] = [*message.get("headers", []), *self._headers]
        await self._send(message)


class _Middleware:
    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        await self.app(scope, receive, send)


class RequestId(_Middleware):
    """``X-Request-ID`` in and out, and the access log line."""

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        incoming = _header(scope, b"x-request-id")
        rid = incoming if incoming and REQUEST_ID.match(incoming) else uuid.uuid4().hex
        token = request_id.set(rid)
        started = time.perf_counter()
        send_with_id = _StatusSend(send, [(b"x-request-id", rid.encode())])
        try:
            await self.app(scope, receive, send_with_id)
        finally:
            status = send_with_id.status
            elapsed_ms = (time.perf_counter() - started) * 1000
            method, path = scope["method"], scope["path"]
            # a route declared a poll (service.web.deps.POLLED) logs its answers at debug, its refusals as usual
            level = int(scope.get(ACCESS_LOG_LEVEL, logging.INFO)) if status < 400 else logging.INFO
            log.log(
                level,
                "%s %s %d %.1f ms",
                method,
                path,
                status,
                elapsed_ms,
                extra={
                    "method": method,
                    "path": path,
                    "route": _route_template(scope),
                    "status": status,
                    "duration_ms": round(elapsed_ms, 2),
                },
            )
            request_id.reset(token)


class RecordMetrics(_Middleware):
    """Requests in flight and their latency by route template (when the app has metrics)."""

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        runtime = _runtime(scope) if scope["type"] == "http" else None
        metrics = getattr(runtime, "metrics", None)
        if metrics is None:
            await self.app(scope, receive, send)
            return
        started = time.perf_counter()
        send_status = _StatusSend(send)
        metrics.in_flight.inc()
        try:
            await self.app(scope, receive, send_status)
        finally:
            metrics.in_flight.dec()
            method = scope["method"] if scope["method"] in KNOWN_METHODS else "other"  # a bounded label set
            labels = (method, _route_template(scope), str(send_status.status))
            metrics.request_seconds.labels(*labels).observe(time.perf_counter() - started)


#: the scope key of the request's :class:`~service.domain.auth.Principal` (None: no valid token)
PRINCIPAL = "microclear.principal"
#: the methods whose body :class:`LimitBody` reads
BODY_METHODS = frozenset({"POST", "PUT", "PATCH"})


def _bearer_token(scope: Scope) -> str | None:
    """The bearer token of the ``Authorization`` header, however it is spelled (as the rate limit
    reads it: :func:`service.web.ratelimit.bearer_credentials`)."""
    value = _header(scope, b"authorization")
    token = None if value is None else bearer_credentials(value.encode("latin-1"))
    return None if token is None else token.decode("latin-1")


def _routed(scope: Scope) -> bool:
    """A route of the app matches the path and the method (else the router answers 404 / 405)."""
    app = scope.get("app")
    routes = getattr(getattr(app, "router", None), "routes", [])
    return any(route.matches(scope)[0] == Match.FULL for route in routes)


class Authenticate(_Middleware):
    """The caller from the headers, before the body: 401 / 403 at once for a body without a valid token."""

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        runtime = _runtime(scope) if scope["type"] == "http" else None
        if runtime is None or NEVER_SHED.search(scope["path"]) or OWN_CREDENTIALS.search(scope["path"]):
            await self.app(scope, receive, send)
            return
        token = _bearer_token(scope)
        principal = None
        if token is not None:
            try:
                principal = await run_in_threadpool(runtime.principal_of, token)
            except SQLAlchemyError as exc:
                body, headers = database_problem(exc)
                await JSONResponse(body, status_code=body["status"], media_type=MEDIA_TYPE, headers=headers)(
                    scope, receive, send
                )
                return
        scope[PRINCIPAL] = principal
        if principal is None and scope["method"] in BODY_METHODS and _routed(scope):
            _shed(runtime, "unauthenticated")
            # 401 with the challenge for a missing and for an unknown token alike (a valid token without
            # the right is the route's 403): the same answers as service.domain.auth gives after the body
            detail = (
                "send `Authorization: Bearer <token>`"
                if token is None
                else "the bearer token is not valid: unknown, rotated, or of a removed agent (tokens are stored "
                "hashed and shown once; the admin can issue a new one)"
            )
            refusal = _refuse(401, "unauthorized", detail, {"Connection": "close", "WWW-Authenticate": "Bearer"})
            await refusal(scope, receive, send)
            return
        await self.app(scope, receive, send)


class ShedLoad(_Middleware):
    """503 ``overloaded`` beyond ``max_concurrent_requests`` authenticated requests at once in this process."""

    def __init__(self, app: ASGIApp) -> None:
        super().__init__(app)
        self._in_flight = 0
        self._lock = threading.Lock()

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        runtime = _runtime(scope) if scope["type"] == "http" else None
        if runtime is None or NEVER_SHED.search(scope["path"]) or scope.get(PRINCIPAL) is None:
            await self.app(scope, receive, send)  # unauthenticated: a refusal or a public page, no slot
            return
        limit = runtime.settings.max_concurrent_requests
        with self._lock:
            busy = self._in_flight >= limit
            if not busy:
                self._in_flight += 1
        if busy:
            _shed(runtime, "overloaded")
            refusal = _refuse(
                503,
                "overloaded",
                f"more than max_concurrent_requests = {limit} requests at once; retry",
                {"Retry-After": "1"},
                limit="max_concurrent_requests",
            )
            await refusal(scope, receive, send)
            return
        try:
            await self.app(scope, receive, send)
        finally:
            with self._lock:
                self._in_flight -= 1


class LimitBody(_Middleware):
    """413 ``payload-too-large`` for a body above ``max_body_bytes``.

    A declared Content-Length above the limit is refused at once; a POST, PUT or PATCH body
    is read (and counted) here, then handed on whole to the route.
    """

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        runtime = _runtime(scope) if scope["type"] == "http" else None
        if runtime is None:
            await self.app(scope, receive, send)
            return
        limit = runtime.settings.max_body_bytes
        length = _header(scope, b"content-length")
        declared_too_large = length is not None and length.isdigit() and int(length) > limit
        if not declared_too_large and scope["method"] not in ("POST", "PUT", "PATCH"):
            await self.app(scope, receive, send)
            return
        try:
            body = (
                None if declared_too_large else await _read_body(limit, receive, runtime.settings.body_timeout_seconds)
            )
        except TimeoutError:
            _shed(runtime, "slow_body")
            timeout = runtime.settings.body_timeout_seconds
            refusal = _refuse(
                408,
                "request-timeout",
                f"the request body did not arrive within body_timeout_seconds = {timeout:g} s "
                "(MICROCLEAR_BODY_TIMEOUT_SECONDS)",
                {"Connection": "close"},
                limit="body_timeout_seconds",
            )
            await refusal(scope, receive, send)
            return
        if body is None:
            _shed(runtime, "too_large")
            refusal = _refuse(
                413,
                "payload-too-large",
                f"the request body is larger than max_body_bytes = {limit} bytes (MICROCLEAR_MAX_BODY_BYTES)",
                limit="max_body_bytes",
                max=limit,
            )
            await refusal(scope, receive, send)
            return
        sent = False

        async def replay_receive() -> Message:
            nonlocal sent
            if not sent:
                sent = True
                return {"type": "http.request", "body": body, "more_body": False}
            return await receive()

        await self.app(scope, replay_receive, send)


async def _read_body(limit: int, receive: Receive, timeout: float) -> bytes | None:
    """The whole body, or None as soon as it is longer than ``limit`` bytes; ``TimeoutError``
    when it has not arrived whole within ``timeout`` seconds (a client trickling bytes)."""
    chunks: list[bytes] = []
    size = 0
    deadline = time.monotonic() + timeout
    while True:
        message = await asyncio.wait_for(receive(), timeout=max(0.0, deadline - time.monotonic()))
        if message["type"] == "http.disconnect":
            return b"".join(chunks)
        chunk = message.get("body", b"")
        size += len(chunk)
        if size > limit:
            return None
        chunks.append(chunk)
        if not message.get("more_body", False):
            return b"".join(chunks)


def _media_type(value: str) -> str:
    return value.split(";", 1)[0].strip().lower()


def _accepts(accepted: frozenset[str], media_type: str) -> bool:
    """Whether a route reading ``accepted`` reads a body of ``media_type`` (FastAPI reads any
    ``application/*+json`` as JSON)."""
    if media_type in accepted:
        return True
    return "application/json" in accepted and media_type.startswith("application/") and media_type.endswith("+json")


#: (method, path pattern) → the media types the route's body may have
_BodyTable = list[tuple[str, re.Pattern[str], frozenset[str]]]


def _path_pattern(path_format: str) -> re.Pattern[str]:
    """A route's path template (``/clearings/{run_id}``) as a pattern of the paths it serves."""
    return re.compile("^" + re.sub(r"\\\{[^/]+?\\\}", "[^/]+", re.escape(path_format)) + "$")


def body_table(routes: Sequence[BaseRoute]) -> _BodyTable:
    """The media types each documented route of the app's ``routes`` reads its body in, as its
    ``requestBody`` in the OpenAPI document names them (FastAPI's: the body parameter's media
    type, merged with the route's ``openapi_extra``), with the included routers' prefixes (FastAPI's
    ``iter_route_contexts``, as its OpenAPI document walks them): building the whole document for
    it took 0.49 s of CPU at an app's first request with a body, that request now 0.07 s."""
    table: _BodyTable = []
    for route in iter_route_contexts(routes):
        if not isinstance(route.original_route, APIRoute) or not route.include_in_schema:
            continue
        media: set[str] = set()
        if route.body_field is not None:
            media.add(_media_type(route.body_field.field_info.media_type))
        extra = ((route.openapi_extra or {}).get("requestBody") or {}).get("content") or {}
        media.update(_media_type(k) for k in extra)
        if media and route.path_format:
            pattern = _path_pattern(route.path_format)
            for method in sorted((route.methods or set()) & {"POST", "PUT", "PATCH"}):
                table.append((method, pattern, frozenset(media)))
    return table


#: (method, path pattern, the query parameters that take one value) of each route
_QueryTable = list[tuple[str, "re.Pattern[str]", frozenset[str]]]


def _takes_many(annotation: Any) -> bool:
    """A parameter annotated as a list (``list[str] | None`` too) takes the query name repeated."""
    origin = get_origin(annotation)
    if origin is Annotated:
        return _takes_many(get_args(annotation)[0])
    if origin in (Union, UnionType):
        return any(_takes_many(a) for a in get_args(annotation) if a is not type(None))
    return origin in (list, tuple, set, frozenset) or annotation in (list, tuple, set, frozenset)


def _one_value_params(dependant: Any) -> set[str]:
    names = {f.alias for f in dependant.query_params if not _takes_many(f.field_info.annotation)}
    for sub in dependant.dependencies:
        names |= _one_value_params(sub)
    return names


def query_table(routes: Sequence[BaseRoute]) -> _QueryTable:
    """The query parameters of each route that take one value (its own and its dependencies')."""
    table: _QueryTable = []
    for route in iter_route_contexts(routes):
        if not isinstance(route.original_route, APIRoute) or not route.path_format:
            continue
        names = frozenset(_one_value_params(route.original_route.dependant))
        if names:
            pattern = _path_pattern(route.path_format)
            for method in sorted(route.methods or ()):
                table.append((method, pattern, names))
    return table


class OneValueQuery(_Middleware):
    """422 ``validation`` for a query parameter that takes one value given more than once, naming it
    (:func:`query_table`, built at the first request with a repeated name)."""

    def __init__(self, app: ASGIApp) -> None:
        super().__init__(app)
        self._table: _QueryTable | None = None

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        query = scope.get("query_string", b"") if scope["type"] == "http" else b""
        if b"&" not in query or "app" not in scope:
            await self.app(scope, receive, send)
            return
        counts = Counter(name for name, _ in parse_qsl(query.decode("latin-1"), keep_blank_values=True))
        repeated = {n for n, k in counts.items() if k > 1}
        if repeated:
            if self._table is None:
                self._table = query_table(scope["app"].routes)
            for method, pattern, once in self._table:
                if method == scope["method"] and pattern.match(scope["path"]):
                    wrong = sorted(repeated & once)
                    if wrong:
                        name = wrong[0]
                        refusal = _refuse(
                            422,
                            "validation",
                            f"query parameter `{name}` is given {counts[name]} times; it takes one value",
                            field=name,
                            rule="one-value",
                        )
                        await refusal(scope, receive, send)
                        return
                    break
        await self.app(scope, receive, send)


class RequireMediaType(_Middleware):
    """415 ``unsupported-media-type`` for a body the route cannot read, naming what it reads
    (:func:`body_table`, built at the first request with a body)."""

    def __init__(self, app: ASGIApp) -> None:
        super().__init__(app)
        self._table: _BodyTable | None = None

    def _accepted(self, scope: Scope) -> frozenset[str] | None:
        if self._table is None:
            self._table = body_table(scope["app"].routes)
        for method, pattern, accepted in self._table:
            if method == scope["method"] and pattern.match(scope["path"]):
                return accepted
        return None

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or scope["method"] not in ("POST", "PUT", "PATCH") or "app" not in scope:
            await self.app(scope, receive, send)
            return
        content_type = _header(scope, b"content-type")
        length = _header(scope, b"content-length")
        has_body = _header(scope, b"transfer-encoding") is not None or (length is not None and length != "0")
        accepted = self._accepted(scope) if has_body else None
        if accepted is None or (content_type is not None and _accepts(accepted, _media_type(content_type))):
            await self.app(scope, receive, send)
            return
        names = " or ".join(sorted(accepted))
        sent = "no Content-Type" if content_type is None else repr(_media_type(content_type))
        hint = (
            "send e.g. `-H 'Content-Type: application/json'` with curl (-d alone sends "
            "application/x-www-form-urlencoded)"
            if "application/json" in accepted
            else f"send e.g. `-H 'Content-Type: {sorted(accepted)[0]}'` with curl"
        )
        refusal = _refuse(
            415,
            "unsupported-media-type",
            f"{scope['method']} {scope['path']} reads a body of Content-Type {names}, not {sent}; {hint}",
            # Accept-Patch (RFC 5789) and Accept-Post (W3C LDP) name what the route reads; PUT has no such header
            {f"Accept-{scope['method'].capitalize()}": ", ".join(sorted(accepted))}
            if scope["method"] != "PUT"
            else None,
            field="Content-Type",
            accepted=sorted(accepted),
        )
        await refusal(scope, receive, send)


#: the middlewares, outermost first
#: (the body is read before a slot is taken: a client trickling its body holds no slot)
#: (the caller is known from the headers before the body is read: no token, no waiting for a body)
STACK: tuple[type[_Middleware], ...] = (
    RequestId,
    RecordMetrics,
    Authenticate,
    LimitBody,
    OneValueQuery,
    RequireMediaType,
    ShedLoad,
)

__all__ = [
    "PRINCIPAL",
    "STACK",
    "Authenticate",
    "LimitBody",
    "OneValueQuery",
    "RecordMetrics",
    "RequestId",
    "RequireMediaType",
    "ShedLoad",
]
