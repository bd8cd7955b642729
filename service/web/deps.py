"""Dependencies as aliases: the runtime, the bearer token, and the caller's unit of work.

Every route that touches the database does it in exactly one unit of work on one worker
thread: :meth:`Caller.read` / :meth:`Caller.write` authenticate the token and run the
route's work in the same session, committed before the thread returns.  (A ``def``
dependency chain — a session, then the principal, then the endpoint, then the commit —
would be four thread-pool hops, and on SQLite a writer would hold the write lock across
all of them while waiting for the event loop.)
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass
from typing import Annotated, TypeVar

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy.orm import Session

from service.bridge import Budget
from service.config import Settings
from service.domain.auth import Principal, authenticate
from service.web.middleware import ACCESS_LOG_LEVEL
from service.web.runtime import Runtime

T = TypeVar("T")

_bearer = HTTPBearer(auto_error=False, description="admin token, agent token or enrollment key")


async def get_runtime(request: Request) -> Runtime:
    runtime: Runtime = request.app.state.runtime
    return runtime


RuntimeDep = Annotated[Runtime, Depends(get_runtime)]


async def get_token(credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]) -> str | None:
    return credentials.credentials if credentials is not None else None


TokenDep = Annotated[str | None, Depends(get_token)]


@dataclass(frozen=True)
class Caller:
    """The request's bearer token and the runtime: run the route's work as that caller."""

    runtime: Runtime
    token: str | None
    #: an OpenADR 3 route: the scope an access token of its token endpoint needs (None: no such token)
    scope: str | None = None

    def principal(self, session: Session) -> Principal:
        return authenticate(session, self.token, self.runtime.admin_token, scope=self.scope)

    async def read(self, fn: Callable[[Session, Principal], T]) -> T:
        """``fn(session, caller)`` in one read unit of work (on SQLite: no write lock)."""
        return await self.runtime.run_read(lambda s: fn(s, self.principal(s)))

    async def write(self, fn: Callable[[Session, Principal], T]) -> T:
        """``fn(session, caller)`` in one writing unit of work (on SQLite: ``BEGIN IMMEDIATE``),
        committed before it returns, so the write lock is held only while ``fn`` runs."""
        return await self.runtime.run(lambda s: fn(s, self.principal(s)))


async def _polled(request: Request) -> None:
    request.scope[ACCESS_LOG_LEVEL] = logging.DEBUG


#: a route a page polls (the dashboard's data, every 2 s): its access lines are written at debug,
#: so an open dashboard does not fill the log; a refusal (4xx, 5xx) is still logged at info
POLLED = Depends(_polled)


async def get_caller(runtime: RuntimeDep, token: TokenDep) -> Caller:
    return Caller(runtime, token)


CallerDep = Annotated[Caller, Depends(get_caller)]


async def get_openadr_caller(runtime: RuntimeDep, token: TokenDep) -> Caller:
    return Caller(runtime, token, scope="read_all")


#: the caller of an OpenADR 3 read: the service's own tokens, or an access token with ``read_all``
OpenADRCallerDep = Annotated[Caller, Depends(get_openadr_caller)]


async def get_subscriber(runtime: RuntimeDep, token: TokenDep) -> Caller:
    return Caller(runtime, token, scope="write_subscriptions")


#: the caller of an OpenADR 3 subscription write: its own tokens, or an access token with ``write_subscriptions``
SubscriberDep = Annotated[Caller, Depends(get_subscriber)]


async def get_reporter(runtime: RuntimeDep, token: TokenDep) -> Caller:
    return Caller(runtime, token, scope="write_reports")


#: the caller of an OpenADR 3 report write: a building's own token, or an access token with ``write_reports``
ReporterDep = Annotated[Caller, Depends(get_reporter)]


def budget(settings: Settings) -> Budget:
    """The cost budget of one job (``MICROCLEAR_MAX_JOB_MEMORY_BYTES``, ``MICROCLEAR_MAX_JOB_FLOPS``)."""
    return Budget(max_bytes=settings.max_job_memory_bytes, max_flops=settings.max_job_flops)
