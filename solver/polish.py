"""Polishing the reference's answer: Newton on the primal–dual KKT system of its active set.

Clarabel's interior-point duals are accurate to ~1e-6..1e-5 relative even at tight
tolerances, while the reference exists to check the Newton engine more closely than that.
Given the reference's solution, this module fixes its active set — which intervals bind
(Σ_i h_i(t) = C(t) + g_t − y_t), and at which the import g_t or the export y_t is strictly
inside its bounds, so that λ_t = π_t or λ_t = ρ_t — and solves the KKT conditions of the
welfare problem (eq. ``opt_social_DLD_1``, with the grid of docs/grid.md) on that set as one
square nonlinear system in every agent's states, inputs and costates, the binding prices and
the interior flows:

    x_i(t+1) = A_i x_i(t) + B_i u_i(t)                                   (dynamics)
    p_i(T) = Q_T,i x_i(T) + q_T,i,   p_i(t) = Q_i x_i(t) + A_iᵀ p_i(t+1)           (costates, 1 ≤ t < T)
    R_i u_i(t) + B_iᵀ p_i(t+1) + λ_t H_i (u_i(t) + ū_i(t)) = 0             (stationarity)
    Σ_i (u_i + ū_i)ᵀ H_i (u_i + ū_i)(t) = C(t) + g_t − y_t   at binding t  (balance)

by Newton's method on its sparse Jacobian (a different algorithm from the default engine,
which works on the dual function alone).  The result is accepted only if it converged and the
KKT conditions that are inequalities still hold on the polished point: λ ≥ 0, the slack
intervals within C(t), each flow within its bounds, and λ_t on the right side of π_t and ρ_t
for the flow's position (docs/grid.md).  Otherwise the reference's own answer is kept.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from .lq import LQProblem, block_diagonal, stacked_rows
from .model import FloatArray

if TYPE_CHECKING:  # pragma: no cover - typing only
    from .welfare import WelfareSolution

#: a flow is at a bound, or a price positive, when the reference's value is beyond this share of its scale
ACTIVE_TOL = 1e-7
#: ... and an interval binds when, besides a positive price, its balance is tight to this share
BIND_TOL = 1e-6
#: Newton stops when every equation's residual is this small relative to its scale
POLISH_TOL = 1e-13
MAX_STEPS = 30
#: active-set corrections (each corrects every interval that breaks the first failing rule)
MAX_ROUNDS = 10


#: the position of a flow in its bounds
AT_ZERO, FREE, AT_LIMIT = 0, 1, 2


def polish(problem: LQProblem, sol: WelfareSolution) -> tuple[WelfareSolution, str | None]:
    """The reference's solution refined on its own active set, and why it was not (None: accepted).

    The active set is read off the reference and corrected where the polished point breaks one
    of the inequalities (a price below zero, a slack interval over-used, a flow outside its
    limits, λ_t on the wrong side of π_t or ρ_t), at most :data:`MAX_ROUNDS` times.
    Prices keep the convention of :mod:`solver.result` (λ_t ≥ 0, currency per unit of resource).
    """
    kkt = _KKT(problem, sol)
    g_state, y_state, lam_free = kkt.initial_active_set()
    reason = "no attempt"
    for _ in range(MAX_ROUNDS):
        found = kkt.solve(g_state, y_state, lam_free)
        if isinstance(found, str):
            return sol, found
        Xz, Uz, lz, gz, yz = found
        violation = kkt.violation(g_state, y_state, lam_free, Uz, lz, gz, yz)
        if violation is None:
            return kkt.solution(Xz, Uz, lz, gz, yz), None
        where, rule, fix = violation
        reason = f"{rule} at interval {int(where[0])} after polishing"
        for t in where:
            fix(int(t))
    return sol, f"{reason} (the active set did not settle)"


class _KKT:
    """The KKT system of one problem around one reference solution (see the module docstring)."""

    def __init__(self, problem: LQProblem, sol: WelfareSolution) -> None:
        self.problem, self.sol = problem, sol
        T = self.T = problem.T
        self.A, self.B, self.Q, self.QT, self.R, self.H = (
            block_diagonal(problem, a) for a in ("A", "B", "Q", "QT", "R", "H")
        )
        self.D, self.M = self.A.shape[0], self.B.shape[1]
        self.x0 = stacked_rows(problem, "x0")
        self.qT = stacked_rows(problem, "qT")  # (D,) the linear terminal term
        self.ubar = stacked_rows(problem, "ubar")  # (T, M)
        self.X = np.concatenate(sol.states, axis=1)  # (T+1, D), agents in market order
        self.U = np.concatenate(sol.inputs, axis=1)  # (T, M)
        self.lam = np.maximum(np.asarray(sol.prices, dtype=np.float64), 0.0)
        self.C = np.asarray(problem.supply, dtype=np.float64)
        grid = self.grid = problem.grid
        self.g0 = np.zeros(T) if sol.import_energy is None else np.asarray(sol.import_energy, dtype=np.float64)
        self.y0 = np.zeros(T) if sol.export_energy is None else np.asarray(sol.export_energy, dtype=np.float64)
        self.G = np.zeros(T) if grid is None else grid.import_capacity
        self.E = np.zeros(T) if grid is None else grid.export_capacity
        self.pi = np.full(T, np.inf) if grid is None else np.asarray(grid.import_price, dtype=np.float64)
        self.rho = np.zeros(T) if grid is None else np.asarray(grid.export_price, dtype=np.float64)
        # each interval's own energy scale e_t = max(|C(t)|, Σh(t), g_t, y_t) (floored at 1e-12 of the
        # largest): every tolerance on an interval is relative to it, as in solver.certify
        own = np.maximum.reduce([np.abs(self.C), self.use(self.U), np.abs(self.g0), np.abs(self.y0)])
        self.energy = max(float(np.max(own)), 1e-300)
        self.scale_t = np.maximum(own, 1e-12 * self.energy)
        self.tol = ACTIVE_TOL * self.scale_t
        # an interval is priced by the reference when its price is positive and its balance tight
        ref_slack = self.C + self.g0 - self.y0 - self.use(self.U)
        positive = self.lam > ACTIVE_TOL * max(float(np.max(self.lam)), 1e-300)
        self.priced = positive & (np.abs(ref_slack) <= BIND_TOL * self.scale_t)
        self.P = np.zeros((T, self.D))  # P[t] = p(t+1) of the reference's states
        self.P[T - 1] = self.X[T] @ self.QT.T + self.qT
        for t in range(T - 2, -1, -1):
            self.P[t] = self.X[t + 1] @ self.Q.T + self.P[t + 1] @ self.A

    def use(self, Uv: FloatArray) -> FloatArray:
        """Σ_i h_i(t) per interval."""
        V = Uv + self.ubar
        return np.asarray(np.einsum("tm,tm->t", V @ self.H, V))

    def initial_active_set(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(g_state, y_state, lam_free) as the reference's solution shows them."""
        T, tol = self.T, self.tol
        g_state = np.full(T, AT_ZERO)
        y_state = np.full(T, AT_ZERO)
        if self.grid is not None:
            for flow, limit, state in ((self.g0, self.G, g_state), (self.y0, self.E, y_state)):
                state[flow > tol] = FREE
                state[(limit > 0.0) & (flow >= limit - tol)] = AT_LIMIT
                state[limit <= 0.0] = AT_ZERO
            y_state[(g_state == FREE) & (y_state == FREE)] = AT_ZERO
        lam_free = self.priced & (g_state != FREE) & (y_state != FREE)
        return g_state, y_state, lam_free

    def solve(
        self, g_state: np.ndarray, y_state: np.ndarray, lam_free: np.ndarray
    ) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray] | str:
        """Newton on the KKT equations of this active set from the reference's point: (X, U, λ, g, y) or why not."""
        T, D, M = self.T, self.D, self.M
        A, B, Q, QT, R, H = self.A, self.B, self.Q, self.QT, self.R, self.H
        g_free, y_free = g_state == FREE, y_state == FREE
        binding = lam_free | g_free | y_free
        g_fix = np.where(g_state == AT_LIMIT, np.where(np.isfinite(self.G), self.G, 0.0), 0.0)
        y_fix = np.where(y_state == AT_LIMIT, np.where(np.isfinite(self.E), self.E, 0.0), 0.0)
        lam_fixed = np.where(g_free, self.pi, np.where(y_free, self.rho, 0.0))
        bt, lt, gt, yt = (np.flatnonzero(v) for v in (binding, lam_free, g_free, y_free))
        nb, nl, ng, ny = bt.size, lt.size, gt.size, yt.size
        # unknowns z = [x(1..T) (T·D), u(0..T−1) (T·M), p(1..T) (T·D), λ_free (nl), g_free (ng), y_free (ny)]
        nx, nu = T * D, T * M
        off_u, off_p, off_l = nx, nx + nu, 2 * nx + nu
        off_g, off_y = off_l + nl, off_l + nl + ng
        size = off_y + ny
        I_T = sp.identity(T, format="csr")
        down = sp.diags([np.ones(T - 1)], [-1], shape=(T, T), format="csr")  # row t picks t − 1
        up = sp.diags([np.ones(T - 1)], [1], shape=(T, T), format="csr")  # row t picks t + 1
        last = sp.csr_matrix(([1.0], ([T - 1], [T - 1])), shape=(T, T))
        dyn_x = sp.identity(nx) - sp.kron(down, A)
        dyn_u = -sp.kron(I_T, B)
        cost_x = -(sp.kron(I_T - last, Q) + sp.kron(last, QT))
        cost_p = sp.identity(nx) - sp.kron(up, A.T)
        stat_p = sp.kron(I_T, B.T)
        pos_l = np.full(T, -1)
        pos_l[lt] = np.arange(nl)
        lam0 = np.where(lam_free, np.maximum(self.lam, 0.0), lam_fixed)
        z = np.concatenate([self.X[1:].ravel(), self.U.ravel(), self.P.ravel(), lam0[lt], self.g0[gt], self.y0[yt]])

        def unpack(z: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
            lz = lam_fixed.copy()
            lz[lt] = z[off_l:off_g]
            gz, yz = g_fix.copy(), y_fix.copy()
            gz[gt] = z[off_g:off_y]
            yz[yt] = z[off_y:]
            return z[:nx].reshape(T, D), z[off_u:off_p].reshape(T, M), z[off_p:off_l].reshape(T, D), lz, gz, yz

        def residual(z: FloatArray) -> FloatArray:
            Xz, Uz, Pz, lz, gz, yz = unpack(z)
            r_dyn = Xz - np.vstack([self.x0[None, :], Xz[:-1]]) @ A.T - Uz @ B.T
            r_cost = Pz - Xz @ Q.T - np.vstack([Pz[1:], np.zeros((1, D))]) @ A
            r_cost[T - 1] = Pz[T - 1] - Xz[T - 1] @ QT.T - self.qT
            r_stat = Uz @ R.T + Pz @ B + lz[:, None] * ((Uz + self.ubar) @ H.T)
            r_bal = (self.use(Uz) - self.C - gz + yz)[bt]
            return np.concatenate([r_dyn.ravel(), r_cost.ravel(), r_stat.ravel(), r_bal])

        def jacobian(z: FloatArray) -> sp.csc_matrix:
            _, Uz, _, lz, _, _ = unpack(z)
            HV = (Uz + self.ubar) @ H.T  # (T, M): H (u + ū)
            stat_u = sp.kron(I_T, R) + sp.kron(sp.diags(lz), H)
            rows = (lt[:, None] * M + np.arange(M)[None, :]).ravel()
            cols = np.repeat(np.arange(nl), M)
            stat_l = sp.csr_matrix((HV[lt].ravel(), (rows, cols)), shape=(nu, nl))
            b_rows = np.repeat(np.arange(nb), M)
            b_cols = off_u + (bt[:, None] * M + np.arange(M)[None, :]).ravel()
            b_vals = 2.0 * HV[bt].ravel()
            where = np.searchsorted(bt, gt), np.searchsorted(bt, yt)
            b_rows = np.concatenate([b_rows, where[0], where[1]])
            b_cols = np.concatenate([b_cols, off_g + np.arange(ng), off_y + np.arange(ny)])
            b_vals = np.concatenate([b_vals, -np.ones(ng), np.ones(ny)])
            bal = sp.csr_matrix((b_vals, (b_rows, b_cols)), shape=(nb, size))
            extra = nl + ng + ny
            top = sp.bmat(
                [
                    [dyn_x, dyn_u, sp.csr_matrix((nx, nx)), sp.csr_matrix((nx, extra))],
                    [cost_x, sp.csr_matrix((nx, nu)), cost_p, sp.csr_matrix((nx, extra))],
                    [sp.csr_matrix((nu, nx)), stat_u, stat_p, sp.hstack([stat_l, sp.csr_matrix((nu, ng + ny))])],
                ],
                format="csr",
            )
            return sp.vstack([top, bal], format="csc")

        x_scale = max(1.0, float(np.max(np.abs(self.X))))
        u_scale = max(float(np.max(np.abs(self.U @ R.T))), float(np.max(np.abs(self.P @ B))), 1e-300)
        scales = np.concatenate([np.full(2 * nx, x_scale), np.full(nu, u_scale), self.scale_t[bt]])

        def merit(r: FloatArray) -> float:
            return float(np.linalg.norm(r / scales))

        try:
            r = residual(z)
            for _ in range(MAX_STEPS):
                if float(np.max(np.abs(r) / scales, initial=0.0)) <= POLISH_TOL:
                    break
                step = spla.spsolve(jacobian(z), r)
                if not np.all(np.isfinite(step)):
                    return "the KKT Jacobian of the active set is singular"
                # damped: halve the step until the scaled residual decreases (a full step near the answer)
                alpha, now = 1.0, merit(r)
                while True:
                    trial = z - alpha * step
                    r_trial = residual(trial)
                    if merit(r_trial) < now or alpha < 1e-4:
                        break
                    alpha *= 0.5
                z, r = trial, r_trial
            else:
                if float(np.max(np.abs(r) / scales, initial=0.0)) > 1e3 * POLISH_TOL:
                    return f"Newton did not converge in {MAX_STEPS} steps"
        except (RuntimeError, ValueError, np.linalg.LinAlgError):
            return "the KKT Jacobian of the active set is singular"
        Xz, Uz, _, lz, gz, yz = unpack(z)
        return Xz, Uz, lz, gz, yz

    def violation(
        self,
        g_state: np.ndarray,
        y_state: np.ndarray,
        lam_free: np.ndarray,
        Uz: FloatArray,
        lz: FloatArray,
        gz: FloatArray,
        yz: FloatArray,
    ) -> tuple[np.ndarray, str, Callable[[int], None]] | None:
        """The intervals where the first broken inequality of the KKT conditions fails, and its active-set change."""
        binding = lam_free | (g_state == FREE) | (y_state == FREE)
        slack = self.C + gz - yz - self.use(Uz)
        price_tol = 1e-9 * max(float(np.max(lz)), 1e-300)
        tol = self.tol

        def setter(array: np.ndarray, value: object) -> Callable[[int], None]:
            def fix(t: int) -> None:
                array[t] = value

            return fix

        def unbind(t: int) -> None:
            lam_free[t] = False

        checks: list[tuple[np.ndarray, str, Callable[[int], None]]] = [
            (lz >= -price_tol, "a price is negative", unbind),
            (binding | (slack >= -1e-9 * self.scale_t), "a slack interval is over-used", setter(lam_free, True)),
        ]
        if self.grid is not None:
            G, E, pi, rho = self.G, self.E, self.pi, self.rho
            for flow, limit, state, price, sign, name in (
                (gz, G, g_state, pi, 1.0, "import"),
                (yz, E, y_state, rho, -1.0, "export"),
            ):
                # a flow with a zero limit is at both of its bounds and says nothing about λ_t
                free, zero = state == FREE, (state == AT_ZERO) & (limit > 0.0)
                cap = state == AT_LIMIT
                checks += [
                    (~free | (flow >= -tol), f"the {name} is negative", setter(state, AT_ZERO)),
                    (~free | (flow <= limit + tol), f"the {name} exceeds its limit", setter(state, AT_LIMIT)),
                    (
                        ~zero | (sign * (price - lz) >= -price_tol),
                        f"λ_t is past the {name} price with no {name}",
                        setter(state, FREE),
                    ),
                    (
                        ~cap | (sign * (lz - price) >= -price_tol),
                        f"λ_t is short of the {name} price at its limit",
                        setter(state, FREE),
                    ),
                ]

        for holds, rule, fix in checks:
            if not np.all(holds):
                return np.flatnonzero(~holds), rule, self._and_rebalance(fix, g_state, y_state, lam_free)
        return None

    def _and_rebalance(
        self, fix: Callable[[int], None], g_state: np.ndarray, y_state: np.ndarray, lam_free: np.ndarray
    ) -> Callable[[int], None]:
        """``fix`` followed by the bookkeeping that keeps one unknown per binding interval."""

        def apply(t: int) -> None:
            was_free = g_state[t] == FREE or y_state[t] == FREE
            fix(t)
            if g_state[t] == FREE or y_state[t] == FREE:
                lam_free[t] = False
                if g_state[t] == FREE and y_state[t] == FREE:
                    y_state[t] = AT_ZERO
            elif was_free:  # a flow left the interior: the interval binds with a free price if the reference priced it
                lam_free[t] = bool(self.priced[t])

        return apply

    def solution(
        self, Xz: FloatArray, Uz: FloatArray, lz: FloatArray, gz: FloatArray, yz: FloatArray
    ) -> WelfareSolution:
        """The polished point as a WelfareSolution (deviation variables per agent, like the reference's)."""
        full_X = np.vstack([self.x0[None, :], Xz])
        states, inputs = [], []
        xoff = uoff = 0
        dims = {int(i): (g.d, g.m) for g in self.problem.groups for i in g.index}
        for i in range(self.problem.n):
            d, m = dims[i]
            states.append(full_X[:, xoff : xoff + d])
            inputs.append(Uz[:, uoff : uoff + m])
            xoff += d
            uoff += m
        sol = self.sol
        return replace(
            sol,
            states=states,
            inputs=inputs,
            prices=lz,
            import_energy=None if sol.import_energy is None else gz,
            export_energy=None if sol.export_energy is None else yz,
        )
