"""From a primal-dual solution to a certified competitive equilibrium (Definition 1).

Given the social-welfare inputs U* and the prices λ*, this module computes trades
(eq. ``eq_e_3``), utilities and payoffs, the KKT residuals of the welfare problem and the
competitive-equilibrium certificate: each agent's own best response at λ* (Riccati, see
:mod:`solver.riccati`), the balance residual max_t |Σ_i e_i(t)| and the complementarity
residual of Proposition 2 (λ*_t > 0 ⇒ Σ_i h_i(u_i*(t)) = C(t)).  Every engine ends here.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from .lq import Group, LQProblem
from .model import FloatArray
from .result import AgentOutcome, ClearingResult, EquilibriumCheck, KKTResiduals, SolverInfo
from .riccati import best_response, gradient_terms, resource_use

#: a price counts as positive above this fraction of max(1, max λ)
POSITIVE_PRICE_TOL = 1e-6


def _own_objective(g: Group, X: FloatArray, U: FloatArray, lam: FloatArray) -> FloatArray:
    """Agent i's cost at prices λ: Σ x'Qx + u'(R + λH)u + 2λ g'u + x(T)'Q_T x(T) (eq. opt_DLTD_2_3)."""
    T = U.shape[1]
    stage = np.einsum("kti,kij,ktj->k", X[:, :T], g.Q, X[:, :T]) + np.einsum("kti,kij,ktj->k", U, g.R, U)
    res = np.einsum("kti,kij,ktj->kt", U, g.H, U) + 2.0 * np.einsum("kti,kti->kt", g.g, U)
    term = np.einsum("ki,kij,kj->k", X[:, T], g.QT, X[:, T])
    return np.asarray(stage + term + res @ lam)


def _stack(problem: LQProblem, per_agent: Sequence[FloatArray]) -> list[FloatArray]:
    return [np.array([per_agent[int(i)] for i in g.index]) for g in problem.groups]


def assemble(
    problem: LQProblem,
    states: Sequence[FloatArray],
    inputs: Sequence[FloatArray],
    prices: FloatArray,
    solver: SolverInfo,
    *,
    price_threshold: float | None = None,
    infinite: dict[str, Any] | None = None,
) -> ClearingResult:
    """Build the ClearingResult for (X*, U*) in deviation variables and prices λ*."""
    T, n = problem.T, problem.n
    lam = np.asarray(prices, dtype=np.float64)
    Xs = _stack(problem, states)
    Us = _stack(problem, inputs)
    h = np.zeros((n, T))
    util = np.zeros(n)
    grad_max = 0.0
    grad_scale = 1e-300
    X_orig: list[FloatArray] = [np.zeros(0)] * n
    U_orig: list[FloatArray] = [np.zeros(0)] * n
    lam_pos = np.maximum(lam, 0.0)
    for g, X, U in zip(problem.groups, Xs, Us, strict=True):
        hg = resource_use(g, U)
        stage = np.einsum("kti,kij,ktj->k", X[:, :T], g.Q, X[:, :T]) + np.einsum("kti,kij,ktj->k", U, g.R, U)
        term = np.einsum("ki,kij,kj->k", X[:, T], g.QT, X[:, T])
        effort, price, adjoint = gradient_terms(g, X, U, lam_pos)
        grad_max = max(grad_max, float(np.max(np.abs(effort + price + adjoint))))
        grad_scale = max(
            grad_scale, float(np.max(np.abs(effort))), float(np.max(np.abs(price))), float(np.max(np.abs(adjoint)))
        )
        for j, i in enumerate(g.index):
            i = int(i)
            h[i] = hg[j]
            util[i] = -(stage[j] + term[j])
            X_orig[i] = X[j] + g.xref[j]
            U_orig[i] = U[j] + g.ubar[j]
    C = problem.supply
    demand = h.sum(axis=0)
    trades = problem.agent_supply - h + (demand - C)[None, :] / n
    payoff = util + trades @ lam
    cmax = float(np.max(np.abs(C)))
    lam_scale = max(1.0, float(np.max(np.abs(lam))))
    slack = C - demand
    kkt = KKTResiduals(
        stationarity=grad_max / max(grad_scale, 1e-12),
        primal=float(max(0.0, np.max(-slack))) / cmax,
        dual=float(max(0.0, np.max(-lam))) / lam_scale,
        complementarity=float(np.max(np.abs(lam_pos * slack))) / (lam_scale * cmax),
    )
    # competitive-equilibrium certificate: every agent's own optimum at λ*
    br = best_response(problem, lam_pos)
    umax = max(1.0, max(float(np.max(np.abs(u))) for u in inputs))
    gap = max(float(np.max(np.abs(br[i][1] - inputs[i]))) for i in range(n)) / umax
    payoff_gap = 0.0
    for g in problem.groups:
        Ub = np.array([br[int(i)][1] for i in g.index])
        Xb = np.array([br[int(i)][0] for i in g.index])
        Us_g = np.array([inputs[int(i)] for i in g.index])
        Xs_g = np.array([states[int(i)] for i in g.index])
        jb = _own_objective(g, Xb, Ub, lam_pos)
        js = _own_objective(g, Xs_g, Us_g, lam_pos)
        payoff_gap = max(payoff_gap, float(np.max((js - jb) / np.maximum(1.0, np.abs(js)))))
    positive = lam > POSITIVE_PRICE_TOL * lam_scale
    comp = float(np.max(np.abs(slack[positive]))) / cmax if np.any(positive) else 0.0
    binding = positive | (np.abs(slack) <= 1e-6 * cmax)
    eq = EquilibriumCheck(
        best_response_gap=gap,
        payoff_gap=max(payoff_gap, 0.0),
        balance_residual=float(np.max(np.abs(trades.sum(axis=0)))),
        complementarity_residual=comp,
    )
    agents = tuple(
        AgentOutcome(
            name=problem.names[i],
            inputs=U_orig[i],
            states=X_orig[i],
            resource_use=h[i],
            trades=trades[i],
            supply=problem.agent_supply[i],
            utility=float(util[i]),
            payoff=float(payoff[i]),
        )
        for i in range(n)
    )
    return ClearingResult(
        prices=lam_pos,
        agents=agents,
        welfare=float(util.sum()),
        demand=demand,
        supply=C,
        binding=binding,
        kkt=kkt,
        equilibrium=eq,
        solver=solver,
        price_threshold=price_threshold,
        infinite=infinite,
    )
