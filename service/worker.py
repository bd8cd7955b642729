"""The solver worker: claims queued jobs from the database, runs them, records the outcome.

``microclear serve`` runs it on threads inside the API process; ``microclear worker``
runs it on its own; several processes may share one database.

A claim (:func:`service.store.repository.claim_next_job`: ``FOR UPDATE SKIP LOCKED`` on
PostgreSQL, ``BEGIN IMMEDIATE`` on SQLite) gives the job a lease: a fencing token and an
expiry that a heartbeat thread renews every ``heartbeat_seconds``.  A worker that dies
stops renewing; once the lease expires another worker claims the job again.  Every write
of a job's outcome first checks, in the same transaction, that the token still holds the
lease (:func:`service.store.repository.fence`), so a worker that lost its lease writes nothing
and a job yields one result.  Each job uses short units of work around the solve;
everything the solve needs is frozen into plain values first.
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

from sqlalchemy.orm import Session

import service.bridge as clearing
import service.domain.progress as progress
import service.store.repository as repo
import solver
from service.config import Settings
from service.problems import ProblemError
from service.store.db import SessionFactory, unit_of_work
from service.store.models import ShapingResult, utcnow

log = logging.getLogger("microclear.worker")


class JobObserver(Protocol):
    """Receives job timings and solver iterations (the API's /metrics)."""

    def job_finished(self, kind: str, status: str, seconds: float) -> None: ...

    def solver_iterations(self, kind: str, iterations: int) -> None: ...


@dataclass(frozen=True)
class _Opened:
    """A clearing run marked running: its frozen inputs and the cap in force."""

    inputs: dict[str, Any]
    cap: dict[str, Any] | None


@dataclass
class Lease:
    """A claimed job: its fencing token; ``lost`` is set when a heartbeat finds it taken."""

    job_id: int
    token: str
    lost: threading.Event = field(default_factory=threading.Event)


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
    ) -> None:
        self.factory = factory
        self.settings = settings
        self.threads = threads or settings.worker_threads
        self.on_done = on_done
        self.observer = observer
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

    # --- lifecycle ---------------------------------------------------------------------

    def start(self) -> None:
        self._stop.clear()
        self.recover_orphans()
        self.heartbeat()
        self._heartbeat_thread = threading.Thread(
            target=self._heartbeat_loop, name="microclear-worker-heartbeat", daemon=True
        )
        self._heartbeat_thread.start()
        for i in range(self.threads):
            t = threading.Thread(
                target=self._loop, args=(f"{self.id}/{i}",), name=f"microclear-worker-{i}", daemon=True
            )
            t.start()
            self._threads.append(t)
        log.info("worker %s started with %d thread(s)", self.id, self.threads)

    def stop(self, timeout: float = 30.0) -> None:
        """Stop claiming; a running bisection stops at its next step and its job is requeued."""
        self._stop.set()
        self.wake()
        for t in self._threads:
            t.join(timeout)
        self._threads.clear()
        if self._heartbeat_thread is not None:
            self._heartbeat_thread.join(timeout)
            self._heartbeat_thread = None
        with unit_of_work(self.factory) as session:
            n = repo.requeue_running_jobs(session, self.id)
            repo.forget_worker(session, self.id)
        if n:
            log.info("worker %s requeued %d unfinished job(s)", self.id, n)

    @property
    def alive(self) -> bool:
        """Every loop thread runs and the last heartbeat is recent."""
        if not self._threads or not all(t.is_alive() for t in self._threads):
            return False
        return self.last_beat is not None and time.monotonic() - self.last_beat < 3 * self.settings.heartbeat_seconds

    # --- leases ------------------------------------------------------------------------

    def heartbeat(self) -> None:
        """Renew the lease of every job this process runs and record that it is alive."""
        with self._held_lock:
            held = list(self._held.values())
        with unit_of_work(self.factory) as session:
            repo.beat(session, self.id, host=socket.gethostname(), pid=os.getpid(), threads=self.threads)
            for lease in held:
                if not repo.renew_lease(session, lease.job_id, lease.token, lease_seconds=self.settings.lease_seconds):
                    log.warning("job %d: lease lost (another worker claimed it); abandoning it", lease.job_id)
                    lease.lost.set()
        self.last_beat = time.monotonic()

    def _heartbeat_loop(self) -> None:
        while not self._stop.wait(self.settings.heartbeat_seconds):
            try:
                self.heartbeat()
            except Exception:  # a database hiccup: the next beat tries again
                log.exception("worker %s: heartbeat failed", self.id)

    @contextmanager
    def _fenced(self, lease: Lease) -> Iterator[Any]:
        """A unit of work that writes only while ``lease`` still holds the job."""
        with unit_of_work(self.factory) as session:
            repo.fence(session, lease.job_id, lease.token, lease_seconds=self.settings.lease_seconds)
            yield session

    def _should_stop(self, lease: Lease) -> Callable[[], bool]:
        return lambda: self.stopping or lease.lost.is_set()

    def recover_orphans(self) -> int:
        """Requeue jobs left ``running`` by a worker process of this host that no longer exists."""
        host = socket.gethostname()
        n = 0
        with unit_of_work(self.factory) as session:
            for job in repo.running_jobs(session):
                parts = (job.worker or "").split(":")
                if len(parts) < 3 or parts[0] != host or not parts[1].isdigit() or _alive(int(parts[1])):
                    continue
                repo.finish_job(session, job, status="queued")
                run = repo.run_for_job(session, job.id)
                if run is not None and run.status == "running":
                    repo.mark_run(session, run, status="queued")
                n += 1
        if n:
            log.warning("requeued %d job(s) left running by a stopped worker", n)
        return n

    def wake(self) -> None:
        """A job was queued: look now instead of at the next poll."""
        with self._wake:
            self._pending += 1
            self._wake.notify_all()

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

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

    # --- jobs --------------------------------------------------------------------------

    def run_once(self, name: str | None = None) -> bool:
        """Claim and execute one job; False when the queue is empty."""
        with unit_of_work(self.factory) as session:
            job = repo.claim_next_job(session, name or self.id, lease_seconds=self.settings.lease_seconds)
            if job is None:
                return False
            assert job.lease_token is not None
            job_id, kind, payload, attempts = job.id, job.kind, dict(job.payload), job.attempts
            lease = Lease(job_id, job.lease_token)
            opened: _Opened | None = None
            if kind == "clear" and attempts <= self.settings.max_attempts:
                # start the run in the claim's transaction: one write fewer per clearing
                # (a run that is gone fails the job below, through the fenced path)
                with contextlib.suppress(LookupError):
                    opened = self._open_run(session, job_id, int(payload["clearing_run_id"]))
        log.info("job %d (%s) claimed by %s (attempt %d)", job_id, kind, name or self.id, attempts)
        with self._held_lock:
            self._held[job_id] = lease
        started = time.monotonic()
        run_id = payload.get("clearing_run_id")
        outcome = "failed"
        try:
            if attempts > self.settings.max_attempts:
                self._fail(
                    lease,
                    ProblemError(
                        503,
                        "worker-lost",
                        f"job {job_id} was started {attempts - 1} times and its worker never finished it; giving up",
                        attempts=attempts - 1,
                    ),
                    run_id=int(run_id) if run_id is not None else None,
                )
            elif kind == "clear":
                outcome = self.execute_clear(lease, int(payload["clearing_run_id"]), opened=opened)
            elif kind == "delta_max":
                outcome = self.execute_delta_max(lease, payload)
            else:
                self._fail(lease, ProblemError(500, "internal", f"unknown job kind {kind!r}"), run_id=None)
        except clearing.JobCancelledError:
            outcome = "requeued"
            self._requeue(lease)
        except repo.LeaseLostError:
            outcome = "lost"
            log.warning("job %d: lease lost before its outcome was written; another worker owns it", job_id)
        except Exception as exc:
            log.exception("job %d failed unexpectedly", job_id)
            try:
                self._fail(
                    lease,
                    ProblemError(500, "internal", f"the worker failed: {type(exc).__name__}"),
                    run_id=int(run_id) if run_id is not None else None,
                )
            except repo.LeaseLostError:
                outcome = "lost"
        finally:
            with self._held_lock:
                self._held.pop(job_id, None)
        if self.observer is not None and outcome in ("succeeded", "failed"):
            self.observer.job_finished(kind, outcome, time.monotonic() - started)
        if self.on_done is not None:
            self.on_done(job_id)
        return True

    def _requeue(self, lease: Lease) -> None:
        """Put a job this worker stopped back in the queue (unless its lease was lost)."""
        if not lease.lost.is_set():
            try:
                with self._fenced(lease) as session:
                    job = repo.get_job(session, lease.job_id)
                    if job is not None:
                        repo.finish_job(session, job, status="queued")
                    run = repo.run_for_job(session, lease.job_id)
                    if run is not None:
                        repo.mark_run(session, run, status="queued")
                log.info("job %d requeued (worker stopping)", lease.job_id)
                return
            except repo.LeaseLostError:
                pass
        log.info("job %d abandoned: its lease was lost", lease.job_id)

    def _fail(
        self, lease: Lease, problem: ProblemError, *, run_id: int | None, snapshot: dict[str, Any] | None = None
    ) -> None:
        body = problem.to_dict()
        with self._fenced(lease) as session:
            job = repo.get_job(session, lease.job_id)
            if job is not None:
                repo.finish_job(session, job, status="failed", error=body)
            run = repo.get_run(session, run_id) if run_id is not None else None
            if run is not None:
                run.status = "failed"
                run.failure = body
                run.results = None
                run.max_price = None
                run.finished_at = utcnow()
                if snapshot is not None:
                    run.snapshot = snapshot
                    run.snapshot_hash = clearing.sha256_of(snapshot)
                repo.flush(session)

    def _shaping_options(self, steps: int | None = None) -> dict[str, Any]:
        return {
            "steps": steps or self.settings.bisection_steps,
            "initial_upper": self.settings.bisection_initial_upper,
            "engine": self.settings.solver_engine,
        }

    def _iterations(self, kind: str, n: int) -> None:
        if self.observer is not None:
            self.observer.solver_iterations(kind, n)

    def _record_shaping(
        self,
        session: Any,
        *,
        community_id: int,
        job_id: int,
        result: solver.ShapingResult,
        fingerprint: str,
        apply: bool,
        steps: int | None = None,
    ) -> ShapingResult:
        row = repo.add_shaping_result(
            session,
            ShapingResult(
                community_id=community_id,
                job_id=job_id,
                method=result.method,
                delta_max=result.delta_max,
                applied=apply,
                fingerprint=fingerprint,
                result={
                    **result.to_dict(),
                    "options": self._shaping_options(steps) if result.method == "bisection" else {},
                },
            ),
        )
        if apply:
            community = repo.get_community(session, community_id)
            if community is not None:
                repo.set_cap(
                    session, community, delta_max=result.delta_max, method=result.method, fingerprint=fingerprint
                )
        return row

    def execute_delta_max(self, lease: Lease, payload: dict[str, Any]) -> str:
        """Compute δ_max; returns the job's outcome (``succeeded`` or ``failed``)."""
        job_id = lease.job_id
        steps = payload.get("steps")
        inputs = payload["inputs"]
        community_id = int(inputs["community"]["id"])
        try:
            result = clearing.compute_delta_max(
                inputs,
                payload["method"],
                **self._shaping_options(steps),
                should_stop=self._should_stop(lease),
                on_progress=progress.bisection_recorder(
                    self.factory, job_id, price_cap=inputs["community"]["price_cap"]
                ),
                time_limit=self.settings.solver_time_limit_seconds,
            )
        except solver.SolverError as exc:
            self._fail(lease, clearing.problem_from_solver_error(exc, context="δ_max"), run_id=None)
            return "failed"
        self._iterations("delta_max", result.iterations)
        with self._fenced(lease) as session:
            row = self._record_shaping(
                session,
                community_id=community_id,
                job_id=job_id,
                result=result,
                fingerprint=inputs["fingerprint"],
                apply=bool(payload["apply"]),
                steps=steps,
            )
            job = repo.get_job(session, job_id)
            if job is not None:
                repo.finish_job(session, job, status="succeeded", result={"shaping_result_id": row.id})
        log.info("job %d: δ_max = %.6g by %s", job_id, result.delta_max, result.method)
        return "succeeded"

    @staticmethod
    def _open_run(session: Session, job_id: int, run_id: int) -> _Opened:
        """Mark the run running; its frozen inputs and the community's current cap."""
        run = repo.get_run(session, run_id)
        if run is None:
            raise LookupError(f"clearing run {run_id} is gone")
        repo.mark_run(session, run, status="running", started_at=utcnow())
        inputs = run.snapshot.get("inputs") or run.snapshot
        community = repo.get_community(session, run.community_id)
        cap: dict[str, Any] | None = None
        if community is not None and community.cap_delta_max is not None and community.cap_method is not None:
            cap = {
                "delta_max": community.cap_delta_max,
                "method": community.cap_method,
                "fingerprint": community.cap_fingerprint,
                "recomputed": False,
            }
        recorded = repo.shaping_for_job(session, job_id)
        if recorded is not None and cap is not None and recorded.fingerprint == inputs["fingerprint"]:
            # an earlier attempt of this job already recomputed the cap (its worker died after)
            cap = {**cap, "recomputed": True}
        return _Opened(inputs, cap)

    def execute_clear(self, lease: Lease, run_id: int, *, opened: _Opened | None = None) -> str:
        """Clear a run's frozen inputs; returns the job's outcome (``succeeded`` or ``failed``).

        ``opened``: the run was already started in the transaction that claimed the job
        (:meth:`run_once`); otherwise it is started here, fenced on the lease.
        """
        job_id = lease.job_id
        if opened is None:
            with self._fenced(lease) as session:
                opened = self._open_run(session, job_id, run_id)
        inputs, cap = opened.inputs, opened.cap
        if cap is not None and cap["fingerprint"] != inputs["fingerprint"]:
            # the inputs the cap was computed from changed: recompute it with the method last used
            try:
                shaped = clearing.compute_delta_max(
                    inputs,
                    cap["method"],
                    **self._shaping_options(),
                    should_stop=self._should_stop(lease),
                    on_progress=progress.bisection_recorder(
                        self.factory, job_id, phase="recomputing cap", price_cap=inputs["community"]["price_cap"]
                    ),
                    time_limit=self.settings.solver_time_limit_seconds,
                )
            except solver.SolverError as exc:
                self._fail(
                    lease,
                    clearing.problem_from_solver_error(exc, context="recomputing the shaping cap"),
                    run_id=run_id,
                )
                return "failed"
            self._iterations("delta_max", shaped.iterations)
            with self._fenced(lease) as session:
                self._record_shaping(
                    session,
                    community_id=int(inputs["community"]["id"]),
                    job_id=job_id,
                    result=shaped,
                    fingerprint=inputs["fingerprint"],
                    apply=True,
                )
            cap = {
                "delta_max": shaped.delta_max,
                "method": shaped.method,
                "fingerprint": inputs["fingerprint"],
                "recomputed": True,
            }
        snapshot = clearing.build_snapshot(inputs, cap, engine=self.settings.solver_engine)
        try:
            result = clearing.solve_snapshot(snapshot, time_limit=self.settings.solver_time_limit_seconds)
        except solver.SolverError as exc:
            self._fail(lease, clearing.problem_from_solver_error(exc), run_id=run_id, snapshot=snapshot)
            return "failed"
        self._iterations("clear", result.solver.iterations)
        snapshot["solver"]["engine"] = result.solver.engine
        results = result.to_dict()
        capped = [
            {"agent_id": a["id"], "name": a["name"], "submitted": a["q_submitted"], "used": a["q_norm_used"]}
            for a in snapshot["agents"]
            if a["capped"]
        ]
        with self._fenced(lease) as session:
            run = repo.get_run(session, run_id)
            if run is None:
                raise LookupError(f"clearing run {run_id} is gone")
            run.snapshot = snapshot
            run.snapshot_hash = clearing.sha256_of(snapshot)
            run.results = results
            run.max_price = result.max_price
            run.cap_applied = cap["delta_max"] if cap else None
            run.capped_agents = capped
            run.within_cap = result.within_cap
            run.status = "succeeded"
            run.finished_at = utcnow()
            job = repo.get_job(session, job_id)
            if job is not None:
                repo.finish_job(session, job, status="succeeded", result={"clearing_run_id": run_id})
        log.info("job %d: run %d cleared, max price %.6g", job_id, run_id, result.max_price)
        return "succeeded"


__all__ = ["Worker"]
