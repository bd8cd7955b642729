"""POST /clear and the clearing runs.

``POST /clear`` is rate-limited and idempotent: it is declared on :data:`idempotent`, whose
routes are :class:`~service.web.idempotency.IdempotentRoute`.
"""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Query, Request, Response
from sqlalchemy.orm import Session

import service.domain.compute as compute
import service.domain.runs as runs
from microclear_client.enums import JobStatus
from microclear_client.models import ClearRequest, ReplayRead, RunRead
from service.bridge import Snapshot
from service.domain.auth import Principal
from service.problems import ProblemError
from service.web.deps import CallerDep, budget
from service.web.errors import PROBLEM
from service.web.idempotency import IdempotentRoute, request_key
from service.web.ratelimit import RATE_LIMITED

router = APIRouter(tags=["clearing"])
#: routes on which a repeated Idempotency-Key gets the first answer (included in :data:`router`)
idempotent = APIRouter(route_class=IdempotentRoute)

#: ``?include=schedules``: a run with the agents' schedules; without it, its summary
Include = Annotated[
    Literal["schedules"] | None,
    Query(
        description="`schedules`: the run with the schedules of the agents the caller may see (`agents`); "
        "without it the run's summary (window, prices, intervals, verdicts, money, the cap; `agents` null)"
    ),
]


@idempotent.post(
    "/clear",
    summary="Clear a community (admin or any of its agents)",
    dependencies=[RATE_LIMITED],
    responses={
        202: {"model": RunRead, "description": "queued; poll the Location"},
        409: PROBLEM,
        422: PROBLEM,
        503: PROBLEM,
    },
)
async def clear(
    body: ClearRequest, caller: CallerDep, request: Request, response: Response, include: Include = None
) -> RunRead:
    """Queue a clearing of a window (default: the community's) with the data recorded now; by
    default wait for it (200).

    With ``"wait": false`` (or when the run takes longer than the wait timeout) answer 202
    with ``Location: /clearings/{id}``.  A run that fails answers with its problem
    (409 / 422 / 503) and the run's id.
    """

    runtime = caller.runtime

    idempotency = request_key(request)

    settings = runtime.settings

    def prepare(session: Session, p: Principal) -> runs.ClearSubmission:
        return runs.prepare_clear(
            session,
            p,
            body.community_id,
            window=body,
            max_intervals=settings.max_horizon,
            engine=settings.solver_engine,
            budget=budget(settings),
        )

    # frozen and validated in a read; the write (on SQLite: the global write lock) only queues it
    submission = await caller.read(prepare)

    def submit(session: Session, p: Principal) -> tuple[Principal, int, int]:
        ids = runs.enqueue_clear(
            session,
            p,
            submission,
            max_queued=settings.max_queued_jobs,
            idempotency=idempotency,
            max_queued_per_community=settings.max_queued_per_community,
            keep_parsed=runtime.worker is not None,  # the embedded worker claims it in this process
        )
        return (p, *ids)

    principal, run_id, job_id = await caller.write(submit)
    runtime.wake_worker()
    location = f"/clearings/{run_id}"
    done = await runtime.wait_for_job(job_id) if body.wait else False
    schedules = include == "schedules"
    run = await runtime.run_read(lambda s: runs.read_run(s, principal, run_id, schedules=schedules))
    if not done:
        response.status_code = 202
        response.headers["Location"] = location
        return run
    if run.status == JobStatus.FAILED and run.failure:
        raise ProblemError.from_dict(run.failure, detail="the clearing failed", run_id=run_id, location=location)
    response.headers["Location"] = location
    return run


@router.get("/clearings/{run_id}", summary="A clearing run (admin or agents of its community)")
async def get_clearing(run_id: int, caller: CallerDep, include: Include = None) -> RunRead:
    """The run as it is now (queued, running or finished): its summary, or with the schedules the
    caller may see (``include=schedules``: an agent sees its own, the admin every agent's)."""
    schedules = include == "schedules"
    return await caller.read(lambda s, p: runs.read_run(s, p, run_id, schedules=schedules))


@router.get("/clearings/{run_id}/snapshot", summary="The exact inputs a run solved (admin)")
async def get_snapshot(run_id: int, caller: CallerDep) -> Snapshot:
    return await caller.read(lambda s, p: runs.run_snapshot(s, p, run_id))


@router.get("/clearings/{run_id}/replay", summary="Re-solve a run from its snapshot alone and compare (admin)")
async def replay(run_id: int, caller: CallerDep) -> ReplayRead:
    runtime = caller.runtime
    values = await caller.read(lambda s, p: runs.replay_run(s, p, run_id, budget=budget(runtime.settings)))
    return await runtime.isolated(compute.replay_in_child, *values, runtime.settings.solver_time_limit_seconds)


router.include_router(idempotent)
