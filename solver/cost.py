"""What a clearing costs before it runs: peak memory and floating-point work from the dimensions.

The structured engine (:mod:`solver.engine`) holds, per agent of state size d and input size m
over N intervals (float64, 8 bytes each):

* Riccati gains of one dual point (:class:`solver.engine._Gains`): K_t (m×d), k_t (m),
  S_t⁻¹ (m×m) and A_cl(t) (d×d) for every t — N(md + m + m² + d²) values; the line search
  keeps up to ``GAIN_SETS`` = 3 of them alive at once (the current point, the trial, the one
  being computed);
* R + λ_t H (m×m per t) and λ_t g(t) during the backward sweep: N(m² + m);
* the rollout of each live point: x(t), u(t), w(t) — (N + 1)d + 2Nm, for 2 points;
* the Hessian sweep: c_t, S_t⁻¹w_t (N m each) and four d×N blocks;
* the agent's matrices A, B, their transposes and [B, 0, A], g(t): 3d² + 3dm + d + Nm;
* the outcome: x(t), u(t), h(t), e(t), a(t): (N + 1)d + Nm + 3N.

Per market: the dual Hessian M (N×N) and the Newton model's copies of it (the free-set block,
its Cholesky factor, and I and M + μI when it is regularised): ``MARKET_MATRICES`` = 5 N×N
matrices.

Work per λ evaluation (one backward sweep, flops per agent and interval):
2md² + 2md(m + 1 + d) + 2m³ + 2m²(1 + d) + 2d²m + 4d³; the rollout 4md + 2d² + 4m²; one
Hessian per Newton iteration d²N² + dN² + N(4d³ + 2dm² + 2d²m) per agent, and the Newton
model's factorisations ~N³ per iteration.  A clearing is counted as ``EVALUATIONS`` = 30
evaluations and ``ITERATIONS`` = 15 Newton iterations (what the engine takes on the paper's
and the benchmark markets, with room); a δ_max as one clearing per bisection or scan step.
The numpy per-call overhead (a few µs per interval and group) is not counted.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

from .model import Market

#: float64
WORD = 8
#: gain sets alive at once in the line search
GAIN_SETS = 3
#: dual points whose rollout is kept
ROLLOUTS = 2
#: N×N matrices of the Newton model alive at once
MARKET_MATRICES = 5
#: λ evaluations (backward sweeps) counted for one clearing
EVALUATIONS = 30
#: Newton iterations (Hessians and model solves) counted for one clearing
ITERATIONS = 15


@dataclass(frozen=True)
class CostEstimate:
    """The estimated peak memory (``bytes``) and work (``flops``) of ``solves`` clearings of a
    market of ``agents`` agents, largest state size ``d`` and input size ``m``, over ``horizon`` intervals."""

    bytes: int
    flops: float
    agents: int
    horizon: int
    d: int
    m: int
    solves: int = 1

    def to_dict(self) -> dict[str, Any]:
        return {
            "bytes": self.bytes,
            "flops": self.flops,
            "agents": self.agents,
            "horizon": self.horizon,
            "d": self.d,
            "m": self.m,
            "solves": self.solves,
        }


def _agent_words(d: int, m: int, N: int) -> int:
    gains = N * (m * d + m + m * m + d * d)
    sweep = N * (m * m + m)
    rollout = (N + 1) * d + 2 * N * m
    hessian = 2 * N * m + 4 * d * N
    data = 3 * d * d + 3 * d * m + d + N * m
    outcome = (N + 1) * d + N * m + 3 * N
    return GAIN_SETS * gains + sweep + ROLLOUTS * rollout + hessian + data + outcome


def _agent_flops(d: int, m: int, N: int) -> float:
    backward = 2 * m * d * d + 2 * m * d * (m + 1 + d) + 2 * m**3 + 2 * m * m * (1 + d) + 2 * d * d * m + 4 * d**3
    rollout = 4 * m * d + 2 * d * d + 4 * m * m
    hessian = (d * d + d) * N * N + N * (4 * d**3 + 2 * d * m * m + 2 * d * d * m)
    return float(EVALUATIONS * N * (backward + rollout) + ITERATIONS * hessian)


def estimate_cost(
    market: Market | Iterable[tuple[int, int]], horizon: int | None = None, *, solves: int = 1
) -> CostEstimate:
    """Peak bytes and flops of ``solves`` clearings (one at a time) of ``market``, or of agents of
    the given ``(d, m)`` shapes over ``horizon`` intervals (the module docstring's counts).

    A pure function of the dimensions: nothing is allocated or solved.  Memory is that of one
    clearing (they run one after another); work is summed over the ``solves``.
    """
    if isinstance(market, Market):
        shapes = [(a.d, a.m) for a in market.agents]
        N = market.horizon if horizon is None else horizon
    else:
        shapes = [(int(d), int(m)) for d, m in market]
        N = horizon
    if N is None or N < 1:
        raise ValueError("estimate_cost needs a finite horizon N ≥ 1")
    if solves < 1:
        raise ValueError("estimate_cost needs solves ≥ 1")
    words = sum(_agent_words(d, m, N) for d, m in shapes) + MARKET_MATRICES * N * N + 8 * N
    flops = sum(_agent_flops(d, m, N) for d, m in shapes) + ITERATIONS * float(N) ** 3
    return CostEstimate(
        bytes=WORD * words,
        flops=solves * flops,
        agents=len(shapes),
        horizon=N,
        d=max((d for d, _ in shapes), default=0),
        m=max((m for _, m in shapes), default=0),
        solves=solves,
    )


__all__ = ["CostEstimate", "estimate_cost"]
