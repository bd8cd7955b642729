"""The service's closed vocabularies: job kinds, job and run statuses, shaping methods.

Each is a ``StrEnum``: its members compare equal to their stored and JSON spelling
(``JobStatus.QUEUED == "queued"``), so the database columns and the API keep plain text.
"""

from __future__ import annotations

from enum import StrEnum


class JobKind(StrEnum):
    """What a job computes: a clearing run (prices λ*_t) or a shaping cap δ_max."""

    CLEAR = "clear"
    DELTA_MAX = "delta_max"


class JobStatus(StrEnum):
    """The life of a job and of its clearing run: queued → running → succeeded | failed."""

    QUEUED = "queued"
    RUNNING = "running"
    SUCCEEDED = "succeeded"
    FAILED = "failed"

    @property
    def finished(self) -> bool:
        return self in (JobStatus.SUCCEEDED, JobStatus.FAILED)


class ShapingMethod(StrEnum):
    """How δ_max is computed: the safe search (the default of the API, the CLI and
    ``solver.delta_max``), Algorithm 1 (bisection on λ̄*, the paper's), the bound of Theorem 2
    or 3, or Algorithm 1's δ_max by a root finder."""

    BISECTION = "bisection"
    THEOREM2 = "theorem2"
    THEOREM3 = "theorem3"
    #: δ_max below the first crossing of λ̄* = λ† found from below (scan, then bisect): safe where
    #: λ̄* is not monotone (tracking markets), unlike the paper's Algorithm 1
    SAFE = "safe"
    #: Algorithm 1's δ_max (the same bracket width) by Illinois regula falsi on λ̄*(δ) − λ†: ~7
    #: clearings instead of 31
    REGULA_FALSI = "regula-falsi"

    @property
    def searches(self) -> bool:
        """The method clears the market at trial δ (bisection, safe, regula-falsi): it has steps,
        progress and a trace, and its result is applied as the community's cap by default."""
        return self in (ShapingMethod.BISECTION, ShapingMethod.SAFE, ShapingMethod.REGULA_FALSI)


__all__ = ["JobKind", "JobStatus", "ShapingMethod"]
