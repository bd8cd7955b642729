"""Liveness and readiness."""

from __future__ import annotations

from fastapi import APIRouter
from starlette.concurrency import run_in_threadpool

from service.schemas import Health
from service.store.db import current_revision
from service.web.deps import RuntimeDep

router = APIRouter(tags=["health"])


@router.get("/healthz", summary="The service is up and its database answers")
async def healthz(runtime: RuntimeDep) -> Health:
    revision = await run_in_threadpool(current_revision, runtime.engine)
    return Health(
        status="ok",
        database=runtime.engine.dialect.name,  # the kind only: a URL names hosts, files and users
        revision=revision,
        worker=runtime.worker is not None,
    )
