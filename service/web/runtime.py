"""What a running app holds: settings, engine, session factory, worker, job notifier and rate limits.

Built in the app's lifespan (never at import) and stored on ``app.state.runtime``.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TypeVar

from sqlalchemy import Engine
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

import service.domain.jobs as jobs
import service.sandbox as sandbox
from service.config import Settings
from service.domain.auth import ANY_SCOPE, Principal, authenticate
from service.problems import ProblemError
from service.store.db import SessionFactory, unit_of_work
from service.web.metrics import Metrics
from service.web.ratelimit import TokenBuckets
from service.worker import Worker

T = TypeVar("T")


class JobNotifier:
    """Wakes coroutines waiting for a job; :meth:`notify` may be called from any thread."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop
        self._waiters: dict[int, list[asyncio.Event]] = {}

    def notify(self, job_id: int) -> None:
        with contextlib.suppress(RuntimeError):  # the loop is closed: nobody is waiting any more
            self._loop.call_soon_threadsafe(self._set, job_id)

    def _set(self, job_id: int) -> None:
        for event in self._waiters.pop(job_id, []):
            event.set()

    def register(self, job_id: int) -> asyncio.Event:
        event = asyncio.Event()
        self._waiters.setdefault(job_id, []).append(event)
        return event

    def unregister(self, job_id: int, event: asyncio.Event) -> None:
        events = self._waiters.get(job_id, [])
        if event in events:
            events.remove(event)
        if not events:
            self._waiters.pop(job_id, None)


class StreamSlots:
    """Counts of open event streams, per caller and in all (in this process)."""

    def __init__(self, per_caller: int, total: int) -> None:
        self.per_caller, self.total = per_caller, total
        self._open: dict[str, int] = {}
        self._lock = threading.Lock()

    def take(self, who: str) -> str | None:
        """None when a slot was taken; else which limit is full (``per_caller`` or ``total``)."""
        with self._lock:
            if sum(self._open.values()) >= self.total:
                return "total"
            if self._open.get(who, 0) >= self.per_caller:
                return "per_caller"
            self._open[who] = self._open.get(who, 0) + 1
            return None

    def give_back(self, who: str) -> None:
        with self._lock:
            left = self._open.get(who, 0) - 1
            if left > 0:
                self._open[who] = left
            else:
                self._open.pop(who, None)

    def count(self) -> int:
        with self._lock:
            return sum(self._open.values())


@dataclass
class Runtime:
    settings: Settings
    engine: Engine
    factory: SessionFactory
    admin_token: str
    notifier: JobNotifier
    worker: Worker | None = None
    #: sessions for reads (on SQLite a plain BEGIN, not BEGIN IMMEDIATE); default: ``factory``
    read_factory: SessionFactory | None = None
    metrics: Metrics | None = None
    #: the solve processes replays run in (the embedded worker's, one slot more); None: on a thread
    pool: sandbox.SolvePool | None = None
    #: how often a waiting request re-reads a job's status (covers a separate worker process)
    poll_seconds: float = 0.25
    started_at: float = field(default_factory=time.monotonic)
    #: the callers' token buckets of :func:`service.web.ratelimit.rate_limit` (in this process)
    rate_limits: TokenBuckets = field(init=False)

    #: open event streams per caller (see :meth:`open_stream`)
    streams: StreamSlots = field(init=False)

    def __post_init__(self) -> None:
        self.rate_limits = TokenBuckets(self.settings.rate_limit_per_second, self.settings.rate_limit_burst)
        self.streams = StreamSlots(self.settings.max_event_streams_per_caller, self.settings.max_event_streams)

    def _in_uow(self, fn: Callable[[Session], T]) -> T:
        with unit_of_work(self.factory) as session:
            return fn(session)

    async def run(self, fn: Callable[[Session], T]) -> T:
        """Run ``fn(session)`` in one unit of work on a worker thread (off the event loop)."""
        return await run_in_threadpool(self._in_uow, fn)

    def _in_read(self, fn: Callable[[Session], T]) -> T:
        with unit_of_work(self.read_factory or self.factory) as session:
            return fn(session)

    async def run_read(self, fn: Callable[[Session], T]) -> T:
        """Like :meth:`run` for reads: on SQLite it does not take the write lock."""
        return await run_in_threadpool(self._in_read, fn)

    def principal_of(self, token: str) -> Principal | None:
        """The caller a bearer token names (one read), None when it names nobody."""
        if hmac.compare_digest(token.encode("utf-8"), self.admin_token.encode("utf-8")):
            return Principal("admin")
        try:
            # an OpenADR 3 access token names its agent here; the route decides whether it may call it
            return self._in_read(lambda s: authenticate(s, token, self.admin_token, scope=ANY_SCOPE))
        except ProblemError:
            return None

    async def isolated(self, fn: Callable[..., T], *args: Any) -> T:
        """``fn(emit, *args)`` in a solve process of :attr:`pool` (off the event loop), with its
        memory, CPU and wall-time limits; a limit hit is the problem :func:`service.sandbox.problem_of` says."""
        pool = self.pool
        if pool is None:
            return await run_in_threadpool(fn, lambda *event: None, *args)

        def call() -> T:
            try:
                return pool.run(fn, *args, wall_seconds=sandbox.wall_seconds(self.settings))
            except sandbox.SandboxError as exc:
                raise sandbox.problem_of(exc, self.settings, context="replay") from None

        return await run_in_threadpool(call)

    def wake_worker(self) -> None:
        if self.worker is not None:
            self.worker.wake()

    async def wait_for_job(self, job_id: int, timeout: float | None = None) -> bool:
        """Wait (without blocking the loop) until the job finished; False on timeout."""
        deadline = time.monotonic() + (timeout if timeout is not None else self.settings.wait_timeout_seconds)
        event = self.notifier.register(job_id)
        try:
            while True:
                if await self.run_read(lambda s: jobs.job_done(s, job_id)):
                    return True
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(event.wait(), timeout=min(self.poll_seconds, remaining))
        finally:
            self.notifier.unregister(job_id, event)
