"""Solver errors as HTTP problems, and a job stopped before it finished."""

from __future__ import annotations

from datetime import datetime, timedelta

import solver
from service.problems import ProblemError


class JobCancelledError(Exception):
    """The worker is stopping (or lost the job's lease): the job goes back to the queue."""


def problem_from_solver_error(
    exc: solver.SolverError, *, context: str | None = None, window: tuple[str, int] | None = None
) -> ProblemError:
    """The HTTP problem for a solver error: invalid input 422, infeasible 409, numerical 503; a λ†
    no cap reaches 422 ``threshold-unreachable`` with the cause and the first interval (its start
    time too, given the ``window``'s start, ISO 8601, and interval minutes)."""
    detail = f"{context}: {exc}" if context else str(exc)
    if isinstance(exc, solver.ThresholdUnreachableError):
        over = [o.to_dict() for o in exc.over]
        if window is not None:
            start = datetime.fromisoformat(window[0].replace("Z", "+00:00"))
            for o in over:
                o["start"] = (start + o["t"] * timedelta(minutes=window[1])).isoformat().replace("+00:00", "Z")
        first = over[0] if over else {}
        return ProblemError(
            422,
            "threshold-unreachable",
            detail + '; to cap the other intervals, ask for δ_max with "unreachable": "exempt"',
            cause=first.get("cause"),
            interval=first.get("t"),
            interval_start=first.get("start"),
            intervals=over,
        )
    if isinstance(exc, solver.InvalidMarketError):
        return ProblemError(422, "invalid-market", detail, rule=exc.rule, field=exc.field, agent=exc.agent)
    if isinstance(exc, solver.InfeasibleError):
        return ProblemError(409, "infeasible", detail, solver_status=exc.status)
    if isinstance(exc, solver.NumericalError):
        return ProblemError(503, "solver-failure", detail, solver_status=exc.status)
    return ProblemError(422, "invalid-market", detail, rule="solver")
