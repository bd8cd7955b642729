"""The OpenADR 3 VTN subset, read-only, under :data:`BASE` (the specification's ``/programs`` and
``/events``): each community a program, its price curve PRICE events (``docs/openadr.md``).

The bearer token is the service's own (admin, or an agent's: it sees its community only).
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, Query

import service.domain.openadr as openadr
from service.schemas import OpenADREvent, OpenADRProgram
from service.web.deps import CallerDep
from service.web.errors import PROBLEM

#: the VTN's base URL on this service (the specification's servers are ``…/openadr3/3.0.1``)
BASE = "/openadr3/3.0.1"

router = APIRouter(prefix=BASE, tags=["openadr3"])

Skip = Annotated[int, Query(ge=0, description="records to skip (pagination)")]
Limit = Annotated[
    int, Query(ge=0, le=openadr.MAX_LIMIT, description=f"at most this many records (≤ {openadr.MAX_LIMIT})")
]
ProgramID = Annotated[
    str | None,
    Query(alias="programID", max_length=128, description="only this program's events (a community's id)"),
]


@router.get(
    "/programs",
    summary="OpenADR 3: the communities as programs (admin: all; an agent: its own)",
    response_model_exclude_none=True,
    responses={422: PROBLEM},
)
async def search_all_programs(
    caller: CallerDep, skip: Skip = 0, limit: Limit = openadr.MAX_LIMIT
) -> list[OpenADRProgram]:
    return await caller.read(lambda s, p: openadr.list_programs(s, p, skip=skip, limit=limit))


@router.get(
    "/programs/{programID}",
    summary="OpenADR 3: one community as a program",
    response_model_exclude_none=True,
    responses={404: PROBLEM},
)
async def search_program_by_program_id(
    program_id: Annotated[str, Path(alias="programID", max_length=128)], caller: CallerDep
) -> OpenADRProgram:
    return await caller.read(lambda s, p: openadr.get_program(s, p, program_id))


@router.get(
    "/events",
    summary="OpenADR 3: the cleared prices as PRICE events, one per run's share of the price curve",
    response_model_exclude_none=True,
    responses={422: PROBLEM},
)
async def search_all_events(
    caller: CallerDep, program_id: ProgramID = None, skip: Skip = 0, limit: Limit = openadr.MAX_LIMIT
) -> list[OpenADREvent]:
    """The events of ``programID`` (or of every program the caller may see), by program and run;
    their intervals are the firm prices of ``GET /communities/{id}/prices``."""
    return await caller.read(lambda s, p: openadr.list_events(s, p, program_id=program_id, skip=skip, limit=limit))


@router.get(
    "/events/{eventID}",
    summary="OpenADR 3: one PRICE event (a run's share of its community's price curve)",
    response_model_exclude_none=True,
    responses={404: PROBLEM},
)
async def search_events_by_id(
    event_id: Annotated[str, Path(alias="eventID", max_length=128)], caller: CallerDep
) -> OpenADREvent:
    return await caller.read(lambda s, p: openadr.get_event(s, p, event_id))
