"""The infinite horizon (Section V, example VI.B): DARE, invariant sets, exact CLQR prices."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import scipy.linalg as sla

import solver
from service.cli.scenarios import main as cli_main
from solver.infinite import clear_infinite, invariant_sets, zero_after
from solver.riccati import check_stabilisable, lqr_gain
from tests.solver.fields import as_field

EXAMPLES = Path(__file__).resolve().parents[2] / "examples"


@pytest.fixture(scope="module")
def s1() -> solver.Market:
    return solver.load_market(EXAMPLES / "paper_infinite_s1.json")


@pytest.fixture(scope="module")
def s2() -> solver.Market:
    return solver.load_market(EXAMPLES / "paper_infinite_s2.json")


@pytest.fixture(scope="module")
def r1(s1: solver.Market) -> solver.ClearingResult:
    return solver.clear(s1)


@pytest.fixture(scope="module")
def r2(s2: solver.Market) -> solver.ClearingResult:
    return solver.clear(s2)


def _info(r: solver.ClearingResult) -> dict[str, object]:
    assert r.infinite is not None
    return r.infinite


def test_lqr_gain_solves_dare_and_stabilises(s1: solver.Market) -> None:
    for a in s1.agents:
        g = lqr_gain(a)
        S = a.R + a.B.T @ g.P @ a.B
        resid = a.A.T @ g.P @ a.A + a.Q - a.A.T @ g.P @ a.B @ np.linalg.solve(S, a.B.T @ g.P @ a.A) - g.P
        assert np.max(np.abs(resid)) < 1e-10
        assert np.allclose(g.K, -np.linalg.solve(S, a.B.T @ g.P @ a.A))
        assert np.max(np.abs(np.linalg.eigvals(a.A + a.B @ g.K))) < 1.0
        assert np.all(np.linalg.eigvalsh(g.P) > 0)


def test_invariant_sets_paper_example_numbers(s1: solver.Market, s2: solver.Market) -> None:
    sets1 = invariant_sets(s1)
    # eq. set_ROA computed exactly as written: radius 0.2121, not the 0.47 printed in Section VI.B
    assert sets1.paper_radius == pytest.approx(0.21206, abs=1e-4)
    assert sets1.ellipsoid_level == pytest.approx(0.52481, abs=1e-4)
    assert not sets1.x0_in_paper_ball and not sets1.x0_in_ellipsoid
    sets2 = invariant_sets(s2)
    assert sets2.x0_norm == pytest.approx(0.67823, abs=1e-4)
    assert not sets2.x0_in_paper_ball  # the paper's ball does not contain Scenario II's x(0) ...
    assert sets2.x0_in_ellipsoid  # ... the β* ellipsoid does
    assert sets2.x0_level == pytest.approx(0.021373, abs=1e-5)


def test_invariant_ellipsoid_keeps_kx_feasible(s1: solver.Market) -> None:
    """On the boundary of {xᵀPx ≤ β*}, u = Kx uses at most C, with equality somewhere."""
    gains = [lqr_gain(a) for a in s1.agents]
    beta = invariant_sets(s1, gains).ellipsoid_level
    P = sla.block_diag(*[g.P for g in gains])
    K = sla.block_diag(*[g.K for g in gains])
    H = sla.block_diag(*[a.H for a in s1.agents])
    rng = np.random.default_rng(0)
    Z = rng.standard_normal((2000, P.shape[0]))
    X = Z / np.sqrt(np.einsum("ki,ij,kj->k", Z, P, Z))[:, None] * np.sqrt(beta)
    use = np.einsum("ki,ij,kj->k", X @ K.T, H, X @ K.T)
    assert np.max(use) <= 2.8 * (1 + 1e-9)
    _, V = sla.eigh(K.T @ H @ K, P)
    x = V[:, -1] * np.sqrt(beta / (V[:, -1] @ P @ V[:, -1]))
    assert float(x @ K.T @ H @ K @ x) == pytest.approx(2.8, rel=1e-9)
    # forward invariance: the closed loop decreases xᵀPx
    Acl = sla.block_diag(*[a.A + a.B @ g.K for a, g in zip(s1.agents, gains, strict=True)])
    Xn = X @ Acl.T
    assert np.all(np.einsum("ki,ij,kj->k", Xn, P, Xn) < beta)


def test_clear_infinite_scenario1_prices_zero_from_t35(r1: solver.ClearingResult) -> None:
    info = _info(r1)
    lam = r1.prices
    tol = 1e-6 * r1.max_price
    assert np.all(lam[:35] > tol)
    assert np.all(lam[35:] <= tol)
    assert info["zero_after"] == 34
    assert r1.argmax_t == 0
    assert r1.max_price == pytest.approx(87.77, abs=0.01)
    assert info["certified"] is True
    assert info["horizon_used"] == len(lam) >= 35


def test_clear_infinite_scenario1_equilibrium_equals_welfare(r1: solver.ClearingResult) -> None:
    """Theorem 6: each agent's best response at λ* (terminal cost P) is the welfare optimum."""
    assert r1.equilibrium.best_response_gap < 1e-4
    assert r1.equilibrium.payoff_gap < 1e-8
    assert r1.equilibrium.balance_residual < 1e-9
    assert r1.kkt.max < 1e-4
    info = _info(r1)
    assert float(info["feedback_gap"]) < 1e-4  # type: ignore[arg-type]


def test_clear_infinite_scenario2_all_prices_zero_and_u_is_kx(s2: solver.Market, r2: solver.ClearingResult) -> None:
    info = _info(r2)
    assert r2.max_price < 1e-9
    assert info["zero_after"] == -1
    assert float(info["feedback_gap"]) < 1e-9  # type: ignore[arg-type]
    for a in s2.agents:
        K = lqr_gain(a).K
        x = a.x0.copy()
        out = r2.agent(a.name)
        for t in range(r2.horizon):
            u = K @ x
            assert np.max(np.abs(out.inputs[t] - u)) < 1e-9
            x = a.A @ x + a.B @ u


def test_clear_infinite_engines_agree(s1: solver.Market, r1: solver.ClearingResult) -> None:
    """The certificate does not depend on the engine: every engine gives the same prices and N̄."""
    for engine in solver.ENGINES:
        r = clear_infinite(s1, engine=engine)
        assert _info(r)["zero_after"] == 34
        np.testing.assert_allclose(r.prices, r1.prices, rtol=2e-5, atol=1e-4)


def test_clear_infinite_cli_json_fields(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["clear", str(EXAMPLES / "paper_infinite_s2.json"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ("prices", "zero_after", "certified", "horizon_used", "agents", "equilibrium", "kkt", "max_price"):
        assert key in out
    assert set(out["invariant_set"]) >= {
        "paper_radius",
        "ellipsoid_level",
        "x0_level",
        "x0_in_paper_ball",
        "x0_in_ellipsoid",
    }
    assert out["invariant_set"]["x0_in_ellipsoid"] is True
    assert len(out["prices"]) == out["horizon_used"]


def _random_market(rng: np.random.Generator, n: int) -> solver.Market:
    agents = []
    for i in range(n):
        d, m = int(rng.integers(1, 4)), int(rng.integers(1, 3))
        A = rng.standard_normal((d, d))
        A *= rng.uniform(0.5, 1.3) / max(np.max(np.abs(np.linalg.eigvals(A))), 1e-9)
        B = rng.standard_normal((d, m))
        L = rng.standard_normal((m, m))
        H = L @ L.T + 0.5 * np.eye(m)
        agents.append(
            solver.Agent(
                name=f"a{i}",
                A=A,
                B=B,
                H=H,
                R=np.eye(m) * rng.uniform(0.1, 1.0),
                Q=as_field(float(rng.uniform(0.01, 1.0))),
                x0=rng.standard_normal(d) * rng.uniform(0.5, 5.0),
                supply=as_field(float(rng.uniform(0.0, 1.0))),
            )
        )
    return solver.Market(agents=tuple(agents), horizon=None)


@pytest.mark.parametrize("seed", range(6))
def test_clear_infinite_theorem8_finite_zero_after(seed: int) -> None:
    rng = np.random.default_rng(seed)
    market = _random_market(rng, int(rng.integers(2, 5)))
    r = clear_infinite(market)
    info = _info(r)
    k = int(info["zero_after"])  # type: ignore[call-overload]
    assert info["certified"] is True
    assert -1 <= k < int(info["horizon_used"])  # type: ignore[call-overload]
    assert np.all(r.prices[k + 1 :] <= 1e-6 * max(1.0, r.max_price))
    assert r.equilibrium.best_response_gap < 1e-3
    assert r.equilibrium.balance_residual < 1e-9
    # λ*_t > 0 ⇒ the supply binds (Proposition 2)
    assert r.equilibrium.complementarity_residual < 1e-5


def test_clear_infinite_names_unstabilisable_agent(s1: solver.Market) -> None:
    bad = solver.Agent(
        name="stuck",
        A=np.diag([1.5, 0.5]),
        B=np.array([[0.0], [1.0]]),
        H=as_field([[1.0]]),
        R=as_field([[1.0]]),
        Q=as_field(1.0),
        x0=as_field([0.1, 0.1]),
        supply=as_field(1.0),
    )
    with pytest.raises(solver.InvalidMarketError, match=r"agent 'stuck'.*not stabilisable") as exc:
        check_stabilisable(bad)
    assert exc.value.agent == "stuck" and exc.value.rule == "stabilisable"
    with pytest.raises(solver.InvalidMarketError, match="stuck"):
        solver.clear(s1.with_agents([*s1.agents, bad]))


def test_clear_infinite_unstabilisable_but_stable_mode_is_fine() -> None:
    ok = solver.Agent(
        name="ok",
        A=np.diag([0.5, 1.2]),
        B=as_field([[0.0], [1.0]]),
        H=as_field([[1.0]]),
        R=as_field([[1.0]]),
        Q=as_field(1.0),
        x0=as_field([1.0, 1.0]),
        supply=as_field(1.0),
    )
    check_stabilisable(ok)
    r = clear_infinite(solver.Market(agents=(ok,), horizon=None))
    assert _info(r)["certified"] is True


def test_clear_infinite_uncertifiable_raises_infeasible() -> None:
    """An unstable agent far from the origin with little supply cannot be steered back."""
    far = solver.Agent(
        name="far",
        A=as_field([[2.0]]),
        B=as_field([[1.0]]),
        H=as_field([[1.0]]),
        R=as_field([[1.0]]),
        Q=as_field(1.0),
        x0=as_field([100.0]),
        supply=as_field(0.01),
    )
    with pytest.raises(solver.InfeasibleError, match="not shown to be feasible"):
        clear_infinite(solver.Market(agents=(far,), horizon=None), initial_horizon=5, max_horizon=80)


def test_zero_after_conventions() -> None:
    assert zero_after(np.zeros(5)) == -1
    assert zero_after(np.array([3.0, 1.0, 1e-9, 0.0])) == 1


def test_clear_infinite_uncertifiable_within_limit_raises_infeasible() -> None:
    far = solver.Agent(
        name="far",
        A=as_field([[1.2]]),
        B=as_field([[1.0]]),
        H=as_field([[1.0]]),
        R=as_field([[1.0]]),
        Q=as_field(1.0),
        x0=as_field([50.0]),
        supply=as_field(0.01),
    )
    with pytest.raises(solver.InfeasibleError, match="not shown to be feasible") as exc:
        clear_infinite(solver.Market(agents=(far,), horizon=None), initial_horizon=10, max_horizon=40)
    assert exc.value.status == "not_certified"


def _in_units(market: solver.Market, *, money: float = 1.0, energy: float = 1.0) -> solver.Market:
    """The same market with Q, R in a money unit ``money`` times smaller (×money), and H, C ×energy."""
    from dataclasses import replace

    return market.with_agents(
        [replace(a, Q=a.Q * money, R=a.R * money, H=a.H * energy, supply=a.supply * energy) for a in market.agents]
    )


@pytest.mark.parametrize("example", ["paper_infinite_s1.json", "paper_infinite_s2.json"])
@pytest.mark.parametrize(("money", "energy"), [(1e-8, 1.0), (1e8, 1.0), (1e-7, 1.0), (1.0, 1e-8), (1.0, 1e8)])
def test_the_infinite_horizon_does_not_depend_on_units(example: str, money: float, energy: float) -> None:
    """Q, R ×s scale λ* by s; H, C ×c scale it by 1/c; zero_after, certified, horizon_used stay (issue 13, point 3).

    Before: Q, R ×1e-7 moved zero_after from 34 to 18 (an absolute floor of 1 in its threshold),
    ×1e-8 made the DARE fail, and H, C ×1e8 gave zero_after −1."""
    market = solver.load_market(EXAMPLES / example)
    base = solver.clear(market)
    r = solver.clear(_in_units(market, money=money, energy=energy))
    factor = money / energy
    assert r.prices.shape == base.prices.shape
    np.testing.assert_allclose(r.prices, factor * base.prices, rtol=0, atol=1e-10 * factor * base.max_price)
    assert r.infinite is not None and base.infinite is not None
    for key in ("zero_after", "certified", "horizon_used"):
        assert r.infinite[key] == base.infinite[key], key
    assert r.certificate.certified == base.certificate.certified is True
    if example.endswith("s1.json"):  # S1 binds (its prices are positive up to t = 34); S2 never does
        assert base.infinite["zero_after"] == 34


def test_zero_after_is_relative() -> None:
    lam = np.array([3e-9, 2e-9, 1e-16, 0.0])
    assert zero_after(lam) == 1 and zero_after(1e9 * lam) == 1
    assert zero_after(np.zeros(4)) == -1
