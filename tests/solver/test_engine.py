"""The structured engine (projected Newton on the dual) against the cvxpy reference and its own invariants."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import solver
import solver.engine.newton
import solver.kernels
from solver.clearing import solve_lq
from solver.engine import KKT_TOL, _Dual, kkt_residual, solve_dual
from solver.lq import LQProblem, build
from tests.solver.fields import as_field
from tests.solver.markets import ill_conditioned_agent, random_market

#: Clarabel's prices at its default tolerances are typically within about 1e-5 of the largest price
CVXPY_PRICE_TOL = 2e-4


def reference_price_error(problem: LQProblem, ref_prices: np.ndarray, binding: np.ndarray) -> float:
    """How far the reference prices are from λ*, estimated from their own exact imbalance.

    At λ_ref the agents' exact best responses leave an imbalance Σh − C; one Newton step
    (2M)Δ = Σh − C on the binding set estimates λ* − λ_ref to first order.
    """
    dual = _Dual(problem)
    pt = dual.at(np.maximum(ref_prices, 0.0))
    grad = dual.primal(pt)
    M = dual.hessian(pt)
    step = np.zeros_like(grad)
    if np.any(binding):
        step[binding] = np.linalg.solve(2.0 * M[np.ix_(binding, binding)], grad[binding])
    return float(np.max(np.abs(step)))


def tracking_market(
    seed: int, *, n: int = 4, N: int = 9, shapes: tuple[tuple[int, int], ...] = ((3, 2), (2, 1))
) -> solver.Market:
    """A random market whose agents track a reachable x̄ against a time-varying drift c(t)."""
    base = random_market(seed, n=n, N=N, shapes=shapes)
    rng = np.random.default_rng(seed + 1000)
    agents = []
    for a in base.agents:
        xr = rng.uniform(-1.0, 1.0, a.d)
        ub = rng.uniform(-0.5, 0.5, (N, a.m))
        c = (xr - a.A @ xr)[None, :] - ub @ a.B.T
        agents.append(replace(a, x_ref=xr, offset=c, Q=a.Q))
    return base.with_agents(agents)


def assert_matches_reference(problem: LQProblem) -> solver.ClearingResult:
    """The engine's result against the cvxpy + Clarabel reference, and its certificates."""
    ours = solve_lq(problem, engine="newton")
    ref = solve_lq(problem, engine="cvxpy")
    scale = max(1.0, float(np.max(ref.prices)))
    diff = float(np.max(np.abs(ours.prices - ref.prices)))
    # within the reference's accuracy: its usual 2e-4, or its own distance from λ* estimated
    # from the exact imbalance its prices leave (Clarabel's duals are sometimes off by more)
    reference_error = reference_price_error(problem, ref.prices, ours.prices > 0)
    assert diff <= CVXPY_PRICE_TOL * scale or diff <= min(2.0 * reference_error + 1e-6 * scale, 1e-3 * scale)
    assert ours.welfare == pytest.approx(ref.welfare, rel=1e-6, abs=1e-8)
    assert ours.solver.engine == "newton" and ours.solver.status == "optimal"
    assert ours.solver.detail["dual_kkt_residual"] <= KKT_TOL
    # the residuals recomputed by solver.equilibrium from the schedules, independently of the engine
    assert ours.kkt.primal <= 10 * KKT_TOL
    assert ours.equilibrium.complementarity_residual <= 10 * KKT_TOL
    assert ours.equilibrium.best_response_gap < 1e-8
    assert ours.kkt.stationarity < 1e-8
    assert np.all(ours.prices >= 0.0)
    return ours


@pytest.fixture(scope="module")
def paper(paper_finite_path: Path) -> solver.Market:
    return solver.load_market(paper_finite_path)


def test_engine_is_the_default(paper: solver.Market) -> None:
    assert solver.ENGINES[0] == "newton"
    assert "cvxpy" in solver.ENGINES
    assert solver.clear(paper.with_uniform_q(0.024)).solver.engine == "newton"


def test_engine_hessian_matches_finite_differences() -> None:
    """∇d = Σh − C and ∇²d = −2M (exact Hessian) against central differences of d and ∇d."""
    market = tracking_market(3, n=5, N=7, shapes=((3, 2), (2, 1), (1, 3)))
    terminal = [2.0 * np.eye(a.d) + 0.1 for a in market.agents]
    dual = _Dual(build(market, terminal=terminal))
    T = market.horizon or 0
    lam = np.random.default_rng(0).uniform(0.1, 2.0, T)
    pt = dual.at(lam)
    grad = dual.primal(pt)
    M = dual.hessian(pt)
    np.testing.assert_allclose(M, M.T, atol=1e-12)
    assert np.linalg.eigvalsh(M)[0] > -1e-10
    e = 1e-6
    eye = np.eye(T)
    grad_fd = np.array(
        [(dual.at(lam + e * eye[s]).value - dual.at(lam - e * eye[s]).value) / (2 * e) for s in range(T)]
    )
    np.testing.assert_allclose(grad_fd, grad, atol=1e-6 * max(1.0, float(np.max(np.abs(grad)))))
    hess_fd = np.array(
        [(dual.primal(dual.at(lam + e * eye[s])) - dual.primal(dual.at(lam - e * eye[s]))) / (2 * e) for s in range(T)]
    )
    np.testing.assert_allclose(hess_fd, -2.0 * M, atol=1e-6 * max(1.0, float(np.max(np.abs(M)))))


@pytest.mark.parametrize("q", [0.00018, 0.024, 1.0])
def test_engine_paper_example_matches_cvxpy(paper: solver.Market, q: float) -> None:
    assert_matches_reference(build(paper.with_uniform_q(q)))


def test_engine_paper_lambda_bar_at_one(paper: solver.Market) -> None:
    r = solver.clear(paper.with_uniform_q(1.0))
    assert r.max_price == pytest.approx(835.944, abs=1e-3)
    assert r.argmax_t == 3


def test_engine_delta_max_paper_seven_digits(paper: solver.Market) -> None:
    """Algorithm 1, d_ϱ = 1, 30 steps: δ_max = 0.02401510 (the exact root of λ̄*(δ) = 20 is 0.0240151040)."""
    r = solver.delta_max(paper, method="bisection", initial_upper=1.0, steps=30)
    assert f"{r.delta_max:.7g}" == "0.0240151"
    assert round(r.delta_max, 8) == 0.02401510
    b, d = r.bracket or (0.0, 0.0)
    assert solver.clear(paper.with_uniform_q(b)).max_price <= 20.0 < solver.clear(paper.with_uniform_q(d)).max_price
    # the root itself, to the engine's accuracy, lies in the final bracket
    assert b <= 0.0240151040 <= d


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_engine_random_markets_match_cvxpy(seed: int) -> None:
    market = random_market(seed, n=6, N=10, shapes=((3, 2), (2, 2), (1, 1)), supply_scale=0.3)
    assert_matches_reference(build(market))


@pytest.mark.parametrize("seed", [0, 1])
def test_engine_tracking_with_terminal_weight_matches_cvxpy(seed: int) -> None:
    market = tracking_market(seed)
    assert build(market).groups[0].has_linear
    terminal = [(3.0 + seed) * np.eye(a.d) for a in market.agents]
    assert_matches_reference(build(market, terminal=terminal))


def test_engine_abundant_supply_gives_zero_prices() -> None:
    market = random_market(4, n=3, N=6, supply_scale=1e4)
    r = solve_lq(build(market), engine="newton")
    assert np.all(r.prices == 0.0)
    assert r.solver.iterations == 0
    assert np.all(r.demand <= r.supply)
    assert r.equilibrium.best_response_gap < 1e-12


def test_engine_scarce_supply_prices_positive_everywhere() -> None:
    market = random_market(5, n=4, N=8, supply_scale=1e-3)
    r = assert_matches_reference(build(market))
    assert np.all(r.prices > 0.0)
    np.testing.assert_allclose(r.demand, r.supply, rtol=0, atol=10 * KKT_TOL * float(np.max(r.supply)))


def test_engine_mixed_binding_pattern() -> None:
    market = tracking_market(6, n=5, N=12)
    r = assert_matches_reference(build(market))
    assert np.any(r.prices == 0.0) or np.all(r.prices > 0.0)


def test_engine_one_agent() -> None:
    market = random_market(7, n=1, N=8, supply_scale=0.2)
    assert_matches_reference(build(market))


def test_engine_single_interval() -> None:
    market = random_market(8, n=4, N=1, shapes=((3, 2), (2, 1)), supply_scale=0.2)
    r = assert_matches_reference(build(market))
    assert r.horizon == 1


def test_engine_one_agent_one_interval() -> None:
    market = random_market(9, n=1, N=1, supply_scale=0.1)
    assert_matches_reference(build(market))


def test_engine_warm_start_same_prices_fewer_iterations(paper: solver.Market) -> None:
    problem = build(paper.with_uniform_q(0.024))
    cold = solve_dual(problem)
    near = solve_dual(build(paper.with_uniform_q(0.0241)))
    warm = solve_dual(problem, warm_start=near.prices)
    assert warm.iterations < cold.iterations
    np.testing.assert_allclose(warm.prices, cold.prices, rtol=1e-8, atol=1e-10)
    # a nonsensical warm start (negative, wrong length) is ignored or projected, never trusted
    assert np.allclose(solve_dual(problem, warm_start=-np.ones(6)).prices, cold.prices, rtol=1e-8)
    assert np.allclose(solve_dual(problem, warm_start=np.ones(3)).prices, cold.prices, rtol=1e-8)


def test_engine_kkt_residual_definition() -> None:
    lam = np.array([0.0, 1.0, 0.0, 2.0])
    imbalance = np.array([-3.0, 1e-3, 2e-3, -4e-3])
    assert kkt_residual(lam, imbalance) == pytest.approx(4e-3)
    assert kkt_residual(np.zeros(2), np.array([-1.0, -2.0])) == 0.0


def test_engine_iteration_limit_raises_numerical_error(paper: solver.Market) -> None:
    with pytest.raises(solver.NumericalError) as info:
        solve_dual(build(paper.with_uniform_q(1.0)), max_iter=1)
    assert info.value.status == "iteration_limit"


def test_engine_infinite_horizon_matches_cvxpy(paper_finite_path: Path) -> None:
    market = solver.load_market(paper_finite_path.parent / "paper_infinite_s2.json")
    ours = solver.clear(market, engine="newton")
    ref = solver.clear(market, engine="cvxpy")
    scale = max(1.0, float(np.max(ref.prices)))
    assert np.max(np.abs(ours.prices - ref.prices)) <= CVXPY_PRICE_TOL * scale
    assert ours.equilibrium.best_response_gap < 1e-8


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 10_000),
    n=st.integers(1, 6),
    N=st.integers(1, 16),
    shapes=st.lists(st.tuples(st.integers(1, 4), st.integers(1, 3)), min_size=1, max_size=3),
    log_supply=st.floats(-4.0, 2.0),
    log_q=st.floats(-4.0, 3.0),
    tracking=st.booleans(),
)
def test_engine_certificate_holds_on_random_markets(
    seed: int, n: int, N: int, shapes: list[tuple[int, int]], log_supply: float, log_q: float, tracking: bool
) -> None:
    """Every solve is certified: KKT residual ≤ 1e-10·max C, equilibrium gap < 1e-8, λ ≥ 0."""
    if tracking:
        market = tracking_market(seed, n=n, N=N, shapes=tuple(shapes))
    else:
        market = random_market(seed, n=n, N=N, shapes=tuple(shapes), supply_scale=10.0**log_supply)
    market = market.with_uniform_q(10.0**log_q)
    r = solve_lq(build(market), engine="newton")
    assert r.solver.detail["dual_kkt_residual"] <= KKT_TOL
    assert r.kkt.primal <= 10 * KKT_TOL
    assert r.equilibrium.complementarity_residual <= 10 * KKT_TOL
    assert r.equilibrium.best_response_gap < 1e-8
    assert np.all(r.prices >= 0.0)


def test_engine_overflowing_problem_raises_numerical_error() -> None:
    """An unstable agent far out over a long horizon overflows: a NumericalError, never a foreign one.

    (A = 2 over 80 intervals, this test's market until issue 15, no longer overflows: its prices,
    ~1e50, are solved and certified since the Newton model is solved by Cholesky and triangular
    solves; A = 10 over 200 intervals puts 10^200 in the states.)"""
    far = solver.Agent(
        name="far",
        A=as_field([[10.0]]),
        B=as_field([[1.0]]),
        H=as_field([[1.0]]),
        R=as_field([[1.0]]),
        Q=as_field(1.0),
        x0=as_field([100.0]),
        supply=as_field([0.01] * 200),
    )
    with pytest.raises(solver.NumericalError) as info:
        solve_dual(build(solver.Market(agents=(far,), horizon=200)))
    assert info.value.status in {"line_search_failed", "non_finite", "singular_hessian", "iteration_limit"}


def test_an_ill_conditioned_single_agent_converges_on_the_kkt_residual() -> None:
    """1 agent, N = 18, cond(H) = 8e7 (issue 13, point 3): near λ* the dual value is at its noise
    level and the Armijo test rejected the correct full Newton step (line_search_failed); the
    residual-based rule accepts it and the Newton engine's own prices are certified."""
    market = ill_conditioned_agent(5)
    assert np.linalg.cond(market.agents[0].H) == pytest.approx(8e7, rel=1e-3)
    r = solver.clear(market)
    assert r.solver.engine == "newton" and "fallback" not in r.solver.detail
    assert r.certificate.certified and r.solver.status == "optimal"
    # 1e-10 on this seed; on another rounding the run may end at its rounding floor instead
    # (test_ill_conditioned_agents_clear_on_newton_down_to_their_rounding_floor)
    bound = solver.engine.FLOOR_FACTOR * KKT_TOL if r.solver.detail.get("dual_rounding_floor") else KKT_TOL
    assert r.solver.detail["dual_kkt_residual"] <= bound


def assert_certified_near_the_target(r: solver.ClearingResult) -> None:
    """A Newton clearing of an ill-conditioned market, as promised on any CPU: the engine's own
    prices, certified, its KKT residual at the target or (a stop at the rounding floor, which
    rounding on another CPU may or may not need) within FLOOR_FACTOR of it."""
    import solver.engine

    assert r.solver.engine == "newton" and "fallback" not in r.solver.detail, r.solver.detail
    assert r.certificate.certified, r.certificate.summary()
    floor = r.solver.detail.get("dual_rounding_floor") is True
    bound = solver.engine.FLOOR_FACTOR * KKT_TOL if floor else KKT_TOL
    residual = r.solver.detail["dual_kkt_residual"]
    assert isinstance(residual, float) and residual <= bound


def assert_reference_certified_or_inaccurate(market: solver.Market, ours: solver.ClearingResult) -> None:
    """The cvxpy + Clarabel reference on a hard market: certified prices that agree with ours, or
    an honest refusal (``inaccurate``) — never wrong prices.  Which of the two depends on the CPU
    and its BLAS (on the AMD EPYC machines it certifies cond_r seed 3, on Intel it refused it)."""
    try:
        ref = solver.clear(market, engine="cvxpy")
    except solver.NumericalError as exc:
        assert exc.status == "inaccurate", exc.status
        return
    assert ref.certificate.certified, ref.certificate.summary()
    np.testing.assert_allclose(ref.prices, ours.prices, rtol=1e-5, atol=1e-6 * float(np.max(ours.prices)))


def force_newton_iteration_limit(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every Newton solve of :func:`solver.clear` and of δ_max's λ̄*(δ) gets one iteration, so a
    market that is not priced at λ = 0 fails with ``iteration_limit`` on any CPU: the real engine,
    failing for a reason that does not depend on rounding."""
    import solver.clearing
    import solver.engine

    real = solver.engine.solve_dual

    def one_iteration(problem: Any, **kwargs: Any) -> Any:
        return real(problem, **{**kwargs, "max_iter": 1})

    monkeypatch.setattr(solver.engine, "solve_dual", one_iteration)
    monkeypatch.setattr(solver.clearing, "solve_dual", one_iteration)


#: the ill-conditioned class's seeds: before the rounding floor's band (solver.engine.FLOOR_FACTOR)
#: 18 of the first 40 failed on the numpy kernels and 20 on the compiled ones (line_search_failed or
#: iteration_limit, every one after reaching a residual of 1e-10–1e-8 of max C) and fell back
ILL_SEEDS = range(24)


@pytest.mark.parametrize("kernels", ["numpy", "compiled"])
def test_ill_conditioned_agents_clear_on_newton_down_to_their_rounding_floor(
    kernels: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """cond(H) = 8e7 leaves Σ_i h_i(t) accurate only to ~1e-10–1e-8 of max C, so for many seeds the
    default target 1e-10 is below what double precision resolves: the residual wanders there (the
    steps no longer move λ by more than its rounding) until the line search or the iteration limit
    gives up.  Every seed is now cleared by the Newton engine itself and certified; where it
    stopped at the floor the result says so and its residual is within FLOOR_FACTOR of the target."""
    import solver.engine

    if kernels == "compiled":
        pytest.importorskip("numba")
    monkeypatch.setattr(solver.kernels, "KERNELS", "numpy" if kernels == "numpy" else "auto")
    # how many seeds stop at the floor depends on the CPU's rounding, so that is not asserted
    for seed in ILL_SEEDS:
        assert_certified_near_the_target(solver.clear(ill_conditioned_agent(seed)))


@pytest.mark.parametrize("kernels", ["numpy", "compiled"])
def test_the_audit_market_neither_engine_could_clear_is_cleared_at_its_rounding_floor(
    kernels: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The audit's cond(R) ~1e8 market (issue 13): the Newton engine hit its iteration limit and
    the reference failed the certificate (``inaccurate``) on the machine of the audit, so clearing
    it raised.  Now the Newton engine clears it, certified, at its target or its rounding floor
    (the last run of double precision), on either kernels; the reference is certified or refuses
    honestly, depending on the CPU.  On the numpy kernels the run once stayed at 1e-10 of max C
    overall but 3e-5 of one small interval's own scale (outside the band) for 95 iterations: the
    line search refused the full Newton step that took that interval to 5e-10 and the overall
    residual to 1.5e-10 (no 2× lower KKT residual), and now takes it, as a step nearer the
    stopping test by its per-interval part (``_Dual.distance``)."""
    import solver.engine
    from tests.solver.audit import audit_market

    if kernels == "compiled":
        pytest.importorskip("numba")
    monkeypatch.setattr(solver.kernels, "KERNELS", "numpy" if kernels == "numpy" else "auto")
    market = audit_market("cond_r", 3)
    r = solver.clear(market)
    assert_certified_near_the_target(r)
    assert_reference_certified_or_inaccurate(market, r)


@pytest.mark.parametrize("kernels", ["numpy", "compiled"])
@pytest.mark.parametrize("seed", [17, 22])
def test_more_audit_markets_neither_engine_could_clear_are_cleared_on_either_kernels(
    seed: int, kernels: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Two more cond(R) ~1e8 markets of the audit's class (seeds 17 and 22 of the first 40; seeds 0–1
    are the audit battery's) raised on both kernels: Newton ran out of iterations at its floor and
    the reference failed the certificate.  Both now clear on Newton, certified."""
    import solver.engine
    from tests.solver.audit import audit_market

    if kernels == "compiled":
        pytest.importorskip("numba")
    monkeypatch.setattr(solver.kernels, "KERNELS", "numpy" if kernels == "numpy" else "auto")
    assert_certified_near_the_target(solver.clear(audit_market("cond_r", seed)))


def test_a_rounding_floor_stop_the_certificate_refuses_falls_back_to_the_reference(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A stop at the rounding floor is only as good as its certificate: with a band that holds
    every iterate (FLOOR_FACTOR = 1e30) and a stall declared at once, the run stops at its start
    λ = 0, the certificate refuses that price, and both ``solver.clear`` and δ_max's λ̄*(δ) return
    the reference engine's certified prices instead."""
    import solver.engine
    from solver.engine import _Floor
    from solver.shaping import _uniform_q_price

    market = random_market(3, n=4, N=12)
    right = solver.clear(market)
    assert right.solver.engine == "newton" and "dual_rounding_floor" not in right.solver.detail
    stalled = _Floor.stalled

    def at_once(self: _Floor, *args: Any) -> bool:
        stalled(self, *args)
        return self.reached

    monkeypatch.setattr(solver.engine.newton, "FLOOR_FACTOR", 1e30)
    monkeypatch.setattr(_Floor, "stalled", at_once)
    sol = solve_dual(build(market))
    assert sol.rounding_floor and sol.iterations == 0 and not np.any(sol.prices)
    assert not solver.certify(market, sol.prices).certified
    r = solver.clear(market)
    assert r.solver.engine == "cvxpy" and r.certificate.certified
    assert r.solver.detail["newton_status"] == "not_certified"
    assert "rounding floor" in str(r.solver.detail["fallback"])
    np.testing.assert_allclose(r.prices, right.prices, rtol=1e-5, atol=1e-9 * float(np.max(right.prices)))
    delta = 0.5
    direct = solver.clear(market.with_uniform_q(delta), engine="cvxpy")
    assert _uniform_q_price(market, None)(delta) == pytest.approx(direct.max_price, rel=1e-6)


def test_the_rounding_floor_never_stops_a_run_that_still_converges() -> None:
    """:class:`solver.engine._Floor` on residual sequences: a run that converges at 0.8 per
    iteration inside the band is never stopped (it makes a 2× better residual every 3–4 iterations);
    one that wanders at the floor stops after FLOOR_ITERATIONS iterations without one, at its best
    iterate; iterates outside the band are never the best but count as iterations without one (a
    run wandering in and out of it), and before the band is reached nothing stops."""
    from solver.engine import FLOOR_ITERATIONS, _Floor, _Point

    def point(lam: float) -> _Point:
        return _Point(lam=np.array([lam]), value=0.0, scale=1.0, gains=[])

    floor = _Floor(band=1e-7, relative_band=1e-7)
    for j in range(60):
        assert not floor.stalled(point(j), np.zeros(1), 1e-7 * 0.8**j, 1e-7 * 0.8**j)
    wander = [3e-9, 1e-9, 2e-9, 1.5e-9, 0.7e-9, 2.5e-9, 1.2e-9]
    floor = _Floor(band=1e-7, relative_band=1e-7)
    stops = [floor.stalled(point(j), np.zeros(1), r, r) for j, r in enumerate(wander)]
    assert stops == [False, False, False, False, False, False, True]  # the 2× mark is 1e-9 from j = 1
    assert floor.best()[2] == 0.7e-9 and float(floor.best()[0].lam[0]) == 4
    assert FLOOR_ITERATIONS == 5
    floor = _Floor(band=1e-7, relative_band=1e-7)
    outside = [(1e-6, 1e-6), (1e-9, 1e-6)] * 30  # overall, or one interval's relative residual, out
    assert not any(floor.stalled(point(j), np.zeros(1), r, q) for j, (r, q) in enumerate(outside))
    assert not floor.reached
    # in the band 5 times, no 2× better one after the first, then out of it
    cycle = [(1.5e-10, 5e-10)] * 5 + [(1.1e-10, 3e-5)]
    stops = [floor.stalled(point(100 + j), np.zeros(1), r, q) for j, (r, q) in enumerate(cycle)]
    assert stops == [False] * 5 + [True] and floor.reached
    assert floor.best()[2] == 1.5e-10 and float(floor.best()[0].lam[0]) == 100  # the band's, not the last
    floor = _Floor(band=1e-7, relative_band=1e-7)
    back = [(5e-8, 5e-8), (1e-6, 1e-6), (1e-6, 1e-6), (2e-8, 2e-8)] + [(3e-8, 3e-8)] * 5
    stops = [floor.stalled(point(j), np.zeros(1), r, q) for j, (r, q) in enumerate(back)]
    assert stops == [False] * 8 + [True]  # the 2× better 2e-8 after the excursion set a new mark
    assert floor.best()[2] == 2e-8


def test_a_failed_newton_solve_falls_back_to_the_certified_reference(monkeypatch: pytest.MonkeyPatch) -> None:
    """A Newton solve that fails with a fallback status (here its iteration limit, forced: one
    iteration) returns the reference engine's certified prices, and says so."""
    market = ill_conditioned_agent(5)
    newton = solver.clear(market)
    force_newton_iteration_limit(monkeypatch)
    r = solver.clear(market)
    assert r.solver.engine == "cvxpy" and r.certificate.certified
    assert r.solver.detail["newton_status"] == "iteration_limit"
    assert "reference engine's prices, certified by solver.certify" in r.solver.detail["fallback"]
    np.testing.assert_allclose(r.prices, newton.prices, rtol=1e-5, atol=1e-9 * float(np.max(newton.prices)))


def test_without_its_residual_rule_the_engine_fails_or_is_right_never_wrong(monkeypatch: pytest.MonkeyPatch) -> None:
    """Without the residual rule (VALUE_NOISE = 0: the Armijo test alone) and the rounding floor's
    band (FLOOR_FACTOR = 0), the Armijo test rejected the correct full Newton steps near λ* of the
    ill-conditioned agent on the numpy kernels of the machine it was found on (``line_search_failed``,
    or the iterations ran out just above the target).  Whether it does depends on the CPU's
    rounding; what holds on every CPU is that the engine then either fails with a status that
    :func:`solver.clear` falls back from, or returns the right prices."""
    import solver.engine

    monkeypatch.setattr(solver.kernels, "KERNELS", "numpy")
    market = ill_conditioned_agent(5)
    newton = solver.clear(market)
    monkeypatch.setattr(solver.engine.newton, "VALUE_NOISE", 0.0)
    monkeypatch.setattr(solver.engine.newton, "FLOOR_FACTOR", 0.0)
    try:
        sol = solve_dual(build(market))
    except solver.NumericalError as exc:
        assert exc.status in {"line_search_failed", "iteration_limit"}
        r = solver.clear(market)
        assert r.solver.engine == "cvxpy" and r.solver.detail["newton_status"] == exc.status
        assert r.certificate.certified
        return
    assert solver.certify(market, sol.prices).certified
    np.testing.assert_allclose(sol.prices, newton.prices, rtol=1e-6, atol=1e-9 * float(np.max(newton.prices)))


def test_engine_solves_with_one_blas_thread_and_restores_the_limit() -> None:
    """Inside a solve BLAS runs on one thread (issue 15, point 4); nested and sequential solves
    leave the process's BLAS limits as they found them."""
    from threadpoolctl import threadpool_info

    from solver.engine import one_blas_thread

    def blas_threads() -> set[int]:
        return {int(i["num_threads"]) for i in threadpool_info() if i["user_api"] == "blas"}

    before = blas_threads()
    with one_blas_thread():
        assert blas_threads() <= {1}
        with one_blas_thread():
            assert blas_threads() <= {1}
        assert blas_threads() <= {1}  # the outer solve still runs
    assert blas_threads() == before
    solve_dual(build(random_market(3, n=3, N=6, supply_scale=0.3)))
    assert blas_threads() == before
