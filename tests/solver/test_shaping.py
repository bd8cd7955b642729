"""Social shaping: closed-form bounds are safe, Algorithm 1 is tight, the cap check decides."""

from __future__ import annotations

import itertools
import json
from pathlib import Path
from typing import TypedDict, cast

import numpy as np
import pytest

import solver
from solver.shaping import bisection
from tests.solver.audit import audit_market
from tests.solver.markets import random_market, tracking_market

#: the audit's tracking market (tests/solver/audit.py, seed 3) with λ† between the dip and the bump
#: of its λ̄*(δ): it crosses λ† near δ = 0.003, stays above it at δ = 0.024 (0.13969), falls back
#: under it and crosses again near δ = 0.16 — where Algorithm 1's bisection from d_ϱ = 1 lands
AUDIT_TRACKING_THRESHOLD = 0.139


class _SafeOptions(TypedDict, total=False):
    """The safe search's options as ``delta_max(market, **options)`` takes them (never its ``method``)."""

    scan: int
    box: int


def _worst(check: dict[str, object]) -> float:
    """The worst max price a corner_check found (its report is typed ``dict[str, object]``)."""
    return cast(float, check["worst_max_price"])


@pytest.fixture(scope="module")
def market(paper_finite_path: Path) -> solver.Market:
    return solver.load_market(paper_finite_path)


@pytest.mark.parametrize("method", ["theorem2", "theorem3"])
def test_delta_max_closed_form_is_safe(market: solver.Market, method: str) -> None:
    """Theorems 2 and 3: every Q_i with ‖Q_i‖ ≤ δ_max keeps λ*_t ≤ λ†."""
    r = solver.delta_max(market, method=method)
    assert r.delta_max > 0
    assert solver.clear(market.with_uniform_q(r.delta_max)).max_price <= 20.0
    rng = np.random.default_rng(1)
    for _ in range(3):
        assert solver.clear(market.with_q(rng.uniform(0, r.delta_max, 3).tolist())).max_price <= 20.0


@pytest.mark.parametrize("seed", range(3))
def test_delta_max_theorem3_bound_holds_on_random_markets(seed: int) -> None:
    m = random_market(seed, n=3, N=5, price_threshold=5.0)
    for method in ("theorem2", "theorem3"):
        r = solver.delta_max(m, method=method)
        assert solver.clear(m.with_uniform_q(r.delta_max)).max_price <= 5.0


def test_delta_max_bisection_is_tight(market: solver.Market) -> None:
    """Theorem 4: λ̄*(δ_max) = λ†; slightly above δ_max the price exceeds λ†."""
    r = solver.delta_max(market, method="bisection", steps=25)
    assert r.lambda_bar == pytest.approx(20.0, rel=1e-4)
    assert solver.clear(market.with_uniform_q(r.delta_max * 1.01)).max_price > 20.0
    # the trace is monotone in the sense of Lemma 2: larger L never gives a smaller price
    pts = sorted(r.trace)
    prices = [lam for _, lam in pts]
    assert all(b >= a - 1e-6 * max(1.0, a) for a, b in itertools.pairwise(prices))


def test_delta_max_bisection_grows_initial_upper(market: solver.Market) -> None:
    r = solver.delta_max(market, method="bisection", initial_upper=0.001, steps=20)
    assert r.initial_upper is not None and r.initial_upper > 0.024
    assert r.detail["doublings"] >= 5
    assert r.delta_max == pytest.approx(0.024, abs=2e-4)


def test_delta_max_bisection_errors_when_price_never_exceeds_cap(market: solver.Market) -> None:
    huge = market.with_price_threshold(1e12)
    with pytest.raises(solver.SolverError, match="never exceeds"):
        bisection(huge, max_doublings=3)


def test_delta_max_rejects_unknown_method(market: solver.Market) -> None:
    with pytest.raises(solver.InvalidMarketError, match="unknown shaping method"):
        solver.delta_max(market, method="magic")


def test_delta_max_needs_price_threshold(market: solver.Market) -> None:
    with pytest.raises(solver.InvalidMarketError, match="price_threshold"):
        solver.delta_max(market.with_price_threshold(None), method="theorem3")


def test_corner_check_paper_corner_is_worst(market: solver.Market) -> None:
    """Eq. (52) at the corner: on the paper's example no point of the box prices higher."""
    out = solver.corner_check(market, 0.024, samples=8)
    assert out["corner_is_worst"] is True
    assert out["worst_max_price"] == pytest.approx(out["corner_max_price"])
    assert out["points_evaluated"] == 1 + 2 * 3 + 8


def test_check_cap_accepts_and_rejects() -> None:
    ok = solver.check_cap(0.024, q=0.02)
    assert ok.accepted and ok.value == 0.02
    bad = solver.check_cap(0.024, q=0.03)
    assert not bad.accepted and "0.03" in bad.reason and "0.024" in bad.reason
    Q = np.diag([0.01, 0.05, 0.02])
    res = solver.check_cap(0.024, Q=Q)
    assert not res.accepted and res.value == pytest.approx(0.05)


def test_delta_max_bisection_time_limit_is_a_numerical_error(market: solver.Market) -> None:
    with pytest.raises(solver.NumericalError, match="time limit") as exc:
        solver.delta_max(market, method="bisection", time_limit=1e-9)
    assert exc.value.status == "time_limit"


def _static_market(market: solver.Market) -> solver.Market:
    """The paper's market with A_i = 0 for every agent: Theorems 2 and 3 hold for every δ."""
    from dataclasses import replace

    return market.with_agents([replace(a, A=np.zeros_like(a.A)) for a in market.agents])


@pytest.mark.parametrize("method", ["theorem2", "theorem3"])
def test_an_unbounded_closed_form_bound_is_not_needed_and_json_safe(market: solver.Market, method: str) -> None:
    """A = 0: every coefficient of the bound is zero, δ_max = ∞, and to_dict is strict JSON."""
    import json

    r = solver.delta_max(_static_market(market), method=method)
    assert r.delta_max == np.inf and r.unbounded and not r.needed
    out = r.to_dict()
    assert market.horizon is not None
    assert out["delta_max"] is None and out["unbounded"] is True and out["needed"] is False
    assert out["per_interval"] == [None] * market.horizon and out["binding_interval"] is None
    assert "no finite cap is implied by the theorem" in out["reason"]
    assert out["verification"]["basis"] == "theorem" and "no finite cap is implied" in out["verification"]["statement"]
    json.dumps(out, allow_nan=False)  # raised ValueError before: per_interval held ∞
    assert solver.check_cap(r.delta_max, q=1e9).accepted
    # a bounded bound says so too
    bounded = solver.delta_max(market, method=method).to_dict()
    assert bounded["unbounded"] is False and bounded["needed"] is True and bounded["delta_max"] > 0


def test_safe_delta_max_stays_below_the_first_crossing_where_algorithm_1_does_not() -> None:
    """A tracking market whose λ̄*(δ) bumps above λ† near δ = 0.002 and dips below it again (issue 13,
    point 4): Algorithm 1 returns a δ_max above δs whose price exceeds λ†; 'safe' scans from below."""
    from solver.shaping import _uniform_q_price

    market = tracking_market(16, price_threshold=0.01486)
    lam_bar = _uniform_q_price(market, None)
    qs = np.geomspace(1e-5, 0.05, 200)
    above = {float(q) for q in qs if lam_bar(float(q)) > 0.01486}
    paper = solver.delta_max(market, method="bisection")
    assert any(q <= paper.delta_max for q in above)  # Algorithm 1 is unsafe here
    safe = solver.delta_max(market, method="safe")
    assert safe.method == "safe" and safe.delta_max < min(above)
    assert all(lam_bar(float(q)) <= 0.01486 * (1 + 1e-8) for q in qs if q <= safe.delta_max)
    assert solver.clear(market.with_uniform_q(safe.delta_max)).max_price <= 0.01486 * (1 + 1e-8)  # at the crossing
    out = safe.to_dict()
    assert out["established_by"].startswith("scan") and isinstance(out["monotone_on_scan"], bool)


def test_safe_delta_max_agrees_with_algorithm_1_on_a_regulation_market(market: solver.Market) -> None:
    paper = solver.delta_max(market, method="bisection")
    safe = solver.delta_max(market, method="safe")
    assert safe.delta_max == pytest.approx(paper.delta_max, rel=1e-6)
    assert safe.detail["monotone_on_scan"] is True


@pytest.mark.parametrize("seed", [2, 3])
def test_safe_checks_the_box_in_tracking_markets_and_lowers_the_cap_below_any_point_above_the_threshold(
    seed: int,
) -> None:
    """eq. (52) maximises over the box q ∈ (0, δ]ⁿ; in these tracking markets a point of the box
    other than the corner prices above λ† at the δ found on the uniform q (measured: 1.009 and
    1.001 against λ† = 1), so the safe cap is lowered until every box point is ≤ λ† — and an
    independent search of the box (other random points) finds none above it either."""
    market = tracking_market(seed)
    assert market.price_threshold is not None
    corner_only = solver.delta_max(market, method="safe", box=0)
    assert _worst(solver.corner_check(market, corner_only.delta_max, samples=8)) > market.price_threshold
    safe = solver.delta_max(market, method="safe")
    check = safe.detail["box_check"]
    assert check["passed"] is False and check["lowered_to"] == safe.delta_max
    assert safe.delta_max < corner_only.delta_max
    # the verification counts the box points found ≤ λ† at the δ it kept (whole sets of 2n + 8), and the halvings
    assert safe.verification is not None
    on = safe.verification.verified_on
    assert on.box_steps == 12 and on.box_points >= check["points"] and on.box_points % check["points"] == 0
    assert corner_only.verification is not None and corner_only.verification.verified_on.box_points == 0
    assert "box = 0" in corner_only.verification.statement
    independent = solver.corner_check(market, safe.delta_max, samples=30, seed=5)
    assert _worst(independent) <= market.price_threshold


def test_safe_keeps_the_speed_of_regulation_markets_no_box_unless_asked(market: solver.Market) -> None:
    plain = solver.delta_max(market, method="safe")
    assert plain.detail["box_check"] is None
    boxed = solver.delta_max(market, method="safe", box=4)
    assert boxed.detail["box_check"]["passed"] is True and boxed.delta_max == plain.delta_max
    assert boxed.detail["evaluations"] == plain.detail["evaluations"] + 2 * market.n + 4


@pytest.mark.parametrize("method", ["bisection", "regula-falsi", "safe"])
def test_planned_clearings_cover_what_a_search_evaluates(market: solver.Market, method: str) -> None:
    """solver.planned_clearings (what the service's budget counts for a δ_max job) against the
    clearings each search reports: at most the plan on the paper's market (its bracket needs few
    doublings), and the closed forms are one."""
    result = solver.delta_max(market, method=method, steps=12)
    planned = solver.planned_clearings(method, market.n, tracking=False, steps=12)
    detail = result.detail
    used = detail["evaluations"] if "evaluations" in detail else 1 + detail["doublings"] + result.iterations
    assert used <= planned
    assert solver.planned_clearings("theorem3", market.n, tracking=False) == 1


def test_planned_clearings_count_the_scan_and_box_a_safe_search_is_given(market: solver.Market) -> None:
    """A denser check asked for (``scan``, ``box``) is planned as such, so a budget stays honest."""
    result = solver.delta_max(market, scan=48, box=4, steps=12)
    planned = solver.planned_clearings("safe", market.n, tracking=False, steps=12, scan=48, box=4)
    assert result.detail["evaluations"] <= planned
    default = solver.planned_clearings("safe", market.n, tracking=False, steps=12)
    assert planned - default == (48 - solver.SCAN_POINTS) + 2 * market.n + 4
    # box=0 in a tracking market checks no box, and plans none
    assert solver.planned_clearings("safe", 3, tracking=True, box=0) == solver.planned_clearings(
        "safe", 3, tracking=False
    )


def test_planned_clearings_of_the_safe_search_count_the_box_points_it_checks_in_tracking_markets() -> None:
    """In a tracking market the safe search checks 2n + 8 box points on top of its scan and
    steps (issue 15's note: the budget used to leave them out, ~290 clearings on 6 agents); the
    plan counts exactly the points the search evaluated."""
    market = tracking_market(2)
    safe = solver.delta_max(market, method="safe", steps=10)
    with_box = solver.planned_clearings("safe", market.n, tracking=True, steps=10)
    without = solver.planned_clearings("safe", market.n, tracking=False, steps=10)
    assert with_box - without == safe.detail["box_check"]["points"] == 2 * market.n + 8
    with pytest.raises(solver.InvalidMarketError, match="unknown shaping method 'newton'"):
        solver.planned_clearings("newton", 3, tracking=False)


def test_delta_max_defaults_to_the_safe_search_which_stays_affordable_where_algorithm_1_does_not() -> None:
    """Safe by default (issue 29): on the audit's tracking market λ̄*(δ) is not monotone, and
    Algorithm 1's bisection returns a cap ≈ 0.1594 that accepts q = 0.024, whose clearing prices
    above λ† — an unaffordable cap.  The default, the safe search, returns a cap whose clearing
    (corner and box) stays ≤ λ†, and each result says how it was verified."""
    cap = AUDIT_TRACKING_THRESHOLD
    market = audit_market("tracking", 3).with_price_threshold(cap)
    safe = solver.delta_max(market)
    assert safe.method == "safe"
    assert solver.clear(market.with_uniform_q(safe.delta_max)).max_price <= cap * (1 + 1e-8)
    assert _worst(solver.corner_check(market, safe.delta_max, samples=30, seed=5)) <= cap * (1 + 1e-8)
    assert safe.verification is not None
    assert safe.verification.verified and not safe.verification.assumes_monotone
    assert safe.verification.verified_on.scan_points >= 1 and safe.verification.verified_on.box_points >= 1

    paper = solver.delta_max(market, method="bisection")
    assert paper.delta_max == pytest.approx(0.1594148, rel=1e-4)
    v = paper.verification
    assert v is not None and v.assumes_monotone and not v.verified
    assert v.verified_on.bracket == paper.bracket and v.verified_on.scan_points == v.verified_on.box_points == 0
    assert "non-decreasing" in v.statement and "not checked" in v.statement
    # why the default changed: Algorithm 1's cap accepts q = 0.024, which clears above λ†; the safe cap refuses it
    assert solver.check_cap(paper.delta_max, q=0.024).accepted
    assert solver.clear(market.with_uniform_q(0.024)).max_price > cap
    assert not solver.check_cap(safe.delta_max, q=0.024).accepted


@pytest.mark.parametrize("method", solver.METHODS)
def test_every_delta_max_says_how_it_was_verified(market: solver.Market, method: str) -> None:
    """The verification record, in to_dict() as JSON: a search's points (counted from what it
    evaluated), a theorem's bound not evaluated, and what each assumes."""
    result = solver.delta_max(market, method=method)
    out = result.to_dict()
    json.dumps(out, allow_nan=False)
    v = out["verification"]
    assert set(v) == {"verified", "assumes_monotone", "basis", "verified_on", "statement"}
    assert set(v["verified_on"]) == {"scan_points", "box_points", "box_steps", "bracket"}
    assert v["assumes_monotone"] is (method in ("bisection", "regula-falsi"))
    assert v["verified"] is (method == "safe")
    if method.startswith("theorem"):
        assert v["basis"] == "theorem" and v["verified_on"]["bracket"] is None
        assert f"Theorem {method[-1]}" in v["statement"] and "not evaluated" in v["statement"]
        return
    assert v["basis"] == "search" and v["verified_on"]["bracket"] == out["bracket"]
    if method == "safe":
        below = [p for p in out["scan"] if p["delta"] <= result.delta_max and p["lambda"] <= 20.0]
        assert v["verified_on"]["scan_points"] == len(below) > 0
        assert v["verified_on"]["box_points"] == 0 and "regulation market" in v["statement"]
        assert f"{len(below)} scan points" in v["statement"]


def test_a_denser_safe_check_is_asked_for_with_scan_and_box(market: solver.Market) -> None:
    plain = solver.delta_max(market)
    dense = solver.delta_max(market, scan=48, box=4)
    assert plain.verification is not None and dense.verification is not None
    assert dense.verification.verified_on.scan_points > plain.verification.verified_on.scan_points
    assert dense.verification.verified_on.box_points == 2 * market.n + 4  # the box passed at δ_max
    assert dense.delta_max == pytest.approx(plain.delta_max, rel=1e-6)
    cases: tuple[tuple[_SafeOptions, str], ...] = (({"scan": 1}, "scan"), ({"box": -1}, "box"))
    for bad, field in cases:
        with pytest.raises(solver.InvalidMarketError) as info:
            solver.delta_max(market, **bad)
        assert info.value.field == field
