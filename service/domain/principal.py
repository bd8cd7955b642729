"""The caller as plain values (:class:`Principal`) and what it may see of a run: no session,
no ORM, so the solve process can build a run's summary (:mod:`service.domain.runread`)."""

from __future__ import annotations

from dataclasses import dataclass
from datetime import datetime
from typing import Literal

Role = Literal["admin", "agent", "enrollment"]


@dataclass(frozen=True)
class Principal:
    """The caller, as plain values: ``role`` and the community / agent the token belongs to."""

    role: Role
    community_id: int | None = None
    agent_id: int | None = None
    #: when the caller's agent registered: a run made before then solved another agent, whatever its id
    agent_created_at: datetime | None = None
    #: an OpenADR 3 access token's granted scopes (``service.domain.oauth``); None: the service's own token
    scopes: frozenset[str] | None = None

    @property
    def label(self) -> str:
        return "admin" if self.role == "admin" else f"{self.role}:{self.agent_id or self.community_id}"


def can_see_agent(p: Principal, agent_id: int) -> bool:
    return p.role == "admin" or (p.role == "agent" and p.agent_id == agent_id)


def can_see_solved(p: Principal, agent_id: int, solved_at: datetime) -> bool:
    """Whether the caller may see agent ``agent_id``'s part of a run created at ``solved_at``: the
    admin always; an agent its own only, and only if it existed then.  Ids are never reused
    (migration 0009), but a run older than the caller's registration cannot have solved the
    caller, so the number alone never decides (issue 14, finding 11)."""
    if p.role == "admin":
        return True
    return can_see_agent(p, agent_id) and (p.agent_created_at is None or p.agent_created_at <= solved_at)


__all__ = ["Principal", "Role", "can_see_agent", "can_see_solved"]
