"""The job handlers: one per :class:`~microclear_client.enums.JobKind`, each in three steps.

``prepare(session, job)``  in the transaction that claimed the job: read plain values (and
                           mark a clearing run running); no ORM object leaves it.
``compute(prepared, ctx)`` no session, no ORM: the solve, on plain :mod:`service.bridge`
                           values; an expected failure (a solver error) is a value.
``record(session, ...)``   inside the worker's fenced transaction: write the outcome through
                           the repository and say how the job finished.

:data:`HANDLERS` is the worker's kind → handler table (:mod:`service.worker` knows nothing
else of clearing or shaping).
"""

from __future__ import annotations

import functools
import logging
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime
from typing import Any, Protocol

from sqlalchemy.orm import Session

import service.store.queue as queue
import service.store.repository as repo
from microclear_client.enums import JobKind, JobStatus
from service.bridge import (
    ClearPayload,
    DeltaMaxPayload,
    JobInputs,
    ShapingOutcome,
    Snapshot,
)
from service.domain import alerts, runs, subscriptions
from service.domain import solved as solved_runs
from service.domain.compute import (
    ComputedClear,
    ComputedShaping,
    JobContext,
    PreparedClear,
    RunFrame,
    SolvedClear,
    compute_cap,
    compute_clear,
    compute_delta_max,
    compute_in_child,
    forward_events,
)
from service.domain.inputs import default_start, shaping_cap
from service.problems import ProblemError
from service.store.db import EncodedJSON
from service.store.models import ClearingRun, Job, ShapingRecord, utcnow

log = logging.getLogger("microclear.worker")


@dataclass(frozen=True)
class Finished:
    """How a job ended: ``succeeded`` with its result, or ``failed`` with its problem document."""

    status: JobStatus
    result: dict[str, Any] | None = None
    error: dict[str, Any] | None = None
    #: what the worker logs once the outcome is committed (never before: a write may be retried)
    summary: str = ""
    #: what the worker calls once the outcome is committed (e.g. keep what it wrote in memory)
    after_commit: Callable[[], None] | None = None


class JobHandler(Protocol):
    kind: JobKind

    def prepare(self, session: Session, job: Job) -> Any: ...

    def compute(self, prepared: Any, ctx: JobContext) -> Any: ...

    def record(self, session: Session, job_id: int, prepared: Any, computed: Any) -> Finished: ...

    def record_failure(self, session: Session, job_id: int, prepared: Any, problem: dict[str, Any]) -> None: ...

    def memory(self, prepared: Any) -> int:
        """The estimated peak memory of computing ``prepared``, bytes (solver.estimate_cost)."""
        ...


# --- shared: computing and recording a shaping cap --------------------------------------


def record_cap(
    session: Session, *, job_id: int, outcome: ShapingOutcome, inputs: JobInputs, apply: bool
) -> ShapingRecord:
    """Store a computed δ_max of ``inputs``; with ``apply`` it becomes the community's shaping cap,
    with the inputs count its job froze them at, so reads answer ``stale`` without freezing."""
    community_id, fingerprint = inputs.community.id, inputs.fingerprint()
    row = repo.add_shaping_result(
        session,
        ShapingRecord(
            community_id=community_id,
            job_id=job_id,
            method=outcome.method,
            delta_max=outcome.delta_max,
            applied=apply,
            fingerprint=fingerprint,
            result=outcome.model_dump(mode="json"),
        ),
    )
    if apply:
        community = repo.get_community(session, community_id)
        if community is not None:
            job = queue.get_job(session, job_id)
            repo.set_cap(
                session,
                community,
                delta_max=outcome.delta_max,
                method=outcome.method,
                fingerprint=fingerprint,
                inputs_version=None if job is None else job.inputs_version,
                window_start=datetime.fromisoformat(inputs.community.start.replace("Z", "+00:00")),
                window_intervals=inputs.community.horizon,
                unreachable=outcome.options.unreachable if outcome.options is not None else "refuse",
            )
    return row


# --- clear -----------------------------------------------------------------------------


class ClearHandler:
    """A clearing run: solve its snapshot, recomputing a stale shaping cap first."""

    kind = JobKind.CLEAR
    compute = staticmethod(compute_clear)

    def prepare(self, session: Session, job: Job) -> PreparedClear:
        payload = ClearPayload.model_validate(job.payload)
        run = repo.get_run(session, payload.clearing_run_id, results=False)
        if run is None:
            raise ProblemError(409, "conflict", f"clearing run {payload.clearing_run_id} is gone")
        repo.mark_run(session, run, status=JobStatus.RUNNING, started_at=utcnow())
        stored, text = runs.queued_document(session, run)
        snapshot = stored
        cap = snapshot.shaping_cap
        if cap is not None and cap.is_stale_for(snapshot.inputs):
            # a fresh cap may have been computed since submission (by another run, or the admin)
            community = repo.get_community(session, run.community_id)
            current = shaping_cap(community) if community is not None else None
            if current is not None and not current.is_stale_for(snapshot.inputs):
                snapshot = snapshot.with_cap(current)
        return PreparedClear.of(run.id, stored, RunFrame.of(run), solve=snapshot, text=text)

    def memory(self, prepared: PreparedClear) -> int:
        return prepared.snapshot.inputs.cost().bytes

    def record(self, session: Session, job_id: int, prepared: PreparedClear, computed: ComputedClear) -> Finished:
        snapshot = prepared.snapshot if computed.snapshot is None else computed.snapshot
        if computed.recomputed_cap is not None:
            record_cap(session, job_id=job_id, outcome=computed.recomputed_cap, inputs=snapshot.inputs, apply=True)
        if computed.problem is not None:
            body = computed.problem.to_dict()
            run = self._finish_run(session, prepared, snapshot, failure=body)
            alerts.for_failed_run(session, run, body)
            return Finished(JobStatus.FAILED, error=body)
        solved = computed.solved
        assert solved is not None
        run = self._finish_run(session, prepared, snapshot, solved=solved)
        community = repo.get_community(session, run.community_id)
        if community is not None:
            alerts.for_run(session, run, snapshot, solved.outcome, community)
            subscriptions.for_run(session, run, community)  # OpenADR 3 callbacks of the events it changed
        summary = f"run {prepared.run_id} cleared, max price {solved.outcome.max_price:.6g}"
        # once committed, the next window frozen in this process reads the run from memory
        key = (repo.database_of(session), run.id, run.finished_at)
        return Finished(
            JobStatus.SUCCEEDED,
            result={"clearing_run_id": prepared.run_id},
            summary=summary,
            after_commit=functools.partial(solved_runs.remember, key, solved.carried),
        )

    def record_failure(
        self, session: Session, job_id: int, prepared: PreparedClear | None, problem: dict[str, Any]
    ) -> None:
        run = repo.run_for_job(session, job_id)
        if run is not None:
            repo.finish_run(session, run, status=JobStatus.FAILED, failure=problem)
            alerts.for_failed_run(session, run, problem)

    @staticmethod
    def _finish_run(
        session: Session,
        prepared: PreparedClear,
        snapshot: Snapshot,
        *,
        solved: SolvedClear | None = None,
        failure: dict[str, Any] | None = None,
    ) -> ClearingRun:
        """Store the run's solved clearing (its results document and summary) or its failure."""
        run = repo.get_run(session, prepared.run_id, results=False)
        if run is None:
            raise LookupError(f"clearing run {prepared.run_id} is gone")
        # only the shaping cap (and the preferences it caps) and a first window's λ̄ can differ from
        # the submitted snapshot: otherwise the stored document and its hash are already the ones solved
        cap = None if snapshot.shaping_cap is None else snapshot.shaping_cap.model_dump(mode="json")
        lam = snapshot.inputs.community.terminal_price
        changed = prepared.stored_cap != cap or prepared.stored_terminal_price != lam
        repo.finish_run(
            session,
            run,
            status=JobStatus.SUCCEEDED if solved is not None else JobStatus.FAILED,
            snapshot=snapshot.model_dump(mode="json") if changed else None,
            snapshot_hash=snapshot.sha256() if changed else None,
            results=None if solved is None else EncodedJSON(solved.results_json),
            agent_arrays=None if solved is None else solved.agent_arrays,
            max_price=None if solved is None else solved.outcome.max_price,
            failure=failure,
            summary=None if solved is None else solved.summary,
        )
        community = repo.get_community(session, run.community_id)
        # its predicted states become the x(0) of a default window that starts inside it
        inside = community is not None and run.window_start < default_start(community) <= run.window_end
        if solved is not None and community is not None and inside:
            repo.touch_inputs(session, community.id)
        return run


# --- delta_max -------------------------------------------------------------------------


class DeltaMaxHandler:
    """A shaping cap δ_max (Algorithm 1, or the Theorem 2 / 3 bound) of frozen inputs."""

    kind = JobKind.DELTA_MAX
    compute = staticmethod(compute_delta_max)

    def prepare(self, session: Session, job: Job) -> DeltaMaxPayload:
        return DeltaMaxPayload.model_validate(job.payload)

    def memory(self, prepared: DeltaMaxPayload) -> int:
        return prepared.inputs.cost().bytes  # its clearings run one after another

    def record(self, session: Session, job_id: int, prepared: DeltaMaxPayload, computed: ComputedShaping) -> Finished:
        if computed.problem is not None:
            return Finished(JobStatus.FAILED, error=computed.problem.to_dict())
        assert computed.outcome is not None
        row = record_cap(session, job_id=job_id, outcome=computed.outcome, inputs=prepared.inputs, apply=prepared.apply)
        dmax = computed.outcome.delta_max
        summary = f"δ_max = {'not needed' if dmax is None else f'{dmax:.6g}'} by {prepared.method}"
        return Finished(JobStatus.SUCCEEDED, result={"shaping_result_id": row.id}, summary=summary)

    def record_failure(
        self, session: Session, job_id: int, prepared: DeltaMaxPayload | None, problem: dict[str, Any]
    ) -> None:
        return None  # the job's error is the whole record


HANDLERS: dict[JobKind, JobHandler] = {h.kind: h for h in (ClearHandler(), DeltaMaxHandler())}

__all__ = [
    "HANDLERS",
    "ClearHandler",
    "DeltaMaxHandler",
    "Finished",
    "JobContext",
    "JobHandler",
    "compute_cap",
    "compute_in_child",
    "forward_events",
    "record_cap",
]
