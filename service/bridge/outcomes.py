"""What a job records: a clearing's and a δ_max's outcomes, built from the solver's results."""

from __future__ import annotations

import math
from typing import Any, Literal

import numpy as np
from pydantic import ConfigDict, Field

import solver
from microclear_client.enums import ShapingMethod
from microclear_client.models.results import SCHEMA_VERSION, AgentResult, BisectionOptions, ShapingOutcome
from microclear_client.models.results import Frozen as _Frozen
from service.bridge.inputs import JobInputs
from service.bulk import acyclic
from service.problems import ProblemError
from solver import ClearingResult as SolverClearingResult


class GridOutcome(_Frozen):
    """The community's exchange with the grid at the equilibrium (solver.GridExchange), per interval."""

    import_kwh: list[float] = Field(description="g_t ≥ 0, kWh imported from the grid")
    export_kwh: list[float] = Field(description="y_t ≥ 0, kWh exported to the grid")
    import_price: list[float] = Field(description="π_t, currency/kWh")
    export_price: list[float] = Field(description="ρ_t, currency/kWh")
    cost: list[float] = Field(description="π_t g_t − ρ_t y_t, currency; > 0 the community pays the grid")
    merchandising_surplus: list[float] = Field(
        description="g_t (λ*_t − π_t) + y_t (ρ_t − λ*_t), currency: what the members' payments leave the community "
        "after the grid (zero unless a limit binds)"
    )
    method: str = Field(description="how the solver handled the grid: price_bounds, extended_dual or reference")

    @classmethod
    def from_exchange(cls, g: solver.GridExchange) -> GridOutcome:
        return cls(
            import_kwh=g.import_energy.tolist(),
            export_kwh=g.export_energy.tolist(),
            import_price=g.import_price.tolist(),
            export_price=g.export_price.tolist(),
            cost=g.cost.tolist(),
            merchandising_surplus=g.merchandising_surplus.tolist(),
            method=g.method,
        )


class SolverReport(_Frozen):
    """How the numbers were obtained (solver.SolverInfo)."""

    model_config = ConfigDict(frozen=True, extra="allow")

    engine: str
    status: str
    iterations: int
    seconds: float


class CertificateVerdict(_Frozen):
    """solver.certify's verdict on a run's prices (solver.Certificate, without the per-interval arrays)."""

    certified: bool = Field(description="every per-interval residual ≤ tol: the prices are a competitive equilibrium")
    worst_interval: int | None = Field(description="the interval t of the largest residual")
    rule: str | None = Field(description="the rule of the largest residual: primal, complementarity, sign, price_bound")
    max_residual: float | None = Field(description="the largest residual, relative to its interval's own scale")
    tol: float = Field(description="the certificate's tolerance (solver.CERT_TOL)")

    @classmethod
    def from_certificate(cls, c: solver.Certificate) -> CertificateVerdict:
        return cls(
            certified=c.certified,
            worst_interval=c.worst_interval,
            rule=c.rule,
            max_residual=float(c.max_residual) if math.isfinite(c.max_residual) else None,
            tol=c.tol,
        )


def problem_uncertified(c: solver.Certificate) -> ProblemError:
    """The problem of a result whose certificate fails: 503 ``uncertified``, naming the interval and rule."""
    return ProblemError(
        503,
        "uncertified",
        f"the prices are not a certified competitive equilibrium: {c.summary()}",
        solver_status="uncertified",
        interval=c.worst_interval,
        rule=c.rule,
        max_residual=float(c.max_residual) if math.isfinite(c.max_residual) else None,
    )


class OverThresholdInterval(_Frozen):
    """An interval priced above λ† and why (:mod:`solver.affordability`)."""

    t: int = Field(description="interval index of the window")
    price: float = Field(description="λ*_t, currency/kWh")
    cause: Literal["tariff", "feeder_limit", "tracking", "supply", "terminal"] = Field(
        description="tariff: the grid's tariff sets the price (no cap lowers it while the community imports); "
        "feeder_limit: the import is at its limit and the price above the tariff; tracking: the agents' references "
        "alone use more than the supply; supply: the supply is short of the agents' demand (a smaller q lowers it)"
    )


class ClearingOutcome(_Frozen):
    """A succeeded clearing: prices λ*_t ≥ 0 (currency/kWh), schedules, residuals, solver report."""

    schema_version: Literal[3] = SCHEMA_VERSION
    prices: list[float]
    max_price: float
    argmax_t: int
    price_threshold: float | None
    within_threshold: bool | None
    demand_kwh: list[float]
    supply_kwh: list[float]
    binding: list[bool]
    welfare: float
    agents: list[AgentResult] = Field(description="in the order of Snapshot.preferences")
    equilibrium: dict[str, float]
    kkt: dict[str, float]
    solver: SolverReport
    grid: GridOutcome | None = Field(description="the exchange with the grid; None without a grid connection")
    certificate: CertificateVerdict | None = Field(
        default=None, description="solver.certify's verdict (absent in runs stored before it existed)"
    )
    over_threshold: list[OverThresholdInterval] | None = Field(
        default=None, description="every interval priced above λ†, with its cause (absent in runs stored before it)"
    )

    @classmethod
    def from_result(cls, result: SolverClearingResult, *, agents: bool = True) -> ClearingOutcome:
        """The solver's result as stored.  Each agent's arrays are the solver's own float64 arrays as
        lists, built without a second validation (megabytes for a large community); ``agents=False``:
        without them (stored beside it as arrays, :mod:`service.bridge.arrays`)."""
        with acyclic():
            return cls._from_result(result, agents)

    @classmethod
    def _from_result(cls, result: SolverClearingResult, agents: bool) -> ClearingOutcome:
        return cls(
            prices=result.prices.tolist(),
            max_price=result.max_price,
            argmax_t=result.argmax_t,
            price_threshold=result.price_threshold,
            within_threshold=result.within_threshold,
            demand_kwh=result.demand.tolist(),
            supply_kwh=result.supply.tolist(),
            binding=[bool(b) for b in result.binding],
            welfare=result.welfare,
            agents=[
                AgentResult.model_construct(
                    inputs=np.asarray(a.inputs, dtype=np.float64).tolist(),
                    states=np.asarray(a.states, dtype=np.float64).tolist(),
                    resource_use=np.asarray(a.resource_use, dtype=np.float64).tolist(),
                    trades=np.asarray(a.trades, dtype=np.float64).tolist(),
                    supply_kwh=np.asarray(a.supply, dtype=np.float64).tolist(),
                    utility=float(a.utility),
                    payoff=float(a.payoff),
                    bound_multipliers=None
                    if a.bound_multipliers is None
                    else {k: np.asarray(v, dtype=np.float64).tolist() for k, v in a.bound_multipliers.items()},
                )
                for a in (result.agents if agents else ())
            ],
            equilibrium=result.equilibrium.to_dict(),
            kkt=result.kkt.to_dict(),
            solver=SolverReport(**result.solver.to_dict()),
            grid=None if result.grid is None else GridOutcome.from_exchange(result.grid),
            certificate=CertificateVerdict.from_certificate(result.certificate),
            over_threshold=[OverThresholdInterval(t=o.t, price=o.price, cause=o.cause) for o in result.over_threshold],
        )


def shaping_outcome(
    result: solver.ShapingResult, options: BisectionOptions | None, inputs: JobInputs | None = None
) -> ShapingOutcome:
    """The solver's δ_max as stored: its result, the search's settings (for the methods that search)
    and the window it was computed for."""
    window: dict[str, Any] = {}
    if inputs is not None:
        window = {"window_start": inputs.community.start, "window_intervals": inputs.community.horizon}
    searched = ShapingMethod(result.method).searches
    return ShapingOutcome(**result.to_dict(), options=options if searched else None, **window)
