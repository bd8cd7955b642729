"""``Idempotency-Key``, declared on the route: ``APIRouter(route_class=IdempotentRoute)``.

A request that carries the header on such a route is answered once; repeats get the
first response (status, ``Content-Type``, ``Location`` and body) back with
``Idempotent-Replayed: true``.  A key is scoped to the caller (the SHA-256 of its bearer
token, :func:`service.web.ratelimit.caller_key`) and bound to the request (method, path
and the canonical JSON of the body).  :class:`IdempotentRoute` wraps the route's handler:

* new key → the key row is claimed (``in_flight``) in its own unit of work, the route runs
  (its dependencies too: the rate limit, the bearer token), its response is stored (``done``);
* same key, same request, done → the stored response (the route does not run); a clearing's
  stored 200 or 202 → its run as it is now, summary or schedules as the repeat asks
  (``?include=schedules``);
* same key, another request → 422 ``idempotency-key-reused``;
* same key while the first request still runs → 409 ``idempotency-in-flight`` + Retry-After;
  except a clearing: its request binds the key to the run it queued (in the same unit of work),
  so a repeat — even after the first request's process died — answers with that run (200 once
  it finished, 202 + Location while pending), never queues a second one.

Because the key row is inserted under a unique constraint (``scope, key``), concurrent
requests in any number of API processes agree on one owner: 50 identical requests make
one job.  Answers of 5xx and 429 are not stored (the key is released so the client can
retry); other errors (4xx) are answers and are replayed.  An in-flight key whose request
never finished (its process died) is taken over after ``idempotency_lock_seconds``; keys
expire after ``idempotency_ttl_seconds``.  The queries are in
:mod:`service.store.repository` (section "idempotency keys").

No usable secret is stored: a registration's answer is stored with its ``token`` set to null.
The admin's repeat gets a fresh token for the agent, which revokes the first; a repeat by the
enrollment key — which every building of the community holds — gets 409 ``registration-replayed``
(the token was shown once; the admin issues a new one), and the enrollment key's registration keys
are bound to the body too, so another body under someone's key is a new request, not a 422 that
says the key exists (issue 31, finding 5).

The routes: ``POST /clear``, agent registration and ``PUT …/forecast``;
``tests/api/test_policies.py`` fails when one of them loses the route class.
"""

from __future__ import annotations

import hashlib
import hmac
import inspect
import json
import logging
import re
from collections.abc import Callable, Coroutine
from typing import Any

from fastapi import Request, Response
from fastapi.routing import APIRoute
from sqlalchemy.exc import IntegrityError, SQLAlchemyError
from sqlalchemy.orm import Session

import service.domain.runs as runs
import service.store.repository as repo
from microclear_client.enums import JobStatus
from microclear_client.models import RunRead
from service.domain.auth import authenticate, hash_token, new_token
from service.problems import ProblemError
from service.web.ratelimit import bearer_credentials, caller_key
from service.web.runtime import Runtime

log = logging.getLogger("microclear.http")

KEY_PATTERN = re.compile(r"^[\x21-\x7e]{1,200}$")
RUN_LOCATION = re.compile(r"/clearings/(\d+)")
#: the response headers a replay repeats
KEPT_HEADERS = ("content-type", "location")

Handler = Callable[[Request], Coroutine[Any, Any, Response]]


def request_hash(method: str, path: str, body: bytes) -> str:
    """SHA-256 of the request; a JSON body is canonicalised (key order and spacing do not matter)."""
    try:
        canonical = json.dumps(json.loads(body), sort_keys=True, separators=(",", ":")).encode() if body else b""
    except (ValueError, UnicodeDecodeError):
        canonical = body
    return hashlib.sha256(method.encode() + b" " + path.encode() + b"\n" + canonical).hexdigest()


class IdempotentRoute(APIRoute):
    """A route on which a repeated ``Idempotency-Key`` gets the first answer (see the module)."""

    def get_route_handler(self) -> Handler:
        handler = super().get_route_handler()

        async def idempotent_handler(request: Request) -> Response:
            key = request.headers.get("idempotency-key")
            if key is None:
                return await handler(request)
            return await _answer_once(request, key, handler)

        return idempotent_handler


async def _answer_once(request: Request, key: str, handler: Handler) -> Response:
    if not KEY_PATTERN.match(key):
        raise ProblemError(
            422,
            "validation",
            "Idempotency-Key: 1 to 200 printable ASCII characters",
            errors=[{"loc": ["header", "Idempotency-Key"], "msg": "invalid key", "type": "value_error"}],
        )
    runtime: Runtime = request.app.state.runtime
    who = caller_key(request.scope)
    method, path = request.method, request.scope["path"]
    digest = request_hash(method, path, await request.body())
    admin = _is_admin(request, runtime)
    if not admin and method == "POST" and REGISTRATION.match(path):
        # every building holds the enrollment key: its keys are also bound to the body, so another
        # body under someone's key is a new request, not a 422 that says the key exists
        who = hashlib.sha256(f"{who}:{digest}".encode()).hexdigest()  # 64 characters, as every scope
    outcome, stored = await _claim(runtime, who, key, method, path, digest)
    if outcome == "mismatch":
        raise ProblemError(
            422,
            "idempotency-key-reused",
            f"Idempotency-Key {key!r} was used with another request (method, path or body differ)",
            field="Idempotency-Key",
        )
    if outcome == "in_flight":
        raise ProblemError(
            409,
            "idempotency-in-flight",
            f"a request with Idempotency-Key {key!r} is still being processed; retry shortly",
            retry_after=1,
        )
    if outcome == "bound" and stored is not None:
        return await _run_answer(request, runtime, int(stored.headers[repo.RUN_HEADER]))
    if outcome == "replay" and stored is not None and (run_id := _answered_run(path, stored)) is not None:
        return await _run_answer(request, runtime, run_id)
    if outcome == "replay" and stored is not None:
        headers = {k: v for k, v in stored.headers.items() if k != REISSUE}
        body = stored.body
        if REISSUE in stored.headers:  # the first answer carried a token, never stored
            if not admin:  # the enrollment key is shared: a repeat never mints a building's token
                raise _registered_already(stored)
            body = await _reissued(runtime, stored)
        return Response(body, status_code=stored.status, headers={**headers, "Idempotent-Replayed": "true"})

    try:
        response = await handler(request)
    except BaseException as exc:
        handled = await _handled(request, exc)
        if handled is None:  # an unexpected error (500) or a cancelled request: let the client retry
            await runtime.run(lambda s: repo.release_idempotency_key(s, scope=who, key=key))
            raise
        response = handled
    await _record(runtime, who, key, response)
    return response


def request_key(request: Request) -> tuple[str, str] | None:
    """(scope, key) of the request's Idempotency-Key, if it has a valid one (for a route that
    binds its key to what it created, :func:`service.store.repository.bind_idempotency_key`)."""
    key = request.headers.get("idempotency-key")
    if key is None or not KEY_PATTERN.match(key):
        return None
    return caller_key(request.scope), key


def _answered_run(path: str, stored: repo.StoredResponse) -> int | None:
    """The run a stored ``POST /clear`` answer (200 or 202) named in its Location (None: another
    route, or a problem)."""
    if path != "/clear" or stored.status not in (200, 202):
        return None
    found = RUN_LOCATION.fullmatch(stored.headers.get("location", ""))
    return None if found is None else int(found.group(1))


async def _run_answer(request: Request, runtime: Runtime, run_id: int) -> Response:
    """The answer for a key bound to a clearing run: the run as its caller may see it — 200 once
    it finished (or its problem if it failed), 202 with its Location while it is pending."""
    token = bearer_credentials(request.headers.get("authorization", "").encode("latin-1"))
    secret = None if token is None else token.decode("latin-1")

    schedules = request.query_params.get("include") == "schedules"

    def read(session: Session) -> RunRead:
        p = authenticate(session, secret, runtime.admin_token)
        return runs.read_run(session, p, run_id, schedules=schedules)

    run = await runtime.run_read(read)
    location = f"/clearings/{run_id}"
    if run.status == JobStatus.FAILED and run.failure:
        raise ProblemError.from_dict(run.failure, detail="the clearing failed", run_id=run_id, location=location)
    status = 200 if run.status == JobStatus.SUCCEEDED else 202
    headers = {"Location": location, "Idempotent-Replayed": "true"}
    return Response(run.model_dump_json(), status_code=status, headers=headers, media_type="application/json")


async def _claim(
    runtime: Runtime, who: str, key: str, method: str, path: str, digest: str
) -> tuple[repo.IdempotencyOutcome, repo.StoredResponse | None]:
    settings = runtime.settings
    lock_seconds = max(settings.idempotency_lock_seconds, settings.wait_timeout_seconds + 30)
    for _ in range(3):
        try:
            return await runtime.run(
                lambda s: repo.claim_idempotency_key(
                    s,
                    scope=who,
                    key=key,
                    method=method,
                    path=path,
                    digest=digest,
                    lock_seconds=lock_seconds,
                    ttl_seconds=settings.idempotency_ttl_seconds,
                )
            )
        except IntegrityError:  # another request inserted the key first: look again
            continue
    return "in_flight", None


async def _handled(request: Request, exc: BaseException) -> Response | None:
    """The answer the app's exception handlers give for ``exc`` (a problem, a validation
    error...), or None when only the catch-all would (it logs and answers 500)."""
    for cls in type(exc).__mro__:
        if cls in (Exception, BaseException):
            return None
        handler = request.app.exception_handlers.get(cls)
        if handler is not None:
            response = handler(request, exc)
            return await response if inspect.isawaitable(response) else response  # type: ignore[no-any-return]
    return None


#: a stored header (never sent) marking an answer whose agent token was taken out before storing
REISSUE = "x-microclear-reissue-token"
#: the registration route, whose callers (the enrollment key) are every building of a community
REGISTRATION = re.compile(r"^/communities/[^/]+/agents$")


def _is_admin(request: Request, runtime: Runtime) -> bool:
    token = bearer_credentials(request.headers.get("authorization", "").encode("latin-1"))
    return token is not None and hmac.compare_digest(token.decode("latin-1"), runtime.admin_token)


def _registered_already(stored: repo.StoredResponse) -> ProblemError:
    """409 for a repeated registration by a non-admin: the token was shown once, to the first."""
    agent = json.loads(stored.body).get("id")
    return ProblemError(
        409,
        "conflict",
        f"this registration was already made (agent {agent}); its token was shown once, in the first answer, and "
        f"is not issued again to the enrollment key: the admin issues a new one (POST …/agents/{agent}/token)",
        rule="registration-replayed",
        agent_id=agent,
    )


def _without_token(body: bytes) -> bytes | None:
    """The JSON answer with its secret ``token`` set to null, or None when it carries none."""
    try:
        data = json.loads(body)
    except ValueError:
        return None
    if not isinstance(data, dict) or not isinstance(data.get("token"), str) or not isinstance(data.get("id"), int):
        return None
    return json.dumps({**data, "token": None}, ensure_ascii=False, separators=(",", ":")).encode()


async def _reissued(runtime: Runtime, stored: repo.StoredResponse) -> bytes:
    """The stored registration answer with a fresh token for its agent; the first token is
    revoked (no usable secret is ever stored, so a repeat cannot get the first one back)."""
    data = json.loads(stored.body)
    token = new_token()
    found = await runtime.run(lambda s: repo.set_agent_token_hash(s, int(data["id"]), hash_token(token)))
    if not found:
        raise ProblemError(
            409, "conflict", f"the agent this request registered (id {data['id']}) was deleted since", field="token"
        )
    return json.dumps({**data, "token": token}, ensure_ascii=False, separators=(",", ":")).encode()


async def _record(runtime: Runtime, who: str, key: str, response: Response) -> None:
    """Store the answer for repeats; forget the key after a 5xx or a 429 (worth retrying).  An
    answer that carries an agent token is stored without it (see :func:`_reissued`)."""
    status = response.status_code
    body = getattr(response, "body", None)
    try:
        if status >= 500 or status == 429 or not isinstance(body, bytes):
            await runtime.run(lambda s: repo.release_idempotency_key(s, scope=who, key=key))
            return
        headers = {k: v for k, v in response.headers.items() if k in KEPT_HEADERS}
        redacted = _without_token(body)
        if redacted is not None:
            body, headers = redacted, {**headers, REISSUE: "agent"}
        stored = repo.StoredResponse(status, headers, body)
        await runtime.run(lambda s: repo.complete_idempotency_key(s, scope=who, key=key, response=stored))
    except SQLAlchemyError:
        log.warning("Idempotency-Key: the response could not be stored; the key expires after its lock")


__all__ = ["KEY_PATTERN", "IdempotentRoute", "request_hash", "request_key"]
