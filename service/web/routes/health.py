"""The front page, liveness and readiness."""

from __future__ import annotations

from fastapi import APIRouter
from fastapi.responses import HTMLResponse
from starlette.concurrency import run_in_threadpool

from microclear_client.models import Health
from service.store.db import current_revision
from service.web.deps import RuntimeDep

router = APIRouter(tags=["health"])

FRONT_PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><meta name="viewport" content="width=device-width, initial-scale=1">
<title>microclear</title></head>
<body style="font-family: system-ui, sans-serif; max-width: 40rem; margin: 2rem auto; padding: 0 1rem">
<h1>microclear</h1>
<p>Market clearing for community microgrids: competitive-equilibrium prices and social shaping.</p>
<ul>
<li><a href="/docs">API documentation</a> (interactive) · <a href="/redoc">reference</a> ·
<a href="/openapi.json">OpenAPI document</a></li>
<li>A community's dashboard: <code>/communities/{id}/dashboard</code> (it asks for a token)</li>
<li><a href="/healthz">/healthz</a> · <a href="/readyz">/readyz</a></li>
</ul></body></html>
"""


@router.get("/", response_class=HTMLResponse, summary="The front page: where the docs and dashboards are")
async def front_page() -> HTMLResponse:
    """Links to the API documentation, the dashboards and the probes (no data: public)."""
    return HTMLResponse(FRONT_PAGE)


@router.get("/healthz", summary="The service is up and its database answers")
async def healthz(runtime: RuntimeDep) -> Health:
    revision = await run_in_threadpool(current_revision, runtime.engine)
    return Health(
        status="ok",
        database=runtime.engine.dialect.name,  # the kind only: a URL names hosts, files and users
        revision=revision,
        worker=runtime.worker is not None,
    )
