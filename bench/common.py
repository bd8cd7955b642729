"""Helpers shared by the benchmark scripts: timing, peak memory and the machine they ran on."""

from __future__ import annotations

import datetime
import os
import platform
import resource
import time
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")


def best_of(repeat: int, fn: Callable[[], T]) -> tuple[float, T]:
    """The smallest wall time of ``repeat`` calls (the machine is shared and noisy) and the last value."""
    best = float("inf")
    value: T | None = None
    for _ in range(max(1, repeat)):
        t0 = time.perf_counter()
        value = fn()
        best = min(best, time.perf_counter() - t0)
    assert value is not None
    return best, value


def timed(repeat: int, fn: Callable[[], T]) -> tuple[float, float, T]:
    """(smallest wall time, smallest CPU time of this process, last value) over ``repeat`` calls.

    Other jobs on the shared cores inflate wall times; the CPU time is far less affected.
    """
    wall = cpu = float("inf")
    value: T | None = None
    for _ in range(max(1, repeat)):
        w0, c0 = time.perf_counter(), time.process_time()
        value = fn()
        wall = min(wall, time.perf_counter() - w0)
        cpu = min(cpu, time.process_time() - c0)
    assert value is not None
    return wall, cpu, value


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far, in MiB (ru_maxrss is KiB on Linux)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def machine() -> dict[str, str]:
    """nproc, the CPU model from /proc/cpuinfo, the date and the library versions."""
    import clarabel
    import cvxpy
    import numpy
    import scipy

    cpu = platform.processor() or "unknown"
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    cpu = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    # the kernels compiled (or loaded from numba's cache) and malloc told to keep freed memory,
    # as every bench script does first (bench/markets.py)
    from markets import ALLOCATOR, KERNELS

    return {
        "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "kernels": KERNELS,
        "allocator": ALLOCATOR,
        "nproc": str(len(os.sched_getaffinity(0))),
        "cpu": cpu,
        "python": platform.python_version(),
        "numpy": numpy.__version__,
        "scipy": scipy.__version__,
        "cvxpy": cvxpy.__version__,
        "clarabel": getattr(clarabel, "__version__", "?"),
    }
