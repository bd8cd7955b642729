"""Alerts: what a community's coordinator should know, said when it happens, with its cause.

A promise the service cannot keep is never silent (issue 30).  Each alert is a row
(:class:`service.store.models.Alert`) written in the same transaction as what it is about — a
run's result, a schedule's decision — so an alert exists exactly when its cause does.  Kinds:

* ``price_above_threshold``: a succeeded run priced intervals above λ†; one alert per cause
  (:mod:`solver.affordability`: ``tariff``, ``feeder_limit``, ``tracking``, ``supply``) with its
  intervals, ``at`` the first of them;
* ``stale_state``: a run started agents from measurements older than the community's
  ``max_state_age`` that no firm schedule carried forward (``x0_stale``);
* ``run_failed``: a clearing run failed, with its problem (``at`` its window's start);
* ``slot_late``, ``slot_skipped``, ``slot_failed``: a schedule slot fired after a downtime, was
  skipped (its window had begun) or could not be cleared (``at`` the slot's window start).

The admin lists them (``GET /communities/{cid}/alerts``, filtered by kind, time and
acknowledgement) and acknowledges them (``POST …/alerts/{id}/acknowledge``).
"""

from __future__ import annotations

from datetime import datetime, timedelta
from typing import Any

from sqlalchemy.orm import Session

import service.store.repository as repo
from service.bridge import ClearingOutcome, Snapshot
from service.domain.auth import Principal, require_admin
from service.problems import not_found
from service.schemas import AlertRead
from service.store.models import Alert, ClearingRun, ScheduleSlot, utcnow

KINDS = ("price_above_threshold", "stale_state", "run_failed", "slot_late", "slot_skipped", "slot_failed")

#: what each cause of a price above λ† means for the coordinator
CAUSE_TEXT = {
    "tariff": "the grid's tariff sets the price (no cap lowers it while the community imports)",
    "feeder_limit": "the import is at the feeder's limit and the price above the tariff",
    "tracking": "the buildings' setpoints alone need more than the supply (no cap lowers it)",
    "supply": "the supply is short of the buildings' demand (a smaller shaping cap lowers it)",
}


def _iso(dt: datetime) -> str:
    return dt.isoformat().replace("+00:00", "Z")


def _window(snapshot: Snapshot) -> tuple[datetime, timedelta]:
    c = snapshot.inputs.community
    return datetime.fromisoformat(c.start.replace("Z", "+00:00")), timedelta(minutes=c.interval_minutes)


def _add(
    session: Session, community_id: int, kind: str, at: datetime, detail: str, data: dict[str, Any], **kw: Any
) -> None:
    repo.add_alert(session, Alert(community_id=community_id, kind=kind, at=at, detail=detail, data=data, **kw))


def for_run(session: Session, run: ClearingRun, snapshot: Snapshot, outcome: ClearingOutcome) -> None:
    """The alerts of a succeeded run: its intervals above λ† by cause, its stale states."""
    start, step = _window(snapshot)
    by_cause: dict[str, list[dict[str, Any]]] = {}
    for o in outcome.over_threshold or []:
        by_cause.setdefault(o.cause, []).append({"t": o.t, "start": _iso(start + o.t * step), "price": o.price})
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
            {"cause": cause, "price_threshold": outcome.price_threshold, "intervals": intervals},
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
