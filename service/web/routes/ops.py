"""Operations: readiness (database and worker) and Prometheus metrics."""

from __future__ import annotations

from datetime import timedelta
from typing import Any

from fastapi import APIRouter, Response
from sqlalchemy import text

import service.store.repository as repo
from service.problems import ProblemError
from service.store.models import utcnow
from service.web.deps import RuntimeDep
from service.web.errors import PROBLEM
from service.web.metrics import CONTENT_TYPE

router = APIRouter(tags=["health"])


def _checks(runtime: Any, session: Any) -> dict[str, Any]:
    session.execute(text("SELECT 1"))
    out: dict[str, Any] = {"database": "ok"}
    if runtime.worker is not None:
        out["worker"] = "embedded, alive" if runtime.worker.alive else "embedded, not running"
        out["worker_ok"] = runtime.worker.alive
    else:
        seen = repo.last_worker_beat(session)
        fresh = seen is not None and utcnow() - seen < timedelta(seconds=3 * runtime.settings.heartbeat_seconds)
        out["worker"] = "external, heartbeat " + (seen.isoformat().replace("+00:00", "Z") if seen else "never")
        out["worker_ok"] = fresh
    out["queue"] = repo.queue_depth(session)
    return out


@router.get(
    "/readyz",
    summary="Ready: the database answers and a worker is alive (embedded, or a recent heartbeat)",
    responses={503: {**PROBLEM, "description": "not ready"}},
)
async def readyz(runtime: RuntimeDep) -> dict[str, Any]:
    try:
        checks = await runtime.run_read(lambda s: _checks(runtime, s))
    except Exception as exc:
        raise ProblemError(
            503, "not-ready", f"the database does not answer ({type(exc).__name__})", database="error", retry_after=1
        ) from None
    if not checks.pop("worker_ok"):
        raise ProblemError(503, "not-ready", f"no live solver worker: {checks['worker']}", retry_after=1, **checks)
    return {"status": "ready", **checks}


@router.get(
    "/metrics",
    summary="Prometheus metrics: request latency, queue depth, job durations, solver iterations",
    response_class=Response,
    responses={200: {"content": {CONTENT_TYPE: {"schema": {"type": "string"}}}}},
)
async def metrics(runtime: RuntimeDep) -> Response:
    depth = await runtime.run_read(repo.queue_depth)
    assert runtime.metrics is not None
    runtime.metrics.set_queue(depth)
    return Response(runtime.metrics.render(), media_type=CONTENT_TYPE)
