"""δ_max by a root finder (issue 15, point 6): Algorithm 1's δ_max, to its bracket width, in fewer clearings.

The bisection after K steps leaves [b, d] with d − b = d_ϱ·2^{−K} around the root of
λ̄*(δ) = λ†; ``regula-falsi`` stops at a bracket at most that wide, so on a market where
λ̄* crosses λ† once both lower ends lie within the bisection's bracket width of each other.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

import solver
from solver.shaping import regula_falsi, safe_bisection
from tests.cli import run_cli
from tests.conftest import EXAMPLES
from tests.solver.markets import random_market, tracking_market

PAPER = solver.load_market(EXAMPLES / "paper_finite.json")


def random_shaping_markets() -> list[tuple[str, solver.Market]]:
    shapes = (((3, 2), (2, 1), (4, 3)), ((1, 1),), ((2, 2), (5, 4)))
    out = []
    for seed in range(9):
        k = seed % 3
        out.append(
            (
                f"random{seed}",
                random_market(
                    seed,
                    n=6,
                    N=12,
                    shapes=shapes[k],
                    supply_scale=(0.1, 0.3, 1.0)[k],
                    price_threshold=(0.5, 2.0, 8.0)[k],
                ),
            )
        )
    return out


CASES = [("paper", PAPER), *random_shaping_markets()]


def solves(result: solver.ShapingResult) -> int:
    """Clearings of a search: the bracketing (1 + doublings) and every trial of the trace."""
    return 1 + int(result.detail["doublings"]) + len(result.trace)


def replay_strictly_inside(result: solver.ShapingResult, lower: float, lam_lower: float | None) -> None:
    """Every trial lies strictly inside the bracket the trials before it left, and the bracket ends are verified."""
    cap = result.price_threshold
    b, d = lower, float(result.initial_upper or 0.0)
    for L, lam in result.trace:
        assert b < L < d, (b, L, d)
        if lam > cap:
            d = L
        elif lam < cap:
            b, lam_lower = L, lam
        else:
            b = d = L
            lam_lower = lam
    assert (b, d) == result.bracket
    assert lam_lower == result.lambda_bar and lam_lower is not None and lam_lower <= cap


@pytest.mark.parametrize(("name", "market"), CASES, ids=[n for n, _ in CASES])
def test_regula_falsi_gives_the_bisections_delta_max_within_its_bracket_width(name: str, market: solver.Market) -> None:
    paper = solver.delta_max(market, method="bisection")
    root = solver.delta_max(market, method="regula-falsi")
    assert root.method == "regula-falsi" and root.initial_upper == paper.initial_upper
    assert paper.bracket is not None and root.bracket is not None
    assert paper.initial_upper is not None and market.price_threshold is not None
    width = paper.bracket[1] - paper.bracket[0]
    assert width == pytest.approx(paper.initial_upper * 2.0**-30)
    assert root.bracket[1] - root.bracket[0] <= width * (1 + 1e-12)
    assert abs(root.delta_max - paper.delta_max) <= width
    # δ_max is verified: λ̄*(δ_max) ≤ λ†, and the clearing at δ_max agrees
    assert root.lambda_bar is not None and root.lambda_bar <= market.price_threshold
    assert solver.clear(market.with_uniform_q(root.delta_max)).max_price <= (market.price_threshold or 0) * (1 + 1e-9)
    # the solves, counted in the result: about a third of the bisection's 31
    assert root.detail["evaluations"] == solves(root) and root.iterations == len(root.trace)
    assert solves(paper) == 31 + int(paper.detail["doublings"])
    assert solves(root) <= 12, root.trace
    lower = 0.5 * paper.initial_upper if root.detail["doublings"] else 0.0
    replay_strictly_inside(root, lower, None)


def test_regula_falsi_needs_a_third_of_the_bisections_solves_over_the_battery() -> None:
    total_bisection = total_root = 0
    for _, market in CASES:
        total_bisection += solves(solver.delta_max(market, method="bisection"))
        total_root += solves(solver.delta_max(market, method="regula-falsi"))
    assert total_root * 3 <= total_bisection, (total_root, total_bisection)


def test_regula_falsi_on_the_paper_example_reproduces_algorithm_1() -> None:
    r = solver.delta_max(PAPER, method="regula-falsi")
    assert r.delta_max == pytest.approx(0.0240151040, abs=1e-9)  # the root of λ̄*(δ) = 20 (docs/paper-figures.md)
    assert r.detail["lambda_bar_initial_upper"] == pytest.approx(835.94, abs=0.01)
    out = r.to_dict()
    assert out["method"] == "regula-falsi" and out["steps"] == len(out["trace"]) and out["evaluations"] >= 2
    json.dumps(out, allow_nan=False)


def test_regula_falsi_honours_tol_steps_and_reports_progress() -> None:
    calls: list[tuple[int, int]] = []
    r = regula_falsi(PAPER, steps=12, progress=lambda k, K, b, d, L, lam: calls.append((k, K)))
    assert r.bracket is not None and r.bracket[1] - r.bracket[0] <= 2.0**-12
    assert len(calls) == len(r.trace) and calls[-1][0] == calls[-1][1] == 12
    assert [k for k, _ in calls] == sorted(k for k, _ in calls)
    loose = regula_falsi(PAPER, tol=1e-3)
    assert loose.bracket is not None and loose.bracket[1] - loose.bracket[0] <= 1e-3
    assert solves(loose) <= solves(r)
    with pytest.raises(solver.InvalidMarketError):
        regula_falsi(PAPER, steps=0)


def test_regula_falsi_time_limit_is_a_numerical_error() -> None:
    with pytest.raises(solver.NumericalError) as info:
        solver.delta_max(PAPER, method="regula-falsi", time_limit=0.0)
    assert info.value.status == "time_limit"


@pytest.mark.parametrize("seed", [16, 3])
def test_safe_search_narrows_its_crossing_with_the_root_finder(seed: int) -> None:
    """The safe search's narrowing by regula falsi lands on the same crossing as its bisection, in fewer solves."""
    market = tracking_market(seed, price_threshold=0.01486)
    # the narrowing of the corner's crossing alone (the box check, which may lower δ further, is off)
    by_root = safe_bisection(market, box=0)
    by_halving = safe_bisection(market, refine="bisection", box=0)
    assert by_root.bracket is not None and by_halving.bracket is not None
    width = by_halving.bracket[1] - by_halving.bracket[0]
    assert by_root.bracket[1] - by_root.bracket[0] <= width * (1 + 1e-12)
    # λ̄* is known to the engine's KKT tolerance, which on these tracking markets resolves δ to
    # ~1e-8 relative: finer than that, 30 halvings of the crossing's bracket measure rounding
    assert abs(by_root.delta_max - by_halving.delta_max) <= max(width, 1e-7 * by_halving.delta_max)
    for r in (by_root, by_halving):
        assert r.lambda_bar is not None and r.lambda_bar <= 0.01486 and r.lambda_bar == pytest.approx(0.01486, rel=1e-7)
    assert by_root.detail["scan"] == by_halving.detail["scan"]
    assert by_root.detail["evaluations"] < by_halving.detail["evaluations"]
    assert "regula-falsi" in by_root.detail["established_by"]


def test_delta_max_lists_the_root_finder_among_its_methods() -> None:
    assert "regula-falsi" in solver.METHODS
    with pytest.raises(solver.InvalidMarketError, match="regula-falsi"):
        solver.delta_max(PAPER, method="newton-raphson")


def test_cli_shape_regula_falsi(tmp_path: Path) -> None:
    proc = run_cli("shape", str(EXAMPLES / "paper_finite.json"), "--method", "regula-falsi")
    assert proc.returncode == 0, proc.stderr
    assert "by regula-falsi" in proc.stdout and "0.02401510" in proc.stdout
    proc = run_cli("shape", str(EXAMPLES / "paper_finite.json"), "--method", "regula-falsi", "--json")
    out = json.loads(proc.stdout)
    assert out["method"] == "regula-falsi" and out["evaluations"] <= 12
    assert out["delta_max"] == pytest.approx(0.0240151040, abs=1e-9)
