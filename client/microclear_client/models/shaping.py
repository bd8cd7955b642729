"""Shaping: the δ_max request and its result, and jobs with their progress."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator, model_validator

from microclear_client.enums import JobKind, ShapingMethod
from microclear_client.models._common import Lookahead, RunStatus, Timestamp, _Request
from microclear_client.models.results import ShapingOutcome


class DeltaMaxRequest(_Request):
    """Compute the shaping cap δ_max: the safe search (the default), the paper's Algorithm 1
    (bisection) or its root finder, or the Theorem 2 / 3 bounds."""

    method: ShapingMethod = Field(
        default=ShapingMethod.SAFE,
        description="bisection (the paper's Algorithm 1), theorem2, theorem3, safe (scan λ̄* from below, then "
        "narrow the first crossing: safe where λ̄* is not monotone), or regula-falsi (Algorithm 1's δ_max to the "
        "same bracket width by a root finder, in a third of the clearings)",
    )
    wait: Annotated[bool, Field(strict=True)] = Field(
        default=True, description="wait for the result (200), or answer 202 with the job's Location"
    )
    apply: Annotated[bool | None, Field(strict=True)] = Field(
        default=None,
        description="make the result the community's cap (default: true for the searches — safe, bisection, "
        "regula-falsi —, false for the theorem2 / theorem3 bounds, which are stored only)",
    )
    steps: Annotated[int | None, Field(strict=True, ge=1)] = Field(
        default=None,
        description="bisection steps (default MICROCLEAR_BISECTION_STEPS; at most MICROCLEAR_MAX_BISECTION_STEPS)",
    )
    scan: Annotated[int | None, Field(strict=True, ge=2, le=10_000)] = Field(
        default=None,
        description="method safe only: the points of (0, d_ϱ] on which λ̄* is scanned from below, a denser check "
        "with more (default 24; at most MICROCLEAR_MAX_SCAN_POINTS)",
    )
    box: Annotated[int | None, Field(strict=True, ge=0, le=10_000)] = Field(
        default=None,
        description="method safe only: random points of the box (0, δ]ⁿ checked besides its 2n coordinate points; "
        "0 checks no box (default 8 with tracking agents, 0 without; at most MICROCLEAR_MAX_BOX_SAMPLES)",
    )
    start: Timestamp | None = Field(
        default=None,
        description="the window to compute δ_max for (as POST /clear takes it): its first interval, ISO 8601 "
        "with offset; default the default window",
    )
    intervals: Annotated[int, Field(strict=True, ge=1, le=10_000)] | None = Field(
        default=None, description="the window's length in intervals (or give end)"
    )
    end: Timestamp | None = Field(default=None, description="the window's end (exclusive), on the grid")
    lookahead: Lookahead | None = Field(
        default=None,
        description="the window's lookahead, as POST /clear takes it (default the community's): δ_max keeps every "
        "price of the window solved, lookahead included, at or below λ†",
    )
    unreachable: Literal["refuse", "exempt"] = Field(
        default="refuse",
        description="where λ† cannot be met even as q → 0 (cause tariff, feeder_limit, tracking or terminal): refuse "
        "(422 threshold-unreachable naming the cause and the first interval) or exempt: cap the rest, the result "
        "listing the exempt intervals with their causes (result.exempt); a recomputed cap does the same",
    )

    @field_validator("scan", "box")
    @classmethod
    def _safe_only(cls, value: int | None, info: ValidationInfo) -> int | None:
        method = info.data.get("method")  # absent when the method itself was invalid
        if value is not None and method is not None and method != ShapingMethod.SAFE:
            raise ValueError(f"{info.field_name} applies to method safe only, not {method}")
        return value

    @model_validator(mode="after")
    def _one_length(self) -> DeltaMaxRequest:
        if self.intervals is not None and self.end is not None:
            raise ValueError("give intervals or end, not both")
        return self


class ShapingRead(BaseModel):
    """A computed δ_max."""

    id: int
    community_id: int
    method: ShapingMethod = Field(description="bisection, theorem2, theorem3, safe or regula-falsi")
    delta_max: float | None = Field(description="δ_max, the cap on q = ‖Q‖₂; null when no cap is needed")
    needed: bool = Field(
        description="false: no cap is needed (the grid's unlimited import at π_t ≤ λ†, or an unbounded "
        "theorem2 / theorem3 bound), see reason"
    )
    unbounded: bool = Field(
        default=False,
        description="the theorem's bound is ∞ (its condition holds for every δ): no finite cap is implied by the "
        "theorem; delta_max is null and no cap applies",
    )
    reason: str | None = Field(description="why no cap is needed, when it is not")
    applied: bool = Field(description="it became the community's cap")
    price_threshold: float = Field(description="λ†, currency/kWh")
    created_at: datetime
    result: ShapingOutcome = Field(
        description="the solver's ShapingResult (bracket, trace, λ̄*, timings, and how δ_max was verified)"
    )


class JobProgress(BaseModel):
    """A running bisection (Algorithm 1): step k of K, the bracket [b_k, d_k] and λ̄*(L_k)."""

    phase: str = Field(description="`bisection` (a δ_max job) or `recomputing cap` (a clearing job whose cap is stale)")
    step: int = Field(description="k, the bisection step just finished (1-based)")
    steps: int = Field(description="K, the number of steps configured (the bisection may stop earlier)")
    bracket: list[float] = Field(description="[b_k, d_k]: δ_max lies in this interval (q units, currency/°C²)")
    delta: float = Field(description="L_k, the δ tried at step k (the midpoint of the previous bracket)")
    lambda_bar: float = Field(description="λ̄*(L_k) = max_t λ*_t with every q_i = L_k, currency/kWh")
    price_threshold: float | None = Field(description="λ†, currency/kWh")
    updated_at: datetime


class JobRead(BaseModel):
    """A unit of solver work (``clear`` or ``delta_max``) and its progress."""

    model_config = ConfigDict(from_attributes=True)

    id: int
    kind: JobKind = Field(description="clear or delta_max")
    status: RunStatus
    community_id: int
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    result: dict[str, Any] | None = Field(description="clearing_run_id or shaping_result_id once succeeded")
    error: dict[str, Any] | None = Field(description="the problem document of a failed job")
    progress: JobProgress | None = Field(default=None, description="the last recorded step of a bisection, if any")
