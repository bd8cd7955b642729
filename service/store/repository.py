"""Every query of the service.  Functions take a Session, flush when they write, never commit."""

from __future__ import annotations

import uuid
from collections.abc import Sequence
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import and_, delete, func, or_, select, update
from sqlalchemy.orm import Session

from service.store.models import Agent, ClearingRun, Community, Forecast, Job, ShapingResult, WorkerHeartbeat, utcnow

# --- communities -----------------------------------------------------------------------


def add_community(session: Session, community: Community) -> Community:
    session.add(community)
    session.flush()
    return community


def get_community(session: Session, community_id: int) -> Community | None:
    return session.get(Community, community_id)


def list_communities(session: Session) -> Sequence[Community]:
    return session.scalars(select(Community).order_by(Community.id)).all()


def community_by_enrollment_hash(session: Session, key_hash: str) -> Community | None:
    return session.scalars(select(Community).where(Community.enrollment_key_hash == key_hash)).first()


def community_by_name(session: Session, name: str) -> Community | None:
    return session.scalars(select(Community).where(Community.name == name).order_by(Community.id)).first()


def set_cap(session: Session, community: Community, *, delta_max: float, method: str, fingerprint: str) -> None:
    community.cap_delta_max = delta_max
    community.cap_method = method
    community.cap_fingerprint = fingerprint
    community.cap_updated_at = utcnow()
    session.flush()


# --- agents ----------------------------------------------------------------------------


def add_agent(session: Session, agent: Agent) -> Agent:
    session.add(agent)
    session.flush()
    return agent


def get_agent(session: Session, community_id: int, agent_id: int) -> Agent | None:
    agent = session.get(Agent, agent_id)
    return agent if agent is not None and agent.community_id == community_id else None


def agent_by_token_hash(session: Session, token_hash: str) -> Agent | None:
    return session.scalars(select(Agent).where(Agent.token_hash == token_hash)).first()


def agent_name_taken(session: Session, community_id: int, name: str, *, exclude_id: int | None = None) -> bool:
    stmt = select(Agent.id).where(Agent.community_id == community_id, Agent.name == name)
    if exclude_id is not None:
        stmt = stmt.where(Agent.id != exclude_id)
    return session.scalars(stmt).first() is not None


def list_agents(session: Session, community_id: int) -> Sequence[Agent]:
    return session.scalars(select(Agent).where(Agent.community_id == community_id).order_by(Agent.id)).all()


def count_agents(session: Session, community_id: int) -> int:
    return int(session.scalar(select(func.count(Agent.id)).where(Agent.community_id == community_id)) or 0)


def delete_agent(session: Session, agent: Agent) -> None:
    session.delete(agent)
    session.flush()


def flush(session: Session) -> None:
    session.flush()


# --- forecasts -------------------------------------------------------------------------


def add_forecast(session: Session, agent_id: int, supply_kwh: list[float]) -> Forecast:
    """A new forecast version of the agent: the next version number, allocated under a row
    lock on the agent (PostgreSQL; SQLite writers are serialised already)."""
    session.execute(select(Agent.id).where(Agent.id == agent_id).with_for_update())
    latest = session.scalar(select(func.max(Forecast.version)).where(Forecast.agent_id == agent_id))
    forecast = Forecast(agent_id=agent_id, version=int(latest or 0) + 1, supply_kwh=supply_kwh)
    session.add(forecast)
    session.flush()
    return forecast


def latest_forecast(session: Session, agent_id: int) -> Forecast | None:
    return session.scalars(
        select(Forecast).where(Forecast.agent_id == agent_id).order_by(Forecast.version.desc()).limit(1)
    ).first()


def latest_forecasts(session: Session, community_id: int) -> dict[int, Forecast]:
    """agent id → its latest forecast, for the agents of a community that have one."""
    newest = (
        select(Forecast.agent_id, func.max(Forecast.version).label("version"))
        .join(Agent, Agent.id == Forecast.agent_id)
        .where(Agent.community_id == community_id)
        .group_by(Forecast.agent_id)
        .subquery()
    )
    rows = session.scalars(
        select(Forecast).join(newest, (Forecast.agent_id == newest.c.agent_id) & (Forecast.version == newest.c.version))
    ).all()
    return {f.agent_id: f for f in rows}


def list_forecasts(session: Session, agent_id: int) -> Sequence[Forecast]:
    return session.scalars(select(Forecast).where(Forecast.agent_id == agent_id).order_by(Forecast.version)).all()


# --- jobs ------------------------------------------------------------------------------


def add_job(session: Session, *, kind: str, community_id: int, payload: dict[str, Any]) -> Job:
    job = Job(kind=kind, status="queued", community_id=community_id, payload=payload)
    session.add(job)
    session.flush()
    return job


def get_job(session: Session, job_id: int) -> Job | None:
    return session.get(Job, job_id)


def job_status(session: Session, job_id: int) -> str | None:
    return session.scalar(select(Job.status).where(Job.id == job_id))


class LeaseLostError(Exception):
    """The job's lease expired and another worker claimed it: this worker must not write."""


def _dialect(session: Session) -> str:
    bind = session.get_bind()
    return bind.dialect.name


def claim_next_job(session: Session, worker: str, *, lease_seconds: float = 30.0) -> Job | None:
    """Claim the oldest job that is queued, or running under an expired lease (its worker died).

    The claim sets a new fencing token ``lease_token`` and ``lease_expires_at``; every
    later write of the job's outcome is fenced on that token (:func:`fence`), so the
    worker that lost its lease can no longer write.  PostgreSQL: ``SELECT … FOR UPDATE
    SKIP LOCKED`` (concurrent claimers skip each other's rows); SQLite: the session's
    ``BEGIN IMMEDIATE`` holds the write lock from the SELECT to the commit.
    """
    now = utcnow()
    claimable = or_(
        Job.status == "queued",
        and_(Job.status == "running", or_(Job.lease_expires_at.is_(None), Job.lease_expires_at < now)),
    )
    stmt = select(Job).where(claimable).order_by(Job.id).limit(1)
    if _dialect(session) == "postgresql":
        stmt = stmt.with_for_update(skip_locked=True)
    job = session.scalars(stmt).first()
    if job is None:
        return None
    job.status = "running"
    job.worker = worker
    job.started_at = now
    job.lease_token = uuid.uuid4().hex
    job.lease_expires_at = now + timedelta(seconds=lease_seconds)
    job.heartbeat_at = now
    job.attempts = (job.attempts or 0) + 1
    session.flush()
    return job


def renew_lease(session: Session, job_id: int, lease_token: str, *, lease_seconds: float) -> bool:
    """Extend a running job's lease if ``lease_token`` still holds it (False: it was lost)."""
    now = utcnow()
    res = session.execute(
        update(Job)
        .where(Job.id == job_id, Job.lease_token == lease_token, Job.status == "running")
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
    if not renew_lease(session, job_id, lease_token, lease_seconds=lease_seconds):
        raise LeaseLostError(f"job {job_id}: the lease {lease_token[:8]}… is no longer held")
    job = session.get(Job, job_id)
    if job is None:  # pragma: no cover - deleted with its community
        raise LeaseLostError(f"job {job_id} is gone")
    session.refresh(job)
    return job


def queue_depth(session: Session) -> dict[str, int]:
    """Jobs per status (queued, running, succeeded, failed)."""
    rows = session.execute(select(Job.status, func.count(Job.id)).group_by(Job.status)).all()
    out = {"queued": 0, "running": 0, "succeeded": 0, "failed": 0}
    out.update({str(status): int(n) for status, n in rows})
    return out


def count_queued(session: Session) -> int:
    return int(session.scalar(select(func.count(Job.id)).where(Job.status == "queued")) or 0)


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


def finish_job(
    session: Session,
    job: Job,
    *,
    status: str,
    result: dict[str, Any] | None = None,
    error: dict[str, Any] | None = None,
) -> None:
    job.status = status
    job.result = result
    job.error = error
    job.finished_at = utcnow() if status in ("succeeded", "failed") else None
    job.lease_token = None
    job.lease_expires_at = None
    if status == "queued":
        job.started_at = None
        job.worker = None
    session.flush()


def requeue_running_jobs(session: Session, worker_prefix: str) -> int:
    """Put back the jobs a stopped worker (whose id starts with ``worker_prefix``) left running."""
    res = session.execute(
        update(Job)
        .where(Job.status == "running", Job.worker.startswith(worker_prefix))
        .values(status="queued", worker=None, started_at=None, lease_token=None, lease_expires_at=None)
    )
    session.flush()
    return int(res.rowcount)  # type: ignore[attr-defined]


def running_jobs(session: Session) -> Sequence[Job]:
    return session.scalars(select(Job).where(Job.status == "running").order_by(Job.id)).all()


def unfinished_jobs(session: Session, community_id: int) -> Sequence[Job]:
    """A community's queued and running jobs, oldest first."""
    return session.scalars(
        select(Job).where(Job.community_id == community_id, Job.status.in_(("queued", "running"))).order_by(Job.id)
    ).all()


def set_job_progress(session: Session, job_id: int, progress: dict[str, Any]) -> None:
    """Record a running job's progress (one UPDATE; a finished job is left alone)."""
    session.execute(update(Job).where(Job.id == job_id, Job.status == "running").values(progress=progress))


# --- clearing runs and shaping results -------------------------------------------------


def add_run(session: Session, run: ClearingRun) -> ClearingRun:
    session.add(run)
    session.flush()
    return run


def get_run(session: Session, run_id: int) -> ClearingRun | None:
    return session.get(ClearingRun, run_id)


def run_for_job(session: Session, job_id: int) -> ClearingRun | None:
    return session.scalars(select(ClearingRun).where(ClearingRun.job_id == job_id)).first()


def list_runs(
    session: Session, community_id: int, *, limit: int | None = None, before: int | None = None
) -> Sequence[ClearingRun]:
    """The community's runs, newest first: at most ``limit``, only ids below ``before``."""
    stmt = select(ClearingRun).where(ClearingRun.community_id == community_id)
    if before is not None:
        stmt = stmt.where(ClearingRun.id < before)
    stmt = stmt.order_by(ClearingRun.id.desc())
    if limit is not None:
        stmt = stmt.limit(limit)
    return session.scalars(stmt).all()


def latest_succeeded_run(session: Session, community_id: int) -> ClearingRun | None:
    return session.scalars(
        select(ClearingRun)
        .where(ClearingRun.community_id == community_id, ClearingRun.status == "succeeded")
        .order_by(ClearingRun.id.desc())
        .limit(1)
    ).first()


def add_shaping_result(session: Session, result: ShapingResult) -> ShapingResult:
    session.add(result)
    session.flush()
    return result


def latest_shaping_result(session: Session, community_id: int) -> ShapingResult | None:
    return session.scalars(
        select(ShapingResult)
        .where(ShapingResult.community_id == community_id)
        .order_by(ShapingResult.id.desc())
        .limit(1)
    ).first()


def shaping_for_job(session: Session, job_id: int) -> ShapingResult | None:
    return session.scalars(select(ShapingResult).where(ShapingResult.job_id == job_id)).first()


def row_counts(session: Session) -> dict[str, int]:
    """Rows per table (tests assert a failed request wrote nothing)."""
    out: dict[str, int] = {}
    for model in (Community, Agent, Forecast, Job, ClearingRun, ShapingResult):
        out[model.__tablename__] = int(session.scalar(select(func.count()).select_from(model)) or 0)
    return out


def mark_run(session: Session, run: ClearingRun, *, status: str, started_at: datetime | None = None) -> None:
    run.status = status
    if started_at is not None:
        run.started_at = started_at
    session.flush()


# --- idempotency keys --------------------------------------------------------------------
# The rows behind ``Idempotency-Key`` (service/web/idempotency.py): claimed before the
# route runs, then completed with its response or released, each in its own unit of work.
# (Imported here so that this section stays apart from the rest of the module.)

from dataclasses import dataclass  # noqa: E402
from typing import Literal  # noqa: E402

from service.store.models import IdempotencyKey  # noqa: E402

IdempotencyOutcome = Literal["new", "replay", "mismatch", "in_flight"]


@dataclass(frozen=True)
class StoredResponse:
    """The first answer to a key: what a repeat gets back."""

    status: int
    headers: dict[str, str]
    body: bytes


def _idempotency_key(session: Session, scope: str, key: str, *, for_update: bool = False) -> IdempotencyKey | None:
    query = select(IdempotencyKey).where(IdempotencyKey.scope == scope, IdempotencyKey.key == key)
    return session.scalars(query.with_for_update() if for_update else query).first()


def claim_idempotency_key(
    session: Session,
    *,
    scope: str,
    key: str,
    method: str,
    path: str,
    digest: str,
    lock_seconds: float,
    ttl_seconds: float,
) -> tuple[IdempotencyOutcome, StoredResponse | None]:
    """Claim ``key`` for this request, or say why not (with the stored response to replay).

    Expired keys are deleted first.  A new key is inserted ``in_flight`` and flushed: under
    the unique constraint (``scope, key``) a concurrent claim of the same key raises
    ``IntegrityError`` (then look again, in a new unit of work).
    """
    now = utcnow()
    session.execute(delete(IdempotencyKey).where(IdempotencyKey.expires_at < now))
    row = _idempotency_key(session, scope, key, for_update=True)
    if row is None:
        session.add(
            IdempotencyKey(
                scope=scope,
                key=key,
                method=method,
                path=path,
                request_hash=digest,
                state="in_flight",
                locked_until=now + timedelta(seconds=lock_seconds),
                expires_at=now + timedelta(seconds=ttl_seconds),
            )
        )
        session.flush()
        return "new", None
    if row.request_hash != digest:
        return "mismatch", None
    if row.state == "done" and row.response_status is not None:
        body = (row.response_body or "").encode()
        return "replay", StoredResponse(row.response_status, dict(row.response_headers or {}), body)
    if row.locked_until < now:  # the first request's process died: take the key over
        row.locked_until = now + timedelta(seconds=lock_seconds)
        session.flush()
        return "new", None
    return "in_flight", None


def complete_idempotency_key(session: Session, *, scope: str, key: str, response: StoredResponse) -> None:
    """Store the response of the request that owns ``key``."""
    row = _idempotency_key(session, scope, key)
    if row is None:
        return
    row.state = "done"
    row.response_status = response.status
    row.response_headers = response.headers
    row.response_body = response.body.decode("utf-8", errors="replace")
    session.flush()


def release_idempotency_key(session: Session, *, scope: str, key: str) -> None:
    """Forget ``key`` (the request failed in a way worth retrying)."""
    session.execute(delete(IdempotencyKey).where(IdempotencyKey.scope == scope, IdempotencyKey.key == key))
