"""Bearer tokens: who is calling (admin, an agent, or a community's enrollment key).

Tokens are ``secrets.token_urlsafe(32)``, stored only as SHA-256 hex digests and compared
with :func:`hmac.compare_digest`.  Never log a token.

Authorization order: no token, or one that is unknown (never issued, rotated or of a removed
agent) → 401 with ``WWW-Authenticate: Bearer``; a valid token of the wrong role or community
→ 403 (checked against the ids in the path before looking them up, so a non-admin learns
nothing about other communities); then unknown ids → 404.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets

from sqlalchemy.orm import Session

import service.clock as clock
import service.store.repository as repo
from service.domain.principal import Principal, can_see_agent, can_see_solved
from service.problems import ProblemError, forbidden
from service.store.models import Agent, VenAccessToken

#: ``authenticate(..., scope=ANY_SCOPE)``: whoever a token names, an OpenADR 3 access token included
ANY_SCOPE = ""


def new_token() -> str:
    return secrets.token_urlsafe(32)


def hash_token(token: str) -> str:
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


def authenticate(session: Session, token: str | None, admin_token: str, *, scope: str | None = None) -> Principal:
    """The principal of a bearer token, or a 401/403 problem.

    ``scope``: the route is an OpenADR 3 route that an access token of the token endpoint
    (:mod:`service.domain.oauth`) may call with that scope granted; None: a route of the service's
    own, which such a token may not call (403)."""
    if not token:
        raise ProblemError(401, "unauthorized", "send `Authorization: Bearer <token>`")
    if hmac.compare_digest(token.encode("utf-8"), admin_token.encode("utf-8")):
        return Principal("admin")
    digest = hash_token(token)
    agent = repo.agent_by_token_hash(session, digest)
    if agent is not None and hmac.compare_digest(agent.token_hash, digest):
        return Principal("agent", community_id=agent.community_id, agent_id=agent.id, agent_created_at=agent.created_at)
    community = repo.community_by_enrollment_hash(session, digest)
    if community is not None and hmac.compare_digest(community.enrollment_key_hash, digest):
        return Principal("enrollment", community_id=community.id)
    issued = repo.ven_access_token_by_hash(session, digest)
    if issued is not None and hmac.compare_digest(issued[0].token_hash, digest):
        return _ven_principal(*issued, scope)
    raise ProblemError(
        401,
        "unauthorized",
        "the bearer token is not valid: unknown, rotated, or of a removed agent (tokens are stored hashed and "
        "shown once; the admin can issue a new one)",
    )


def _ven_principal(issued: VenAccessToken, agent: Agent, scope: str | None) -> Principal:
    """The agent an OpenADR 3 access token was issued to, if it is still valid for ``scope``."""
    if issued.expires_at <= clock.now():
        raise ProblemError(
            401,
            "unauthorized",
            f"the access token expired at {issued.expires_at.isoformat()}: fetch a new one from the token "
            "endpoint (POST /openadr3/3.0.1/auth/token)",
        )
    granted = frozenset(issued.scope.split())
    if scope is None:
        raise forbidden(
            "an access token of the OpenADR 3 token endpoint is valid on the OpenADR 3 routes only "
            "(/openadr3/3.0.1/…): call this route with the agent's own bearer token"
        )
    if scope != ANY_SCOPE and scope not in granted:
        raise forbidden(f"this OpenADR 3 route needs scope `{scope}`; the token was granted `{issued.scope}`")
    return Principal(
        "agent",
        community_id=agent.community_id,
        agent_id=agent.id,
        agent_created_at=agent.created_at,
        scopes=granted,
    )


def require_admin(p: Principal) -> None:
    if p.role != "admin":
        raise forbidden("this needs the admin token")


def require_member(p: Principal, community_id: int) -> None:
    """Admin, or an agent of this community."""
    if p.role == "admin":
        return
    if p.role == "agent" and p.community_id == community_id:
        return
    raise forbidden(f"this needs the admin token or an agent token of community {community_id}")


def require_enroller(p: Principal, community_id: int) -> None:
    """Admin, or this community's enrollment key."""
    if p.role == "admin":
        return
    if p.role == "enrollment" and p.community_id == community_id:
        return
    raise forbidden(f"this needs the admin token or the enrollment key of community {community_id}")


def require_self(p: Principal, community_id: int, agent_id: int) -> None:
    """Admin, or the agent itself."""
    if p.role == "admin":
        return
    if p.role == "agent" and p.community_id == community_id and p.agent_id == agent_id:
        return
    raise forbidden(f"this needs the admin token or agent {agent_id}'s own token")


__all__ = [
    "ANY_SCOPE",
    "Principal",
    "ProblemError",
    "authenticate",
    "can_see_agent",
    "can_see_solved",
    "hash_token",
    "new_token",
    "require_admin",
    "require_enroller",
    "require_member",
    "require_self",
]
