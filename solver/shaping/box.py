"""The box check of the safe search in tracking markets: λ̄* at points of the box (0, δ]ⁿ besides
its corner, lowering δ_max where one of them prices above λ†."""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np

from ..errors import NumericalError, SolverError
from ..model import FloatArray, Market
from .prices import _default_max_price, _TimedPrice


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
