"""The community dashboard: one HTML page (vanilla JS, no build step) and the data it shows.

The page itself is public and carries no data; its script reads the token from the
address fragment (``#token=…``, which browsers never send to the server) or a sign-in
form, keeps it in ``sessionStorage`` and calls ``GET /communities/{cid}/dashboard/data``
with ``Authorization: Bearer``.  The admin sees every agent; an agent sees the
community's prices and its own data.
"""

from __future__ import annotations

from functools import cache
from pathlib import Path

from fastapi import APIRouter, Response
from fastapi.responses import HTMLResponse

import service.domain.dashboards as views
from service.problems import not_found
from service.schemas import DashboardRead
from service.web.deps import POLLED, CallerDep
from service.web.errors import PROBLEM

router = APIRouter(tags=["dashboard"])

STATIC = Path(__file__).resolve().parent.parent / "static"
ASSETS = {"dashboard.js": "text/javascript", "dashboard.css": "text/css"}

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


@router.get(
    "/communities/{community_id}/dashboard/data",
    summary="What the dashboard shows (admin: everything; an agent: the prices and its own data)",
    responses={403: PROBLEM, 404: PROBLEM},
    dependencies=[POLLED],
)
async def dashboard_data(community_id: int, caller: CallerDep) -> DashboardRead:
    return await caller.read(lambda s, p: views.dashboard_data(s, p, community_id))
