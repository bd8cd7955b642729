# The source of _sync.py: scripts/unasync.py writes it from this file (edit here, then run the script).
"""The asynchronous client, :class:`AsyncClient`: every call of the API, on ``httpx.AsyncClient``."""

from __future__ import annotations

import asyncio
import time
import uuid
from collections.abc import AsyncIterator, Awaitable, Callable, Mapping
from datetime import date, datetime
from types import TracebackType
from typing import Any, Literal, TypeVar

import httpx

import microclear_client.models as api
from microclear_client._calls import Calls, clear_body, plain_body
from microclear_client._core import (
    Body,
    Call,
    EventParser,
    JobEvent,
    MicroclearError,
    QueryValue,
    RetryPolicy,
    SeriesBody,
    job_failure,
    job_finished,
    location,
    retry_after_seconds,
    retryable_transport,
    run_finished,
    run_outcome,
    should_retry,
    transport_error,
    user_agent,
    wait_timeout,
)
from microclear_client.models.results import RunSnapshot

T = TypeVar("T")


class AsyncClient:
    """The asynchronous client of one microclear service (``base_url``), on ``httpx.AsyncClient``,
    as one caller (``token``: the admin token, an agent's token or an enrollment key;
    :meth:`with_token` for another caller on the same connections).

    Every call returns the service's answer as its Read model of :mod:`microclear_client.models` and
    raises :class:`MicroclearError` for any error.  A write on an idempotent route carries a
    fresh ``Idempotency-Key`` (the same for its retries; ``idempotency_keys=False``: none);
    refusals (429, 503) are retried after ``Retry-After`` under ``retry``.  ``sleep`` and
    ``clock`` (seconds, monotonic) are what retries and waits use: a test passes its own.
    """

    def __init__(
        self,
        base_url: str,
        token: str | None = None,
        *,
        timeout: float = 120.0,
        transport: httpx.AsyncBaseTransport | None = None,
        retry: RetryPolicy | None = None,
        sleep: Callable[[float], Awaitable[None]] = asyncio.sleep,
        clock: Callable[[], float] = time.monotonic,
        poll_seconds: float = 0.5,
        idempotency_keys: bool = True,
        http: httpx.AsyncClient | None = None,
    ) -> None:
        self._owns_http = http is None
        self._http = http or httpx.AsyncClient(
            base_url=base_url, timeout=timeout, transport=transport, headers={"User-Agent": user_agent()}
        )
        self.token = token
        self.retry = retry or RetryPolicy()
        self.sleep = sleep
        self.clock = clock
        self.poll_seconds = poll_seconds
        self.idempotency_keys = idempotency_keys
        self._calls = Calls((lambda: str(uuid.uuid4())) if idempotency_keys else None)

    def with_token(self, token: str | None) -> AsyncClient:
        """The same client (connections, retry, sleep, clock) as another caller."""
        return AsyncClient(
            str(self._http.base_url),
            token,
            retry=self.retry,
            sleep=self.sleep,
            clock=self.clock,
            poll_seconds=self.poll_seconds,
            idempotency_keys=self.idempotency_keys,
            http=self._http,
        )

    async def aclose(self) -> None:
        """Close the client's connections, unless it was given them (``http``: their owner closes them);
        ``async with`` closes them on exit."""
        if self._owns_http:
            await self._http.aclose()

    async def __aenter__(self) -> AsyncClient:
        return self

    async def __aexit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        await self.aclose()

    # --- sending ------------------------------------------------------------------------

    def _headers(self, call: Call[Any]) -> dict[str, str]:
        headers = call.request_headers()
        if self.token is not None:
            headers["Authorization"] = f"Bearer {self.token}"
        return headers

    async def send_raw(self, call: Call[Any]) -> httpx.Response:
        """Send ``call`` (retried as :func:`~microclear_client._core.should_retry` allows) and
        return its 2xx answer; any other answer raises :class:`MicroclearError`."""
        retries = 0
        while True:
            try:
                response = await self._http.request(
                    call.method,
                    call.path,
                    params=call.params,
                    json=call.json,
                    content=call.content,
                    headers=self._headers(call),
                )
            except httpx.TransportError as exc:
                if retries + 1 < self.retry.attempts and retryable_transport(call, exc):
                    await self.sleep(self.retry.delay(retries, None))
                    retries += 1
                    continue
                raise transport_error(exc, call) from exc
            if response.is_success:
                return response
            if retries + 1 < self.retry.attempts and should_retry(call, response):
                await self.sleep(self.retry.delay(retries, retry_after_seconds(response)))
                retries += 1
                continue
            raise MicroclearError.from_response(response)

    async def send(self, call: Call[T]) -> T:
        """Send ``call`` and read its answer."""
        return call.parse(await self.send_raw(call))

    async def call(
        self,
        method: str,
        template: str,
        *,
        path: Mapping[str, str | int] | None = None,
        params: Mapping[str, QueryValue | None] | None = None,
        body: SeriesBody | None = None,
        returns: Any = None,
    ) -> Any:
        """Any route of the API by its method and OpenAPI path (``"/clearings/{run_id}"``, with
        ``path={"run_id": 3}``), read as ``returns`` (a Read model, ``list[...]``; None: JSON, text or
        bytes as it came): for a route without a method of its own yet.  Retried and keyed as
        :data:`~microclear_client.ROUTES` says."""
        return await self.send(self._calls.generic(method, template, path, params, body, returns))

    # --- the service ------------------------------------------------------------------

    async def front_page(self) -> str:
        """``GET /``: the front page (HTML)."""
        return await self.send(self._calls.front_page())

    async def health(self) -> api.Health:
        """``GET /healthz``."""
        return await self.send(self._calls.health())

    async def ready(self) -> dict[str, Any]:
        """``GET /readyz``: the database and worker checks (503 raises)."""
        return await self.send(self._calls.ready())

    async def metrics(self) -> str:
        """``GET /metrics``: the Prometheus text."""
        return await self.send(self._calls.metrics())

    # --- communities ------------------------------------------------------------------

    async def create_community(self, body: Body) -> api.CommunityCreated:
        """``POST /communities`` (admin): the community with its enrollment key (shown once)."""
        return await self.send(self._calls.create_community(body))

    async def list_communities(self, *, limit: int | None = None, after: int | None = None) -> list[api.CommunityRead]:
        """``GET /communities`` (admin): one page, oldest first (``after``: the last id of the previous page)."""
        return await self.send(self._calls.list_communities(limit, after))

    async def get_community(self, community_id: int) -> api.CommunityRead:
        """``GET /communities/{id}`` (admin or the community's agents): its settings; 404 ``not-found``
        if there is no such community."""
        return await self.send(self._calls.get_community(community_id))

    async def update_community(self, community_id: int, body: Body) -> api.CommunityRead:
        """``PATCH /communities/{id}`` (admin): λ†, the window, the grid connection…"""
        return await self.send(self._calls.update_community(community_id, body))

    async def community_history(self, community_id: int) -> list[api.CommunityChangeRead]:
        """``GET /communities/{id}/history`` (admin): every change of the community's settings, oldest first."""
        return await self.send(self._calls.community_history(community_id))

    # --- agents -----------------------------------------------------------------------

    async def register_agent(self, community_id: int, body: Body) -> api.AgentCreated:
        """``POST /communities/{id}/agents`` (the enrollment key or the admin): the agent with its token."""
        return await self.send(self._calls.register_agent(community_id, body))

    async def list_agents(self, community_id: int) -> list[api.AgentRead]:
        """``GET /communities/{id}/agents`` (admin): the community's agents."""
        return await self.send(self._calls.list_agents(community_id))

    async def get_agent(self, community_id: int, agent_id: int) -> api.AgentRead:
        """``GET /communities/{id}/agents/{agent_id}`` (the agent itself or the admin): its description; 404
        ``not-found`` if the community has no such agent, 403 ``forbidden`` for another agent."""
        return await self.send(self._calls.get_agent(community_id, agent_id))

    async def update_agent(self, community_id: int, agent_id: int, body: Body) -> api.AgentRead:
        """``PATCH`` an agent (its name, q or Q); q above the cap δ_max raises ``shaping-cap-exceeded``."""
        return await self.send(self._calls.update_agent(community_id, agent_id, body))

    async def delete_agent(self, community_id: int, agent_id: int) -> None:
        """``DELETE /communities/{id}/agents/{agent_id}`` (the agent itself or the admin): remove the agent
        (the service answers 204; the call returns None)."""
        await self.send(self._calls.delete_agent(community_id, agent_id))

    async def agent_history(self, community_id: int, agent_id: int) -> list[api.AgentChangeRead]:
        """Every change of the agent's description (a building's physical parameters), oldest first."""
        return await self.send(self._calls.agent_history(community_id, agent_id))

    async def archive_community(self, community_id: int) -> api.CommunityRead:
        """Archive the community (admin): its data kept, its tokens revoked, its schedules stopped."""
        return await self.send(self._calls.archive_community(community_id))

    async def rotate_agent_token(self, community_id: int, agent_id: int) -> api.TokenIssued:
        """Issue the agent a new bearer token (admin), shown once; the old one stops working."""
        return await self.send(self._calls.rotate_agent_token(community_id, agent_id))

    async def issue_ven_client(self, community_id: int, agent_id: int) -> api.VenClientIssued:
        """``POST /communities/{id}/agents/{agent_id}/ven-client`` (the agent itself or the admin): OpenADR 3
        VEN client credentials for the token endpoint, the secret shown once; a previous client stops working."""
        return await self.send(self._calls.issue_ven_client(community_id, agent_id))

    async def revoke_ven_client(self, community_id: int, agent_id: int) -> None:
        """``DELETE /communities/{id}/agents/{agent_id}/ven-client``: the agent's VEN client and its access
        tokens stop working (404 when it has none)."""
        await self.send(self._calls.revoke_ven_client(community_id, agent_id))

    async def rotate_enrollment_key(self, community_id: int) -> api.EnrollmentKeyIssued:
        """Issue the community a new enrollment key (admin), shown once; agents keep their tokens."""
        return await self.send(self._calls.rotate_enrollment_key(community_id))

    async def put_forecast(self, community_id: int, agent_id: int, body: SeriesBody) -> api.ForecastRead:
        """Upload a PV forecast a_i(t): a series (JSON), ``{"supply_kwh": [...]}``, or CSV text; a new version."""
        return await self.send(self._calls.put_forecast(community_id, agent_id, body))

    async def build_pv_forecast(self, community_id: int, agent_id: int, body: Body) -> api.ForecastRead:
        """``PUT …/agents/{agent_id}/forecast/pv``: a PV forecast built by the server from the array and a
        weather series (a :class:`~microclear_client.models.PVForecastBuild` or its JSON), stored as the agent's
        upload; 501 ``not-implemented`` when the server lacks ``microclear[pv]``."""
        return await self.send(self._calls.build_pv_forecast(community_id, agent_id, body))

    async def get_forecast(self, community_id: int, agent_id: int) -> api.ForecastRead:
        """``GET …/agents/{agent_id}/forecast`` (the agent itself or the admin): its latest PV forecast; 404
        ``not-found`` before its first upload."""
        return await self.send(self._calls.get_forecast(community_id, agent_id))

    async def list_forecasts(self, community_id: int, agent_id: int) -> list[api.ForecastRead]:
        """``GET …/agents/{agent_id}/forecasts`` (the agent itself or the admin): every version of its PV
        forecast, oldest first."""
        return await self.send(self._calls.list_forecasts(community_id, agent_id))

    async def put_ambient(self, community_id: int, agent_id: int, body: SeriesBody) -> api.AmbientRead:
        """Upload a building's ambient temperature θ_amb(t) (°C): a series or CSV text."""
        return await self.send(self._calls.put_ambient(community_id, agent_id, body))

    async def list_ambient(self, community_id: int, agent_id: int) -> list[api.AmbientRead]:
        """``GET …/agents/{agent_id}/ambient`` (the agent itself or the admin): every ambient-temperature
        upload of the building, oldest first."""
        return await self.send(self._calls.list_ambient(community_id, agent_id))

    async def put_metered(self, community_id: int, agent_id: int, body: SeriesBody) -> api.MeteredRead:
        """Upload metered net energy (kWh, > 0 exported) for intervals that have ended."""
        return await self.send(self._calls.put_metered(community_id, agent_id, body))

    async def list_metered(self, community_id: int, agent_id: int) -> list[api.MeteredRead]:
        """``GET …/agents/{agent_id}/metered`` (the agent itself or the admin): every metered upload of the
        building, oldest first."""
        return await self.send(self._calls.list_metered(community_id, agent_id))

    async def put_base_load(self, community_id: int, agent_id: int, body: SeriesBody) -> api.BaseLoadRead:
        """Upload an agent's base load (kWh per interval, ≥ 0), taken from its PV in every window it covers."""
        return await self.send(self._calls.put_base_load(community_id, agent_id, body))

    async def list_base_load(self, community_id: int, agent_id: int) -> list[api.BaseLoadRead]:
        """``GET …/agents/{agent_id}/base-load`` (the agent itself or the admin): every base-load upload of
        the agent, oldest first."""
        return await self.send(self._calls.list_base_load(community_id, agent_id))

    async def put_sessions(self, community_id: int, agent_id: int, body: Body) -> api.EvSessionsRead:
        """``PUT …/agents/{agent_id}/sessions``: an EV's charging sessions (``{"sessions": [{"arrival",
        "departure", "soc_at_arrival_kwh", "target_soc_kwh"}]}``, optionally ``from``/``to``), replacing the
        ones known over that span; 422 names a session that overlaps another or cannot reach its target."""
        return await self.send(self._calls.put_sessions(community_id, agent_id, body))

    async def list_sessions(self, community_id: int, agent_id: int) -> api.EvSessionsRead:
        """``GET …/agents/{agent_id}/sessions`` (the EV itself or the admin): its sessions not yet ended."""
        return await self.send(self._calls.list_sessions(community_id, agent_id))

    async def put_state(self, community_id: int, agent_id: int, body: Body) -> api.StateRead:
        """Report a measured state x at a time (``{"at", "x"}``, ``{"at", "indoor_c"}`` or ``{"at", "soc_kwh"}``)."""
        return await self.send(self._calls.put_state(community_id, agent_id, body))

    async def get_state(self, community_id: int, agent_id: int) -> api.StateRead:
        """``GET …/agents/{agent_id}/state`` (the agent itself or the admin): its latest measured state; 404
        ``not-found`` before its first report."""
        return await self.send(self._calls.get_state(community_id, agent_id))

    # --- the grid connection's series ---------------------------------------------------

    async def put_tariff(self, community_id: int, quantity: api.TariffQuantity, body: SeriesBody) -> api.TariffRead:
        """Upload a series of the grid connection (admin): π_t, ρ_t (currency/kWh or /MWh) or a limit (kWh)."""
        return await self.send(self._calls.put_tariff(community_id, quantity, body))

    async def list_tariffs(self, community_id: int, quantity: api.TariffQuantity) -> list[api.TariffRead]:
        """``GET /communities/{id}/grid/series/{quantity}`` (admin or the community's agents): every upload
        of that series of the grid connection, oldest first."""
        return await self.send(self._calls.list_tariffs(community_id, quantity))

    # --- clearing -----------------------------------------------------------------------

    async def clear(
        self,
        community_id: int | None = None,
        *,
        start: datetime | str | None = None,
        end: datetime | str | None = None,
        intervals: int | None = None,
        lookahead: str | None = None,
        as_of: datetime | str | None = None,
        body: Body | None = None,
        wait: bool = True,
        timeout: float = 600.0,
        schedules: bool = False,
    ) -> api.RunRead:
        """``POST /clear``: the run of the community's window (default: its default window),
        solved ``lookahead`` (ISO 8601, e.g. ``"PT12H"``; default the community's) past its end:
        its summary (``agents`` None), or with the schedules the caller may see (``schedules``).

        ``wait=True``: the finished run — the service's answer, or, when it answered 202, the
        run its ``Location`` names, polled (after ``Retry-After``, else every ``poll_seconds``)
        until it finished or ``timeout`` seconds passed (``MicroclearError`` ``timeout``); a
        failed run raises its problem.  ``wait=False``: the pending run at once.
        """
        window = {"start": start, "end": end, "intervals": intervals, "lookahead": lookahead, "as_of": as_of}
        call = self._calls.clear(clear_body(body, community_id, wait, window), schedules=schedules)
        response = await self.send_raw(call)
        run = call.parse(response)
        if response.status_code != 202 or not wait:
            return run
        pause = retry_after_seconds(response)
        first = pause or self.poll_seconds
        return await self.wait_for_run(location(response), timeout=timeout, first_delay=first, schedules=schedules)

    async def wait_for_run(
        self,
        run: int | str,
        *,
        timeout: float = 600.0,
        first_delay: float | None = None,
        schedules: bool = False,
    ) -> api.RunRead:
        """Poll a run (its id or ``Location``) until it finished, after ``first_delay`` seconds if
        given, then after each answer's ``Retry-After`` or every ``poll_seconds``; a failed run
        raises its problem, and ``timeout`` seconds without an end raise ``timeout``.  The run's
        summary, or with the schedules the caller may see (``schedules``)."""
        calls = self._calls
        call = (
            calls.get_run(run, schedules=schedules)
            if isinstance(run, int)
            else calls.get_run_at(run, schedules=schedules)
        )
        deadline = self.clock() + timeout
        if first_delay is not None:
            await self.sleep(first_delay)
        while True:
            response = await self.send_raw(call)
            found = call.parse(response)
            if run_finished(found):
                return run_outcome(found)
            if self.clock() >= deadline:
                raise wait_timeout(f"run {found.id}", timeout, run_id=found.id)
            await self.sleep(retry_after_seconds(response) or self.poll_seconds)

    async def get_run(self, run_id: int, *, schedules: bool = False) -> api.RunRead:
        """``GET /clearings/{run_id}`` (admin or the agents of its community): the run as it is now, queued,
        running or finished (a failed run is returned, not raised: :meth:`wait_for_run` raises it); 404
        ``not-found`` if there is no such run.  Its summary, or with the schedules the caller may see
        (``schedules``)."""
        return await self.send(self._calls.get_run(run_id, schedules=schedules))

    async def list_runs(
        self,
        community_id: int,
        *,
        limit: int | None = None,
        before: int | None = None,
        start: datetime | None = None,
        end: datetime | None = None,
        schedules: bool = False,
    ) -> list[api.RunRead]:
        """The community's runs, newest first (``before``: the last id of the previous page;
        ``start``/``end``: only runs whose window overlaps); summaries (``agents`` None) unless
        ``schedules``, which adds every agent's schedule as ``GET …/clearings?include=schedules``."""
        call = self._calls.list_runs(
            community_id, limit=limit, before=before, start=start, end=end, schedules=schedules
        )
        return await self.send(call)

    async def snapshot(self, run_id: int) -> RunSnapshot:
        """The exact inputs a run solved (admin)."""
        return await self.send(self._calls.snapshot(run_id))

    async def replay(self, run_id: int) -> api.ReplayRead:
        """Re-solve a run from its snapshot alone and compare (admin)."""
        return await self.send(self._calls.replay(run_id))

    async def price_curve(self, community_id: int, start: datetime, end: datetime) -> api.PriceCurveRead:
        """The firm price λ*_t of every interval in [start, end)."""
        return await self.send(self._calls.price_curve(community_id, start, end))

    async def price_curve_csv(self, community_id: int, start: datetime, end: datetime) -> str:
        """``GET /communities/{id}/prices?format=csv``: :meth:`price_curve` as CSV text
        (``start,end,price_<CUR>_per_kWh,run_id,local_start`` and the λ†, π and ρ the run cleared it
        against; a cell empty where there is no value)."""
        return await self.send(self._calls.price_curve_csv(community_id, start, end))

    async def statement(self, community_id: int, start: datetime, end: datetime) -> api.StatementRead:
        """Payments at the firm prices over [start, end): rows, imbalance, grid lines, totals."""
        return await self.send(self._calls.statement(community_id, start, end))

    async def statement_csv(self, community_id: int, start: datetime, end: datetime) -> str:
        """``GET /communities/{id}/statements?format=csv``: :meth:`statement`'s lines as CSV text, interval
        by interval (``start,end,line,agent_id,name,price_<CUR>_per_kWh,energy_kWh,amount_<CUR>,run_id``)."""
        return await self.send(self._calls.statement_csv(community_id, start, end))

    # --- plots ----------------------------------------------------------------------------

    async def prices_plot(self, run_id: int, fmt: Literal["svg", "png"] = "svg", *, tz: str | None = None) -> bytes:
        """λ*_t against λ† as SVG or PNG (the community's time zone, or ``tz``)."""
        return await self.send(self._calls.plot(run_id, "prices", fmt, tz))

    async def schedule_plot(self, run_id: int, *, tz: str | None = None) -> bytes:
        """h_i(t) and e_i(t) of the agents the caller may see, SVG."""
        return await self.send(self._calls.plot(run_id, "schedule", "svg", tz))

    async def payments_plot(self, run_id: int, *, tz: str | None = None) -> bytes:
        """λ*_t·e_i(t) per building, SVG."""
        return await self.send(self._calls.plot(run_id, "payments", "svg", tz))

    # --- shaping and jobs -----------------------------------------------------------------

    async def delta_max(
        self, community_id: int, method: str | None = None, *, body: Body | None = None, timeout: float = 600.0
    ) -> api.ShapingRead:
        """``POST /admin/communities/{id}/delta-max``: δ_max computed (``method``: safe, bisection,
        theorem2, theorem3, regula-falsi; ``body`` for steps, apply, a window and the safe search's
        scan and box), waited for."""
        plain = {**plain_body(body), **({"method": method} if method else {}), "wait": True}
        call = self._calls.delta_max(community_id, plain)
        response = await self.send_raw(call)
        if response.status_code != 202:
            return call.parse(response)
        queued = api.JobRead.model_validate_json(response.content)
        pause = retry_after_seconds(response) or self.poll_seconds
        await self.wait_for_job(queued.id, timeout=timeout, first_delay=pause)
        return await self.latest_delta_max(community_id)  # the job's result (or a newer one, made since)

    async def submit_delta_max(
        self, community_id: int, method: str | None = None, *, body: Body | None = None
    ) -> api.JobRead:
        """Queue a δ_max computation (``"wait": false``): the job; follow it with :meth:`get_job`,
        :meth:`job_events` or :meth:`wait_for_job`."""
        plain = {**plain_body(body), **({"method": method} if method else {})}
        return await self.send(self._calls.submit_delta_max(community_id, plain))

    async def latest_delta_max(self, community_id: int) -> api.ShapingRead:
        """``GET /admin/communities/{id}/delta-max`` (admin): the latest δ_max computed; 404 ``not-found``
        before the first."""
        return await self.send(self._calls.latest_delta_max(community_id))

    async def get_job(self, job_id: int) -> api.JobRead:
        """``GET /jobs/{job_id}`` (admin; an agent for its community's clearing jobs): the job and its
        progress as they are now (a failed job is returned, not raised: :meth:`wait_for_job` raises it)."""
        return await self.send(self._calls.get_job(job_id))

    async def wait_for_job(
        self,
        job_id: int,
        *,
        timeout: float = 600.0,
        first_delay: float | None = None,
    ) -> api.JobRead:
        """Poll a job until it finished (as :meth:`wait_for_run`); a failed job raises its problem."""
        call = self._calls.get_job(job_id)
        deadline = self.clock() + timeout
        if first_delay is not None:
            await self.sleep(first_delay)
        while True:
            response = await self.send_raw(call)
            job = call.parse(response)
            if job_finished(job):
                if str(job.status) == "failed":
                    raise job_failure(job)
                return job
            if self.clock() >= deadline:
                raise wait_timeout(f"job {job_id}", timeout, job_id=job_id)
            await self.sleep(retry_after_seconds(response) or self.poll_seconds)

    async def job_events(self, job_id: int) -> AsyncIterator[JobEvent]:
        """``GET /jobs/{id}/events``: the job's events as they come, until ``end``."""
        call = self._calls.job_events(job_id)
        async with self._http.stream("GET", call.path, headers=self._headers(call)) as response:
            if not response.is_success:
                await response.aread()
                raise MicroclearError.from_response(response)
            parser = EventParser()
            async for line in response.aiter_lines():
                for event in parser.feed(line):
                    yield event
                    if event.event == "end":
                        return

    # --- schedules ----------------------------------------------------------------------------

    async def create_schedule(self, community_id: int, body: Body) -> api.ScheduleRead:
        """A day-ahead (``{"kind": "day_ahead", "gate_closure": "12:00"}``) or rolling schedule (admin)."""
        return await self.send(self._calls.create_schedule(community_id, body))

    async def list_schedules(self, community_id: int) -> list[api.ScheduleRead]:
        """``GET /communities/{id}/schedules`` (admin): the community's schedules."""
        return await self.send(self._calls.list_schedules(community_id))

    async def update_schedule(self, community_id: int, schedule_id: int, body: Body) -> api.ScheduleRead:
        """``PATCH /communities/{id}/schedules/{schedule_id}`` (admin): pause or resume the schedule
        (``{"paused": true}``; a resumed schedule does not fire the slots it missed)."""
        return await self.send(self._calls.update_schedule(community_id, schedule_id, body))

    async def delete_schedule(self, community_id: int, schedule_id: int) -> None:
        """``DELETE /communities/{id}/schedules/{schedule_id}`` (admin): delete the schedule (the service
        answers 204; the call returns None)."""
        await self.send(self._calls.delete_schedule(community_id, schedule_id))

    async def list_schedule_slots(self, community_id: int, schedule_id: int) -> list[api.ScheduleSlotRead]:
        """``GET …/schedules/{schedule_id}/slots`` (admin): what the schedule did with each window (fire,
        late, skip, failed), oldest window first."""
        return await self.send(self._calls.list_schedule_slots(community_id, schedule_id))

    # --- alerts ----------------------------------------------------------------------------

    async def list_alerts(
        self,
        community_id: int,
        *,
        kinds: list[str] | None = None,
        since: datetime | None = None,
        until: datetime | None = None,
        acknowledged: bool | None = None,
        limit: int | None = None,
        before: int | None = None,
    ) -> list[api.AlertRead]:
        """The community's alerts, newest first (admin): of ``kinds``, at in [since, until), acknowledged or not."""
        call = self._calls.list_alerts(
            community_id, kinds=kinds, since=since, until=until, acknowledged=acknowledged, limit=limit, before=before
        )
        return await self.send(call)

    async def acknowledge_alert(self, community_id: int, alert_id: int) -> api.AlertRead:
        """``POST …/alerts/{alert_id}/acknowledge`` (admin): the alert, marked seen; acknowledging it
        again keeps the first acknowledgement."""
        return await self.send(self._calls.acknowledge_alert(community_id, alert_id))

    async def create_webhook(self, community_id: int, body: Body) -> api.WebhookRead:
        """Register ``{"url", "secret"}`` for the community's new alerts (admin)."""
        return await self.send(self._calls.create_webhook(community_id, body))

    async def list_webhooks(self, community_id: int) -> list[api.WebhookRead]:
        """``GET /communities/{id}/webhooks`` (admin): the community's webhooks, without their secrets."""
        return await self.send(self._calls.list_webhooks(community_id))

    async def delete_webhook(self, community_id: int, webhook_id: int) -> None:
        """``DELETE /communities/{id}/webhooks/{webhook_id}`` (admin): stop sending to the webhook; its
        pending deliveries go with it (the service answers 204; the call returns None)."""
        await self.send(self._calls.delete_webhook(community_id, webhook_id))

    async def list_webhook_deliveries(self, community_id: int, webhook_id: int) -> list[api.DeliveryRead]:
        """``GET …/webhooks/{webhook_id}/deliveries`` (admin): what was sent to the webhook and how it
        went, newest first."""
        return await self.send(self._calls.list_webhook_deliveries(community_id, webhook_id))

    # --- OpenADR 3: the read-only VTN subset ------------------------------------------------

    async def openadr_programs(self, *, skip: int | None = None, limit: int | None = None) -> list[api.OpenADRProgram]:
        """The communities the caller may see as OpenADR 3 programs (``docs/openadr.md``)."""
        return await self.send(self._calls.openadr_programs(skip, limit))

    async def openadr_program(self, program_id: str | int) -> api.OpenADRProgram:
        """``GET /openadr3/3.0.1/programs/{programID}``: one community as an OpenADR 3 program; 404
        ``not-found`` if the caller may see no such program."""
        return await self.send(self._calls.openadr_program(str(program_id)))

    async def openadr_events(
        self, program_id: str | int | None = None, *, skip: int | None = None, limit: int | None = None
    ) -> list[api.OpenADREvent]:
        """PRICE events (a run's share of the price curve), of one program or of every one the caller may see."""
        pid = None if program_id is None else str(program_id)
        return await self.send(self._calls.openadr_events(pid, skip, limit))

    async def openadr_event(self, event_id: str | int) -> api.OpenADREvent:
        """``GET /openadr3/3.0.1/events/{eventID}``: one PRICE event (a run's share of its community's price
        curve); 404 ``not-found`` when the run has none, 403 ``forbidden`` for another community's run."""
        return await self.send(self._calls.openadr_event(str(event_id)))

    async def openadr_subscriptions(
        self,
        program_id: str | int | None = None,
        *,
        client_name: str | None = None,
        skip: int | None = None,
        limit: int | None = None,
    ) -> list[api.OpenADRSubscription]:
        """``GET /openadr3/3.0.1/subscriptions``: the caller's subscriptions (the admin's: all)."""
        program = None if program_id is None else str(program_id)
        return await self.send(self._calls.openadr_subscriptions(program, client_name, skip, limit))

    async def openadr_subscribe(self, body: Body) -> api.OpenADRSubscription:
        """``POST /openadr3/3.0.1/subscriptions``: subscribe to a program's events (an
        :class:`~microclear_client.models.OpenADRSubscriptionWrite` or its JSON); each new or changed event is
        POSTed to the callbacks as an OpenADR 3 notification."""
        return await self.send(self._calls.openadr_subscribe(body))

    async def openadr_subscription(self, subscription_id: str | int) -> api.OpenADRSubscription:
        """``GET /openadr3/3.0.1/subscriptions/{subscriptionID}``."""
        return await self.send(self._calls.openadr_subscription(str(subscription_id)))

    async def openadr_replace_subscription(self, subscription_id: str | int, body: Body) -> api.OpenADRSubscription:
        """``PUT /openadr3/3.0.1/subscriptions/{subscriptionID}``: the subscription as sent."""
        return await self.send(self._calls.openadr_replace_subscription(str(subscription_id), body))

    async def openadr_unsubscribe(self, subscription_id: str | int) -> api.OpenADRSubscription:
        """``DELETE /openadr3/3.0.1/subscriptions/{subscriptionID}``: the subscription as it was."""
        return await self.send(self._calls.openadr_unsubscribe(str(subscription_id)))

    async def openadr_notifications(self, subscription_id: str | int) -> list[api.NotificationRead]:
        """``GET /openadr3/3.0.1/subscriptions/{subscriptionID}/notifications``: what was sent to the
        subscription's callbacks and how it went (pending, delivered, failed), newest first."""
        return await self.send(self._calls.openadr_notifications(str(subscription_id)))

    async def openadr_reports(
        self,
        program_id: str | int | None = None,
        *,
        event_id: str | int | None = None,
        skip: int | None = None,
        limit: int | None = None,
    ) -> list[api.OpenADRReport]:
        """``GET /openadr3/3.0.1/reports``: the caller's usage reports (the admin's: all)."""
        program = None if program_id is None else str(program_id)
        event = None if event_id is None else str(event_id)
        return await self.send(self._calls.openadr_reports(program, event, skip, limit))

    async def openadr_report_usage(self, body: Body) -> api.OpenADRReport:
        """``POST /openadr3/3.0.1/reports``: a building's usage report (an
        :class:`~microclear_client.models.OpenADRReportWrite` or its JSON); its USAGE per interval becomes the
        building's metered energy, with the opposite sign."""
        return await self.send(self._calls.openadr_report_usage(body))

    async def openadr_report(self, report_id: str | int) -> api.OpenADRReport:
        """``GET /openadr3/3.0.1/reports/{reportID}``."""
        return await self.send(self._calls.openadr_report(str(report_id)))

    async def openadr_replace_report(self, report_id: str | int, body: Body) -> api.OpenADRReport:
        """``PUT /openadr3/3.0.1/reports/{reportID}``: a corrected report, uploaded again."""
        return await self.send(self._calls.openadr_replace_report(str(report_id), body))

    async def openadr_auth_server(self) -> api.OpenADRAuthServer:
        """``GET /openadr3/3.0.1/auth/server``: the token endpoint's URL (``tokenURL``)."""
        return await self.send(self._calls.openadr_auth_server())

    async def openadr_token(self, client_id: str, client_secret: str, scope: str | None = None) -> api.OAuthToken:
        """``POST /openadr3/3.0.1/auth/token``: an access token for a VEN client's credentials (OAuth 2.0
        client credentials, sent in the form body); a refusal raises :class:`MicroclearError` whose
        ``extensions["error"]`` is RFC 6749's code (``invalid_client``, ``invalid_scope``, …)."""
        return await self.send(self._calls.openadr_token(client_id, client_secret, scope))

    # --- the dashboard ------------------------------------------------------------------------

    async def dashboard_page(self, community_id: int) -> str:
        """``GET /communities/{id}/dashboard``: the community dashboard, an HTML page (it takes no token:
        the page signs in with one)."""
        return await self.send(self._calls.dashboard_page(community_id))

    async def dashboard_data(self, community_id: int) -> api.DashboardRead:
        """``GET /communities/{id}/dashboard/data``: what the dashboard shows (admin: everything; an agent:
        the prices and its own data)."""
        return await self.send(self._calls.dashboard_data(community_id))

    async def dashboard_history(
        self, community_id: int, first: date | None = None, last: date | None = None
    ) -> api.DashboardHistory:
        """``GET /communities/{id}/dashboard/history``: the local days ``first`` … ``last`` (inclusive, at
        most 31; default the week to tomorrow): the firm prices with the λ†, π and ρ they were cleared
        against, each day's statement in brief and (admin) the alerts with the intervals they name."""
        return await self.send(self._calls.dashboard_history(community_id, first, last))
