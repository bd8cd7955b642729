"""The job queue in the database: enqueue, claim with a lease, renew, fence, release, finish.

A claim gives the job a lease: a fencing token and an expiry that the worker's heartbeat
renews.  A worker that dies stops renewing; once the lease expires another worker claims
the job again — the one requeue path: a worker that stops (or finds its job's process
gone) expires the lease at once with :func:`release`.  Every write of a job's outcome is
preceded, in the same transaction, by :func:`fence`, so a worker that lost its lease
writes nothing and a job yields one result.

PostgreSQL claims with ``SELECT … FOR UPDATE SKIP LOCKED`` (concurrent claimers skip each
other's rows); SQLite's ``BEGIN IMMEDIATE`` (see :mod:`service.store.db`) holds the write
lock from the SELECT to the commit.  Functions flush, never commit.
"""

from __future__ import annotations

import uuid
from collections.abc import Sequence
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import and_, case, delete, func, or_, select, update
from sqlalchemy.orm import Session, aliased

from microclear_client.enums import JobKind, JobStatus
from service.store.models import ClearingRun, Job, WorkerHeartbeat, utcnow


class LeaseLostError(Exception):
    """The job's lease expired and another worker claimed it: this worker must not write."""


def enqueue(
    session: Session, *, kind: JobKind, community_id: int, payload: dict[str, Any], inputs_version: int | None = None
) -> Job:
    """A queued job; ``inputs_version``: the community's count its inputs were frozen at (None: as of earlier)."""
    job = Job(
        kind=kind, status=JobStatus.QUEUED, community_id=community_id, payload=payload, inputs_version=inputs_version
    )
    session.add(job)
    session.flush()
    return job


def get_job(session: Session, job_id: int) -> Job | None:
    return session.get(Job, job_id)


def job_status(session: Session, job_id: int) -> JobStatus | None:
    status = session.scalar(select(Job.status).where(Job.id == job_id))
    return None if status is None else JobStatus(status)


def claim(session: Session, worker: str, *, lease_seconds: float = 30.0) -> Job | None:
    """Claim a job that is queued, or running under an expired lease (its worker died): the
    oldest of the community served least recently, so communities take turns and one
    community's backlog never holds back another's clearing.

    The claim sets a new fencing token ``lease_token`` and ``lease_expires_at`` and counts
    the attempt.
    """
    now = utcnow()
    claimable = or_(
        Job.status == JobStatus.QUEUED,
        and_(Job.status == JobStatus.RUNNING, or_(Job.lease_expires_at.is_(None), Job.lease_expires_at < now)),
    )
    served = aliased(Job)
    last_served = select(func.max(served.started_at)).where(served.community_id == Job.community_id).scalar_subquery()
    never = case((last_served.is_(None), 0), else_=1)  # a community never served goes first
    stmt = select(Job).where(claimable).order_by(never, last_served, Job.id).limit(1)
    if session.get_bind().dialect.name == "postgresql":
        stmt = stmt.with_for_update(skip_locked=True)
    job = session.scalars(stmt).first()
    if job is None:
        return None
    job.status = JobStatus.RUNNING
    job.worker = worker
    job.started_at = now
    job.lease_token = uuid.uuid4().hex
    job.lease_expires_at = now + timedelta(seconds=lease_seconds)
    job.heartbeat_at = now
    job.attempts = (job.attempts or 0) + 1
    session.flush()
    return job


def renew(session: Session, job_id: int, lease_token: str, *, lease_seconds: float) -> bool:
    """Extend a running job's lease if ``lease_token`` still holds it (False: it was lost)."""
    now = utcnow()
    res = session.execute(
        update(Job)
        .where(Job.id == job_id, Job.lease_token == lease_token, Job.status == JobStatus.RUNNING)
        .values(lease_expires_at=now + timedelta(seconds=lease_seconds), heartbeat_at=now)
        .execution_options(synchronize_session=False)
    )
    return int(res.rowcount) == 1  # type: ignore[attr-defined]


def fence(session: Session, job_id: int, lease_token: str, *, lease_seconds: float) -> Job:
    """The job, if ``lease_token`` still holds its lease; else :class:`LeaseLostError`.

    Call it first in every unit of work that writes a job's outcome: on PostgreSQL the
    UPDATE locks the row until the commit, on SQLite the writer holds the database lock,
    so no claim can slip in between the check and the write.
    """
    if not renew(session, job_id, lease_token, lease_seconds=lease_seconds):
        raise LeaseLostError(f"job {job_id}: the lease {lease_token[:8]}… is no longer held")
    job = session.get(Job, job_id)
    if job is None:  # pragma: no cover - deleted with its community
        raise LeaseLostError(f"job {job_id} is gone")
    session.refresh(job)
    return job


def release(session: Session, jobs: Sequence[Job]) -> int:
    """Put running jobs back in the queue at once (their lease expires now); their clearing
    runs, if any, read ``queued`` again.  Returns how many were released."""
    ids = [j.id for j in jobs if j.status == JobStatus.RUNNING]
    if not ids:
        return 0
    session.execute(
        update(Job)
        .where(Job.id.in_(ids))
        .values(status=JobStatus.QUEUED, worker=None, started_at=None, lease_token=None, lease_expires_at=None)
        .execution_options(synchronize_session="fetch")
    )
    session.execute(
        update(ClearingRun)
        .where(ClearingRun.job_id.in_(ids), ClearingRun.status == JobStatus.RUNNING)
        .values(status=JobStatus.QUEUED)
        .execution_options(synchronize_session="fetch")
    )
    session.flush()
    return len(ids)


def finish(
    session: Session,
    job: Job,
    *,
    status: JobStatus,
    result: dict[str, Any] | None = None,
    error: dict[str, Any] | None = None,
) -> None:
    """Record a job's outcome (``succeeded`` with its result, ``failed`` with its problem)."""
    assert status.finished
    job.status = status
    job.result = result
    job.error = error
    job.finished_at = utcnow()
    job.lease_token = None
    job.lease_expires_at = None
    session.flush()


def running_jobs(session: Session, *, worker_prefix: str | None = None) -> Sequence[Job]:
    """Running jobs, oldest first (only those claimed by workers whose id starts with ``worker_prefix``)."""
    stmt = select(Job).where(Job.status == JobStatus.RUNNING)
    if worker_prefix is not None:
        stmt = stmt.where(Job.worker.startswith(worker_prefix))
    return session.scalars(stmt.order_by(Job.id)).all()


def unfinished_jobs(session: Session, community_id: int) -> Sequence[Job]:
    """A community's queued and running jobs, oldest first."""
    return session.scalars(
        select(Job)
        .where(Job.community_id == community_id, Job.status.in_((JobStatus.QUEUED, JobStatus.RUNNING)))
        .order_by(Job.id)
    ).all()


def set_progress(session: Session, job_id: int, progress: dict[str, Any]) -> None:
    """Record a running job's progress (one UPDATE; a finished job is left alone)."""
    session.execute(update(Job).where(Job.id == job_id, Job.status == JobStatus.RUNNING).values(progress=progress))


def depth(session: Session) -> dict[str, int]:
    """Jobs per status (queued, running, succeeded, failed)."""
    rows = session.execute(select(Job.status, func.count(Job.id)).group_by(Job.status)).all()
    out = {str(s): 0 for s in JobStatus}
    out.update({str(status): int(n) for status, n in rows})
    return out


def count_queued(session: Session, *, community_id: int | None = None) -> int:
    """Queued jobs, in all or of one community."""
    stmt = select(func.count(Job.id)).where(Job.status == JobStatus.QUEUED)
    if community_id is not None:
        stmt = stmt.where(Job.community_id == community_id)
    return int(session.scalar(stmt) or 0)


# --- worker heartbeats -----------------------------------------------------------------


def beat(session: Session, worker_id: str, *, host: str, pid: int, threads: int) -> None:
    """Record that a worker process is alive now."""
    row = session.get(WorkerHeartbeat, worker_id)
    if row is None:
        session.add(WorkerHeartbeat(id=worker_id, host=host, pid=pid, threads=threads, seen_at=utcnow()))
    else:
        row.seen_at = utcnow()
    session.flush()


def forget_worker(session: Session, worker_id: str) -> None:
    session.execute(delete(WorkerHeartbeat).where(WorkerHeartbeat.id == worker_id))


def last_worker_beat(session: Session) -> datetime | None:
    return session.scalar(select(func.max(WorkerHeartbeat.seen_at)))


__all__ = [
    "LeaseLostError",
    "beat",
    "claim",
    "count_queued",
    "depth",
    "enqueue",
    "fence",
    "finish",
    "forget_worker",
    "get_job",
    "job_status",
    "last_worker_beat",
    "release",
    "renew",
    "running_jobs",
    "set_progress",
    "unfinished_jobs",
]
