"""Building large acyclic documents without the cyclic garbage collector.

A large community's run is hundreds of thousands of floats in nested lists (schedules, states,
trades).  Building them — from the solver's arrays, or by parsing stored JSON — allocates that
many container objects, and CPython's generational collector runs a collection every few
hundred allocations, traversing every tracked object each time it reaches the oldest
generation: most of the time of such a build was spent there.  Lists of floats and strings
cannot form reference cycles, so nothing is lost by not collecting while they are built.
"""

from __future__ import annotations

import gc
from collections.abc import Iterator
from contextlib import contextmanager


@contextmanager
def acyclic() -> Iterator[None]:
    """Pause the cyclic collector while the block builds objects that form no cycles (restored
    as it was after; reference counting still frees everything as usual)."""
    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if enabled:
            gc.enable()


__all__ = ["acyclic"]
