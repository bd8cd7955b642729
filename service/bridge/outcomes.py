"""What a job records: a clearing's and a δ_max's outcomes, built from the solver's results."""

from __future__ import annotations

import math
from typing import Any, Literal

import numpy as np
from pydantic import ConfigDict, Field

import solver
from service.bridge._common import SCHEMA_VERSION, UNREACHABLE, Unreachable, _Frozen
from service.bridge.inputs import JobInputs
from service.bulk import acyclic
from service.enums import ShapingMethod
from service.problems import ProblemError
from solver import ClearingResult as SolverClearingResult


class AgentResult(_Frozen):
    """One agent at the competitive equilibrium (solver.AgentOutcome)."""

    inputs: list[list[float]] = Field(description="u_i(t), one m-vector per interval")
    states: list[list[float]] = Field(description="x_i(t), t = 0 … N")
    resource_use: list[float] = Field(description="h_i(u_i(t)), kWh")
    trades: list[float] = Field(
        description="e_i(t), kWh per interval; > 0 the building sells to the community, < 0 it buys"
    )
    supply_kwh: list[float] = Field(description="a_i(t), kWh")
    utility: float = Field(description="f_i, currency")
    payoff: float = Field(description="f_i + Σ_t λ*_t e_i(t), currency")
    bound_multipliers: dict[str, list[list[float]]] | None = Field(
        default=None,
        exclude_if=lambda v: v is None,  # stored documents of markets without devices stay as they were
        description="a device's bound multipliers ν ≥ 0, currency per unit: u_lo, u_hi (one m-vector per interval) "
        "and x_lo, x_hi (one d-vector per interval, x(1…N)); null for an agent without bounds (docs/devices.md)",
    )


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
    def from_result(cls, result: SolverClearingResult) -> ClearingOutcome:
        """The solver's result as stored.  Each agent's arrays are the solver's own float64 arrays as
        lists, built without a second validation (megabytes for a large community)."""
        with acyclic():
            return cls._from_result(result)

    @classmethod
    def _from_result(cls, result: SolverClearingResult) -> ClearingOutcome:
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
                for a in result.agents
            ],
            equilibrium=result.equilibrium.to_dict(),
            kkt=result.kkt.to_dict(),
            solver=SolverReport(**result.solver.to_dict()),
            grid=None if result.grid is None else GridOutcome.from_exchange(result.grid),
            certificate=CertificateVerdict.from_certificate(result.certificate),
            over_threshold=[OverThresholdInterval(t=o.t, price=o.price, cause=o.cause) for o in result.over_threshold],
        )


class BisectionOptions(_Frozen):
    """The settings the search (safe, Algorithm 1 or its root finder) ran with."""

    steps: int = Field(description="K, the bisection steps configured")
    initial_upper: float = Field(description="d_0, the first upper bracket on δ (q units)")
    engine: str | None = Field(description="the solver engine of each λ̄* evaluation (None: the default)")
    scan: int | None = Field(
        default=None, description="safe: the scan points asked for (None: the solver's default, 24)"
    )
    box: int | None = Field(
        default=None,
        description="safe: the random box points asked for (None: the solver's default, 8 with tracking agents "
        "and 0 without)",
    )
    unreachable: Unreachable = Field(default="refuse", description=UNREACHABLE)


class VerifiedPoints(_Frozen):
    """Where δ_max was checked against λ† (solver.VerifiedOn), counted from what the search did."""

    scan_points: int = Field(
        description="corner points q = δ·1 of the safe search's scan, δ ≤ δ_max, with λ̄*(δ) ≤ λ† (0 without a scan)"
    )
    box_points: int = Field(
        description="points q = δ·u of the box (0, δ]ⁿ, δ ≤ δ_max, with max_t λ*_t ≤ λ† (0: the box not checked)"
    )
    box_steps: int = Field(description="halvings of [0, δ] by which the box check lowered δ_max (0: none)")
    bracket: list[float] | None = Field(
        description="[b, d] with λ̄*(b) ≤ λ† < λ̄*(d), both evaluated (q units); None for a closed form or the "
        "grid's verdict"
    )


class ShapingVerification(_Frozen):
    """How a δ_max was verified against λ† (solver.Verification), and what it assumes."""

    verified: bool = Field(
        description="λ̄* ≤ λ† was checked at points below δ_max placed to find a crossing (the safe search's scan "
        "and box), not only at the bracket's lower end"
    )
    assumes_monotone: bool = Field(
        description="the cap holds only if λ̄*(δ) is non-decreasing (bisection, regula-falsi: a crossing below "
        "the bracket is assumed absent); false for safe"
    )
    basis: Literal["search", "theorem", "grid"] = Field(
        description="search: λ̄* evaluated by clearing; theorem: a closed-form sufficient bound, not evaluated; "
        "grid: unlimited import at π_t ≤ λ† bounds every price, nothing to evaluate"
    )
    verified_on: VerifiedPoints
    statement: str = Field(description="all of it in one line")


class ShapingOutcome(_Frozen):
    """A computed δ_max (solver.ShapingResult) and the options it was computed with."""

    model_config = ConfigDict(frozen=True, extra="allow")

    schema_version: Literal[3] = Field(default=SCHEMA_VERSION, description="the stored schema's version")
    delta_max: float | None = Field(description="δ_max, the cap on ‖Q_i‖₂ (q units); None when not needed")
    needed: bool = Field(
        description="False when no cap is needed: the grid's unlimited import at π_t ≤ λ† bounds every price "
        "(the reason says so)"
    )
    method: ShapingMethod
    price_threshold: float = Field(description="λ†, currency/kWh")
    seconds: float = Field(description="wall time of the computation, s")
    unbounded: bool = Field(
        default=False,
        description="the closed-form bound (theorem2 / theorem3) is ∞: its condition holds for every δ, so no "
        "finite cap is implied by the theorem; then delta_max is None and needed False (never an infinite cap)",
    )
    reason: str | None = Field(default=None, description="why no cap is needed (needed False)")
    lambda_bar: float | None = Field(default=None, description="λ̄*(δ_max), bisection")
    bracket: list[float] | None = Field(default=None, description="the final [b_k, d_k], bisection")
    initial_upper: float | None = Field(default=None, description="d_0, the first upper bracket (q units)")
    steps: int | None = Field(default=None, description="bisection steps taken")
    trace: list[dict[str, float]] | None = Field(default=None, description="(L_k, λ̄*(L_k)), bisection")
    options: BisectionOptions | None = Field(default=None, description="the bisection's settings")
    window_start: str | None = Field(
        default=None, description="the window δ_max was computed for: its first interval, ISO 8601 UTC"
    )
    window_intervals: int | None = Field(default=None, description="the window's number of intervals N")
    verification: ShapingVerification | None = Field(
        default=None,
        description="how δ_max was verified against λ† and what it assumes (null in results stored before it existed)",
    )
    exempt: list[dict[str, Any]] | None = Field(
        default=None,
        description="unreachable exempt: the intervals above λ† even as q → 0 that δ_max leaves out of its promise, "
        "each {t, price, cause}; λ† holds on the others",
    )

    @classmethod
    def from_result(
        cls, result: solver.ShapingResult, options: BisectionOptions | None, inputs: JobInputs | None = None
    ) -> ShapingOutcome:
        window: dict[str, Any] = {}
        if inputs is not None:
            window = {"window_start": inputs.community.start, "window_intervals": inputs.community.horizon}
        searched = ShapingMethod(result.method).searches
        return cls(**result.to_dict(), options=options if searched else None, **window)
