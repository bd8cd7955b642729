"""What the sync and the async client share: the route table, the request each call sends,
how its answer is read, the retry policy and the error type.

Nothing here does I/O: a :class:`Call` is a plain description of one request (method, path,
query, body, whether it may be retried and with which ``Idempotency-Key``) and of how its
response becomes a value.  :class:`~microclear_client.Client` and
:class:`~microclear_client.AsyncClient` send it.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from datetime import date, datetime
from email.utils import parsedate_to_datetime
from functools import cache
from importlib.metadata import PackageNotFoundError, version
from typing import Any, Generic, NamedTuple, TypeVar
from urllib.parse import quote

import httpx
from pydantic import BaseModel, TypeAdapter

from microclear_client.models import JobRead, RunRead
from microclear_client.problems import MEDIA_TYPE, PROBLEM_BASE

T = TypeVar("T")

#: a request body: a pydantic request model of :mod:`microclear_client.models` (its set fields are sent)
#: or a plain mapping (sent as it is: the server validates it)
Body = BaseModel | Mapping[str, Any]
#: a series upload: JSON (a model or a mapping) or CSV text (``start,<unit>`` header)
SeriesBody = BaseModel | Mapping[str, Any] | str | bytes
#: a query value
QueryValue = str | int | float | date | datetime | list[str]


class Route(NamedTuple):
    """A route of the API as the client calls it: the client's method, and whether the route
    answers a repeated ``Idempotency-Key`` with its first answer (so a write may be retried)."""

    call: str
    idempotent: bool = False


#: (method, OpenAPI path) → the client's call.  One line per route of the API
#: (``tests/service/test_client.py`` fails when a route of the OpenAPI document has none).  A new
#: route is one line here: ``Route("call")`` reaches it at once through the generic
#: :meth:`Client.call` (``client.call("GET", "/new/{id}", path={"id": 1}, returns=NewRead)``),
#: with the same retries and idempotency; a typed method of its own may follow, named in its line.
ROUTES: dict[tuple[str, str], Route] = {
    ("GET", "/"): Route("front_page"),
    ("GET", "/healthz"): Route("health"),
    ("GET", "/readyz"): Route("ready"),
    ("GET", "/metrics"): Route("metrics"),
    ("POST", "/communities"): Route("create_community"),
    ("GET", "/communities"): Route("list_communities"),
    ("GET", "/communities/{community_id}"): Route("get_community"),
    ("PATCH", "/communities/{community_id}"): Route("update_community"),
    ("GET", "/communities/{community_id}/history"): Route("community_history"),
    ("POST", "/communities/{community_id}/archive"): Route("archive_community"),
    ("POST", "/communities/{community_id}/agents"): Route("register_agent", idempotent=True),
    ("GET", "/communities/{community_id}/agents"): Route("list_agents"),
    ("GET", "/communities/{community_id}/agents/{agent_id}"): Route("get_agent"),
    ("PATCH", "/communities/{community_id}/agents/{agent_id}"): Route("update_agent"),
    ("DELETE", "/communities/{community_id}/agents/{agent_id}"): Route("delete_agent"),
    ("GET", "/communities/{community_id}/agents/{agent_id}/history"): Route("agent_history"),
    ("POST", "/communities/{community_id}/agents/{agent_id}/token"): Route("rotate_agent_token"),
    ("POST", "/communities/{community_id}/enrollment-key"): Route("rotate_enrollment_key"),
    ("POST", "/communities/{community_id}/agents/{agent_id}/ven-client"): Route("issue_ven_client"),
    ("DELETE", "/communities/{community_id}/agents/{agent_id}/ven-client"): Route("revoke_ven_client"),
    ("PUT", "/communities/{community_id}/agents/{agent_id}/forecast"): Route("put_forecast", idempotent=True),
    ("PUT", "/communities/{community_id}/agents/{agent_id}/forecast/pv"): Route("build_pv_forecast", idempotent=True),
    ("GET", "/communities/{community_id}/agents/{agent_id}/forecast"): Route("get_forecast"),
    ("GET", "/communities/{community_id}/agents/{agent_id}/forecasts"): Route("list_forecasts"),
    ("PUT", "/communities/{community_id}/agents/{agent_id}/ambient"): Route("put_ambient", idempotent=True),
    ("GET", "/communities/{community_id}/agents/{agent_id}/ambient"): Route("list_ambient"),
    ("PUT", "/communities/{community_id}/agents/{agent_id}/metered"): Route("put_metered", idempotent=True),
    ("GET", "/communities/{community_id}/agents/{agent_id}/metered"): Route("list_metered"),
    ("PUT", "/communities/{community_id}/agents/{agent_id}/base-load"): Route("put_base_load", idempotent=True),
    ("GET", "/communities/{community_id}/agents/{agent_id}/base-load"): Route("list_base_load"),
    ("PUT", "/communities/{community_id}/agents/{agent_id}/sessions"): Route("put_sessions", idempotent=True),
    ("GET", "/communities/{community_id}/agents/{agent_id}/sessions"): Route("list_sessions"),
    ("PUT", "/communities/{community_id}/agents/{agent_id}/state"): Route("put_state", idempotent=True),
    ("GET", "/communities/{community_id}/agents/{agent_id}/state"): Route("get_state"),
    ("PUT", "/communities/{community_id}/grid/series/{quantity}"): Route("put_tariff", idempotent=True),
    ("GET", "/communities/{community_id}/grid/series/{quantity}"): Route("list_tariffs"),
    ("GET", "/communities/{community_id}/clearings"): Route("list_runs"),
    ("GET", "/communities/{community_id}/prices"): Route("price_curve"),
    ("GET", "/communities/{community_id}/statements"): Route("statement"),
    ("POST", "/communities/{community_id}/schedules"): Route("create_schedule"),
    ("GET", "/communities/{community_id}/schedules"): Route("list_schedules"),
    ("PATCH", "/communities/{community_id}/schedules/{schedule_id}"): Route("update_schedule"),
    ("DELETE", "/communities/{community_id}/schedules/{schedule_id}"): Route("delete_schedule"),
    ("GET", "/communities/{community_id}/schedules/{schedule_id}/slots"): Route("list_schedule_slots"),
    ("GET", "/communities/{community_id}/alerts"): Route("list_alerts"),
    ("POST", "/communities/{community_id}/alerts/{alert_id}/acknowledge"): Route("acknowledge_alert"),
    ("POST", "/communities/{community_id}/webhooks"): Route("create_webhook"),
    ("GET", "/communities/{community_id}/webhooks"): Route("list_webhooks"),
    ("DELETE", "/communities/{community_id}/webhooks/{webhook_id}"): Route("delete_webhook"),
    ("GET", "/communities/{community_id}/webhooks/{webhook_id}/deliveries"): Route("list_webhook_deliveries"),
    ("GET", "/communities/{community_id}/dashboard"): Route("dashboard_page"),
    ("GET", "/communities/{community_id}/dashboard/data"): Route("dashboard_data"),
    ("GET", "/communities/{community_id}/dashboard/history"): Route("dashboard_history"),
    ("POST", "/clear"): Route("clear", idempotent=True),
    ("GET", "/clearings/{run_id}"): Route("get_run"),
    ("GET", "/clearings/{run_id}/snapshot"): Route("snapshot"),
    ("GET", "/clearings/{run_id}/replay"): Route("replay"),
    ("GET", "/clearings/{run_id}/prices.svg"): Route("prices_plot"),
    ("GET", "/clearings/{run_id}/prices.png"): Route("prices_plot"),
    ("GET", "/clearings/{run_id}/schedule.svg"): Route("schedule_plot"),
    ("GET", "/clearings/{run_id}/payments.svg"): Route("payments_plot"),
    ("POST", "/admin/communities/{community_id}/delta-max"): Route("delta_max"),
    ("GET", "/admin/communities/{community_id}/delta-max"): Route("latest_delta_max"),
    ("GET", "/jobs/{job_id}"): Route("get_job"),
    ("GET", "/jobs/{job_id}/events"): Route("job_events"),
    ("GET", "/openadr3/3.0.1/programs"): Route("openadr_programs"),
    ("GET", "/openadr3/3.0.1/programs/{programID}"): Route("openadr_program"),
    ("GET", "/openadr3/3.0.1/events"): Route("openadr_events"),
    ("GET", "/openadr3/3.0.1/events/{eventID}"): Route("openadr_event"),
    ("GET", "/openadr3/3.0.1/auth/server"): Route("openadr_auth_server"),
    ("POST", "/openadr3/3.0.1/auth/token"): Route("openadr_token"),
    ("GET", "/openadr3/3.0.1/subscriptions"): Route("openadr_subscriptions"),
    ("POST", "/openadr3/3.0.1/subscriptions"): Route("openadr_subscribe"),
    ("GET", "/openadr3/3.0.1/subscriptions/{subscriptionID}"): Route("openadr_subscription"),
    ("PUT", "/openadr3/3.0.1/subscriptions/{subscriptionID}"): Route("openadr_replace_subscription"),
    ("DELETE", "/openadr3/3.0.1/subscriptions/{subscriptionID}"): Route("openadr_unsubscribe"),
    ("GET", "/openadr3/3.0.1/subscriptions/{subscriptionID}/notifications"): Route("openadr_notifications"),
    ("GET", "/openadr3/3.0.1/reports"): Route("openadr_reports"),
    ("POST", "/openadr3/3.0.1/reports"): Route("openadr_report_usage"),
    ("GET", "/openadr3/3.0.1/reports/{reportID}"): Route("openadr_report"),
    ("PUT", "/openadr3/3.0.1/reports/{reportID}"): Route("openadr_replace_report"),
}

#: the statuses after which a retryable call is sent again (after Retry-After, or a backoff)
RETRY_STATUSES = frozenset({429, 503})


class MicroclearError(Exception):
    """Every error of the client: an RFC 9457 problem document the service answered with, or
    one the client made up for an answer it could not use (a transport failure: ``status``
    None; a wait that ran out: ``timeout``).

    ``type``, ``title``, ``status``, ``detail`` and ``instance`` are the problem's members;
    ``extensions`` holds every other member (``errors``, ``field``, ``value``, ``delta_max``,
    ``run_id``…); ``retry_after`` is the answer's ``Retry-After`` in seconds, if any.
    """

    def __init__(
        self,
        *,
        type: str = "about:blank",
        title: str = "",
        status: int | None = None,
        detail: str = "",
        instance: str | None = None,
        extensions: Mapping[str, Any] | None = None,
        retry_after: float | None = None,
    ) -> None:
        self.type = type
        self.title = title
        self.status = status
        self.detail = detail
        self.instance = instance
        self.extensions: dict[str, Any] = dict(extensions or {})
        self.retry_after = retry_after
        super().__init__(f"{status if status is not None else 'no answer'} {title}: {detail}".strip())

    @property
    def slug(self) -> str:
        """The last part of a microclear problem ``type`` (``shaping-cap-exceeded``), else the type."""
        return self.type.removeprefix(PROBLEM_BASE)

    @classmethod
    def from_problem(cls, body: Mapping[str, Any], *, retry_after: float | None = None) -> MicroclearError:
        """The error a problem document describes (an answer's body, a failed run's ``failure``)."""
        known = ("type", "title", "status", "detail", "instance")
        status = body.get("status")
        return cls(
            type=str(body.get("type") or "about:blank"),
            title=str(body.get("title") or ""),
            status=status if isinstance(status, int) else None,
            detail=str(body.get("detail") or ""),
            instance=None if body.get("instance") is None else str(body["instance"]),
            extensions={k: v for k, v in body.items() if k not in known},
            retry_after=retry_after,
        )

    @classmethod
    def from_response(cls, response: httpx.Response) -> MicroclearError:
        """The error of a 4xx / 5xx answer: its problem document, or (from something that is not
        microclear, e.g. a proxy) ``about:blank`` with the reason phrase and the start of the body."""
        retry_after = retry_after_seconds(response)
        try:
            body = response.json()
        except (ValueError, UnicodeDecodeError):
            body = None
        if isinstance(body, dict) and ("type" in body or "title" in body or "status" in body):
            body.setdefault("status", response.status_code)
            return cls.from_problem(body, retry_after=retry_after)
        return cls(
            title=response.reason_phrase,
            status=response.status_code,
            detail=response.text[:500],
            retry_after=retry_after,
        )


def retry_after_seconds(response: httpx.Response) -> float | None:
    """``Retry-After`` in seconds: delay-seconds or an HTTP date (RFC 9110 §10.2.3); None if absent or unreadable."""
    value = response.headers.get("retry-after")
    if value is None:
        return None
    value = value.strip()
    try:
        return max(0.0, float(value))
    except ValueError:
        pass
    try:
        when = parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    sent = response.headers.get("date")
    try:
        now = parsedate_to_datetime(sent) if sent else None
    except (TypeError, ValueError):
        now = None
    if now is None:
        return None
    return max(0.0, (when - now).total_seconds())


@dataclass(frozen=True)
class RetryPolicy:
    """At most ``attempts`` sends of one call; between two, the answer's ``Retry-After`` (at most
    ``cap`` seconds) or else ``base``·2^k seconds before the k-th retry (k = 0, 1, …, at most ``cap``)."""

    attempts: int = 5
    base: float = 0.5
    cap: float = 30.0

    def delay(self, retry: int, retry_after: float | None) -> float:
        if retry_after is not None:
            return min(self.cap, retry_after)
        return float(min(self.cap, self.base * 2**retry))


def should_retry(call: Call[Any], response: httpx.Response) -> bool:
    """Whether ``response`` to ``call`` is a refusal worth sending ``call`` again for.

    A read, or a write sent with an ``Idempotency-Key`` (the server answers its repeat with the
    first answer, and a clearing with the run it queued): after 429, 503, and 409
    ``idempotency-in-flight``; never after a 503 that is the outcome of a finished job (it carries
    its ``run_id`` or ``job_id``: sending it again gets the same answer).  Any other write: only
    after 429 and 503 ``overloaded``, which the service answers before the route runs.
    """
    status = response.status_code
    if status not in RETRY_STATUSES and status != 409:
        return False
    problem = _problem(response)
    if status == 409:
        return call.idempotency_key is not None and problem.get("type") == PROBLEM_BASE + "idempotency-in-flight"
    if "run_id" in problem or "job_id" in problem:
        return False
    if call.method == "GET" or call.idempotency_key is not None:
        return True
    return status == 429 or problem.get("type") == PROBLEM_BASE + "overloaded"


def retryable_transport(call: Call[Any], exc: httpx.TransportError) -> bool:
    """Whether a call that met a transport error may be sent again: a read or a keyed write
    after any, another write only when it never left (the connection was not made)."""
    return call.method == "GET" or call.idempotency_key is not None or isinstance(exc, httpx.ConnectError)


def _problem(response: httpx.Response) -> dict[str, Any]:
    if not response.headers.get("content-type", "").startswith((MEDIA_TYPE, "application/json")):
        return {}
    try:
        body = response.json()
    except (ValueError, UnicodeDecodeError):
        return {}
    return body if isinstance(body, dict) else {}


@dataclass(frozen=True)
class Call(Generic[T]):
    """One request of the API and how its answer becomes a ``T``.

    ``idempotency_key`` is set for a write on an idempotent route (a fresh one per call; the
    same for every retry of it).
    """

    method: str
    path: str
    parse: Callable[[httpx.Response], T]
    params: Mapping[str, str | list[str]] | None = None
    json: Any = None
    content: bytes | None = None
    headers: Mapping[str, str] = field(default_factory=dict)
    idempotency_key: str | None = None
    stream: bool = False

    def request_headers(self) -> dict[str, str]:
        headers = dict(self.headers)
        if self.idempotency_key is not None:
            headers["Idempotency-Key"] = self.idempotency_key
        return headers


def route(method: str, template: str) -> Route:
    """The route table's entry: a call for a route missing from :data:`ROUTES` is a bug here."""
    try:
        return ROUTES[(method, template)]
    except KeyError:
        raise KeyError(f"{method} {template} is not a route of microclear_client.ROUTES") from None


def build(
    method: str,
    template: str,
    parse: Callable[[httpx.Response], T],
    *,
    key: Callable[[], str] | None,
    path: Mapping[str, str | int] | None = None,
    params: Mapping[str, QueryValue | None] | None = None,
    body: SeriesBody | None = None,
    stream: bool = False,
) -> Call[T]:
    """The :class:`Call` of ``method template`` with the path's ``{names}`` filled in, the query
    (None values left out, datetimes as ISO 8601) and the body (a model's set fields as JSON,
    a mapping as JSON, text or bytes as ``text/csv``).  ``key`` makes the call's
    ``Idempotency-Key`` when the route takes one (None: send none)."""
    entry = route(method, template)
    url = template.format(**{k: quote(str(v), safe="") for k, v in (path or {}).items()})
    query = {k: _query(v) for k, v in (params or {}).items() if v is not None}
    json_body: Any = None
    content: bytes | None = None
    headers: dict[str, str] = {}
    if isinstance(body, BaseModel):
        json_body = body.model_dump(mode="json", exclude_unset=True, by_alias=True)
    elif isinstance(body, str | bytes):
        content = body.encode("utf-8") if isinstance(body, str) else body
        headers["Content-Type"] = "text/csv"
    elif body is not None:
        json_body = dict(body)
    idempotency = key() if entry.idempotent and key is not None else None
    return Call(
        method=method,
        path=url,
        parse=parse,
        params=query or None,
        json=json_body,
        content=content,
        headers=headers,
        idempotency_key=idempotency,
        stream=stream,
    )


def _query(value: QueryValue) -> str | list[str]:
    """A query value as sent: ISO 8601 for a date or datetime, a list repeated (``kind=a&kind=b``)."""
    if isinstance(value, list):
        return [str(v) for v in value]
    return value.isoformat() if isinstance(value, date) else str(value)


@cache
def _adapter(tp: Any) -> TypeAdapter[Any]:
    return TypeAdapter(tp)


def model(tp: type[T]) -> Callable[[httpx.Response], T]:
    """Read the answer's JSON as ``tp`` (a pydantic Read model)."""

    def parse(response: httpx.Response) -> T:
        return tp.model_validate_json(response.content)  # type: ignore[attr-defined, no-any-return]

    return parse


def model_list(tp: type[T]) -> Callable[[httpx.Response], list[T]]:
    """Read the answer's JSON array as ``list[tp]``."""

    def parse(response: httpx.Response) -> list[T]:
        return _adapter(list[tp]).validate_json(response.content)  # type: ignore[valid-type, no-any-return]

    return parse


def answer(returns: Any) -> Callable[[httpx.Response], Any]:
    """Read an answer as ``returns`` (any type pydantic validates: a Read model, ``list[...]``); None:
    JSON as it is, text for ``text/*``, else the bytes."""

    def parse(response: httpx.Response) -> Any:
        if returns is not None:
            return _adapter(returns).validate_json(response.content)
        kind = response.headers.get("content-type", "")
        if not response.content:
            return None
        if "json" in kind:
            return response.json()
        return response.text if kind.startswith("text/") else response.content

    return parse


def json_object(response: httpx.Response) -> dict[str, Any]:
    body = response.json()
    if not isinstance(body, dict):
        raise MicroclearError(status=response.status_code, title="Unexpected answer", detail="not a JSON object")
    return body


def text(response: httpx.Response) -> str:
    return response.text


def content(response: httpx.Response) -> bytes:
    return response.content


def nothing(response: httpx.Response) -> None:
    return None


# --- clearing runs and jobs: what "finished" means and what a failure raises -------------

FINISHED = ("succeeded", "failed")


def run_finished(run: RunRead) -> bool:
    return str(run.status) in FINISHED


def run_outcome(run: RunRead) -> RunRead:
    """A finished run, or the :class:`MicroclearError` of its failure (its stored problem)."""
    if str(run.status) == "failed":
        failure = dict(run.failure or {})
        failure.setdefault("detail", "the clearing failed")
        failure.setdefault("run_id", run.id)
        raise MicroclearError.from_problem(failure)
    return run


def job_finished(job: JobRead) -> bool:
    return str(job.status) in FINISHED


def job_failure(job: JobRead) -> MicroclearError:
    error = dict(job.error or {})
    error.setdefault("detail", f"the {job.kind} job failed")
    error.setdefault("job_id", job.id)
    return MicroclearError.from_problem(error)


def wait_timeout(what: str, seconds: float, **extensions: Any) -> MicroclearError:
    """The error of a wait that ran out (the job goes on in the service)."""
    return MicroclearError(
        type=PROBLEM_BASE + "timeout",
        title="The job did not finish in time",
        status=None,
        detail=f"{what} did not finish within {seconds:g} s; it goes on in the service",
        extensions=extensions,
    )


def location(response: httpx.Response) -> str:
    """The ``Location`` of a 202 (relative to the service, or absolute)."""
    value = str(response.headers.get("location") or "")
    if not value:
        raise MicroclearError(status=response.status_code, title="Unexpected answer", detail="202 without Location")
    return value


# --- server-sent events ----------------------------------------------------------------


@dataclass(frozen=True)
class JobEvent:
    """One event of ``GET /jobs/{id}/events``: ``job`` (a change) or ``end`` (finished; the
    stream closes), with the event's ``id`` and the job as ``GET /jobs/{id}`` reads it."""

    event: str
    id: str | None
    job: JobRead


class EventParser:
    """``text/event-stream`` lines → :class:`JobEvent` (HTML Living Standard §9.2.6; comments and
    ``retry`` fields are skipped)."""

    def __init__(self) -> None:
        self._event = "message"
        self._id: str | None = None
        self._data: list[str] = []

    def feed(self, line: str) -> Iterator[JobEvent]:
        if line == "":
            if self._data:
                data = "\n".join(self._data)
                yield JobEvent(self._event, self._id, JobRead.model_validate(json.loads(data)))
            self._event, self._data = "message", []
            return
        if line.startswith(":"):
            return
        name, _, value = line.partition(":")
        value = value.removeprefix(" ")
        if name == "event":
            self._event = value
        elif name == "data":
            self._data.append(value)
        elif name == "id":
            self._id = value


def transport_error(exc: httpx.TransportError, call: Call[Any]) -> MicroclearError:
    return MicroclearError(
        title="No answer from the service",
        status=None,
        detail=f"{call.method} {call.path}: {type(exc).__name__}: {exc}",
    )


def user_agent() -> str:
    """``microclear-client/<the installed distribution's version>``."""
    try:
        installed = version("microclear-client")
    except PackageNotFoundError:
        installed = "unknown"
    return f"microclear-client/{installed}"
