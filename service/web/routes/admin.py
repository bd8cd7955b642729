"""The coordinator's shaping cap: δ_max by the safe search (the default), bisection (Algorithm 1) or Theorems 2 / 3.

Every route of this router is rate-limited (the router declares the dependency).
"""

from __future__ import annotations

from fastapi import APIRouter, Response
from sqlalchemy.orm import Session

import service.domain.jobs as jobs
import service.domain.shaping as shaping
from microclear_client.models import DeltaMaxRequest, JobRead, ShapingRead
from service.bridge import DeltaMaxPayload
from service.domain.auth import Principal
from service.problems import ProblemError
from service.web.deps import CallerDep, budget
from service.web.errors import PROBLEM
from service.web.ratelimit import RATE_LIMITED

router = APIRouter(tags=["admin"], dependencies=[RATE_LIMITED])


@router.post(
    "/admin/communities/{community_id}/delta-max",
    summary="Compute δ_max (admin); a search's result (safe by default) becomes the community's cap",
    responses={202: {"model": JobRead, "description": "queued; poll the Location"}, 409: PROBLEM, 422: PROBLEM},
)
async def compute_delta_max(
    community_id: int, caller: CallerDep, response: Response, body: DeltaMaxRequest | None = None
) -> ShapingRead | JobRead:
    request = body or DeltaMaxRequest()
    runtime = caller.runtime

    settings = runtime.settings

    def prepare(session: Session, p: Principal) -> tuple[DeltaMaxPayload, int]:
        return shaping.prepare_delta_max(
            session,
            p,
            community_id,
            request,
            max_steps=settings.max_bisection_steps,
            max_intervals=settings.max_horizon,
            default_steps=settings.bisection_steps,
            budget=budget(settings),
            max_scan=settings.max_scan_points,
            max_box=settings.max_box_samples,
        )

    # frozen and validated in a read; the write (on SQLite: the global write lock) only queues it
    payload, version = await caller.read(prepare)

    def submit(session: Session, p: Principal) -> tuple[Principal, int]:
        return p, shaping.enqueue_delta_max(
            session,
            p,
            payload,
            version,
            max_queued=settings.max_queued_jobs,
            max_queued_per_community=settings.max_queued_per_community,
        )

    principal, job_id = await caller.write(submit)
    runtime.wake_worker()
    done = await runtime.wait_for_job(job_id) if request.wait else False
    if not done:
        response.status_code = 202
        response.headers["Location"] = f"/jobs/{job_id}"
        return await runtime.run_read(lambda s: jobs.read_job(s, principal, job_id))
    status, outcome, error = await runtime.run_read(lambda s: shaping.job_outcome(s, job_id))
    if outcome is None:
        raise ProblemError.from_dict(error or {}, detail=f"the δ_max job {status}", job_id=job_id)
    return outcome


@router.get("/admin/communities/{community_id}/delta-max", summary="The latest δ_max (admin)")
async def latest_delta_max(community_id: int, caller: CallerDep) -> ShapingRead:
    return await caller.read(lambda s, p: shaping.latest_delta_max(s, p, community_id))
