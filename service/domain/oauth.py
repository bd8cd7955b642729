"""OAuth 2.0 client credentials for OpenADR 3 VENs (RFC 6749 §4.4; OpenADR 3.0.1 ``/auth/token``).

A building's energy-management system that speaks OpenADR 3 is a VEN. The admin or the agent
itself issues the agent a VEN client (a public ``client_id`` and a secret, shown once, stored
only as its SHA-256); the VEN exchanges them at the token endpoint for a bearer token that is
valid for ``MICROCLEAR_VEN_TOKEN_SECONDS`` on the OpenADR 3 routes only, with the agent's view
(its own community's program and events). Tokens are stored hashed with their scope and expiry.

The token endpoint answers as RFC 6749 §5.1 / §5.2 say (``application/json``: ``access_token``,
``token_type``, ``expires_in``, ``scope``; or ``error`` and ``error_description``), since OAuth
clients read exactly those members; each error also carries the RFC 9457 members.
"""

from __future__ import annotations

import base64
import binascii
import hmac
import secrets
from dataclasses import dataclass
from datetime import datetime, timedelta
from urllib.parse import parse_qsl, unquote_plus

from sqlalchemy.orm import Session

import service.store.repository as repo
from microclear_client.models import OAuthToken, VenClientIssued
from service.domain.agents import agent_or_404
from service.domain.auth import Principal, hash_token, new_token, require_self
from service.problems import PROBLEM_BASE, ProblemError
from service.store.db import SessionFactory, unit_of_work
from service.store.models import utcnow

#: the scopes this VTN grants (OpenADR 3.0.1's ``read_all``: read programs, events and one's own
#: subscriptions and reports; ``write_subscriptions``, ``write_reports``: create and replace them). A
#: token request without ``scope`` is granted all of its client's (RFC 6749 §3.3 lets the server choose)
OFFERED_SCOPES = frozenset({"read_all", "write_reports", "write_subscriptions"})
#: the scopes of the specification this VTN does not grant yet, and why (an ``invalid_scope`` names them)
NOT_OFFERED = {
    "write_vens": "VEN objects are not implemented (a building registers as an agent)",
    "write_programs": "programs are the communities (POST /communities)",
    "write_events": "events are the cleared prices (POST /clear)",
}
#: a token request body is a short form; anything longer is refused before it is parsed
MAX_FORM_BYTES = 4096


class OAuthError(Exception):
    """A refused token request: RFC 6749 §5.2's ``error`` code, a description, the HTTP status."""

    def __init__(self, status: int, error: str, description: str, *, basic: bool = False) -> None:
        super().__init__(description)
        self.status = status
        self.error = error
        self.description = description
        #: the client authenticated with HTTP Basic: a 401 carries ``WWW-Authenticate: Basic``
        self.basic = basic

    def body(self) -> dict[str, object]:
        """RFC 6749 §5.2's members, and RFC 9457's for clients that read problems."""
        return {
            "error": self.error,
            "error_description": self.description,
            "type": f"{PROBLEM_BASE}oauth-{self.error.replace('_', '-')}",
            "title": self.error.replace("_", " "),
            "status": self.status,
            "detail": self.description,
        }


@dataclass(frozen=True)
class TokenRequest:
    """The members of a client-credentials token request, and how the client authenticated."""

    grant_type: str | None
    client_id: str | None
    client_secret: str | None
    scope: str | None
    basic: bool


def token_request(content_type: str | None, body: bytes, authorization: str | None) -> TokenRequest:
    """The request of RFC 6749 §4.4.2 from its form body and, when present, its HTTP Basic
    credentials (§2.3.1: ``client_id`` and ``client_secret`` form-urlencoded, then Basic)."""
    media = (content_type or "").split(";", 1)[0].strip().lower()
    if media != "application/x-www-form-urlencoded":
        raise OAuthError(
            400,
            "invalid_request",
            f"the token request must be `application/x-www-form-urlencoded` (RFC 6749 §4.4.2), not "
            f"`{media or 'no Content-Type'}`",
        )
    if len(body) > MAX_FORM_BYTES:
        raise OAuthError(400, "invalid_request", f"the token request is over {MAX_FORM_BYTES} bytes")
    try:
        pairs = parse_qsl(body.decode("utf-8"), keep_blank_values=True, strict_parsing=bool(body), max_num_fields=20)
    except (UnicodeDecodeError, ValueError) as exc:
        raise OAuthError(400, "invalid_request", f"the form body cannot be read: {exc}") from None
    form: dict[str, str] = {}
    for name, value in pairs:
        if name in form:  # RFC 6749 §3.2: parameters MUST NOT be included more than once
            raise OAuthError(400, "invalid_request", f"`{name}` is given more than once")
        form[name] = value
    basic_id = basic_secret = None
    scheme, _, credentials = (authorization or "").strip().partition(" ")
    basic = scheme.lower() == "basic"
    if basic:
        try:
            decoded = base64.b64decode(credentials.strip(), validate=True).decode("utf-8")
        except (binascii.Error, UnicodeDecodeError):
            raise OAuthError(
                401, "invalid_client", "the Basic credentials are not base64 of `id:secret`", basic=True
            ) from None
        raw_id, colon, raw_secret = decoded.partition(":")
        if not colon:
            raise OAuthError(
                401, "invalid_client", "the Basic credentials have no `:` between id and secret", basic=True
            )
        basic_id, basic_secret = unquote_plus(raw_id), unquote_plus(raw_secret)
        if "client_secret" in form:  # §2.3: MUST NOT use more than one authentication method
            raise OAuthError(
                400, "invalid_request", "the client authenticated twice: HTTP Basic and `client_secret` in the body"
            )
        if "client_id" in form and form["client_id"] != basic_id:
            raise OAuthError(400, "invalid_request", "`client_id` in the body is not the Basic credentials' id")
    return TokenRequest(
        grant_type=form.get("grant_type"),
        client_id=basic_id if basic else form.get("client_id"),
        client_secret=basic_secret if basic else form.get("client_secret"),
        scope=form.get("scope"),
        basic=basic,
    )


def grant(session: Session, request: TokenRequest, *, now: datetime, lifetime_seconds: int) -> OAuthToken:
    """A bearer token for a VEN client's credentials (RFC 6749 §4.4.3), or the :class:`OAuthError`
    of §5.2: ``unsupported_grant_type``, ``invalid_client`` (unknown id or wrong secret: the same
    answer), ``invalid_scope``."""
    if not request.grant_type:
        raise OAuthError(400, "invalid_request", "`grant_type` is missing (send `grant_type=client_credentials`)")
    if request.grant_type != "client_credentials":
        raise OAuthError(
            400,
            "unsupported_grant_type",
            f"`grant_type` {request.grant_type[:64]!r} is not supported: this VTN issues tokens for "
            "`client_credentials` only",
        )
    if not request.client_id or request.client_secret is None:
        raise OAuthError(
            401,
            "invalid_client",
            "send the VEN client's `client_id` and `client_secret` (HTTP Basic, or both in the form body)",
            basic=request.basic,
        )
    client = repo.ven_client_by_client_id(session, request.client_id[:64])
    secret_hash = hash_token(request.client_secret)
    # compare a digest even for an unknown id, so the answer's time does not tell which ids exist
    known = hmac.compare_digest(client.secret_hash if client is not None else "0" * 64, secret_hash)
    if client is None or not known:
        raise OAuthError(
            401,
            "invalid_client",
            "unknown client or wrong secret (secrets are stored hashed and shown once: issue a new one with "
            "POST /communities/{cid}/agents/{aid}/ven-client)",
            basic=request.basic,
        )
    granted = _scope(request.scope, client.scope)
    token = new_token()
    expires_at = now + timedelta(seconds=lifetime_seconds)
    repo.add_ven_access_token(session, client.id, hash_token(token), granted, now, expires_at)
    return OAuthToken(access_token=token, token_type="Bearer", expires_in=lifetime_seconds, scope=granted)


def purge_expired(factory: SessionFactory, *, now: datetime | None = None) -> int:
    """Remove the access tokens that have expired, every client's (the worker's tick: a client that
    never comes back does not keep its last tokens); how many."""
    with unit_of_work(factory) as session:
        return repo.delete_expired_ven_access_tokens(session, now or utcnow())


def _scope(requested: str | None, client_scope: str) -> str:
    """The granted scope: the requested one (space-separated, RFC 6749 §3.3) if the client may
    have all of it, else ``invalid_scope`` naming what it may not; none requested: the client's."""
    if requested is None or not requested.strip():
        return client_scope
    allowed = frozenset(client_scope.split())
    names = requested.split()
    for name in names:
        if name in NOT_OFFERED:
            raise OAuthError(400, "invalid_scope", f"scope `{name}` is not granted by this VTN: {NOT_OFFERED[name]}")
        if name not in allowed:
            raise OAuthError(
                400,
                "invalid_scope",
                f"scope `{name[:64]}` is not this client's; it may be granted {', '.join(sorted(allowed))}",
            )
    return " ".join(dict.fromkeys(names))


def issue_ven_client(
    session: Session, p: Principal, community_id: int, agent_id: int, token_url: str
) -> VenClientIssued:
    """New VEN client credentials for an agent (admin, or the agent itself): a previous client of
    the agent stops working, with every token it was issued."""
    require_self(p, community_id, agent_id)
    a = agent_or_404(session, community_id, agent_id)
    client_id = f"ven-{a.id}-{secrets.token_hex(6)}"
    secret = new_token()
    scope = " ".join(sorted(OFFERED_SCOPES))
    repo.replace_ven_client(session, a.id, client_id, hash_token(secret), scope)
    return VenClientIssued(
        community_id=community_id,
        agent_id=a.id,
        client_id=client_id,
        client_secret=secret,
        scope=scope,
        token_url=token_url,
    )


def revoke_ven_client(session: Session, p: Principal, community_id: int, agent_id: int) -> None:
    """Remove an agent's VEN client (admin, or the agent itself): its tokens stop working at once."""
    require_self(p, community_id, agent_id)
    a = agent_or_404(session, community_id, agent_id)
    if not repo.delete_ven_client(session, a.id):
        raise ProblemError(404, "not-found", f"agent {a.id} has no VEN client", resource="ven-client")


__all__ = [
    "OFFERED_SCOPES",
    "OAuthError",
    "TokenRequest",
    "grant",
    "issue_ven_client",
    "revoke_ven_client",
    "token_request",
]
