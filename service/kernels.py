"""The engine's compiled kernels, loaded on import: the solve pool's forkserver imports this module.

:func:`solver.warm_kernels` compiles the numba kernels (or loads them from numba's disk cache,
1–2 s) when numba is installed.  Imported once in the forkserver (``service.sandbox.PRELOAD``),
every solve child forked from it inherits them, so neither a child's start nor a job pays for
them.  Without numba it does nothing.
"""

from __future__ import annotations

import solver

#: whether the solves use the compiled kernels
COMPILED: bool = solver.warm_kernels()
