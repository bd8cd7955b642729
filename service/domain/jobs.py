"""Jobs as their callers see them: status, progress, result or problem (``GET /jobs/{id}``); and
the queue's admission, the limits every job kind is queued within (:func:`require_queue_room`,
:func:`require_community_quota`).
"""

from __future__ import annotations

from sqlalchemy.orm import Session

import service.store.queue as queue
import service.store.repository as repo
from microclear_client.enums import JobKind
from microclear_client.models import JobRead
from service.domain.auth import Principal, require_admin
from service.problems import ProblemError, forbidden, not_found
from service.store.models import Job


def job_read(job: Job) -> JobRead:
    return JobRead.model_validate(job)


def can_see_job(p: Principal, job: Job) -> bool:
    """The admin sees every job; an agent sees the clearing jobs of its own community."""
    return p.role == "admin" or (p.role == "agent" and p.community_id == job.community_id and job.kind == JobKind.CLEAR)


def read_job(session: Session, p: Principal, job_id: int) -> JobRead:
    """A job with its progress: admin, or an agent of the job's community for a clearing job.

    A non-admin gets 403 for a job it may not see and for an unknown id alike (it learns
    nothing about other communities' jobs).
    """
    if p.role != "agent":
        require_admin(p)
    job = queue.get_job(session, job_id)
    if job is None or not can_see_job(p, job):
        if p.role != "admin":
            raise forbidden("this needs the admin token, or an agent token of the community of this clearing job")
        raise not_found("job", job_id)
    return job_read(job)


def read_job_unchecked(session: Session, job_id: int) -> JobRead:
    """A job already authorised for this caller (the event stream re-reads it)."""
    job = queue.get_job(session, job_id)
    if job is None:
        raise not_found("job", job_id)
    return job_read(job)


def job_done(session: Session, job_id: int) -> bool:
    status = queue.job_status(session, job_id)
    return status is None or status.finished


def unfinished_jobs(session: Session, p: Principal, community_id: int) -> list[JobRead]:
    """A community's queued and running jobs that the caller may see, oldest first."""
    return [job_read(j) for j in queue.unfinished_jobs(session, community_id) if can_see_job(p, j)]


# --- the queue's admission -------------------------------------------------------------


def require_community_quota(session: Session, community_id: int, max_queued: int | None) -> None:
    """503 ``overloaded`` when the community already has ``max_queued`` jobs waiting: one
    community's backlog never fills the queue for the others."""
    if max_queued is None:
        return
    queued = queue.count_queued(session, community_id=community_id)
    if queued >= max_queued:
        raise ProblemError(
            503,
            "overloaded",
            f"community {community_id} has {queued} jobs queued, its quota max_queued_per_community = {max_queued} "
            "(MICROCLEAR_MAX_QUEUED_PER_COMMUNITY); retry when one has run",
            limit="max_queued_per_community",
            retry_after=5,
        )


def require_queue_room(session: Session, max_queued: int | None) -> None:
    """503 ``overloaded`` (with Retry-After) when ``max_queued`` jobs are already waiting."""
    if max_queued is None:
        return
    repo.serialize(session, "queue")  # the count and the enqueue it allows, atomically
    queued = queue.count_queued(session)
    if queued >= max_queued:
        raise ProblemError(
            503,
            "overloaded",
            f"{queued} jobs are queued, the limit max_queued_jobs = {max_queued} (MICROCLEAR_MAX_QUEUED_JOBS); "
            "retry later",
            limit="max_queued_jobs",
            retry_after=5,
        )
