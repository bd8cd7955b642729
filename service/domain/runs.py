"""The service layer for clearing runs and shaping caps: submit jobs, read their outcome.

Submitting freezes the community's inputs into the job (validated: agents present, every
forecast present, the solver's market rules) so the worker never reads half-changed
rows; the worker (:mod:`service.worker`) solves and records the outcome.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy.orm import Session

import service.bridge as clearing
import service.store.repository as repo
from service.domain.auth import Principal, require_admin, require_member
from service.problems import ProblemError, forbidden, limit_exceeded, not_found
from service.schemas import DeltaMaxRequest, JobRead, ReplayRead, RunRead, ShapingRead
from service.store.models import ClearingRun, Community, Job, ShapingResult


def _community(session: Session, community_id: int) -> Community:
    c = repo.get_community(session, community_id)
    if c is None:
        raise not_found("community", community_id)
    return c


# --- clearing --------------------------------------------------------------------------


def require_queue_room(session: Session, max_queued: int | None) -> None:
    """503 ``overloaded`` (with Retry-After) when ``max_queued`` jobs are already waiting."""
    if max_queued is None:
        return
    queued = repo.count_queued(session)
    if queued >= max_queued:
        raise ProblemError(
            503,
            "overloaded",
            f"{queued} jobs are queued, the limit max_queued_jobs = {max_queued} (MICROCLEAR_MAX_QUEUED_JOBS); "
            "retry later",
            limit="max_queued_jobs",
            retry_after=5,
        )


def submit_clear(
    session: Session, p: Principal, community_id: int, *, max_queued: int | None = None
) -> tuple[int, int]:
    """Queue a clearing of the community's current inputs; returns (run id, job id)."""
    require_member(p, community_id)
    c = _community(session, community_id)
    require_queue_room(session, max_queued)
    inputs = clearing.freeze_inputs(session, c)
    clearing.require_solvable(inputs)
    job = repo.add_job(session, kind="clear", community_id=c.id, payload={})
    run = repo.add_run(
        session,
        ClearingRun(
            community_id=c.id, job_id=job.id, status="queued", requested_by=p.label, snapshot={"inputs": inputs}
        ),
    )
    job.payload = {"clearing_run_id": run.id}
    repo.flush(session)
    return run.id, job.id


def _run(session: Session, p: Principal, run_id: int) -> ClearingRun:
    run = repo.get_run(session, run_id)
    if run is None:
        raise not_found("clearing run", run_id)
    require_member(p, run.community_id)
    return run


def read_run(session: Session, p: Principal, run_id: int) -> RunRead:
    return clearing.run_read(_run(session, p, run_id), p)


def list_runs(
    session: Session, p: Principal, community_id: int, *, limit: int | None = None, before: int | None = None
) -> list[RunRead]:
    """The community's runs as the caller may see them, newest first (a page of ``limit``
    runs with ids below ``before``)."""
    require_member(p, community_id)
    _community(session, community_id)
    return [clearing.run_read(r, p) for r in repo.list_runs(session, community_id, limit=limit, before=before)]


def latest_succeeded_run(session: Session, p: Principal, community_id: int) -> RunRead | None:
    run = repo.latest_succeeded_run(session, community_id)
    return clearing.run_read(run, p) if run is not None else None


def run_snapshot(session: Session, p: Principal, run_id: int) -> dict[str, Any]:
    require_admin(p)
    return _run(session, p, run_id).snapshot


def _replayable(session: Session, p: Principal, run_id: int) -> ClearingRun:
    require_admin(p)
    run = _run(session, p, run_id)
    if run.status != "succeeded" or run.results is None or run.snapshot_hash is None:
        raise ProblemError(
            409, "conflict", f"clearing run {run_id} is {run.status}; only a succeeded run can be replayed"
        )
    return run


def replay_run(session: Session, p: Principal, run_id: int) -> tuple[int, str, dict[str, Any], list[float]]:
    """The frozen values a replay needs (no ORM objects leave the session)."""
    run = _replayable(session, p, run_id)
    assert run.results is not None and run.snapshot_hash is not None
    return run.id, run.snapshot_hash, run.snapshot, list(run.results["prices"])


def replay_read(run_id: int, snapshot_hash: str, snapshot: dict[str, Any], recorded: list[float]) -> ReplayRead:
    """Re-solve a snapshot and compare with the recorded prices (CPU work: call off the event loop)."""
    if clearing.sha256_of(snapshot) != snapshot_hash:
        raise ProblemError(409, "conflict", f"clearing run {run_id}: the stored snapshot does not match its hash")
    try:
        result = clearing.replay(snapshot)
    except Exception as exc:
        import solver

        if isinstance(exc, solver.SolverError):
            raise clearing.problem_from_solver_error(exc, context="replay") from None
        raise
    prices = result.prices.tolist()
    diff = max((abs(a - b) for a, b in zip(prices, recorded, strict=True)), default=0.0)
    return ReplayRead(
        run_id=run_id,
        snapshot_hash=snapshot_hash,
        prices=prices,
        recorded_prices=recorded,
        max_abs_difference=diff,
        same=diff <= 1e-9 * max(1.0, max(abs(x) for x in recorded)),
    )


# --- shaping ---------------------------------------------------------------------------


def submit_delta_max(
    session: Session,
    p: Principal,
    community_id: int,
    body: DeltaMaxRequest,
    *,
    max_queued: int | None = None,
    max_steps: int | None = None,
) -> int:
    """Queue a δ_max computation; returns the job id."""
    require_admin(p)
    steps = getattr(body, "steps", None)
    if steps is not None and max_steps is not None and steps > max_steps:
        raise limit_exceeded("max_bisection_steps", steps, max_steps, "steps", field="steps")
    c = _community(session, community_id)
    require_queue_room(session, max_queued)
    inputs = clearing.freeze_inputs(session, c)
    clearing.require_solvable(inputs)
    apply = body.apply if body.apply is not None else body.method == "bisection"
    job = repo.add_job(
        session,
        kind="delta_max",
        community_id=c.id,
        payload={"method": body.method, "apply": apply, "inputs": inputs, "steps": steps},
    )
    return job.id


def shaping_read(s: ShapingResult) -> ShapingRead:
    return ShapingRead(
        id=s.id,
        community_id=s.community_id,
        method=s.method,
        delta_max=s.delta_max,
        applied=s.applied,
        price_cap=float(s.result.get("price_cap", 0.0)),
        created_at=s.created_at,
        result=s.result,
    )


def latest_delta_max(session: Session, p: Principal, community_id: int) -> ShapingRead:
    require_admin(p)
    _community(session, community_id)
    s = repo.latest_shaping_result(session, community_id)
    if s is None:
        raise ProblemError(
            404,
            "not-found",
            f"no δ_max computed yet for community {community_id}; POST to compute one",
            resource="delta_max",
        )
    return shaping_read(s)


def job_outcome(session: Session, job_id: int) -> tuple[str, ShapingRead | None, dict[str, Any] | None]:
    """(status, shaping result, error) of a δ_max job."""
    job = repo.get_job(session, job_id)
    if job is None:
        raise not_found("job", job_id)
    s = repo.shaping_for_job(session, job_id)
    return job.status, shaping_read(s) if s else None, job.error


def job_read(job: Job) -> JobRead:
    return JobRead(
        id=job.id,
        kind=job.kind,
        status=job.status,  # type: ignore[arg-type]
        community_id=job.community_id,
        created_at=job.created_at,
        started_at=job.started_at,
        finished_at=job.finished_at,
        result=job.result,
        error=job.error,
        progress=job.progress,
    )


def can_see_job(p: Principal, job: Job) -> bool:
    """The admin sees every job; an agent sees the clearing jobs of its own community."""
    return p.role == "admin" or (p.role == "agent" and p.community_id == job.community_id and job.kind == "clear")


def read_job(session: Session, p: Principal, job_id: int) -> JobRead:
    """A job with its progress: admin, or an agent of the job's community for a clearing job.

    A non-admin gets 403 for a job it may not see and for an unknown id alike (it learns
    nothing about other communities' jobs).
    """
    if p.role != "agent":
        require_admin(p)
    job = repo.get_job(session, job_id)
    if job is None or not can_see_job(p, job):
        if p.role != "admin":
            raise forbidden("this needs the admin token, or an agent token of the community of this clearing job")
        raise not_found("job", job_id)
    return job_read(job)


def read_job_unchecked(session: Session, job_id: int) -> JobRead:
    """A job already authorised for this caller (the event stream re-reads it)."""
    job = repo.get_job(session, job_id)
    if job is None:
        raise not_found("job", job_id)
    return job_read(job)


def job_done(session: Session, job_id: int) -> bool:
    return repo.job_status(session, job_id) in ("succeeded", "failed", None)
