"""Solver jobs: their state and progress, polled or streamed as server-sent events."""

from __future__ import annotations

import asyncio
import contextlib
import time
from collections.abc import AsyncIterator
from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import StreamingResponse

import service.domain.runs as jobs
from service.schemas import JobRead
from service.web.deps import CallerDep
from service.web.errors import PROBLEM

router = APIRouter(tags=["jobs"])

#: how often the stream re-reads the job (a worker in another process writes progress to the database)
POLL_SECONDS = 0.5
#: a comment line at least this often keeps proxies from closing an idle stream
KEEPALIVE_SECONDS = 15.0
FINISHED = ("succeeded", "failed")

EVENTS_DOC = """\
`text/event-stream`.  Each event's `data` is the job as in `GET /jobs/{id}` (JSON):

* `event: job` — sent first, then whenever the status or the progress changes
  (a bisection step: `progress.step` of `progress.steps`, `bracket`, `lambda_bar`);
* `event: end` — the job succeeded or failed; the server then closes the stream.

Comment lines (`: keep-alive`) are sent every 15 s while nothing changes.  Browsers'
`EventSource` cannot send an `Authorization` header: use `fetch` with a streaming
reader (as the dashboard does), or `curl -N -H 'Authorization: Bearer …'`.
"""


@router.get(
    "/jobs/{job_id}",
    summary="A solver job and its progress (admin; an agent for its community's clearing jobs)",
    responses={403: PROBLEM, 404: PROBLEM},
)
async def get_job(job_id: int, caller: CallerDep) -> JobRead:
    """``progress`` holds the last recorded bisection step of a δ_max job, or of a clearing
    job that recomputes a stale cap (written at most every 0.5 s, always the first and the
    last step)."""
    return await caller.read(lambda s, p: jobs.read_job(s, p, job_id))


def sse(event: str, data: str, event_id: int) -> str:
    """One server-sent event (``data`` must be a single line, e.g. compact JSON)."""
    return f"id: {event_id}\nevent: {event}\ndata: {data}\n\n"


async def job_events(request: Request, runtime: Any, job_id: int, first: JobRead) -> AsyncIterator[str]:
    """Events until the job finishes or the client goes away; never blocks the event loop
    (database reads run on the thread pool, waits are ``asyncio`` waits)."""
    yield "retry: 2000\n\n"
    n, last, quiet_since = 0, None, time.monotonic()
    job = first
    while True:
        state = job.model_dump_json()
        if state != last:
            n += 1
            last = state
            quiet_since = time.monotonic()
            yield sse("job", state, n)
        if job.status in FINISHED:
            yield sse("end", state, n + 1)
            return
        if time.monotonic() - quiet_since >= KEEPALIVE_SECONDS:
            quiet_since = time.monotonic()
            yield ": keep-alive\n\n"
        done = runtime.notifier.register(job_id)  # set by the in-process worker when the job ends
        try:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(done.wait(), timeout=POLL_SECONDS)
        finally:
            runtime.notifier.unregister(job_id, done)
        if await request.is_disconnected():
            return
        job = await runtime.run_read(lambda s: jobs.read_job_unchecked(s, job_id))


@router.get(
    "/jobs/{job_id}/events",
    summary="Stream a job's progress as server-sent events until it ends",
    description=EVENTS_DOC,
    response_class=StreamingResponse,
    responses={
        200: {"content": {"text/event-stream": {"schema": {"type": "string"}}}, "description": "the event stream"},
        403: PROBLEM,
        404: PROBLEM,
    },
)
async def stream_job(job_id: int, request: Request, caller: CallerDep) -> StreamingResponse:
    # authorise (401 / 403 / 404 as for GET /jobs/{id}) before the stream starts
    first = await caller.read(lambda s, p: jobs.read_job(s, p, job_id))
    return StreamingResponse(
        job_events(request, caller.runtime, job_id, first),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
    )


__all__ = ["router", "sse"]
