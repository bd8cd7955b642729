"""Results over many clearings: a δ_max with how it was verified (:class:`ShapingResult`), a cap
checked against λ† (:class:`CapCheck`) and a rolling simulation (:class:`RollingResult`).

Prices and money follow the sign conventions of :mod:`solver.result`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .model import FloatArray
from .result import CERT_TOL, Certificate

__all__ = ["CapCheck", "RollingResult", "ShapingResult", "Verification", "VerifiedOn"]


@dataclass(frozen=True)
class VerifiedOn:
    """Where a δ_max was checked against λ†: what was evaluated, counted from what the search did.

    ``scan_points``: corner points q = δ·1 of the safe search's scan from below, δ ≤ δ_max, with
    λ̄*(δ) ≤ λ† (0 without a scan); ``box_points``: points q = δ·u of the box (0, δ]ⁿ, δ ≤ δ_max,
    with max_t λ*_t ≤ λ† (0 when the box was not checked); ``box_steps``: the halvings of [0, δ]
    by which the box check lowered δ_max (0 when it passed or did not run); ``bracket``: the final
    [b, d] with λ̄*(b) ≤ λ† < λ̄*(d), both evaluated (None for a closed form or the grid's verdict).
    """

    scan_points: int = 0
    box_points: int = 0
    box_steps: int = 0
    bracket: tuple[float, float] | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "scan_points": self.scan_points,
            "box_points": self.box_points,
            "box_steps": self.box_steps,
            "bracket": list(self.bracket) if self.bracket is not None else None,
        }


@dataclass(frozen=True)
class Verification:
    """How a δ_max was verified against λ†, and what it assumes.

    ``verified``: λ̄* ≤ λ† was checked at points below δ_max placed to find a crossing of λ† (the
    safe search's scan from below, and its box points), not only at the bracket's lower end
    b = δ_max.  ``assumes_monotone``: the cap holds only if λ̄*(δ) is non-decreasing on (0, δ_max]
    (Algorithm 1 and the root finder: a crossing of λ† below b is assumed absent, not searched
    for).  ``basis``: ``"search"`` (λ̄* evaluated by clearing), ``"theorem"`` (a closed-form
    sufficient bound of Theorem 2 or 3, nothing evaluated) or ``"grid"`` (unlimited grid import at
    π_t ≤ λ† bounds every price: no cap is needed, nothing to evaluate).  ``verified_on``: the
    points (:class:`VerifiedOn`); ``statement``: all of it in one line.
    """

    verified: bool
    assumes_monotone: bool
    basis: str
    statement: str
    verified_on: VerifiedOn = field(default_factory=VerifiedOn)

    def to_dict(self) -> dict[str, Any]:
        return {
            "verified": self.verified,
            "assumes_monotone": self.assumes_monotone,
            "basis": self.basis,
            "verified_on": self.verified_on.to_dict(),
            "statement": self.statement,
        }


@dataclass(frozen=True)
class ShapingResult:
    """A shaping cap δ_max on ‖Q_i‖₂ (Theorems 2, 3 or Algorithm 1).

    For the searches (``method`` ``"bisection"``, ``"safe"``, ``"regula-falsi"``): ``lambda_bar``
    is λ̄*(δ_max) of eq. (52), ``bracket`` the final [b_k, d_k], ``trace`` the (L_k, λ_k)
    pairs, one per clearing after the bracketing (``detail["evaluations"]`` counts them all
    for ``"safe"`` and ``"regula-falsi"``); δ_max is b_k, the largest δ verified to give
    λ̄* ≤ λ†.

    ``needed`` is False when no cap is needed (unlimited grid import at π_t ≤ λ† bounds every
    price): then ``delta_max`` is ``math.inf`` and ``detail["reason"]`` says why;
    :meth:`to_dict` writes ``"delta_max": null`` with ``"needed": false`` (JSON has no ∞).

    ``unbounded`` is True when a closed-form bound (Theorem 2 or 3) is ∞: its condition holds
    for every δ (e.g. A_i = 0 for every agent), so no finite cap is implied by the theorem;
    then ``delta_max`` is ``math.inf``, ``needed`` False and ``detail["reason"]`` says so, and
    :meth:`to_dict` writes ``"delta_max": null, "unbounded": true`` — the same shape as the
    grid's "not needed" (``unbounded`` false there).  :meth:`to_dict` never holds ∞ or NaN.

    ``verification`` says how δ_max was verified against λ† (:class:`Verification`: evaluated by a
    search, or a theorem's bound, or the grid's verdict; what it assumes) — ``"verification"`` in
    :meth:`to_dict`.
    """

    delta_max: float
    method: str
    price_threshold: float
    lambda_bar: float | None = None
    bracket: tuple[float, float] | None = None
    trace: tuple[tuple[float, float], ...] = ()
    initial_upper: float | None = None
    seconds: float = 0.0
    iterations: int = 0
    detail: dict[str, Any] = field(default_factory=dict)
    needed: bool = True
    unbounded: bool = False
    verification: Verification | None = None
    #: the intervals left out of the promise (``unreachable="exempt"``): above λ† even as q → 0,
    #: each with its cause (:class:`solver.affordability.OverThreshold`); λ† holds on the others
    exempt: tuple[Any, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "delta_max": self.delta_max if np.isfinite(self.delta_max) else None,
            "needed": self.needed,
            "unbounded": self.unbounded,
            "method": self.method,
            "price_threshold": self.price_threshold,
            "seconds": self.seconds,
            "verification": None if self.verification is None else self.verification.to_dict(),
        }
        if self.exempt:
            out["exempt"] = [o.to_dict() for o in self.exempt]
        if self.method in ("bisection", "safe", "regula-falsi"):
            out.update(
                {
                    "lambda_bar": self.lambda_bar,
                    "bracket": list(self.bracket) if self.bracket else None,
                    "initial_upper": self.initial_upper,
                    "steps": self.iterations,
                    "trace": [{"L": L, "lambda": lam} for L, lam in self.trace],
                }
            )
        out.update(self.detail)
        safe: dict[str, Any] = _json_safe(out)
        return safe


def _json_safe(value: Any) -> Any:
    """``value`` with every non-finite float replaced by None (JSON has no ∞ or NaN)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


@dataclass(frozen=True)
class CapCheck:
    """Whether a submitted preference satisfies the cap: ‖Q_i‖₂ ≤ δ_max."""

    accepted: bool
    value: float
    cap: float
    reason: str


@dataclass(frozen=True)
class RollingResult:
    """A receding-horizon (rolling) operation over S steps with a window of W intervals.

    Step s clears the market over the intervals s..s+W−1 from the carried state and commits
    its first interval.  Prices follow the sign convention of the module docstring:
    ``prices[s]`` is the committed λ_s ≥ 0 (currency/kWh in the community microgrid), the
    first price of step s's clearing, ``window_prices[s]`` (W,) that clearing's whole λ*.

    ``inputs[name]`` (S, m): the committed u_i(s); ``states[name]`` (S+1, d): x_i(0) and
    the carried x_i(s+1) (x_i(1) of step s's clearing); ``demand``/``supply`` (S,): Σ_i h_i
    and C at the committed interval.  Per step: ``status``, ``iterations``, ``kkt_residual``
    (:attr:`KKTResiduals.max`) and ``certificates``: the step's clearing's own verdict
    (:func:`solver.certify`, ``ClearingResult.certificate``) — ``certified[s]`` and
    ``certificate_residual[s]`` (its largest per-interval residual) are read from it, and
    ``certificate_tol`` is its tolerance (:data:`solver.CERT_TOL`).
    """

    prices: FloatArray
    window_prices: FloatArray
    inputs: dict[str, FloatArray]
    states: dict[str, FloatArray]
    demand: FloatArray
    supply: FloatArray
    status: tuple[str, ...]
    iterations: NDArray[np.int64]
    kkt_residual: FloatArray
    certificates: tuple[Certificate, ...]
    window: int
    engine: str
    seconds: float
    price_threshold: float | None = None

    @property
    def steps(self) -> int:
        """S, the number of committed intervals."""
        return int(self.prices.shape[0])

    @property
    def max_price(self) -> float:
        return float(np.max(self.prices))

    @property
    def argmax_s(self) -> int:
        return int(np.argmax(self.prices))

    @property
    def certified(self) -> NDArray[np.bool_]:
        """Per step: its clearing's certificate certified the prices."""
        return np.array([c.certified for c in self.certificates], dtype=bool)

    @property
    def certificate_residual(self) -> FloatArray:
        """Per step: the largest per-interval residual of its clearing's certificate."""
        return np.array([c.max_residual for c in self.certificates], dtype=np.float64)

    @property
    def certificate_tol(self) -> float:
        """The certificates' tolerance (every step's is :data:`solver.CERT_TOL`)."""
        return max((c.tol for c in self.certificates), default=CERT_TOL)

    @property
    def all_certified(self) -> bool:
        return bool(np.all(self.certified))

    @property
    def worst_residual(self) -> float:
        """The largest certificate residual over the steps."""
        return float(np.max(self.certificate_residual))

    @property
    def above_threshold(self) -> int | None:
        """How many committed prices exceed λ† (up to the solver's accuracy); None without a λ†."""
        if self.price_threshold is None:
            return None
        return int(np.count_nonzero(self.prices > self.price_threshold * (1.0 + 1e-4) + 1e-9))

    def to_dict(self) -> dict[str, Any]:
        return {
            "prices": self.prices.tolist(),
            "max_price": self.max_price,
            "argmax_s": self.argmax_s,
            "price_threshold": self.price_threshold,
            "above_threshold": self.above_threshold,
            "steps": self.steps,
            "window": self.window,
            "demand_kwh": self.demand.tolist(),
            "supply_kwh": self.supply.tolist(),
            "window_prices": self.window_prices.tolist(),
            "agents": [
                {"name": name, "inputs": self.inputs[name].tolist(), "states": self.states[name].tolist()}
                for name in self.inputs
            ],
            "solver": {
                "engine": self.engine,
                "status": list(self.status),
                "iterations": self.iterations.tolist(),
                "kkt_residual": self.kkt_residual.tolist(),
                "seconds": self.seconds,
            },
            "certificate": {
                "tol": self.certificate_tol,
                "residual": self.certificate_residual.tolist(),
                "certified": [bool(c) for c in self.certified],
                "all_certified": self.all_certified,
                "worst_residual": self.worst_residual,
                "worst_interval": [c.worst_interval for c in self.certificates],
                "rule": [c.rule for c in self.certificates],
            },
        }
