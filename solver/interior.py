"""The interior-point engine: the welfare problem with bounds (devices), Riccati steps per agent.

The problem (docs/devices.md, deviation variables of :mod:`solver.lq`) is

    minimise  Σ_i [ Σ_{t<T} x_iᵀQ_i x_i + u_iᵀR_i u_i + x_i(T)ᵀQ_T,i x_i(T) + 2q_T,iᵀx_i(T) ] + Σ_t (π_t g_t − ρ_t y_t)
    s.t.      x_i(t+1) = A_i x_i(t) + B_i u_i(t),   x_i(0) given,
              u_lo ≤ u_i(t) ≤ u_hi,   x_lo ≤ x_i(t+1) ≤ x_hi,
              Σ_i h_i(t) ≤ C(t) + g_t − y_t   (λ_t ≥ 0),   0 ≤ g_t ≤ G_t,  0 ≤ y_t ≤ E_t,

with h_i(t) = u_iᵀH_i u_i + 2 g_i(t)ᵀu_i + c_i(t), H_i ⪰ 0, R_i ≻ 0: a convex QCQP whose
balance multipliers λ*_t are the competitive prices (Proposition 1 carries over: the
Lagrangian still separates per agent at fixed λ, each agent's problem being its own with
its bounds).  A component with u_lo = u_hi (an EV away from its charger) is fixed there.

The method is a primal-dual interior point (Mehrotra's predictor-corrector) on the whole
problem.  Each Newton system is solved by structure, never stacked: the inputs are kept
strictly inside their bounds and the states follow the dynamics exactly, so the step of
every agent is one LQ problem in its Δu, Δx with time-varying weights 2Q + D_x(t) and
2R + 2λ_t H + D_u(t) (D the barrier's z/s), solved by a backward Riccati recursion;
the coupling through the balance is the T×T Schur complement S = Σ_i J_i M_i in Δλ (J_i(t)
= 2(H u_i(t) + g_i(t))ᵀ, M_i the agent's response to a unit Δλ_τ, one multi-right-hand-side
Riccati pass per group), SPD, factored by Cholesky.  Every sweep is vectorised over the
agents of a group.  The iteration stops when the balance and bound residuals are below
:data:`IPM_TOL` of their scales and the mean complementarity below it relative to the
objective; the result carries each agent's bound multipliers for the certificate
(:func:`solver.certificate.certify_devices`).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np
import scipy.linalg as sla

from .errors import NumericalError
from .kernels import compiled_kernels, kernel_array
from .lq import Group, LQProblem
from .model import FloatArray

#: stopping tolerance: balance, bound and stationarity residuals relative to their scales,
#: complementarity relative to the objective's scale
IPM_TOL = 1e-10
#: fraction of the way to the boundary a step may go
STEP_FRACTION = 0.995
MAX_ITERATIONS = 200
#: iterates with a residual at most KEEP_BELOW are kept; one DIVERGED_FACTOR times worse than the best
#: kept ends the iteration there, at the best, for the certificate to judge
KEEP_BELOW = 1e-5
DIVERGED_FACTOR = 1e3
#: where rounding keeps the residual above IPM_TOL: stop once it is below FLOOR_TOL and has not halved
#: for FLOOR_ITERATIONS iterations (``status`` "rounding_floor"; the certificate is the judge)
FLOOR_TOL = 1e-8
FLOOR_ITERATIONS = 5
#: a multiplier this many times the price scale, while the constraints stay unmet, means none can be
INFEASIBLE_GROWTH = 1e12


@dataclass(frozen=True, eq=False)
class BoundMultipliers:
    """One group's bound multipliers (k agents), ≥ 0, zero where a bound is absent or fixed:
    ``u_lo``/``u_hi`` (k, T, m) of u_lo ≤ u(t) ≤ u_hi, ``x_lo``/``x_hi`` (k, T, d) of
    x_lo ≤ x(t+1) ≤ x_hi, in currency per unit of input (state)."""

    u_lo: FloatArray
    u_hi: FloatArray
    x_lo: FloatArray
    x_hi: FloatArray


@dataclass(frozen=True, eq=False)
class InteriorSolution:
    """λ*, the schedules stacked per group (deviation variables), bound multipliers, grid flows, report."""

    prices: FloatArray
    states: list[FloatArray]  # per group (k, T+1, d)
    inputs: list[FloatArray]  # per group (k, T, m)
    multipliers: list[BoundMultipliers]
    import_energy: FloatArray | None
    export_energy: FloatArray | None
    status: str
    iterations: int
    residual: float
    seconds: float


@dataclass(eq=False)
class _Block:
    """One group's data and iterate: fixed inputs, finite-bound masks, slacks and multipliers."""

    grp: Group
    U: FloatArray
    X: FloatArray
    free: FloatArray  # (k, T, m) 1 where the input is not fixed
    m_ulo: FloatArray
    m_uhi: FloatArray
    m_xlo: FloatArray
    m_xhi: FloatArray
    ulo: FloatArray
    uhi: FloatArray
    xlo: FloatArray
    xhi: FloatArray
    z_ulo: FloatArray
    z_uhi: FloatArray
    s_ulo: FloatArray
    s_uhi: FloatArray
    s_xlo: FloatArray
    s_xhi: FloatArray
    z_xlo: FloatArray
    z_xhi: FloatArray


def _rollout(grp: Group, U: FloatArray) -> FloatArray:
    """x(t), t = 0..T, from x(0) and the inputs (k, T, m): x(t+1) = A x(t) + B u(t)."""
    k, T = U.shape[0], U.shape[1]
    X = np.empty((k, T + 1, grp.d))
    X[:, 0] = grp.x0
    BU = np.einsum("kim,ktm->kti", grp.B, U)
    for t in range(T):
        X[:, t + 1] = np.einsum("kij,kj->ki", grp.A, X[:, t]) + BU[:, t]
    return X


def _interior_start(lo: FloatArray, hi: FloatArray) -> FloatArray:
    """A point strictly inside [lo, hi] near 0 (lo < hi; either side may be infinite)."""
    width = hi - lo
    margin = np.where(np.isfinite(width), 0.25 * width, 1.0)
    margin = np.minimum(margin, np.maximum(1.0, 0.1 * np.maximum(np.abs(np.where(np.isfinite(lo), lo, 0.0)), 1.0)))
    u = np.clip(0.0, np.where(np.isfinite(lo), lo + margin, -np.inf), np.where(np.isfinite(hi), hi - margin, np.inf))
    return np.asarray(np.where(np.isfinite(width) & (width <= 0.0), lo, u))


def _block(grp: Group, T: int) -> _Block:
    ulo, uhi, xlo, xhi, fixed = grp.bound_arrays()
    free = (~fixed).astype(np.float64)
    m_ulo = (np.isfinite(ulo) & ~fixed).astype(np.float64)
    m_uhi = (np.isfinite(uhi) & ~fixed).astype(np.float64)
    U = _interior_start(ulo, uhi)
    U = np.where(fixed, ulo, U)
    X = _rollout(grp, U)
    if not np.all(np.isfinite(X)) or float(np.max(np.abs(X))) > 1e6 * (1.0 + float(np.max(np.abs(grp.x0)))):
        # unstable dynamics run away in open loop: start from x(0) held, the dynamics' residual the
        # first steps remove (the states are variables, the dynamics constraints of the Newton system)
        X = np.repeat(grp.x0[:, None, :], T + 1, axis=1)
    m_xlo = np.isfinite(xlo).astype(np.float64)
    m_xhi = np.isfinite(xhi).astype(np.float64)
    xs = X[:, 1:]
    s_xlo = np.where(m_xlo > 0, np.maximum(np.where(m_xlo > 0, xs - xlo, 1.0), 1.0), 1.0)
    s_xhi = np.where(m_xhi > 0, np.maximum(np.where(m_xhi > 0, xhi - xs, 1.0), 1.0), 1.0)
    return _Block(
        grp=grp,
        U=U,
        X=X,
        free=free,
        m_ulo=m_ulo,
        m_uhi=m_uhi,
        m_xlo=m_xlo,
        m_xhi=m_xhi,
        ulo=np.where(m_ulo > 0, ulo, 0.0),
        uhi=np.where(m_uhi > 0, uhi, 0.0),
        xlo=np.where(m_xlo > 0, xlo, 0.0),
        xhi=np.where(m_xhi > 0, xhi, 0.0),
        z_ulo=m_ulo.copy(),
        z_uhi=m_uhi.copy(),
        s_ulo=np.where(m_ulo > 0, U - np.where(m_ulo > 0, ulo, 0.0), 1.0),
        s_uhi=np.where(m_uhi > 0, np.where(m_uhi > 0, uhi, 0.0) - U, 1.0),
        s_xlo=s_xlo,
        s_xhi=s_xhi,
        z_xlo=m_xlo.copy(),
        z_xhi=m_xhi.copy(),
    )


def _dynamics_residual(b: _Block) -> FloatArray:
    """A x(t) + B u(t) − x(t+1) for t < T, (k, T, d): zero but for rounding once a full step is taken."""
    g = b.grp
    return np.asarray(np.einsum("kij,ktj->kti", g.A, b.X[:, :-1]) + np.einsum("kim,ktm->kti", g.B, b.U) - b.X[:, 1:])


def _bound_residuals(b: _Block) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """u − u_lo − s, u_hi − u − s, x − x_lo − s, x_hi − x − s on the bounded entries (0 elsewhere)."""
    xs = b.X[:, 1:]
    return (
        np.where(b.m_ulo > 0, b.U - b.ulo - b.s_ulo, 0.0),
        np.where(b.m_uhi > 0, b.uhi - b.U - b.s_uhi, 0.0),
        np.where(b.m_xlo > 0, xs - b.xlo - b.s_xlo, 0.0),
        np.where(b.m_xhi > 0, b.xhi - xs - b.s_xhi, 0.0),
    )


def _jacobian(b: _Block) -> FloatArray:
    """J(t) = ∂h/∂u(t) = 2(H u(t) + g(t)) per agent, zero on fixed inputs: (k, T, m)."""
    return np.asarray(2.0 * (b.U @ b.grp.H.mT + b.grp.g) * b.free)


def _resource(b: _Block) -> FloatArray:
    """h_i(t) = uᵀHu + 2gᵀu + c(t), (k, T)."""
    g = b.grp
    return np.asarray(np.einsum("kti,kti->kt", b.U @ g.H.mT + 2.0 * g.g, b.U) + g.c0)


@dataclass(eq=False)
class _Factor:
    """One group's Riccati factor of the step's LQ (the weights W_u(t), W_x(t) of :func:`_factor`)."""

    Si: FloatArray  # (k, T, m, m) S_t⁻¹ (m × m per agent and interval, m ≤ a few)
    K: FloatArray  # (k, T, m, d)
    L: FloatArray  # (k, T, m, d) = BᵀP_{t+1}A
    P: FloatArray  # (k, T, d, d) P_{t+1}, the value's Hessian after interval t
    Bf: FloatArray  # (k, T, d, m) B with the fixed inputs' columns zeroed
    #: the compiled kernels' copies, agents last (:mod:`solver._compiled_interior`): A, Bf, Si, K, L, P
    soa: tuple[FloatArray, ...] | None = None


def _factor(b: _Block, lam: FloatArray) -> _Factor:
    """The backward Riccati recursion of the step's LQ: P_T = W_x(T), S_t = W_u(t) + BᵀP_{t+1}B,
    K_t = S_t⁻¹BᵀP_{t+1}A, P_t = W_x(t) + AᵀP_{t+1}A − K_tᵀS_tK_t."""
    g = b.grp
    k, d, m = g.k, g.d, g.m
    T = lam.shape[0]
    Du = b.m_ulo * b.z_ulo / b.s_ulo + b.m_uhi * b.z_uhi / b.s_uhi  # (k, T, m)
    Dx = b.m_xlo * b.z_xlo / b.s_xlo + b.m_xhi * b.z_xhi / b.s_xhi  # (k, T, d)
    eye_m = np.eye(m)
    Wu = 2.0 * (g.R[:, None] + lam[None, :, None, None] * g.H[:, None]) + Du[..., None] * eye_m
    # a fixed input: its row and column are the identity's, so its step is exactly 0
    F = b.free
    Wu = Wu * F[..., :, None] * F[..., None, :] + (1.0 - F)[..., None] * eye_m
    Wx = np.empty((k, T, d, d))
    Wx[:] = 2.0 * g.Q[:, None]
    Wx[:, T - 1] = 2.0 * g.QT
    Wx = Wx + Dx[..., None] * np.eye(d)
    Bf = g.B[:, None] * F[:, :, None, :]  # (k, T, d, m)
    if compiled_kernels():
        compiled = _factor_compiled(g.A, Bf, Wu, Wx)
        if compiled is not None:
            return compiled
        # a Cholesky pivot lost to rounding (barrier weights of 1e14 next to effort weights of 1e-3):
        # the numpy recursion's LU solves take the step
    Si = np.empty((k, T, m, m))
    K = np.empty((k, T, m, d))
    L = np.empty((k, T, m, d))
    Ps = np.empty((k, T, d, d))
    P = Wx[:, T - 1]
    A = g.A
    At = A.mT
    for t in range(T - 1, -1, -1):
        Bt = Bf[:, t]
        Ps[:, t] = P
        BtP = Bt.mT @ P
        St = Wu[:, t] + BtP @ Bt
        St = 0.5 * (St + St.mT)
        Lt = BtP @ A
        sol = _solve_guarded(St, np.concatenate([Lt, np.broadcast_to(np.eye(m), (k, m, m))], axis=2))
        Kt = sol[:, :, :d]
        Si[:, t], K[:, t], L[:, t] = sol[:, :, d:], Kt, Lt
        if t > 0:
            Pn = Wx[:, t - 1] + At @ P @ A - Lt.mT @ Kt
            P = 0.5 * (Pn + Pn.mT)
    return _Factor(Si=Si, K=K, L=L, P=Ps, Bf=Bf)


#: the relative ridge a block the LU cannot solve gets (of its largest diagonal entry)
RIDGE = 1e-13


def _solve_guarded(S: FloatArray, rhs: FloatArray) -> FloatArray:
    """S⁻¹ rhs for a stack of symmetric positive semi-definite blocks S (k, m, m).  Late in the
    iteration barrier weights of 10¹⁴ next to effort weights of 10⁻³ can leave a block singular
    to rounding (a battery charging and discharging at their bounds at once): that block is then
    solved with a ridge of :data:`RIDGE` times its largest diagonal entry, which moves the step by
    a relative 10⁻¹³, and the certificate still judges the answer."""
    try:
        return np.asarray(np.linalg.solve(S, rhs))
    except np.linalg.LinAlgError:
        scale = np.max(np.abs(np.diagonal(S, axis1=-2, axis2=-1)), axis=-1)
        ridge = RIDGE * np.maximum(scale, np.finfo(float).tiny)
        return np.asarray(np.linalg.solve(S + ridge[:, None, None] * np.eye(S.shape[-1]), rhs))


def _agents_last(x: FloatArray) -> FloatArray:
    """(k, …) → (…, k), contiguous: the compiled kernels' layout."""
    return np.ascontiguousarray(np.moveaxis(x, 0, -1))


def _agents_first(x: FloatArray) -> FloatArray:
    return np.ascontiguousarray(np.moveaxis(x, -1, 0))


def _factor_compiled(A: FloatArray, Bf: FloatArray, Wu: FloatArray, Wx: FloatArray) -> _Factor | None:
    """:func:`_factor`'s recursion by :func:`solver._compiled_interior.factor` (None where a stage's Cholesky
    factor does not exist in floating point)."""
    from . import _compiled_interior as kernels

    k, T, d, m = Bf.shape
    A_s, Bf_s = _agents_last(A), _agents_last(Bf)
    Si = np.empty((T, m, m, k))
    K = np.empty((T, m, d, k))
    L = np.empty((T, m, d, k))
    P = np.empty((T, d, d, k))
    if not kernels.factor(A_s, Bf_s, _agents_last(Wu), _agents_last(Wx), Si, K, L, P):
        return None
    # the agents-first fields are views: the kernels read the copies in ``soa``
    return _Factor(
        Si=np.moveaxis(Si, -1, 0),
        K=np.moveaxis(K, -1, 0),
        L=np.moveaxis(L, -1, 0),
        P=np.moveaxis(P, -1, 0),
        Bf=Bf,
        soa=(A_s, Bf_s, Si, K, L, P),
    )


def _solve(
    b: _Block, f: _Factor, rho_u: FloatArray, rho_x: FloatArray, c: FloatArray | None = None
) -> tuple[FloatArray, FloatArray]:
    """The step's LQ: minimise Σ ½ΔuᵀW_uΔu + ρ_uᵀΔu + ½ΔxᵀW_xΔx + ρ_xᵀΔx, Δx(t+1) = AΔx + BΔu + c(t), Δx(0) = 0.

    ``rho_u`` (k, T, [r,] m), ``rho_x`` (k, T, [r,] d) for x(1..T), with an optional axis of r
    right-hand sides; ``c`` (k, T, d) the dynamics' residual A x + B u − x(t+1) the step removes
    (one right-hand side only); returns (Δu, Δx(1..T)) of the same shapes.
    """
    g = b.grp
    T = rho_u.shape[1]
    multi = rho_u.ndim == 4
    if f.soa is not None and not multi:
        from . import _compiled_interior as kernels

        A_s, Bf_s, Si, K, L, P = f.soa
        du = np.empty((T, g.m, g.k))
        dx = np.empty((T, g.d, g.k))
        cc = _agents_last(c) if c is not None else np.zeros((T, g.d, g.k))
        kernels.solve(A_s, Bf_s, Si, K, L, P, _agents_last(rho_u), _agents_last(rho_x), cc, c is not None, du, dx)
        return _agents_first(du), _agents_first(dx)
    A = g.A
    p = rho_x[:, T - 1]
    kap = np.empty_like(rho_u)
    spec_mv = "kij,krj->kri" if multi else "kij,kj->ki"
    spec_tv = "kji,krj->kri" if multi else "kji,kj->ki"
    for t in range(T - 1, -1, -1):
        if c is not None:  # the value after t at x(t+1) = A x + B u + c: its gradient moves by P_{t+1} c
            p = p + np.einsum("kij,kj->ki", f.P[:, t], c[:, t])
        r = rho_u[:, t] + np.einsum(spec_tv, f.Bf[:, t], p)
        kap[:, t] = np.einsum(spec_mv, f.Si[:, t], r)
        if t > 0:
            p = rho_x[:, t - 1] + np.einsum(spec_tv, A, p) - np.einsum(spec_tv, f.L[:, t], kap[:, t])
    du = np.empty_like(rho_u)
    dx = np.empty_like(rho_x)
    x = np.zeros_like(rho_x[:, 0])
    for t in range(T):
        du[:, t] = -np.einsum(spec_mv, f.K[:, t], x) - kap[:, t]
        x = np.einsum(spec_mv, A, x) + np.einsum(spec_mv, f.Bf[:, t], du[:, t])
        if c is not None:
            x = x + c[:, t]
        dx[:, t] = x
    return du, dx


def _schur(b: _Block, f: _Factor, J: FloatArray) -> FloatArray:
    """Σ over the group's agents of −J_i(t)·Δu_i^{(τ)}(t), the response to a unit Δλ_τ: (T, T)."""
    k, T, m = J.shape
    if f.soa is not None:
        from . import _compiled_interior as kernels

        A_s, Bf_s, Si, K, L, _ = f.soa
        out = np.empty((T, T))
        kernels.schur(A_s, Bf_s, Si, K, L, _agents_last(J), out)
        return out
    rho_u = np.zeros((k, T, T, m))
    idx = np.arange(T)
    rho_u[:, idx, idx] = J  # right-hand side τ has J(τ) at t = τ
    rho_x = np.zeros((k, T, T, b.grp.d))
    du, _ = _solve(b, f, rho_u, rho_x)  # (k, T_t, T_τ, m)
    return np.asarray(-np.einsum("ktm,ktsm->ts", J, du))


def _adjoint(b: _Block) -> FloatArray:
    """μ_{t+1}, t < T: μ_T = 2(Q_T x(T) + q_T) − z_xlo + z_xhi at T, μ_t = 2Q x(t) − z_xlo + z_xhi + Aᵀμ_{t+1}."""
    g = b.grp
    T = b.U.shape[1]
    zx = b.z_xhi * b.m_xhi - b.z_xlo * b.m_xlo  # (k, T, d) for x(1..T)
    mus = np.empty((g.k, T, g.d))
    mu = 2.0 * (np.einsum("kij,kj->ki", g.QT, b.X[:, T]) + g.qT) + zx[:, T - 1]
    if compiled_kernels():  # the certificate's compiled adjoint, with the sources 2Q x(t) + ξ(t)
        from . import _compiled_certificate as kernels

        sources = np.zeros((g.k, T, g.d))
        sources[:, 1:] = 2.0 * (b.X[:, 1:T] @ g.Q.mT) + zx[:, : T - 1]
        kernels.adjoint(kernel_array(g.A), sources, kernel_array(mu), mus)
        return mus
    for t in range(T - 1, -1, -1):
        mus[:, t] = mu
        if t > 0:
            mu = 2.0 * np.einsum("kij,kj->ki", g.Q, b.X[:, t]) + zx[:, t - 1] + np.einsum("kji,kj->ki", g.A, mu)
    return mus


def _stationarity(b: _Block, lam: FloatArray, gu: FloatArray, J: FloatArray) -> tuple[FloatArray, float]:
    """∂L/∂u(t) = 2Ru + r + λ_t J(t) − z_lo + z_hi + Bᵀμ_{t+1} on the free inputs (k, T, m), and the
    largest of its terms on them (its scale: at a bound every term but the multiplier's may vanish);
    ``gu`` = 2Ru + r and ``J`` of :func:`_gradients` and :func:`_jacobian`."""
    g = b.grp
    terms = (
        gu,
        lam[None, :, None] * J,
        _adjoint(b) @ g.B,
        b.z_uhi * b.m_uhi - b.z_ulo * b.m_ulo,
    )
    grad = (terms[0] + terms[1] + terms[2] + terms[3]) * b.free
    scale = max(float(np.max(np.abs(term * b.free))) for term in terms)
    return np.asarray(grad), scale


@dataclass(eq=False)
class _Exchange:
    """The grid's import g and export y with their bounds' slacks and multipliers (a zero limit fixes a flow at 0)."""

    pi: FloatArray
    rho: FloatArray
    on_g: FloatArray  # 1 where G_t > 0 (g_t is a variable)
    on_y: FloatArray
    cap_g: FloatArray  # 1 where 0 < G_t < ∞ (g_t ≤ G_t is written)
    cap_y: FloatArray
    G: FloatArray  # G_t where finite, else 0
    E: FloatArray
    g: FloatArray
    y: FloatArray
    s_g: FloatArray  # G − g − s_g = 0
    s_y: FloatArray
    z_g0: FloatArray
    z_gG: FloatArray
    z_y0: FloatArray
    z_yE: FloatArray

    @classmethod
    def start(cls, problem: LQProblem, energy: float) -> _Exchange:
        grid = problem.grid
        assert grid is not None
        G, E = grid.import_capacity, grid.export_capacity
        on_g, on_y = (G > 0).astype(np.float64), (E > 0).astype(np.float64)
        cap_g, cap_y = on_g * np.isfinite(G), on_y * np.isfinite(E)
        Gf, Ef = np.where(cap_g > 0, G, 0.0), np.where(cap_y > 0, E, 0.0)
        g = on_g * np.where(cap_g > 0, 0.5 * Gf, energy)
        y = on_y * np.where(cap_y > 0, 0.5 * Ef, energy)
        return cls(
            pi=grid.import_price,
            rho=grid.export_price,
            on_g=on_g,
            on_y=on_y,
            cap_g=cap_g,
            cap_y=cap_y,
            G=Gf,
            E=Ef,
            g=g,
            y=y,
            s_g=np.where(cap_g > 0, Gf - g, 1.0),
            s_y=np.where(cap_y > 0, Ef - y, 1.0),
            z_g0=on_g.copy(),
            z_gG=cap_g.copy(),
            z_y0=on_y.copy(),
            z_yE=cap_y.copy(),
        )

    def pairs(self) -> list[tuple[FloatArray, FloatArray, FloatArray]]:
        """(s, z, mask) of g ≥ 0, G − g ≥ 0, y ≥ 0, E − y ≥ 0."""
        return [
            (np.where(self.on_g > 0, self.g, 1.0), self.z_g0, self.on_g),
            (self.s_g, self.z_gG, self.cap_g),
            (np.where(self.on_y > 0, self.y, 1.0), self.z_y0, self.on_y),
            (self.s_y, self.z_yE, self.cap_y),
        ]

    def residuals(self, lam: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
        """∂L/∂g = π − λ − z_g0 + z_gG, ∂L/∂y = −ρ + λ − z_y0 + z_yE and G − g − s_g, E − y − s_y."""
        return (
            self.on_g * (self.pi - lam - self.z_g0 + self.z_gG),
            self.on_y * (-self.rho + lam - self.z_y0 + self.z_yE),
            self.cap_g * (self.G - self.g - self.s_g),
            self.cap_y * (self.E - self.y - self.s_y),
        )

    def weights(self) -> tuple[FloatArray, FloatArray]:
        """D_g = z_g0/g + z_gG/s_g and D_y, the barrier's curvature in g and y (1 where fixed)."""
        (s0, z0, m0), (s1, z1, m1), (s2, z2, m2), (s3, z3, m3) = self.pairs()
        Dg = m0 * z0 / s0 + m1 * z1 / s1
        Dy = m2 * z2 / s2 + m3 * z3 / s3
        return np.where(self.on_g > 0, Dg, 1.0), np.where(self.on_y > 0, Dy, 1.0)

    def shifts(self, lam: FloatArray, targets: list[FloatArray]) -> tuple[FloatArray, FloatArray]:
        """e_g, e_y with Δg = (Δλ + e_g)/D_g and Δy = (−Δλ + e_y)/D_y (docs/devices.md)."""
        t0, t1, t2, t3 = targets
        (s0, _, m0), (s1, z1, m1), (s2, _, m2), (s3, z3, m3) = self.pairs()
        _, _, r_g, r_y = self.residuals(lam)
        e_g = self.on_g * (-self.pi + lam + m0 * t0 / s0 - m1 * t1 / s1 + m1 * z1 / s1 * r_g)
        e_y = self.on_y * (self.rho - lam + m2 * t2 / s2 - m3 * t3 / s3 + m3 * z3 / s3 * r_y)
        return e_g, e_y


def _pairs(blocks: list[_Block]) -> list[tuple[FloatArray, FloatArray, FloatArray]]:
    """(s, z, mask) of every block's u − u_lo, u_hi − u, x − x_lo, x_hi − x ≥ 0, block by block."""
    out: list[tuple[FloatArray, FloatArray, FloatArray]] = []
    for b in blocks:
        out += [
            (b.s_ulo, b.z_ulo, b.m_ulo),
            (b.s_uhi, b.z_uhi, b.m_uhi),
            (b.s_xlo, b.z_xlo, b.m_xlo),
            (b.s_xhi, b.z_xhi, b.m_xhi),
        ]
    return out


def _max_step(
    pairs: list[tuple[FloatArray, FloatArray, FloatArray]], steps: list[tuple[FloatArray, FloatArray]]
) -> tuple[float, float]:
    """The largest α_p, α_d ≤ 1 keeping every slack s + α_pΔs and multiplier z + α_dΔz ≥ 0."""
    alphas = [1.0, 1.0]
    for (s, z, mk), (ds, dz) in zip(pairs, steps, strict=True):
        for j, (v, dv) in enumerate(((s, ds), (z, dz))):
            neg = (mk > 0) & (dv < 0)
            if np.any(neg):
                alphas[j] = min(alphas[j], float(np.min(-v[neg] / dv[neg])))
    return alphas[0], alphas[1]


def _gradients(b: _Block) -> tuple[FloatArray, FloatArray]:
    """∂f/∂u(t) = 2R u(t) + r (k, T, m) and ∂f/∂x(t+1) = 2Q x(t+1), at T 2(Q_T x(T) + q_T) (k, T, d)."""
    g = b.grp
    gx = 2.0 * (b.X[:, 1:] @ g.Q.mT)
    gx[:, -1] = 2.0 * (np.einsum("kij,kj->ki", g.QT, b.X[:, -1]) + g.qT)
    gu = 2.0 * (b.U @ g.R.mT)
    if g.cost is not None:
        gu = gu + g.cost[:, None, :]
    return gu, gx


@dataclass(eq=False)
class _Point:
    """The iterate's residuals: the balance r_b, each block's bound residuals, gradients and Jacobians,
    the complementarity pairs and their mean μ, and the stopping measures."""

    r_b: FloatArray
    r_bnd: list[tuple[FloatArray, FloatArray, FloatArray, FloatArray]]
    r_dyn: list[FloatArray]  # per block A x(t) + B u(t) − x(t+1), (k, T, d)
    grads: list[tuple[FloatArray, FloatArray]]
    Js: list[FloatArray]
    pairs: list[tuple[FloatArray, FloatArray, FloatArray]]
    count: float
    mu: float
    primal: float
    residual: float


@dataclass(eq=False)
class _State:
    """The iterate: the blocks (inputs, states, bound slacks and multipliers), λ, the balance slack, the grid."""

    problem: LQProblem
    blocks: list[_Block]
    ex: _Exchange | None
    lam: FloatArray
    sb: FloatArray
    escale: float

    @classmethod
    def start(cls, problem: LQProblem) -> _State:
        T = problem.T
        blocks = [_block(g, T) for g in problem.groups]
        C = problem.supply
        h = sum((_resource(b).sum(axis=0) for b in blocks), np.zeros(T))
        escale = max(float(np.max(np.abs(C))), float(np.max(np.abs(h))), 1e-12)
        ex = _Exchange.start(problem, escale) if problem.grid is not None else None
        lam = np.full(T, max(float(np.mean(np.abs(ex.pi))), 1e-3)) if ex is not None else np.ones(T)
        return cls(problem=problem, blocks=blocks, ex=ex, lam=lam, sb=np.maximum(C - h, 0.1 * escale), escale=escale)

    def measure(self) -> _Point:
        """The residuals at this iterate, each relative to its own scale (stationarity to its largest
        term, the balance to the energy scale, the bounds to the inputs' and states' scale, the mean
        complementarity to the objective's value)."""
        T, lam, ex, blocks = self.problem.T, self.lam, self.ex, self.blocks
        C = self.problem.supply
        h = sum((_resource(b).sum(axis=0) for b in blocks), np.zeros(T))
        flows = np.zeros(T) if ex is None else ex.on_g * ex.g - ex.on_y * ex.y
        r_b = h - C - flows + self.sb
        pairs = _pairs(blocks) + [(self.sb, lam, np.ones(T))] + ([] if ex is None else ex.pairs())
        count = sum(float(np.sum(mk)) for _, _, mk in pairs)
        mu = sum(float(np.sum(s * z * mk)) for s, z, mk in pairs) / count
        r_bnd = [_bound_residuals(b) for b in blocks]
        r_dyn = [_dynamics_residual(b) for b in blocks]
        grads = [_gradients(b) for b in blocks]
        Js = [_jacobian(b) for b in blocks]
        measured = [_stationarity(b, lam, gu, J) for b, (gu, _), J in zip(blocks, grads, Js, strict=True)]
        gscale = max(scale for _, scale in measured)
        stat = max(float(np.max(np.abs(grad))) for grad, _ in measured) / max(gscale, 1e-300)
        vscale = max([1.0] + [max(float(np.max(np.abs(b.X))), float(np.max(np.abs(b.U)))) for b in blocks])
        bound_res = max(max(float(np.max(np.abs(r))) for r in rs) for rs in r_bnd) / vscale
        bound_res = max(bound_res, max(float(np.max(np.abs(r))) for r in r_dyn) / vscale)
        primal = max(float(np.max(np.abs(r_b))) / self.escale, bound_res)
        grid_res = 0.0
        if ex is not None:
            rg, ry, rgc, ryc = ex.residuals(lam)
            pscale = max(float(np.max(np.abs(ex.pi))), float(np.max(np.abs(lam))), 1e-300)
            grid_res = max(float(np.max(np.abs(rg))), float(np.max(np.abs(ry)))) / pscale
            primal = max(primal, max(float(np.max(np.abs(rgc))), float(np.max(np.abs(ryc)))) / self.escale)
        value = sum(
            float(np.einsum("kti,ktj,kij->", b.U, b.U, b.grp.R))
            + float(np.einsum("kti,ktj,kij->", b.X[:, 1:], b.X[:, 1:], b.grp.Q))
            for b in blocks
        ) + float(np.sum(np.abs(lam * C)))
        residual = max(stat, primal, grid_res, mu * count / max(value, 1e-300))
        return _Point(
            r_b=r_b,
            r_bnd=r_bnd,
            r_dyn=r_dyn,
            grads=grads,
            Js=Js,
            pairs=pairs,
            count=count,
            mu=mu,
            primal=primal,
            residual=residual,
        )

    def kept(self) -> _State:
        """A copy of this iterate that later steps leave as it is (they rebind every array but the states)."""
        blocks = [replace(b, X=b.X.copy()) for b in self.blocks]
        return replace(self, blocks=blocks, ex=None if self.ex is None else replace(self.ex))

    def advance(self, step: _Step, ap: float, ad: float) -> None:
        """Move the primal variables (inputs, states, slacks, g, y) by α_p times their step and the
        multipliers (bound multipliers, λ) by α_d times theirs."""
        for j, (b, (du, dx)) in enumerate(zip(self.blocks, step.primal, strict=True)):
            b.U = b.U + ap * du * b.free
            b.X[:, 1:] = b.X[:, 1:] + ap * dx  # not a new rollout: open loop, rounding grows with A^t
            (d_sul, d_zul), (d_suh, d_zuh), (d_sxl, d_zxl), (d_sxh, d_zxh) = step.pairs[4 * j : 4 * j + 4]
            b.s_ulo, b.z_ulo = b.s_ulo + ap * d_sul, b.z_ulo + ad * d_zul
            b.s_uhi, b.z_uhi = b.s_uhi + ap * d_suh, b.z_uhi + ad * d_zuh
            b.s_xlo, b.z_xlo = b.s_xlo + ap * d_sxl, b.z_xlo + ad * d_zxl
            b.s_xhi, b.z_xhi = b.s_xhi + ap * d_sxh, b.z_xhi + ad * d_zxh
        nb = 4 * len(self.blocks)
        self.sb = self.sb + ap * step.pairs[nb][0]
        self.lam = self.lam + ad * step.dlam
        ex = self.ex
        if ex is not None:
            (dg, dz0), (dsg, dzG), (dy, dy0), (dsy, dzE) = step.pairs[nb + 1 :]
            ex.g, ex.z_g0 = ex.g + ap * dg, ex.z_g0 + ad * dz0
            ex.s_g, ex.z_gG = ex.s_g + ap * dsg, ex.z_gG + ad * dzG
            ex.y, ex.z_y0 = ex.y + ap * dy, ex.z_y0 + ad * dy0
            ex.s_y, ex.z_yE = ex.s_y + ap * dsy, ex.z_yE + ad * dzE


@dataclass(eq=False)
class _Step:
    """A Newton step: (Δu, Δx) per block, (Δs, Δz) per complementarity pair (order of :class:`_Point`), Δλ."""

    primal: list[tuple[FloatArray, FloatArray]]
    pairs: list[tuple[FloatArray, FloatArray]]
    dlam: FloatArray


class _Newton:
    """The Newton system at an iterate, factored once: each block's Riccati factor and the Cholesky
    factor of the Schur complement S + diag(s_b/λ + 1/D_g + 1/D_y) in Δλ (docs/devices.md)."""

    def __init__(self, state: _State, point: _Point) -> None:
        self.state, self.point = state, point
        T = state.problem.T
        self.factors = [_factor(b, state.lam) for b in state.blocks]
        Sm = sum(
            (_schur(b, f, J) for b, f, J in zip(state.blocks, self.factors, point.Js, strict=True)), np.zeros((T, T))
        )
        diag = state.sb / state.lam
        self.Dg = self.Dy = np.ones(T)
        if state.ex is not None:
            self.Dg, self.Dy = state.ex.weights()
            diag = diag + state.ex.on_g / self.Dg + state.ex.on_y / self.Dy
        try:
            # equilibrated: where λ_t → 0 the diagonal s_b/λ_t grows without bound, and the factor of the
            # unscaled matrix would lose the binding intervals' digits to it
            M = 0.5 * (Sm + Sm.T) + np.diag(diag)
            if not np.all(np.diag(M) > 0.0):  # rounding has taken a diagonal entry: not positive definite
                raise np.linalg.LinAlgError("a diagonal entry is not positive")
            self.scale = 1.0 / np.sqrt(np.diag(M))
            self.chol = sla.cho_factor(M * self.scale[:, None] * self.scale[None, :], lower=True)
        except (np.linalg.LinAlgError, ValueError):
            raise NumericalError(
                "the interior point's Schur complement is not positive definite", status="singular_hessian"
            ) from None

    def direction(self, targets: list[FloatArray]) -> _Step:
        """The step for complementarity targets s∘z = t per pair (0: the affine step)."""
        st, pt = self.state, self.point
        lam, sb, ex = st.lam, st.sb, st.ex
        T = st.problem.T
        nb = 4 * len(st.blocks)
        rhs = pt.r_b + (targets[nb] - lam * sb) / lam
        e_g = e_y = np.zeros(T)
        if ex is not None:
            e_g, e_y = ex.shifts(lam, targets[nb + 1 :])
            rhs = rhs - ex.on_g * e_g / self.Dg + ex.on_y * e_y / self.Dy
        linear = []
        for j, (b, f, J) in enumerate(zip(st.blocks, self.factors, pt.Js, strict=True)):
            tul, tuh, txl, txh = targets[4 * j : 4 * j + 4]
            rul, ruh, rxl, rxh = pt.r_bnd[j]
            gu, gx = pt.grads[j]
            Dul, Duh = b.m_ulo * b.z_ulo / b.s_ulo, b.m_uhi * b.z_uhi / b.s_uhi
            Dxl, Dxh = b.m_xlo * b.z_xlo / b.s_xlo, b.m_xhi * b.z_xhi / b.s_xhi
            rho_u = gu + lam[None, :, None] * J
            rho_u = rho_u - b.m_ulo * tul / b.s_ulo + Dul * rul + b.m_uhi * tuh / b.s_uhi - Duh * ruh
            rho_u = rho_u * b.free
            rho_x = gx - b.m_xlo * txl / b.s_xlo + Dxl * rxl + b.m_xhi * txh / b.s_xhi - Dxh * rxh
            du0, _ = _solve(b, f, rho_u, rho_x, pt.r_dyn[j])
            linear.append((rho_u, rho_x))
            rhs = rhs + np.einsum("ktm,ktm->t", J, du0)
        dlam = self.scale * sla.cho_solve(self.chol, self.scale * rhs)
        primal = []
        pairs: list[tuple[FloatArray, FloatArray]] = []
        dJ = np.zeros(T)
        for j, (b, f, J, (rho_u, rho_x)) in enumerate(zip(st.blocks, self.factors, pt.Js, linear, strict=True)):
            du, dx = _solve(b, f, rho_u + dlam[None, :, None] * J, rho_x, pt.r_dyn[j])
            primal.append((du, dx))
            dJ += np.einsum("ktm,ktm->t", J, du)
            rul, ruh, rxl, rxh = pt.r_bnd[j]
            moves = (du + rul, -du + ruh, dx + rxl, -dx + rxh)
            for (s, z, mk), ds, tgt in zip(pt.pairs[4 * j : 4 * j + 4], moves, targets[4 * j : 4 * j + 4], strict=True):
                ds = ds * mk
                pairs.append((ds, mk * (tgt / s - z - z / s * ds)))
        dg = dy = np.zeros(T)
        if ex is not None:
            dg = ex.on_g * (dlam + e_g) / self.Dg
            dy = ex.on_y * (-dlam + e_y) / self.Dy
        dsb = -pt.r_b - dJ + (0.0 if ex is None else ex.on_g * dg - ex.on_y * dy)
        pairs.append((dsb, dlam))
        if ex is not None:
            _, _, rgc, ryc = ex.residuals(lam)
            moves_g = (dg, -dg + rgc, dy, -dy + ryc)
            for (s, z, mk), ds, tgt in zip(pt.pairs[nb + 1 :], moves_g, targets[nb + 1 :], strict=True):
                ds = ds * mk
                pairs.append((ds, mk * (tgt / s - z - z / s * ds)))
        return _Step(primal=primal, pairs=pairs, dlam=dlam)


def solve_interior(problem: LQProblem, *, time_limit: float | None = None) -> InteriorSolution:
    """λ* and the schedules of a market with bounds (docs/devices.md), by the interior-point method above.

    Raises :class:`NumericalError` with status ``"infeasible"`` when the iterates show no
    schedule meets the bounds and the balance (a state bound no input reaches, or demand that
    supply and import cannot meet), ``"iteration_limit"`` or ``"time_limit"`` otherwise.
    """
    t0 = time.perf_counter()
    state = _State.start(problem)
    scale_z = max(1.0, 0.0 if state.ex is None else float(np.max(np.abs(state.ex.pi))))
    status = "iteration_limit"
    point = state.measure()
    iterations = 0
    best, stalled = math.inf, 0
    kept: tuple[_State, _Point] | None = None
    unbounded = False  # the multipliers' growth that shows infeasibility (not a mere iteration limit)
    while iterations < MAX_ITERATIONS:
        if point.residual <= IPM_TOL:
            status = "optimal"
            break
        if kept is not None and point.residual > DIVERGED_FACTOR * kept[1].residual:
            # the steps lost the digits they had (barrier weights far above the effort weights at a
            # degenerate corner, e.g. a battery at a bound charging and discharging nothing): the
            # best iterate is the answer, judged by the certificate as a rounding-floor stop is
            state, point = kept
            status = "rounding_floor"
            break
        if point.residual <= KEEP_BELOW and (kept is None or point.residual < kept[1].residual):
            kept = (state.kept(), point)
        # the rounding floor: within FLOOR_TOL and no longer halving — the certificate judges the answer
        stalled = 0 if point.residual < 0.5 * best else stalled + 1
        best = min(best, point.residual)
        if point.residual <= FLOOR_TOL and stalled >= FLOOR_ITERATIONS:
            status = "rounding_floor"
            break
        if point.primal > 1e-6 and max(float(np.max(z * mk)) for _, z, mk in point.pairs) > INFEASIBLE_GROWTH * scale_z:
            unbounded = True
            break  # multipliers without bound while the constraints stay unmet: no point meets them
        if time_limit is not None and time.perf_counter() - t0 > time_limit:
            raise NumericalError(
                f"the interior-point engine hit its time limit of {time_limit:g} s", status="time_limit"
            )
        iterations += 1
        newton = _Newton(state, point)
        # Mehrotra: the affine step (targets 0), then the centred and corrected one
        affine = newton.direction([np.zeros_like(s) for s, _, _ in point.pairs])
        ap_aff = ad_aff = min(_max_step(point.pairs, affine.pairs))
        mu_aff = (
            sum(
                float(np.sum(mk * (s + ap_aff * ds) * (z + ad_aff * dz)))
                for (s, z, mk), (ds, dz) in zip(point.pairs, affine.pairs, strict=True)
            )
            / point.count
        )
        sigma = min(1.0, (mu_aff / point.mu) ** 3)
        targets = [
            mk * (sigma * point.mu - ds * dz) for (_, _, mk), (ds, dz) in zip(point.pairs, affine.pairs, strict=True)
        ]
        step = newton.direction(targets)
        # one step length for all: λ enters the Hessian (2λ_t H), and separate primal and dual lengths
        # were measured to stall on the device markets of the tests
        alpha = min(1.0, STEP_FRACTION * min(_max_step(point.pairs, step.pairs)))
        state.advance(step, alpha, alpha)
        if not (all(np.all(np.isfinite(b.U)) for b in state.blocks) and np.all(np.isfinite(state.lam))):
            raise NumericalError("the interior-point iterates are not finite (overflow)", status="non_finite")
        point = state.measure()
    if status not in ("optimal", "rounding_floor"):
        if unbounded:
            raise NumericalError(
                "no schedule meets the bounds and the balance together: the interior point stopped after "
                f"{iterations} iterations with a constraint residual of {point.primal:.3g} of its scale (a state "
                "bound no input can reach, or demand that supply and import cannot meet)",
                status="infeasible",
            )
        raise NumericalError(
            f"the interior-point engine stopped after {iterations} iterations at residual {point.residual:.3g}",
            status="iteration_limit",
        )
    ex = state.ex
    mults = [
        BoundMultipliers(u_lo=b.z_ulo * b.m_ulo, u_hi=b.z_uhi * b.m_uhi, x_lo=b.z_xlo * b.m_xlo, x_hi=b.z_xhi * b.m_xhi)
        for b in state.blocks
    ]
    return InteriorSolution(
        prices=np.maximum(state.lam, 0.0),
        states=[b.X for b in state.blocks],
        inputs=[b.U for b in state.blocks],
        multipliers=mults,
        import_energy=None if ex is None else ex.on_g * ex.g,
        export_energy=None if ex is None else ex.on_y * ex.y,
        status=status,
        iterations=iterations,
        residual=point.residual,
        seconds=time.perf_counter() - t0,
    )


def warm_interior_kernels() -> bool:
    """Compile (or load from numba's persistent cache) the interior engine's kernels now; True if in use."""
    if not compiled_kernels():
        return False
    from . import _compiled_interior

    _compiled_interior.warm()
    return True


__all__ = ["IPM_TOL", "BoundMultipliers", "InteriorSolution", "solve_interior", "warm_interior_kernels"]
