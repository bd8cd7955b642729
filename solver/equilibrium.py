"""From a primal-dual solution to a certified competitive equilibrium (Definition 1).

Given the social-welfare inputs U* and the prices λ*, this module computes the physical
trades e_i(t) = a_i(t) − h_i(u_i*(t)) and payments λ*_t e_i(t) (sign conventions in
:mod:`solver.result`), utilities and payoffs, the grid exchange (import g_t, export y_t,
their cost and the merchandising surplus) when the market has a grid connection, the KKT
residuals of the welfare problem and the competitive-equilibrium certificate: each agent's
own best response at λ* (Riccati, see :mod:`solver.riccati`), the balance residual of
Σ_i e_i(t) + g_t − y_t ≥ 0 (= 0 where λ*_t > 0) and the complementarity residual of
Proposition 2 (λ*_t > 0 ⇒ Σ_i h_i(u_i*(t)) = C(t) + g_t − y_t) as diagnostics, and the
verdict: :func:`solver.certificate.certify_problem` on λ* (``ClearingResult.certificate``).
Every engine ends here.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import replace
from typing import Any

import numpy as np

from .affordability import over_threshold
from .certificate import certify_problem
from .device_certificate import certify_devices
from .interior import BoundMultipliers
from .kernels import compiled_kernels, kernel_array
from .lq import Group, LQProblem, grid_flows
from .model import FloatArray
from .result import AgentOutcome, ClearingResult, EquilibriumCheck, GridExchange, KKTResiduals, SolverInfo
from .riccati import adjoint_sources, adjoint_states, gradient_terms, resource_use

#: a price counts as positive above this fraction of max λ
POSITIVE_PRICE_TOL = 1e-6


def _unit(scale: float) -> float:
    """A scale to divide by: ``scale`` itself, or 1 where it is 0 (then what it divides is 0 too).

    Every residual below is relative to a scale of its own quantity (prices, inputs, costs,
    energy), never to max(1, ·): a residual must not change with the unit of money or energy.
    """
    return scale if scale > 0.0 else 1.0


def _own_objective(g: Group, X: FloatArray, U: FloatArray, lam: FloatArray) -> FloatArray:
    """Agent i's cost at prices λ: Σ x'Qx + u'(R + λH)u + 2λ g'u + x(T)'Q_T x(T) + 2q_T'x(T) (eq. opt_DLTD_2_3)."""
    T = U.shape[1]
    stage = np.einsum("kti,kti->k", X[:, :T] @ g.Q, X[:, :T]) + np.einsum("kti,kti->k", U @ g.R, U)
    res = np.einsum("kti,kti->kt", U @ g.H + 2.0 * g.g, U)
    term = np.einsum("ki,kij,kj->k", X[:, T], g.QT, X[:, T]) + 2.0 * np.einsum("ki,ki->k", g.qT, X[:, T])
    return np.asarray(stage + term + res @ lam)


def _stack(problem: LQProblem, per_agent: Sequence[FloatArray]) -> list[FloatArray]:
    return [np.array([per_agent[int(i)] for i in g.index]) for g in problem.groups]


def _adjoint_states(group: Group, X: FloatArray) -> FloatArray:
    """:func:`solver.riccati.adjoint_states`, by the compiled kernel
    (:func:`solver._compiled_certificate.adjoint`) when :func:`solver.kernels.compiled_kernels` is
    true: the one recursion over t of the stationarity check, a numpy call per interval otherwise."""
    if not compiled_kernels():
        return adjoint_states(group, X)
    from . import _compiled_certificate as kernels

    QX, mu_T = adjoint_sources(group, X)
    mus = np.empty(QX.shape)
    kernels.adjoint(kernel_array(group.A), kernel_array(QX), kernel_array(mu_T), mus)
    return mus


def assemble(
    problem: LQProblem,
    states: Sequence[FloatArray],
    inputs: Sequence[FloatArray],
    prices: FloatArray,
    solver: SolverInfo,
    *,
    price_threshold: float | None = None,
    infinite: dict[str, Any] | None = None,
    flows: tuple[FloatArray, FloatArray] | None = None,
    stacked: tuple[Sequence[FloatArray], Sequence[FloatArray]] | None = None,
    multipliers: Sequence[BoundMultipliers] | None = None,
) -> ClearingResult:
    """Build the ClearingResult for (X*, U*) in deviation variables and prices λ*.

    With a grid connection (``problem.grid``) ``flows`` are the import g and export y of
    the solver (the reference's primal values), clipped to their bounds; without them they
    are recovered from the prices and the imbalance by :func:`grid_flows` (the Newton
    engine).  ``solver.detail["grid_method"]`` names the method in the grid exchange.
    ``stacked``: the same states and inputs already stacked per group (agents first), as the
    Newton engine returns them (:attr:`solver.engine.NewtonSolution.stacked`).
    ``multipliers``: the bound multipliers per group of a problem with devices (docs/devices.md);
    the verdict is then :func:`solver.device_certificate.certify_devices` on (λ, U, ν), the
    stationarity residual its own, and the best-response diagnostics are 0 by construction (the
    schedules are the best responses whose KKT conditions the certificate checks).
    """
    T, n = problem.T, problem.n
    lam = np.asarray(prices, dtype=np.float64)
    Xs = list(stacked[0]) if stacked is not None else _stack(problem, states)
    Us = list(stacked[1]) if stacked is not None else _stack(problem, inputs)
    h = np.zeros((n, T))
    util = np.zeros(n)
    grad_max = 0.0
    grad_scale = 1e-300
    X_orig: list[FloatArray] = [np.zeros(0)] * n
    U_orig: list[FloatArray] = [np.zeros(0)] * n
    lam_pos = np.maximum(lam, 0.0)
    for g, X, U in zip(problem.groups, Xs, Us, strict=True):
        hg = resource_use(g, U)
        stage = np.einsum("kti,kti->k", X[:, :T] @ g.Q, X[:, :T]) + np.einsum("kti,kti->k", U @ g.R, U)
        term = np.einsum("ki,kij,kj->k", X[:, T], g.QT, X[:, T]) + 2.0 * np.einsum("ki,ki->k", g.qT, X[:, T])
        if multipliers is None:
            effort, price, adjoint = gradient_terms(g, U, lam_pos, _adjoint_states(g, X))
            grad_max = max(grad_max, float(np.max(np.abs(effort + price + adjoint))))
            grad_scale = max(
                grad_scale, float(np.max(np.abs(effort))), float(np.max(np.abs(price))), float(np.max(np.abs(adjoint)))
            )
        h[g.index] = hg
        if g.cost is not None:  # a device's linear input cost r_iᵀu(t), in original variables
            stage = stage + np.einsum("kti,ki->k", U + g.ubar, g.cost)
        util[g.index] = -(stage + term)
        Xo = X + g.xref[:, None, :]
        Uo = U + g.ubar
        for j, i in enumerate(g.index.tolist()):
            X_orig[i] = Xo[j]
            U_orig[i] = Uo[j]
    C = problem.supply
    demand = h.sum(axis=0)
    trades = problem.agent_supply - h  # physical: > 0 delivers to the community
    payments = trades * lam_pos[None, :]  # > 0 received by the agent
    payoff = util + payments.sum(axis=1)
    lam_scale = _unit(float(np.max(np.abs(lam))))
    grid = problem.grid
    gin = np.zeros(T)
    yout = np.zeros(T)
    exchange: GridExchange | None = None
    dual_res = float(max(0.0, np.max(-lam)))
    grid_comp = 0.0
    if grid is not None:
        G, E = grid.import_capacity, grid.export_capacity
        pi, rho = grid.import_price, grid.export_price
        if flows is not None:
            gin = np.clip(np.asarray(flows[0], dtype=np.float64), 0.0, G)
            yout = np.clip(np.asarray(flows[1], dtype=np.float64), 0.0, E)
        else:
            gin, yout = grid_flows(grid, lam_pos, demand - C, tol=POSITIVE_PRICE_TOL * lam_scale)
        unlimited_g, unlimited_y = np.isinf(G), np.isinf(E)
        dual_res = max(
            dual_res,
            float(np.max(np.where(unlimited_g, np.maximum(lam_pos - pi, 0.0), 0.0))),
            float(np.max(np.where(unlimited_y, np.maximum(rho - lam_pos, 0.0), 0.0))),
        )
        headroom_g = np.where(unlimited_g, 0.0, G - gin)
        headroom_y = np.where(unlimited_y, 0.0, E - yout)
        grid_comp = float(
            np.max(
                np.maximum.reduce(
                    [
                        gin * np.maximum(pi - lam_pos, 0.0),
                        headroom_g * np.maximum(lam_pos - pi, 0.0),
                        yout * np.maximum(lam_pos - rho, 0.0),
                        headroom_y * np.maximum(rho - lam_pos, 0.0),
                    ]
                )
            )
        )
        exchange = GridExchange(
            import_energy=gin,
            export_energy=yout,
            import_price=pi,
            export_price=rho,
            cost=pi * gin - rho * yout,
            merchandising_surplus=gin * (lam_pos - pi) + yout * (rho - lam_pos),
            method=str(solver.detail.get("grid_method", "price_bounds")),
        )
    # the energy scale: max C without a grid (demand ≤ C up to rounding); C(t) may be 0 with one
    escale = max(float(np.max(np.abs(C))), float(np.max(demand)), float(np.max(gin)), float(np.max(yout)))
    escale = escale if escale > 0.0 else 1.0
    net = C + gin - yout - demand  # Σ_i e_i(t) + g_t − y_t: ≥ 0, = 0 where λ_t > 0 (the rest is disposal)
    pscale = (
        lam_scale
        if grid is None
        else max(lam_scale, float(np.max(np.abs(grid.import_price))), float(np.max(np.abs(grid.export_price))))
    )
    kkt = KKTResiduals(
        stationarity=grad_max / max(grad_scale, 1e-12),
        primal=float(max(0.0, np.max(-net))) / escale,
        dual=dual_res / lam_scale,
        complementarity=max(float(np.max(np.abs(lam_pos * net))) / (lam_scale * escale), grid_comp / (pscale * escale)),
    )
    gap = 0.0
    payoff_gap = 0.0
    if multipliers is not None:
        # the verdict on (λ*, U*, ν*): each agent's KKT conditions with its bounds, and the balance
        certificate, _ = certify_devices(problem, lam, Us, multipliers, states=Xs)
        assert certificate.devices is not None
        kkt = replace(kkt, stationarity=float(np.max(certificate.devices["stationarity"], initial=0.0)))
    else:
        # the verdict (solver.certificate) and every agent's own optimum at λ* it was computed from
        certificate, br = certify_problem(problem, lam)
        umax = _unit(max(float(np.max(np.abs(U))) for U in Us))
        costs: list[tuple[FloatArray, FloatArray]] = []
        for g, X, U in zip(problem.groups, Xs, Us, strict=True):
            Ub = np.array([br[i][1] for i in g.index.tolist()])
            Xb = np.array([br[i][0] for i in g.index.tolist()])
            gap = max(gap, float(np.max(np.abs(Ub - U))) / umax)
            costs.append((_own_objective(g, X, U, lam_pos), _own_objective(g, Xb, Ub, lam_pos)))
        # each agent's gap relative to its own cost, floored at 1e-12 of the largest (a cost of 0)
        cost_floor = 1e-12 * _unit(max(float(np.max(np.abs(js))) for js, _ in costs))
        for js, jb in costs:
            payoff_gap = max(payoff_gap, float(np.max((js - jb) / np.maximum(cost_floor, np.abs(js)))))
    positive = lam > POSITIVE_PRICE_TOL * lam_scale
    comp = float(np.max(np.abs(net[positive]))) / escale if np.any(positive) else 0.0
    binding = positive | (np.abs(net) <= 1e-6 * escale)
    # the balance identity from the physical trades: Σ e + g − y ≥ 0, with equality where λ > 0
    balance = trades.sum(axis=0) + gin - yout
    balance_gap = np.where(positive, np.abs(balance), np.maximum(-balance, 0.0))
    eq = EquilibriumCheck(
        best_response_gap=gap,
        payoff_gap=max(payoff_gap, 0.0),
        balance_residual=float(np.max(balance_gap)),
        complementarity_residual=comp,
    )
    nus: list[dict[str, FloatArray] | None] = [None] * n
    if multipliers is not None:
        for g, nu in zip(problem.groups, multipliers, strict=True):
            if not g.bounded:
                continue
            for j, i in enumerate(g.index.tolist()):
                nus[i] = {"u_lo": nu.u_lo[j], "u_hi": nu.u_hi[j], "x_lo": nu.x_lo[j], "x_hi": nu.x_hi[j]}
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
            payments=payments[i],
            bound_multipliers=nus[i],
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
        certificate=certificate,
        solver=solver,
        price_threshold=price_threshold,
        infinite=infinite,
        grid=exchange,
        over_threshold=() if price_threshold is None else over_threshold(problem, lam_pos, price_threshold),
    )
