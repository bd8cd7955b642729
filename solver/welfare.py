"""The social-welfare problem (eq. ``opt_social_DLD_1``) in cvxpy + Clarabel: the reference path.

By Lemma 5 the trades can be eliminated, and the problem is the convex QCQP

    minimise  Σ_i [ Σ_{t<T} x_iᵀQ_i x_i + u_iᵀR_i u_i + x_i(T)ᵀQ_T,i x_i(T) + 2q_T,iᵀx_i(T) ]
    s.t.      x_i(t+1) = A_i x_i(t) + B_i u_i(t),     x_i(0) given,
              Σ_i ‖L_iᵀ(u_i(t) + ū_i(t))‖² ≤ C(t)      (one second-order cone per t),

in deviation variables (:mod:`solver.lq`), with H_i = L_i L_iᵀ.  λ*_t is the dual value of
the t-th cone constraint (see :mod:`solver.result` for the sign convention).  All agents
are stacked into sparse block-diagonal matrices so the build is vectorised.

With a grid connection (docs/grid.md) the same problem gains the import g_t and export
y_t: the objective adds Σ_t (π_t g_t − ρ_t y_t), the t-th cone becomes
Σ_i ‖L_iᵀ(u_i(t) + ū_i(t))‖² ≤ C(t) + g_t − y_t, and 0 ≤ g_t ≤ G_t, 0 ≤ y_t ≤ E_t (only the
finite limits are written).  λ*_t is still the dual value of the t-th cone; g, y are the
primal values.  This is the path that solves markets with finite grid limits.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, replace

import cvxpy as cp
import numpy as np
import scipy.sparse as sp

from .errors import NumericalError, SolverError
from .interior import BoundMultipliers
from .lq import LQProblem, block_diagonal, stacked_rows
from .model import FloatArray
from .polish import polish as refine
from .riccati import best_response, resource_use


@dataclass(frozen=True, eq=False)
class WelfareSolution:
    """Primal (X_i, U_i per agent, deviation variables; g, y with a grid), prices and Clarabel's report."""

    states: list[FloatArray]
    inputs: list[FloatArray]
    prices: FloatArray
    status: str
    iterations: int
    seconds: float
    setup_seconds: float
    import_energy: FloatArray | None = None  # g_t (None without a grid)
    export_energy: FloatArray | None = None  # y_t (None without a grid)
    #: "accepted" when :func:`solver.polish.polish` refined this solution, else why not (None: not asked)
    polish: str | None = None
    #: a problem with devices: the bound multipliers per group (the constraints' dual values)
    multipliers: list[BoundMultipliers] | None = None


def _scales(problem: LQProblem) -> tuple[float, FloatArray]:
    """The value scale J₀ and the energy scale e_t of each interval, for scaling the problem.

    At λ = 0 each agent runs its unconstrained optimum: J₀ = Σ_i J_i(0) (its cost, 1 if that
    is 0) and D⁰_t = Σ_i h_i(t) its demand.  The t-th balance is divided by
    e_t = max(C(t), D⁰_t) (1 if both are 0) — each interval's constraint is O(1), so the
    solver's tolerances are relative to that interval and not to max_t C(t) — and the
    objective by J₀, so its duals are O(1) where they matter; λ_t = J₀ ν_t / e_t from the
    scaled duals ν_t.
    """
    T = problem.T
    zero = np.zeros(T)
    responses = best_response(problem, zero)
    value = 0.0
    demand = np.zeros(T)
    for g in problem.groups:
        X = np.array([responses[int(i)][0] for i in g.index])
        U = np.array([responses[int(i)][1] for i in g.index])
        demand += resource_use(g, U).sum(axis=0)
        value += float(np.einsum("kti,kij,ktj->", X[:, :T], g.Q, X[:, :T]))
        value += float(np.einsum("kti,kij,ktj->", U, g.R, U))
        value += float(np.einsum("ki,kij,kj->", X[:, T], g.QT, X[:, T]))
        value += 2.0 * float(np.einsum("ki,ki->", g.qT, X[:, T]))
    energy = np.maximum(np.abs(problem.supply), demand)
    energy = np.where(energy > 0.0, energy, 1.0)
    return (value if value > 0.0 else 1.0), energy


def solve_welfare(
    problem: LQProblem,
    *,
    verbose: bool = False,
    time_limit: float | None = None,
    accuracy: float | None = None,
    accept_inaccurate: bool = False,
    scaled: bool = True,
    polish: bool = False,
) -> WelfareSolution:
    """Solve the social-welfare QCQP with Clarabel; raise NumericalError unless optimal.

    ``time_limit`` (seconds) is Clarabel's own limit; hitting it is status ``"time_limit"``.
    ``accuracy`` sets Clarabel's gap and feasibility tolerances (default: its own, 1e-8),
    e.g. for comparing prices with the Newton engine beyond the default's ~1e-5.  ``polish``
    refines Clarabel's answer by Newton on the KKT system of its active set
    (:func:`solver.polish.polish`; prices then agree with the KKT conditions to ~1e-12), keeping
    Clarabel's answer, with the reason in ``polish``, when the refinement is not accepted.
    """
    t0 = time.perf_counter()
    T = problem.T
    A = block_diagonal(problem, "A")
    B = block_diagonal(problem, "B")
    LQ = block_diagonal(problem, "Q", chol=True)
    LQT = block_diagonal(problem, "QT", chol=True)
    LR = block_diagonal(problem, "R", chol=True)
    LH = None if problem.has_devices else block_diagonal(problem, "H", chol=True)  # H ⪰ 0 for devices: below
    D, M = A.shape[0], B.shape[1]
    x0 = stacked_rows(problem, "x0")
    ubar = stacked_rows(problem, "ubar")  # (T, M)
    W = None if LH is None else ubar @ LH  # constant part of Lᵀ(u + ū), row form
    X = cp.Variable((T + 1, D))
    U = cp.Variable((T, M))
    cons = [X[0] == x0, X[1:] == X[:-1] @ A.T + U @ B.T]
    objective = cp.sum_squares(X[:-1] @ LQ) + cp.sum_squares(U @ LR) + cp.sum_squares(X[T] @ LQT)
    qT = stacked_rows(problem, "qT")  # the linear terminal term 2q_Tᵀx(T)
    if np.any(qT):
        objective = objective + 2.0 * (qT @ X[T])
    grid = problem.grid
    g_var = y_var = None
    available: list[cp.Expression] | FloatArray = problem.supply
    if grid is not None:
        g_var = cp.Variable(T, nonneg=True)
        y_var = cp.Variable(T, nonneg=True)
        for var, cap in ((g_var, grid.import_capacity), (y_var, grid.export_capacity)):
            finite = np.flatnonzero(np.isfinite(cap))
            if finite.size:
                cons.append(var[finite] <= cap[finite])
        objective = objective + grid.import_price @ g_var - grid.export_price @ y_var
        available = [problem.supply[t] + g_var[t] - y_var[t] for t in range(T)]
    value_scale, energy = _scales(problem) if scaled else (1.0, np.ones(T))
    bound_cons: dict[str, cp.Constraint] = {}
    if problem.has_devices:
        # h_i(t) = u_eᵀH u_e + 2g(t)ᵀu_e + c(t) with H ⪰ 0 factored as L Lᵀ (docs/devices.md)
        LP = _psd_factors(problem)
        Gs = stacked_rows(problem, "g")  # (T, M)
        c0 = sum((g.c0.sum(axis=0) for g in problem.groups), np.zeros(T))
        use = [cp.sum_squares(U[t] @ LP) + 2.0 * (Gs[t] @ U[t]) + c0[t] for t in range(T)]
        bound_cons = _bound_constraints(problem, X, U)
        cons += list(bound_cons.values())
        if any(g.cost is not None for g in problem.groups):
            cost = stacked_rows(problem, "cost_rows")
            objective = objective + cp.sum(U @ cost)
    else:
        assert LH is not None and W is not None
        use = [cp.sum_squares(U[t] @ LH + W[t]) for t in range(T)]
    balance = [use[t] / energy[t] <= available[t] / energy[t] for t in range(T)]
    prob = cp.Problem(cp.Minimize(objective / value_scale), cons + balance)
    setup = time.perf_counter() - t0
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            opts: dict[str, float] = {} if time_limit is None else {"time_limit": float(time_limit)}
            if accuracy is not None:
                opts.update(tol_gap_abs=accuracy, tol_gap_rel=accuracy, tol_feas=accuracy, tol_ktratio=accuracy)
            prob.solve(solver=cp.CLARABEL, verbose=verbose, **opts)
    except cp.error.SolverError as exc:  # pragma: no cover - depends on Clarabel internals
        raise NumericalError(f"Clarabel failed: {exc}", status="solver_error") from exc
    except Exception as exc:  # pragma: no cover - never leak foreign exceptions
        raise SolverError(f"cvxpy failed: {exc}") from exc
    status = str(prob.status)
    raw = str(getattr(prob.solver_stats, "extra_stats", None) and prob.solver_stats.extra_stats.status)
    if time_limit is not None and ("MaxTime" in raw or time.perf_counter() - t0 > time_limit):
        raise NumericalError(
            f"Clarabel hit its time limit of {time_limit:g} s (status '{status}')", status="time_limit"
        )
    if status != cp.OPTIMAL and not (accept_inaccurate and status == cp.OPTIMAL_INACCURATE):
        raise NumericalError(
            f"the social-welfare problem did not solve to optimality: Clarabel status '{status}'", status=status
        )
    stats = prob.solver_stats
    iters = int(stats.num_iters) if stats is not None and stats.num_iters is not None else -1
    Xv = np.asarray(X.value)
    Uv = np.asarray(U.value)
    lam = np.array([float(np.ravel(c.dual_value)[0]) for c in balance]) * value_scale / energy
    states, inputs = [], []
    xoff = uoff = 0
    for i in range(problem.n):
        g = next(g for g in problem.groups if i in g.index)
        states.append(Xv[:, xoff : xoff + g.d])
        inputs.append(Uv[:, uoff : uoff + g.m])
        xoff += g.d
        uoff += g.m
    multipliers = None
    if problem.has_devices:
        multipliers = _bound_duals(problem, bound_cons, value_scale)
    solution = WelfareSolution(
        multipliers=multipliers,
        states=states,
        inputs=inputs,
        prices=lam,
        status=status,
        iterations=iters,
        seconds=time.perf_counter() - t0,
        setup_seconds=setup,
        import_energy=None if g_var is None else np.asarray(g_var.value, dtype=np.float64),
        export_energy=None if y_var is None else np.asarray(y_var.value, dtype=np.float64),
    )
    if not polish or problem.has_devices:  # the polish models no bounds
        return solution
    polished, why = refine(problem, solution)
    return replace(polished, polish=why or "accepted", seconds=time.perf_counter() - t0)


def _psd_factors(problem: LQProblem) -> sp.csr_matrix:
    """Block-diagonal L with L Lᵀ = H_i per agent for H_i ⪰ 0 (from its eigendecomposition; H = 0 gives L = 0)."""
    mats: list[FloatArray] = [np.zeros((0, 0))] * problem.n
    for g in problem.groups:
        w, V = np.linalg.eigh(0.5 * (g.H + g.H.mT))
        L = V * np.sqrt(np.maximum(w, 0.0))[:, None, :]
        for j, i in enumerate(g.index):
            mats[int(i)] = L[j]
    return sp.block_diag(mats, format="csr")


def _stacked_bounds(problem: LQProblem) -> dict[str, FloatArray]:
    """u_lo, u_hi (T, M) and x_lo, x_hi (T, D) stacked over the agents in market order, ±inf where none."""
    out: dict[str, list[FloatArray]] = {key: [np.zeros(0)] * problem.n for key in ("u_lo", "u_hi", "x_lo", "x_hi")}
    T = problem.T
    for g in problem.groups:
        for key in out:
            arr = getattr(g, key)
            size = g.m if key[0] == "u" else g.d
            if arr is None:
                arr = np.full((g.k, T, size), -np.inf if key.endswith("lo") else np.inf)
            for j, i in enumerate(g.index):
                out[key][int(i)] = arr[j]
    return {key: np.concatenate(parts, axis=1) for key, parts in out.items()}


def _bound_constraints(problem: LQProblem, X: cp.Variable, U: cp.Variable) -> dict[str, cp.Constraint]:
    """The written bounds: u_lo ≤ U ≤ u_hi (U = u_lo where they coincide) and x_lo ≤ X(1..T) ≤ x_hi."""
    b = _stacked_bounds(problem)
    cons: dict[str, cp.Constraint] = {}
    fixed = (
        np.isfinite(b["u_lo"])
        & np.isfinite(b["u_hi"])
        & (b["u_hi"] - b["u_lo"] <= 1e-12 * np.maximum(1.0, np.abs(b["u_lo"])))
    )
    if np.any(fixed):
        cons["u_fixed"] = U[fixed] == b["u_lo"][fixed]
    for key, expr in (("u_lo", U), ("u_hi", U), ("x_lo", X[1:]), ("x_hi", X[1:])):
        mask = np.isfinite(b[key]) & ~fixed if key[0] == "u" else np.isfinite(b[key])
        if np.any(mask):
            cons[key] = expr[mask] >= b[key][mask] if key.endswith("lo") else expr[mask] <= b[key][mask]
    return cons


def _bound_duals(problem: LQProblem, cons: dict[str, cp.Constraint], value_scale: float) -> list[BoundMultipliers]:
    """The bound constraints' dual values per group (k, T, ·), in the unscaled objective's units."""
    b = _stacked_bounds(problem)
    fixed = (
        np.isfinite(b["u_lo"])
        & np.isfinite(b["u_hi"])
        & (b["u_hi"] - b["u_lo"] <= 1e-12 * np.maximum(1.0, np.abs(b["u_lo"])))
    )
    full: dict[str, FloatArray] = {}
    for key in ("u_lo", "u_hi", "x_lo", "x_hi"):
        arr = np.zeros(b[key].shape)
        if key in cons:
            mask = np.isfinite(b[key]) & ~fixed if key[0] == "u" else np.isfinite(b[key])
            arr[mask] = np.asarray(cons[key].dual_value, dtype=np.float64).reshape(-1) * value_scale
        full[key] = arr
    offsets: dict[str, list[int]] = {"u": [0], "x": [0]}
    sizes: list[tuple[int, int]] = [(0, 0)] * problem.n
    for g in problem.groups:
        for i in g.index:
            sizes[int(i)] = (g.m, g.d)
    for m, d in sizes:
        offsets["u"].append(offsets["u"][-1] + m)
        offsets["x"].append(offsets["x"][-1] + d)
    out = []
    for g in problem.groups:
        parts = {}
        for key, arr in full.items():
            o = offsets[key[0]]
            parts[key] = np.array([arr[:, o[int(i)] : o[int(i) + 1]] for i in g.index])
        out.append(BoundMultipliers(**parts))
    return out
