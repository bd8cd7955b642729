"""Exceptions raised by the solver.

Every failure the solver can report is a :class:`SolverError`; no cvxpy or Clarabel
exception leaves the package.  Input errors also subclass :class:`ValueError` so that
callers who only know the standard library can still catch them.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any


class SolverError(Exception):
    """Base class of every error raised by :mod:`solver`."""


class InvalidMarketError(SolverError, ValueError):
    """The market violates a modelling rule (shape, symmetry, definiteness, Assumption 1...).

    ``agent`` names the agent (``None`` for market-wide rules), ``field`` the offending
    field (``"H"``, ``"supply"``, ``"horizon"``...) and ``rule`` a short machine-readable
    rule name (``"shape"``, ``"finite"``, ``"symmetric"``, ``"positive_definite"``,
    ``"assumption_1"``...).  ``str(error)`` is a complete one-line sentence.
    """

    def __init__(
        self, message: str, *, agent: str | None = None, field: str | None = None, rule: str = "invalid"
    ) -> None:
        super().__init__(message)
        self.agent = agent
        self.field = field
        self.rule = rule


class InfeasibleError(SolverError):
    """The problem has no solution (e.g. an infinite-horizon x(0) not shown to be feasible)."""

    def __init__(self, message: str, *, status: str = "infeasible") -> None:
        super().__init__(message)
        self.status = status


class ThresholdUnreachableError(InfeasibleError):
    """No cap on q keeps λ*_t ≤ λ†: even as q → 0 some price stays above λ†.

    ``over`` lists those intervals at q → 0 with their causes
    (:class:`solver.affordability.OverThreshold`: ``tariff``, ``feeder_limit``, ``tracking`` or
    ``supply``), in time order; the message names the first.
    """

    def __init__(self, message: str, *, over: tuple[Any, ...] = ()) -> None:
        super().__init__(message, status="threshold_unreachable")
        self.over = tuple(over)

    def __reduce__(self) -> tuple[Any, ...]:
        """Pickled with its intervals (it may cross from a solve process)."""
        return (_unreachable, (str(self), self.over))


def _unreachable(message: str, over: tuple[Any, ...]) -> ThresholdUnreachableError:
    return ThresholdUnreachableError(message, over=over)


class NumericalError(SolverError):
    """The numerical method did not reach an optimal, accurate solution.

    ``status`` is the solver's own status string (e.g. ``"optimal_inaccurate"``,
    ``"iteration_limit"``).
    """

    def __init__(self, message: str, *, status: str = "numerical_error") -> None:
        super().__init__(message)
        self.status = status


def refuse_unknown(keys: Iterable[str], allowed: Iterable[str], *, what: str, agent: str | None = None) -> None:
    """``InvalidMarketError`` (rule ``unknown_field``) naming the ``what``s in ``keys`` not in ``allowed``."""
    unknown = sorted(set(keys) - set(allowed))
    if unknown:
        prefix = f"agent '{agent}': " if agent is not None else ""
        raise InvalidMarketError(
            f"{prefix}unknown {what}(s) {', '.join(unknown)}", agent=agent, field=unknown[0], rule="unknown_field"
        )
