"""What every bridge model shares: the frozen base, canonical JSON and its hash, the schema version
(the client's own, ``microclear_client.models.results``: the stored documents are what the API sends)."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

PACKAGES = ("microclear", "numpy", "scipy", "cvxpy", "clarabel")

Matrix = list[list[float]]
#: on_progress(k, K, b_k, d_k, L_k, λ̄*(L_k)) after each bisection step
ProgressFn = Callable[[int, int, float, float, float, float], None]


def q_norm(q: float | None, Q: Matrix | None) -> float:
    """‖Q‖₂ of a preference: q for Q = q·I, else the spectral norm of Q (what δ_max bounds)."""
    if q is not None:
        return float(q)
    return float(np.linalg.norm(np.asarray(Q, dtype=float), 2))
