"""The job handlers: one per :class:`~service.enums.JobKind`, each in three steps.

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

import service.clock as clock
import service.store.queue as queue
import service.store.repository as repo
import solver
from service.bridge import (
    BisectionOptions,
    ClearingOutcome,
    ClearPayload,
    DeltaMaxPayload,
    JobInputs,
    ProgressFn,
    ShapingCap,
    ShapingOutcome,
    Snapshot,
    Unreachable,
    problem_from_solver_error,
    problem_uncertified,
)
from service.config import Settings
from service.domain import alerts, runs, subscriptions
from service.domain.inputs import default_start, shaping_cap
from service.enums import JobKind, JobStatus, ShapingMethod
from service.problems import ProblemError
from service.sandbox import Emit
from service.store.db import EncodedJSON
from service.store.models import ClearingRun, Job, ShapingRecord, utcnow

log = logging.getLogger("microclear.worker")


@dataclass(frozen=True)
class JobContext:
    """What the worker lends a computation: its settings, a stop signal and progress."""

    job_id: int
    settings: Settings
    #: True when the worker is stopping or lost the job's lease (a bisection then stops)
    should_stop: Callable[[], bool]
    #: progress(phase, λ†) → a recorder of bisection steps into ``job.progress``
    progress: Callable[[str, float | None], ProgressFn]
    #: iterations(kind, n): solver iterations, for /metrics
    iterations: Callable[[str, int], None]


def compute_in_child(emit: Emit, handler: JobHandler, prepared: Any, job_id: int, settings: Settings) -> Any:
    """``handler.compute(prepared, ctx)`` in a solve process (:mod:`service.sandbox`): the
    context's progress steps and solver iterations go back to the worker as events
    (:func:`forward_events`); it never stops itself (the worker kills the process instead)."""
    if settings.clock != "system":
        clock.use(clock.from_setting(settings.clock))
    ctx = JobContext(
        job_id=job_id,
        settings=settings,
        should_stop=lambda: False,
        progress=lambda phase, threshold: functools.partial(emit, "progress", phase, threshold),
        iterations=lambda kind, n: emit("iterations", kind, n),
    )
    return handler.compute(prepared, ctx)


def forward_events(ctx: JobContext) -> Callable[[tuple[Any, ...]], None]:
    """The worker's end of :func:`compute_in_child`: each event to ``ctx`` (one progress
    recorder per phase, so its throttle holds across the steps)."""
    recorders: dict[tuple[str, float | None], ProgressFn] = {}

    def on_event(event: tuple[Any, ...]) -> None:
        if event[0] == "progress":
            _, phase, threshold, *step = event
            key = (phase, threshold)
            if key not in recorders:
                recorders[key] = ctx.progress(phase, threshold)
            recorders[key](*step)
        elif event[0] == "iterations":
            ctx.iterations(event[1], event[2])

    return on_event


@dataclass(frozen=True)
class Finished:
    """How a job ended: ``succeeded`` with its result, or ``failed`` with its problem document."""

    status: JobStatus
    result: dict[str, Any] | None = None
    error: dict[str, Any] | None = None
    #: what the worker logs once the outcome is committed (never before: a write may be retried)
    summary: str = ""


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


def compute_cap(
    inputs: JobInputs,
    method: ShapingMethod,
    ctx: JobContext,
    *,
    steps: int | None,
    phase: str,
    scan: int | None = None,
    box: int | None = None,
    unreachable: Unreachable = "refuse",
) -> ShapingOutcome:
    """δ_max of ``inputs`` by ``method`` with the worker's settings, and the safe search's ``scan``
    and ``box`` (None: the solver's defaults), the window's own λ̄ found first where it needs one
    (:meth:`JobInputs.with_window_price`); SolverError propagates."""
    s = ctx.settings
    inputs = inputs.with_window_price(engine=s.solver_engine, time_limit=s.solver_time_limit_seconds)
    options = BisectionOptions(
        steps=steps or s.bisection_steps,
        initial_upper=s.bisection_initial_upper,
        engine=s.solver_engine,
        scan=scan,
        box=box,
        unreachable=unreachable,
    )
    result = inputs.delta_max(
        method,
        steps=options.steps,
        initial_upper=options.initial_upper,
        engine=options.engine,
        should_stop=ctx.should_stop,
        on_progress=ctx.progress(phase, inputs.community.price_threshold),
        time_limit=s.solver_time_limit_seconds,
        scan=scan,
        box=box,
        unreachable=unreachable,
    )
    ctx.iterations(JobKind.DELTA_MAX, result.iterations)
    return ShapingOutcome.from_result(result, options, inputs)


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


@dataclass(frozen=True)
class RunFrame:
    """The columns of a run's row that its summary reads (:func:`service.domain.runs.summary_document`),
    taken when the job is prepared: the solve process builds the summary without a session."""

    id: int
    community_id: int
    created_at: datetime
    window_start: datetime
    window_end: datetime
    window_intervals: int
    delivery_intervals: int | None

    @classmethod
    def of(cls, run: ClearingRun) -> RunFrame:
        return cls(
            run.id,
            run.community_id,
            run.created_at,
            run.window_start,
            run.window_end,
            run.window_intervals,
            run.delivery_intervals,
        )

    def row(self) -> ClearingRun:
        """A transient row with these columns, as the run will be once it succeeded."""
        return ClearingRun(
            id=self.id,
            community_id=self.community_id,
            status=JobStatus.SUCCEEDED,
            created_at=self.created_at,
            window_start=self.window_start,
            window_end=self.window_end,
            window_intervals=self.window_intervals,
            delivery_intervals=self.delivery_intervals,
        )


@dataclass(frozen=True)
class PreparedClear:
    run_id: int
    snapshot: Snapshot
    #: the run's columns its summary needs
    frame: RunFrame


@dataclass(frozen=True)
class SolvedClear:
    """A succeeded clearing as the solve process hands it to the worker's write, which only stores
    it: the results document encoded, the run's summary, and the outcome without the agents'
    schedules (the document has them), which is what recording it reads."""

    outcome: ClearingOutcome
    results_json: str
    summary: dict[str, Any]


@dataclass(frozen=True)
class ComputedClear:
    """The snapshot solved when it is not the prepared one (its cap recomputed when stale; None:
    the prepared snapshot, not sent back from the solve process), and the solved clearing or the
    problem."""

    snapshot: Snapshot | None
    recomputed_cap: ShapingOutcome | None
    solved: SolvedClear | None
    problem: ProblemError | None


class ClearHandler:
    """A clearing run: solve its snapshot, recomputing a stale shaping cap first."""

    kind = JobKind.CLEAR

    def prepare(self, session: Session, job: Job) -> PreparedClear:
        payload = ClearPayload.model_validate(job.payload)
        run = repo.get_run(session, payload.clearing_run_id, results=False)
        if run is None:
            raise ProblemError(409, "conflict", f"clearing run {payload.clearing_run_id} is gone")
        repo.mark_run(session, run, status=JobStatus.RUNNING, started_at=utcnow())
        snapshot = runs.queued_snapshot(session, run)
        cap = snapshot.shaping_cap
        if cap is not None and cap.is_stale_for(snapshot.inputs):
            # a fresh cap may have been computed since submission (by another run, or the admin)
            community = repo.get_community(session, run.community_id)
            current = shaping_cap(community) if community is not None else None
            if current is not None and not current.is_stale_for(snapshot.inputs):
                snapshot = snapshot.with_cap(current)
        return PreparedClear(run.id, snapshot, RunFrame.of(run))

    def memory(self, prepared: PreparedClear) -> int:
        return prepared.snapshot.inputs.cost().bytes

    def compute(self, prepared: PreparedClear, ctx: JobContext) -> ComputedClear:
        snapshot, recomputed = prepared.snapshot, None
        settings = ctx.settings
        try:  # a first window's λ̄ is its own mean price: found here, then stored with the snapshot
            priced = snapshot.inputs.with_window_price(
                engine=settings.solver_engine, time_limit=settings.solver_time_limit_seconds
            )
        except solver.SolverError as exc:
            problem = problem_from_solver_error(exc, context="finding the window's own terminal price λ̄")
            return ComputedClear(snapshot, None, None, problem)
        if priced is not snapshot.inputs:
            snapshot = Snapshot.build(priced, snapshot.shaping_cap, engine=snapshot.engine)
        cap = snapshot.shaping_cap
        if cap is not None and cap.is_stale_for(snapshot.inputs):
            # the inputs δ_max was computed from changed: recompute it with the method last used, or
            # with the safe search where devices joined (the one method stated for their bounds)
            method = cap.method if not snapshot.inputs.has_devices else ShapingMethod.SAFE
            try:
                recomputed = compute_cap(
                    snapshot.inputs, method, ctx, steps=None, phase="recomputing cap", unreachable=cap.unreachable
                )
            except solver.SolverError as exc:
                window = (snapshot.inputs.community.start, snapshot.inputs.community.interval_minutes)
                problem = problem_from_solver_error(exc, context="recomputing the shaping cap", window=window)
                return ComputedClear(snapshot, None, None, problem)
            snapshot = snapshot.with_cap(
                ShapingCap(
                    delta_max=recomputed.delta_max,
                    method=recomputed.method,
                    fingerprint=snapshot.inputs.fingerprint(),
                    recomputed=True,
                    unreachable=cap.unreachable,
                )
            )
        try:
            result = snapshot.solve(time_limit=ctx.settings.solver_time_limit_seconds)
        except solver.SolverError as exc:
            return ComputedClear(snapshot, recomputed, None, problem_from_solver_error(exc))
        ctx.iterations(JobKind.CLEAR, result.solver.iterations)
        if not result.certificate.certified:  # never a succeeded run with prices that fail solver.certify
            return ComputedClear(snapshot, recomputed, None, problem_uncertified(result.certificate))
        outcome = ClearingOutcome.from_result(result)
        # built here, in the solve process, so that the worker's write transaction only stores them
        solved = SolvedClear(
            outcome.model_copy(update={"agents": []}),
            outcome.model_dump_json(),
            runs.summary_document(prepared.frame.row(), snapshot, outcome),
        )
        return ComputedClear(snapshot if snapshot is not prepared.snapshot else None, recomputed, solved, None)

    def record(self, session: Session, job_id: int, prepared: PreparedClear, computed: ComputedClear) -> Finished:
        snapshot = prepared.snapshot if computed.snapshot is None else computed.snapshot
        if computed.recomputed_cap is not None:
            record_cap(session, job_id=job_id, outcome=computed.recomputed_cap, inputs=snapshot.inputs, apply=True)
        if computed.problem is not None:
            body = computed.problem.to_dict()
            run = self._finish_run(session, prepared.run_id, snapshot, failure=body)
            alerts.for_failed_run(session, run, body)
            return Finished(JobStatus.FAILED, error=body)
        solved = computed.solved
        assert solved is not None
        run = self._finish_run(session, prepared.run_id, snapshot, solved=solved)
        community = repo.get_community(session, run.community_id)
        if community is not None:
            alerts.for_run(session, run, snapshot, solved.outcome, community)
            subscriptions.for_run(session, run, community)  # OpenADR 3 callbacks of the events it changed
        summary = f"run {prepared.run_id} cleared, max price {solved.outcome.max_price:.6g}"
        return Finished(JobStatus.SUCCEEDED, result={"clearing_run_id": prepared.run_id}, summary=summary)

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
        run_id: int,
        snapshot: Snapshot,
        *,
        solved: SolvedClear | None = None,
        failure: dict[str, Any] | None = None,
    ) -> ClearingRun:
        """Store the run's solved clearing (its results document and summary) or its failure."""
        run = repo.get_run(session, run_id)
        if run is None:
            raise LookupError(f"clearing run {run_id} is gone")
        # only the shaping cap (and the preferences it caps) and a first window's λ̄ can differ from
        # the submitted snapshot: otherwise the stored document and its hash are already the ones solved
        cap = None if snapshot.shaping_cap is None else snapshot.shaping_cap.model_dump(mode="json")
        lam = run.snapshot["inputs"]["community"].get("terminal_price")
        changed = run.snapshot.get("shaping_cap") != cap or lam != snapshot.inputs.community.terminal_price
        repo.finish_run(
            session,
            run,
            status=JobStatus.SUCCEEDED if solved is not None else JobStatus.FAILED,
            snapshot=snapshot.model_dump(mode="json") if changed else None,
            snapshot_hash=snapshot.sha256() if changed else None,
            results=None if solved is None else EncodedJSON(solved.results_json),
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


@dataclass(frozen=True)
class ComputedShaping:
    outcome: ShapingOutcome | None
    problem: ProblemError | None


class DeltaMaxHandler:
    """A shaping cap δ_max (Algorithm 1, or the Theorem 2 / 3 bound) of frozen inputs."""

    kind = JobKind.DELTA_MAX

    def prepare(self, session: Session, job: Job) -> DeltaMaxPayload:
        return DeltaMaxPayload.model_validate(job.payload)

    def memory(self, prepared: DeltaMaxPayload) -> int:
        return prepared.inputs.cost().bytes  # its clearings run one after another

    def compute(self, prepared: DeltaMaxPayload, ctx: JobContext) -> ComputedShaping:
        try:
            outcome = compute_cap(
                prepared.inputs,
                prepared.method,
                ctx,
                steps=prepared.steps,
                phase="bisection",
                scan=prepared.scan,
                box=prepared.box,
                unreachable=prepared.unreachable,
            )
        except solver.SolverError as exc:
            window = (prepared.inputs.community.start, prepared.inputs.community.interval_minutes)
            return ComputedShaping(None, problem_from_solver_error(exc, context="δ_max", window=window))
        return ComputedShaping(outcome, None)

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
