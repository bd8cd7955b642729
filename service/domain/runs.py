"""Clearing runs: submit one (``POST /clear``), read runs as the caller may see them, replay one.

Submitting freezes the community's inputs and its shaping cap into the run's
:class:`~service.bridge.Snapshot` (validated: agents present, every forecast present, the
solver's market rules) and queues a ``clear`` job; the worker
(:class:`service.domain.handlers.ClearHandler`) solves it and records the outcome.
"""

from __future__ import annotations

from datetime import datetime, timedelta

from sqlalchemy.orm import Session

import service.store.queue as queue
import service.store.repository as repo
import solver
from service.bridge import ClearingOutcome, ClearPayload, Snapshot, problem_from_solver_error
from service.domain.auth import Principal, can_see_agent, require_admin, require_member
from service.domain.communities import community_or_404
from service.domain.inputs import freeze_inputs, shaping_cap
from service.enums import JobKind, JobStatus
from service.problems import ProblemError, not_found
from service.schemas import (
    AgentSchedule,
    CappedAgent,
    IntervalPrice,
    ReplayRead,
    RunRead,
    ShapingCapApplied,
)
from service.store.models import ClearingRun


def require_queue_room(session: Session, max_queued: int | None) -> None:
    """503 ``overloaded`` (with Retry-After) when ``max_queued`` jobs are already waiting."""
    if max_queued is None:
        return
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


def submit_clear(
    session: Session, p: Principal, community_id: int, *, max_queued: int | None = None, engine: str | None = None
) -> tuple[int, int]:
    """Queue a clearing of the community's current inputs under its current cap; (run id, job id)."""
    require_member(p, community_id)
    c = community_or_404(session, community_id)
    require_queue_room(session, max_queued)
    inputs = freeze_inputs(session, c)
    inputs.require_solvable()
    snapshot = Snapshot.build(inputs, shaping_cap(c), engine=engine)
    job = queue.enqueue(session, kind=JobKind.CLEAR, community_id=c.id, payload={})
    run = repo.add_run(
        session,
        ClearingRun(
            community_id=c.id,
            job_id=job.id,
            status=JobStatus.QUEUED,
            requested_by=p.label,
            snapshot=snapshot.model_dump(mode="json"),
            snapshot_hash=snapshot.sha256(),
        ),
    )
    job.payload = ClearPayload(clearing_run_id=run.id).model_dump(mode="json")
    repo.flush(session)
    return run.id, job.id


def _run(session: Session, p: Principal, run_id: int) -> ClearingRun:
    run = repo.get_run(session, run_id)
    if run is None:
        raise not_found("clearing run", run_id)
    require_member(p, run.community_id)
    return run


def run_read(run: ClearingRun, principal: Principal) -> RunRead:
    """A run as the caller may see it: an agent sees its own schedule only, the admin all."""
    out = RunRead.model_validate(run)  # status, times, hash, failure: the row's own columns
    if run.status != JobStatus.SUCCEEDED or run.results is None:
        return out
    snap = Snapshot.model_validate(run.snapshot)
    res = ClearingOutcome.model_validate(run.results)
    c = snap.inputs.community
    start = datetime.fromisoformat(c.start.replace("Z", "+00:00"))
    step = timedelta(minutes=c.interval_minutes)
    out.prices = res.prices
    out.max_price = res.max_price
    out.argmax_t = res.argmax_t
    out.price_threshold = res.price_threshold
    out.within_threshold = res.within_threshold
    out.welfare = res.welfare
    out.equilibrium = res.equilibrium
    out.kkt = res.kkt
    out.solver = res.solver.model_dump()
    out.intervals = [
        IntervalPrice(t=t, start=start + t * step, price=p, demand_kwh=dm, supply_kwh=sp, binding=b)
        for t, (p, dm, sp, b) in enumerate(zip(res.prices, res.demand_kwh, res.supply_kwh, res.binding, strict=True))
    ]
    schedules = []
    for pref, r in zip(snap.preferences, res.agents, strict=True):
        if can_see_agent(principal, pref.agent_id):
            schedules.append(
                AgentSchedule(
                    agent_id=pref.agent_id,
                    name=pref.name,
                    q_norm_submitted=pref.q_norm_submitted,
                    q_norm_solved=pref.q_norm_solved,
                    capped_by_shaping=pref.capped_by_shaping,
                    **r.model_dump(),
                )
            )
    out.agents = schedules
    if snap.shaping_cap is not None:
        out.shaping_cap = ShapingCapApplied(
            delta_max=snap.shaping_cap.delta_max,
            method=snap.shaping_cap.method,
            recomputed=snap.shaping_cap.recomputed,
            capped_agents=[
                CappedAgent(
                    agent_id=s.agent_id,
                    name=s.name,
                    q_norm_submitted=s.q_norm_submitted,
                    q_norm_solved=s.q_norm_solved,
                )
                for s in schedules
                if s.capped_by_shaping
            ],
        )
    return out


def read_run(session: Session, p: Principal, run_id: int) -> RunRead:
    return run_read(_run(session, p, run_id), p)


def list_runs(
    session: Session, p: Principal, community_id: int, *, limit: int | None = None, before: int | None = None
) -> list[RunRead]:
    """The community's runs as the caller may see them, newest first (a page of ``limit``
    runs with ids below ``before``)."""
    require_member(p, community_id)
    community_or_404(session, community_id)
    return [run_read(r, p) for r in repo.list_runs(session, community_id, limit=limit, before=before)]


def latest_succeeded_run(session: Session, p: Principal, community_id: int) -> RunRead | None:
    run = repo.latest_succeeded_run(session, community_id)
    return run_read(run, p) if run is not None else None


def run_snapshot(session: Session, p: Principal, run_id: int) -> Snapshot:
    """The exact input of a run (one schema whatever its status): admin only."""
    require_admin(p)
    return Snapshot.model_validate(_run(session, p, run_id).snapshot)


def replay_run(session: Session, p: Principal, run_id: int) -> tuple[int, str, Snapshot, list[float]]:
    """The frozen values a replay needs (no ORM objects leave the session): a succeeded run's
    snapshot, checked against its stored hash, and its recorded prices."""
    require_admin(p)
    run = _run(session, p, run_id)
    if run.status != JobStatus.SUCCEEDED or run.results is None or run.snapshot_hash is None:
        raise ProblemError(
            409, "conflict", f"clearing run {run_id} is {run.status}; only a succeeded run can be replayed"
        )
    snapshot = Snapshot.model_validate(run.snapshot)
    if snapshot.sha256() != run.snapshot_hash:
        raise ProblemError(409, "conflict", f"clearing run {run_id}: the stored snapshot does not match its hash")
    return run.id, run.snapshot_hash, snapshot, list(ClearingOutcome.model_validate(run.results).prices)


def replay_read(run_id: int, snapshot_hash: str, snapshot: Snapshot, recorded: list[float]) -> ReplayRead:
    """Re-solve a snapshot and compare with the recorded prices (CPU work: call off the event loop)."""
    try:
        result = snapshot.solve()
    except solver.SolverError as exc:
        raise problem_from_solver_error(exc, context="replay") from None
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
