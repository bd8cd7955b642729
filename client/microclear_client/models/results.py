"""What a run and a δ_max computation answer, as the service stores and sends them.

A clearing's agent outcome (:class:`AgentResult`, the base of a schedule) and a computed δ_max
(:class:`ShapingOutcome`, with the search's settings and how it was verified): plain fields,
built on the service's side from the solver's results (``service.bridge``).  The stored
documents carry ``schema_version``; a change of shape is a new version and a data migration.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any, Final, Literal

from pydantic import BaseModel, ConfigDict, Field

from microclear_client.enums import ShapingMethod

__all__ = [
    "SCHEMA_VERSION",
    "UNREACHABLE",
    "AgentResult",
    "BisectionOptions",
    "Frozen",
    "RunSnapshot",
    "ShapingOutcome",
    "ShapingVerification",
    "Unreachable",
    "VerifiedPoints",
    "canonical_json",
    "sha256_of",
]

#: the version of every stored model; a change of shape is a new version and an Alembic data
#: migration of the stored rows (never a reader that guesses the shape)
SCHEMA_VERSION: Final = 3

Unreachable = Literal["refuse", "exempt"]
UNREACHABLE = (
    "where λ† cannot be met even as q → 0 (a tariff above it, a binding feeder, the references' own use): refuse "
    "(422 threshold-unreachable, naming the cause), or exempt those intervals and cap the rest (λ† holds on them)"
)


def canonical_json(value: Any) -> str:
    """``value`` as canonical JSON: sorted keys, no spaces, no NaN or ±∞."""
    return json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=False)


def sha256_of(value: Any) -> str:
    """SHA-256 of :func:`canonical_json` of ``value``: what a stored hash checks."""
    return hashlib.sha256(canonical_json(value).encode("utf-8")).hexdigest()


class Frozen(BaseModel):
    """An immutable stored document; unknown fields are refused."""

    # as JSON text, ±∞ and NaN are written as json.dumps writes them (Infinity, NaN), not as null
    model_config = ConfigDict(frozen=True, extra="forbid", ser_json_inf_nan="constants")

    def canonical_json(self) -> str:
        return canonical_json(self.model_dump(mode="json"))

    def sha256(self) -> str:
        """SHA-256 of the canonical JSON (sorted keys, no spaces): what a stored hash checks."""
        return sha256_of(self.model_dump(mode="json"))


class AgentResult(Frozen):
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


class BisectionOptions(Frozen):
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


class VerifiedPoints(Frozen):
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


class ShapingVerification(Frozen):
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


class ShapingOutcome(Frozen):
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


class RunSnapshot(BaseModel):
    """A clearing run's exact input as stored (``GET /clearings/{id}/snapshot``): re-solving it alone
    reproduces the run's prices.  The document as the service wrote it, its parts as JSON objects;
    the service's own model of it (``service.bridge.Snapshot``) validates it to replay."""

    model_config = ConfigDict(frozen=True, extra="allow", ser_json_inf_nan="constants")

    schema_version: int = Field(description="the stored schema's version")
    inputs: dict[str, Any] = Field(
        description="the community (window, λ†, grid origin), its agents with their forecasts, the grid, as_of"
    )
    shaping_cap: dict[str, Any] | None = Field(description="the cap δ_max in force, None without one")
    preferences: list[dict[str, Any]] = Field(description="per agent, the preference solved with (q or Q)")
    engine: str = Field(description="the solver engine")
    packages: dict[str, str] = Field(description="the Python and package versions that solved it")
