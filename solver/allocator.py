"""glibc's malloc told to keep freed memory for reuse: what a process that clears markets sets once.

Each evaluation of the dual d(λ) allocates the gains of every group (K_t, S_t⁻¹, A_cl(t), the
rollout and the Hessian's rows: a few MiB at n = 300, N = 96) and frees them when the Newton
step moves on.  By default glibc serves blocks above its mmap threshold (128 KiB, raised
dynamically up to 32 MiB) with their own mappings, unmaps them on free and trims the heap
top above its trim threshold, so the next evaluation's arrays are fresh pages again, each
paying a page fault on its first touch.  Measured on 300-agent clearings (N = 96) repeated in
one process: 1600–4700 page faults per clearing, none with :func:`retain_freed_memory`; the
CPU time saved is within the noise of a shared 2-core machine (up to a fifth of a compiled
slack-heavy clearing, best of three processes; nothing measurable on the numpy kernels, which
numpy's per-call cost bounds).

:func:`retain_freed_memory` sets ``M_MMAP_THRESHOLD`` to :data:`MMAP_THRESHOLD` (blocks below
come from the heap and are reused after a free) and ``M_TRIM_THRESHOLD`` to
:data:`TRIM_THRESHOLD` (at most that much free memory is kept at the heap top).  It changes
the whole process, so the solver never calls it; the processes that clear do, once, when
they start: the solve pool's children and a worker that solves on its own threads, the
``microclear`` command and the benchmarks.  Elsewhere than glibc it does nothing.
"""

from __future__ import annotations

import ctypes

#: blocks of at most this many bytes come from the heap (glibc's own dynamic limit, 32 MiB)
MMAP_THRESHOLD = 32 * 2**20
#: at most this many free bytes stay at the heap top between solves (the rest go back)
TRIM_THRESHOLD = 256 * 2**20

# glibc's <malloc.h>
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3


def retain_freed_memory(mmap_threshold: int = MMAP_THRESHOLD, trim_threshold: int = TRIM_THRESHOLD) -> bool:
    """Set glibc's ``M_MMAP_THRESHOLD`` and ``M_TRIM_THRESHOLD`` for this process (module docstring).

    True when glibc accepted both; False where there is no glibc ``mallopt`` (musl, macOS):
    nothing is changed then.  Idempotent.
    """
    if mmap_threshold <= 0 or trim_threshold <= 0:
        raise ValueError("mmap_threshold and trim_threshold must be positive byte counts")
    try:
        mallopt = ctypes.CDLL(None).mallopt  # the C library this interpreter runs on
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    mmap_ok: bool = mallopt(_M_MMAP_THRESHOLD, min(mmap_threshold, 2**31 - 1)) == 1
    trim_ok: bool = mallopt(_M_TRIM_THRESHOLD, min(trim_threshold, 2**31 - 1)) == 1
    return mmap_ok and trim_ok
