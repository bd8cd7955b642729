"""The closed forms of Section IV: Theorem 2's (quadratic programming) and Theorem 3's (dynamic
programming) sets of admissible δ_max, and what a grid connection alone decides (no cap
needed, or none can help)."""

from __future__ import annotations

import math
import time

import numpy as np

from ..errors import InfeasibleError, InvalidMarketError
from ..model import FloatArray, Market
from ..outcomes import ShapingResult, Verification
from .options import SEARCHES


def _constants(market: Market) -> tuple[float, float, float, float]:
    """(α, β, γ, ρ) of Assumption 3: max‖A_i‖, max‖B_i‖, max‖x_i(0)‖, min λ_min(H_i)."""
    alpha = max(float(np.linalg.norm(a.A, 2)) for a in market.agents)
    beta = max(float(np.linalg.norm(a.B, 2)) for a in market.agents)
    gamma = max(float(np.linalg.norm(a.x0)) for a in market.agents)
    rho = min(float(np.linalg.eigvalsh(a.H)[0]) for a in market.agents)
    return alpha, beta, gamma, rho


def _require_finite(market: Market, method: str) -> tuple[int, float, FloatArray]:
    if market.infinite or market.horizon is None:
        raise InvalidMarketError(
            f"{method} applies to a finite horizon; this market is infinite", field="horizon", rule="finite_horizon"
        )
    if market.price_threshold is None:
        raise InvalidMarketError(
            "shaping needs the price threshold λ† (price_threshold)", field="price_threshold", rule="required"
        )
    if any(a.tracking for a in market.agents) and method not in SEARCHES:
        raise InvalidMarketError(
            f"{method} is stated for regulation markets (x̄ = 0, no offset); use bisection for tracking agents",
            field="method",
            rule="regulation_only",
        )
    return market.horizon, market.price_threshold, market.total_supply()


def theorem2_bound(market: Market) -> ShapingResult:
    """δ_max from Theorem 2's set S*: the largest δ with, for every k ∈ T,

    δ Σ_{t=k+1}^{N} [γ α^{2t−k−1} + β Σ_{j=0, j≠k}^{t−1} √(C(j)/ρ) α^{2t−j−k−2}] ≤ √(C(k)ρ) λ† / (nβ).

    When every coefficient is zero (e.g. A_i = 0 for every agent) the condition holds for
    every δ: δ_max = ∞ with ``unbounded`` True and ``needed`` False — no finite cap is implied
    by the theorem (``detail["reason"]`` says so; :meth:`ShapingResult.to_dict` writes null).
    """
    return _closed_form(market, "theorem2")


def theorem3_bound(market: Market) -> ShapingResult:
    """δ_max from Theorem 3's set: for k = 0, δ Σ_{t=1}^{N} γ α^{2t−1} ≤ √(C(0)ρ) λ†/(nβ); for k ≥ 1,

    δ Σ_{t=k+1}^{N} [γ α^{2t−k−1} + β Σ_{j=0}^{k−1} √(C(j)/ρ) α^{2t−j−k−2}] ≤ √(C(k)ρ) λ† / (nβ).

    Unbounded as in :func:`theorem2_bound` when every coefficient is zero.
    """
    return _closed_form(market, "theorem3")


def _closed_form(market: Market, method: str) -> ShapingResult:
    t0 = time.perf_counter()
    if market.terminal_price is not None:
        raise InvalidMarketError(
            f"{method} is stated for the stage terminal weight φ_i = Q_i (Assumption 2); this market's terminal is "
            "the cost-to-go at λ̄ (terminal_price): use safe or bisection",
            field="method",
            rule="terminal",
        )
    N, threshold, C = _require_finite(market, method)
    empty = np.flatnonzero(C <= 0.0)
    if empty.size:
        t = int(empty[0])
        raise InvalidMarketError(
            f"{method} needs C(t) > 0 at every interval (its bound is √(C(k)ρ)·λ† / (nβ·…)); C({t}) = {C[t]:.6g}, "
            "an interval supplied by the grid only: use bisection",
            field="supply",
            rule="assumption_1",
        )
    alpha, beta, gamma, rho = _constants(market)
    n = market.n
    root = np.sqrt(C / rho)
    coeff = np.zeros(N)
    for k in range(N):
        s = 0.0
        for t in range(k + 1, N + 1):
            s += gamma * alpha ** (2 * t - k - 1)
            js = [j for j in range(t) if j != k] if method == "theorem2" else list(range(min(k, t)))
            s += beta * sum(root[j] * alpha ** (2 * t - j - k - 2) for j in js)
        coeff[k] = s
    rhs = np.sqrt(C * rho) * threshold / (n * beta)
    with np.errstate(divide="ignore"):
        ratios = np.where(coeff > 0, rhs / np.where(coeff > 0, coeff, 1.0), np.inf)
    k_star = int(np.argmin(ratios))
    unbounded = not math.isfinite(float(ratios[k_star]))
    detail: dict[str, object] = {
        "binding_interval": None if unbounded else k_star,
        "constants": {"alpha": alpha, "beta": beta, "gamma": gamma, "rho": rho},
        # JSON has no ∞: an interval whose condition holds for every δ is None
        "per_interval": [float(r) if math.isfinite(r) else None for r in ratios],
    }
    if unbounded:
        detail["reason"] = (
            f"the {method} bound is unbounded: its condition holds for every δ at every interval (each "
            f"coefficient is zero, α = max‖A_i‖ = {alpha:g}), so no finite cap is implied by the theorem"
        )
    if market.grid is not None:
        detail["grid"] = (
            f"the {method} bound is computed without the grid connection; with grid import its sufficiency "
            "(λ*_t ≤ λ†) is measured on random markets, not proved (docs/grid.md)"
        )
    theorem = "Theorem 2" if method == "theorem2" else "Theorem 3"
    if unbounded:
        statement = (
            f"{theorem}'s condition holds for every δ: no finite cap is implied (regulation markets), not evaluated"
        )
    else:
        statement = f"a sufficient bound by {theorem} (regulation markets), not evaluated"
    if market.grid is not None:
        statement += "; computed without the grid connection (with import its sufficiency is measured, not proved)"
    return ShapingResult(
        delta_max=math.inf if unbounded else float(ratios[k_star]),
        method=method,
        price_threshold=threshold,
        seconds=time.perf_counter() - t0,
        detail=detail,
        needed=not unbounded,
        unbounded=unbounded,
        verification=Verification(verified=False, assumes_monotone=False, basis="theorem", statement=statement),
    )


def grid_verdict(market: Market, method: str) -> ShapingResult | None:
    """What the grid connection alone says about the cap, before any shaping method runs.

    * unlimited export at ρ_t > λ† at some t: λ*_t ≥ ρ_t > λ† for every preference, so no
      cap can help — :class:`InfeasibleError` naming the first such interval;
    * unlimited import at π_t ≤ λ† at every t: λ*_t ≤ π_t ≤ λ† for every preference, so the
      cap is not needed — a ShapingResult with δ_max = ∞, ``needed`` False and
      ``detail["reason"]``;
    * otherwise None (the method runs).
    """
    grid = market.grid
    if grid is None or market.price_threshold is None:
        return None
    threshold = market.price_threshold
    floor = np.isinf(grid.export_capacity) & (grid.export_price > threshold)
    if np.any(floor):
        t = int(np.flatnonzero(floor)[0])
        raise InfeasibleError(
            f"no shaping cap can keep λ*_t ≤ λ† = {threshold:g}: at interval {t} the unlimited grid export at "
            f"ρ = {grid.export_price[t]:g} > λ† floors the price (λ*_t ≥ ρ_t whatever the preferences)",
            status="export_floor_above_threshold",
        )
    capped = np.isinf(grid.import_capacity) & (grid.import_price <= threshold)
    if not np.all(capped):
        return None
    return ShapingResult(
        delta_max=math.inf,
        method=method,
        price_threshold=threshold,
        needed=False,
        detail={
            "reason": (
                f"the unlimited grid import at π_t ≤ λ† = {threshold:g} (at most {float(np.max(grid.import_price)):g}) "
                "bounds every price, λ*_t ≤ π_t, whatever the preferences, so no cap is needed"
            )
        },
        verification=Verification(
            verified=False,
            assumes_monotone=False,
            basis="grid",
            statement=(
                "no cap is needed: the unlimited grid import at π_t ≤ λ† bounds every price (λ*_t ≤ π_t) "
                "whatever the preferences, so there is nothing to evaluate"
            ),
        ),
    )
