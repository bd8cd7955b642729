"""The community dashboard: one HTML page (vanilla JS, no build step) and the data it shows.

The page itself is public and carries no data; its script reads the token from the
address fragment (``#token=…``, which browsers never send to the server) or a sign-in
form, keeps it in ``sessionStorage`` and calls ``GET /communities/{cid}/dashboard/data``
with ``Authorization: Bearer``.  The admin sees every agent; an agent sees the
community's prices and its own data.
"""

from __future__ import annotations

import gzip
import hashlib
from datetime import date
from functools import cache
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Query, Request, Response
from fastapi.responses import HTMLResponse

import service.domain.dashboards as dashboards
from microclear_client.models import DashboardHistory, DashboardRead
from service.problems import not_found
from service.web.deps import POLLED, CallerDep
from service.web.errors import PROBLEM

router = APIRouter(tags=["dashboard"])

STATIC = Path(__file__).resolve().parent.parent / "static"
ASSETS = {"dashboard.js": "text/javascript", "chart.js": "text/javascript", "dashboard.css": "text/css"}

#: the page loads only its own script, style and the plots it fetches (blob: URLs)
CSP = (
    "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' blob: data:; "
    "connect-src 'self'; form-action 'self'; base-uri 'none'; frame-ancestors 'none'"
)
SECURITY_HEADERS = {
    "Content-Security-Policy": CSP,
    "Referrer-Policy": "no-referrer",
    "X-Content-Type-Options": "nosniff",
    "Cache-Control": "no-cache",
}


@cache
def _static(name: str) -> str:
    return (STATIC / name).read_text(encoding="utf-8")


@router.get(
    "/communities/{community_id}/dashboard",
    summary="The community dashboard (an HTML page; sign in with a token on the page)",
    response_class=HTMLResponse,
    responses={200: {"content": {"text/html": {}}, "description": "the page; it loads its data with your token"}},
)
def dashboard_page(community_id: int) -> HTMLResponse:
    """Open ``/communities/{cid}/dashboard#token=<admin or agent token>`` (or paste the token
    into the page's form).  The page shows the latest price trajectory against λ† (the prices
    above it highlighted), the cap δ_max and each agent's q against it, the forecasts in use,
    the recent runs and the progress of a running job, in the community's time zone and in an
    operator's words (the paper's symbols in tooltips), and refreshes itself every 2 s while
    the tab is visible."""
    html = _static("dashboard.html").replace("{{community_id}}", str(int(community_id)))
    return HTMLResponse(html, headers=SECURITY_HEADERS)


@router.get("/dashboard-assets/{name}", include_in_schema=False)
def dashboard_asset(name: str) -> Response:
    if name not in ASSETS:
        raise not_found("asset", name)
    return Response(_static(name), media_type=ASSETS[name], headers={"Cache-Control": "no-cache"})


#: bodies shorter than this are sent as they are (gzip's header costs more than it saves)
GZIP_MIN_BYTES = 1024


def _accepts_gzip(accept_encoding: str) -> bool:
    """Whether an ``Accept-Encoding`` header accepts gzip (``gzip`` or ``*`` with a weight above 0)."""
    for item in accept_encoding.lower().split(","):
        coding, _, param = (part.strip() for part in item.partition(";"))
        try:
            weight = float(param.removeprefix("q=")) if param.startswith("q=") else 1.0
        except ValueError:
            weight = 1.0
        if coding in ("gzip", "x-gzip", "*") and weight > 0:
            return True
    return False


def _matches(if_none_match: str | None, tag: str) -> bool:
    """Whether an ``If-None-Match`` header names ``tag`` (RFC 9110 §13.1.2: weak comparison; the
    gzip representation's tag counts as the same data)."""
    if if_none_match is None:
        return False
    if if_none_match.strip() == "*":
        return True
    opaque = tag.strip('"')
    for candidate in if_none_match.split(","):
        value = candidate.strip().removeprefix("W/").strip('"')
        if value in (opaque, f"{opaque}-gzip"):
            return True
    return False


def _revalidated(body: bytes, request: Request) -> Response:
    """``body`` (JSON) with a strong ETag (the SHA-256 of the JSON): 304 and no body when
    ``If-None-Match`` names it, gzip-compressed when the request accepts it and it is long enough."""
    tag = f'"{hashlib.sha256(body).hexdigest()[:32]}"'
    # the body depends on the caller's token and, compressed, on Accept-Encoding
    headers = {"Cache-Control": "private, no-cache", "Vary": "Authorization, Accept-Encoding"}
    if _matches(request.headers.get("if-none-match"), tag):
        return Response(status_code=304, headers={**headers, "ETag": tag})
    if len(body) >= GZIP_MIN_BYTES and _accepts_gzip(request.headers.get("accept-encoding", "")):
        headers |= {"Content-Encoding": "gzip", "ETag": f'{tag[:-1]}-gzip"'}
        return Response(gzip.compress(body, compresslevel=6), media_type="application/json", headers=headers)
    return Response(body, media_type="application/json", headers={**headers, "ETag": tag})


REVALIDATED: dict[int | str, dict[str, Any]] = {
    200: {"description": "the data, with an ETag; gzip-compressed when the request accepts it"},
    304: {"description": "If-None-Match names the current ETag: the data has not changed"},
    403: PROBLEM,
    404: PROBLEM,
}


@router.get(
    "/communities/{community_id}/dashboard/data",
    summary="What the dashboard shows (admin: everything; an agent: the prices and its own data)",
    response_model=DashboardRead,
    responses=REVALIDATED,
    dependencies=[POLLED],
)
async def dashboard_data(community_id: int, caller: CallerDep, request: Request) -> Response:
    """The dashboard's data as the caller may see it, with a strong ETag (the SHA-256 of the JSON):
    a poll that sends it back in ``If-None-Match`` gets 304 and no body while nothing changed."""
    data = await caller.read(lambda s, p: dashboards.dashboard_data(s, p, community_id))
    return _revalidated(data.model_dump_json().encode(), request)


@router.get(
    "/communities/{community_id}/dashboard/history",
    summary="The dashboard's history over local days: the firm prices with λ†, π and ρ, alerts, daily statements",
    response_model=DashboardHistory,
    responses={**REVALIDATED, 422: PROBLEM},
    dependencies=[POLLED],
)
async def dashboard_history(
    community_id: int,
    caller: CallerDep,
    request: Request,
    first: Annotated[
        date | None, Query(alias="from", description="the first local day, YYYY-MM-DD (default: a week before `to`)")
    ] = None,
    last: Annotated[
        date | None,
        Query(alias="to", description="the last local day, inclusive (default: tomorrow, or a week after `from`)"),
    ] = None,
) -> Response:
    """The community's local days ``from`` … ``to`` (at most 31): each interval's firm price and the
    λ†, π_t and ρ_t it was cleared against, each day's statement in brief (the admin's community
    side, an agent's own total), and for the admin the alerts raised for those days with the
    intervals they name.  With an ETag, as ``…/dashboard/data``."""
    data = await caller.read(lambda s, p: dashboards.history(s, p, community_id, first=first, last=last))
    return _revalidated(data.model_dump_json().encode(), request)
