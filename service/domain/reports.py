"""OpenADR 3 reports: a VEN reports its building's usage, which becomes the building's metered energy.

A report names its program (the building's community), the event it reports on (a run's event of
that program) and resources with intervals; each interval's ``USAGE`` payload is the energy the
resource used in it, kWh. The resources' usage, summed per interval, is uploaded as the building's
metered net energy with the opposite sign (a meter reading > 0 is energy exported to the community,
usage is energy drawn): the same series, the same validation and the same statements' imbalance
lines as ``PUT /communities/{cid}/agents/{aid}/metered`` (:func:`service.domain.uploads.put_metered`).

Intervals resolve as the specification's inheritance says (as ``openadr3`` resolves an event's): a
missing duration is the resource's, a missing start is where the interval before ended (the first:
the resource's start). They must be of one duration, back to back, and alike in every resource.

Who may: a building's own token or its VEN client's access token with ``write_reports``, for its own
community; the admin reads every report but sends none (a report is a building's).
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy.orm import Session

import service.store.repository as repo
import service.timegrid as timegrid
from microclear_client.models import MeteredPut, OpenADRReport, OpenADRReportWrite
from microclear_client.models.openadr import OpenADRReportResource
from service.config import Settings
from service.domain import uploads
from service.domain.auth import Principal
from service.domain.openadr import decimal_id, get_event
from service.problems import ProblemError, forbidden, not_found
from service.store.models import VenReport, utcnow

#: the payload type read, and the units it is read in (the only one, and the default)
USAGE = "USAGE"
UNITS = "KWH"


def _refuse(field: str, detail: str, rule: str) -> ProblemError:
    return ProblemError(422, "validation", f"{field}: {detail}", field=field, rule=rule)


def read(r: VenReport) -> OpenADRReport:
    return OpenADRReport.model_validate(
        {
            "id": str(r.id),
            "createdDateTime": r.created_at,
            "modificationDateTime": r.modified_at,
            "programID": str(r.community_id),
            "eventID": r.event_id,
            "clientName": r.client_name,
            "reportName": r.report_name,
            "payloadDescriptors": r.payload_descriptors,
            "resources": r.resources,
        }
    )


def _duration(text: str, field: str) -> timedelta:
    try:
        return timegrid.parse_duration(text, field=field, at_most=timedelta(days=1))
    except timegrid.GridError as exc:
        raise _refuse(field, str(exc), exc.rule) from None


def _resolved(resource: OpenADRReportResource, k: int) -> tuple[datetime, timedelta, list[float]]:
    """Resource ``k``'s first start, its one interval duration and its USAGE per interval, kWh."""
    where = f"resources[{k}]"
    parent = resource.interval_period
    start: datetime | None = parent.start if parent is not None else None
    duration: timedelta | None = None
    if parent is not None and parent.duration is not None:
        duration = _duration(parent.duration, f"{where}.intervalPeriod.duration")
    first: datetime | None = None
    step: timedelta | None = None
    usage: list[float] = []
    for j, interval in enumerate(resource.intervals):
        at = f"{where}.intervals[{j}]"
        own = interval.interval_period
        d = duration
        if own is not None and own.duration is not None:
            d = _duration(own.duration, f"{at}.intervalPeriod.duration")
        s = own.start if own is not None else start
        if s is None or d is None:
            raise _refuse(f"{at}.intervalPeriod", "no start or duration, here or in the resource's", "interval")
        if step is None:
            first, step = s, d
        elif d != step:
            raise _refuse(f"{at}.intervalPeriod.duration", f"{d} is not the first interval's {step}", "one-duration")
        elif start is not None and s != start:
            raise _refuse(
                f"{at}.intervalPeriod.start",
                f"{s.isoformat()} is not where the interval before ended ({start.isoformat()})",
                "back-to-back",
            )
        values = [p.values for p in interval.payloads if p.type == USAGE]
        if len(values) != 1 or len(values[0]) != 1 or isinstance(values[0][0], bool | str):
            raise _refuse(f"{at}.payloads", f"needs one {USAGE} payload with one number (kWh used)", "usage")
        usage.append(float(values[0][0]))
        start = s + d
    assert first is not None and step is not None
    return first, step, usage


def metered_of(body: OpenADRReportWrite) -> MeteredPut:
    """The report as the building's metered net energy: the resources' USAGE summed per interval,
    negated (a meter reading > 0 is energy exported)."""
    for k, descriptor in enumerate(body.payload_descriptors or []):
        if descriptor.payload_type == USAGE and (descriptor.units or UNITS).upper() != UNITS:
            where = f"payloadDescriptors[{k}].units"
            raise _refuse(where, f"{descriptor.units!r}: this VTN reads {USAGE} in {UNITS}", "units")
    series = [_resolved(r, k) for k, r in enumerate(body.resources)]
    start, step, total = series[0]
    for k, (s, d, usage) in enumerate(series[1:], start=1):
        if (s, d, len(usage)) != (start, step, len(total)):
            raise _refuse(f"resources[{k}]", "covers other intervals than resources[0]: report them alike", "alike")
        total = [a + b for a, b in zip(total, usage, strict=True)]
    return MeteredPut(
        start=start, resolution=timegrid.format_duration(step), values=[0.0 - u for u in total], unit="kWh"
    )


_VALUES_FIELD = re.compile(r"^values\[(\d+)\]")


def _as_report_field(exc: ProblemError) -> ProblemError:
    """A refusal of the metered upload, naming the report's field (``values[k]`` is interval k)."""
    field = exc.extra.get("field")
    if isinstance(field, str):
        m = _VALUES_FIELD.match(field)
        if m:
            exc.extra["field"] = f"resources[*].intervals[{m.group(1)}]"
        exc.detail = f"{exc.extra['field']}: as the building's metered energy, {exc.detail}"
    return exc


def _reporter(session: Session, p: Principal, body: OpenADRReportWrite) -> tuple[int, int]:
    """The community and agent of a report's sender: a building of the program it names, and the
    event it names is one of that program's (404 otherwise)."""
    if p.role != "agent" or p.agent_id is None or p.community_id is None:
        raise forbidden("a report is a building's: send it with its agent token or its VEN client's access token")
    if decimal_id(body.program_id) != p.community_id:
        raise forbidden(f"an agent reports to its own community's program only, not {body.program_id[:128]!r}")
    try:
        event = get_event(session, p, body.event_id)
    except ProblemError as exc:
        if exc.status in (403, 404):
            raise not_found("event", body.event_id) from None
        raise
    if event.program_id != body.program_id:
        raise not_found("event", body.event_id)
    return p.community_id, p.agent_id


def _upload(
    session: Session, p: Principal, cid: int, aid: int, body: OpenADRReportWrite, limits: Settings | None
) -> None:
    try:
        uploads.put_metered(session, p, cid, aid, metered_of(body), limits=limits)
    except ProblemError as exc:
        raise _as_report_field(exc) from None


def _stored(body: OpenADRReportWrite) -> tuple[list[Any] | None, list[Any]]:
    descriptors = (
        None if body.payload_descriptors is None else [d.model_dump(mode="json") for d in body.payload_descriptors]
    )
    return descriptors, [r.model_dump(mode="json") for r in body.resources]


def create_report(
    session: Session, p: Principal, body: OpenADRReportWrite, *, limits: Settings | None = None
) -> OpenADRReport:
    cid, aid = _reporter(session, p, body)
    _upload(session, p, cid, aid, body, limits)
    descriptors, resources = _stored(body)
    now = utcnow()
    report = VenReport(
        community_id=cid,
        agent_id=aid,
        event_id=body.event_id,
        client_name=body.client_name,
        report_name=body.report_name,
        payload_descriptors=descriptors,
        resources=resources,
        created_at=now,
        modified_at=now,
    )
    return read(repo.add_report(session, report))


def _visible(session: Session, p: Principal, report_id: str) -> VenReport:
    rid = decimal_id(report_id)
    report = None if rid is None else repo.get_report(session, rid)
    if p.role != "admin" and (report is None or report.agent_id != p.agent_id):
        raise forbidden(f"this needs the admin token or the token of report {report_id[:128]}'s building")
    if report is None:
        raise not_found("report", report_id)
    return report


def get_report(session: Session, p: Principal, report_id: str) -> OpenADRReport:
    return read(_visible(session, p, report_id))


def replace_report(
    session: Session, p: Principal, report_id: str, body: OpenADRReportWrite, *, limits: Settings | None = None
) -> OpenADRReport:
    """``PUT``: a corrected report; its usage is uploaded again (for each interval the latest upload wins)."""
    report = _visible(session, p, report_id)
    if body.id is not None and body.id != report_id:
        raise _refuse("id", f"{body.id[:128]!r} is not the path's {report_id!r}", "path")
    cid, aid = _reporter(session, p, body)
    _upload(session, p, cid, aid, body, limits)
    report.payload_descriptors, report.resources = _stored(body)
    report.event_id, report.client_name, report.report_name = body.event_id, body.client_name, body.report_name
    report.modified_at = utcnow()
    session.flush()
    return read(report)


def list_reports(
    session: Session,
    p: Principal,
    *,
    program_id: str | None,
    event_id: str | None,
    client_name: str | None,
    skip: int,
    limit: int,
) -> list[OpenADRReport]:
    """The caller's reports (the admin: every one), by id, filtered as the specification's query says."""
    if p.role not in ("admin", "agent"):
        raise forbidden("this needs the admin token, an agent token or its VEN client's access token")
    cid = None
    if program_id is not None:
        cid = decimal_id(program_id)
        if cid is None:
            return []
    found: Sequence[VenReport] = repo.list_reports(
        session,
        community_id=cid,
        agent_id=None if p.role == "admin" else p.agent_id,
        event_id=event_id,
        client_name=client_name,
    )
    return [read(r) for r in found][skip : skip + limit]


__all__ = ["USAGE", "create_report", "get_report", "list_reports", "metered_of", "read", "replace_report"]
