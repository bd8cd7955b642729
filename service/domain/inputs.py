"""Rows → bridge values: a community's current inputs and shaping cap as frozen models.

The only place that reads ORM rows into :mod:`service.bridge` models; both job kinds
freeze their inputs here at submission, so a worker never reads half-changed rows.
"""

from __future__ import annotations

from datetime import datetime

from sqlalchemy.orm import Session

import service.store.repository as repo
from service.bridge import AgentInput, CommunityInput, ForecastUsed, JobInputs, ShapingCap, Tracking
from service.enums import ShapingMethod
from service.store.models import Agent, Community, Forecast


def iso_utc(dt: datetime) -> str:
    """An aware datetime as ISO 8601 with ``Z``."""
    return dt.isoformat().replace("+00:00", "Z")


def agent_input(agent: Agent, forecast: Forecast | None) -> AgentInput:
    record = agent.building
    return AgentInput(
        id=agent.id,
        name=agent.name,
        A=agent.a_matrix,
        B=agent.b_matrix,
        H=agent.h_matrix,
        R=agent.r_matrix,
        x0=agent.x0,
        q=agent.q,
        Q=agent.q_matrix,
        forecast=None
        if forecast is None
        else ForecastUsed(
            id=forecast.id,
            version=forecast.version,
            supply_kwh=forecast.supply_kwh,
            created_at=iso_utc(forecast.created_at),
        ),
        building=None if record is None else record["building"],
        tracking=None if record is None else Tracking(x_ref=record["x_ref"], offset=record["offset"]),
    )


def freeze_inputs(session: Session, community: Community) -> JobInputs:
    """The community's current inputs: its grid and λ†, every agent with its latest forecast."""
    forecasts = repo.latest_forecasts(session, community.id)
    return JobInputs(
        community=CommunityInput(
            id=community.id,
            name=community.name,
            horizon=community.horizon,
            price_threshold=community.price_threshold,
            interval_minutes=community.interval_minutes,
            start=iso_utc(community.start_at),
        ),
        agents=[agent_input(a, forecasts.get(a.id)) for a in repo.list_agents(session, community.id)],
    )


def shaping_cap(community: Community) -> ShapingCap | None:
    """The community's shaping cap δ_max in force, if the admin computed one."""
    if community.cap_delta_max is None or community.cap_method is None or community.cap_fingerprint is None:
        return None
    return ShapingCap(
        delta_max=community.cap_delta_max,
        method=ShapingMethod(community.cap_method),
        fingerprint=community.cap_fingerprint,
    )


def cap_is_stale(session: Session, community: Community) -> bool:
    """The inputs δ_max was computed from have changed since (it is recomputed before the next clearing)."""
    return community.cap_fingerprint != freeze_inputs(session, community).fingerprint()


__all__ = ["agent_input", "cap_is_stale", "freeze_inputs", "iso_utc", "shaping_cap"]
