"""Dependencies as aliases: the runtime, the request's session, the bearer token, the caller."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Annotated

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from sqlalchemy.orm import Session

from ..auth import Principal, authenticate
from ..runtime import Runtime

_bearer = HTTPBearer(auto_error=False, description="admin token, agent token or enrollment key")


def get_runtime(request: Request) -> Runtime:
    runtime: Runtime = request.app.state.runtime
    return runtime


RuntimeDep = Annotated[Runtime, Depends(get_runtime)]


def get_session(runtime: RuntimeDep, request: Request) -> Iterator[Session]:
    """One session per request: committed once after the route returns, rolled back if it raised.

    On SQLite a GET reads without the write lock; other methods begin with BEGIN IMMEDIATE.
    """
    read_only = request.method in ("GET", "HEAD") and runtime.read_factory is not None
    factory = runtime.read_factory if read_only and runtime.read_factory is not None else runtime.factory
    with factory() as session:
        try:
            yield session
            session.commit()
        except BaseException:
            session.rollback()
            raise


# scope="function": commit before the response is sent, so a failed commit is an error response
SessionDep = Annotated[Session, Depends(get_session, scope="function")]


def get_token(credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)]) -> str | None:
    return credentials.credentials if credentials is not None else None


TokenDep = Annotated[str | None, Depends(get_token)]


def get_principal(session: SessionDep, token: TokenDep, runtime: RuntimeDep) -> Principal:
    return authenticate(session, token, runtime.admin_token)


PrincipalDep = Annotated[Principal, Depends(get_principal)]
