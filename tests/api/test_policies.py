"""Per-route policies are declared on the routes: the rate limit (a dependency) and
Idempotency-Key (a route class).  Renaming, moving or re-declaring a route that needs one
must not drop it silently: these tests list the routes that need each policy."""

from __future__ import annotations

from typing import Any

import pytest
from fastapi.routing import APIRoute, iter_route_contexts
from pydantic import SecretStr

from service.app import create_app
from service.config import Settings
from service.web.idempotency import IdempotentRoute
from service.web.ratelimit import rate_limit

#: (method, path template) of every route that takes a token from the caller's bucket
RATE_LIMITED = {
    ("POST", "/clear"),
    ("POST", "/communities"),
    ("POST", "/communities/{community_id}/agents"),
    ("PATCH", "/communities/{community_id}"),
    ("POST", "/communities/{community_id}/schedules"),
    # a webhook makes the service send requests out (issue 30)
    ("POST", "/communities/{community_id}/webhooks"),
    ("POST", "/admin/communities/{community_id}/delta-max"),
    ("GET", "/admin/communities/{community_id}/delta-max"),
    # issuing a new secret (issue 16)
    ("POST", "/communities/{community_id}/agents/{agent_id}/token"),
    ("POST", "/communities/{community_id}/enrollment-key"),
    ("POST", "/communities/{community_id}/agents/{agent_id}/ven-client"),
    # OAuth 2.0's token endpoint checks a client secret: a guesser is held to the rate
    ("POST", "/openadr3/3.0.1/auth/token"),
    # a subscription makes the service send requests out, as a webhook does
    ("POST", "/openadr3/3.0.1/subscriptions"),
    ("PUT", "/openadr3/3.0.1/subscriptions/{subscriptionID}"),
    # a report is an upload of metered energy
    ("POST", "/openadr3/3.0.1/reports"),
    ("PUT", "/openadr3/3.0.1/reports/{reportID}"),
    # uploads (issue 14: one agent wrote 20 MB in 3.6 s)
    ("PUT", "/communities/{community_id}/agents/{agent_id}/forecast"),
    ("PUT", "/communities/{community_id}/agents/{agent_id}/forecast/pv"),
    ("PUT", "/communities/{community_id}/agents/{agent_id}/ambient"),
    ("PUT", "/communities/{community_id}/agents/{agent_id}/state"),
    ("PUT", "/communities/{community_id}/agents/{agent_id}/metered"),
    ("PUT", "/communities/{community_id}/agents/{agent_id}/base-load"),
    ("PUT", "/communities/{community_id}/agents/{agent_id}/sessions"),
    ("PUT", "/communities/{community_id}/grid/series/{quantity}"),
}
#: (method, path template) of every route on which a repeated Idempotency-Key replays the first answer
IDEMPOTENT = {
    ("POST", "/clear"),
    ("POST", "/communities/{community_id}/agents"),
    ("PUT", "/communities/{community_id}/agents/{agent_id}/forecast"),
    ("PUT", "/communities/{community_id}/agents/{agent_id}/forecast/pv"),
    ("PUT", "/communities/{community_id}/agents/{agent_id}/ambient"),
    ("PUT", "/communities/{community_id}/agents/{agent_id}/state"),
    ("PUT", "/communities/{community_id}/agents/{agent_id}/metered"),
    ("PUT", "/communities/{community_id}/agents/{agent_id}/base-load"),
    ("PUT", "/communities/{community_id}/agents/{agent_id}/sessions"),
    ("PUT", "/communities/{community_id}/grid/series/{quantity}"),
}


@pytest.fixture(scope="module")
def routes() -> dict[tuple[str, str], Any]:
    """(method, path template) → the route's context, as the app serves it (prefixes included)."""
    app = create_app(Settings(database_url="sqlite://", admin_token=SecretStr("policy-test")))
    out: dict[tuple[str, str], Any] = {}
    for context in iter_route_contexts(app.routes):
        if isinstance(context.original_route, APIRoute):
            assert context.path is not None, context  # an APIRoute has its path
            for method in context.methods or ():
                out[(method, context.path)] = context
    return out


def _rate_limited(context: Any) -> bool:
    return any(d.dependency is rate_limit for d in context.dependencies)


def test_policies_rate_limit_is_declared_on_exactly_the_routes_that_need_it(routes: dict[tuple[str, str], Any]) -> None:
    assert set(routes) >= RATE_LIMITED, f"routes not found: {sorted(RATE_LIMITED - set(routes))}"
    assert {r for r, c in routes.items() if _rate_limited(c)} == RATE_LIMITED
    # every /admin route, including one added later, is rate-limited
    assert all(_rate_limited(c) for (_, path), c in routes.items() if path.startswith("/admin/"))


def test_policies_idempotency_is_declared_on_exactly_the_routes_that_need_it(
    routes: dict[tuple[str, str], Any],
) -> None:
    assert set(routes) >= IDEMPOTENT, f"routes not found: {sorted(IDEMPOTENT - set(routes))}"
    assert {r for r, c in routes.items() if isinstance(c.original_route, IdempotentRoute)} == IDEMPOTENT
