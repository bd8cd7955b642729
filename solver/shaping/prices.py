"""λ̄*(δ) = max_{q ∈ (0, δ]ⁿ} max_t λ*_t (eq. 52) at the corner q_i = δ, the clearing each search
evaluates, timed against the search's limit, and the bracket [a, b] with λ̄*(a) ≤ λ† < λ̄*(b)
the root finders narrow."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from ..certificate import certify_problem
from ..clearing import DEFAULT_ENGINE, FALLBACK_STATUSES, solve_lq
from ..dispatch import clear
from ..engine import solve_dual
from ..errors import InvalidMarketError, NumericalError, SolverError
from ..lq import build
from ..model import FloatArray, Market
from ..terminal import cost_to_go, linear_term
from .options import PriceFn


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
