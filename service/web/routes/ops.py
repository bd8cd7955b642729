"""Operations: readiness (database and worker) and Prometheus metrics."""

from __future__ import annotations

import hmac
from typing import Any

from fastapi import APIRouter, Request, Response
from starlette.concurrency import run_in_threadpool

import service.domain.operations as operations
from service.problems import ProblemError
from service.web.deps import RuntimeDep
from service.web.errors import PROBLEM
from service.web.metrics import CONTENT_TYPE
from service.web.ratelimit import bearer_credentials

router = APIRouter(tags=["health"])


@router.get(
    "/readyz",
    summary="Ready: the database answers and a worker is alive (embedded, or a recent heartbeat)",
    responses={503: {**PROBLEM, "description": "not ready"}},
)
async def readyz(runtime: RuntimeDep) -> dict[str, Any]:
    worker = runtime.worker
    embedded = worker.alive if worker is not None else None
    heartbeat = runtime.settings.heartbeat_seconds
    return await runtime.run_read(
        lambda s: operations.readiness(s, embedded_worker=embedded, heartbeat_seconds=heartbeat)
    )


@router.get(
    "/metrics",
    summary="Prometheus metrics: request latency, queue depth, job durations, solver iterations",
    response_class=Response,
    responses={200: {"content": {CONTENT_TYPE: {"schema": {"type": "string"}}}}},
)
async def metrics(runtime: RuntimeDep, request: Request) -> Response:
    """Public on a loopback bind; else (or with ``MICROCLEAR_METRICS_TOKEN``) it needs
    ``Authorization: Bearer`` with that token or the admin token (read here, not declared as
    the API's security: whether it is needed is the deployment's choice).  Rendered on the
    thread pool: a scrape never stalls other requests."""
    credentials = bearer_credentials(request.headers.get("authorization", "").encode("latin-1"))
    token = None if credentials is None else credentials.decode("latin-1")
    settings = runtime.settings
    allowed = [t.get_secret_value() for t in (settings.metrics_token,) if t is not None] + [runtime.admin_token]
    if settings.metrics_token is not None or not settings.metrics_public:
        if token is None:
            raise ProblemError(401, "unauthorized", "GET /metrics needs the metrics token or the admin token")
        if not any(hmac.compare_digest(token, t) for t in allowed):
            raise ProblemError(403, "forbidden", "this token may not read /metrics")
    depth = await runtime.run_read(operations.queue_depth)
    assert runtime.metrics is not None
    runtime.metrics.set_queue(depth)
    body = await run_in_threadpool(runtime.metrics.render)
    return Response(body, media_type=CONTENT_TYPE)
