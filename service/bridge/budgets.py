"""The most one job may cost: its estimated memory and floating-point operations."""

from __future__ import annotations

from dataclasses import dataclass

import solver
from service.problems import ProblemError


def _size(n: float) -> str:
    for unit, scale in (("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= scale:
            return f"{n / scale:.1f} {unit}"
    return f"{n:.0f} B"


@dataclass(frozen=True)
class Budget:
    """The most one job may cost by :func:`solver.estimate_cost` (``MICROCLEAR_MAX_JOB_MEMORY_BYTES``,
    ``MICROCLEAR_MAX_JOB_FLOPS``); None: no limit."""

    max_bytes: int | None = None
    max_flops: float | None = None

    def require(self, estimate: solver.CostEstimate, *, what: str) -> None:
        """422 ``limit-exceeded`` naming the estimate and the budget when ``estimate`` is over it."""
        e = estimate
        dims = f"{e.agents} agents, d ≤ {e.d}, m ≤ {e.m}, N = {e.horizon}" + (
            f", {e.solves} solves" if e.solves > 1 else ""
        )
        if self.max_bytes is not None and e.bytes > self.max_bytes:
            raise ProblemError(
                422,
                "limit-exceeded",
                f"{what} is estimated to need {_size(e.bytes)} of memory ({dims}), above the budget "
                f"max_job_memory_bytes = {self.max_bytes} ({_size(self.max_bytes)}, MICROCLEAR_MAX_JOB_MEMORY_BYTES)",
                limit="max_job_memory_bytes",
                value=e.bytes,
                max=self.max_bytes,
                estimate=e.to_dict(),
            )
        if self.max_flops is not None and e.flops > self.max_flops:
            raise ProblemError(
                422,
                "limit-exceeded",
                f"{what} is estimated to need {e.flops:.3g} floating-point operations ({dims}), above the budget "
                f"max_job_flops = {self.max_flops:.3g} (MICROCLEAR_MAX_JOB_FLOPS)",
                limit="max_job_flops",
                value=e.flops,
                max=self.max_flops,
                estimate=e.to_dict(),
            )
