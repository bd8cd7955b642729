"""The job queue: leases, reclaiming an expired lease, fencing a worker that lost it, giving up."""

from __future__ import annotations

from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest

import solver
from microclear_client.enums import JobKind, JobStatus
from service import bridge, clock
from service.domain import runs as jobs
from service.domain.compute import PreparedClear, RunFrame
from service.domain.handlers import HANDLERS
from service.store import db, queue
from service.store import repository as repo
from service.worker import Lease, Worker

from .conftest import ADMIN, paper_community, worker_settings


@pytest.fixture
def manual() -> Iterator[clock.ManualClock]:
    """The service's clock, advanced by the test: a lease expires when the test says, never by waiting."""
    now = clock.ManualClock(datetime.now(UTC).replace(microsecond=0))
    previous = clock.use(now)
    yield now
    clock.use(previous)


def test_queue_expired_lease_is_reclaimed_and_the_old_owner_is_fenced_out(
    factory: db.SessionFactory, manual: clock.ManualClock
) -> None:
    cid = paper_community(factory)
    with db.unit_of_work(factory) as s:
        run_id, job_id = jobs.submit_clear(s, ADMIN, cid)
    with db.unit_of_work(factory) as s:
        first = queue.claim(s, "a", lease_seconds=30)
        assert first is not None and first.id == job_id and first.attempts == 1
        old = first.lease_token
        assert old is not None
    manual.advance(timedelta(seconds=29))
    with db.unit_of_work(factory) as s:
        assert queue.claim(s, "b", lease_seconds=30) is None  # still leased
    manual.advance(timedelta(seconds=2))  # 31 s after the claim: the lease has expired
    with db.unit_of_work(factory) as s:
        second = queue.claim(s, "b", lease_seconds=30)
        assert second is not None and second.id == job_id and second.attempts == 2
        assert second.lease_token != old
    # the first worker, back from a pause, may not write its outcome
    stale = Worker(factory, worker_settings())
    with pytest.raises(queue.LeaseLostError):
        stale.fail(
            Lease(job_id, old),
            HANDLERS[JobKind.CLEAR],
            None,
            bridge.problem_from_solver_error(solver.NumericalError("x")),
        )
    with db.unit_of_work(factory) as s:
        assert queue.job_status(s, job_id) == "running"
        assert jobs.read_run(s, ADMIN, run_id).status == "queued"


def test_queue_worker_that_lost_its_lease_writes_nothing(factory: db.SessionFactory) -> None:
    cid = paper_community(factory)
    with db.unit_of_work(factory) as s:
        run_id, job_id = jobs.submit_clear(s, ADMIN, cid)
        job = queue.claim(s, "a", lease_seconds=30)
        assert job is not None and job.lease_token is not None
        lease = Lease(job_id, job.lease_token)
        run = repo.get_run(s, run_id)
        assert run is not None
        prepared = PreparedClear.of(run_id, bridge.Snapshot.model_validate(run.snapshot), RunFrame.of(run))
    with db.unit_of_work(factory) as s:  # another worker took it over meanwhile
        j = queue.get_job(s, job_id)
        assert j is not None
        j.lease_token = "someone-else"
    worker = Worker(factory, worker_settings())
    with pytest.raises(queue.LeaseLostError):
        worker._execute(lease, HANDLERS[JobKind.CLEAR], prepared)
    with db.unit_of_work(factory) as s:
        run = repo.get_run(s, run_id)
        assert run is not None and run.results is None and run.status == "queued"


def test_queue_a_job_whose_worker_keeps_dying_fails_with_worker_lost(
    factory: db.SessionFactory, manual: clock.ManualClock
) -> None:
    cid = paper_community(factory)
    with db.unit_of_work(factory) as s:
        run_id, job_id = jobs.submit_clear(s, ADMIN, cid)
    for _ in range(2):  # two claims by workers that died (their leases expire unrenewed)
        with db.unit_of_work(factory) as s:
            assert queue.claim(s, "dead", lease_seconds=30) is not None
        manual.advance(timedelta(seconds=31))
    Worker(factory, worker_settings(max_attempts=2)).run_once()
    with db.unit_of_work(factory) as s:
        run = jobs.read_run(s, ADMIN, run_id)
        assert queue.job_status(s, job_id) == "failed"
    assert run.status == "failed" and run.failure is not None
    assert run.failure["type"].endswith("/worker-lost") and run.failure["attempts"] == 2


def test_queue_heartbeat_renews_leases_and_records_the_worker(
    factory: db.SessionFactory, manual: clock.ManualClock
) -> None:
    cid = paper_community(factory)
    with db.unit_of_work(factory) as s:
        _, job_id = jobs.submit_clear(s, ADMIN, cid)
        job = queue.claim(s, "w", lease_seconds=30)
        assert job is not None and job.lease_token is not None
        token, claimed_at = job.lease_token, manual.now()
    worker = Worker(factory, worker_settings(lease_seconds=30, isolate_solves=False))
    worker.start()  # its first heartbeat is taken before start returns
    try:
        assert worker.alive
        with factory() as s:
            assert queue.last_worker_beat(s) is not None
        worker._held[job_id] = Lease(job_id, token)  # as if one of its threads ran the job
        manual.advance(timedelta(seconds=25))
        worker.heartbeat()  # what its heartbeat thread does every heartbeat_seconds
        with factory() as s:
            renewed = queue.get_job(s, job_id)
            assert renewed is not None and renewed.lease_expires_at is not None
            assert renewed.lease_expires_at == claimed_at + timedelta(seconds=55)  # 30 s from the beat
        manual.advance(timedelta(seconds=10))  # past the first lease: still held
        with db.unit_of_work(factory) as s:
            assert queue.claim(s, "other", lease_seconds=30) is None
        worker._held.pop(job_id)
    finally:
        worker.stop()
    with factory() as s:
        assert queue.last_worker_beat(s) is None  # a stopped worker is forgotten


def test_queue_non_optimal_result_is_never_stored_as_a_price(paper_finite_path: Path) -> None:
    import dataclasses

    result = solver.clear(solver.load_market(str(paper_finite_path)))
    assert bridge.require_optimal(result) is result
    inaccurate = dataclasses.replace(result, solver=dataclasses.replace(result.solver, status="optimal_inaccurate"))
    with pytest.raises(solver.NumericalError) as err:
        bridge.require_optimal(inaccurate)
    assert err.value.status == "optimal_inaccurate"


def test_queue_communities_take_turns_so_a_backlog_never_holds_back_another(factory: db.SessionFactory) -> None:
    """Fair claiming (issue 14, finding 3): with A's backlog of five queued first and one job of B,
    a single worker serves A, then B, then the rest of A — not all of A before B."""
    a, b = paper_community(factory), paper_community(factory)
    with db.unit_of_work(factory) as s:
        backlog = [queue.enqueue(s, kind=JobKind.DELTA_MAX, community_id=a, payload={}).id for _ in range(5)]
        other = queue.enqueue(s, kind=JobKind.DELTA_MAX, community_id=b, payload={}).id
    order = []
    for _ in range(6):
        with db.unit_of_work(factory) as s:
            job = queue.claim(s, "w", lease_seconds=30)
            assert job is not None and job.lease_token is not None
            order.append(job.id)
            queue.finish(s, job, status=JobStatus.SUCCEEDED, result={})
    assert order == [backlog[0], other, *backlog[1:]]
