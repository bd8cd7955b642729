"""Communities, their agents (buildings) and the agents' PV forecasts."""

from __future__ import annotations

from fastapi import APIRouter, Response

from .. import jobs, registry
from ..schemas import (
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
from .deps import PrincipalDep, RuntimeDep, SessionDep

router = APIRouter(prefix="/communities", tags=["communities"])


@router.post("", status_code=201, summary="Create a community (admin)")
def create_community(
    body: CommunityCreate, session: SessionDep, p: PrincipalDep, runtime: RuntimeDep
) -> CommunityCreated:
    return registry.create_community(session, p, body, limits=runtime.settings)


@router.get("", summary="List communities (admin)")
def list_communities(session: SessionDep, p: PrincipalDep) -> list[CommunityRead]:
    return registry.list_communities(session, p)


@router.get("/{community_id}", summary="A community (admin or its agents)")
def get_community(community_id: int, session: SessionDep, p: PrincipalDep) -> CommunityRead:
    return registry.get_community(session, p, community_id)


@router.post("/{community_id}/agents", status_code=201, summary="Register an agent (enrollment key or admin)")
def register_agent(
    community_id: int, body: AgentCreate, session: SessionDep, p: PrincipalDep, runtime: RuntimeDep
) -> AgentCreated:
    return registry.register_agent(session, p, community_id, body, limits=runtime.settings)


@router.get("/{community_id}/agents", summary="List agents (admin)")
def list_agents(community_id: int, session: SessionDep, p: PrincipalDep) -> list[AgentRead]:
    return registry.list_agents(session, p, community_id)


@router.get("/{community_id}/agents/{agent_id}", summary="An agent (itself or admin)")
def get_agent(community_id: int, agent_id: int, session: SessionDep, p: PrincipalDep) -> AgentRead:
    return registry.get_agent(session, p, community_id, agent_id)


@router.patch("/{community_id}/agents/{agent_id}", summary="Update an agent; q above the cap is rejected")
def update_agent(
    community_id: int, agent_id: int, body: AgentUpdate, session: SessionDep, p: PrincipalDep, runtime: RuntimeDep
) -> AgentRead:
    return registry.update_agent(session, p, community_id, agent_id, body, limits=runtime.settings)


@router.delete("/{community_id}/agents/{agent_id}", status_code=204, summary="Remove an agent (itself or admin)")
def delete_agent(community_id: int, agent_id: int, session: SessionDep, p: PrincipalDep) -> Response:
    registry.delete_agent(session, p, community_id, agent_id)
    return Response(status_code=204)


@router.put("/{community_id}/agents/{agent_id}/forecast", summary="Put a new forecast version")
def put_forecast(
    community_id: int, agent_id: int, body: ForecastPut, session: SessionDep, p: PrincipalDep
) -> ForecastRead:
    return registry.put_forecast(session, p, community_id, agent_id, body)


@router.get("/{community_id}/agents/{agent_id}/forecast", summary="The latest forecast")
def get_forecast(community_id: int, agent_id: int, session: SessionDep, p: PrincipalDep) -> ForecastRead:
    return registry.get_forecast(session, p, community_id, agent_id)


@router.get("/{community_id}/agents/{agent_id}/forecasts", summary="Every forecast version")
def list_forecasts(community_id: int, agent_id: int, session: SessionDep, p: PrincipalDep) -> list[ForecastRead]:
    return registry.list_forecasts(session, p, community_id, agent_id)


@router.get("/{community_id}/clearings", summary="The community's clearing runs")
def list_clearings(community_id: int, session: SessionDep, p: PrincipalDep) -> list[RunRead]:
    return jobs.list_runs(session, p, community_id)
