"""Solves in child processes with hard limits: a pool the worker starts, each child warm.

A job's compute step (:meth:`service.domain.handlers.JobHandler.compute`: plain values in,
plain values out, no session) and a replay run in a child process of a :class:`SolvePool`,
never in the API or worker process itself, so an out-of-memory or runaway solve fails its
job and nothing else:

* **memory** — the child's address space is limited (``RLIMIT_AS``) to what it had when it
  started (the interpreter with numpy, scipy, cvxpy imported) plus ``memory_bytes``
  (``MICROCLEAR_SOLVE_MEMORY_BYTES``); an allocation beyond fails (``MemoryError``), the
  child exits and is replaced: :class:`ResourcesExceeded` (``resource = "memory"``);
* **CPU time** — each call may use ``cpu_seconds`` (``MICROCLEAR_SOLVE_CPU_SECONDS``) of CPU
  time (``RLIMIT_CPU``, reset per call); beyond, the kernel ends the child with SIGXCPU:
  :class:`ResourcesExceeded` (``resource = "cpu"``);
* **wall time** — the parent kills the child at the call's deadline, whatever the solve
  is doing (the δ_max bisection checks its own time limit only between evaluations):
  :class:`WallTimeExceeded`.

The children are forked from a ``forkserver`` that has imported the solver and the job
handlers, so no job pays for the imports; :meth:`SolvePool.start` starts them all and
waits until each answers.  A dead or killed child is replaced at once.  A call's events
(δ_max progress, solver iterations) come back over the call's pipe while it runs
(``emit`` in the child, ``on_event`` in the parent).
"""

from __future__ import annotations

import contextlib
import logging
import math
import multiprocessing
import os
import queue as queues
import resource
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from multiprocessing.connection import Connection, wait
from typing import TYPE_CHECKING, Any, TypeVar

from service.bulk import acyclic
from service.problems import ProblemError

if TYPE_CHECKING:
    from service.config import Settings

log = logging.getLogger("microclear.sandbox")

T = TypeVar("T")
#: emit(*event): send an event to the parent while a call runs
Emit = Callable[..., None]

#: modules the forkserver imports once, so that no child (and no job) imports them
# solver.welfare: cvxpy, which the solver imports only for the reference engine (a fallback
# of any clearing), so that no job pays for it and the memory limit counts it as the start's
PRELOAD = ["service.domain.compute", "service.sandbox", "service.kernels", "solver.welfare"]
#: the exit status of a child whose allocation failed under its address-space limit
EXIT_MEMORY = 86
#: how often a waiting parent looks at its stop signal, seconds
POLL_SECONDS = 0.1


class SandboxError(Exception):
    """A call did not return: its child exceeded a limit, died or was stopped."""


class ResourcesExceeded(SandboxError):
    """The child ran out of its memory (``memory``) or CPU-time (``cpu``) allowance."""

    def __init__(self, resource: str, limit: float | None, detail: str) -> None:
        super().__init__(detail)
        self.resource = resource
        self.limit = limit


class WallTimeExceeded(SandboxError):
    """The call ran past its wall-clock deadline and its child was killed."""

    def __init__(self, limit: float, elapsed: float) -> None:
        super().__init__(f"ran {elapsed:.1f} s, past its limit of {limit:g} s, and was stopped")
        self.limit = limit
        self.elapsed = elapsed


class ChildDied(SandboxError):
    """The child ended without an answer (a signal other than the limits', a crash)."""


class Stopped(SandboxError):
    """``should_stop`` said so: the child was killed and the call abandoned."""


class ChildFailed(SandboxError):
    """The call raised an exception that could not be sent back as itself."""


@dataclass(frozen=True)
class Limits:
    """A child's allowances: bytes of address space beyond its start, CPU seconds per call."""

    memory_bytes: int | None = None
    cpu_seconds: float | None = None


# --- the child ---------------------------------------------------------------------------


def _address_space() -> int | None:
    """The process's virtual memory size in bytes (Linux), None where /proc is not there."""
    try:
        with open("/proc/self/statm", encoding="ascii") as f:
            return int(f.read().split()[0]) * os.sysconf("SC_PAGE_SIZE")
    except (OSError, ValueError, IndexError):
        return None


def _cpu_used() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _warm_blas() -> None:
    """One GEMM and one Cholesky, on all threads and on one (as a solve runs them), before the memory
    limit: OpenBLAS allocates its work buffers on first use and, if that fails under the limit,
    calls exit(1) itself — a solve over its allowance must fail in numpy (MemoryError), not there."""
    import numpy as np

    from solver.kernels import one_blas_thread

    a = np.ones((256, 256)) / 256.0
    spd = a @ a.T + np.eye(256)
    np.linalg.cholesky(spd)
    with one_blas_thread():
        np.linalg.cholesky(a @ a.T + np.eye(256))


def _child_main(conn: Connection, limits: Limits) -> None:
    """Serve calls from ``conn`` until it closes: ``(fn, args)`` → ``("done", value)`` or
    ``("raised", exc)``, with ``("event", ...)`` messages while ``fn`` runs."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when a child ends
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    # the compiled kernels (when numba is installed), loaded in the forkserver and inherited here:
    # before any call, and before the memory limit counts them
    import service.kernels  # noqa: F401

    _warm_blas()
    from solver.allocator import retain_freed_memory

    retain_freed_memory()  # each evaluation's arrays reuse the last one's memory (solver.allocator)

    if limits.memory_bytes is not None:
        base = _address_space() or 0
        hard = resource.getrlimit(resource.RLIMIT_AS)[1]
        soft = base + limits.memory_bytes
        if hard != resource.RLIM_INFINITY:
            soft = min(soft, hard)
        resource.setrlimit(resource.RLIMIT_AS, (soft, hard))

    def emit(*event: Any) -> None:
        conn.send(("event", event))

    while True:
        try:
            message = conn.recv()
        except (EOFError, OSError):
            return
        except MemoryError:  # the call's arguments alone are over the allowance
            os._exit(EXIT_MEMORY)
        if message == "ping":
            conn.send(("pong", os.getpid()))
            continue
        fn, args = message
        if limits.cpu_seconds is not None:
            hard = resource.getrlimit(resource.RLIMIT_CPU)[1]
            soft = math.ceil(_cpu_used() + limits.cpu_seconds)
            if hard != resource.RLIM_INFINITY:
                soft = min(soft, hard)
            resource.setrlimit(resource.RLIMIT_CPU, (soft, hard))
        try:
            reply: tuple[str, Any] = ("done", fn(emit, *args))
        except MemoryError:
            os._exit(EXIT_MEMORY)  # the heap may be in pieces: a fresh child takes the next call
        except Exception as exc:
            reply = ("raised", exc)
        try:
            conn.send(reply)
        except MemoryError:
            os._exit(EXIT_MEMORY)
        except Exception as exc:  # the value or exception does not pickle
            conn.send(("failed", f"{type(exc).__name__}: {exc} (sending {type(reply[1]).__name__})"))


def _ping(emit: Emit) -> int:
    return os.getpid()


# --- the parent --------------------------------------------------------------------------


class _Child:
    """One child process and the parent's end of its pipe."""

    def __init__(self, ctx: Any, limits: Limits) -> None:
        parent, child = ctx.Pipe(duplex=True)
        self.process = ctx.Process(target=_child_main, args=(child, limits), name="microclear-solve", daemon=True)
        self.process.start()
        child.close()
        self.conn: Connection = parent

    def alive(self) -> bool:
        return bool(self.process.is_alive())

    def kill(self) -> None:
        with contextlib.suppress(Exception):
            self.process.kill()
        self.process.join(10)
        self.conn.close()

    def close(self) -> None:
        with contextlib.suppress(OSError):
            self.conn.close()
        self.process.join(5)
        if self.process.is_alive():
            self.kill()


class SolvePool:
    """``size`` warm child processes with ``limits``; :meth:`run` calls a function in one of them.

    Thread-safe: each call takes a free child (waiting for one), so at most ``size`` calls run
    at once.  Children start lazily when :meth:`start` was not called.
    """

    def __init__(self, size: int, limits: Limits, *, method: str = "forkserver") -> None:
        if size < 1:
            raise ValueError("a solve pool needs at least one child")
        self.size = size
        self.limits = limits
        self._ctx = multiprocessing.get_context(method)
        if method == "forkserver":
            self._ctx.set_forkserver_preload(PRELOAD)
        self._free: queues.Queue[_Child | None] = queues.Queue()
        self._lock = threading.Lock()
        self._children: set[_Child] = set()
        self._closed = False
        for _ in range(size):
            self._free.put(None)  # a slot whose child is started on first use
        #: children started (first starts and replacements), for tests and logs
        self.started = 0

    def _new_child(self) -> _Child:
        child = _Child(self._ctx, self.limits)
        with self._lock:
            self._children.add(child)
            self.started += 1
        return child

    def _drop(self, child: _Child) -> None:
        child.kill()
        with self._lock:
            self._children.discard(child)

    def start(self) -> None:
        """Start every child now and wait until each answers (the imports are done before a job)."""
        slots = [self._free.get() for _ in range(self.size)]
        try:
            for i, child in enumerate(slots):
                if child is None:
                    slots[i] = child = self._new_child()
                assert child is not None
                child.conn.send("ping")
            for child in slots:
                assert child is not None
                if not child.conn.poll(120):
                    raise RuntimeError("a solve process did not start within 120 s")
                child.conn.recv()
        finally:
            for child in slots:
                self._free.put(child)

    def stop(self) -> None:
        """End every child (a call still running raises :class:`ChildDied`)."""
        self._closed = True
        with self._lock:
            children = list(self._children)
            self._children.clear()
        for child in children:
            child.close()

    def pids(self) -> list[int]:
        with self._lock:
            return [c.process.pid for c in self._children if c.process.pid is not None]

    def run(
        self,
        fn: Callable[..., T],
        *args: Any,
        wall_seconds: float | None = None,
        on_event: Callable[[tuple[Any, ...]], None] | None = None,
        should_stop: Callable[[], bool] | None = None,
    ) -> T:
        """``fn(emit, *args)`` in a child: its value, or the exception it raised.

        ``fn`` and ``args`` must pickle (a module-level function, plain values).  Raises
        :class:`WallTimeExceeded` at ``wall_seconds`` after the call started (the child is
        killed), :class:`ResourcesExceeded` when the child ran out of memory or CPU time,
        :class:`Stopped` when ``should_stop()`` became true, :class:`ChildDied` otherwise.
        """
        if self._closed:
            raise ChildDied("the solve pool is stopped")
        child = self._free.get()
        try:
            if child is None or not child.alive():
                if child is not None:
                    self._drop(child)
                child = self._new_child()
            value = self._call(child, fn, args, wall_seconds, on_event, should_stop)
        except BaseException:
            if child is not None and not child.alive():
                self._drop(child)
                child = None
                if not self._closed:  # replaced at once: a fork of the warm forkserver
                    with contextlib.suppress(Exception):
                        child = self._new_child()
            raise
        finally:
            self._free.put(child)
        return value

    def _call(
        self,
        child: _Child,
        fn: Callable[..., T],
        args: tuple[Any, ...],
        wall_seconds: float | None,
        on_event: Callable[[tuple[Any, ...]], None] | None,
        should_stop: Callable[[], bool] | None,
    ) -> T:
        started = time.monotonic()
        deadline = None if wall_seconds is None else started + wall_seconds
        child.conn.send((fn, args))
        while True:
            timeout = POLL_SECONDS if deadline is None else max(0.0, min(POLL_SECONDS, deadline - time.monotonic()))
            ready = wait([child.conn, child.process.sentinel], timeout)
            if child.conn in ready:
                try:
                    with acyclic():  # a result unpickled is megabytes of lists for a large community
                        tag, value = child.conn.recv()
                except (EOFError, OSError):
                    raise self._death(child) from None
                if tag == "event":
                    if on_event is not None:
                        on_event(value)
                    continue
                if tag == "done":
                    return value  # type: ignore[no-any-return]
                if tag == "raised":
                    raise value
                raise ChildFailed(str(value))
            if ready:  # the sentinel: the child ended without a word
                raise self._death(child)
            if should_stop is not None and should_stop():
                child.kill()
                raise Stopped("stopped by the worker")
            if deadline is not None and time.monotonic() >= deadline:
                child.kill()
                assert wall_seconds is not None
                raise WallTimeExceeded(wall_seconds, time.monotonic() - started)

    def _death(self, child: _Child) -> SandboxError:
        child.process.join(10)
        code = child.process.exitcode
        if code == EXIT_MEMORY:
            mb = None if self.limits.memory_bytes is None else self.limits.memory_bytes / 2**20
            return ResourcesExceeded(
                "memory", self.limits.memory_bytes, f"the solve ran out of its memory allowance ({mb:.0f} MiB)"
            )
        if code == -signal.SIGXCPU:
            return ResourcesExceeded(
                "cpu", self.limits.cpu_seconds, f"the solve used up its CPU time ({self.limits.cpu_seconds:g} s)"
            )
        if code == -signal.SIGKILL:  # the kernel's OOM killer, or someone's kill -9
            return ResourcesExceeded("memory", self.limits.memory_bytes, "the solve process was killed (SIGKILL)")
        return ChildDied(f"the solve process ended with exit status {code}")


def pool_for(settings: Settings, size: int) -> SolvePool:
    """A pool of ``size`` children with the settings' limits (``MICROCLEAR_SOLVE_*``)."""
    return SolvePool(size, Limits(memory_bytes=settings.solve_memory_bytes, cpu_seconds=settings.solve_cpu_seconds))


def wall_seconds(settings: Settings) -> float | None:
    """When a solve is killed: ``solver_time_limit_seconds`` + ``solve_grace_seconds`` after it started."""
    limit = settings.solver_time_limit_seconds
    return None if limit is None else limit + settings.solve_grace_seconds


def problem_of(exc: SandboxError, settings: Settings, *, context: str) -> ProblemError:
    """The problem of a solve that did not return: 422 ``resources-exceeded`` naming the resource
    and its setting, 503 ``solver-failure`` with ``solver_status = "time_limit"`` for the wall
    clock (as the solver's own time limit), 500 ``internal`` for a crash."""
    if isinstance(exc, ResourcesExceeded):
        name = "solve_memory_bytes" if exc.resource == "memory" else "solve_cpu_seconds"
        return ProblemError(
            422,
            "resources-exceeded",
            f"{context}: {exc}; the limit is {name} = {exc.limit} (MICROCLEAR_{name.upper()})",
            resource=exc.resource,
            limit=name,
            max=exc.limit,
        )
    if isinstance(exc, WallTimeExceeded):
        return ProblemError(
            503,
            "solver-failure",
            f"{context}: the solve {exc}: solver_time_limit_seconds = {settings.solver_time_limit_seconds:g} s "
            f"(MICROCLEAR_SOLVER_TIME_LIMIT_SECONDS) and solve_grace_seconds = {settings.solve_grace_seconds:g} s",
            solver_status="time_limit",
            limit="solver_time_limit_seconds",
            seconds=round(exc.elapsed, 3),
        )
    return ProblemError(500, "internal", f"{context}: {exc}")


__all__ = [
    "ChildDied",
    "ChildFailed",
    "Emit",
    "Limits",
    "ResourcesExceeded",
    "SandboxError",
    "SolvePool",
    "Stopped",
    "WallTimeExceeded",
    "pool_for",
    "problem_of",
    "wall_seconds",
]
