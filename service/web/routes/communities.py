"""Communities, their agents (buildings) and the agents' PV forecasts.

Creating a community and registering an agent are rate-limited; agent registration and
forecast uploads are idempotent (declared on :data:`idempotent`, whose routes are
:class:`~service.web.idempotency.IdempotentRoute`).
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Query, Response

import service.domain.communities as registry
import service.domain.runs as runs
from service.schemas import (
    AgentCreate,
    AgentCreated,
    AgentRead,
    AgentUpdate,
    CommunityCreate,
    CommunityCreated,
    CommunityRead,
    ForecastPut,
    ForecastRead,
    RunRead,
)
from service.web.deps import CallerDep
from service.web.idempotency import IdempotentRoute
from service.web.ratelimit import RATE_LIMITED

router = APIRouter(prefix="/communities", tags=["communities"])
#: routes on which a repeated Idempotency-Key gets the first answer (included in :data:`router`)
idempotent = APIRouter(route_class=IdempotentRoute)


@router.post("", status_code=201, summary="Create a community (admin)", dependencies=[RATE_LIMITED])
async def create_community(body: CommunityCreate, caller: CallerDep) -> CommunityCreated:
    limits = caller.runtime.settings
    return await caller.write(lambda s, p: registry.create_community(s, p, body, limits=limits))


@router.get("", summary="List communities (admin)")
async def list_communities(caller: CallerDep) -> list[CommunityRead]:
    return await caller.read(registry.list_communities)


@router.get("/{community_id}", summary="A community (admin or its agents)")
async def get_community(community_id: int, caller: CallerDep) -> CommunityRead:
    return await caller.read(lambda s, p: registry.get_community(s, p, community_id))


@idempotent.post(
    "/{community_id}/agents",
    status_code=201,
    summary="Register an agent (enrollment key or admin)",
    dependencies=[RATE_LIMITED],
)
async def register_agent(community_id: int, body: AgentCreate, caller: CallerDep) -> AgentCreated:
    limits = caller.runtime.settings
    return await caller.write(lambda s, p: registry.register_agent(s, p, community_id, body, limits=limits))


@router.get("/{community_id}/agents", summary="List agents (admin)")
async def list_agents(community_id: int, caller: CallerDep) -> list[AgentRead]:
    return await caller.read(lambda s, p: registry.list_agents(s, p, community_id))


@router.get("/{community_id}/agents/{agent_id}", summary="An agent (itself or admin)")
async def get_agent(community_id: int, agent_id: int, caller: CallerDep) -> AgentRead:
    return await caller.read(lambda s, p: registry.get_agent(s, p, community_id, agent_id))


@router.patch("/{community_id}/agents/{agent_id}", summary="Update an agent; q above the cap is rejected")
async def update_agent(community_id: int, agent_id: int, body: AgentUpdate, caller: CallerDep) -> AgentRead:
    limits = caller.runtime.settings
    return await caller.write(lambda s, p: registry.update_agent(s, p, community_id, agent_id, body, limits=limits))


@router.delete("/{community_id}/agents/{agent_id}", status_code=204, summary="Remove an agent (itself or admin)")
async def delete_agent(community_id: int, agent_id: int, caller: CallerDep) -> Response:
    await caller.write(lambda s, p: registry.delete_agent(s, p, community_id, agent_id))
    return Response(status_code=204)


@idempotent.put("/{community_id}/agents/{agent_id}/forecast", summary="Put a new forecast version")
async def put_forecast(community_id: int, agent_id: int, body: ForecastPut, caller: CallerDep) -> ForecastRead:
    return await caller.write(lambda s, p: registry.put_forecast(s, p, community_id, agent_id, body))


@router.get("/{community_id}/agents/{agent_id}/forecast", summary="The latest forecast")
async def get_forecast(community_id: int, agent_id: int, caller: CallerDep) -> ForecastRead:
    return await caller.read(lambda s, p: registry.get_forecast(s, p, community_id, agent_id))


@router.get("/{community_id}/agents/{agent_id}/forecasts", summary="Every forecast version")
async def list_forecasts(community_id: int, agent_id: int, caller: CallerDep) -> list[ForecastRead]:
    return await caller.read(lambda s, p: registry.list_forecasts(s, p, community_id, agent_id))


RUNS_PAGE = 50
RUNS_PAGE_MAX = 500


@router.get(
    "/{community_id}/clearings",
    summary="The community's clearing runs, newest first, a page at a time",
    responses={200: {"description": 'a page of runs; `Link: <…>; rel="next"` when older runs remain'}},
)
async def list_clearings(
    community_id: int,
    caller: CallerDep,
    response: Response,
    limit: Annotated[int, Query(ge=1, le=RUNS_PAGE_MAX, description="runs per page", examples=[20])] = RUNS_PAGE,
    before: Annotated[
        int | None, Query(ge=1, description="only runs with an id below this (the next page's cursor)", examples=[120])
    ] = None,
) -> list[RunRead]:
    """The runs, newest first; follow the ``Link`` header (``rel="next"``) for older ones."""
    # one run more than asked for says whether an older page exists
    page = await caller.read(lambda s, p: runs.list_runs(s, p, community_id, limit=limit + 1, before=before))
    if len(page) > limit:
        page = page[:limit]
        nxt = f"/communities/{community_id}/clearings?limit={limit}&before={page[-1].id}"
        response.headers["Link"] = f'<{nxt}>; rel="next"'
    return page


router.include_router(idempotent)
