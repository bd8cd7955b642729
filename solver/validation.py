"""Validation at the boundary: a value given for a model field becomes a finite float array of the
right shape, or an :class:`~solver.errors.InvalidMarketError` naming the agent, the field and the rule.

Symmetry and (semi)definiteness are checked here once, so the numerics downstream may assume them.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .errors import InvalidMarketError

__all__ = [
    "SYMMETRY_TOL",
    "FloatArray",
    "as_array",
    "bound_vector",
    "check_psd",
    "check_spd",
    "has_bool",
    "sized",
    "square",
    "where",
]

FloatArray = NDArray[np.float64]

#: relative tolerance of the symmetry check ‖M − Mᵀ‖ ≤ tol·max(1, ‖M‖)
SYMMETRY_TOL = 1e-9


def where(agent: str | None, name: str) -> str:
    return f"agent '{agent}': {name}" if agent is not None else name


def has_bool(value: Any) -> bool:
    """Whether ``value`` is a boolean or a (nested) list or tuple holding one."""
    if isinstance(value, (list, tuple)):
        for v in value:
            kind = type(v)
            if kind is float or kind is int:  # the common case, without a call per entry
                continue
            if has_bool(v):
                return True
        return False
    return isinstance(value, (bool, np.bool_))


def as_array(value: Any, *, agent: str | None, name: str, ndim: int) -> FloatArray:
    """``value`` as a finite float array of dimension ``ndim``, or an InvalidMarketError."""
    if has_bool(value):
        raise InvalidMarketError(
            f"{where(agent, name)} must contain numbers, not booleans", agent=agent, field=name, rule="numeric"
        )
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InvalidMarketError(
            f"{where(agent, name)} must be a {'matrix (list of equal-length rows)' if ndim == 2 else 'list'} "
            "of numbers",
            agent=agent,
            field=name,
            rule="shape",
        ) from None
    if arr.ndim != ndim:
        what = {0: "a number", 1: "a list of numbers", 2: "a matrix (list of equal-length rows)"}[ndim]
        raise InvalidMarketError(
            f"{where(agent, name)} must be {what}, got an array of dimension {arr.ndim}",
            agent=agent,
            field=name,
            rule="shape",
        )
    if not np.isfinite(arr).all():
        raise InvalidMarketError(
            f"{where(agent, name)} must be finite (no NaN or Inf)", agent=agent, field=name, rule="finite"
        )
    return arr


def check_spd(M: FloatArray, *, agent: str | None, name: str) -> None:
    """Raise unless M is symmetric positive definite; the message reports λ_min(M)."""
    _check_definite(M, agent=agent, name=name, semidefinite=False)


def check_psd(M: FloatArray, *, agent: str | None, name: str) -> None:
    """Raise unless M is symmetric positive semidefinite (λ_min ≥ −1e-12·max(1, max |M|))."""
    _check_definite(M, agent=agent, name=name, semidefinite=True)


def _smallest_eigenvalue(M: FloatArray) -> tuple[float, float, float]:
    """(λ_min(½(M + Mᵀ)), max |M|, max |M − Mᵀ|) of a square M; for 1×1 and 2×2 in closed form
    (λ_min = det / λ_max for 2×2, as backward stable as LAPACK's: an error of order ε·‖M‖)."""
    n = M.shape[0]
    if n == 1:
        a = float(M[0, 0])
        return a, abs(a), 0.0
    if n == 2:
        a, b, c, d = float(M[0, 0]), float(M[0, 1]), float(M[1, 0]), float(M[1, 1])
        off = 0.5 * (b + c)
        half, gap = 0.5 * (a + d), math.hypot(0.5 * (a - d), off)
        big = half + gap if half >= 0.0 else half - gap  # the eigenvalue of larger magnitude
        small = (a * d - off * off) / big if big != 0.0 else 0.0
        return min(big, small), max(abs(a), abs(b), abs(c), abs(d)), abs(b - c)
    return float(np.linalg.eigvalsh(0.5 * (M + M.T))[0]), float(np.max(np.abs(M))), float(np.max(np.abs(M - M.T)))


def _check_definite(M: FloatArray, *, agent: str | None, name: str, semidefinite: bool) -> None:
    lam_min, largest, asymmetry = _smallest_eigenvalue(M)
    scale = max(1.0, largest)
    if asymmetry > SYMMETRY_TOL * scale:
        raise InvalidMarketError(
            f"{where(agent, name)} must be symmetric (max |M - Mᵀ| = {asymmetry:.3g})",
            agent=agent,
            field=name,
            rule="symmetric",
        )
    if (lam_min < -1e-12 * scale) if semidefinite else (lam_min <= 0.0):
        kind = "semidefinite" if semidefinite else "definite"
        raise InvalidMarketError(
            f"{where(agent, name)} must be symmetric positive {kind} (smallest eigenvalue {lam_min:.6g})",
            agent=agent,
            field=name,
            rule=f"positive_{kind}",
        )


def bound_vector(value: Any, size: int, *, agent: str, name: str) -> FloatArray | None:
    """A bound as a float array: a number (every entry), a ``size``-vector or one row per interval; NaN refused."""
    if value is None:
        return None
    if has_bool(value):
        raise InvalidMarketError(
            f"agent '{agent}': {name} must contain numbers, not booleans", agent=agent, field=name, rule="numeric"
        )
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise InvalidMarketError(
            f"agent '{agent}': {name} must be a number, a list of {size} numbers or one such list per interval",
            agent=agent,
            field=name,
            rule="shape",
        ) from None
    if arr.ndim == 0:
        arr = np.full(size, float(arr))
    if not (arr.shape == (size,) or (arr.ndim == 2 and arr.shape[1] == size and arr.shape[0] > 0)):
        raise InvalidMarketError(
            f"agent '{agent}': {name} must be a number, a list of {size} numbers or one such list per interval, "
            f"got shape {arr.shape}",
            agent=agent,
            field=name,
            rule="shape",
        )
    if np.any(np.isnan(arr)):
        raise InvalidMarketError(
            f"agent '{agent}': {name} must be numbers or ±inf (no bound), not NaN",
            agent=agent,
            field=name,
            rule="finite",
        )
    arr.setflags(write=False)
    return arr


def sized(value: Any, size: int, *, agent: str, name: str, dim: str) -> FloatArray:
    """``value`` as a vector of ``size`` (= ``dim``, d or m) entries, or an InvalidMarketError naming the field."""
    arr = as_array(value, agent=agent, name=name, ndim=1)
    if arr.shape != (size,):
        raise InvalidMarketError(
            f"agent '{agent}': {name} must have {dim} = {size} entries, got {arr.shape[0]}",
            agent=agent,
            field=name,
            rule="shape",
        )
    return arr


def square(value: Any, n: int, *, agent: str, name: str, dims: str) -> FloatArray:
    M = as_array(value, agent=agent, name=name, ndim=2)
    if M.shape != (n, n):
        raise InvalidMarketError(
            f"agent '{agent}': {name} must be {dims}×{dims} = {n}×{n}, got {M.shape[0]}×{M.shape[1]}",
            agent=agent,
            field=name,
            rule="shape",
        )
    return M
