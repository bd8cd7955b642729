"""Social shaping: caps δ_max on ‖Q_i‖₂ that keep λ*_t ≤ λ† (Section IV).

* Theorem 2 (quadratic programming) and Theorem 3 (dynamic programming): closed-form sets
  of admissible δ_max; both are linear in δ, so δ_max is a minimum of ratios.
* Algorithm 1: bisection on λ̄*(δ) = max_{q ∈ (0, δ]ⁿ} max_t λ*_t (eq. 52), evaluated as the
  paper does at the corner q_i = δ.  :func:`corner_check` searches the box for prices above
  the corner's.
* The safe search (:func:`safe_bisection`, :func:`delta_max`'s default): λ̄* scanned from below
  and only its first crossing of λ† narrowed, the box checked in tracking markets — Algorithm 1
  assumes λ̄* non-decreasing, which tracking markets need not be.

Every result says how δ_max was verified (:class:`~solver.outcomes.Verification`): on which
points λ̄* ≤ λ† was evaluated, and whether it assumes λ̄* monotone.

With a grid connection (docs/grid.md): unlimited import at π_t ≤ λ† at every interval
bounds every price (λ*_t ≤ π_t), so no cap is needed — :func:`delta_max` returns
δ_max = ∞ with ``needed`` False, for every method; unlimited export at ρ_t > λ† floors the
price above λ† (λ*_t ≥ ρ_t) whatever the preferences, so no cap can help — an
:class:`~solver.errors.InfeasibleError` names the interval.  Otherwise Algorithm 1 runs on
the extended market (the grid included in every clearing), and the closed forms of
Theorems 2 and 3 are computed as written, without the grid: with import their sufficiency
is measured, not proved (the result's ``detail["grid"]`` says so).

**Modules.**  :mod:`~solver.shaping.bounds`: Theorems 2 and 3 and the grid's verdict;
:mod:`~solver.shaping.prices`: λ̄*(δ) and the bracket; :mod:`~solver.shaping.roots`: bisection,
regula falsi and the safe search; :mod:`~solver.shaping.box`: the box check;
:mod:`~solver.shaping.options`: the searches' defaults.  This module: :func:`delta_max` (the
dispatcher), the clearings it plans, the reachability of λ† and the checks of a cap.
"""

from __future__ import annotations

import math
import time
from dataclasses import replace

import numpy as np

from ..affordability import OverThreshold, over_threshold
from ..clearing import DEVICE_ENGINE
from ..dispatch import clear
from ..errors import InvalidMarketError, ThresholdUnreachableError
from ..lq import build
from ..model import FloatArray, Market
from ..outcomes import CapCheck, ShapingResult
from ..result import ClearingResult
from .bounds import _require_finite, grid_verdict, theorem2_bound, theorem3_bound
from .box import box_points
from .options import (
    BOX_SAMPLES,
    BRACKET_ALLOWANCE,
    FLOOR_FRACTION,
    METHODS,
    SCAN_POINTS,
    SEARCHES,
    PriceFn,
)
from .prices import _default_max_price, _uniform_q_price
from .roots import bisection, regula_falsi, safe_bisection

__all__ = [
    "BOX_SAMPLES",
    "BRACKET_ALLOWANCE",
    "FLOOR_FRACTION",
    "METHODS",
    "SCAN_POINTS",
    "SEARCHES",
    "UNREACHABLE",
    "PriceFn",
    "_uniform_q_price",
    "bisection",
    "box_points",
    "check_cap",
    "corner_check",
    "delta_max",
    "grid_verdict",
    "planned_clearings",
    "regula_falsi",
    "require_reachable",
    "safe_bisection",
    "theorem2_bound",
    "theorem3_bound",
]


def planned_clearings(
    method: str, n: int, *, tracking: bool, steps: int = 30, scan: int = SCAN_POINTS, box: int | None = None
) -> int:
    """The clearings a δ_max by ``method`` plans on a market of n agents (``tracking``: some agent
    tracks a reference), with ``steps``, ``scan`` and ``box`` as given to :func:`delta_max`: what
    a budget should count.

    ``"bisection"`` and ``"regula-falsi"``: one clearing at q → 0 (:func:`require_reachable`), then
    :data:`BRACKET_ALLOWANCE` + ``steps`` (the root finder
    takes at most as many in the usual case, and stops early).  ``"safe"``: those plus its ``scan``
    points and, where it checks the box, the 2n + B box points once — B = ``box``, or with
    ``box=None`` :data:`BOX_SAMPLES` in tracking markets and none in regulation markets (as
    :func:`safe_bisection` decides).  ``"theorem2"`` / ``"theorem3"``: 1.  Not counted, being the
    exceptions: more doublings than the allowance, the root finder's safeguard steps, and a failed
    box check's lowering (up to ``box_steps`` × (2n + B + 1) more clearings).
    """
    if method not in METHODS:
        raise InvalidMarketError(
            f"unknown shaping method '{method}'; choose one of {', '.join(METHODS)}", field="method", rule="choice"
        )
    if method not in SEARCHES:  # a closed-form bound
        return 1
    planned = BRACKET_ALLOWANCE + steps + 1  # + 1: the clearing at q → 0 (require_reachable)
    if method == "safe":
        samples = (BOX_SAMPLES if tracking else 0) if box is None else box
        planned += scan + ((2 * n + samples) if samples > 0 else 0)
    return planned


def delta_max(market: Market, method: str = "safe", **options: object) -> ShapingResult:
    """δ_max by ``"safe"`` (the default, :func:`safe_bisection`: λ̄* scanned from below, safe where
    λ̄* is not monotone), ``"bisection"`` (the paper's Algorithm 1 as written, which assumes λ̄*
    non-decreasing: ask for it by name to reproduce the paper's figures), ``"theorem2"``,
    ``"theorem3"`` or ``"regula-falsi"`` (:func:`regula_falsi`: Algorithm 1's δ_max to the same
    bracket width in fewer clearings).  ``options`` go to the method (``scan`` and ``box`` to the
    safe search only).  ``result.verification`` says how δ_max was verified.

    With a grid connection :func:`grid_verdict` speaks first: δ_max = ∞ (``needed`` False)
    when unlimited import at π_t ≤ λ† bounds every price, an :class:`InfeasibleError` when
    unlimited export at ρ_t > λ† floors one above λ†.
    """
    if method not in METHODS:
        raise InvalidMarketError(
            f"unknown shaping method '{method}'; choose one of {', '.join(METHODS)}", field="method", rule="choice"
        )
    if market.has_devices:
        # no theorem covers bounds or a linear resource term: only the search that checks what it
        # assumes (its scan from below and its box samples) is offered, on the interior engine
        if method != "safe":
            why = (
                "Theorems 2 and 3 need H_i ≻ 0 and the unbounded Riccati response"
                if method in ("theorem2", "theorem3")
                else f"'{method}' assumes λ̄*(δ) non-decreasing, which no result states with bounds"
            )
            raise InvalidMarketError(
                f"δ_max by '{method}' is not stated for a market with devices (bounds or a linear resource "
                f"term): {why}; use the safe search (method 'safe'), which checks its scan and box samples "
                "(docs/devices.md)",
                field="method",
                rule="devices",
            )
        if options.get("engine") is None:
            options["engine"] = DEVICE_ENGINE
    if market.grid is not None:
        _require_finite(market, "bisection")
        verdict = grid_verdict(market, method)
        if verdict is not None:
            return verdict
    if method == "theorem2":
        return theorem2_bound(market)
    if method == "theorem3":
        return theorem3_bound(market)
    t0 = time.perf_counter()
    limit = options.get("time_limit")
    unreachable = options.pop("unreachable", "refuse")
    if unreachable not in UNREACHABLE:
        raise InvalidMarketError(
            f"unreachable must be one of {', '.join(UNREACHABLE)}, got {unreachable!r}",
            field="unreachable",
            rule="choice",
        )
    over: tuple[OverThreshold, ...] = ()
    try:
        require_reachable(
            market,
            engine=options.get("engine"),  # type: ignore[arg-type]
            initial_upper=float(options.get("initial_upper", 1.0)),  # type: ignore[arg-type]
            time_limit=limit,  # type: ignore[arg-type]
        )
    except ThresholdUnreachableError as exc:
        if unreachable == "refuse" or len(exc.over) >= build(market).T:
            raise
        over = exc.over  # the cap promises λ† on the other intervals (module docstring)
        options["exempt"] = frozenset(o.t for o in over)
    if limit is not None:  # the search has what the clearing at q → 0 left of the limit
        options["time_limit"] = max(float(limit) - (time.perf_counter() - t0), 0.0)  # type: ignore[arg-type]
    if method == "safe":
        result = safe_bisection(market, **options)  # type: ignore[arg-type]
    elif method == "regula-falsi":
        result = regula_falsi(market, **options)  # type: ignore[arg-type]
    else:
        result = bisection(market, **options)  # type: ignore[arg-type]
    return result if not over else _with_exempt(result, over)


def _with_exempt(result: ShapingResult, over: tuple[OverThreshold, ...]) -> ShapingResult:
    """``result`` of a search that left out the intervals ``over`` (above λ† at q → 0): recorded in
    ``exempt``, and said in its verification's statement."""
    first = over[0]
    causes = sorted({o.cause for o in over})
    note = (
        f" Exempt: {len(over)} interval{'s' if len(over) != 1 else ''} above λ† even as q → 0 (first t = "
        f"{first.t}, cause {', '.join(causes)}), where no cap can keep the promise; λ† holds on the others."
    )
    verification = result.verification
    if verification is not None:
        verification = replace(verification, statement=verification.statement + note)
    return replace(result, exempt=over, verification=verification)


#: what δ_max does where λ† cannot be met even as q → 0: refuse (ThresholdUnreachableError), or
#: exempt those intervals and cap the rest
UNREACHABLE = ("refuse", "exempt")


def require_reachable(
    market: Market, *, engine: str | None = None, initial_upper: float = 1.0, time_limit: float | None = None
) -> ClearingResult:
    """The clearing at q → 0 (every Q_i = δ·I with δ = :data:`FLOOR_FRACTION` · ``initial_upper``),
    if its prices are all ≤ λ†; else :class:`ThresholdUnreachableError` with the intervals above λ†
    and their causes (:mod:`solver.affordability`).

    A cap δ_max promises λ*_t ≤ λ† for every q ≤ δ_max, small q included; where the price at
    q → 0 is above λ† no cap keeps that promise (eq. 52's maximum over (0, δ]ⁿ is at least it).  In
    a regulation market the demand vanishes with q and so does the price; in a tracking market the
    effort weight R_i still pulls u_i towards the steady input ū_i that holds x̄_i, and where
    Σ_i h_i(ū_i(t)) exceeds what the community can get the price stays positive (``tracking``), at
    the tariff (``tariff``) or above it (``feeder_limit``).
    """
    _, threshold, _ = _require_finite(market, "safe")
    floor = clear(market.with_uniform_q(FLOOR_FRACTION * initial_upper), engine=engine, time_limit=time_limit)
    over = over_threshold(build(market), floor.prices, threshold)
    if market.terminal_price is not None:
        # at q → 0 a demand the balance prices is the terminal cost-to-go's (solver.affordability)
        over = tuple(replace(o, cause="terminal") if o.cause == "supply" else o for o in over)
    if over:
        first = over[0]
        why = {
            "tariff": "the grid's tariff sets the price there",
            "feeder_limit": "the import is at its limit (the feeder binds) and the price is above the tariff",
            "tracking": "the agents' references alone use more than the supply there",
            "supply": "the supply is short of the agents' demand there",
            "terminal": "the terminal cost-to-go stabilises an unstable agent beyond the window whatever q",
        }[first.cause]
        raise ThresholdUnreachableError(
            f"no shaping cap reaches λ† = {threshold:g}: even as q → 0 the price stays above it at {len(over)} "
            f"interval{'s' if len(over) != 1 else ''}, first t = {first.t} (λ = {first.price:.6g}, "
            f"cause '{first.cause}': {why})",
            over=over,
        )
    return floor


def corner_check(
    market: Market,
    delta: float,
    *,
    samples: int = 20,
    seed: int = 0,
    engine: str | None = None,
) -> dict[str, object]:
    """Is the corner q = δ·1 the worst case of eq. (52) on (0, δ]ⁿ?

    Evaluates max_t λ*_t at the corner, at each coordinate point (one q_i = δ, the rest
    small) and at ``samples`` random points of the box, and reports the worst found.  δ must
    be finite (δ_max = ∞ means no cap is needed: there is no box to search).
    """
    if not math.isfinite(delta) or delta <= 0.0:
        raise InvalidMarketError(
            f"corner_check needs a positive finite δ, got {delta!r} (δ_max = ∞ means no cap is needed)",
            field="delta",
            rule="finite",
        )
    price = _default_max_price(engine)
    n = market.n
    rng = np.random.default_rng(seed)
    corner = price(market.with_uniform_q(delta))
    points: list[FloatArray] = []
    for i in range(n):  # coordinate-wise: one agent at the cap, the others at δ/100
        q = np.full(n, delta / 100.0)
        q[i] = delta
        points.append(q)
        q2 = np.full(n, delta)  # the corner with one agent lowered
        q2[i] = delta / 100.0
        points.append(q2)
    points.extend(rng.uniform(delta * 1e-3, delta, size=(samples, n)))
    worst_q = np.full(n, delta)
    worst = corner
    for q in points:
        v = price(market.with_q(q.tolist()))
        if v > worst:
            worst, worst_q = v, q
    return {
        "delta": delta,
        "corner_max_price": corner,
        "worst_max_price": worst,
        "worst_q": worst_q.tolist(),
        "points_evaluated": len(points) + 1,
        "corner_is_worst": bool(worst <= corner * (1 + 1e-6)),
    }


def check_cap(delta_max: float, *, q: float | None = None, Q: FloatArray | None = None) -> CapCheck:
    """Accept or reject a submitted preference against the cap: ‖Q_i‖₂ ≤ δ_max (q for Q = q·I).

    ``delta_max = math.inf`` (no cap needed) accepts every preference.
    """
    if (q is None) == (Q is None):
        raise ValueError("give exactly one of q or Q")
    if q is not None:
        value = float(q)
        what = "q"
    else:
        value = float(np.linalg.norm(np.asarray(Q, dtype=float), 2))
        what = "‖Q‖₂"
    ok = value <= delta_max
    if math.isinf(delta_max) and delta_max > 0:
        reason = f"{what} = {value:.6g} is accepted: no shaping cap is needed (δ_max = ∞)"
    elif ok:
        reason = f"{what} = {value:.6g} is within the cap δ_max = {delta_max:.6g}"
    else:
        reason = f"{what} = {value:.6g} exceeds the shaping cap δ_max = {delta_max:.6g}"
    return CapCheck(accepted=ok, value=value, cap=float(delta_max), reason=reason)
