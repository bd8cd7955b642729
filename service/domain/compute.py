"""The solve process's side of a job (:mod:`service.sandbox`): plain values in, plain values out,
no session, no ORM and no database driver imported, so the solve pool's forkserver loads only
the solver, the wire models and the compiled kernels.

:func:`compute_clear` and :func:`compute_delta_max` are the ``compute`` step of the job handlers
(:mod:`service.domain.handlers`); :func:`replay_read` re-solves a stored snapshot.  In a solve
process each runs through :func:`compute_in_child` (or :func:`replay_in_child`).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime
from typing import TYPE_CHECKING, Any

import service.clock as clock
import solver
from microclear_client.enums import JobKind, JobStatus, ShapingMethod
from microclear_client.models import ReplayRead
from service.bridge import (
    AgentInput,
    BisectionOptions,
    ClearingOutcome,
    DeltaMaxPayload,
    JobInputs,
    ProgressFn,
    ShapingCap,
    ShapingOutcome,
    Snapshot,
    Unreachable,
    problem_from_solver_error,
    problem_uncertified,
    shaping_outcome,
)
from service.bridge.arrays import encode_agents
from service.config import Settings
from service.domain import runread
from service.domain.money import run_money
from service.domain.solved import SolvedRun, solved_run
from service.problems import ProblemError
from service.sandbox import Emit

if TYPE_CHECKING:
    from service.store.models import ClearingRun

#: a job's compute step: its prepared values and the worker's context in, its outcome out
Compute = Callable[[Any, "JobContext"], Any]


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


def compute_in_child(emit: Emit, compute: Compute, prepared: Any, job_id: int, settings: Settings) -> Any:
    """``compute(prepared, ctx)`` in a solve process (:mod:`service.sandbox`): the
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
    return compute(prepared, ctx)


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


# --- computing a shaping cap ------------------------------------------------------------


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
    return shaping_outcome(result, options, inputs)


# --- clear -----------------------------------------------------------------------------


@dataclass(frozen=True)
class RunFrame:
    """The columns of a run's row that its summary reads (:func:`service.domain.runread.summary_document`),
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

    # the row as it will be once the run succeeded (:class:`service.domain.runread.RunRow`)
    status = JobStatus.SUCCEEDED
    started_at: None = None
    finished_at: None = None
    snapshot_hash: None = None
    failure: None = None

    @property
    def firm_intervals(self) -> int:
        """The delivery's length (:attr:`service.store.models.ClearingRun.firm_intervals`)."""
        return self.window_intervals if self.delivery_intervals is None else self.delivery_intervals


@dataclass(frozen=True)
class PreparedClear:
    run_id: int
    snapshot: Snapshot
    #: the run's columns its summary needs
    frame: RunFrame
    #: the stored snapshot's shaping cap (as JSON) and λ̄: what the solved snapshot is compared
    #: with to know whether it must be stored again (the stored document itself is not read)
    stored_cap: dict[str, Any] | None
    stored_terminal_price: float | None
    #: ``snapshot``'s JSON text when it is the stored one: what the solve process is sent and
    #: validates, instead of a pickle of the parsed models (None: the models are pickled)
    text: str | None = None

    @classmethod
    def of(
        cls,
        run_id: int,
        stored: Snapshot,
        frame: RunFrame,
        *,
        solve: Snapshot | None = None,
        text: str | None = None,
    ) -> PreparedClear:
        """The job of run ``run_id`` whose stored snapshot is ``stored`` (its JSON ``text``, when
        given): solve ``solve`` (default: ``stored``; e.g. with a fresher shaping cap)."""
        cap = None if stored.shaping_cap is None else stored.shaping_cap.model_dump(mode="json")
        solved = stored if solve is None else solve
        lam = stored.inputs.community.terminal_price
        return cls(run_id, solved, frame, cap, lam, text if solved is stored else None)

    def __reduce__(self) -> tuple[Any, ...]:
        """Pickled (to the solve process) as the snapshot's JSON text where there is one."""
        if self.text is None:
            return (
                PreparedClear,
                (self.run_id, self.snapshot, self.frame, self.stored_cap, self.stored_terminal_price),
            )
        return (_prepared_from_text, (self.run_id, self.text, self.frame, self.stored_cap, self.stored_terminal_price))


def _prepared_from_text(
    run_id: int, text: str, frame: RunFrame, cap: dict[str, Any] | None, lam: float | None
) -> PreparedClear:
    """:class:`PreparedClear` as pickled with its snapshot's JSON text: the snapshot validated from it."""
    return PreparedClear(run_id, Snapshot.model_validate_json(text), frame, cap, lam)


@dataclass(frozen=True)
class SolvedClear:
    """A succeeded clearing as the solve process hands it to the worker's write, which only stores
    it: the results document encoded, the run's summary, and the outcome without the agents'
    schedules (the document has them), which is what recording it reads."""

    outcome: ClearingOutcome
    #: the results document without its agents (``outcome`` as stored)
    results_json: str
    #: the agents' results (:func:`service.bridge.arrays.encode_agents`)
    agent_arrays: bytes
    summary: dict[str, Any]
    #: the run as the next window reads it (its prices and agents' schedules): what decoding its
    #: stored documents would give, built from the same JSON values
    carried: SolvedRun


@dataclass(frozen=True)
class ComputedClear:
    """The snapshot solved when it is not the prepared one (its cap recomputed when stale; None:
    the prepared snapshot, not sent back from the solve process), and the solved clearing or the
    problem."""

    snapshot: Snapshot | None
    recomputed_cap: ShapingOutcome | None
    solved: SolvedClear | None
    problem: ProblemError | None


#: the snapshot's fields of each agent the next window carries its state with (:mod:`service.domain.solved`)
CARRIED: set[str] = {"id", "A", "B", "tracking", "device"}


def _carried(a: AgentInput) -> dict[str, Any]:
    """The agent's :data:`CARRIED` fields as the stored snapshot's JSON values: a building's lists
    as they are (they are JSON already), a device's dumped."""
    if a.device is not None:
        return a.model_dump(mode="json", include=CARRIED)
    tracking = None if a.tracking is None else {"x_ref": a.tracking.x_ref, "offset": a.tracking.offset}
    return {"id": a.id, "A": a.A, "B": a.B, "tracking": tracking}  # a dump leaves out device=None


def compute_clear(prepared: PreparedClear, ctx: JobContext) -> ComputedClear:
    """The clearing of ``prepared``'s snapshot (Definition 1's λ*_t, :func:`solver.clear`): a first
    window's λ̄ found first, a stale shaping cap recomputed, the result certified; its summary
    built here so that the worker's write only stores it."""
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
    outcome = ClearingOutcome.from_result(result, agents=False)
    # built here, in the solve process, so that the worker's write transaction only stores them; the
    # run as the next window reads it from the stored snapshot's JSON values and the results' floats
    # (written exactly: a float's JSON text reads back as the same float)
    agents = [_carried(a) for a in snapshot.inputs.agents]
    carried = solved_run(list(outcome.prices), agents, [(a.inputs, a.states) for a in result.agents])
    c = snapshot.inputs.community
    trades = [a.trades for a in result.agents]
    money = run_money(outcome, c.currency, firm=prepared.frame.firm_intervals, trades=trades)
    solved = SolvedClear(
        outcome,
        outcome.model_dump_json(),
        encode_agents(result.agents),
        runread.summary_document(prepared.frame, snapshot, outcome, money=money),
        carried,
    )
    return ComputedClear(snapshot if snapshot is not prepared.snapshot else None, recomputed, solved, None)


# --- delta_max -------------------------------------------------------------------------


@dataclass(frozen=True)
class ComputedShaping:
    outcome: ShapingOutcome | None
    problem: ProblemError | None


def compute_delta_max(prepared: DeltaMaxPayload, ctx: JobContext) -> ComputedShaping:
    """δ_max of the frozen inputs (Algorithm 1, or the Theorem 2 / 3 bound) by the job's method."""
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


# --- replay ----------------------------------------------------------------------------


def replay_read(
    run_id: int, snapshot_hash: str, snapshot: Snapshot, recorded: list[float], *, time_limit: float | None = None
) -> ReplayRead:
    """Re-solve a snapshot and compare with the recorded prices (CPU work: call off the event loop,
    in a solve process: :func:`replay_in_child`)."""
    try:
        result = snapshot.solve(time_limit=time_limit)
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


def replay_in_child(
    emit: Emit, run_id: int, snapshot_hash: str, snapshot: Snapshot, recorded: list[float], time_limit: float | None
) -> ReplayRead:
    """:func:`replay_read` as a :class:`service.sandbox.SolvePool` call (it reports no events)."""
    return replay_read(run_id, snapshot_hash, snapshot, recorded, time_limit=time_limit)


__all__ = [
    "ComputedClear",
    "ComputedShaping",
    "JobContext",
    "PreparedClear",
    "RunFrame",
    "SolvedClear",
    "compute_cap",
    "compute_clear",
    "compute_delta_max",
    "compute_in_child",
    "forward_events",
    "replay_in_child",
    "replay_read",
]
