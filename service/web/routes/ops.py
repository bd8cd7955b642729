"""Operations: readiness (database and worker) and Prometheus metrics."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Response

import service.domain.operations as operations
from service.web.deps import RuntimeDep
from service.web.errors import PROBLEM
from service.web.metrics import CONTENT_TYPE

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
async def metrics(runtime: RuntimeDep) -> Response:
    depth = await runtime.run_read(operations.queue_depth)
    assert runtime.metrics is not None
    runtime.metrics.set_queue(depth)
    return Response(runtime.metrics.render(), media_type=CONTENT_TYPE)
