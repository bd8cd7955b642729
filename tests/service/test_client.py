"""``microclear_client`` against the app's own route list: a call for every route of the OpenAPI
document, the same idempotency as the server declares, and the same calls sync and async.
(Its behaviour over a real server is ``tests/integration/test_client_server.py``.)"""

from __future__ import annotations

import inspect
import subprocess
import sys
import tomllib
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi.routing import APIRoute, iter_route_contexts
from pydantic import SecretStr

import microclear_client
from microclear_client import ROUTES, AsyncClient, Client, MicroclearError, RetryPolicy
from microclear_client._calls import Calls
from microclear_client._core import retry_after_seconds, run_outcome, should_retry
from microclear_client.enums import JobStatus
from microclear_client.models import RunRead
from service.app import create_app
from service.config import Settings
from service.problems import PROBLEM_BASE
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
    assert not missing, f"routes without a client call (add a line to microclear_client._core.ROUTES): {missing}"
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
            assert context.path is not None, context  # an APIRoute has its path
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
    public = {n for n in dir(microclear_client) if not n.startswith("_")} - {"annotations"}
    modules = {n for n in public if inspect.ismodule(getattr(microclear_client, n))}
    assert set(microclear_client.__all__) == public - modules


def test_client_imports_neither_the_server_nor_a_numerical_package() -> None:
    """A script that only talks to a service (the client and every wire model) loads nothing of the
    server and no numerical package: what its own distribution does not install."""
    server_side = ["fastapi", "sqlalchemy", "uvicorn", "alembic", "service", "solver"]
    numerical = ["numpy", "scipy", "cvxpy", "clarabel", "matplotlib", "numba", "pandas"]
    code = (
        "import sys, microclear_client, microclear_client.models, microclear_client.units; "
        f"print([m for m in {server_side + numerical!r} if m in sys.modules])"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.strip() == "[]", done.stdout


def _answer(status: int, slug: str | None = None, **extra: Any) -> httpx.Response:
    headers = {"content-type": "application/problem+json"}
    body = {"type": PROBLEM_BASE + slug, "title": "t", "status": status, "detail": "d", **extra} if slug else {}
    return httpx.Response(status, headers=headers, json=body)


def test_client_retries_only_refusals_a_repeat_cannot_double() -> None:
    """Reads and keyed writes: 429, 503 (not a finished run's 503) and 409 idempotency-in-flight;
    unkeyed writes: only 429 and 503 overloaded (answered before the route ran)."""
    calls = Calls(lambda: "key-1")
    read = calls.get_community(1)
    keyed = calls.clear({"community_id": 1})
    unkeyed = calls.update_community(1, {"price_threshold": 1.0})
    assert keyed.idempotency_key == "key-1" and unkeyed.idempotency_key is None and read.idempotency_key is None
    cases = [
        (_answer(429, "rate-limited"), True, True, True),
        (_answer(503, "overloaded"), True, True, True),
        (_answer(503, "unavailable"), True, True, False),
        (httpx.Response(503, text="bad gateway"), True, True, False),
        (_answer(503, "solver-failure", run_id=3), False, False, False),
        (_answer(409, "idempotency-in-flight"), False, True, False),
        (_answer(409, "conflict"), False, False, False),
        (_answer(422, "validation"), False, False, False),
        (_answer(500, "internal"), False, False, False),
    ]
    for response, for_read, for_keyed, for_unkeyed in cases:
        got = (should_retry(read, response), should_retry(keyed, response), should_retry(unkeyed, response))
        assert got == (for_read, for_keyed, for_unkeyed), response.text
    assert Calls(None).clear({"community_id": 1}).idempotency_key is None  # idempotency_keys=False


def test_client_retry_after_seconds_or_http_date_and_the_policys_backoff() -> None:
    assert retry_after_seconds(httpx.Response(429, headers={"Retry-After": "7"})) == 7.0
    dated = {"Retry-After": "Tue, 15 Dec 2026 12:00:09 GMT", "Date": "Tue, 15 Dec 2026 12:00:00 GMT"}
    assert retry_after_seconds(httpx.Response(503, headers=dated)) == 9.0
    assert retry_after_seconds(httpx.Response(503, headers={"Retry-After": "soon"})) is None
    policy = RetryPolicy(attempts=6, base=0.5, cap=3.0)
    assert [policy.delay(k, None) for k in range(5)] == [0.5, 1.0, 2.0, 3.0, 3.0]
    assert policy.delay(0, 120.0) == 3.0 and policy.delay(4, 1.0) == 1.0


def test_client_a_failed_run_raises_its_stored_problem() -> None:
    """What a run polled after 202 ends with: its ``failure`` document as a MicroclearError."""
    failure = {
        "type": PROBLEM_BASE + "uncertified",
        "title": "The prices failed their competitive-equilibrium certificate",
        "status": 422,
        "detail": "interval 3: primal residual 2e-3",
        "interval": 3,
    }
    run = RunRead(
        id=9,
        community_id=1,
        status=JobStatus.FAILED,
        created_at=datetime(2026, 12, 15, tzinfo=UTC),
        started_at=None,
        finished_at=None,
        snapshot_hash=None,
        failure=failure,
    )
    with pytest.raises(MicroclearError) as caught:
        run_outcome(run)
    err = caught.value
    assert (err.status, err.slug, err.title, err.detail) == (422, "uncertified", failure["title"], failure["detail"])
    assert err.extensions == {"interval": 3, "run_id": 9}


def test_client_distribution_is_released_at_the_services_version() -> None:
    """client/pyproject.toml's version is the service's, and the service requires exactly it
    (docs/releasing.md): a release that bumps one of the three fails here."""
    root = Path(__file__).resolve().parents[2]
    service = tomllib.loads((root / "pyproject.toml").read_text(encoding="utf-8"))["project"]
    client = tomllib.loads((root / "client" / "pyproject.toml").read_text(encoding="utf-8"))["project"]
    assert client["name"] == "microclear-client" and client["version"] == service["version"]
    assert f"microclear-client=={service['version']}" in service["dependencies"]
    assert not [d for d in client["dependencies"] if d.split(">")[0].split("=")[0] in ("numpy", "scipy", "cvxpy")]


def test_service_client_still_imports_for_a_release_with_a_deprecation_warning() -> None:
    """Scripts written against 0.2.0 (``from service.client import Client``) keep working, warned."""
    code = (
        "import warnings; warnings.simplefilter('always'); "
        "import microclear_client\n"
        "with warnings.catch_warnings(record=True) as seen:\n"
        "    import service.client as old\n"
        "print(old.Client is microclear_client.Client, [str(w.category.__name__) for w in seen])"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert done.stdout.split(" ", 1) == ["True", "['DeprecationWarning']\n"], done.stdout + done.stderr
