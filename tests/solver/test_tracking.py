"""Tracking (Section V, "Tracking Problem"): the change of variables versus the original problem.

The reference here is written by hand in ORIGINAL variables x, u with cvxpy:

    minimise  Σ_t (x − x̄)ᵀQ(x − x̄) + (u − ū(t))ᵀR(u − ū(t)) + (x(T) − x̄)ᵀQ_T(x(T) − x̄)
    s.t.      x(t+1) = A x(t) + B u(t) + c(t),   Σ_i u_i(t)ᵀH_i u_i(t) ≤ C(t),

and its balance duals must equal the prices the solver finds through x_e = x − x̄, u_e = u − ū.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import cvxpy as cp
import numpy as np
import pytest

import solver
from solver.infinite import clear_infinite
from solver.riccati import lqr_gain
from tests.solver.fields import as_field

N = 8


def _agents(rng: np.random.Generator, *, finite: bool) -> list[solver.Agent]:
    a1 = solver.Agent(
        name="room",
        A=as_field([[0.9]]),
        B=as_field([[-0.4]]),
        H=as_field([[1.0]]),
        R=as_field([[0.2]]),
        Q=as_field(2.0),
        x0=as_field([27.0]),
        supply=as_field([1.0] * N if finite else 3.0),
        x_ref=as_field([24.0]),
        # c(t) = (1 − a) θ_amb(t): a hot afternoon, or a constant drift for the infinite horizon
        offset=as_field([[0.1 * (28.0 + 6.0 * np.sin(np.pi * t / N))] for t in range(N)] if finite else [3.0]),
    )
    A2 = np.array([[0.6, 0.3], [-0.2, 0.8]])
    B2 = np.array([[1.0, 0.5], [0.2, 1.5]])
    a2 = solver.Agent(
        name="plant",
        A=A2,
        B=B2,
        H=as_field([[2.0, 0.5], [0.5, 1.0]]),
        R=np.diag([0.3, 0.5]),
        Q=as_field([[1.0, 0.2], [0.2, 0.5]]),
        x0=as_field([2.0, -1.0]),
        supply=as_field([0.5 + 0.3 * np.cos(t) for t in range(N)] if finite else 0.8),
        x_ref=as_field([0.5, 0.3]),
        offset=as_field(rng.uniform(-0.1, 0.1, 2).tolist()),
    )
    a3 = solver.Agent(
        name="plain",
        A=as_field([[1.1, 0.2], [0.0, 0.7]]),
        B=as_field([[1.0], [0.5]]),
        H=as_field([[1.5]]),
        R=as_field([[0.4]]),
        Q=as_field(0.5),
        x0=as_field([1.5, 1.0]),
        supply=as_field([0.3] * N if finite else 0.3),
    )
    return [a1, a2, a3]


def _reference_prices(market: solver.Market, T: int, terminal: Sequence[np.ndarray]) -> np.ndarray:
    """The balance duals of the tracking market written directly in original variables."""
    cost = 0
    use: list[cp.Expression] = [0] * T
    cons = []
    for a, QT in zip(market.agents, terminal, strict=True):
        xr = a.x_ref if a.x_ref is not None else np.zeros(a.d)
        c = a.offset_over(T)
        # ū(t) from x̄ = A x̄ + B ū(t) + c(t), solved here independently of solver.lq
        ubar = np.array([np.linalg.lstsq(a.B, xr - a.A @ xr - c[t], rcond=None)[0] for t in range(T)])
        x = cp.Variable((T + 1, a.d))
        u = cp.Variable((T, a.m))
        cons.append(x[0] == a.x0)
        for t in range(T):
            cons.append(x[t + 1] == a.A @ x[t] + a.B @ u[t] + c[t])
            cost += cp.quad_form(x[t] - xr, a.Q) + cp.quad_form(u[t] - ubar[t], a.R)
            use[t] = use[t] + cp.quad_form(u[t], a.H)
        cost += cp.quad_form(x[T] - xr, QT)
    C = market.total_supply(T)
    balance = [use[t] <= C[t] for t in range(T)]
    prob = cp.Problem(cp.Minimize(cost), cons + balance)
    prob.solve(solver=cp.CLARABEL)
    assert prob.status == cp.OPTIMAL
    return np.array([float(np.ravel(b.dual_value)[0]) for b in balance])


def test_tracking_finite_prices_match_original_variables() -> None:
    market = solver.Market(agents=tuple(_agents(np.random.default_rng(1), finite=True)), horizon=N)
    r = solver.clear(market)
    ref = _reference_prices(market, N, [a.Q for a in market.agents])
    assert r.max_price > 0.1  # the supply binds somewhere
    np.testing.assert_allclose(r.prices, ref, rtol=1e-4, atol=1e-5 * max(1.0, float(ref.max())))
    # reported schedules are in original variables: x(t+1) = A x + B u + c
    room = r.agent("room")
    c = market.agents[0].offset_over(N)
    np.testing.assert_allclose(room.states[1:], room.states[:-1] * 0.9 - 0.4 * room.inputs + c, atol=1e-6)
    np.testing.assert_allclose(room.resource_use, room.inputs[:, 0] ** 2, atol=1e-9)
    assert r.equilibrium.best_response_gap < 1e-4


def test_tracking_infinite_prices_match_original_variables() -> None:
    market = solver.Market(agents=tuple(_agents(np.random.default_rng(2), finite=False)), horizon=None)
    r = clear_infinite(market)
    assert r.infinite is not None and r.infinite["certified"] is True
    T = int(r.infinite["horizon_used"])
    ref = _reference_prices(market, T, [lqr_gain(a).P for a in market.agents])
    assert r.max_price > 0.1
    np.testing.assert_allclose(r.prices, ref, rtol=1e-4, atol=1e-5 * max(1.0, float(ref.max())))
    assert r.infinite["invariant_set"]["resource_offset"] > 0
    # the tail follows u − ū = K(x − x̄)
    assert r.infinite["feedback_gap"] < 1e-4


def test_tracking_infinite_needs_supply_above_steady_use() -> None:
    room = _agents(np.random.default_rng(3), finite=False)[0]
    # room: ū = (x̄ − 0.9 x̄ − 3)/(−0.4) = 1.5, ūᵀHū = 2.25 > the supply 2.0
    market = solver.Market(agents=(dataclasses.replace(room, supply=as_field(2.0)),), horizon=None)
    with pytest.raises(solver.InvalidMarketError, match=r"Σ a_i > Σ ū_iᵀH_iū_i") as exc:
        clear_infinite(market)
    assert exc.value.rule == "tracking_supply"


def test_tracking_unreachable_reference_is_named() -> None:
    bad = solver.Agent(
        name="stiff",
        A=np.eye(2) * 0.5,
        B=as_field([[1.0], [0.0]]),
        H=as_field([[1.0]]),
        R=as_field([[1.0]]),
        Q=as_field(1.0),
        x0=as_field([0.0, 0.0]),
        supply=as_field([1.0, 1.0]),
        x_ref=as_field([1.0, 1.0]),
    )
    with pytest.raises(solver.InvalidMarketError, match=r"agent 'stiff'.*x_ref is not an equilibrium"):
        solver.clear(solver.Market(agents=(bad,), horizon=2))


def test_steady_inputs_of_a_group_are_each_agents_least_squares_solution() -> None:
    """solver.lq.steady_inputs (one batched pseudo-inverse per group, as build uses it) against
    each agent's own least-squares solve of B ū(t) = x̄ − A x̄ − c(t), on agents of one shape
    with and without tracking, a time-varying offset and a constant one; B ū equals the
    right-hand side exactly (an equilibrium), and the first unreachable x_ref is named."""
    from solver.lq import steady_inputs

    rng = np.random.default_rng(7)
    agents = []
    for j in range(7):
        A = rng.uniform(-0.5, 0.5, (3, 3))
        B = rng.standard_normal((3, 2))
        xr = rng.standard_normal(3)
        reach = A @ xr - xr + B @ rng.standard_normal(2)  # a c that makes x̄ reachable: x̄ = Ax̄ + Bū + c
        offset = (xr - A @ xr)[None, :] - (B @ rng.standard_normal((2, N))).T if j % 2 else -reach
        agents.append(
            solver.Agent(
                name=f"a{j}",
                A=A,
                B=B,
                H=np.eye(2),
                R=np.eye(2),
                Q=as_field(1.0),
                x0=np.zeros(3),
                supply=as_field(1.0),
                **({"x_ref": xr, "offset": offset} if j != 3 else {}),
            )
        )
    got = steady_inputs(agents, N)
    assert got.shape == (7, N, 2)
    for a, u in zip(agents, got, strict=True):
        if not a.tracking:
            assert np.all(u == 0.0)
            continue
        assert a.x_ref is not None  # every tracking agent here has an x_ref (j != 3)
        rhs = (a.x_ref - a.A @ a.x_ref)[None, :] - a.offset_over(N)
        ref, *_ = np.linalg.lstsq(a.B, rhs.T, rcond=None)
        np.testing.assert_allclose(u, ref.T, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(u @ a.B.T, rhs, rtol=1e-10, atol=1e-12)
    # B of rank 1: x̄ = (1, 1) is reachable for no ū; the first such agent is named
    stiff = [
        dataclasses.replace(
            agents[0], name=f"s{j}", B=np.array([[1.0, 2.0], [0.0, 0.0], [0.0, 0.0]]), offset=None, x_ref=np.ones(3)
        )
        for j in range(2)
    ]
    with pytest.raises(solver.InvalidMarketError, match=r"agent 's0'.*x_ref is not an equilibrium") as caught:
        steady_inputs([agents[1], *stiff], N)
    assert (caught.value.field, caught.value.rule) == ("x_ref", "steady_state")
