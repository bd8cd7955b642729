"""Schedules: clearings the service fires itself, in the community's local time.

``{"kind": "day_ahead", "gate_closure": "12:00"}`` clears the next local day (92, 96 or 100
quarter-hours) at the gate closure; ``{"kind": "rolling", "every": "PT15M", "lead": "PT5M",
"window": "PT24H"}`` clears a window starting at each slot, ``lead`` before it (receding
horizon: a run starts from the state the previous run predicted when no measurement arrived).
Either may add ``"lookahead": "PT12H"`` (default: the community's lookahead when it fires): the
window is solved that much further, and only the slot's own window is firm.

:func:`tick` runs in every worker: for each active schedule, :func:`service.timegrid.due`
says what to do with the slots that came due; each decision is a ``schedule_slot`` row, unique
per (schedule, window start), written in the same transaction as the clearing it submits — so
any number of workers fire a slot once.  A slot missed during a downtime is fired once, late,
if its window has not begun, else skipped; a slot whose window lacks data is recorded as
``failed`` with the problem (nothing is invented).
"""

from __future__ import annotations

import logging
from datetime import datetime, timedelta
from zoneinfo import ZoneInfo

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError, SQLAlchemyError
from sqlalchemy.orm import Session

import service.timegrid as timegrid
from microclear_client.models import ClearRequest, ScheduleCreate, ScheduleRead, ScheduleSlotRead, ScheduleUpdate
from service.config import Settings
from service.domain import alerts
from service.domain.auth import Principal, require_admin
from service.domain.communities import active_community_or_404, community_or_404
from service.domain.inputs import lookahead_intervals
from service.domain.runs import submit_clear
from service.problems import ProblemError, limit_exceeded, not_found
from service.store.db import SessionFactory, unit_of_work
from service.store.models import Community, Schedule, ScheduleSlot, utcnow

log = logging.getLogger("microclear.schedules")

#: the principal scheduled clearings are submitted as
SCHEDULER = Principal("admin")


def _parsed(spec: dict[str, object], community: Community) -> timegrid.DayAhead | timegrid.Rolling:
    """The schedule of ``spec`` in the community's zone, checked against its grid (else 422)."""
    try:
        schedule = timegrid.parse_schedule(
            {"origin": community.start_at.isoformat(), **spec}, tz=ZoneInfo(community.timezone)
        )
    except timegrid.GridError as exc:
        raise ProblemError(422, "validation", str(exc), field=exc.field, rule=exc.rule) from None
    step = community.interval_minutes * 60
    if isinstance(schedule, timegrid.Rolling):
        for name in ("every", "window"):
            seconds = getattr(schedule, name).total_seconds()
            if seconds % step:
                raise ProblemError(
                    422,
                    "validation",
                    f"{name} = {spec.get(name)} is not a whole number of the community's intervals "
                    f"(PT{community.interval_minutes}M)",
                    field=name,
                )
    return schedule


def schedule_read(s: Schedule) -> ScheduleRead:
    return ScheduleRead.model_validate(s)


#: the longest a rolling schedule may fire ahead of its slot
MAX_LEAD = timedelta(days=7)


def create_schedule(
    session: Session, p: Principal, community_id: int, body: ScheduleCreate, *, max_intervals: int | None = None
) -> ScheduleRead:
    """A new schedule of the community (admin); it fires from the next slot after now.  Its windows
    are checked against the bounds a clearing has: at most ``max_intervals`` intervals (the
    window and its lookahead; ``MICROCLEAR_MAX_HORIZON``), a lead of at most :data:`MAX_LEAD`."""
    require_admin(p)
    c = active_community_or_404(session, community_id)
    spec = body.model_dump(exclude_none=True)
    parsed = _parsed(spec, c)
    extra = lookahead_intervals(body.lookahead if body.lookahead is not None else c.lookahead, c.interval_minutes)
    step = timedelta(minutes=c.interval_minutes)
    if isinstance(parsed, timegrid.Rolling):
        if parsed.lead > MAX_LEAD:
            raise ProblemError(
                422,
                "validation",
                f"lead = {spec.get('lead')} is longer than {timegrid.format_duration(MAX_LEAD)}: a rolling schedule "
                "fires at most a week before its slot",
                field="lead",
                rule="range",
            )
        longest = int(parsed.window / step)
    else:
        longest = int(timedelta(hours=25) / step)  # a local day: 92, 96 or 100 quarter-hours
    if max_intervals is not None and longest + extra > max_intervals:
        raise limit_exceeded(
            "max_horizon", longest + extra, max_intervals, "a window's intervals, lookahead included", field="window"
        )
    row = Schedule(community_id=c.id, kind=body.kind, spec=spec, created_by=p.label, created_at=utcnow())
    session.add(row)
    session.flush()
    return schedule_read(row)


def _schedule(session: Session, community_id: int, schedule_id: int) -> Schedule:
    row = session.get(Schedule, schedule_id)
    if row is None or row.community_id != community_id:
        raise not_found("schedule", schedule_id)
    return row


def list_schedules(session: Session, p: Principal, community_id: int) -> list[ScheduleRead]:
    require_admin(p)
    community_or_404(session, community_id)
    rows = session.scalars(select(Schedule).where(Schedule.community_id == community_id).order_by(Schedule.id))
    return [schedule_read(s) for s in rows]


def update_schedule(
    session: Session, p: Principal, community_id: int, schedule_id: int, body: ScheduleUpdate
) -> ScheduleRead:
    """Pause or resume a schedule (admin); a resumed schedule skips the slots it missed."""
    require_admin(p)
    row = _schedule(session, community_id, schedule_id)
    if row.paused and not body.paused:  # resuming: what was missed while paused is not fired late
        active_community_or_404(session, community_id)  # an archived community's schedules stay stopped
        row.created_at = utcnow()
        row.last_window_start = None
    row.paused = body.paused
    session.flush()
    return schedule_read(row)


def delete_schedule(session: Session, p: Principal, community_id: int, schedule_id: int) -> None:
    require_admin(p)
    session.delete(_schedule(session, community_id, schedule_id))
    session.flush()


def list_slots(session: Session, p: Principal, community_id: int, schedule_id: int) -> list[ScheduleSlotRead]:
    """The schedule's decisions, oldest window first (admin)."""
    require_admin(p)
    _schedule(session, community_id, schedule_id)
    rows = session.scalars(
        select(ScheduleSlot).where(ScheduleSlot.schedule_id == schedule_id).order_by(ScheduleSlot.window_start)
    )
    return [ScheduleSlotRead.model_validate(s) for s in rows]


def tick(factory: SessionFactory, settings: Settings, now: datetime | None = None) -> int:
    """Decide every due slot of every active schedule at ``now`` (default: the clock); returns
    how many clearings were submitted.  Safe to run in any number of workers at once."""
    now = now or utcnow()
    with unit_of_work(factory) as session:
        ids = list(session.scalars(select(Schedule.id).where(Schedule.paused.is_(False)).order_by(Schedule.id)))
    fired = 0
    for schedule_id in ids:  # each on its own: one schedule's failure never stops another's
        try:
            fired += _tick_one(factory, settings, schedule_id, now)
        except SQLAlchemyError:  # the database is away: the next tick tries again
            log.exception("schedule %d: the tick could not reach the database", schedule_id)
        except Exception as exc:  # a schedule that cannot be decided: paused, and said to its community
            log.exception("schedule %d: paused after an error", schedule_id)
            _pause_broken(factory, schedule_id, exc)
    return fired


def _pause_broken(factory: SessionFactory, schedule_id: int, exc: Exception) -> None:
    """Pause a schedule whose tick raised, with a ``schedule_failed`` alert naming the error."""
    with unit_of_work(factory) as session:
        row = session.get(Schedule, schedule_id)
        if row is None or row.paused:
            return
        row.paused = True
        alerts.for_broken_schedule(session, row.community_id, schedule_id, f"{type(exc).__name__}: {exc}")


def _tick_one(factory: SessionFactory, settings: Settings, schedule_id: int, now: datetime) -> int:
    with unit_of_work(factory) as session:
        row = session.get(Schedule, schedule_id)
        if row is None or row.paused:
            return 0
        community = session.get(Community, row.community_id)
        if community is None:
            return 0
        decisions = timegrid.due(_parsed(row.spec, community), row.last_window_start, now, row.created_at)
    skips = [d for d in decisions if d.action == timegrid.Action.SKIP]
    if skips:  # a downtime's skipped slots: one transaction and one alert, however many
        try:
            _skip_all(factory, schedule_id, [d.slot for d in skips])
        except IntegrityError:  # another worker recorded them first
            log.debug("schedule %d: skipped slots recorded elsewhere", schedule_id)
    fired = 0
    for decision in decisions:
        if decision.action == timegrid.Action.SKIP:
            continue
        try:
            fired += _decide(factory, settings, schedule_id, decision)
        except IntegrityError:  # another worker decided this slot first
            log.debug("schedule %d: slot %s decided elsewhere", schedule_id, decision.slot.window_start)
    return fired


def _skip_all(factory: SessionFactory, schedule_id: int, slots: list[timegrid.Slot]) -> None:
    """Record ``slots`` (due, their windows begun) as skipped, in one transaction with one
    ``slot_skipped`` alert for the range (a seven-month downtime of an hourly schedule is 5000
    slots: one row each, but not one transaction and one alert each)."""
    with unit_of_work(factory) as session:
        row = session.get(Schedule, schedule_id)
        if row is None:
            return
        records = [
            ScheduleSlot(
                schedule_id=schedule_id,
                window_start=slot.window_start,
                window_end=slot.window_end,
                fire_at=slot.fire_at,
                action=str(timegrid.Action.SKIP),
            )
            for slot in slots
        ]
        session.add_all(records)
        session.flush()  # the unique (schedule, window start) claims them all now
        newest = max(slot.window_start for slot in slots)
        if row.last_window_start is None or row.last_window_start < newest:
            row.last_window_start = newest
        alerts.for_skipped_slots(session, row.community_id, schedule_id, records)


def _decide(factory: SessionFactory, settings: Settings, schedule_id: int, decision: timegrid.Decision) -> int:
    """Record one decision and, to fire, submit its clearing: one transaction (exactly once)."""
    slot = decision.slot
    with unit_of_work(factory) as session:
        row = session.get(Schedule, schedule_id)
        if row is None:
            return 0
        record = ScheduleSlot(
            schedule_id=schedule_id,
            window_start=slot.window_start,
            window_end=slot.window_end,
            fire_at=slot.fire_at,
            action=str(decision.action),
        )
        session.add(record)
        session.flush()  # the unique (schedule, window start) claims the slot now
        row.last_window_start = slot.window_start
        if decision.action == timegrid.Action.SKIP:
            alerts.for_slot(session, row.community_id, record)
            return 0
        window = ClearRequest(
            community_id=row.community_id,
            start=slot.window_start,
            end=slot.window_end,
            lookahead=row.spec.get("lookahead"),  # None: the community's at this firing
        )
        try:
            with session.begin_nested():
                run_id, _ = submit_clear(
                    session,
                    SCHEDULER,
                    row.community_id,
                    window=window,
                    max_queued=settings.max_queued_jobs,
                    max_intervals=None,
                    engine=settings.solver_engine,
                    max_queued_per_community=settings.max_queued_per_community,
                    keep_parsed=True,  # the schedules tick in a worker, which claims the run
                )
        except ProblemError as exc:
            record.action = "failed"
            record.problem = exc.to_dict()
            alerts.for_slot(session, row.community_id, record)
            log.warning("schedule %d: the window from %s was not cleared: %s", schedule_id, slot.window_start, exc)
            return 0
        record.run_id = run_id
        alerts.for_slot(session, row.community_id, record)  # a late one says so
        log.info("schedule %d: %s the window from %s (run %d)", schedule_id, decision.action, slot.window_start, run_id)
        return 1


__all__ = [
    "create_schedule",
    "delete_schedule",
    "list_schedules",
    "list_slots",
    "tick",
    "update_schedule",
]
