"""Clearing runs: submit one (``POST /clear``), read runs as the caller may see them, replay one.

Submitting freezes the community's inputs and its shaping cap into the run's
:class:`~service.bridge.Snapshot` (validated: agents present, every forecast present, the
solver's market rules) and queues a ``clear`` job; the worker
(:class:`service.domain.handlers.ClearHandler`) solves it and records the outcome.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import Any
from zoneinfo import ZoneInfo

from sqlalchemy.orm import Session

import service.store.queue as queue
import service.store.repository as repo
import service.timegrid as timegrid
from microclear_client.enums import JobKind, JobStatus
from microclear_client.models import (
    CappedAgent,
    ClearRequest,
    CurvePoint,
    PriceCurveRead,
    RunRead,
)
from service.bridge import (
    Budget,
    ClearingOutcome,
    ClearPayload,
    Snapshot,
    canonical_json,
    sha256_of,
)
from service.bulk import acyclic
from service.domain import runread
from service.domain.auth import Principal, can_see_solved, require_admin, require_member
from service.domain.communities import active_community_or_404, community_or_404
from service.domain.inputs import Window, clearing_window, freeze_inputs, iso_utc, on_grid, shaping_cap
from service.domain.jobs import require_community_quota, require_queue_room
from service.domain.outcomes import outcome_of
from service.domain.series import csv_text
from service.problems import ProblemError, limit_exceeded, not_found
from service.recent import Recent
from service.store.db import EncodedJSON, SessionFactory, unit_of_work
from service.store.models import ClearingRun, Community, utcnow


def require_not_begun(session: Session, c: Community, w: Window, now: datetime | None = None) -> None:
    """409 when the delivery of ``w`` has begun and a run made the price of a begun interval firm:
    a committed price is never cleared again (an admin rebuilds a past clearing with ``as_of``, or
    replays a run)."""
    now = now or utcnow()
    if w.start > now:
        return
    begun = Period(w.start, min(w.delivery_intervals, int((now - w.start) / w.step) + 1), w.step)
    for k, f in enumerate(firm_runs(session, c.id, begun)):
        if f is not None:
            raise ProblemError(
                409,
                "conflict",
                f"the delivery from {iso_utc(w.start)} has begun, and run {f.run.id} made the price of the interval "
                f"starting {iso_utc(begun.at(k))} firm; a begun delivery is not cleared again (clear from the next "
                f"interval, rebuild a past clearing with as_of, or replay the run: GET /clearings/{f.run.id}/replay)",
                rule="delivery-begun",
                run_id=f.run.id,
                interval=iso_utc(begun.at(k)),
            )


@dataclass(frozen=True)
class ClearSubmission:
    """A clearing frozen and checked in a read (:func:`prepare_clear`), to be queued by a short
    write (:func:`enqueue_clear`): the window, the snapshot and what the write needs to know."""

    community_id: int
    window: Window
    snapshot: Snapshot
    #: the community's count of input writes the snapshot reflects (None: as of an earlier time)
    inputs_version: int | None
    #: an identical clearing still queued when the snapshot was frozen (its run id): joined
    pending_run_id: int | None
    #: the snapshot as stored (its canonical JSON text, encoded once) and its SHA-256
    document: str
    snapshot_hash: str


def prepare_clear(
    session: Session,
    p: Principal,
    community_id: int,
    *,
    window: ClearRequest | None = None,
    max_intervals: int | None = None,
    engine: str | None = None,
    budget: Budget | None = None,
) -> ClearSubmission:
    """Freeze and check a clearing of a window of the community (default: its default window)
    with the data recorded now (or, admin, ``as_of``) under its current cap: the agents, their
    forecasts, the solver's market rules and the cost ``budget``.  Reads only, so on SQLite the
    whole community is frozen and validated outside the write lock."""
    require_member(p, community_id)
    c = active_community_or_404(session, community_id)
    w = (
        clearing_window(c)
        if window is None
        else clearing_window(
            c, start=window.start, intervals=window.intervals, end=window.end, lookahead=window.lookahead
        )
    )
    if max_intervals is not None and w.intervals > max_intervals:
        raise limit_exceeded("max_horizon", w.intervals, max_intervals, "the window's intervals", field="intervals")
    as_of = None
    if window is not None and window.as_of is not None:
        require_admin(p)
        as_of = window.as_of.astimezone(UTC)
    else:
        require_not_begun(session, c, w)
    # a large community's window is some 10⁵ objects, none in a cycle: no full collection amid them
    with acyclic():
        try:
            inputs = freeze_inputs(session, c, w, as_of=as_of)
            inputs.require_solvable()
        except ProblemError as exc:
            raise for_caller(exc, p) from None
        if budget is not None:
            budget.require(inputs.cost(), what="the clearing")
        snapshot = Snapshot.build(inputs, shaping_cap(c), engine=engine)
        document = snapshot.model_dump(mode="json")  # once: the stored document, its hash and the joining key
        # only a queued run of the same window can be the same clearing: the joining key and that run's
        # snapshot are read then
        same_window = [
            r
            for r in repo.queued_runs(session, c.id)
            if r.job_id is not None
            and (r.window_start, r.window_end, r.delivery_intervals) == (w.start, w.end, w.delivery_intervals)
        ]
        same = Snapshot.same_clearing_of(document) if same_window else None
        pending_run_id = next(
            (r.id for r in same_window if Snapshot.model_validate(r.snapshot).same_clearing() == same), None
        )
        current = c.inputs_version if as_of is None else None  # as of earlier: not today's inputs
        text = canonical_json(document)
        digest = hashlib.sha256(text.encode("utf-8")).hexdigest()  # = snapshot.sha256()
        return ClearSubmission(c.id, w, snapshot, current, pending_run_id, text, digest)


#: the snapshots this process queued last, parsed, with their stored JSON text, by (database, run
#: id, snapshot hash): the embedded worker that claims the run takes it from here instead of
#: decoding and validating its stored JSON again (megabytes for a large community); a run whose row
#: differs (another hash) is read as stored
_queued_snapshots: Recent[tuple[str, int, str], tuple[Snapshot, str]] = Recent(4)


def queued_document(session: Session, run: ClearingRun) -> tuple[Snapshot, str]:
    """The snapshot a queued run stores and its stored JSON text: the one this process queued it
    with when it has it (the same SHA-256 of its canonical JSON), else its stored text, validated."""
    if run.snapshot_hash is not None:
        found = _queued_snapshots.pop((repo.database_of(session), run.id, run.snapshot_hash))
        if found is not None:
            return found
    text = repo.run_snapshot_text(session, run.id)
    return Snapshot.model_validate_json(text), text


def enqueue_clear(
    session: Session,
    p: Principal,
    sub: ClearSubmission,
    *,
    max_queued: int | None = None,
    idempotency: tuple[str, str] | None = None,
    max_queued_per_community: int | None = None,
    keep_parsed: bool = False,
) -> tuple[int, int]:
    """Queue a prepared clearing, or join the identical one still queued; (run id, job id).

    A few small writes (the queue's limits, the job, the run): the write lock is held for
    them only.  ``idempotency``: the request's (scope, Idempotency-Key), bound to the run in
    this unit of work, so a retry after this request's process died answers with this run.
    ``keep_parsed``: a worker of this process will claim it, so keep the parsed snapshot for
    :func:`queued_document`."""
    require_member(p, sub.community_id)
    c = community_or_404(session, sub.community_id)
    if sub.pending_run_id is not None:  # an identical clearing still queued: join it
        pending = repo.get_run(session, sub.pending_run_id)
        if pending is not None and pending.job_id is not None and pending.status == JobStatus.QUEUED:
            if idempotency is not None:
                repo.bind_idempotency_key(session, scope=idempotency[0], key=idempotency[1], run_id=pending.id)
            return pending.id, pending.job_id
    require_queue_room(session, max_queued)
    require_community_quota(session, c.id, max_queued_per_community)
    job = queue.enqueue(session, kind=JobKind.CLEAR, community_id=c.id, payload={}, inputs_version=sub.inputs_version)
    w = sub.window
    run = repo.add_run(
        session,
        ClearingRun(
            community_id=c.id,
            job_id=job.id,
            status=JobStatus.QUEUED,
            requested_by=p.label,
            window_start=w.start,
            window_end=w.end,
            window_intervals=w.intervals,
            delivery_intervals=w.delivery_intervals,
            snapshot=EncodedJSON(sub.document),
            snapshot_hash=sub.snapshot_hash,
        ),
    )
    repo.expire(session, run, "snapshot")  # read back as the document it stores, when used
    job.payload = ClearPayload(clearing_run_id=run.id).model_dump(mode="json")
    repo.flush(session)
    if keep_parsed:
        _queued_snapshots.put((repo.database_of(session), run.id, sub.snapshot_hash), (sub.snapshot, sub.document))
    if idempotency is not None:
        repo.bind_idempotency_key(session, scope=idempotency[0], key=idempotency[1], run_id=run.id)
    return run.id, job.id


def submit_clear(
    session: Session,
    p: Principal,
    community_id: int,
    *,
    window: ClearRequest | None = None,
    max_queued: int | None = None,
    max_intervals: int | None = None,
    engine: str | None = None,
    idempotency: tuple[str, str] | None = None,
    max_queued_per_community: int | None = None,
    budget: Budget | None = None,
    keep_parsed: bool = False,
) -> tuple[int, int]:
    """:func:`prepare_clear` and :func:`enqueue_clear` in one unit of work (the scheduler, the CLI);
    ``POST /clear`` runs them in a read and a short write."""
    sub = prepare_clear(
        session, p, community_id, window=window, max_intervals=max_intervals, engine=engine, budget=budget
    )
    return enqueue_clear(
        session,
        p,
        sub,
        max_queued=max_queued,
        idempotency=idempotency,
        max_queued_per_community=max_queued_per_community,
        keep_parsed=keep_parsed,
    )


def for_caller(problem: ProblemError, p: Principal) -> ProblemError:
    """``problem`` as ``p`` may read it: an agent learns about its own agent only — the other
    agents that lack data (or break a market rule) are counted, never named."""
    extra = dict(problem.extra)
    listed: list[dict[str, Any]] = extra.pop("agents", None) or []
    named = extra.pop("agent", None)
    if p.role == "admin" or (not listed and named is None):
        return problem
    own = [a for a in listed if a.get("id") == p.agent_id]
    others = len(listed) - len(own)
    if problem.slug == "missing-forecast":
        parts = [f"your agent has no {a.get('quantity', 'data')} from {a.get('first_missing')}" for a in own]
        if others:
            parts.append(f"{others} other agent{'s' if others != 1 else ''} of the community lack data for this window")
        detail = "; ".join(parts)
    else:
        detail = f"an agent of the community breaks a market rule ({problem.slug})"
    return ProblemError(problem.status, problem.slug, f"{detail}; the admin sees the details", agents=own, **extra)


def _run(session: Session, p: Principal, run_id: int) -> ClearingRun:
    """The run the caller may read, its results unread (:func:`service.domain.outcomes.outcome_of`)."""
    run = repo.get_run(session, run_id, results=False)
    if run is None:
        raise not_found("clearing run", run_id)
    require_member(p, run.community_id)
    return run


def run_read(session: Session, run: ClearingRun, principal: Principal, *, schedules: bool = True) -> RunRead:
    """A run as the caller may see it: an agent sees its own schedule only, the admin all;
    ``schedules=False``: a summary, without the agents' schedules (``agents`` null; the applied
    cap still names the agents it capped), read from the run's stored summary when it has one."""
    if not schedules and run.summary is not None:
        return _stored_summary(run, principal)
    snap = Snapshot.model_validate(run.snapshot)
    return runread.read(run, snap, outcome_of(session, run), principal, schedules=schedules)


#: summaries the worker's tick stores for runs that finished before migration 0022
BACKFILL_PER_TICK = 2


def backfill_summaries(factory: SessionFactory, *, limit: int = BACKFILL_PER_TICK) -> int:
    """Store :func:`~service.domain.runread.summary_document` for up to ``limit`` succeeded runs that finished before
    migration 0022 stored it, newest first (the worker's tick: after an upgrade, a community's
    summaries come to read one row too); each is read in one unit of work, summarised outside any,
    and stored in another.  The number stored."""
    with unit_of_work(factory) as session:
        ids = repo.runs_without_summary(session, limit)
    stored = 0
    for run_id in ids:
        with unit_of_work(factory) as session:
            run = repo.get_run(session, run_id)  # its snapshot and results read, kept after the commit
            res = None if run is None else outcome_of(session, run)
        if run is None or res is None:
            continue
        summary = runread.summary_document(run, Snapshot.model_validate(run.snapshot), res)
        with unit_of_work(factory) as session:
            stored += repo.store_summary(session, run_id, summary)
    return stored


def _stored_summary(run: ClearingRun, p: Principal) -> RunRead:
    """:func:`run_read`'s summary from the run's stored :func:`~service.domain.runread.summary_document`."""
    assert run.summary is not None
    admin = p.role == "admin"
    out = RunRead.model_validate(
        {**{f: getattr(run, f) for f in runread.ROW_FIELDS}, **run.summary["admin" if admin else "member"]}
    )
    if not admin and out.shaping_cap is not None:
        capped = run.summary["admin"]["shaping_cap"]["capped_agents"]
        out.shaping_cap.capped_agents = [
            CappedAgent.model_validate(a) for a in capped if can_see_solved(p, a["agent_id"], run.created_at)
        ]
    return out


def read_run(session: Session, p: Principal, run_id: int, *, schedules: bool = True) -> RunRead:
    """Run ``run_id`` as the caller may see it (:func:`run_read`); ``schedules=False``: its summary."""
    return run_read(session, _run(session, p, run_id), p, schedules=schedules)


def list_runs(
    session: Session,
    p: Principal,
    community_id: int,
    query: repo.RunQuery = repo.RunQuery(),  # noqa: B008 - frozen
    *,
    schedules: bool = False,
) -> list[RunRead]:
    """The community's runs as the caller may see them, newest first, as ``query`` selects them:
    summaries (prices, intervals, money, no schedules) unless ``schedules``."""
    require_member(p, community_id)
    community_or_404(session, community_id)
    return [run_read(session, r, p, schedules=schedules) for r in repo.list_runs(session, community_id, query)]


def latest_succeeded_run(session: Session, p: Principal, community_id: int) -> RunRead | None:
    run = repo.latest_succeeded_run(session, community_id)
    return run_read(session, run, p) if run is not None else None


def run_snapshot(session: Session, p: Principal, run_id: int) -> Snapshot:
    """The exact input of a run (one schema whatever its status): admin only."""
    require_admin(p)
    return Snapshot.model_validate(_run(session, p, run_id).snapshot)


def replay_run(
    session: Session, p: Principal, run_id: int, *, budget: Budget | None = None
) -> tuple[int, str, Snapshot, list[float]]:
    """The frozen values a replay needs (no ORM objects leave the session): a succeeded run's
    snapshot, checked against its stored hash and the cost ``budget``, and its recorded prices."""
    require_admin(p)
    run = _run(session, p, run_id)
    outcome = outcome_of(session, run)
    if outcome is None or run.snapshot_hash is None:
        raise ProblemError(
            409, "conflict", f"clearing run {run_id} is {run.status}; only a succeeded run can be replayed"
        )
    # the document as stored is what was hashed: a field added to the models since (with its
    # default, which is what that run did) must not make an older run unreplayable
    if sha256_of(run.snapshot) != run.snapshot_hash:
        raise ProblemError(409, "conflict", f"clearing run {run_id}: the stored snapshot does not match its hash")
    snapshot = Snapshot.model_validate(run.snapshot)
    if budget is not None:
        budget.require(snapshot.inputs.cost(), what="the replay")
    return run.id, run.snapshot_hash, snapshot, list(outcome.prices)


@dataclass(frozen=True)
class Firm:
    """An interval's firm clearing: the run that cleared it last before it began, and where in
    that run's window the interval is (``k``)."""

    run: ClearingRun
    outcome: ClearingOutcome
    k: int

    @property
    def price(self) -> float:
        return self.outcome.prices[self.k]


@dataclass(frozen=True)
class Period:
    """``n`` intervals of ``step`` from ``first`` (UTC, on the community's grid)."""

    first: datetime
    n: int
    step: timedelta

    def at(self, k: int) -> datetime:
        return self.first + k * self.step


def period(c: Community, start: datetime, end: datetime, *, max_intervals: int) -> Period:
    """[start, end) on the community's grid, checked (422 off-grid, empty or too long)."""
    origin, step = c.start_at, timedelta(minutes=c.interval_minutes)
    first, last = on_grid(start, origin, step, "from"), on_grid(end, origin, step, "to")
    if last <= first:
        raise ProblemError(422, "validation", f"to {iso_utc(last)} is not after from {iso_utc(first)}", field="to")
    n = int((last - first) / step)
    if n > max_intervals:
        raise limit_exceeded("max_horizon", n, max_intervals, "the period's intervals", field="to")
    return Period(first, n, step)


def firm_runs(session: Session, community_id: int, span: Period) -> list[Firm | None]:
    """For each interval of ``span``, the latest run that finished before it began and delivers it
    (None: no run did; a run's lookahead is advisory, never firm).  A price is committed when its
    interval begins: later runs never change it."""
    firm: list[Firm | None] = [None] * span.n
    end = span.at(span.n)
    for run in repo.succeeded_runs_overlapping(session, community_id, start=span.first, end=end):
        outcome = outcome_of(session, run)
        assert outcome is not None and run.finished_at is not None
        offset = int((run.window_start - span.first) / span.step)
        for j in range(min(len(outcome.prices), run.firm_intervals)):  # a lookahead is never firm
            k = offset + j
            if 0 <= k < span.n and run.finished_at <= span.at(k):
                firm[k] = Firm(run, outcome, j)  # runs come oldest finish first: the latest wins
    return firm


def price_curve(
    session: Session, p: Principal, community_id: int, *, start: datetime, end: datetime, max_intervals: int
) -> PriceCurveRead:
    """The stitched price curve over [start, end) (on the grid): for each interval the price of
    the latest run that finished before the interval began, with that run's id (:func:`firm_runs`)."""
    require_member(p, community_id)
    c = community_or_404(session, community_id)
    span = period(c, start, end, max_intervals=max_intervals)
    return PriceCurveRead(
        community_id=c.id,
        currency=c.currency,
        timezone=c.timezone,
        resolution=timegrid.format_resolution(span.step),
        start=span.first,
        end=span.at(span.n),
        intervals=[
            CurvePoint(
                start=span.at(k),
                end=span.at(k + 1),
                price=None if f is None else f.price,
                run_id=None if f is None else f.run.id,
                price_threshold=None if f is None else f.outcome.price_threshold,
                import_price=None if f is None or f.outcome.grid is None else f.outcome.grid.import_price[f.k],
                export_price=None if f is None or f.outcome.grid is None else f.outcome.grid.export_price[f.k],
            )
            for k, f in enumerate(firm_runs(session, community_id, span))
        ],
    )


def _cell(x: float | None) -> str:
    """A CSV cell of a number: its shortest round-tripping text, empty for none."""
    return "" if x is None else repr(x)


def price_curve_csv(curve: PriceCurveRead) -> str:
    """The curve as CSV (``start,end,price_<CUR>_per_kWh,run_id,local_start,price_threshold_<CUR>_per_kWh,
    import_price_<CUR>_per_kWh,export_price_<CUR>_per_kWh``; an empty cell where there is no value;
    ``local_start`` the start in the community's time zone, with its UTC offset)."""
    zone = ZoneInfo(curve.timezone)
    cur = curve.currency
    return csv_text(
        [
            "start",
            "end",
            f"price_{cur}_per_kWh",
            "run_id",
            "local_start",
            f"price_threshold_{cur}_per_kWh",
            f"import_price_{cur}_per_kWh",
            f"export_price_{cur}_per_kWh",
        ],
        (
            [
                iso_utc(i.start),
                iso_utc(i.end),
                _cell(i.price),
                i.run_id or "",
                i.start.astimezone(zone).isoformat(),
                _cell(i.price_threshold),
                _cell(i.import_price),
                _cell(i.export_price),
            ]
            for i in curve.intervals
        ),
    )
