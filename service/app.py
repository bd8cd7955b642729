"""The FastAPI application factory.  The engine and the worker are built in the lifespan.

A request passes the middlewares of :data:`service.web.middleware.STACK` (request id and
access log, metrics, load shedding, body limit), then its route in
:mod:`service.web.routes`, where the rate limit and ``Idempotency-Key`` are declared.
"""

from __future__ import annotations

import asyncio
import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI
from prometheus_client.registry import Collector
from starlette.middleware import Middleware

import service.clock as clock
import service.domain.oauth as oauth
import service.domain.runs as clearing_runs
import service.domain.schedules as scheduling
import service.domain.settlement as settlement
import service.domain.subscriptions as notifications
import service.domain.webhooks as delivery
import service.sandbox as sandbox
import service.web.openapi as openapi
from service import package_version
from service.config import Settings
from service.store.db import make_engine, make_session_factory, require_migrated
from service.web import docs, errors
from service.web.metrics import Metrics
from service.web.middleware import STACK
from service.web.routes import (
    admin,
    alerts,
    communities,
    dashboard,
    health,
    jobs,
    openadr,
    ops,
    plots,
    runs,
    schedules,
    webhooks,
)
from service.web.runtime import JobNotifier, Runtime
from service.worker import Worker

log = logging.getLogger("microclear")

DESCRIPTION = """\
Competitive-equilibrium market clearing for community microgrids (Salehi et al.).

Authenticate with `Authorization: Bearer <token>`: the coordinator's admin token, an
agent's token (returned once when it registers) or a community's enrollment key (returned
once when the community is created; it may only register agents).  Errors are RFC 9457
`application/problem+json` with a stable `type`.
"""


def create_app(settings: Settings | None = None, *, connections: Collector | None = None) -> FastAPI:
    """The app for ``settings`` (default: from the environment).  Needs an admin token.
    ``connections``: the server's connection guard (:mod:`service.web.connguard`), whose counts
    ``/metrics`` reports."""
    settings = settings or Settings()
    if settings.admin_token is None or not settings.admin_token.get_secret_value():
        raise ValueError("set MICROCLEAR_ADMIN_TOKEN (microclear serve generates one when it is unset)")
    admin_token = settings.admin_token.get_secret_value()

    if settings.clock != "system":
        clock.use(clock.from_setting(settings.clock))

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        engine = make_engine(
            settings.database_url,
            busy_timeout_ms=settings.sqlite_busy_timeout_ms,
            pool_size=settings.database_pool_size,
        )
        try:
            require_migrated(engine)
            factory = make_session_factory(engine)
            notifier = JobNotifier(asyncio.get_running_loop())
            metrics = Metrics()
            if connections is not None:
                metrics.registry.register(connections)
            # one pool of solve processes: a child per worker thread and one for replays
            threads = settings.worker_threads if settings.embedded_worker else 0
            pool = sandbox.pool_for(settings, threads + 1) if settings.isolate_solves else None
            worker = (
                Worker(
                    factory,
                    settings,
                    on_done=notifier.notify,
                    observer=metrics,
                    periodic=lambda: (
                        scheduling.tick(factory, settings),
                        delivery.deliver_due(factory, hosts=settings.webhook_hosts),
                        notifications.deliver_due(factory, hosts=settings.webhook_hosts),
                        oauth.purge_expired(factory),
                        settlement.settle_all(factory),
                        clearing_runs.backfill_summaries(factory),
                    ),
                    pool=pool,
                )
                if settings.embedded_worker
                else None
            )
            if worker is not None:
                metrics.registry.register(worker.memory)  # the memory budget's reservations and waits
            app.state.runtime = Runtime(
                settings=settings,
                engine=engine,
                factory=factory,
                admin_token=admin_token,
                notifier=notifier,
                worker=worker,
                read_factory=make_session_factory(engine, write=False),
                metrics=metrics,
                pool=pool,
            )
            if worker is not None:
                worker.start()  # starts the pool's children (warm) before the first job
            try:
                yield
            finally:
                if worker is not None:
                    worker.stop()
                if pool is not None:
                    pool.stop()
        finally:
            engine.dispose()

    app = FastAPI(
        title="microclear",
        version=package_version(),
        description=DESCRIPTION,
        lifespan=lifespan,
        middleware=[Middleware(cls) for cls in STACK],
        docs_url=None,  # /docs and /redoc from packaged assets, not a CDN: service.web.docs
        redoc_url=None,
    )
    errors.install(app)
    for module in (health, ops, communities, runs, schedules, alerts, webhooks, admin, jobs, plots, dashboard, openadr):
        app.include_router(module.router)
    openapi.install(app)
    docs.install(app)
    return app
