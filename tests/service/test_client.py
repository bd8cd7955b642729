"""``service.client`` against the app's own route list: a call for every route of the OpenAPI
document, the same idempotency as the server declares, and the same calls sync and async.
(Its behaviour over a real server is ``tests/integration/test_client_server.py``.)"""

from __future__ import annotations

import inspect
import subprocess
import sys
from typing import Any

import pytest
from fastapi.routing import APIRoute, iter_route_contexts
from pydantic import SecretStr

import service.client
from service.app import create_app
from service.client import ROUTES, AsyncClient, Client
from service.config import Settings
from service.web.idempotency import IdempotentRoute


@pytest.fixture(scope="module")
def app() -> Any:
    return create_app(Settings(database_url="sqlite://", admin_token=SecretStr("client-test")))


def _operations(app: Any) -> set[tuple[str, str]]:
    """(method, path) of every operation in the app's OpenAPI document."""
    doc = app.openapi()
    return {(method.upper(), path) for path, ops in doc["paths"].items() for method in ops}


def test_client_has_a_call_for_every_route_of_the_openapi_document(app: Any) -> None:
    operations = _operations(app)
    missing = sorted(operations - ROUTES.keys())
    assert not missing, f"routes without a client call (add a line to service.client._core.ROUTES): {missing}"
    gone = sorted(ROUTES.keys() - operations)
    assert not gone, f"client calls for routes the service does not have: {gone}"
    for (method, path), route in ROUTES.items():
        for cls in (Client, AsyncClient):
            assert callable(getattr(cls, route.call, None)), f"{cls.__name__}.{route.call} ({method} {path})"


def test_client_sends_idempotency_keys_exactly_where_the_server_replays_them(app: Any) -> None:
    """A route of the table is idempotent for the client iff the server declares it an
    IdempotentRoute: the client retries a write only where the repeat is answered once."""
    served: dict[tuple[str, str], bool] = {}
    for context in iter_route_contexts(app.routes):
        if isinstance(context.original_route, APIRoute):
            for method in context.methods or ():
                served[(method, context.path)] = isinstance(context.original_route, IdempotentRoute)
    for key, route in ROUTES.items():
        assert route.idempotent == served[key], key
    keyed = {k for k, r in ROUTES.items() if r.idempotent}
    assert ("POST", "/clear") in keyed and all(method != "GET" for method, _ in keyed)


def _public_methods(cls: type) -> dict[str, inspect.Signature]:
    return {
        name: inspect.signature(member)
        for name, member in vars(cls).items()
        if callable(member) and not name.startswith("_") and name not in ("close", "aclose")
    }


def test_client_async_has_the_sync_clients_calls_with_the_same_parameters() -> None:
    sync, asynchronous = _public_methods(Client), _public_methods(AsyncClient)
    assert sync.keys() == asynchronous.keys()
    for name, signature in sync.items():
        assert list(signature.parameters) == list(asynchronous[name].parameters), name
        member = getattr(AsyncClient, name)
        if name not in ("with_token",):
            assert inspect.iscoroutinefunction(member) or inspect.isasyncgenfunction(member), name


def test_client_exports_exactly_its_public_names() -> None:
    public = {n for n in dir(service.client) if not n.startswith("_")} - {"annotations"}
    assert set(service.client.__all__) == public - {n for n in public if inspect.ismodule(getattr(service.client, n))}


def test_client_imports_neither_the_web_nor_the_store_layer() -> None:
    """A script that only talks to a service loads no FastAPI, SQLAlchemy or server layer."""
    server_side = ["fastapi", "sqlalchemy", "uvicorn", "alembic", "service.web", "service.store", "service.app"]
    code = f"import sys, service.client; print([m for m in {server_side!r} if m in sys.modules])"
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "[]", done.stdout
