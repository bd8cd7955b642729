"""The certificate's vectorised best response against a straightforward per-agent reference.

:mod:`solver.certificate` computes each agent's best response in structure-of-arrays form
(agents on the last axis) with explicit Cholesky factors and the Joseph form of the Riccati
update.  Here the same quantities come from the textbook recursion, one agent at a time
with ``np.linalg.solve`` (Definition 1 (i), eq. ``eq_p``), on random markets of mixed
shapes (d, m) with m up to 4, a singular Q, N = 1 and one agent: the schedules, the demand
D_t and its sensitivity ∂D_t/∂λ_t agree to rounding, the engine's own schedules agree with
the certificate's to ~1e-15 (the best-response gap), and the verdicts on true and forged
prices are those of the reference demand.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

import solver
from solver import kernels
from solver.certificate import _respond, certify_problem
from solver.clearing import solve_lq
from solver.lq import Group, LQProblem, build
from tests.solver.markets import random_market

MIXED = ((3, 2), (2, 1), (1, 1), (4, 3), (5, 4), (6, 4), (2, 3))


def reference_group(g: Group, lam: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """X (k, T+1, d), U (k, T, m), D_t and ∂D_t/∂λ_t of one group, agent by agent.

    S_t = R + λ_t H + BᵀP_{t+1}B, K_t = −S_t⁻¹BᵀP_{t+1}A, k_t = −S_t⁻¹(Bᵀp_{t+1} + λ_t g(t)),
    P_t = Q + AᵀP_{t+1}A + AᵀP_{t+1}BK_t, p_t = Aᵀp_{t+1} + AᵀP_{t+1}Bk_t; the sensitivity
    −2 Σ_i (c_tᵀN_t c_t + w_tᵀS_t⁻¹w_t), N_{t+1} = A_cl N_t A_clᵀ + B S_t⁻¹ Bᵀ.
    """
    T = lam.shape[0]
    X = np.zeros((g.k, T + 1, g.d))
    U = np.zeros((g.k, T, g.m))
    demand = np.zeros(T)
    sens = np.zeros(T)
    for j in range(g.k):
        A, B, Q, R, H = g.A[j], g.B[j], g.Q[j], g.R[j], g.H[j]
        P, p = g.QT[j], np.zeros(g.d)
        K = np.zeros((T, g.m, g.d))
        kff = np.zeros((T, g.m))
        S = np.zeros((T, g.m, g.m))
        for t in range(T - 1, -1, -1):
            S[t] = R + lam[t] * H + B.T @ P @ B
            K[t] = -np.linalg.solve(S[t], B.T @ P @ A)
            kff[t] = -np.linalg.solve(S[t], B.T @ p + lam[t] * g.g[j, t])
            P, p = Q + A.T @ P @ A + A.T @ P @ B @ K[t], A.T @ p + A.T @ P @ B @ kff[t]
        X[j, 0] = g.x0[j]
        N = np.zeros((g.d, g.d))
        for t in range(T):
            U[j, t] = K[t] @ X[j, t] + kff[t]
            X[j, t + 1] = A @ X[j, t] + B @ U[j, t]
            w = H @ (U[j, t] + g.ubar[j, t])
            c = K[t].T @ w
            demand[t] += (U[j, t] + g.ubar[j, t]) @ w
            sens[t] += 2.0 * (c @ N @ c + w @ np.linalg.solve(S[t], w))
            Acl = A + B @ K[t]
            N = Acl @ N @ Acl.T + B @ np.linalg.solve(S[t], B.T)
    return X, U, demand, sens


def reference(
    problem: LQProblem, lam: np.ndarray
) -> tuple[list[tuple[np.ndarray, np.ndarray]], np.ndarray, np.ndarray]:
    out: list[tuple[np.ndarray, np.ndarray]] = [(np.zeros(0), np.zeros(0))] * problem.n
    demand = np.zeros(problem.T)
    sens = np.zeros(problem.T)
    for g in problem.groups:
        X, U, dg, sg = reference_group(g, lam)
        demand += dg
        sens += sg
        for j, i in enumerate(g.index):
            out[int(i)] = (X[j], U[j])
    return out, demand, sens


def singular_q(problem: LQProblem, seed: int) -> LQProblem:
    """The problem with every Q_i = Q_T,i of rank one (v vᵀ), and Q = 0 for the first group."""
    rng = np.random.default_rng(seed)
    groups = []
    for n, g in enumerate(problem.groups):
        v = rng.standard_normal((g.k, g.d))
        Q = np.zeros_like(g.Q) if n == 0 else np.einsum("ki,kj->kij", v, v)
        groups.append(replace(g, Q=Q, QT=Q))
    return replace(problem, groups=tuple(groups))


def cases() -> list[tuple[str, LQProblem]]:
    out: list[tuple[str, LQProblem]] = []
    for seed in range(6):
        shapes = tuple(MIXED[(seed + j) % len(MIXED)] for j in range(4))
        base = build(random_market(seed, n=9, N=12, shapes=shapes, supply_scale=0.2))
        out.append((f"mixed{seed}", base))
        out.append((f"singularQ{seed}", singular_q(base, seed)))
    out.append(("N1", build(random_market(7, n=5, N=1, shapes=((4, 3), (2, 1)), supply_scale=0.2))))
    out.append(("one-agent", build(random_market(8, n=1, N=10, shapes=((5, 4),), supply_scale=0.2))))
    tracking = build(random_market(9, n=6, N=10, shapes=((2, 2), (3, 3))))
    rng = np.random.default_rng(9)
    groups = []
    for g in tracking.groups:
        ubar = rng.uniform(-1.0, 1.0, g.ubar.shape)
        gg = np.einsum("kij,ktj->kti", g.H, ubar)
        groups.append(replace(g, ubar=ubar, g=gg, c0=np.einsum("kti,kti->kt", ubar, gg)))
    out.append(("linear-term", replace(tracking, groups=tuple(groups))))
    return out


CASES = cases()


@pytest.mark.parametrize(("name", "problem"), CASES, ids=[n for n, _ in CASES])
def test_vectorised_best_response_matches_the_per_agent_reference(name: str, problem: LQProblem) -> None:
    """At the equilibrium prices and at arbitrary positive prices (m > 2, singular Q, N = 1 included)."""
    lam_star = solve_lq(problem).prices
    rng = np.random.default_rng(len(name))
    for lam in (lam_star, rng.uniform(0.0, 3.0, problem.T), np.zeros(problem.T)):
        br, demand, sens = _respond(problem, lam)
        ref, ref_demand, ref_sens = reference(problem, lam)
        for (X, U), (Xr, Ur) in zip(br, ref, strict=True):
            scale = max(1.0, float(np.max(np.abs(Ur))))
            assert float(np.max(np.abs(U - Ur))) <= 1e-11 * scale
            assert float(np.max(np.abs(X - Xr))) <= 1e-11 * max(1.0, float(np.max(np.abs(Xr))))
        np.testing.assert_allclose(demand, ref_demand, rtol=1e-11, atol=1e-13 * float(np.max(ref_demand)))
        np.testing.assert_allclose(sens, ref_sens, rtol=1e-9, atol=1e-12 * float(np.max(ref_sens)))


@pytest.mark.parametrize(("name", "problem"), CASES, ids=[n for n, _ in CASES])
def test_engine_schedules_are_the_certificates_best_response_to_rounding(name: str, problem: LQProblem) -> None:
    r = solve_lq(problem)
    assert r.certificate.certified, r.certificate.summary()
    assert r.equilibrium.best_response_gap < 1e-12
    assert r.equilibrium.payoff_gap < 1e-12


@pytest.mark.parametrize(("name", "problem"), CASES, ids=[n for n, _ in CASES])
def test_verdicts_on_forged_prices_are_those_of_the_reference_demand(name: str, problem: LQProblem) -> None:
    """Zero, tripled and one-interval-halved prices: refused wherever they move the reference demand off supply."""
    lam = solve_lq(problem).prices
    C = problem.supply
    if not np.any(lam > 0):
        pytest.skip("no interval binds")
    t = int(np.argmax(lam))
    halved = lam.copy()
    halved[t] *= 0.5
    for forged in (np.zeros(problem.T), 3.0 * lam, halved):
        cert, _ = certify_problem(problem, forged)
        _, demand, _ = reference(problem, forged)
        np.testing.assert_allclose(cert.demand, demand, rtol=1e-11)
        off = np.abs(demand - C) / np.maximum(C, demand)
        # every forgery moves some binding interval's demand off its supply by far more than the tolerance
        assert float(np.max(np.where(lam > 0, off, 0.0))) > 1e3 * solver.CERT_TOL
        assert not cert.certified


def test_certify_on_a_single_interval_market() -> None:
    market = random_market(11, n=3, N=1, shapes=((4, 3), (1, 1)), supply_scale=0.05)
    r = solver.clear(market)
    assert r.max_price > 0 and r.certificate.certified
    assert not solver.certify(market, 0.5 * r.prices).certified


@pytest.mark.parametrize(("name", "problem"), CASES[:4], ids=[n for n, _ in CASES[:4]])
def test_padding_small_groups_into_one_batch_changes_nothing(
    name: str, problem: LQProblem, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Small groups run as one zero-padded batch of the largest shape; each group alone gives the same.
    (On the numpy kernels: the compiled certificate never pads.)"""
    import solver.certificate as certificate

    monkeypatch.setattr(kernels, "KERNELS", "numpy")
    lam = solve_lq(problem).prices
    padded, demand, sens = _respond(problem, lam)
    monkeypatch.setattr(certificate, "SMALL_GROUP", 0)
    alone, demand1, sens1 = _respond(problem, lam)
    for (X, U), (X1, U1) in zip(padded, alone, strict=True):
        assert X.shape == X1.shape and U.shape == U1.shape
        np.testing.assert_allclose(U, U1, rtol=1e-12, atol=1e-13)
        np.testing.assert_allclose(X, X1, rtol=1e-12, atol=1e-13)
    np.testing.assert_allclose(demand, demand1, rtol=1e-13)
    np.testing.assert_allclose(sens, sens1, rtol=1e-12)
