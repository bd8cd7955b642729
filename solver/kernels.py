"""The kernels' plumbing, below the engine and the certificate: the arrays the compiled kernels take,
the choice between the compiled (numba, :mod:`solver._compiled`) and the numpy kernels, the vector
lanes of the compiled blocks, and BLAS on one thread while a solve runs."""

from __future__ import annotations

import os
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from functools import cache
from types import ModuleType
from typing import Any

import numpy as np
from threadpoolctl import ThreadpoolController

from .model import FloatArray

try:  # numpy ≥ 2
    from numpy._core.multiarray import c_einsum
except ImportError:  # pragma: no cover - numpy 1.26
    from numpy.core.multiarray import c_einsum  # type: ignore[no-redef]

#: ``np.einsum`` without its Python wrapper: with ``optimize=False`` (its default) np.einsum only
#: hands its arguments on to this, its C implementation, so the results are the same bit for bit.
#: The numpy kernels make ~40 000 such small products per clearing of the bench's mixed-shape
#: market, and the wrapper's dispatch was 13 % of that clearing's engine time
einsum: Any = c_einsum


def kernel_array(x: Any) -> FloatArray:
    """``x`` as every array the compiled kernels are given: float64, C-contiguous and writeable (a copy
    only where it is not already).  numba types a read-only array apart from a writeable one, so a
    read-only argument (an agent's own arrays are frozen; ``np.broadcast_to`` views are read-only)
    would compile a new signature on the caller's clock (~25 s) instead of using the warmed ones."""
    return np.require(x, dtype=np.float64, requirements=["C", "W"])


def soa(x: FloatArray) -> FloatArray:
    """An agent-leading stack (k, ...) as structure-of-arrays (..., k): the agents last and contiguous
    (and writeable: :func:`kernel_array`); the certificate's kernels take the same layout."""
    return kernel_array(np.moveaxis(x, 0, -1))


#: which kernels :class:`solver.engine.dual._Dual` uses for the backward sweep, the rollout and the Hessian's
#: recursion: ``"numpy"``, or anything else (default ``"auto"``) for the compiled ones of
#: :mod:`solver._compiled` when numba is installed (numpy otherwise); the default comes from
#: the environment variable MICROCLEAR_KERNELS
KERNELS = os.environ.get("MICROCLEAR_KERNELS", "auto")


@cache
def compiled_module() -> ModuleType | None:
    """:mod:`solver._compiled` if numba is installed (imported once, on first use), else None."""
    try:
        from . import _compiled
    except ImportError:
        return None
    return _compiled


def compiled_kernels() -> bool:
    """Whether solves use the compiled kernels: numba is installed and ``KERNELS`` is not ``"numpy"``."""
    return KERNELS != "numpy" and compiled_module() is not None


#: the compiled kernels' blocks hold a multiple of this many agents where that adds at most an
#: eighth to their work (:func:`solver.engine.dual._with_lanes`): their loops over the agents run at full vector
#: width only then (measured on a (6, 6, k) product: ~1.6–1.7 GFMA/s at k = 36–38 against
#: ~2.5–2.7 at k = 32, 40, 48; the bench's mixed-shape market, groups of 37–38 agents, sweeps
#: 23 % and builds its Hessian 28 % faster padded to 40)
LANES = 8


def lane_padding(k: int, lanes: int | None = None) -> int:
    """How many agents a compiled block of k gets appended: up to a multiple of ``lanes`` (default
    :data:`LANES`) if that adds at most k/8 of them, else none (a small block would only multiply its work)."""
    extra = -k % (LANES if lanes is None else lanes)
    return 0 if 8 * extra > k else extra


_blas_lock = threading.Lock()
_blas_users = 0
_blas_restore: Any = None
_blas_controller: ThreadpoolController | None = None


@contextmanager
def one_blas_thread() -> Iterator[None]:
    """BLAS limited to one thread while any solve runs in this process (threadpoolctl).

    The engine's BLAS calls (the Hessian's GEMMs, the Cholesky factorisations of
    :func:`_reduced_newton`) are small: a multi-threaded OpenBLAS spins its threads for far
    longer than the call takes when the cores are shared.  The limit is process-wide, so it is
    counted: the first solve to enter sets it, the last to leave restores the previous limits.
    """
    global _blas_users, _blas_restore, _blas_controller
    with _blas_lock:
        if _blas_users == 0:
            if _blas_controller is None:
                _blas_controller = ThreadpoolController()
            _blas_restore = _blas_controller.limit(limits=1, user_api="blas")
        _blas_users += 1
    try:
        yield
    finally:
        with _blas_lock:
            _blas_users -= 1
            if _blas_users == 0 and _blas_restore is not None:
                _blas_restore.restore_original_limits()
                _blas_restore = None
