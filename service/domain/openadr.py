"""OpenADR 3 programs and PRICE events: a read-only VTN view of the communities' price curves.

A community is a *program* (``programID`` = its id).  Its *events* are the stitched price curve
(:func:`service.domain.runs.firm_runs`, the same prices statements settle at), cut by the run
each interval's price comes from: event ``id`` = the run's id, one interval per interval of
the community's grid whose price is that run's λ*_t (currency/kWh, ``payloadDescriptors``:
``PRICE``, ``KWH``, the community's ISO 4217 currency).  The events of a program never overlap,
and together they are the price curve over every interval some run priced.  A run whose every
interval a later run took over (before the interval began) has no event.

Who sees what is the price curve's rule: the admin every program, an agent its own community's
(403 for another's).  ``docs/openadr.md`` says what of OpenADR 3 is not implemented.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import datetime, timedelta

from sqlalchemy.orm import Session

import service.store.repository as repo
import service.timegrid as timegrid
from microclear_client.models import (
    OpenADREvent,
    OpenADRInterval,
    OpenADRIntervalPeriod,
    OpenADRPayloadDescriptor,
    OpenADRProgram,
    OpenADRValuesMap,
)
from service.domain.auth import Principal, require_member
from service.domain.communities import community_or_404
from service.domain.runs import Period, firm_runs
from service.problems import forbidden, not_found
from service.store.models import Community

#: the specification's largest page (``limit`` ≤ 50)
MAX_LIMIT = 50


def decimal_id(object_id: str) -> int | None:
    """The row an OpenADR object id (programID, eventID, subscriptionID, reportID) names (None: not
    one of ours; our ids are decimal)."""
    return int(object_id) if object_id.isascii() and object_id.isdigit() and len(object_id) <= 18 else None


def _visible(session: Session, p: Principal, program_id: str) -> Community | None:
    """The program's community if the caller may see it (403 for an agent naming another; None
    for the admin naming none of ours)."""
    cid = decimal_id(program_id)
    if p.role != "admin":
        if cid is None or p.community_id != cid:
            raise forbidden(f"this needs the admin token or an agent token of program {program_id}")
        require_member(p, cid)
    return None if cid is None else repo.get_community(session, cid)


def _descriptors(c: Community) -> list[OpenADRPayloadDescriptor]:
    return [OpenADRPayloadDescriptor(currency=c.currency)]


def program(c: Community) -> OpenADRProgram:
    """Community ``c`` as an OpenADR 3 program."""
    resolution = timegrid.format_resolution(timedelta(minutes=c.interval_minutes))
    return OpenADRProgram(
        id=str(c.id),
        created_date_time=c.created_at,
        modification_date_time=c.created_at,
        program_name=c.name[:128],
        program_long_name=f"{c.name}: competitive-equilibrium prices λ*_t, {c.currency}/kWh (microclear)",
        interval_period=OpenADRIntervalPeriod(start=c.start_at, duration=resolution),
        payload_descriptors=_descriptors(c),
    )


def list_programs(session: Session, p: Principal, *, skip: int, limit: int) -> list[OpenADRProgram]:
    """The programs the caller may see, by id: the admin every community, an agent its own."""
    if p.role == "admin":
        return [program(c) for c in repo.list_communities(session, limit=skip + limit)][skip:]
    if p.role != "agent" or p.community_id is None:
        raise forbidden("this needs the admin token or an agent token")
    own = repo.get_community(session, p.community_id)
    return [program(c) for c in ([own] if own is not None else [])][skip : skip + limit]


def get_program(session: Session, p: Principal, program_id: str) -> OpenADRProgram:
    c = _visible(session, p, program_id)
    if c is None:
        raise not_found("program", program_id)
    return program(c)


@dataclass
class _Stretch:
    """A run's share of the price curve: its intervals as (index in its window, start, price)."""

    run_id: int
    created: datetime
    modified: datetime
    points: list[tuple[int, datetime, float]] = field(default_factory=list)


def program_events(
    session: Session, c: Community, *, around: tuple[datetime, datetime] | None = None
) -> list[OpenADREvent]:
    """The PRICE events of community ``c``, by run id: the price curve over the span of its
    succeeded runs, each interval in the event of the run its firm price comes from.

    ``around=(start, end)``: only the events of the runs whose window overlaps [start, end), each
    whole and as the full list has it (the span computed is those runs' windows, which hold every
    interval and every later run their events depend on), so its cost does not grow with history."""
    keep: set[int] | None = None  # the runs whose events are asked for (None: all)
    if around is None:
        span = repo.succeeded_runs_span(session, c.id)
    else:
        near = repo.succeeded_runs_overlapping(session, c.id, start=around[0], end=around[1])
        span = (min(r.window_start for r in near), max(r.window_end for r in near)) if near else None
        keep = {r.id for r in near}
    if span is None:
        return []
    step = timedelta(minutes=c.interval_minutes)
    period = Period(span[0], int((span[1] - span[0]) / step), step)
    firm = firm_runs(session, c.id, period)
    stretches: dict[int, _Stretch] = {}
    for k, f in enumerate(firm):
        if f is None:
            continue
        assert f.run.finished_at is not None
        s = stretches.setdefault(f.run.id, _Stretch(f.run.id, f.run.finished_at, f.run.finished_at))
        s.points.append((f.k, period.at(k), f.price))
    # an event changes when a later run takes over one of its intervals before it begins
    for run in repo.succeeded_runs_overlapping(session, c.id, start=period.first, end=period.at(period.n)):
        own = stretches.get(run.id)
        if own is None or run.finished_at is None:
            continue
        offset = int((run.window_start - period.first) / step)
        for k in range(max(offset, 0), min(offset + run.firm_intervals, period.n)):
            f = firm[k]
            if f is not None and f.run.id != run.id and run.finished_at <= period.at(k) and f.run.finished_at:
                own.modified = max(own.modified, f.run.finished_at)
    resolution = timegrid.format_resolution(step)
    return [
        OpenADREvent(
            id=str(s.run_id),
            created_date_time=s.created,
            modification_date_time=s.modified,
            program_id=str(c.id),
            event_name=f"{c.name[:100]}: prices of run {s.run_id}",
            payload_descriptors=_descriptors(c),
            interval_period=OpenADRIntervalPeriod(start=s.points[0][1], duration=resolution),
            intervals=[
                OpenADRInterval(
                    id=j,
                    interval_period=OpenADRIntervalPeriod(start=start, duration=resolution),
                    payloads=[OpenADRValuesMap(type="PRICE", values=[price])],
                )
                for j, start, price in s.points
            ],
        )
        for s in sorted(stretches.values(), key=lambda s: s.run_id)
        if keep is None or s.run_id in keep  # another run's stretch may lie in the span only in part
    ]


def list_events(session: Session, p: Principal, *, program_id: str | None, skip: int, limit: int) -> list[OpenADREvent]:
    """The PRICE events of ``program_id`` (None: of every program the caller may see), by
    program then run id, ``limit`` of them after ``skip``."""
    if program_id is not None:
        c = _visible(session, p, program_id)
        communities = [] if c is None else [c]
    elif p.role == "admin":
        communities = list(repo.list_communities(session))
    elif p.role == "agent" and p.community_id is not None:
        communities = [community_or_404(session, p.community_id)]
    else:
        raise forbidden("this needs the admin token or an agent token")
    events: list[OpenADREvent] = []
    for c in communities:
        events.extend(program_events(session, c))
        if len(events) >= skip + limit:
            break
    return events[skip : skip + limit]


def get_event(session: Session, p: Principal, event_id: str) -> OpenADREvent:
    """Event ``event_id`` (a run's id) if the caller may see its program; 404 when the run has
    no share of the price curve (failed, unknown, or every interval taken over)."""
    run_id = decimal_id(event_id)
    run = None if run_id is None else repo.get_run(session, run_id)
    if p.role != "admin" and (run is None or run.community_id != p.community_id):
        # an agent learns nothing of other communities' runs
        raise forbidden(f"this needs the admin token or an agent token of event {event_id}'s program")
    if run is not None:
        require_member(p, run.community_id)
        for e in program_events(session, community_or_404(session, run.community_id)):
            if e.id == event_id:
                return e
    raise not_found("event", event_id)


__all__ = [
    "MAX_LIMIT",
    "decimal_id",
    "get_event",
    "get_program",
    "list_events",
    "list_programs",
    "program",
    "program_events",
]
