"""The solver worker: claim a job, run its handler, write the outcome under the job's lease.

``microclear serve`` runs it on threads inside the API process; ``microclear worker`` runs
it on its own; several processes may share one database.  The worker knows the queue
(:mod:`service.store.queue`: claims, leases, heartbeats, fencing) and the kind → handler
table (:data:`service.domain.handlers.HANDLERS`), nothing of clearing or shaping:

1. claim the oldest job and, in the same transaction, ``handler.prepare`` (plain values);
2. ``handler.compute`` with no session (the solve; a heartbeat thread renews the lease);
3. in one fenced transaction, ``handler.record`` and the job's outcome.

A job whose lease is lost writes nothing; a job the worker stops is released to the queue
(its lease expires at once), as is one whose worker process is gone; a job claimed more
than ``max_attempts`` times fails ``worker-lost``.
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any, Protocol

from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
from sqlalchemy.exc import DBAPIError, InterfaceError, OperationalError, SQLAlchemyError
from sqlalchemy.orm import Session

import service.domain.progress as progress
import service.sandbox as sandbox
import service.store.queue as queue
import solver
from microclear_client.enums import JobKind, JobStatus
from service.bridge import JobCancelledError
from service.config import Settings
from service.domain.compute import JobContext, compute_in_child, forward_events
from service.domain.handlers import HANDLERS, Finished, JobHandler
from service.problems import ProblemError
from service.store.db import SessionFactory, unit_of_work

log = logging.getLogger("microclear.worker")


class JobObserver(Protocol):
    """Receives job timings and solver iterations (the API's /metrics)."""

    def job_finished(self, kind: str, status: str, seconds: float) -> None: ...

    def solver_iterations(self, kind: str, iterations: int) -> None: ...


@dataclass
class Lease:
    """A claimed job: its fencing token; ``lost`` is set when a heartbeat finds it taken."""

    job_id: int
    token: str
    lost: threading.Event = field(default_factory=threading.Event)


@dataclass(frozen=True)
class _Claimed:
    lease: Lease
    kind: JobKind
    handler: JobHandler | None
    prepared: Any
    #: why the job cannot run (too many attempts, unknown kind, its run is gone), if so
    problem: ProblemError | None


def _alive(pid: int) -> bool:
    if pid == os.getpid():
        return True
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


#: writes of a computed outcome tried before the job is released (a lost database connection)
RECORD_ATTEMPTS = 3


def transient(exc: SQLAlchemyError) -> bool:
    """A database error worth retrying: the connection was lost or the server went away."""
    if isinstance(exc, DBAPIError) and exc.connection_invalidated:
        return True
    return isinstance(exc, OperationalError | InterfaceError)


class MemoryBudget:
    """The estimated peak memory of the jobs running at once, at most ``capacity`` bytes: a job
    waits until its estimate fits what is free, or until it would run alone (issue 31, finding 8:
    two jobs just under the per-job budget must not run together past the machine)."""

    def __init__(self, capacity: int | None) -> None:
        self.capacity = capacity
        self.used = 0
        #: how many reservations had to wait, and the most reserved at once (for tests and logs)
        self.waited = 0
        self.peak = 0
        self._free = threading.Condition()

    def acquire(
        self,
        n: int,
        *,
        should_stop: Callable[[], bool] = lambda: False,
        timeout: float | None = None,
        on_wait: Callable[[], None] | None = None,
    ) -> bool:
        """Reserve ``n`` bytes once they fit (``on_wait`` is called once if they do not at first);
        False if ``timeout`` seconds passed first.  Raises :class:`JobCancelledError` when
        ``should_stop`` says so while waiting."""
        deadline = None if timeout is None else time.monotonic() + timeout
        with self._free:
            waiting = False
            while self.capacity is not None and self.used > 0 and self.used + n > self.capacity:
                if not waiting:
                    self.waited, waiting = self.waited + 1, True
                    if on_wait is not None:
                        on_wait()
                if should_stop():
                    raise JobCancelledError("stopped while waiting for memory")
                left = None if deadline is None else deadline - time.monotonic()
                if left is not None and left <= 0:
                    return False
                self._free.wait(0.1 if left is None else min(0.1, left))
            self.used += n
            self.peak = max(self.peak, self.used)
            return True

    def release(self, n: int) -> None:
        with self._free:
            self.used -= n
            self._free.notify_all()

    def collect(self) -> Iterator[Any]:
        """The budget as Prometheus metrics (``/metrics``: a collector of the app's registry)."""
        with self._free:
            used, waited, peak = self.used, self.waited, self.peak
        yield GaugeMetricFamily(
            "microclear_job_memory_reserved_bytes", "estimated peak memory of the jobs running now", value=used
        )
        yield GaugeMetricFamily(
            "microclear_job_memory_reserved_peak_bytes", "the most estimated memory reserved at once", value=peak
        )
        yield CounterMetricFamily(
            "microclear_job_memory_waits", "jobs that waited for memory before they ran", value=waited
        )
        if self.capacity is not None:
            yield GaugeMetricFamily(
                "microclear_job_memory_budget_bytes",
                "the running jobs' memory budget (MICROCLEAR_MAX_RUNNING_JOB_MEMORY_BYTES)",
                value=self.capacity,
            )


class Worker:
    """``threads`` loops that claim and execute jobs until :meth:`stop`."""

    def __init__(
        self,
        factory: SessionFactory,
        settings: Settings,
        *,
        threads: int | None = None,
        on_done: Callable[[int], None] | None = None,
        observer: JobObserver | None = None,
        handlers: dict[JobKind, JobHandler] | None = None,
        periodic: Callable[[], object] | None = None,
        pool: sandbox.SolvePool | None = None,
    ) -> None:
        self.factory = factory
        self.settings = settings
        self.threads = threads or settings.worker_threads
        self.on_done = on_done
        self.observer = observer
        self.handlers = HANDLERS if handlers is None else handlers
        running = settings.max_running_job_memory_bytes
        self.memory = MemoryBudget(running if running is not None else settings.max_job_memory_bytes)
        #: run every ``schedule_tick_seconds`` on its own thread (the schedules' firing)
        self.periodic = periodic
        self._periodic_thread: threading.Thread | None = None
        self.id = f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"
        self._stop = threading.Event()
        self._wake = threading.Condition()
        self._pending = 0
        self._threads: list[threading.Thread] = []
        self._heartbeat_thread: threading.Thread | None = None
        self._held: dict[int, Lease] = {}
        self._held_lock = threading.Lock()
        #: monotonic time of the last successful heartbeat (None before the first)
        self.last_beat: float | None = None
        #: the solve processes (:mod:`service.sandbox`): given, or made by :meth:`start` when
        #: ``isolate_solves``; without one (``run_once`` before ``start``) compute runs on the thread
        self.pool = pool
        self._owns_pool = False

    # --- lifecycle ---------------------------------------------------------------------

    def start(self) -> None:
        self._stop.clear()
        if self.pool is None and self.settings.isolate_solves:
            self.pool, self._owns_pool = sandbox.pool_for(self.settings, self.threads), True
        if self.pool is not None:
            # the children start (warm: the solver's imports and compiled kernels are loaded in the
            # forkserver) beside the rest of the start-up, not before it: the process answers its probes
            # meanwhile, and a job claimed before a child is ready waits for it, never for the imports
            threading.Thread(target=self._start_pool, name="microclear-solve-pool-start", daemon=True).start()
        else:  # compute runs on this process's threads
            solver.retain_freed_memory()  # the clearings' arrays reuse freed memory (solver.allocator)
            if solver.warm_kernels():  # load the compiled kernels now
                log.info("the engine's compiled kernels are loaded")
        self.recover_orphans()
        self.heartbeat()
        self._heartbeat_thread = threading.Thread(
            target=self._heartbeat_loop, name="microclear-worker-heartbeat", daemon=True
        )
        self._heartbeat_thread.start()
        if self.periodic is not None:
            self._periodic_thread = threading.Thread(
                target=self._periodic_loop, name="microclear-worker-periodic", daemon=True
            )
            self._periodic_thread.start()
        for i in range(self.threads):
            t = threading.Thread(
                target=self._loop, args=(f"{self.id}/{i}",), name=f"microclear-worker-{i}", daemon=True
            )
            t.start()
            self._threads.append(t)
        log.info("worker %s started with %d thread(s)", self.id, self.threads)

    def _start_pool(self) -> None:
        assert self.pool is not None
        try:
            self.pool.start()
        except Exception:  # a child that cannot start is replaced by the next call; say so now
            log.exception("the solve processes did not all start")

    def stop(self, timeout: float = 30.0) -> None:
        """Stop claiming; a running bisection stops at its next step and its job is released."""
        self._stop.set()
        self.wake()
        for t in self._threads:
            t.join(timeout)
        self._threads.clear()
        for thread in (self._heartbeat_thread, self._periodic_thread):
            if thread is not None:
                thread.join(timeout)
        self._heartbeat_thread = self._periodic_thread = None
        if self._owns_pool and self.pool is not None:
            self.pool.stop()
            self.pool, self._owns_pool = None, False
        with unit_of_work(self.factory) as session:
            n = queue.release(session, queue.running_jobs(session, worker_prefix=self.id))
            queue.forget_worker(session, self.id)
        if n:
            log.info("worker %s released %d unfinished job(s)", self.id, n)

    @property
    def alive(self) -> bool:
        """Every loop thread runs and the last heartbeat is recent."""
        if not self._threads or not all(t.is_alive() for t in self._threads):
            return False
        return self.last_beat is not None and time.monotonic() - self.last_beat < 3 * self.settings.heartbeat_seconds

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def wake(self) -> None:
        """A job was queued: look now instead of at the next poll."""
        with self._wake:
            self._pending += 1
            self._wake.notify_all()

    def _loop(self, name: str) -> None:
        while not self._stop.is_set():
            try:
                worked = self.run_once(name)
            except Exception:  # the loop must survive a database hiccup
                log.exception("worker %s: unexpected error", name)
                worked = False
            if not worked:
                with self._wake:
                    if self._pending == 0 and not self._stop.is_set():
                        self._wake.wait(self.settings.worker_poll_seconds)
                    self._pending = max(0, self._pending - 1)

    # --- leases ------------------------------------------------------------------------

    def heartbeat(self) -> None:
        """Renew the lease of every job this process runs and record that it is alive."""
        with self._held_lock:
            held = list(self._held.values())
        with unit_of_work(self.factory) as session:
            queue.beat(session, self.id, host=socket.gethostname(), pid=os.getpid(), threads=self.threads)
            for lease in held:
                if not queue.renew(session, lease.job_id, lease.token, lease_seconds=self.settings.lease_seconds):
                    log.warning("job %d: lease lost (another worker claimed it); abandoning it", lease.job_id)
                    lease.lost.set()
        self.last_beat = time.monotonic()

    def _periodic_loop(self) -> None:
        assert self.periodic is not None
        while not self._stop.wait(self.settings.schedule_tick_seconds):
            try:
                self.periodic()
            except Exception:  # the next tick tries again
                log.exception("worker %s: periodic task failed", self.id)

    def _heartbeat_loop(self) -> None:
        while not self._stop.wait(self.settings.heartbeat_seconds):
            try:
                self.heartbeat()
            except Exception:  # a database hiccup: the next beat tries again
                log.exception("worker %s: heartbeat failed", self.id)

    @contextmanager
    def fenced(self, lease: Lease) -> Iterator[Session]:
        """A unit of work that writes only while ``lease`` still holds the job."""
        with unit_of_work(self.factory) as session:
            queue.fence(session, lease.job_id, lease.token, lease_seconds=self.settings.lease_seconds)
            yield session

    def recover_orphans(self) -> int:
        """Release jobs left ``running`` by a worker process of this host that no longer exists."""
        host = socket.gethostname()

        def orphaned(worker: str | None) -> bool:
            parts = (worker or "").split(":")
            return len(parts) >= 3 and parts[0] == host and parts[1].isdigit() and not _alive(int(parts[1]))

        with unit_of_work(self.factory) as session:
            n = queue.release(session, [j for j in queue.running_jobs(session) if orphaned(j.worker)])
        if n:
            log.warning("released %d job(s) left running by a stopped worker", n)
        return n

    # --- one job -----------------------------------------------------------------------

    def _claim(self, name: str) -> _Claimed | None:
        """Claim a job and prepare it in the claim's transaction (one write fewer per job)."""
        with unit_of_work(self.factory) as session:
            job = queue.claim(session, name, lease_seconds=self.settings.lease_seconds)
            if job is None:
                return None
            assert job.lease_token is not None
            lease, kind = Lease(job.id, job.lease_token), JobKind(job.kind)
            handler = self.handlers.get(kind)
            prepared: Any = None
            problem: ProblemError | None = None
            if handler is None:
                problem = ProblemError(500, "internal", f"no handler for job kind {kind!r}")
            elif job.attempts > self.settings.max_attempts:
                problem = ProblemError(
                    503,
                    "worker-lost",
                    f"job {job.id} was started {job.attempts - 1} times and its worker never finished it; giving up",
                    attempts=job.attempts - 1,
                )
            else:
                try:
                    prepared = handler.prepare(session, job)
                except ProblemError as exc:
                    problem = exc
                except SQLAlchemyError:
                    raise  # a database hiccup: the claim rolls back and the job stays queued
                except Exception as exc:  # e.g. a payload that does not validate: fail it, never loop on it
                    log.exception("job %d: could not be prepared", job.id)
                    problem = ProblemError(500, "internal", f"job {job.id} could not be prepared: {type(exc).__name__}")
            log.info("job %d (%s) claimed by %s (attempt %d)", job.id, kind, name, job.attempts)
            return _Claimed(lease, kind, handler, prepared, problem)

    def run_once(self, name: str | None = None) -> bool:
        """Claim and execute one job; False when the queue is empty."""
        claimed = self._claim(name or self.id)
        if claimed is None:
            return False
        lease = claimed.lease
        with self._held_lock:
            self._held[lease.job_id] = lease
        started = time.monotonic()
        status: str = "lost"
        try:
            if claimed.problem is not None or claimed.handler is None:
                assert claimed.problem is not None
                status = self.fail(lease, claimed.handler, claimed.prepared, claimed.problem)
            else:
                status = self._execute(lease, claimed.handler, claimed.prepared)
        except queue.LeaseLostError:
            log.warning("job %d: lease lost before its outcome was written; another worker owns it", lease.job_id)
        finally:
            with self._held_lock:
                self._held.pop(lease.job_id, None)
        if self.observer is not None and status in (JobStatus.SUCCEEDED, JobStatus.FAILED):
            self.observer.job_finished(claimed.kind, status, time.monotonic() - started)
        if self.on_done is not None:
            self.on_done(lease.job_id)
        return True

    def _execute(self, lease: Lease, handler: JobHandler, prepared: Any) -> str:
        ctx = JobContext(
            job_id=lease.job_id,
            settings=self.settings,
            should_stop=lambda: self.stopping or lease.lost.is_set(),
            progress=lambda phase, threshold: progress.bisection_recorder(
                self.factory, lease.job_id, phase=phase, price_threshold=threshold
            ),
            iterations=self._iterations,
        )
        try:
            need = handler.memory(prepared)

            def waits() -> None:
                used, capacity = self.memory.used, self.memory.capacity
                log.info("job %d waits for memory: it needs %d bytes, %d of %s are in use", lease.job_id, need, used,
                         capacity)  # fmt: skip

            self.memory.acquire(need, should_stop=ctx.should_stop, on_wait=waits)
            try:
                computed = self._compute(handler, prepared, ctx)
            except ProblemError as exc:  # the solve process ran out of memory, CPU or wall time
                log.warning("job %d: %s", lease.job_id, exc.detail)
                return self.fail(lease, handler, prepared, exc)
            finally:
                self.memory.release(need)
            for attempt in range(RECORD_ATTEMPTS):  # the outcome is in memory: retry its write
                try:
                    with self.fenced(lease) as session:
                        finished = handler.record(session, lease.job_id, prepared, computed)
                        self._finish(session, lease.job_id, finished)
                    if finished.summary:  # committed: said once, whatever the retries
                        log.info("job %d: %s", lease.job_id, finished.summary)
                    if finished.after_commit is not None:
                        finished.after_commit()
                    return finished.status
                except SQLAlchemyError as exc:
                    if not transient(exc) or attempt == RECORD_ATTEMPTS - 1:
                        raise
                    log.warning("job %d: the database connection was lost writing its outcome; retrying", lease.job_id)
                    time.sleep(0.05 * 2**attempt)
            raise AssertionError("unreachable")  # pragma: no cover
        except SQLAlchemyError as exc:
            if not transient(exc):
                log.exception("job %d failed unexpectedly", lease.job_id)
                return self.fail(
                    lease, handler, prepared, ProblemError(500, "internal", f"the worker failed: {type(exc).__name__}")
                )
            # the database went away mid-job: the job goes back to the queue (or, if the database
            # is still away, its lease expires and it is claimed again), it is never failed for it
            log.warning("job %d: the database connection was lost (%s); releasing it", lease.job_id, type(exc).__name__)
            with contextlib.suppress(SQLAlchemyError, queue.LeaseLostError), self.fenced(lease) as session:
                job = queue.get_job(session, lease.job_id)
                queue.release(session, [job] if job is not None else [])
            return "released"
        except JobCancelledError:
            if not lease.lost.is_set():
                with self.fenced(lease) as session:
                    job = queue.get_job(session, lease.job_id)
                    queue.release(session, [job] if job is not None else [])
                log.info("job %d released (worker stopping)", lease.job_id)
            return "released"
        except queue.LeaseLostError:
            raise
        except Exception as exc:
            log.exception("job %d failed unexpectedly", lease.job_id)
            return self.fail(
                lease, handler, prepared, ProblemError(500, "internal", f"the worker failed: {type(exc).__name__}")
            )

    def _compute(self, handler: JobHandler, prepared: Any, ctx: JobContext) -> Any:
        """``handler.compute`` in a solve process (with its limits), or on this thread without a pool."""
        if self.pool is None:
            return handler.compute(prepared, ctx)
        try:
            return self.pool.run(
                compute_in_child,
                handler.compute,  # a module-level function of service.domain.compute: the child imports only that
                prepared,
                ctx.job_id,
                self.settings,
                wall_seconds=sandbox.wall_seconds(self.settings),
                on_event=forward_events(ctx),
                should_stop=ctx.should_stop,
            )
        except sandbox.Stopped:
            raise JobCancelledError(f"job {ctx.job_id}: stopped") from None
        except sandbox.SandboxError as exc:
            what = "the clearing" if handler.kind == JobKind.CLEAR else "δ_max"
            raise sandbox.problem_of(exc, self.settings, context=what) from None

    def fail(self, lease: Lease, handler: JobHandler | None, prepared: Any, problem: ProblemError) -> str:
        """Record that a job failed with ``problem`` (fenced on its lease)."""
        body = problem.to_dict()
        with self.fenced(lease) as session:
            if handler is not None:
                handler.record_failure(session, lease.job_id, prepared, body)
            self._finish(session, lease.job_id, Finished(JobStatus.FAILED, error=body))
        return JobStatus.FAILED

    @staticmethod
    def _finish(session: Session, job_id: int, finished: Finished) -> None:
        job = queue.get_job(session, job_id)
        if job is not None:
            queue.finish(session, job, status=finished.status, result=finished.result, error=finished.error)

    def _iterations(self, kind: str, n: int) -> None:
        if self.observer is not None:
            self.observer.solver_iterations(kind, n)


__all__ = ["JobObserver", "Lease", "Worker"]
