"""The interior-point engine's Newton system, solved by structure (:mod:`solver.interior`).

Per group of agents (:class:`Block`): the iterate's inputs kept strictly inside their bounds and
states that follow the dynamics exactly, the bound slacks and multipliers, and the residuals of
the dynamics, the bounds and stationarity.  A step is one LQ problem per agent in Δu, Δx with
the barrier's time-varying weights, factored by a backward Riccati recursion (:func:`factor`,
:func:`solve`); the agents couple only through the balance, whose T×T Schur complement in Δλ
(:func:`schur`) is summed over the groups; :class:`Exchange` is the grid's part of it.
Everything is vectorised over the agents of a group.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .kernels import compiled_kernels, kernel_array
from .lq import Group, LQProblem
from .model import FloatArray

__all__ = [
    "Block",
    "Exchange",
    "Factor",
    "block",
    "bound_residuals",
    "dynamics_residual",
    "factor",
    "gradients",
    "jacobian",
    "max_step",
    "pairs",
    "resource",
    "schur",
    "solve",
    "stationarity",
]


@dataclass(eq=False)
class Block:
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


def block(grp: Group, T: int) -> Block:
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
    return Block(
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


def dynamics_residual(b: Block) -> FloatArray:
    """A x(t) + B u(t) − x(t+1) for t < T, (k, T, d): zero but for rounding once a full step is taken."""
    g = b.grp
    return np.asarray(np.einsum("kij,ktj->kti", g.A, b.X[:, :-1]) + np.einsum("kim,ktm->kti", g.B, b.U) - b.X[:, 1:])


def bound_residuals(b: Block) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """u − u_lo − s, u_hi − u − s, x − x_lo − s, x_hi − x − s on the bounded entries (0 elsewhere)."""
    xs = b.X[:, 1:]
    return (
        np.where(b.m_ulo > 0, b.U - b.ulo - b.s_ulo, 0.0),
        np.where(b.m_uhi > 0, b.uhi - b.U - b.s_uhi, 0.0),
        np.where(b.m_xlo > 0, xs - b.xlo - b.s_xlo, 0.0),
        np.where(b.m_xhi > 0, b.xhi - xs - b.s_xhi, 0.0),
    )


def jacobian(b: Block) -> FloatArray:
    """J(t) = ∂h/∂u(t) = 2(H u(t) + g(t)) per agent, zero on fixed inputs: (k, T, m)."""
    return np.asarray(2.0 * (b.U @ b.grp.H.mT + b.grp.g) * b.free)


def resource(b: Block) -> FloatArray:
    """h_i(t) = uᵀHu + 2gᵀu + c(t), (k, T)."""
    g = b.grp
    return np.asarray(np.einsum("kti,kti->kt", b.U @ g.H.mT + 2.0 * g.g, b.U) + g.c0)


@dataclass(eq=False)
class Factor:
    """One group's Riccati factor of the step's LQ (the weights W_u(t), W_x(t) of :func:`factor`)."""

    Si: FloatArray  # (k, T, m, m) S_t⁻¹ (m × m per agent and interval, m ≤ a few)
    K: FloatArray  # (k, T, m, d)
    L: FloatArray  # (k, T, m, d) = BᵀP_{t+1}A
    P: FloatArray  # (k, T, d, d) P_{t+1}, the value's Hessian after interval t
    Bf: FloatArray  # (k, T, d, m) B with the fixed inputs' columns zeroed
    #: the compiled kernels' copies, agents last (:mod:`solver._compiled_interior`): A, Bf, Si, K, L, P
    soa: tuple[FloatArray, ...] | None = None


def factor(b: Block, lam: FloatArray) -> Factor:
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
    return Factor(Si=Si, K=K, L=L, P=Ps, Bf=Bf)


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


def _factor_compiled(A: FloatArray, Bf: FloatArray, Wu: FloatArray, Wx: FloatArray) -> Factor | None:
    """:func:`factor`'s recursion by :func:`solver._compiled_interior.factor` (None where a stage's Cholesky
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
    return Factor(
        Si=np.moveaxis(Si, -1, 0),
        K=np.moveaxis(K, -1, 0),
        L=np.moveaxis(L, -1, 0),
        P=np.moveaxis(P, -1, 0),
        Bf=Bf,
        soa=(A_s, Bf_s, Si, K, L, P),
    )


def solve(
    b: Block, f: Factor, rho_u: FloatArray, rho_x: FloatArray, c: FloatArray | None = None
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


def schur(b: Block, f: Factor, J: FloatArray) -> FloatArray:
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
    du, _ = solve(b, f, rho_u, rho_x)  # (k, T_t, T_τ, m)
    return np.asarray(-np.einsum("ktm,ktsm->ts", J, du))


def _adjoint(b: Block) -> FloatArray:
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


def stationarity(b: Block, lam: FloatArray, gu: FloatArray, J: FloatArray) -> tuple[FloatArray, float]:
    """∂L/∂u(t) = 2Ru + r + λ_t J(t) − z_lo + z_hi + Bᵀμ_{t+1} on the free inputs (k, T, m), and the
    largest of its terms on them (its scale: at a bound every term but the multiplier's may vanish);
    ``gu`` = 2Ru + r and ``J`` of :func:`gradients` and :func:`jacobian`."""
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
class Exchange:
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
    def start(cls, problem: LQProblem, energy: float) -> Exchange:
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


def pairs(blocks: list[Block]) -> list[tuple[FloatArray, FloatArray, FloatArray]]:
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


def max_step(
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


def gradients(b: Block) -> tuple[FloatArray, FloatArray]:
    """∂f/∂u(t) = 2R u(t) + r (k, T, m) and ∂f/∂x(t+1) = 2Q x(t+1), at T 2(Q_T x(T) + q_T) (k, T, d)."""
    g = b.grp
    gx = 2.0 * (b.X[:, 1:] @ g.Q.mT)
    gx[:, -1] = 2.0 * (np.einsum("kij,kj->ki", g.QT, b.X[:, -1]) + g.qT)
    gu = 2.0 * (b.U @ g.R.mT)
    if g.cost is not None:
        gu = gu + g.cost[:, None, :]
    return gu, gx
