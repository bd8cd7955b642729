"""The options of the δ_max searches (Section IV, Algorithm 1 and the safe search): the methods,
the scan and box points, the bracket's allowance, the corner q → 0."""

from __future__ import annotations

from collections.abc import Callable

from ..model import Market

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
#: a market's largest price, as a search evaluates λ̄*(δ) at the corner market of δ
PriceFn = Callable[[Market], float]
