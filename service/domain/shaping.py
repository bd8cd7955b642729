"""Shaping caps: queue a δ_max computation (the safe search, Algorithm 1, Theorem 2 or 3), read the latest one.

The inputs are frozen at submission into the job's :class:`~service.bridge.DeltaMaxPayload`
(the same :class:`~service.bridge.JobInputs` a clearing solves); the worker
(:class:`service.domain.handlers.DeltaMaxHandler`) computes and records δ_max.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy.orm import Session

import service.store.queue as queue
import service.store.repository as repo
from microclear_client.enums import JobKind, JobStatus, ShapingMethod
from microclear_client.models import DeltaMaxRequest, ShapingRead
from service.bridge import Budget, DeltaMaxPayload, ShapingOutcome
from service.domain.auth import Principal, require_admin
from service.domain.communities import active_community_or_404, community_or_404
from service.domain.inputs import clearing_window, freeze_inputs
from service.domain.jobs import require_community_quota, require_queue_room
from service.problems import ProblemError, limit_exceeded, not_found
from service.store.models import ShapingRecord


def prepare_delta_max(
    session: Session,
    p: Principal,
    community_id: int,
    body: DeltaMaxRequest,
    *,
    max_steps: int | None = None,
    max_intervals: int | None = None,
    default_steps: int = 30,
    budget: Budget | None = None,
    max_scan: int | None = None,
    max_box: int | None = None,
) -> tuple[DeltaMaxPayload, int]:
    """Freeze and check a δ_max computation of the community's inputs over a window (default:
    the default window) as recorded now, with the cost ``budget``: (payload, inputs version).
    ``steps``, ``scan`` and ``box`` are bounded by ``max_steps``, ``max_scan`` and ``max_box``
    (the settings); the budget counts the clearings they plan.  The result is applied as the
    community's cap unless ``apply`` says otherwise — by default for the searches (safe, the
    default method, bisection and regula-falsi), not for the theorem2 / theorem3 bounds.
    Reads only (on SQLite: outside the write lock)."""
    require_admin(p)
    if body.steps is not None and max_steps is not None and body.steps > max_steps:
        raise limit_exceeded("max_bisection_steps", body.steps, max_steps, "steps", field="steps")
    if body.scan is not None and max_scan is not None and body.scan > max_scan:
        raise limit_exceeded("max_scan_points", body.scan, max_scan, "scan", field="scan")
    if body.box is not None and max_box is not None and body.box > max_box:
        raise limit_exceeded("max_box_samples", body.box, max_box, "box", field="box")
    c = active_community_or_404(session, community_id)
    window = clearing_window(c, start=body.start, intervals=body.intervals, end=body.end, lookahead=body.lookahead)
    if max_intervals is not None and window.intervals > max_intervals:
        raise limit_exceeded(
            "max_horizon", window.intervals, max_intervals, "the window's intervals", field="intervals"
        )
    inputs = freeze_inputs(session, c, window)
    inputs.require_solvable()
    method = ShapingMethod(body.method)
    searched = method.searches
    if budget is not None:
        # the clearings the method plans (solver.planned_clearings): for the safe search its scan
        # and, with tracking agents (or a box asked for), the 2n + B box points, which dwarf the
        # steps for large n
        solves = inputs.planned_clearings(method, body.steps or default_steps, scan=body.scan, box=body.box)
        budget.require(inputs.cost(solves), what=f"the δ_max ({method})")
    payload = DeltaMaxPayload(
        inputs=inputs,
        method=method,
        apply=body.apply if body.apply is not None else searched,
        steps=body.steps,
        scan=body.scan,
        box=body.box,
        unreachable=body.unreachable,
    )
    return payload, c.inputs_version


def enqueue_delta_max(
    session: Session,
    p: Principal,
    payload: DeltaMaxPayload,
    inputs_version: int,
    *,
    max_queued: int | None = None,
    max_queued_per_community: int | None = None,
) -> int:
    """Queue a prepared δ_max (a short write: the queue's limits and the job); the job id."""
    require_admin(p)
    c = community_or_404(session, payload.inputs.community.id)
    require_queue_room(session, max_queued)
    require_community_quota(session, c.id, max_queued_per_community)
    job = queue.enqueue(
        session,
        kind=JobKind.DELTA_MAX,
        community_id=c.id,
        payload=payload.model_dump(mode="json"),
        inputs_version=inputs_version,
    )
    return job.id


def submit_delta_max(
    session: Session,
    p: Principal,
    community_id: int,
    body: DeltaMaxRequest,
    *,
    max_queued: int | None = None,
    max_steps: int | None = None,
    max_intervals: int | None = None,
    max_queued_per_community: int | None = None,
    budget: Budget | None = None,
    max_scan: int | None = None,
    max_box: int | None = None,
) -> int:
    """:func:`prepare_delta_max` and :func:`enqueue_delta_max` in one unit of work; the job id."""
    payload, version = prepare_delta_max(
        session,
        p,
        community_id,
        body,
        max_steps=max_steps,
        max_intervals=max_intervals,
        budget=budget,
        max_scan=max_scan,
        max_box=max_box,
    )
    return enqueue_delta_max(
        session, p, payload, version, max_queued=max_queued, max_queued_per_community=max_queued_per_community
    )


def shaping_read(s: ShapingRecord) -> ShapingRead:
    outcome = ShapingOutcome.model_validate(s.result)
    columns = {k: getattr(s, k) for k in ("id", "community_id", "method", "delta_max", "applied", "created_at")}
    return ShapingRead(
        **columns,
        needed=outcome.needed,
        unbounded=outcome.unbounded,
        reason=outcome.reason,
        price_threshold=outcome.price_threshold,
        result=outcome,
    )


def latest_delta_max(session: Session, p: Principal, community_id: int) -> ShapingRead:
    require_admin(p)
    community_or_404(session, community_id)
    s = repo.latest_shaping_result(session, community_id)
    if s is None:
        raise ProblemError(
            404,
            "not-found",
            f"no δ_max computed yet for community {community_id}; POST to compute one",
            resource="delta_max",
        )
    return shaping_read(s)


def job_outcome(session: Session, job_id: int) -> tuple[JobStatus, ShapingRead | None, dict[str, Any] | None]:
    """(status, shaping result, error) of a δ_max job."""
    job = queue.get_job(session, job_id)
    if job is None:
        raise not_found("job", job_id)
    s = repo.shaping_for_job(session, job_id)
    return JobStatus(job.status), shaping_read(s) if s else None, job.error
