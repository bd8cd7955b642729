"""Solver jobs: their state and progress, polled or streamed as server-sent events."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator
from typing import Annotated

from fastapi import APIRouter, Depends, Request
from fastapi.sse import EventSourceResponse, ServerSentEvent

import service.domain.jobs as jobs
from microclear_client.enums import JobStatus
from microclear_client.models import JobRead
from service.problems import ProblemError
from service.web.deps import CallerDep, RuntimeDep
from service.web.errors import PROBLEM
from service.web.ratelimit import caller_key

router = APIRouter(tags=["jobs"])

#: how often the stream re-reads the job (a worker in another process writes progress to the database)
POLL_SECONDS = 0.5
#: how long a browser's EventSource waits before it reconnects (the stream's first field)
RETRY_MS = 2000
FINISHED = (JobStatus.SUCCEEDED, JobStatus.FAILED)

EVENTS_DOC = """\
`text/event-stream`.  Each event's `data` is the job as in `GET /jobs/{id}` (JSON):

* `event: job` — sent first, then whenever the status or the progress changes
  (a bisection step: `progress.step` of `progress.steps`, `bracket`, `lambda_bar`);
* `event: end` — the job succeeded or failed; the server then closes the stream.

A comment line (`: ping`) is sent after 15 s without an event.  Browsers'
`EventSource` cannot send an `Authorization` header: use `fetch` with a streaming
reader (as the dashboard does), or `curl -N -H 'Authorization: Bearer …'`.
"""


async def authorised_job(job_id: int, caller: CallerDep) -> JobRead:
    """The job as ``caller`` may see it: 401 / 403 / 404 as for ``GET /jobs/{id}``, before a stream starts."""
    return await caller.read(lambda s, p: jobs.read_job(s, p, job_id))


AuthorisedJob = Annotated[JobRead, Depends(authorised_job)]


async def stream_slot(request: Request, runtime: RuntimeDep, _job: AuthorisedJob) -> AsyncIterator[None]:
    """One of the caller's open-stream slots (``max_event_streams_per_caller``, 429 beyond) and
    of the process's (``max_event_streams``, 503), held until the stream ends."""
    who = caller_key(request.scope)
    full = runtime.streams.take(who)
    settings = runtime.settings
    if full == "per_caller":
        raise ProblemError(
            429,
            "rate-limited",
            f"{settings.max_event_streams_per_caller} event streams are open for this token "
            "(MICROCLEAR_MAX_EVENT_STREAMS_PER_CALLER); close one, or poll GET /jobs/{id}",
            limit="max_event_streams_per_caller",
            retry_after=5,
        )
    if full == "total":
        raise ProblemError(
            503,
            "overloaded",
            f"{settings.max_event_streams} event streams are open (MICROCLEAR_MAX_EVENT_STREAMS); retry later",
            limit="max_event_streams",
            retry_after=5,
        )
    try:
        yield
    finally:
        runtime.streams.give_back(who)


StreamSlot = Annotated[None, Depends(stream_slot)]


@router.get(
    "/jobs/{job_id}",
    summary="A solver job and its progress (admin; an agent for its community's clearing jobs)",
    responses={403: PROBLEM, 404: PROBLEM},
)
async def get_job(job: AuthorisedJob) -> JobRead:
    """``progress`` holds the last recorded bisection step of a δ_max job, or of a clearing
    job that recomputes a stale cap (written at most every 0.5 s, always the first and the
    last step)."""
    return job


@router.get(
    "/jobs/{job_id}/events",
    summary="Stream a job's progress as server-sent events until it ends",
    description=EVENTS_DOC,
    response_class=EventSourceResponse,
    responses={
        200: {"content": {"text/event-stream": {"schema": {"type": "string"}}}, "description": "the event stream"},
        403: PROBLEM,
        404: PROBLEM,
        429: PROBLEM,
        503: PROBLEM,
    },
)
async def stream_job(
    job_id: int, request: Request, runtime: RuntimeDep, first: AuthorisedJob, _slot: StreamSlot
) -> AsyncIterator[ServerSentEvent]:
    """Events until the job finishes or the client goes away; never blocks the event loop
    (database reads run on the thread pool, waits are ``asyncio`` waits).  FastAPI frames
    the events, sends ``: ping`` after 15 s without one and the no-cache headers."""
    yield ServerSentEvent(retry=RETRY_MS)
    n, last = 0, None
    job = first
    while True:
        state = job.model_dump_json()
        if state != last:
            n += 1
            last = state
            yield ServerSentEvent(event="job", raw_data=state, id=str(n))
        if job.status in FINISHED:
            yield ServerSentEvent(event="end", raw_data=state, id=str(n + 1))
            return
        done = runtime.notifier.register(job_id)  # set by the in-process worker when the job ends
        try:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(done.wait(), timeout=POLL_SECONDS)
        finally:
            runtime.notifier.unregister(job_id, done)
        if await request.is_disconnected():
            return
        job = await runtime.run_read(lambda s: jobs.read_job_unchecked(s, job_id))


__all__ = ["router"]
