"""Social shaping: caps δ_max on ‖Q_i‖₂ that keep λ*_t ≤ λ† (Section IV).

* Theorem 2 (quadratic programming) and Theorem 3 (dynamic programming): closed-form sets
  of admissible δ_max; both are linear in δ, so δ_max is a minimum of ratios.
* Algorithm 1: bisection on λ̄*(δ) = max_{q ∈ (0, δ]ⁿ} max_t λ*_t (eq. 52), evaluated as the
  paper does at the corner q_i = δ.  :func:`corner_check` searches the box for prices above
  the corner's.
* The safe search (:func:`safe_bisection`, :func:`delta_max`'s default): λ̄* scanned from below
  and only its first crossing of λ† narrowed, the box checked in tracking markets — Algorithm 1
  assumes λ̄* non-decreasing, which tracking markets need not be.

Every result says how δ_max was verified (:class:`~solver.result.Verification`): on which
points λ̄* ≤ λ† was evaluated, and whether it assumes λ̄* monotone.

With a grid connection (docs/grid.md): unlimited import at π_t ≤ λ† at every interval
bounds every price (λ*_t ≤ π_t), so no cap is needed — :func:`delta_max` returns
δ_max = ∞ with ``needed`` False, for every method; unlimited export at ρ_t > λ† floors the
price above λ† (λ*_t ≥ ρ_t) whatever the preferences, so no cap can help — an
:class:`~solver.errors.InfeasibleError` names the interval.  Otherwise Algorithm 1 runs on
the extended market (the grid included in every clearing), and the closed forms of
Theorems 2 and 3 are computed as written, without the grid: with import their sufficiency
is measured, not proved (the result's ``detail["grid"]`` says so).
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from .affordability import OverThreshold, over_threshold
from .certificate import certify_problem
from .clearing import DEFAULT_ENGINE, FALLBACK_STATUSES, solve_lq
from .dispatch import clear
from .engine import solve_dual
from .errors import InfeasibleError, InvalidMarketError, NumericalError, SolverError, ThresholdUnreachableError
from .lq import build
from .model import FloatArray, Market
from .result import CapCheck, ClearingResult, ShapingResult, Verification, VerifiedOn
from .terminal import cost_to_go, linear_term

METHODS = ("bisection", "theorem2", "theorem3", "safe", "regula-falsi")
#: points of (0, d_ϱ] on which :func:`safe_bisection` scans λ̄* from below by default
SCAN_POINTS = 24
#: random points of the box (0, δ]ⁿ that :func:`safe_bisection` checks by default in tracking markets
BOX_SAMPLES = 8
#: clearings allowed for a searched δ_max's bracket in :func:`planned_clearings`: λ̄* at d_ϱ and
#: after each of up to 9 doublings (d_ϱ = 512 from the default initial upper end 1)
BRACKET_ALLOWANCE = 10
#: the methods that search λ̄*(δ) by clearing (the others are closed forms)
SEARCHES = ("bisection", "safe", "regula-falsi")
#: q → 0 in :func:`require_reachable`: the corner δ = FLOOR_FRACTION · d_0 (d_0 the initial upper end)
FLOOR_FRACTION = 1e-9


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


PriceFn = Callable[[Market], float]


def _max_over(prices: FloatArray, exempt: frozenset[int]) -> float:
    """max_t λ*_t over the intervals not ``exempt`` (0 where every one is)."""
    lam = np.asarray(prices, dtype=np.float64)
    if not exempt:
        return float(np.max(lam))
    keep = np.ones(lam.shape[0], dtype=bool)
    keep[[t for t in exempt if t < lam.shape[0]]] = False
    return float(np.max(lam[keep])) if keep.any() else 0.0


def _default_max_price(engine: str | None, exempt: frozenset[int] = frozenset()) -> PriceFn:
    """max_t λ*_t (over the intervals not ``exempt``) by clearing; each clearing is warm-started at
    the previous one's prices.

    (Algorithm 1's successive markets differ only in q, so the previous λ* is a close start
    for the ``"newton"`` engine; the ``"cvxpy"`` engine ignores it.)
    """
    previous: list[FloatArray] = []

    def f(m: Market) -> float:
        if m.infinite:
            return _max_over(clear(m, engine=engine).prices, exempt)
        start = previous[0] if previous else None
        result = solve_lq(build(m), engine=engine, price_threshold=m.price_threshold, warm_start=start)
        previous[:] = [result.prices]
        return _max_over(result.prices, exempt)

    return f


def _via_market(market: Market, price: PriceFn) -> Callable[[float], float]:
    def lam_bar(delta: float) -> float:
        return price(market.with_uniform_q(delta))

    return lam_bar


def _uniform_q_price(
    market: Market, engine: str | None, exempt: frozenset[int] = frozenset()
) -> Callable[[float], float]:
    """δ ↦ λ̄*(δ) = max_t λ*_t with every Q_i = δ·I (the corner of eq. 52), t over the intervals
    not ``exempt``.

    With the ``"newton"`` engine the canonical problem (:mod:`solver.lq`) is built once and
    only Q_i = Q_T,i = δ·I change between calls.  Each solve is warm-started at the prices
    linearly interpolated (or extrapolated) in δ from the two nearest δ solved so far —
    λ*(δ) is smooth, so late in the bisection the start is already within the tolerance —
    and is certified by the engine's KKT residual bound (a stop at the rounding floor,
    :data:`solver.engine.FLOOR_FACTOR`, by :func:`solver.certify` instead); where the Newton engine
    fails (a status of :data:`solver.clearing.FALLBACK_STATUSES`, a floor stop the certificate
    refuses included) the evaluation falls back to the reference engine's certified prices, as
    :func:`solver.clear` does.  Other engines clear
    ``market.with_uniform_q(δ)`` (:func:`_default_max_price`).
    """
    if (engine or DEFAULT_ENGINE) != "newton":
        return _via_market(market, _default_max_price(engine, exempt))
    base = build(market)
    solved: dict[float, FloatArray] = {}

    def start(delta: float) -> FloatArray | None:
        if len(solved) < 2:
            return next(iter(solved.values()), None)
        below = [x for x in solved if x < delta]
        above = [x for x in solved if x > delta]
        if below and above:
            x0, x1 = max(below), min(above)
        else:
            x0, x1 = sorted(solved, key=lambda x: abs(x - delta))[:2]
        w = (delta - x0) / (x1 - x0)
        return np.maximum((1.0 - w) * solved[x0] + w * solved[x1], 0.0)

    lam_T = market.terminal_price

    def lam_bar(delta: float) -> float:
        groups = []
        for g in base.groups:
            qI = np.broadcast_to(delta * np.eye(g.d), g.Q.shape)
            # the terminal weight as build() makes it for Q_i = δ·I: δ·I, or the cost-to-go P_i(λ̄) at δ·I
            QT, qT = qI, np.zeros_like(g.qT)
            if lam_T is not None:
                QT = cost_to_go(g.A, g.B, np.ascontiguousarray(qI), g.R, g.H, lam_T)
                if g.has_linear:
                    qT = linear_term(g.A, g.B, g.R, g.H, QT, g.g[:, -1], lam_T)
            groups.append(replace(g, Q=qI, QT=QT, qT=qT))
        problem = replace(base, groups=tuple(groups))
        try:
            sol = solve_dual(problem, warm_start=start(delta))
            # a stop at the rounding floor is only as good as its certificate (as in solver.clear)
            if sol.rounding_floor and not certify_problem(problem, sol.prices)[0].certified:
                raise NumericalError("stopped at the rounding floor, not certified", status="not_certified")
            prices = sol.prices
        except NumericalError as exc:  # as solver.clear does: the certified reference before giving up
            if exc.status not in FALLBACK_STATUSES:
                raise
            prices = solve_lq(problem, engine="cvxpy").prices  # raises "inaccurate" unless certified
        solved[delta] = prices
        return _max_over(prices, exempt)

    return lam_bar


class _TimedPrice:
    """λ̄*(δ) = ``evaluate(δ)``, counted, refused once ``time_limit`` seconds have passed since
    the search began (``NumericalError`` with status ``"time_limit"``, checked before each call)."""

    def __init__(self, evaluate: Callable[[float], float], what: str, time_limit: float | None) -> None:
        self.evaluate, self.what, self.time_limit = evaluate, what, time_limit
        self.t0 = time.perf_counter()
        self.evaluations = 0

    def __call__(self, delta: float) -> float:
        if self.time_limit is not None and time.perf_counter() - self.t0 > self.time_limit:
            raise NumericalError(
                f"{self.what} hit its time limit of {self.time_limit:g} s after {self.evaluations} evaluations of λ̄*",
                status="time_limit",
            )
        self.evaluations += 1
        return self.evaluate(delta)


def _upper_bracket(
    lam_bar: Callable[[float], float], threshold: float, initial_upper: float, max_doublings: int
) -> tuple[float, float, int]:
    """Algorithm 1's first phase: d_ϱ = ``initial_upper`` doubled until λ̄*(d_ϱ) > λ† (at most
    ``max_doublings`` times); (d_ϱ, λ̄*(d_ϱ), doublings)."""
    if not (np.isfinite(initial_upper) and initial_upper > 0):
        raise InvalidMarketError(
            f"initial_upper (d_ϱ) must be a positive number, got {initial_upper!r}", field="initial_upper", rule="range"
        )
    d = float(initial_upper)
    top = lam_bar(d)
    doublings = 0
    while top <= threshold:
        if doublings >= max_doublings:
            raise SolverError(
                f"λ̄*(δ) stays ≤ λ† = {threshold:g} up to δ = {d:g}: the price never exceeds the threshold, "
                "so no finite cap is needed"
            )
        d *= 2.0
        top = lam_bar(d)
        doublings += 1
    return d, top, doublings


Step = Callable[[int, float, float, float, float], None]

#: the root finder bisects once this many trials in a row have not halved the bracket
SAFEGUARD = 3


def _root_bracket(
    lam_bar: Callable[[float], float],
    threshold: float,
    b: float,
    lam_b: float | None,
    d: float,
    lam_d: float,
    width: float,
    max_steps: int,
    on_step: Step | None = None,
) -> tuple[float, float | None, float, list[tuple[float, float]]]:
    """Shrink a bracket of λ̄*(δ) = λ† until d − b ≤ ``width``: Illinois regula falsi, safeguarded.

    The bracket [b, d] has λ̄*(b) ≤ λ† (verified, or b = 0 with ``lam_b`` None) and
    λ̄*(d) > λ† (verified).  Each trial is the false-position root of f(δ) = λ̄*(δ) − λ† on the
    bracket — f(b) = −λ† at an unverified b = 0, a lower bound (λ̄* ≥ 0; exact for a
    regulation market) used only to place the trial — with the Illinois rule (an end kept
    twice in a row has its f halved), and is kept strictly inside: at least
    τ = min(width/2, (d − b)/4) from each end, so that once the estimate has converged the
    next trial straddles the root and closes the bracket.  When :data:`SAFEGUARD` trials in a
    row have not halved the bracket the next one is the midpoint (so never more than
    SAFEGUARD + 1 times bisection's count).
    A trial with λ̄* > λ† becomes d, one with λ̄* ≤ λ† becomes b (λ̄* = λ† exactly: b = d).
    Returns (b, λ̄*(b) or None, d, trace of (δ, λ̄*(δ))); ``on_step(k, b, d, δ, λ̄*(δ))``
    after each trial.
    """
    fb = (lam_b if lam_b is not None else 0.0) - threshold
    fd = lam_d - threshold
    trace: list[tuple[float, float]] = []
    kept = 0  # +1: b kept (d moved) in a row, −1: d kept
    widths = [d - b]
    bisect = False
    while d - b > width and len(trace) < max_steps:
        w = d - b
        tau = min(0.5 * width, 0.25 * w)
        if bisect or not (fd > fb):
            L = 0.5 * (b + d)
        else:
            L = b - fb * w / (fd - fb)
            L = min(max(L, b + tau), d - tau)
        value = lam_bar(L)
        trace.append((L, value))
        f = value - threshold
        if f > 0.0:
            d, fd = L, f
            kept = kept + 1 if kept > 0 else 1
            if kept >= 2:
                fb *= 0.5
        elif f < 0.0:
            b, fb, lam_b = L, f, value
            kept = kept - 1 if kept < 0 else -1
            if kept <= -2:
                fd *= 0.5
        else:
            b = d = L
            lam_b = value
        if on_step is not None:
            on_step(len(trace), b, d, L, value)
        widths.append(d - b)
        bisect = len(widths) > SAFEGUARD and widths[-1] > 0.5 * widths[-1 - SAFEGUARD]
    return b, lam_b, d, trace


def bisection(
    market: Market,
    *,
    initial_upper: float = 1.0,
    steps: int = 30,
    tol: float | None = None,
    max_doublings: int = 60,
    engine: str | None = None,
    progress: Callable[[int, int, float, float, float, float], None] | None = None,
    max_price: PriceFn | None = None,
    time_limit: float | None = None,
    exempt: frozenset[int] = frozenset(),
) -> ShapingResult:
    """Algorithm 1: bisection on λ̄*(δ) (eq. 52) with all q_i = δ.

    Starts from d_ϱ = ``initial_upper``, doubled until λ̄*(d_ϱ) > λ† (at most
    ``max_doublings`` times), then runs ``steps`` bisection steps (or stops when the bracket
    is narrower than ``tol``·d_ϱ).  δ_max is the lower end b_k of the final bracket: the
    largest δ at which λ̄* ≤ λ† was verified.  ``progress(k, K, b, d, L, λ)`` is called after
    each step.  ``time_limit`` bounds the whole bisection's wall time in seconds
    (``NumericalError`` with status ``"time_limit"``, checked before every evaluation of λ̄*).
    """
    t0 = time.perf_counter()
    _, threshold, _ = _require_finite(market, "bisection")
    if steps < 1:
        raise InvalidMarketError(f"steps must be ≥ 1, got {steps}", field="steps", rule="range")
    evaluate = _uniform_q_price(market, engine, exempt) if max_price is None else _via_market(market, max_price)
    lam_bar = _TimedPrice(evaluate, "δ_max bisection", time_limit)
    d, top, doublings = _upper_bracket(lam_bar, threshold, initial_upper, max_doublings)
    d0 = d
    b = 0.0
    lam_b: float | None = None
    trace: list[tuple[float, float]] = []
    k = 0
    for k in range(1, steps + 1):
        L = 0.5 * (b + d)
        lam_k = lam_bar(L)
        trace.append((L, lam_k))
        if lam_k > threshold:
            d = L
        elif lam_k < threshold:
            b, lam_b = L, lam_k
        else:
            b = d = L
            lam_b = lam_k
        if progress is not None:
            progress(k, steps, b, d, L, lam_k)
        if b == d or (tol is not None and (d - b) <= tol * d0):
            break
    if lam_b is None:
        raise SolverError(
            f"bisection found no δ in (0, {d0:g}) with λ̄*(δ) ≤ λ† = {threshold:g} after {k} steps; increase steps"
        )
    return ShapingResult(
        delta_max=b,
        method="bisection",
        price_threshold=threshold,
        lambda_bar=lam_b,
        bracket=(b, d),
        trace=tuple(trace),
        initial_upper=d0,
        seconds=time.perf_counter() - t0,
        iterations=k,
        detail={
            "lambda_bar_initial_upper": top,
            "doublings": doublings,
            **({"grid": "Algorithm 1 cleared the market with its grid connection"} if market.grid else {}),
        },
        verification=_monotone_verification("Algorithm 1", threshold, b, lam_b, d),
    )


def _monotone_verification(what: str, threshold: float, b: float, lam_b: float, d: float) -> Verification:
    """What a search that assumes λ̄* non-decreasing verified: λ̄*(b) ≤ λ† < λ̄*(d) on its bracket."""
    return Verification(
        verified=False,
        assumes_monotone=True,
        basis="search",
        statement=(
            f"assumes λ̄*(δ) non-decreasing ({what}); verified only at the bracket's lower end b = {b:.10g} "
            f"(λ̄* = {lam_b:.10g} ≤ λ† = {threshold:g}) and above λ† at d = {d:.10g}; not checked for a crossing below b"
        ),
        verified_on=VerifiedOn(bracket=(b, d)),
    )


def regula_falsi(
    market: Market,
    *,
    initial_upper: float = 1.0,
    steps: int = 30,
    tol: float | None = None,
    max_doublings: int = 60,
    engine: str | None = None,
    progress: Callable[[int, int, float, float, float, float], None] | None = None,
    max_price: PriceFn | None = None,
    time_limit: float | None = None,
    exempt: frozenset[int] = frozenset(),
) -> ShapingResult:
    """δ_max as Algorithm 1 defines it, with fewer clearings: a bracketed root finder on λ̄*(δ) − λ†.

    The same first phase as :func:`bisection` (d_ϱ = ``initial_upper`` doubled until
    λ̄*(d_ϱ) > λ†; the δ before the last doubling, if any, is the verified lower end), then
    :func:`_root_bracket` (Illinois regula falsi, each trial strictly inside the bracket)
    until the bracket [b, d] is as narrow as the bisection's after ``steps`` steps,
    d_ϱ·2^{−steps} (or ``tol``·d_ϱ when that is wider).  δ_max is b, the largest δ at which
    λ̄* ≤ λ† was verified — the same root as the bisection's, to the same bracket width, in
    about a third of the clearings on smooth λ̄*.  ``trace`` holds every trial (δ, λ̄*(δ));
    ``detail["evaluations"]`` counts every clearing, the bracketing included.
    ``progress(k, K, b, d, L, λ)`` after each trial with K = ``steps`` (the last call has
    k = K: the search ends early); ``time_limit`` as for :func:`bisection`.
    """
    t0 = time.perf_counter()
    _, threshold, _ = _require_finite(market, "regula-falsi")
    if steps < 1:
        raise InvalidMarketError(f"steps must be ≥ 1, got {steps}", field="steps", rule="range")
    evaluate = _uniform_q_price(market, engine, exempt) if max_price is None else _via_market(market, max_price)
    lam_bar = _TimedPrice(evaluate, "δ_max root finder", time_limit)
    b: float = 0.0
    lam_b: float | None = None
    below: list[float] = []

    def counted(delta: float) -> float:
        value = lam_bar(delta)
        if value <= threshold:
            below.append(value)
        return value

    d, top, doublings = _upper_bracket(counted, threshold, initial_upper, max_doublings)
    d0 = d
    if doublings:
        b, lam_b = 0.5 * d, below[-1]
    width = d0 * 2.0 ** (-steps)
    if tol is not None:
        width = max(width, tol * d0)

    def on_step(k: int, lo: float, hi: float, L: float, value: float) -> None:
        if progress is not None:
            done = hi - lo <= width
            progress(max(k, steps) if done else min(k, steps - 1), max(k, steps), lo, hi, L, value)

    b, lam_b, d, trace = _root_bracket(lam_bar, threshold, b, lam_b, d, top, width, (SAFEGUARD + 1) * steps, on_step)
    if lam_b is None:
        raise SolverError(
            f"the root finder found no δ in (0, {d0:g}) with λ̄*(δ) ≤ λ† = {threshold:g} after {len(trace)} trials; "
            "increase steps"
        )
    return ShapingResult(
        delta_max=b,
        method="regula-falsi",
        price_threshold=threshold,
        lambda_bar=lam_b,
        bracket=(b, d),
        trace=tuple(trace),
        initial_upper=d0,
        seconds=time.perf_counter() - t0,
        iterations=len(trace),
        detail={
            "lambda_bar_initial_upper": top,
            "doublings": doublings,
            "evaluations": lam_bar.evaluations,
            "established_by": "Illinois regula falsi on λ̄*(δ) − λ† to the bisection's bracket width",
            "bracket_width": width,
            **({"grid": "the root finder cleared the market with its grid connection"} if market.grid else {}),
        },
        verification=_monotone_verification("Algorithm 1's δ_max by a root finder", threshold, b, lam_b, d),
    )


def safe_bisection(
    market: Market,
    *,
    initial_upper: float = 1.0,
    scan: int = SCAN_POINTS,
    steps: int = 30,
    tol: float | None = None,
    max_doublings: int = 60,
    engine: str | None = None,
    time_limit: float | None = None,
    progress: Callable[[int, int, float, float, float, float], None] | None = None,
    refine: str = "regula-falsi",
    box: int | None = None,
    box_steps: int = 12,
    exempt: frozenset[int] = frozenset(),
) -> ShapingResult:
    """δ_max below the first crossing of λ̄*(δ) = λ† found from below (issue 13, point 4).

    Algorithm 1 assumes λ̄* grows with δ; in tracking markets it need not, and its bisection
    can land above a δ whose price exceeds λ†.  Here: bracket as Algorithm 1 does (d_ϱ doubled
    until λ̄*(d_ϱ) > λ†), then scan λ̄* upwards on ``scan`` points of (0, d_ϱ] — geometric from
    d_ϱ·2^{−scan/2} to d_ϱ/2, then uniform up to d_ϱ — and narrow only the bracket between the
    last scanned point with λ̄* ≤ λ† and the first with λ̄* > λ† (every scanned point below the
    returned δ_max was verified ≤ λ†).  ``refine`` narrows it: ``"regula-falsi"`` (default,
    :func:`_root_bracket`, to the width ``steps`` bisection steps would leave) or
    ``"bisection"`` (``steps`` halvings); both keep a verified λ̄* ≤ λ† at b and > λ† at d, so
    either returns a δ_max below a crossing inside that bracket.  ``detail["monotone_on_scan"]``
    says whether λ̄* was non-decreasing on the scanned points; ``detail["established_by"]``
    names the method.  Safe on the scanned grid and the final bracket, not proved between
    scanned points.  ``progress(k, K, b, d, L, λ)`` is called after each scanned point and each
    step of the narrowing, k of K = (scan points) + ``steps`` (a scan that crosses early, or a
    root finder that closes the bracket early, skips to its last number).

    Then the box (eq. 52 is a maximum over q ∈ (0, δ]ⁿ, not only its corner): with ``box`` = B > 0
    the prices are evaluated at δ·u for 2n coordinate points u (one agent at 1 and the rest at
    1/100, or the reverse) and B seeded random points of (10⁻³, 1]ⁿ (:func:`box_points`); where
    one exceeds λ†, δ_max is lowered by ``box_steps`` halvings of [0, δ_max] to the largest δ at
    which the corner and every box point were verified ≤ λ†.  ``box=None`` (the default) checks
    the box with B = 8 for markets with tracking agents — where λ̄* is not monotone and the
    corner is not the worst case — and not for regulation markets (the corner was the worst in
    every one measured; their speed is kept).  ``detail["box_check"]`` reports it.

    ``verification`` counts the points at which λ† was checked: the scanned corner points
    δ ≤ δ_max with λ̄*(δ) ≤ λ†, the box points q = δ·u (δ ≤ δ_max) with max_t λ*_t ≤ λ†, and the
    box halvings; a denser check is a larger ``scan`` (≥ 2) or ``box`` (≥ 0).
    """
    t0 = time.perf_counter()
    _, threshold, _ = _require_finite(market, "safe")
    if scan < 2:
        raise InvalidMarketError(f"scan must be ≥ 2, got {scan}", field="scan", rule="range")
    if box is not None and box < 0:
        raise InvalidMarketError(f"box must be ≥ 0, got {box}", field="box", rule="range")
    if refine not in ("regula-falsi", "bisection"):
        raise InvalidMarketError(
            f"refine must be 'regula-falsi' or 'bisection', got {refine!r}", field="refine", rule="choice"
        )
    lam_bar = _TimedPrice(_uniform_q_price(market, engine, exempt), "safe δ_max search", time_limit)
    d0, _, _ = _upper_bracket(lam_bar, threshold, initial_upper, max_doublings)
    half = scan // 2
    grid = sorted(
        {*(d0 * 2.0 ** (-k) for k in range(1, half + 1)), *(d0 * k / (scan - half) for k in range(1, scan - half + 1))}
    )
    scanned: list[tuple[float, float]] = []
    b, lam_b, d = 0.0, None, d0
    total = len(grid) + steps
    for k, delta in enumerate(grid, start=1):
        value = lam_bar(delta)
        scanned.append((delta, value))
        if value > threshold:
            d = delta
        else:
            b, lam_b = delta, value
        if progress is not None:
            progress(len(grid) if value > threshold else k, total, b, d, delta, value)
        if value > threshold:
            break
    values = [v for _, v in scanned]
    monotone = all(x <= y * (1.0 + 1e-9) for x, y in itertools.pairwise(values))
    trace: list[tuple[float, float]] = []
    if refine == "regula-falsi" and scanned[-1][1] > threshold:
        # the same bracket width as `steps` bisection steps of the crossing's bracket
        width = (d - b) * 2.0 ** (-steps)
        if tol is not None:
            width = max(width, tol * d0)

        def on_step(k: int, lo: float, hi: float, L: float, value: float) -> None:
            if progress is not None:
                done = hi - lo <= width or k >= steps
                progress(total if done else len(grid) + k, total, lo, hi, L, value)

        b, lam_b, d, trace = _root_bracket(
            lam_bar, threshold, b, lam_b, d, scanned[-1][1], width, (SAFEGUARD + 1) * steps, on_step
        )
    else:
        for _ in range(steps):
            if tol is not None and (d - b) <= tol * d0:
                break
            L = 0.5 * (b + d)
            lam_k = lam_bar(L)
            trace.append((L, lam_k))
            if lam_k > threshold:
                d = L
            else:
                b, lam_b = L, lam_k
            if progress is not None:
                progress(len(grid) + len(trace), total, b, d, L, lam_k)
    if lam_b is None:
        raise SolverError(
            f"the safe search found no δ in (0, {d0:g}) with λ̄*(δ) ≤ λ† = {threshold:g} after {len(trace)} steps; "
            "increase steps"
        )
    tracking = any(a.tracking for a in market.agents)
    samples = (BOX_SAMPLES if tracking else 0) if box is None else int(box)
    box_check: dict[str, object] | None = None
    box_ok, halvings = 0, 0
    if samples > 0:
        b, lam_b, d, box_check, box_ok, halvings = _box_safe(
            market, threshold, b, lam_b, d, samples, box_steps, lam_bar, engine, progress, total, exempt
        )
    scan_ok = sum(1 for x, v in scanned if v <= threshold and x <= b)
    checked = f"{scan_ok} scan point{'' if scan_ok == 1 else 's'}" + (f" and {box_ok} box points" if box_ok else "")
    lowered = f" (lowered by {halvings} box halvings)" if halvings else ""
    unboxed = ""
    if samples == 0:
        unboxed = "; the box (0, δ_max]ⁿ not checked (" + ("a regulation market" if box is None else "box = 0") + ")"
    verification = Verification(
        verified=scan_ok + box_ok > 0,
        assumes_monotone=False,
        basis="search",
        statement=(
            f"verified max_t λ*_t ≤ λ† = {threshold:g} at δ_max = {b:.10g} and on {checked} below it{lowered}"
            f"{unboxed}; not proved between the points"
        ),
        verified_on=VerifiedOn(scan_points=scan_ok, box_points=box_ok, box_steps=halvings, bracket=(b, d)),
    )
    return ShapingResult(
        delta_max=b,
        method="safe",
        price_threshold=threshold,
        lambda_bar=lam_b,
        bracket=(b, d),
        trace=tuple(trace),
        initial_upper=d0,
        seconds=time.perf_counter() - t0,
        iterations=len(trace),
        detail={
            "established_by": f"scan of λ̄* from below, then {refine} on the first crossing",
            "monotone_on_scan": monotone,
            "scan": [{"delta": x, "lambda": v} for x, v in scanned],
            "evaluations": lam_bar.evaluations,
            "box_check": box_check,
            **({"grid": "the safe search cleared the market with its grid connection"} if market.grid else {}),
        },
        verification=verification,
    )


def box_points(n: int, samples: int, seed: int = 0) -> FloatArray:
    """Directions u ∈ (0, 1]ⁿ at which eq. (52)'s box (0, δ]ⁿ is searched, as q = δ·u: for each agent
    the point with it at 1 and the others at 1/100 and the reverse, then ``samples`` seeded random
    points of (10⁻³, 1]ⁿ — :func:`corner_check`'s pattern, one row per point."""
    rows = []
    for i in range(n):
        one = np.full(n, 0.01)
        one[i] = 1.0
        rest = np.ones(n)
        rest[i] = 0.01
        rows += [one, rest]
    rng = np.random.default_rng(seed)
    return np.vstack([*rows, *rng.uniform(1e-3, 1.0, size=(samples, n))]) if rows else np.zeros((0, n))


def _box_safe(
    market: Market,
    threshold: float,
    b: float,
    lam_b: float,
    d: float,
    samples: int,
    box_steps: int,
    lam_bar: _TimedPrice,
    engine: str | None,
    progress: Callable[[int, int, float, float, float, float], None] | None,
    total: int,
    exempt: frozenset[int] = frozenset(),
) -> tuple[float, float, float, dict[str, object], int, int]:
    """The safe δ from the corner search lowered until the box points are ≤ λ† too (see
    :func:`safe_bisection`): (b, λ̄*(b), d, report, box points verified ≤ λ† at δ ≤ b, halvings)."""
    price = _default_max_price(engine, exempt)
    points = box_points(market.n, samples)
    #: per δ at which the box was evaluated: the points found ≤ λ† there
    below: list[tuple[float, int]] = []

    def worst(delta: float) -> tuple[float, list[float]]:
        top, at, ok = -math.inf, [delta] * market.n, 0
        for u in points:
            if lam_bar.time_limit is not None and time.perf_counter() - lam_bar.t0 > lam_bar.time_limit:
                raise NumericalError(
                    f"safe δ_max search hit its time limit of {lam_bar.time_limit:g} s checking the box",
                    status="time_limit",
                )
            lam_bar.evaluations += 1
            v = price(market.with_q((delta * u).tolist()))
            ok += int(v <= threshold)
            if v > top:
                top, at = v, (delta * u).tolist()
        below.append((delta, ok))
        if progress is not None:
            progress(total, total, 0.0, delta, delta, top)
        return top, at

    found, where = worst(b)
    report: dict[str, object] = {"points": int(points.shape[0]), "delta": b, "worst_max_price": found, "worst_q": where}
    if found <= threshold:
        report["passed"] = True
        return b, lam_b, d, report, int(points.shape[0]), 0
    # lower δ: [lo, hi] with the box and the corner verified ≤ λ† at lo (lo = 0 unverified) and not at hi
    lo, hi, lam_lo = 0.0, b, None
    for _ in range(box_steps):
        mid = 0.5 * (lo + hi)
        corner = lam_bar(mid)
        top, _ = worst(mid) if corner <= threshold else (corner, [])
        if max(corner, top) <= threshold:
            lo, lam_lo = mid, corner
        else:
            hi = mid
    if lam_lo is None:
        raise SolverError(
            f"the box (0, δ]ⁿ has prices above λ† = {threshold:g} at every δ tried down to {hi:g} "
            f"(at q = {where}); increase box_steps"
        )
    report.update(passed=False, lowered_to=lo, lowered_by=f"{box_steps} halvings of [0, {b:g}]")
    return lo, lam_lo, hi, report, sum(ok for delta, ok in below if delta <= lo), box_steps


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
