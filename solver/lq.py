"""The market in canonical deviation form, with agents grouped by shape (d, m).

For prices λ the social-welfare problem separates into one LQR problem per agent
(Section IV.B, eq. ``opt_DLTD_2_3``).  With tracking (Section V, "Tracking Problem") the
change of variables x_e = x − x̄, u_e = u − ū(t), where x̄ = A x̄ + B ū(t) + c(t), gives

    minimise  Σ_t x_eᵀQ x_e + u_eᵀR u_e + x_e(T)ᵀ Q_T x_e(T) + 2 q_Tᵀ x_e(T)
    s.t.      x_e(t+1) = A x_e(t) + B u_e(t)
              Σ_i h_i(t) ≤ C(t),   h_i(t) = (u_e + ū)ᵀH(u_e + ū) = u_eᵀH u_e + 2 gᵀu_e + ūᵀHū,

with g(t) = H ū(t).  Without tracking ū = 0 and this is Lemma 5's form of eq.
``opt_social_DLD_1``.  Q_T is Q_i for a finite horizon and the DARE solution P_i for the
infinite one; q_T is 0 but for a tracking agent's terminal cost-to-go
(:func:`solver.terminal.linear_term`).  Agents with the same (d, m) are stacked so that every numerical kernel
runs once per group, vectorised over agents.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
from numpy.typing import NDArray

from .errors import InvalidMarketError
from .grid import GridConnection
from .model import Agent, FloatArray, Market
from .terminal import cost_to_go, linear_term

IntArray = NDArray[np.int64]

#: largest relative residual accepted for the steady-state input ū(t) of a tracking agent
STEADY_STATE_TOL = 1e-9


@dataclass(frozen=True, eq=False)
class Group:
    """Agents of one shape (d, m), stacked along the first axis (k agents)."""

    index: IntArray  # positions of these agents in market.agents
    A: FloatArray  # (k, d, d)
    B: FloatArray  # (k, d, m)
    Q: FloatArray  # (k, d, d)
    R: FloatArray  # (k, m, m)
    H: FloatArray  # (k, m, m)
    QT: FloatArray  # (k, d, d) terminal weight
    qT: FloatArray  # (k, d) linear terminal term: φ_i(x_e) = x_eᵀQ_T x_e + 2q_Tᵀx_e
    x0: FloatArray  # (k, d) initial deviation x(0) − x̄
    g: FloatArray  # (k, T, m) linear resource term H ū(t)
    ubar: FloatArray  # (k, T, m) steady-state input ū(t)
    xref: FloatArray  # (k, d) reference x̄ (zeros without tracking)
    c0: FloatArray  # (k, T) constant resource use ūᵀHū + g_iᵀū
    #: (k, T, m) the agents' own linear resource term g_i(t) of h_i(u) = uᵀH_i u + g_i(t)ᵀu (None: 0 for
    #: all); ``g`` above holds H ū(t) + g_i(t)/2
    lin: FloatArray | None = None
    #: (k, m) the agents' linear input cost r_i: the objective gains r_iᵀu_e(t) (None: 0 for all)
    cost: FloatArray | None = None
    #: the bounds in deviation variables, ±inf where none (None: no agent of the group has one):
    #: u_lo ≤ u_e(t) ≤ u_hi (k, T, m) and x_lo ≤ x_e(t+1) ≤ x_hi (k, T, d)
    u_lo: FloatArray | None = None
    u_hi: FloatArray | None = None
    x_lo: FloatArray | None = None
    x_hi: FloatArray | None = None

    @property
    def k(self) -> int:
        return int(self.A.shape[0])

    @property
    def d(self) -> int:
        return int(self.A.shape[1])

    @property
    def m(self) -> int:
        return int(self.B.shape[2])

    @property
    def has_linear(self) -> bool:
        return bool(np.any(self.g))

    def bound_arrays(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, NDArray[np.bool_]]:
        """u_lo, u_hi (k, T, m), x_lo, x_hi (k, T, d) with ±inf where there is no bound, and where an
        input is fixed (u_lo = u_hi, to 1e-12 relative: an EV away from its charger)."""
        k, T, d, m = self.k, self.g.shape[1], self.d, self.m
        ulo = self.u_lo if self.u_lo is not None else np.full((k, T, m), -np.inf)
        uhi = self.u_hi if self.u_hi is not None else np.full((k, T, m), np.inf)
        xlo = self.x_lo if self.x_lo is not None else np.full((k, T, d), -np.inf)
        xhi = self.x_hi if self.x_hi is not None else np.full((k, T, d), np.inf)
        fixed = np.isfinite(ulo) & np.isfinite(uhi) & (uhi - ulo <= 1e-12 * np.maximum(1.0, np.abs(ulo)))
        return ulo, uhi, xlo, xhi, fixed

    @property
    def cost_rows(self) -> FloatArray:
        """r_i as (k, m), zeros without a linear input cost."""
        return np.zeros((self.k, self.m)) if self.cost is None else self.cost

    @property
    def bounded(self) -> bool:
        """True when some agent of the group has a bound on its input or state."""
        return self.u_lo is not None

    @property
    def device(self) -> bool:
        """True when the group needs the interior-point engine: bounds or an own linear term g_i."""
        return self.u_lo is not None or self.lin is not None or self.cost is not None


@dataclass(frozen=True, eq=False)
class LQProblem:
    """The canonical problem over T intervals: groups, supply C(t), per-agent a_i(t) and the grid.

    With a ``grid`` the balance is Σ_i h_i(t) ≤ C(t) + g_t − y_t with import g_t ∈ [0, G_t]
    at π_t and export y_t ∈ [0, E_t] at ρ_t (:class:`solver.model.GridConnection`).
    """

    groups: tuple[Group, ...]
    T: int
    supply: FloatArray  # (T,) C(t)
    agent_supply: FloatArray  # (n, T) a_i(t)
    names: tuple[str, ...]
    grid: GridConnection | None = None

    @property
    def n(self) -> int:
        return len(self.names)

    @property
    def has_devices(self) -> bool:
        """True when some group has bounds or an own linear resource term (docs/devices.md)."""
        return any(g.device for g in self.groups)


def steady_input(agent: Agent, T: int) -> FloatArray:
    """ū_i(t) solving x̄ = A x̄ + B ū(t) + c(t) for t < T, as a (T, m) array (zeros if no tracking).

    Raises InvalidMarketError naming the agent when the equation has no exact solution.
    """
    return np.asarray(steady_inputs([agent], T)[0])


def steady_inputs(agents: Sequence[Agent], T: int) -> FloatArray:
    """:func:`steady_input` of agents of one shape (d, m), as a (k, T, m) array.

    The least-squares (minimum-norm) ū = B_i⁺(x̄_i − A_i x̄_i − c_i(t)) of every tracking agent
    (zeros for the others); raises InvalidMarketError naming the first agent for which
    B_i ū = x̄_i − A_i x̄_i − c_i(t) has no exact solution.
    """
    # one batched pseudo-inverse for the group: a least-squares solve per agent was 7.5 of the
    # 10 ms that building a 300-agent problem took
    k = len(agents)
    if k == 0:
        raise ValueError("steady_inputs needs at least one agent")
    d, m = agents[0].d, agents[0].m
    ubar = np.zeros((k, T, m))
    track = [j for j, a in enumerate(agents) if a.tracking]
    if not track:
        return ubar
    ags = [agents[j] for j in track]
    A = np.array([a.A for a in ags])
    B = np.array([a.B for a in ags])
    xref = np.array([a.x_ref if a.x_ref is not None else np.zeros(d) for a in ags])
    c = np.array([a.offset_over(T) for a in ags])  # (kt, T, d)
    rhs = (xref - np.einsum("kij,kj->ki", A, xref))[:, :, None] - c.transpose(0, 2, 1)  # (kt, d, T): B ū = x̄ − A x̄ − c
    u = np.linalg.pinv(B) @ rhs  # (kt, m, T)
    resid = np.abs(B @ u - rhs).max(axis=1)  # (kt, T)
    scale = np.maximum(1.0, np.abs(rhs).max(axis=(1, 2)))
    bad = np.flatnonzero(resid.max(axis=1) > STEADY_STATE_TOL * scale)
    if bad.size:
        j = int(bad[0])
        t = int(np.argmax(resid[j]))
        raise InvalidMarketError(
            f"agent '{ags[j].name}': x_ref is not an equilibrium: x̄ = A x̄ + B ū + c({t}) has no exact "
            f"solution ū (residual {float(resid[j].max()):.3g}); choose x_ref in the reachable "
            "steady states",
            agent=ags[j].name,
            field="x_ref",
            rule="steady_state",
        )
    ubar[track] = u.transpose(0, 2, 1)
    return ubar


def build(market: Market, T: int | None = None, terminal: Sequence[FloatArray] | None = None) -> LQProblem:
    """The canonical LQ problem of ``market`` over T intervals (T = N for a finite market).

    ``terminal`` gives Q_T per agent (q_T = 0); without it the terminal cost is the cost-to-go
    xᵀP_i(λ̄)x + 2q_iᵀx when the market has a ``terminal_price`` λ̄ (:func:`solver.terminal.cost_to_go`,
    :func:`solver.terminal.linear_term` with ū(T−1): q_i = 0 without tracking), else xᵀQ_i x (φ_i of
    Assumption 2).
    The market's grid connection travels with the problem.
    """
    horizon = market.horizon if T is None else T
    if horizon is None:
        raise ValueError("an infinite market needs an explicit horizon T")
    agents = market.agents
    keys: dict[tuple[int, int], list[int]] = {}
    for i, a in enumerate(agents):
        keys.setdefault((a.d, a.m), []).append(i)
    groups = []
    for idx in keys.values():
        ags = [agents[i] for i in idx]
        ubar = steady_inputs(ags, horizon)  # (k, T, m)
        H = np.array([a.H for a in ags])
        g = np.einsum("kij,ktj->kti", H, ubar)
        c0 = np.einsum("kti,kti->kt", ubar, g)
        lin = cost = None
        if any(a.g is not None for a in ags):
            lin = np.array([a.resource_over(horizon) for a in ags])
            g = g + 0.5 * lin
            c0 = c0 + np.einsum("kti,kti->kt", lin, ubar)
        if any(a.input_cost is not None for a in ags):
            cost = np.array([a.input_cost if a.input_cost is not None else np.zeros(a.m) for a in ags])
        xref = np.array([a.x_ref if a.x_ref is not None else np.zeros(a.d) for a in ags])
        bounds: dict[str, FloatArray] = {}
        if any(a.bounded for a in ags):
            per = [a.bounds_over(horizon) for a in ags]
            shift = {"u": ubar, "x": xref[:, None, :]}
            for j, key in enumerate(("u_lo", "u_hi", "x_lo", "x_hi")):
                bounds[key] = np.array([b[j] for b in per]) - shift[key[0]]
        A, B, Q, R = (np.array([getattr(a, M) for a in ags]) for M in ("A", "B", "Q", "R"))
        qT = np.zeros((len(ags), A.shape[1]))
        if terminal is not None:
            QT = np.array([terminal[i] for i in idx])
        elif market.terminal_price is not None:
            QT = cost_to_go(A, B, Q, R, H, market.terminal_price, names=tuple(a.name for a in ags))
            if np.any(g):
                qT = linear_term(A, B, R, H, QT, g[:, -1], market.terminal_price)
        else:
            QT = Q.copy()
        groups.append(
            Group(
                index=np.array(idx, dtype=np.int64),
                A=A,
                B=B,
                Q=Q,
                R=R,
                H=H,
                QT=QT,
                qT=qT,
                x0=np.array([a.x0 for a in ags]) - xref,
                g=g,
                ubar=ubar,
                xref=xref,
                c0=c0,
                lin=lin,
                cost=cost,
                **bounds,
            )
        )
    S = market.supply_matrix(horizon)
    grid = market.grid
    if grid is not None and grid.horizon != horizon:
        raise ValueError(f"the market's grid connection covers {grid.horizon} intervals, not T = {horizon}")
    return LQProblem(
        groups=tuple(groups),
        T=horizon,
        supply=S.sum(axis=0),
        agent_supply=S,
        names=tuple(a.name for a in agents),
        grid=grid,
    )


def grid_flows(
    grid: GridConnection, prices: FloatArray, imbalance: FloatArray, *, tol: float | FloatArray
) -> tuple[FloatArray, FloatArray]:
    """The import g_t and export y_t that clear the balance at prices λ (docs/grid.md).

    ``imbalance`` is Σ_i h_i(t) − C(t).  From the minimisation of the Lagrangian over g, y:
    λ_t > π_t ⇒ g_t = G_t, λ_t < π_t ⇒ g_t = 0, and at λ_t = π_t (within ``tol``) g_t takes
    the deficit left, up to G_t; λ_t < ρ_t ⇒ y_t = E_t, λ_t > ρ_t ⇒ y_t = 0, and at λ_t = ρ_t
    with ρ_t > 0 y_t takes the surplus left, up to E_t (``tol`` a scalar or one
    per interval).  A surplus left at λ_t = 0 is free disposal (exporting it at ρ_t ≤ 0 earns
    nothing).
    """
    pi, rho = grid.import_price, grid.export_price
    G, E = grid.import_capacity, grid.export_capacity
    lam = prices
    g = np.where(lam > pi + tol, G, 0.0)
    y = np.where(lam < rho - tol, E, 0.0)
    g = np.where(np.isfinite(g), g, 0.0)  # λ > π with G = ∞ is not an optimum; the dual residual reports it
    y = np.where(np.isfinite(y), y, 0.0)
    at_pi = np.abs(lam - pi) <= tol
    g = np.where(at_pi, np.clip(imbalance + y, 0.0, G), g)
    at_rho = (np.abs(lam - rho) <= tol) & (rho > 0.0)
    y = np.where(at_rho, np.clip(-(imbalance - g), 0.0, E), y)
    return np.asarray(g, dtype=np.float64), np.asarray(y, dtype=np.float64)


def pad_groups(groups: Sequence[Group]) -> Group:
    """The groups as one group of shape (D, M) = (max d, max m), each agent padded with zeros.

    A padded state has zero dynamics, weight and initial value; a padded input has R = 1,
    H = 0 and no effect on the state.  S_t is then block diagonal (the padded block is I), so
    the padded gains, states and inputs are exactly 0 and the real ones unchanged: the same
    best response, in one vectorised pass.
    """
    if any(g.device for g in groups):
        raise ValueError("pad_groups is for agents without bounds or linear resource terms")
    D = max(g.d for g in groups)
    M = max(g.m for g in groups)
    k = sum(g.k for g in groups)
    T = groups[0].g.shape[1]

    def square(attr: str, size: int, eye: bool) -> FloatArray:
        out = np.zeros((k, size, size))
        if eye:
            out[:] = np.eye(size)
        j = 0
        for g in groups:
            block = getattr(g, attr)
            out[j : j + g.k, : block.shape[1], : block.shape[2]] = block
            j += g.k
        return out

    def rows(attr: str, shape: tuple[int, ...]) -> FloatArray:
        out = np.zeros((k, *shape))
        j = 0
        for g in groups:
            block = getattr(g, attr)
            out[(slice(j, j + g.k), *(slice(0, n) for n in block.shape[1:]))] = block
            j += g.k
        return out

    return Group(
        index=np.concatenate([g.index for g in groups]),
        A=square("A", D, False),
        B=rows("B", (D, M)),
        Q=square("Q", D, False),
        R=square("R", M, True),
        H=square("H", M, False),
        QT=square("QT", D, False),
        qT=rows("qT", (D,)),
        x0=rows("x0", (D,)),
        g=rows("g", (T, M)),
        ubar=rows("ubar", (T, M)),
        xref=rows("xref", (D,)),
        c0=np.concatenate([g.c0 for g in groups]),
    )


def block_diagonal(problem: LQProblem, attr: str, *, chol: bool = False) -> sp.csr_matrix:
    """The sparse block-diagonal matrix of a per-agent (k, r, c) group attribute, agents in market
    order (its Cholesky factors with ``chol``): the stacked form of the reference and its polish."""
    mats: list[FloatArray] = [np.zeros((0, 0))] * problem.n
    for g in problem.groups:
        M = getattr(g, attr)
        if chol:
            M = np.linalg.cholesky(M)
        for j, i in enumerate(g.index):
            mats[int(i)] = M[j]
    return sp.block_diag(mats, format="csr")


def stacked_rows(problem: LQProblem, attr: str) -> FloatArray:
    """A per-agent (k, ..., r) group attribute concatenated over agents in market order along the last axis."""
    parts: list[FloatArray] = [np.zeros(0)] * problem.n
    for g in problem.groups:
        M = getattr(g, attr)
        for j, i in enumerate(g.index):
            parts[int(i)] = M[j]
    return np.concatenate(parts, axis=-1)
