"""The certificate's compiled best response (solver/_compiled_certificate.py) against the numpy one.

The numpy code (:func:`solver.certificate._respond_group_numpy`) stays the reference: on seeded
random markets of mixed shapes (d, m) with m up to 4, a singular Q (Q = 0 for some agents),
N = 1 and N = 288, tracking agents (g, ū ≠ 0) and prices with zeros, the compiled kernel gives
the same schedules, demand D_t and sensitivity ∂D_t/∂λ_t to 1e-12 relative; a stage Hessian S_t
that is not positive definite raises the same error on both paths; and :func:`certify_problem`
gives the same verdict and residuals on both paths, on true prices and on the forged prices of
tests/solver/test_certify.py.  The stationarity check's adjoint recursion, compiled, matches
numpy's to 1e-12 as well.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from solver import certificate, engine, kernels
from solver.certificate import certify_problem
from solver.errors import NumericalError
from solver.lq import LQProblem, build
from tests.solver.battery import battery_market
from tests.solver.markets import random_grid, random_market
from tests.solver.test_certify import binding_market, money_scaled, tiny_interval_market

pytest.importorskip("numba")

MIXED = ((3, 2), (2, 1), (1, 1), (4, 3), (5, 4), (6, 4), (2, 3), (1, 4))


def _singular_q(problem: LQProblem, seed: int) -> LQProblem:
    """Every Q_i = Q_T,i of rank one (v vᵀ), and Q = Q_T = 0 for the agents of the first group."""
    rng = np.random.default_rng(seed)
    groups = []
    for n, g in enumerate(problem.groups):
        v = rng.standard_normal((g.k, g.d))
        Q = np.zeros_like(g.Q) if n == 0 else np.einsum("ki,kj->kij", v, v)
        groups.append(replace(g, Q=Q, QT=Q.copy()))
    return replace(problem, groups=tuple(groups))


def _linear_term(problem: LQProblem, seed: int) -> LQProblem:
    """Each agent with a random steady-state input ū(t) and its linear resource term g(t) = Hū(t)."""
    rng = np.random.default_rng(seed)
    groups = []
    for g in problem.groups:
        ubar = rng.uniform(-1.0, 1.0, g.ubar.shape)
        gg = np.einsum("kij,ktj->kti", g.H, ubar)
        groups.append(replace(g, ubar=ubar, g=gg, c0=np.einsum("kti,kti->kt", ubar, gg)))
    return replace(problem, groups=tuple(groups))


def _cases() -> list[tuple[str, LQProblem]]:
    out: list[tuple[str, LQProblem]] = []
    for seed in range(3):
        shapes = tuple(MIXED[(seed + j) % len(MIXED)] for j in range(5))
        base = build(random_market(seed, n=13, N=12, shapes=shapes, supply_scale=0.2))
        out.append((f"mixed{seed}", base))
        out.append((f"singularQ{seed}", _singular_q(base, seed)))
        out.append((f"linear{seed}", _linear_term(base, seed)))
    out.append(("N1", build(random_market(7, n=8, N=1, shapes=((4, 3), (2, 1), (1, 4)), supply_scale=0.2))))
    out.append(("tracking", build(battery_market("mixed", 3, n=10, N=20))))
    out.append(("tracking_cost_to_go", build(battery_market("mixed", 3, n=10, N=20).with_terminal_price(0.6))))
    out.append(("N288", build(battery_market("mixed", 4, n=6, N=288))))
    out.append(("N288-mixed", _linear_term(build(random_market(5, n=9, N=288, shapes=MIXED, supply_scale=0.2)), 5)))
    return out


CASES = _cases()


def _prices(problem: LQProblem, seed: int) -> list[np.ndarray]:
    """λ* and random prices with zeros at every third interval (and from the second on)."""
    rng = np.random.default_rng(seed)
    lam = rng.uniform(0.0, 3.0, problem.T)
    lam[::3] = 0.0
    lam2 = rng.uniform(0.0, 0.5, problem.T)
    lam2[1::2] = 0.0
    return [engine.solve_dual(problem).prices, lam, lam2, np.zeros(problem.T)]


def _close(a: np.ndarray, b: np.ndarray) -> None:
    """a = b to 1e-12 relative, entries near zero measured against the largest |b|."""
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * max(1e-300, float(np.max(np.abs(b), initial=0.0))))


@pytest.mark.parametrize(("name", "problem"), CASES, ids=[n for n, _ in CASES])
def test_compiled_certificate_best_response_matches_numpy(name: str, problem: LQProblem) -> None:
    """Group by group: X, U, D_t and ∂D_t/∂λ_t of the compiled kernel against the numpy reference."""
    for lam in _prices(problem, len(name)):
        for group in problem.groups:
            ref = certificate._respond_group_numpy(group, lam)
            got = certificate._respond_group_compiled(group, lam)
            for a, b in zip(got, ref, strict=True):
                assert a.shape == b.shape
                _close(a, b)


@pytest.mark.parametrize(("name", "problem"), CASES, ids=[n for n, _ in CASES])
def test_compiled_adjoint_matches_numpy(name: str, problem: LQProblem, monkeypatch: pytest.MonkeyPatch) -> None:
    """The stationarity check's adjoint μ_{t+1} (solver.riccati.adjoint_states), as solver.clear's
    KKT residuals compute it on the compiled path, against numpy's, on the equilibrium schedules
    and on random states."""
    from solver import equilibrium
    from solver.riccati import adjoint_states

    monkeypatch.setattr(kernels, "KERNELS", "compiled")
    sol = engine.solve_dual(problem)
    assert sol.stacked is not None
    rng = np.random.default_rng(len(name))
    for group, X in zip(problem.groups, sol.stacked[0], strict=True):
        for states in (X, rng.standard_normal(X.shape)):
            _close(equilibrium._adjoint_states(group, states), adjoint_states(group, states))


@pytest.mark.parametrize("chunk", [1, 3, 64])
def test_compiled_certificate_chunks_change_nothing(chunk: int, monkeypatch: pytest.MonkeyPatch) -> None:
    """Groups of 101 agents taken CHUNK at a time: one by one, in many chunks or in two, each with a remainder."""
    problem = build(random_market(4, n=303, N=24, shapes=((3, 2), (4, 3), (2, 1)), supply_scale=0.2))
    lam = _prices(problem, chunk)[1]
    monkeypatch.setattr(certificate, "CHUNK", chunk)
    for group in problem.groups:
        ref = certificate._respond_group_numpy(group, lam)
        for a, b in zip(certificate._respond_group_compiled(group, lam), ref, strict=True):
            _close(a, b)


@pytest.mark.parametrize(("name", "problem"), CASES, ids=[n for n, _ in CASES])
def test_compiled_certificate_respond_matches_numpy(
    name: str, problem: LQProblem, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The whole market: numpy pads the small groups together, compiled runs each alone; same answer."""
    lam = _prices(problem, 1)[1]
    monkeypatch.setattr(kernels, "KERNELS", "numpy")
    br, demand, sens = certificate._respond(problem, lam)
    monkeypatch.setattr(kernels, "KERNELS", "compiled")
    assert engine.compiled_kernels()
    brc, demandc, sensc = certificate._respond(problem, lam)
    for (X, U), (Xc, Uc) in zip(br, brc, strict=True):
        assert X.shape == Xc.shape and U.shape == Uc.shape
        _close(Xc, X)
        _close(Uc, U)
    _close(demandc, demand)
    _close(sensc, sens)


@pytest.mark.parametrize("which", ["numpy", "compiled"])
@pytest.mark.parametrize(("name", "problem"), CASES, ids=[n for n, _ in CASES])
def test_certificate_respond_without_sensitivity_is_the_same_response(
    name: str, problem: LQProblem, which: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The exact complementarity test's evaluation (``sensitivity=False``, no ∂D_t/∂λ_t recursion)
    gives the same schedules and D_t as the full one, bit for bit, on either kernels."""
    lam = _prices(problem, 1)[1]
    monkeypatch.setattr(kernels, "KERNELS", which)
    br, demand, _ = certificate._respond(problem, lam)
    lean, demand_lean, sens_lean = certificate._respond(problem, lam, sensitivity=False)
    for (X, U), (Xl, Ul) in zip(br, lean, strict=True):
        np.testing.assert_array_equal(Xl, X)
        np.testing.assert_array_equal(Ul, U)
    np.testing.assert_array_equal(demand_lean, demand)
    assert not np.any(sens_lean)


@pytest.mark.parametrize("m", [1, 2, 3, 4])
def test_compiled_certificate_not_positive_definite_raises_on_both_paths(m: int) -> None:
    """A stage Hessian S_t with a negative last pivot (R's last diagonal −10³): the same NumericalError."""
    problem = build(random_market(2, n=3, N=4, shapes=((3, m),)))
    (group,) = problem.groups
    R = group.R.copy()
    R[1, m - 1, :] = 0.0
    R[1, :, m - 1] = 0.0
    R[1, m - 1, m - 1] = -1e3
    bad = replace(group, R=R)
    lam = np.ones(problem.T)
    for respond in (certificate._respond_group_numpy, certificate._respond_group_compiled):
        with pytest.raises(NumericalError) as err:
            respond(bad, lam)
        assert err.value.status == "not_positive_definite"


def _certify_both(problem: LQProblem, prices: np.ndarray, monkeypatch: pytest.MonkeyPatch) -> certificate.Certificate:
    """certify_problem on the numpy and the compiled path, compared; the compiled certificate."""
    monkeypatch.setattr(kernels, "KERNELS", "numpy")
    ref, _ = certify_problem(problem, prices)
    monkeypatch.setattr(kernels, "KERNELS", "compiled")
    got, _ = certify_problem(problem, prices)
    assert got.certified == ref.certified
    if ref.max_residual > 1e-9:  # where the largest residual is rounding, its place is too
        assert (got.worst_interval, got.rule) == (ref.worst_interval, ref.rule)
    assert got.max_residual == pytest.approx(ref.max_residual, rel=1e-12, abs=1e-12)
    for rule in certificate.RULES:
        np.testing.assert_allclose(got.residual(rule), ref.residual(rule), rtol=1e-12, atol=1e-12)
    for a, b in ((got.demand, ref.demand), (got.scale, ref.scale), (got.available, ref.available)):
        _close(a, b)
    return got


def _forged() -> list[tuple[str, LQProblem, np.ndarray]]:
    """The forgeries of tests/solver/test_certify.py with the true prices of each market."""
    out: list[tuple[str, LQProblem, np.ndarray]] = []
    for seed in range(2):
        p = build(binding_market(seed))
        lam = engine.solve_dual(p).prices
        out += [(f"binding{seed}", p, lam), (f"binding-zero{seed}", p, np.zeros(p.T))]
        if np.any(lam == 0):
            negative = lam.copy()
            negative[int(np.flatnonzero(lam == 0)[0])] = -0.5 * float(np.max(lam))
            out.append((f"binding-negative{seed}", p, negative))
        p = build(money_scaled(binding_market(seed), 1e-7))
        lam = engine.solve_dual(p).prices
        out += [(f"money1e-7-{seed}", p, lam), (f"money1e-7-tripled{seed}", p, 3.0 * lam)]
        p = build(tiny_interval_market(seed, t=3))
        lam = engine.solve_dual(p).prices
        halved = lam.copy()
        halved[3] *= 0.5
        out += [(f"tiny{seed}", p, lam), (f"tiny-halved{seed}", p, halved)]
    grid = random_grid(0, 10, 3.0, "import")
    p = build(random_market(0, N=10).with_grid(grid))
    lam = engine.solve_dual(p).prices
    above = lam.copy()
    above[2] = 2.0 * grid.import_price[2]
    out += [("import", p, lam), ("import-above-pi", p, above)]
    return out


FORGED = _forged()


@pytest.mark.parametrize(("name", "problem", "prices"), FORGED, ids=[n for n, _, _ in FORGED])
def test_compiled_certificate_gives_the_same_verdict(
    name: str, problem: LQProblem, prices: np.ndarray, monkeypatch: pytest.MonkeyPatch
) -> None:
    """certify_problem on both paths: the same verdict, worst interval, rule and residuals."""
    got = _certify_both(problem, prices, monkeypatch)
    forged = any(w in name for w in ("zero", "negative", "tripled", "halved", "above"))
    assert got.certified is not forged, got.summary()


def test_compiled_certificate_warm(monkeypatch: pytest.MonkeyPatch) -> None:
    """Compiled (or loaded from numba's cache) when the compiled kernels are on; nothing when they are off."""
    monkeypatch.setattr(kernels, "KERNELS", "compiled")
    assert certificate.warm_certificate_kernels() is True
    monkeypatch.setattr(kernels, "KERNELS", "numpy")
    assert certificate.warm_certificate_kernels() is False
