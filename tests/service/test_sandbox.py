"""The solve pool (service/sandbox.py): each limit ends its call, the child is replaced, the
pool keeps serving; values, exceptions and events cross the pipe."""

from __future__ import annotations

import pickle
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest

from service.problems import ProblemError
from service.sandbox import Emit, Limits, ResourcesExceeded, SolvePool, Stopped, WallTimeExceeded


def allocate(emit: Emit, n: int) -> float:
    emit("allocating", n)
    return float(np.ones(n).sum())


def spin(emit: Emit) -> None:
    x = 0
    while True:
        x += 1


def block(emit: Emit) -> None:
    threading.Event().wait()


def loaded(emit: Emit, names: list[str]) -> list[str]:
    import sys

    return [name for name in names if name in sys.modules]


def refuse(emit: Emit) -> None:
    raise ProblemError(422, "invalid-market", "agent 'b1': H is not SPD", rule="positive_definite", agent="b1")


@pytest.fixture(scope="module")
def pool() -> Iterator[SolvePool]:
    p = SolvePool(1, Limits(memory_bytes=256 * 2**20, cpu_seconds=1))
    p.start()
    yield p
    p.stop()


def test_a_value_and_its_events_come_back(pool: SolvePool) -> None:
    events: list[tuple[object, ...]] = []
    assert pool.run(allocate, 1000, on_event=events.append) == 1000.0
    assert events == [("allocating", 1000)]


def test_a_child_starts_with_the_solver_and_cvxpy_imported(pool: SolvePool) -> None:
    """The solver imports cvxpy only for the reference engine (a fallback of any clearing); the
    pool's forkserver preloads it, so a job that falls back pays no import and the memory
    allowance is on top of it."""
    assert pool.run(loaded, ["solver", "solver.welfare", "cvxpy"]) == ["solver", "solver.welfare", "cvxpy"]


def test_a_child_loads_no_database_layer_nor_web_framework(pool: SolvePool) -> None:
    """A job's compute step takes plain values (service.domain.compute): the forkserver's preload
    leaves out SQLAlchemy, the ORM and the web layer, which no child uses."""
    heavy = ["sqlalchemy", "alembic", "fastapi", "uvicorn", "service.store.models", "service.domain.handlers"]
    assert pool.run(loaded, ["service.domain.compute", *heavy]) == ["service.domain.compute"]


def test_a_problem_raised_in_the_child_is_raised_in_the_parent_whole(pool: SolvePool) -> None:
    with pytest.raises(ProblemError) as caught:
        pool.run(refuse)
    assert caught.value.to_dict() == refuse_problem().to_dict()
    assert pickle.loads(pickle.dumps(refuse_problem())).to_dict() == refuse_problem().to_dict()


def refuse_problem() -> ProblemError:
    return ProblemError(422, "invalid-market", "agent 'b1': H is not SPD", rule="positive_definite", agent="b1")


def test_an_allocation_over_the_memory_allowance_fails_that_call_only(pool: SolvePool) -> None:
    before = pool.pids()
    with pytest.raises(ResourcesExceeded) as caught:
        pool.run(allocate, 2**30 // 8 * 2)  # 2 GiB of float64 under a 256 MiB allowance
    assert caught.value.resource == "memory"
    assert pool.run(allocate, 10**6) == 10**6  # a fresh child, well within it
    assert pool.pids() != before


def test_a_runaway_loop_ends_at_its_cpu_time(pool: SolvePool) -> None:
    with pytest.raises(ResourcesExceeded) as caught:
        pool.run(spin)
    assert caught.value.resource == "cpu"
    assert pool.run(allocate, 10) == 10.0


@pytest.mark.serial
def test_the_wall_clock_limit_kills_a_call_that_never_returns(pool: SolvePool) -> None:
    started = time.monotonic()
    with pytest.raises(WallTimeExceeded) as caught:
        pool.run(block, wall_seconds=0.5)
    assert caught.value.limit == 0.5
    assert time.monotonic() - started < 0.5 + 5.0  # a generous bound: the poll is 0.1 s
    assert pool.run(allocate, 10) == 10.0


def test_a_stop_signal_abandons_the_call_and_frees_its_child(pool: SolvePool) -> None:
    with pytest.raises(Stopped):  # the worker is stopping: the call that never returns is abandoned
        pool.run(block, should_stop=lambda: True)
    assert pool.run(allocate, 10) == 10.0
