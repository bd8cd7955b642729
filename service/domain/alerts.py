"""Alerts: what a community's coordinator should know, said when it happens, with its cause.

A promise the service cannot keep is never silent (issue 30).  Each alert is a row
(:class:`service.store.models.Alert`) written in the same transaction as what it is about — a
run's result, a schedule's decision — so an alert exists exactly when its cause does.  Kinds:

* ``price_above_threshold``: a succeeded run priced intervals above λ†; one alert per cause
  (:mod:`solver.affordability`: ``tariff``, ``feeder_limit``, ``tracking``, ``supply``) with its
  intervals, ``at`` the first of them.  An interval is said once per cause: a later run that prices
  it above λ† for the same cause again (an intraday schedule re-clearing the day-ahead's delivery,
  a rolling window overlapping the last) leaves it out and counts it in ``already_reported``;
* ``feeder_binding``: a run's grid import is at its limit G_t in more than the community's
  ``feeder_alert_share`` of its intervals (``at`` the first);
* ``stale_state``: a run started agents from measurements older than the community's
  ``max_state_age`` that no firm schedule carried forward (``x0_stale``);
* ``state_contradiction``: a measurement that was carried to a window's start lay farther than
  the community's ``max_state_deviation`` (∞-norm, the state's units) from the state the firm
  schedule had predicted for it (``x0_deviation``): the model and the building disagree;
* ``run_failed``: a clearing run failed, with its problem (``at`` its window's start);
* ``slot_late``, ``slot_skipped``, ``slot_failed``: a schedule slot fired after a downtime, was
  skipped (its window had begun) or could not be cleared (``at`` the slot's window start);
* ``schedule_failed``: deciding a schedule's slots raised; the schedule was paused (``at`` then);
* ``meters_missing``: a local day's statement became final (``settle_after`` after it ended) while
  members that report meters lacked some of its intervals (``at`` the day's start).

The admin lists them (``GET /communities/{cid}/alerts``, filtered by kind, time and
acknowledgement) and acknowledges them (``POST …/alerts/{id}/acknowledge``).
"""

from __future__ import annotations

from datetime import datetime, timedelta
from typing import Any, get_args

from sqlalchemy.orm import Session

import service.store.repository as repo
from microclear_client.models import AlertKind, AlertRead
from service.bridge import ClearingOutcome, Snapshot
from service.domain import webhooks
from service.domain.auth import Principal, require_admin
from service.problems import not_found
from service.store.models import Alert, ClearingRun, Community, ScheduleSlot, utcnow

#: every kind of alert, as the API names them (microclear_client.models.AlertKind)
KINDS: tuple[str, ...] = get_args(AlertKind)
#: a limit counts as binding within this relative margin
BINDING_RTOL = 1e-9

#: what each cause of a price above λ† means for the coordinator
CAUSE_TEXT = {
    "tariff": "the grid's tariff sets the price (no cap lowers it while the community imports)",
    "feeder_limit": "the import is at the feeder's limit and the price above the tariff",
    "tracking": "the buildings' setpoints alone need more than the supply (no cap lowers it)",
    "supply": "the supply is short of the buildings' demand (a smaller shaping cap lowers it)",
    "terminal": "the terminal cost-to-go stabilises an unstable agent beyond the window (no cap lowers it)",
}


def _iso(dt: datetime) -> str:
    return dt.isoformat().replace("+00:00", "Z")


def _window(snapshot: Snapshot) -> tuple[datetime, timedelta]:
    c = snapshot.inputs.community
    return datetime.fromisoformat(c.start.replace("Z", "+00:00")), timedelta(minutes=c.interval_minutes)


def _add(
    session: Session, community_id: int, kind: str, at: datetime, detail: str, data: dict[str, Any], **kw: Any
) -> None:
    """Record an alert, and its deliveries to the community's webhooks (:mod:`service.domain.webhooks`)."""
    alert = repo.add_alert(session, Alert(community_id=community_id, kind=kind, at=at, detail=detail, data=data, **kw))
    webhooks.enqueue(session, alert)


def for_run(
    session: Session, run: ClearingRun, snapshot: Snapshot, outcome: ClearingOutcome, community: Community
) -> None:
    """The alerts of a succeeded run: its delivery's intervals above λ† by cause, a feeder binding
    too often in its delivery, its stale and contradicted states (by the community's bounds).  A
    lookahead's intervals are advisory: their alerts come with the run that delivers them."""
    start, step = _window(snapshot)
    _feeder(session, run, snapshot, outcome, community, start, step)
    _contradicted(session, run, snapshot, community, start)
    above = [o for o in outcome.over_threshold or [] if o.t < run.firm_intervals]
    said = _reported(session, run, start, step) if above else set()
    by_cause: dict[str, list[dict[str, Any]]] = {}
    repeated: dict[str, int] = {}
    for o in above:
        at = _iso(start + o.t * step)
        if (o.cause, at) in said:
            repeated[o.cause] = repeated.get(o.cause, 0) + 1
            continue
        by_cause.setdefault(o.cause, []).append({"t": o.t, "start": at, "price": o.price})
    for cause, intervals in by_cause.items():
        first = intervals[0]
        highest = max(i["price"] for i in intervals)
        _add(
            session,
            run.community_id,
            "price_above_threshold",
            start + first["t"] * step,
            f"run {run.id}: {len(intervals)} interval{'s' if len(intervals) != 1 else ''} above λ† = "
            f"{outcome.price_threshold:g} from {first['start']} (highest {highest:.4g}): {CAUSE_TEXT[cause]}",
            {
                "cause": cause,
                "price_threshold": outcome.price_threshold,
                "intervals": intervals,
                "already_reported": repeated.get(cause, 0),
            },
            run_id=run.id,
        )
    stale = [
        {"agent_id": a.id, "name": a.name, "measured_at": a.x0_from, "age": a.x0_age}
        for a in snapshot.inputs.agents
        if a.x0_stale
    ]
    if stale:
        names = ", ".join(f"'{s['name']}' ({s['age']} old)" for s in stale)
        _add(
            session,
            run.community_id,
            "stale_state",
            start,
            f"run {run.id} started from stale measurements, used as they are: {names}",
            {"agents": stale},
            run_id=run.id,
        )


def _reported(session: Session, run: ClearingRun, start: datetime, step: timedelta) -> set[tuple[str, str]]:
    """(cause, interval start) of each interval of ``run``'s delivery that an earlier alert of its
    community already reported above λ†: the alerts whose first interval lies within one delivery's
    length before it or inside it (a longer earlier delivery's may be said again, never one less)."""
    span = run.firm_intervals * step
    rows = repo.alert_data(session, run.community_id, "price_above_threshold", start - span, start + span)
    said: set[tuple[str, str]] = set()
    for data in rows:
        cause = data.get("cause")
        for interval in data.get("intervals") or []:
            said.add((str(cause), str(interval.get("start"))))
    return said


def _feeder(
    session: Session,
    run: ClearingRun,
    snapshot: Snapshot,
    outcome: ClearingOutcome,
    community: Community,
    start: datetime,
    step: timedelta,
) -> None:
    grid, exchange = snapshot.inputs.grid, outcome.grid
    if grid is None or exchange is None:
        return
    firm = run.firm_intervals
    flows = exchange.import_kwh[:firm]
    binding = [
        t
        for t, (g, limit) in enumerate(zip(flows, grid.import_limit_kwh[:firm], strict=True))
        if limit is not None and g >= limit * (1.0 - BINDING_RTOL)
    ]
    share = len(binding) / max(len(flows), 1)
    if not binding or share <= community.feeder_alert_share:
        return
    _add(
        session,
        run.community_id,
        "feeder_binding",
        start + binding[0] * step,
        f"run {run.id}: the feeder's import limit binds in {len(binding)} of {len(flows)} intervals "
        f"({100 * share:.0f} % > {100 * community.feeder_alert_share:.0f} %), from {_iso(start + binding[0] * step)}",
        {"share": share, "intervals": [_iso(start + t * step) for t in binding]},
        run_id=run.id,
    )


def _contradicted(
    session: Session, run: ClearingRun, snapshot: Snapshot, community: Community, start: datetime
) -> None:
    bound = community.max_state_deviation
    if bound is None:
        return
    off = [
        (a, max(abs(v) for v in a.x0_deviation))
        for a in snapshot.inputs.agents
        if a.x0_deviation is not None and max(abs(v) for v in a.x0_deviation) > bound
    ]
    if off:
        names = ", ".join(f"'{a.name}' (by {size:.3g})" for a, size in off)
        agents = [
            {"agent_id": a.id, "name": a.name, "measured_at": a.x0_from, "deviation": a.x0_deviation} for a, _ in off
        ]
        _add(
            session,
            run.community_id,
            "state_contradiction",
            start,
            f"run {run.id}: measurements disagree with the firm schedule's states by more than {bound:g}: {names}",
            {"max_state_deviation": bound, "agents": agents},
            run_id=run.id,
        )


def for_failed_run(session: Session, run: ClearingRun, problem: dict[str, Any]) -> None:
    """The alert of a failed run, with its problem."""
    detail = str(problem.get("detail") or problem.get("title") or "failed")
    _add(
        session,
        run.community_id,
        "run_failed",
        run.window_start,
        f"run {run.id} (window from {_iso(run.window_start)}) failed: {detail}",
        {"problem": problem},
        run_id=run.id,
    )


def for_skipped_slots(session: Session, community_id: int, schedule_id: int, slots: list[ScheduleSlot]) -> None:
    """One alert for the slots of a schedule skipped at once (their windows had begun: a
    downtime), at the first window's start, with their count and range."""
    if len(slots) == 1:
        for_slot(session, community_id, slots[0])
        return
    first, last = slots[0], slots[-1]
    _add(
        session,
        community_id,
        "slot_skipped",
        first.window_start,
        f"schedule {schedule_id}: {len(slots)} windows from {_iso(first.window_start)} to {_iso(last.window_start)} "
        "were skipped: they had begun (a downtime)",
        {
            "schedule_id": schedule_id,
            "count": len(slots),
            "first": _iso(first.window_start),
            "last": _iso(last.window_start),
            "window_end": _iso(last.window_end),
            "problem": None,
        },
    )


def for_broken_schedule(session: Session, community_id: int, schedule_id: int, error: str) -> None:
    """The alert of a schedule paused because deciding its slots raised (``error``, one line)."""
    first = error.splitlines()[0][:500] if error else "an error"
    _add(
        session,
        community_id,
        "schedule_failed",
        utcnow(),
        f"schedule {schedule_id} was paused: deciding its slots failed ({first}); fix it and resume it, or delete it",
        {"schedule_id": schedule_id, "error": first},
    )


def meters_missing(
    session: Session, community_id: int, day: str, at: datetime, missing: dict[int, tuple[str, int]]
) -> None:
    """The alert of a day that became final while members that report meters lacked some of its
    ended intervals (agent id → (name, intervals missing)): they were settled at their trade only."""
    names = ", ".join(f"'{name}' ({n})" for name, n in missing.values())
    _add(
        session,
        community_id,
        "meters_missing",
        at,
        f"the statement of {day} became final without meters for some intervals, settled at the trade only: {names}",
        {"day": day, "agents": [{"agent_id": a, "name": name, "intervals": n} for a, (name, n) in missing.items()]},
    )


def for_slot(session: Session, community_id: int, slot: ScheduleSlot) -> None:
    """The alert of a schedule slot fired late, skipped or failed (none for one fired on time)."""
    what = {
        "late": "fired late, after a downtime",
        "skip": "skipped: its window had begun",
        "failed": "could not be cleared",
    }.get(slot.action)
    if what is None:
        return
    kind = {"late": "slot_late", "skip": "slot_skipped", "failed": "slot_failed"}[slot.action]
    detail = f"schedule {slot.schedule_id}: the window from {_iso(slot.window_start)} {what}"
    if slot.problem:
        detail += f" ({slot.problem.get('detail')})"
    data = {"schedule_id": slot.schedule_id, "window_end": _iso(slot.window_end), "problem": slot.problem}
    _add(session, community_id, kind, slot.window_start, detail, data, run_id=slot.run_id)


def list_alerts(session: Session, p: Principal, community_id: int, query: repo.AlertQuery) -> list[AlertRead]:
    """The community's alerts, newest first (admin)."""
    require_admin(p)
    if repo.get_community(session, community_id) is None:
        raise not_found("community", community_id)
    return [AlertRead.model_validate(a) for a in repo.list_alerts(session, community_id, query)]


def acknowledge(session: Session, p: Principal, community_id: int, alert_id: int) -> AlertRead:
    """Mark an alert seen (admin); acknowledging it again keeps the first acknowledgement."""
    require_admin(p)
    alert = repo.get_alert(session, community_id, alert_id)
    if alert is None:
        raise not_found("alert", alert_id)
    if alert.acknowledged_at is None:
        alert.acknowledged_at = utcnow()
        alert.acknowledged_by = p.label
        session.flush()
    return AlertRead.model_validate(alert)


__all__ = ["CAUSE_TEXT", "KINDS", "acknowledge", "for_failed_run", "for_run", "for_slot", "list_alerts"]
