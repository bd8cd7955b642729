"""What every bridge model shares: the frozen base, canonical JSON and its hash, the schema version."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable
from typing import Any, Final, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict

#: the version of every stored model below; a change of shape is a new version and an
#: Alembic data migration of the stored rows (never a reader that guesses the shape)
SCHEMA_VERSION: Final = 3
PACKAGES = ("microclear", "numpy", "scipy", "cvxpy", "clarabel")

Matrix = list[list[float]]
#: on_progress(k, K, b_k, d_k, L_k, λ̄*(L_k)) after each bisection step
ProgressFn = Callable[[int, int, float, float, float, float], None]


class _Frozen(BaseModel):
    # as JSON text, ±∞ and NaN are written as json.dumps writes them (Infinity, NaN), not as null
    model_config = ConfigDict(frozen=True, extra="forbid", ser_json_inf_nan="constants")

    def canonical_json(self) -> str:
        return canonical_json(self.model_dump(mode="json"))

    def sha256(self) -> str:
        """SHA-256 of the canonical JSON (sorted keys, no spaces): what a stored hash checks."""
        return sha256_of(self.model_dump(mode="json"))


Unreachable = Literal["refuse", "exempt"]
UNREACHABLE = (
    "where λ† cannot be met even as q → 0 (a tariff above it, a binding feeder, the references' own use): refuse "
    "(422 threshold-unreachable, naming the cause), or exempt those intervals and cap the rest (λ† holds on them)"
)


def canonical_json(value: Any) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=False)


def sha256_of(value: Any) -> str:
    return hashlib.sha256(canonical_json(value).encode("utf-8")).hexdigest()


def q_norm(q: float | None, Q: Matrix | None) -> float:
    """‖Q‖₂ of a preference: q for Q = q·I, else the spectral norm of Q (what δ_max bounds)."""
    if q is not None:
        return float(q)
    return float(np.linalg.norm(np.asarray(Q, dtype=float), 2))
