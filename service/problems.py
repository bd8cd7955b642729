"""RFC 9457 problem details: the one error shape of the HTTP API.

Every 4xx and 5xx answer is ``application/problem+json`` with a stable ``type`` URI from
:data:`TYPES`, a ``title`` that depends only on the type, ``status``, a human ``detail``
and optional extension members (``errors``, ``agent``, ``field``, ``rule``, ``value``,
``cap``...).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from microclear_client.problems import MEDIA_TYPE as MEDIA_TYPE
from microclear_client.problems import PROBLEM_BASE as PROBLEM_BASE

#: slug → title.  The slugs are part of the API: a rename is a breaking change, listed in CHANGELOG.md.
TYPES: dict[str, str] = {
    "validation": "Request validation failed",
    "malformed-json": "Malformed JSON body",
    "invalid-market": "The market violates a modelling rule",
    "shaping-cap-exceeded": "Preference exceeds the shaping cap δ_max",
    "missing-forecast": "The window lacks an agent's forecast data",
    "missing-tariff": "The window lacks the grid connection's tariff",
    "off-grid": "A timestamp is not on the community's time grid",
    "malformed-csv": "Malformed CSV body",
    "no-agents": "The community has no agents",
    "conflict": "Conflict with the current state",
    "infeasible": "The market has no solution",
    "solver-failure": "The solver did not reach an accurate solution",
    "uncertified": "The prices failed their competitive-equilibrium certificate",
    "threshold-unreachable": "No shaping cap keeps the price at or below λ†",
    "unauthorized": "Missing or unknown bearer token",
    "forbidden": "Token not allowed here",
    "not-found": "Not found",
    "method-not-allowed": "Method not allowed",
    "http-error": "HTTP error",
    "timeout": "The job did not finish in time",
    "resources-exceeded": "The job exceeded its memory or CPU-time limit",
    "unavailable": "The database is unavailable",
    "storage-full": "The database is out of space",
    "overloaded": "The service is over capacity",
    "not-ready": "The service is not ready",
    "worker-lost": "The job's worker kept dying",
    "limit-exceeded": "A configured limit was exceeded",
    "payload-too-large": "Request body too large",
    "unsupported-media-type": "Unsupported request content type",
    "request-timeout": "Request body too slow",
    "rate-limited": "Too many requests",
    "idempotency-key-reused": "Idempotency-Key reused with another request",
    "idempotency-in-flight": "A request with this Idempotency-Key is still in flight",
    "not-implemented": "The feature needs an optional extra the server does not have",
    "internal": "Internal server error",
}


def problem_type(slug: str) -> str:
    """The ``type`` URI of a problem slug."""
    if slug not in TYPES:
        raise KeyError(slug)
    return PROBLEM_BASE + slug


class ProblemError(Exception):
    """An error the API reports as a problem-details body."""

    def __init__(self, status: int, slug: str, detail: str, **extra: Any) -> None:
        super().__init__(detail)
        self.status = status
        self.slug = slug
        self.detail = detail
        self.extra = extra

    def to_dict(self) -> dict[str, Any]:
        return problem_body(self.status, self.slug, self.detail, **self.extra)

    def __reduce__(self) -> tuple[Any, ...]:
        """Pickled as its parts (it crosses from a solve process to the worker)."""
        return (_rebuild, (self.status, self.slug, self.detail, self.extra))

    @classmethod
    def from_dict(cls, body: Mapping[str, Any], *, detail: str, **extra: Any) -> ProblemError:
        """The problem a stored problem body describes (a failed run's ``failure``, a failed
        job's ``error``: what :meth:`to_dict` wrote), with ``extra`` members added.

        ``detail`` is used when the body has none; a missing status is 500 and an unknown
        type is ``internal``.
        """
        slug = str(body.get("type", "")).rsplit("/", 1)[-1]
        members = {k: v for k, v in body.items() if k not in ("type", "title", "status", "detail")}
        return cls(
            int(body.get("status", 500)),
            slug if slug in TYPES else "internal",
            str(body.get("detail", detail)),
            **{**members, **extra},
        )


def _rebuild(status: int, slug: str, detail: str, extra: dict[str, Any]) -> ProblemError:
    return ProblemError(status, slug, detail, **extra)


def problem_body(status: int, slug: str, detail: str, **extra: Any) -> dict[str, Any]:
    """A problem-details dictionary (JSON-ready)."""
    body: dict[str, Any] = {"type": problem_type(slug), "title": TYPES[slug], "status": status, "detail": detail}
    body.update({k: v for k, v in extra.items() if v is not None})
    return body


def not_found(what: str, ident: object) -> ProblemError:
    return ProblemError(404, "not-found", f"{what} {ident} does not exist", resource=what)


def forbidden(detail: str) -> ProblemError:
    return ProblemError(403, "forbidden", detail)


def limit_exceeded(
    limit: str, value: int | float, maximum: int | float, what: str, *, field: str | None = None
) -> ProblemError:
    """422 naming the setting (``limit``: e.g. ``max_agents_per_community``), the value and the maximum."""
    env = "MICROCLEAR_" + limit.upper()
    return ProblemError(
        422,
        "limit-exceeded",
        f"{what} is {value}, above the limit {limit} = {maximum} ({env})",
        limit=limit,
        value=value,
        max=maximum,
        field=field,
    )
