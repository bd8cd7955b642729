"""The solver worker: claims queued jobs from the database, runs them, records the outcome.

``microclear serve`` runs it on threads inside the API process; ``microclear worker``
runs it on its own (several processes may share one database: a job is claimed by an
atomic ``UPDATE … WHERE status = 'queued'``).  Each job uses short units of work around
the solve; everything the solve needs is frozen into plain values first.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import uuid
from collections.abc import Callable
from typing import Any

import solver

from . import clearing, progress
from . import repository as repo
from .config import Settings
from .db import SessionFactory, unit_of_work
from .models import ShapingResult, utcnow
from .problems import ProblemError

log = logging.getLogger("microclear.worker")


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
    ) -> None:
        self.factory = factory
        self.settings = settings
        self.threads = threads or settings.worker_threads
        self.on_done = on_done
        self.id = f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"
        self._stop = threading.Event()
        self._wake = threading.Condition()
        self._pending = 0
        self._threads: list[threading.Thread] = []

    # --- lifecycle ---------------------------------------------------------------------

    def start(self) -> None:
        self._stop.clear()
        self.recover_orphans()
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
        with unit_of_work(self.factory) as session:
            n = repo.requeue_running_jobs(session, self.id)
        if n:
            log.info("worker %s requeued %d unfinished job(s)", self.id, n)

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
                if run is not None:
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
            job = repo.claim_next_job(session, name or self.id)
            if job is None:
                return False
            job_id, kind, payload = job.id, job.kind, dict(job.payload)
        log.info("job %d (%s) claimed by %s", job_id, kind, name or self.id)
        try:
            if kind == "clear":
                self.execute_clear(job_id, int(payload["clearing_run_id"]))
            elif kind == "delta_max":
                self.execute_delta_max(job_id, payload)
            else:
                self._fail(job_id, ProblemError(500, "internal", f"unknown job kind {kind!r}"), run_id=None)
        except clearing.JobCancelledError:
            with unit_of_work(self.factory) as session:
                job = repo.get_job(session, job_id)
                if job is not None:
                    repo.finish_job(session, job, status="queued")
                run = repo.run_for_job(session, job_id)
                if run is not None:
                    repo.mark_run(session, run, status="queued")
            log.info("job %d requeued (worker stopping)", job_id)
            return True
        except Exception as exc:
            log.exception("job %d failed unexpectedly", job_id)
            run_id = payload.get("clearing_run_id")
            self._fail(
                job_id,
                ProblemError(500, "internal", f"the worker failed: {type(exc).__name__}"),
                run_id=int(run_id) if run_id is not None else None,
            )
        if self.on_done is not None:
            self.on_done(job_id)
        return True

    def _fail(
        self, job_id: int, problem: ProblemError, *, run_id: int | None, snapshot: dict[str, Any] | None = None
    ) -> None:
        body = problem.to_dict()
        with unit_of_work(self.factory) as session:
            job = repo.get_job(session, job_id)
            if job is not None:
                repo.finish_job(session, job, status="failed", error=body)
            run = repo.get_run(session, run_id) if run_id is not None else None
            if run is not None:
                run.status = "failed"
                run.failure = body
                run.finished_at = utcnow()
                if snapshot is not None:
                    run.snapshot = snapshot
                    run.snapshot_hash = clearing.sha256_of(snapshot)
                repo.flush(session)

    def _shaping_options(self) -> dict[str, Any]:
        return {
            "steps": self.settings.bisection_steps,
            "initial_upper": self.settings.bisection_initial_upper,
            "engine": self.settings.solver_engine,
        }

    def _record_shaping(
        self,
        session: Any,
        *,
        community_id: int,
        job_id: int,
        result: solver.ShapingResult,
        fingerprint: str,
        apply: bool,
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
                result={**result.to_dict(), "options": self._shaping_options() if result.method == "bisection" else {}},
            ),
        )
        if apply:
            community = repo.get_community(session, community_id)
            if community is not None:
                repo.set_cap(
                    session, community, delta_max=result.delta_max, method=result.method, fingerprint=fingerprint
                )
        return row

    def execute_delta_max(self, job_id: int, payload: dict[str, Any]) -> None:
        inputs = payload["inputs"]
        community_id = int(inputs["community"]["id"])
        try:
            result = clearing.compute_delta_max(
                inputs,
                payload["method"],
                **self._shaping_options(),
                should_stop=lambda: self.stopping,
                on_progress=progress.bisection_recorder(
                    self.factory, job_id, price_cap=inputs["community"]["price_cap"]
                ),
            )
        except solver.SolverError as exc:
            self._fail(job_id, clearing.problem_from_solver_error(exc, context="δ_max"), run_id=None)
            return
        with unit_of_work(self.factory) as session:
            row = self._record_shaping(
                session,
                community_id=community_id,
                job_id=job_id,
                result=result,
                fingerprint=inputs["fingerprint"],
                apply=bool(payload["apply"]),
            )
            job = repo.get_job(session, job_id)
            if job is not None:
                repo.finish_job(session, job, status="succeeded", result={"shaping_result_id": row.id})
        log.info("job %d: δ_max = %.6g by %s", job_id, result.delta_max, result.method)

    def execute_clear(self, job_id: int, run_id: int) -> None:
        with unit_of_work(self.factory) as session:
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
        if cap is not None and cap["fingerprint"] != inputs["fingerprint"]:
            # the inputs the cap was computed from changed: recompute it with the method last used
            try:
                shaped = clearing.compute_delta_max(
                    inputs,
                    cap["method"],
                    **self._shaping_options(),
                    should_stop=lambda: self.stopping,
                    on_progress=progress.bisection_recorder(
                        self.factory, job_id, phase="recomputing cap", price_cap=inputs["community"]["price_cap"]
                    ),
                )
            except solver.SolverError as exc:
                self._fail(
                    job_id,
                    clearing.problem_from_solver_error(exc, context="recomputing the shaping cap"),
                    run_id=run_id,
                )
                return
            with unit_of_work(self.factory) as session:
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
            result = clearing.solve_snapshot(snapshot)
        except solver.SolverError as exc:
            self._fail(job_id, clearing.problem_from_solver_error(exc), run_id=run_id, snapshot=snapshot)
            return
        snapshot["solver"]["engine"] = result.solver.engine
        results = result.to_dict()
        capped = [
            {"agent_id": a["id"], "name": a["name"], "submitted": a["q_submitted"], "used": a["q_norm_used"]}
            for a in snapshot["agents"]
            if a["capped"]
        ]
        with unit_of_work(self.factory) as session:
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


__all__ = ["Worker"]
