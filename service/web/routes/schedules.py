"""Schedules of a community: day-ahead or rolling clearings the worker fires itself (admin)."""

from __future__ import annotations

from fastapi import APIRouter, Response

import service.domain.schedules as schedules
from microclear_client.models import ScheduleCreate, ScheduleRead, ScheduleSlotRead, ScheduleUpdate
from service.web.deps import CallerDep
from service.web.ratelimit import RATE_LIMITED

router = APIRouter(prefix="/communities/{community_id}/schedules", tags=["schedules"])


@router.post("", status_code=201, summary="Add a day-ahead or rolling schedule (admin)", dependencies=[RATE_LIMITED])
async def create_schedule(community_id: int, body: ScheduleCreate, caller: CallerDep) -> ScheduleRead:
    limit = caller.runtime.settings.max_horizon
    return await caller.write(lambda s, p: schedules.create_schedule(s, p, community_id, body, max_intervals=limit))


@router.get("", summary="The community's schedules (admin)")
async def list_schedules(community_id: int, caller: CallerDep) -> list[ScheduleRead]:
    return await caller.read(lambda s, p: schedules.list_schedules(s, p, community_id))


@router.patch("/{schedule_id}", summary="Pause or resume a schedule (admin)")
async def update_schedule(community_id: int, schedule_id: int, body: ScheduleUpdate, caller: CallerDep) -> ScheduleRead:
    return await caller.write(lambda s, p: schedules.update_schedule(s, p, community_id, schedule_id, body))


@router.delete("/{schedule_id}", status_code=204, summary="Delete a schedule (admin)")
async def delete_schedule(community_id: int, schedule_id: int, caller: CallerDep) -> Response:
    await caller.write(lambda s, p: schedules.delete_schedule(s, p, community_id, schedule_id))
    return Response(status_code=204)


@router.get("/{schedule_id}/slots", summary="What the schedule did with each window: fired, late, skipped, failed")
async def list_slots(community_id: int, schedule_id: int, caller: CallerDep) -> list[ScheduleSlotRead]:
    return await caller.read(lambda s, p: schedules.list_slots(s, p, community_id, schedule_id))
