"""The audit battery (issue 13): every class of tests/solver/audit.py, the engine against the reference.

What must hold on every market, whatever its class: a price vector the engine returns is
certified (solver.certify), the reference engine (Clarabel, polished on its own active set)
either returns certified prices or fails with status ``inaccurate`` — it never returns wrong
prices — and where both return, they agree to 1e-6 of the largest price (measured: ≤ 5e-10).
A market the engine cannot clear must fail with a status, not with wrong numbers (none of these
cases does).  Whether the reference certifies or refuses a hard market (``cond_r`` seed 3: refused
on the Intel machines, certified on the AMD EPYC ones) depends on the CPU and its BLAS, so no test
asserts which; tests/solver/test_engine.py clears that market on Newton, certified, on either kernels.
"""

from __future__ import annotations

import numpy as np
import pytest

import solver
from solver.engine import newton
from solver.errors import NumericalError
from tests.solver.audit import CLASSES, audit_market

CASES = [(kind, seed) for kind in CLASSES for seed in range(2)]
#: measured: the markets of the battery the Newton engine (with its reference fallback) cannot clear
UNSOLVED: set[tuple[str, int]] = set()


@pytest.mark.parametrize(("kind", "seed"), CASES)
def test_the_engine_returns_only_certified_prices_and_agrees_with_the_reference(kind: str, seed: int) -> None:
    market = audit_market(kind, seed)
    try:
        ours: solver.ClearingResult | None = solver.clear(market)
    except NumericalError as exc:
        assert (kind, seed) in UNSOLVED, f"{kind} {seed}: the engine failed: {exc.status}: {exc}"
        assert exc.status in {"line_search_failed", "iteration_limit", "singular_hessian"}
        ours = None
    else:
        assert (kind, seed) not in UNSOLVED
        assert ours is not None  # the try assigned it; mypy does not carry that into else
        assert ours.certificate.certified, ours.certificate.summary()
    try:
        ref = solver.clear(market, engine="cvxpy")
    except NumericalError as exc:
        assert exc.status == "inaccurate", exc.status
        return
    assert ref.certificate.certified, ref.certificate.summary()
    if ours is not None:
        scale = float(np.max(ours.prices))
        assert np.max(np.abs(ours.prices - ref.prices)) <= 1e-6 * scale


def test_an_algorithm_1_evaluation_falls_back_to_the_certified_reference_as_clear_does(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """λ̄*(δ) inside δ_max's search used the Newton engine alone: on an ill-conditioned-R market
    (``cond_r`` seed 8, cond(R) ~1e7) at δ = 0.5 it hit its iteration limit on the audit's machine
    and the whole search failed, while ``solver.clear`` of the same market fell back to the
    reference and was certified.  Whatever the CPU's rounding makes of that market (Newton at its
    floor, or the fallback), λ̄*(δ) gives clear's price; and with every Newton solve failing (its
    iteration limit forced, on a market the reference certifies on any CPU) λ̄*(δ) falls back as
    clear does."""
    import solver.engine
    from solver.shaping import _uniform_q_price
    from tests.solver.markets import random_market
    from tests.solver.test_engine import force_newton_iteration_limit

    monkeypatch.setattr(newton, "FLOOR_FACTOR", 0.0)
    market = audit_market("cond_r", 8)
    direct = solver.clear(market.with_uniform_q(0.5))
    assert direct.certificate.certified
    assert _uniform_q_price(market, None)(0.5) == pytest.approx(direct.max_price, rel=1e-9)
    force_newton_iteration_limit(monkeypatch)
    plain = random_market(3, n=4, N=12)
    failed = solver.clear(plain.with_uniform_q(0.5))
    assert failed.solver.engine == "cvxpy" and failed.solver.detail["newton_status"] == "iteration_limit"
    assert failed.certificate.certified
    assert _uniform_q_price(plain, None)(0.5) == pytest.approx(failed.max_price, rel=1e-9)
