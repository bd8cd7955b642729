"""A community's alerts: prices above λ† with their cause, stale states, failed runs and slots (admin)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query
from pydantic import AwareDatetime

import service.domain.alerts as alerts
from microclear_client.models import AlertKind, AlertRead
from service.store.repository import AlertQuery
from service.web.deps import CallerDep

router = APIRouter(prefix="/communities/{community_id}/alerts", tags=["alerts"])


@router.get("", summary="The community's alerts, newest first, by kind, time and acknowledgement (admin)")
async def list_alerts(
    community_id: int,
    caller: CallerDep,
    kind: Annotated[list[AlertKind] | None, Query(description="only these kinds (repeatable)")] = None,
    since: Annotated[AwareDatetime | None, Query(description="at or after, ISO 8601 with offset")] = None,
    until: Annotated[AwareDatetime | None, Query(description="before, ISO 8601 with offset")] = None,
    acknowledged: Annotated[bool | None, Query(description="only acknowledged (true) or open (false) ones")] = None,
    limit: Annotated[int, Query(ge=1, le=1000, description="at most this many")] = 100,
    before: Annotated[int | None, Query(ge=1, description="ids below this one (the next page)")] = None,
) -> list[AlertRead]:
    query = AlertQuery(
        kinds=None if kind is None else tuple(kind),
        since=since,
        until=until,
        acknowledged=acknowledged,
        limit=limit,
        before=before,
    )
    return await caller.read(lambda s, p: alerts.list_alerts(s, p, community_id, query))


@router.post("/{alert_id}/acknowledge", summary="Acknowledge an alert (admin); again keeps the first")
async def acknowledge_alert(community_id: int, alert_id: int, caller: CallerDep) -> AlertRead:
    return await caller.write(lambda s, p: alerts.acknowledge(s, p, community_id, alert_id))
