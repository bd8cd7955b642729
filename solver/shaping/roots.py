"""The searches for δ_max on λ̄*(δ): Algorithm 1's bisection, regula falsi (Illinois), and the
safe search that scans λ̄* from below and narrows only its first crossing of λ†, each with how
it verified its answer."""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable

from ..errors import InvalidMarketError, SolverError
from ..model import Market
from ..outcomes import ShapingResult, Verification, VerifiedOn
from .bounds import _require_finite
from .box import _box_safe
from .options import BOX_SAMPLES, SCAN_POINTS, PriceFn
from .prices import SAFEGUARD, _root_bracket, _TimedPrice, _uniform_q_price, _upper_bracket, _via_market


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
    corner is not the worst case — or with devices (bounds: no result says the corner is the worst
    case), and not for regulation markets (the corner was the worst in every one measured; their
    speed is kept).  ``detail["box_check"]`` reports it.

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
    # devices too: no result says the corner is their worst case
    tracking = any(a.tracking for a in market.agents) or market.has_devices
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
