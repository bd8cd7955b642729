"""``certify(market, prices)``: is a price vector a competitive equilibrium?  A verdict that can fail.

The check is of the prices, not of the engine that produced them.  Given any λ (length T),
each agent's own optimum at λ is recomputed from scratch (Definition 1 (i)) by this
module's own backward Riccati recursion — another algebraic form than the engine's
(explicit Cholesky factors of S_t, the Joseph form of the update, :func:`_respond_group`),
vectorised over agents with the agents on the last axis — giving the demand
D_t = Σ_i h_i(u_i^BR(t)).  With a grid connection the import
g_t and export y_t are those the prices imply (:func:`solver.lq.grid_flows`:
g_t = G_t above π_t, 0 below, the deficit left (clipped to [0, G_t]) at π_t; y_t likewise at
ρ_t), so the available supply is S_t = C(t) + g_t − y_t (S_t = C(t) without a grid).  Then,
at every interval t and relative to that interval's own scale

    s_t = max(C(t), D_t, g_t, y_t)           (never max_t C(t): a tiny C(t) is its own scale)

the certificate computes (Proposition 1, Lemma 5, Proposition 2):

* ``primal``          (D_t − S_t)⁺ / s_t — the balance Σ_i h_i(t) ≤ C(t) + g_t − y_t;
* ``complementarity`` min((S_t − D_t)⁺, E_t) / s_t — the complementarity of Proposition 2 in
  the units of the balance: unused supply is allowed only where the price is zero in effect,
  i.e. where setting λ_t to 0 would move the demand D_t by at most the tolerance.  E_t is that
  move, computed exactly: on Z = {t : λ_t > 0, (S_t − D_t)⁺ > tol · s_t} (the intervals whose
  verdict depends on it) every price is lowered to 0 at once, λ⁰ = λ with λ⁰_Z = 0, the best
  responses are recomputed at λ⁰ (one more batched evaluation, linear in the agents) and
  E_t = max(|D_t(λ⁰) − D_t(λ)|, λ_t |∂D_t/∂λ_t|); off Z, E_t = λ_t |∂D_t/∂λ_t| (its first-order
  estimate, |∂D_t/∂λ_t| = 2 Σ_i M_i,tt the diagonal of the dual Hessian, recomputed here).  The
  first-order estimate alone is not enough: far above the clearing price D_t → 0 and
  λ_t |∂D_t/∂λ_t| ≈ 2 D_t → 0 while the unused supply is ~100 %, so λ*·10⁴ would pass.  Lowering
  all of Z together cannot hide a forged price behind another interval's: the dual function is
  concave, so Σ_{t∈Z} λ_t (D_t(λ⁰) − D_t(λ)) = ∫₀¹ λ_Zᵀ M(λ − sλ_Z) λ_Z ds ≥ 0 (M ⪰ 0 the dual
  Hessian), and it vanishes only where M λ_Z = 0 along the way, i.e. where the prices on Z
  move no one's demand anywhere.  This is relative to the interval and free of the unit of
  money: a market whose prices are all 1e-7 is checked like one whose prices are 1 (no absolute
  floor), and a rounding-level price on a slack interval is not mistaken for a positive one.
  Where no demand responds at all (∂D_t/∂λ_t = 0, e.g. every agent at rest) the price counts
  as positive from τ = :data:`PRICE_TOL` of the largest |λ_s| on;
* ``sign``            min(1, λ_t⁻ |∂D_t/∂λ_t| / s_t) (the same first-order effect; λ_t⁻/(τ max|λ|)
  where nothing responds) — λ ≥ 0;
* ``price_bound``     with unlimited import (G_t = ∞) (λ_t − π_t)⁺ / max(|π_t|, |λ_t|), with
  unlimited export (E_t = ∞) (ρ_t − λ_t)⁺ / max(|ρ_t|, |λ_t|) — the box of the dual.

λ_t is "at" π_t (or ρ_t) within τ · max(|π_t|, |ρ_t|, max_s λ_s).  ``certified`` holds when
every residual at every interval is at most ``tol`` (default :data:`CERT_TOL`) and λ is
finite.  The tolerance comes from the engine's stopping rule: the Newton engine stops when
its projected-gradient residual is at most KKT_TOL = 1e-10 of its energy scale
(:mod:`solver.engine`), so its prices certify with residuals of order 1e-10 (reported in
``max_residual``); the certificate accepts up to CERT_TOL = 1e5 · KKT_TOL = 1e-5, which
admits the reference engine (:mod:`solver.welfare`: Clarabel's interior-point duals are
accurate to about 1e-6 relative, measured on the test battery) and the rounding difference
between two Riccati codes on ill-conditioned agents, and nothing coarser.  A forged λ — zero
on a binding market, scaled, or moved at one interval — moves the demand by O(1) of its
own interval's scale and is refused.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from numpy.typing import ArrayLike

from .device_certificate import certify_devices
from .engine import warm_engine_kernels
from .errors import InvalidMarketError, NumericalError
from .interior import BoundMultipliers, warm_interior_kernels
from .kernels import compiled_kernels, einsum, kernel_array, lane_padding, soa
from .lq import Group, LQProblem, build, grid_flows, pad_groups
from .model import FloatArray, Market
from .result import CERT_TOL, PRICE_TOL, RULES, Certificate
from .riccati import lqr_gain

# ----------------------------------------------------------------------------------------
# the best response, structure-of-arrays: every array has the group's agents on its last,
# contiguous axis ((d, d, k), (m, k), ...), so each product below is one einsum whose inner
# loop runs over agents.  Deliberately another algebraic form than the engine's
# (:mod:`solver.engine`): explicit Cholesky factors of S_t instead of inverses, the Joseph
# form of the Riccati update, and the linear term written for arbitrary gains.


def _mm(X: FloatArray, Y: FloatArray) -> FloatArray:
    """XY per agent: (a, b, k) · (b, c, k) → (a, c, k)."""
    return np.asarray(einsum("ijk,jlk->ilk", X, Y))


def _tm(X: FloatArray, Y: FloatArray) -> FloatArray:
    """XᵀY per agent: (b, a, k) · (b, c, k) → (a, c, k)."""
    return np.asarray(einsum("jik,jlk->ilk", X, Y))


def _mv(X: FloatArray, v: FloatArray) -> FloatArray:
    """Xv per agent: (a, b, k) · (b, k) → (a, k)."""
    return np.asarray(einsum("ijk,jk->ik", X, v))


def _tv(X: FloatArray, v: FloatArray) -> FloatArray:
    """Xᵀv per agent: (b, a, k) · (b, k) → (a, k)."""
    return np.asarray(einsum("jik,jk->ik", X, v))


def _not_positive_definite() -> NumericalError:
    """The error of a pivot ≤ 0 (or not a number) in the Cholesky factorisation of some S_t."""
    return NumericalError(
        "the certificate's stage Hessian S_t = R + λ_t H + BᵀP_{t+1}B is not positive definite in double precision",
        status="not_positive_definite",
    )


def _cholesky(S: FloatArray) -> FloatArray:
    """The lower Cholesky factor L (S = LLᵀ) of every agent's S (m, m, k), column by column.

    Raises :class:`NumericalError` when a pivot is not positive (S not positive definite in
    double precision: S_t = R + λ_t H + BᵀP_{t+1}B with R ≻ 0 and P_{t+1} ⪰ 0 always is).
    """
    m = S.shape[0]
    L = np.zeros_like(S)
    for j in range(m):
        pivot = S[j, j] - einsum("ik,ik->k", L[j, :j], L[j, :j])
        if not np.all(pivot > 0.0):
            raise _not_positive_definite()
        L[j, j] = np.sqrt(pivot)
        for i in range(j + 1, m):
            L[i, j] = (S[i, j] - einsum("ik,ik->k", L[i, :j], L[j, :j])) / L[j, j]
    return L


def _lower_solve(L: FloatArray, Y: FloatArray) -> FloatArray:
    """Z with LZ = Y by forward substitution, per agent: L (m, m, k), Y (m, ..., k)."""
    Z = np.empty_like(Y)
    for i in range(L.shape[0]):
        acc = Y[i].copy()
        for j in range(i):
            acc -= L[i, j] * Z[j]
        Z[i] = acc / L[i, i]
    return Z


def _upper_solve(L: FloatArray, Z: FloatArray) -> FloatArray:
    """X with LᵀX = Z by back substitution, per agent: L (m, m, k), Z (m, ..., k)."""
    m = L.shape[0]
    X = np.empty_like(Z)
    for i in range(m - 1, -1, -1):
        acc = Z[i].copy()
        for j in range(i + 1, m):
            acc -= L[j, i] * X[j]
        X[i] = acc / L[i, i]
    return X


def _respond_group(
    grp: Group, lam: FloatArray, sensitivity: bool = True
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """One group's best responses at λ ≥ 0: states (T+1, d, k), inputs (T, m, k), D_t and ∂D_t/∂λ_t sums
    (the sums of ∂D_t/∂λ_t are zeros unless ``sensitivity``).

    By the compiled kernel (:mod:`solver._compiled_certificate`) when
    :func:`solver.kernels.compiled_kernels` is true, else by :func:`_respond_group_numpy`, the
    reference: the same recursion either way.
    """
    if compiled_kernels():
        return _respond_group_compiled(grp, lam, sensitivity)
    return _respond_group_numpy(grp, lam, sensitivity)


#: the compiled kernel takes a group's agents this many at a time, so that one time step's
#: arrays (some 130 rows of agents) stay in the L2 cache (measured, (d, m) = (3, 2), N = 96:
#: 300 agents 4.5 ms in one call, 3.9 ms in chunks of 128; 1000 agents 16.1 ms → 13.3 ms;
#: chunks of 64 or 256 in between)
CHUNK = 128


def _with_lanes(M: FloatArray, eye: bool = False) -> FloatArray:
    """A structure-of-arrays stack (..., k) extended by :func:`solver.kernels.lane_padding` zero
    agents (identities if ``eye``), as the engine pads its compiled blocks: with A = B = Q = Q_T =
    H = 0 and R = I their response and D_t terms are exactly 0, and the compiled loops over the
    agents run at full vector width."""
    extra = lane_padding(M.shape[-1])
    if extra == 0:
        return M
    tail = np.zeros((*M.shape[:-1], extra))
    if eye:
        for i in range(M.shape[0]):
            tail[i, i] = 1.0
    return np.concatenate([M, tail], axis=-1)


def _respond_group_compiled(
    grp: Group, lam: FloatArray, sensitivity: bool = True
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """:func:`_respond_group_numpy` by :func:`solver._compiled_certificate.respond` (same layout, same
    algebra), :data:`CHUNK` agents at a time."""
    from . import _compiled_certificate as kernels

    T = lam.shape[0]
    k, d, m = grp.k, grp.d, grp.m
    lam64 = kernel_array(lam)
    linear = grp.has_linear
    X = np.empty((T + 1, d, k))
    U = np.empty((T, m, k))
    demand = np.zeros(T)
    sens = np.zeros(T)
    for j0 in range(0, k, CHUNK):
        j = slice(j0, min(k, j0 + CHUNK))
        A, B, Q, H, QT, qT, x0 = (_with_lanes(soa(M[j])) for M in (grp.A, grp.B, grp.Q, grp.H, grp.QT, grp.qT, grp.x0))
        R = _with_lanes(soa(grp.R[j]), eye=True)
        g = _with_lanes(kernel_array(np.transpose(grp.g[j], (1, 2, 0))))  # (T, m, kc)
        ubar = _with_lanes(kernel_array(np.transpose(grp.ubar[j], (1, 2, 0))))
        kc = j.stop - j.start
        Xc = np.empty((T + 1, d, A.shape[-1]))
        Uc = np.empty((T, m, A.shape[-1]))
        dc = np.zeros(T)
        sc = np.zeros(T)
        if not kernels.respond(A, B, Q, R, H, QT, qT, x0, g, ubar, lam64, linear, sensitivity, Xc, Uc, dc, sc):
            raise _not_positive_definite()
        X[:, :, j] = Xc[:, :, :kc]
        U[:, :, j] = Uc[:, :, :kc]
        demand += dc
        sens += sc
    return X, U, demand, sens


def warm_kernels() -> bool:
    """Compile (or load from numba's persistent cache) the compiled kernels now, the engine's
    (:func:`solver.engine.warm_engine_kernels`), the certificate's (:mod:`solver._compiled_certificate`)
    and the interior engine's (:mod:`solver._compiled_interior`); True if in use.

    Called when a worker starts, so that no request pays for the compilation.
    """
    if not warm_engine_kernels():
        return False
    warm_certificate_kernels()
    warm_interior_kernels()
    return True


def warm_certificate_kernels() -> bool:
    """Compile (or load from numba's persistent cache) the certificate's compiled kernel now; True if in use."""
    if not compiled_kernels():
        return False
    from . import _compiled_certificate

    _compiled_certificate.warm()
    return True


def _respond_group_numpy(
    grp: Group, lam: FloatArray, sensitivity: bool = True
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """One group's best responses at λ ≥ 0: states (T+1, d, k), inputs (T, m, k), D_t and ∂D_t/∂λ_t sums
    (the latter zeros unless ``sensitivity``).

    Backward (t = T−1, …, 0), with R_λ = R + λ_t H, from P_T = Q_T, p_T = q_T:

        S_t = R_λ + BᵀP_{t+1}B = L_t L_tᵀ                    (Cholesky, explicit)
        [K_t, k_t] = −L_t⁻ᵀ L_t⁻¹ [BᵀP_{t+1}A, Bᵀp_{t+1} + λ_t g(t)]
        A_cl = A + BK_t
        P_t = Q + K_tᵀR_λ K_t + A_clᵀP_{t+1}A_cl             (Joseph form: PSD for any K_t)
        p_t = A_clᵀ(p_{t+1} + P_{t+1}B k_t) + K_tᵀ(R_λ k_t + λ_t g(t)).

    Forward from x(0): u(t) = K_t x(t) + k_t, x(t+1) = Ax(t) + Bu(t), w_t = H(u(t) + ū(t)),
    h(t) = (u(t) + ū(t))ᵀw_t, and with c_t = K_tᵀw_t, G_t = L_t⁻¹Bᵀ, N_0 = 0:

        ∂h(t)/∂λ_t = −2 (c_tᵀN_t c_t + ‖L_t⁻¹w_t‖²),   N_{t+1} = A_cl N_t A_clᵀ + G_tᵀG_t

    (the diagonal of the dual Hessian, module docstring of :mod:`solver.engine`).
    """
    T = lam.shape[0]
    k, d, m = grp.k, grp.d, grp.m
    A, B, Q, R, H = (soa(M) for M in (grp.A, grp.B, grp.Q, grp.R, grp.H))
    g = np.ascontiguousarray(np.transpose(grp.g, (1, 2, 0)))  # (T, m, k)
    ubar = np.ascontiguousarray(np.transpose(grp.ubar, (1, 2, 0)))
    linear = grp.has_linear
    Ks = np.empty((T, m, d, k))
    kffs = np.empty((T, m, k))
    Ls = np.empty((T, m, m, k))
    P = soa(grp.QT)
    p = soa(grp.qT)
    for t in range(T - 1, -1, -1):
        Rl = R + lam[t] * H
        PB = _mm(P, B)
        S = Rl + _tm(B, PB)
        L = _cholesky(0.5 * (S + S.transpose(1, 0, 2)))
        rhs = np.empty((m, d + 1, k))
        rhs[:, :d] = _tm(PB, A)  # BᵀPA
        lin = _tv(B, p)
        glam = lam[t] * g[t] if linear else None
        if glam is not None:
            lin += glam
        rhs[:, d] = lin
        sol = _upper_solve(L, _lower_solve(L, rhs))
        K = -sol[:, :d]
        kff = -sol[:, d]
        Acl = A + _mm(B, K)
        RK = _mm(Rl, K)
        Pn = Q + _tm(K, RK) + _tm(Acl, _mm(P, Acl))
        Rk = _mv(Rl, kff)
        if glam is not None:
            Rk += glam
        p = _tv(Acl, p + _mv(PB, kff)) + _tv(K, Rk)
        P = 0.5 * (Pn + Pn.transpose(1, 0, 2))
        Ks[t], kffs[t], Ls[t] = K, kff, L
    X = np.empty((T + 1, d, k))
    U = np.empty((T, m, k))
    demand = np.zeros(T)
    sens = np.zeros(T)
    x = soa(grp.x0)
    X[0] = x
    N = np.zeros((d, d, k))
    Bt = np.ascontiguousarray(B.transpose(1, 0, 2))
    for t in range(T):
        K, L = Ks[t], Ls[t]
        u = _mv(K, x) + kffs[t]
        U[t] = u
        uo = u + ubar[t]
        w = _mv(H, uo)
        demand[t] = float(einsum("ik,ik->", uo, w))
        if sensitivity:
            c = _tv(K, w)
            Liw = _lower_solve(L, w)
            sens[t] = 2.0 * float(einsum("ik,ijk,jk->", c, N, c) + einsum("ik,ik->", Liw, Liw))
        x = _mv(A, x) + _mv(B, u)
        X[t + 1] = x
        if sensitivity and t + 1 < T:
            Acl = A + _mm(B, K)
            G = _lower_solve(L, Bt)  # L⁻¹Bᵀ, (m, d, k)
            N = _mm(_mm(Acl, N), Acl.transpose(1, 0, 2)) + _tm(G, G)
    return X, U, demand, sens


#: groups of fewer agents than this are padded into one batch (their per-step numpy calls, not
#: their arithmetic, are the cost); larger groups run on their own
SMALL_GROUP = 64


def _respond(
    problem: LQProblem, lam: FloatArray, *, sensitivity: bool = True
) -> tuple[list[tuple[FloatArray, FloatArray]], FloatArray, FloatArray]:
    """Each agent's best response at λ ≥ 0 (market order, deviation variables: X_i (T+1, d_i),
    U_i (T, m_i)), the demand D_t and its sensitivity |∂D_t/∂λ_t| (:func:`_respond_group`; zeros
    unless ``sensitivity``).

    On the numpy path groups of fewer than :data:`SMALL_GROUP` agents run as one zero-padded
    batch (:func:`solver.lq.pad_groups`); compiled, every group runs on its own (no call overhead to save, and
    padding only adds arithmetic)."""
    T = problem.T
    out: list[tuple[FloatArray, FloatArray] | None] = [None] * problem.n
    demand = np.zeros(T)
    sens = np.zeros(T)
    # each batch with the groups it holds, in its agent order
    batches: list[tuple[Group, list[Group]]]
    if compiled_kernels():
        batches = [(g, [g]) for g in problem.groups]
    else:
        small = [g for g in problem.groups if g.k < SMALL_GROUP]
        batches = [(g, [g]) for g in problem.groups if g.k >= SMALL_GROUP]
        if len(small) > 1:
            batches.append((pad_groups(small), small))
        else:
            batches += [(g, [g]) for g in small]
    for grp, members in batches:
        X, U, dg, sg = _respond_group(grp, lam, sensitivity)
        demand += dg
        sens += sg
        # agents to the leading axis in one copy; each agent's schedule is then a contiguous row
        Xk = np.ascontiguousarray(np.moveaxis(X, -1, 0))  # (k, T+1, d)
        Uk = np.ascontiguousarray(np.moveaxis(U, -1, 0))  # (k, T, m)
        j0 = 0
        for g in members:
            Xg, Ug = Xk[j0 : j0 + g.k, :, : g.d], Uk[j0 : j0 + g.k, :, : g.m]
            if g.d < grp.d:  # padded states
                Xg = np.ascontiguousarray(Xg)
            if g.m < grp.m:  # padded inputs
                Ug = np.ascontiguousarray(Ug)
            for j, i in enumerate(g.index.tolist()):
                out[i] = (Xg[j], Ug[j])
            j0 += g.k
    return [o for o in out if o is not None], demand, sens


def certify_problem(
    problem: LQProblem,
    prices: FloatArray,
    *,
    tol: float = CERT_TOL,
    price_tol: float = PRICE_TOL,
) -> tuple[Certificate, list[tuple[FloatArray, FloatArray]]]:
    """:func:`certify` on a canonical LQ problem (the finite truncation of an infinite market).

    Also returns the agents' best responses at max(λ, 0) (market order, deviation
    variables) that the verdict was computed from — never the engine's schedules.
    """
    T = problem.T
    lam = np.asarray(prices, dtype=np.float64).reshape(-1)
    if lam.shape != (T,):
        raise InvalidMarketError(
            f"prices must have one value per interval ({T}), got {lam.size}", field="prices", rule="shape"
        )
    zeros = np.zeros(T)
    C = np.asarray(problem.supply, dtype=np.float64)
    if not np.all(np.isfinite(lam)):
        bad = int(np.flatnonzero(~np.isfinite(lam))[0])
        cert = Certificate(
            certified=False,
            worst_interval=bad,
            rule="non_finite",
            max_residual=float("inf"),
            primal=zeros,
            complementarity=zeros,
            sign=np.where(np.isfinite(lam), 0.0, np.inf),
            price_bound=zeros,
            scale=zeros,
            demand=zeros,
            available=C,
            tol=tol,
            price_tol=price_tol,
        )
        return cert, [(np.zeros(0), np.zeros(0))] * problem.n
    lam_pos = np.maximum(lam, 0.0)
    br, demand, sens = _respond(problem, lam_pos)
    lam_max = float(np.max(lam_pos)) if T else 0.0
    grid = problem.grid
    gin = np.zeros(T)
    yout = np.zeros(T)
    bound = np.zeros(T)
    if grid is not None:
        pi, rho = grid.import_price, grid.export_price
        band = price_tol * np.maximum.reduce([np.abs(pi), np.abs(rho), np.full(T, lam_max)])
        gin, yout = grid_flows(grid, lam_pos, demand - C, tol=band)
        unlimited_g = np.isinf(grid.import_capacity)
        unlimited_y = np.isinf(grid.export_capacity)
        over = np.maximum(lam_pos - pi, 0.0) / np.maximum(np.maximum(np.abs(pi), lam_pos), 1e-300)
        under = np.maximum(rho - lam_pos, 0.0) / np.maximum(np.maximum(np.abs(rho), lam_pos), 1e-300)
        bound = np.maximum(np.where(unlimited_g, over, 0.0), np.where(unlimited_y, under, 0.0))
    available = C + gin - yout
    scale = np.maximum.reduce([np.abs(C), demand, gin, yout])
    scale = np.where(scale > 0.0, scale, 1.0)  # nothing supplied, imported or demanded: no residual
    primal = np.maximum(demand - available, 0.0) / scale
    lam_abs = float(np.max(np.abs(lam))) if T else 0.0

    def effect(price: FloatArray) -> FloatArray:
        """A price's first-order effect on its own interval's demand, relative to s_t (see above)."""
        moved = price * sens / scale
        if lam_abs == 0.0:
            return moved
        return np.asarray(np.where(sens > 0.0, moved, price / (price_tol * lam_abs)))

    unused = np.maximum(available - demand, 0.0) / scale
    moved = effect(lam_pos)
    sign = np.minimum(1.0, effect(np.maximum(-lam, 0.0)))
    table = np.vstack([primal, np.minimum(unused, moved), sign, bound])
    # the exact test (module docstring): every priced interval with unused supply lowered to
    # λ_t = 0 at once; it can only raise residuals, so a verdict already refused skips it
    lowered = (lam_pos > 0.0) & (unused > tol)
    demand_at_zero = demand
    if np.any(lowered) and not np.max(table) > tol:
        _, demand_at_zero, _ = _respond(problem, np.where(lowered, 0.0, lam_pos), sensitivity=False)
        moved = np.where(lowered, np.maximum(moved, np.abs(demand_at_zero - demand) / scale), moved)
        table[1] = np.minimum(unused, moved)
    complementarity = table[1]
    worst: int | None = None
    rule: str | None = None
    largest = 0.0
    if T:
        r, worst = divmod(int(np.argmax(table)), T)
        rule, largest = RULES[r], float(table[r, worst])
    cert = Certificate(
        certified=bool(largest <= tol),
        worst_interval=worst,
        rule=rule,
        max_residual=largest,
        primal=primal,
        complementarity=complementarity,
        sign=sign,
        price_bound=bound,
        scale=scale,
        demand=demand,
        available=available,
        tol=tol,
        price_tol=price_tol,
        demand_at_zero=demand_at_zero,
    )
    return cert, br


def certify(
    market: Market,
    prices: FloatArray,
    *,
    tol: float = CERT_TOL,
    schedules: Sequence[ArrayLike] | None = None,
    multipliers: Sequence[Mapping[str, ArrayLike] | None] | None = None,
) -> Certificate:
    """Certify prices λ for ``market``: Definition 1 checked per interval (module docstring).

    A market with devices (bounds or a linear resource term, docs/devices.md) is certified
    from its ``schedules`` (each agent's inputs u_i(t), (N, m_i), market order, as
    ``AgentOutcome.inputs``) and their bound ``multipliers`` (``AgentOutcome.bound_multipliers``,
    None for an agent without bounds) with the prices: :func:`solver.device_certificate.certify_devices`.

    ``prices`` has one value per interval: N for a finite market; for an infinite-horizon
    market any length T, checked on the truncation over T intervals with terminal cost
    x(T)ᵀP x(T) (P the DARE solution, as :func:`solver.infinite.clear_infinite` clears it),
    so the ``horizon_used`` prices of an infinite result certify.  Returns a
    :class:`Certificate`; never raises for wrong prices, only for a wrong length.
    """
    lam = np.asarray(prices, dtype=np.float64).reshape(-1)
    if market.has_devices:
        return _certify_devices(market, lam, schedules, multipliers, tol=tol)
    if schedules is not None or multipliers is not None:
        raise InvalidMarketError(
            "schedules and multipliers are for a market with devices; this one is certified from its prices alone",
            field="schedules",
            rule="devices_only",
        )
    if market.infinite:
        problem = build(market, lam.size, terminal=[lqr_gain(a).P for a in market.agents])
    else:
        problem = build(market)
    return certify_problem(problem, lam, tol=tol)[0]


def _certify_devices(
    market: Market,
    lam: FloatArray,
    schedules: Sequence[ArrayLike] | None,
    multipliers: Sequence[Mapping[str, ArrayLike] | None] | None,
    *,
    tol: float,
) -> Certificate:
    """:func:`certify` of a market with devices: the schedules and multipliers checked at the boundary, then
    :func:`solver.device_certificate.certify_devices` in deviation variables."""
    n = market.n
    if schedules is None or multipliers is None:
        raise InvalidMarketError(
            "a market with devices is certified from its prices, schedules and bound multipliers: pass "
            "schedules= (each agent's inputs) and multipliers= (each agent's bound_multipliers)",
            field="schedules",
            rule="required",
        )
    if len(schedules) != n or len(multipliers) != n:
        raise InvalidMarketError(
            f"one schedule and one multiplier set per agent ({n})", field="schedules", rule="length"
        )
    problem = build(market)
    T = problem.T
    inputs: list[FloatArray] = []
    nus = []
    for g in problem.groups:
        U = np.zeros((g.k, T, g.m))
        parts = {key: np.zeros((g.k, T, g.m if key[0] == "u" else g.d)) for key in ("u_lo", "u_hi", "x_lo", "x_hi")}
        for j, i in enumerate(g.index.tolist()):
            name = market.agents[i].name
            u = np.asarray(schedules[i], dtype=np.float64)
            if u.shape != (T, g.m) or not np.all(np.isfinite(u)):
                raise InvalidMarketError(
                    f"agent '{name}': its schedule must be {T}×{g.m} finite numbers",
                    agent=name,
                    field="schedules",
                    rule="shape",
                )
            U[j] = u - g.ubar[j]
            given = multipliers[i]
            if given is None:
                continue
            for key, arr in parts.items():
                if key in given:
                    v = np.asarray(given[key], dtype=np.float64)
                    if v.shape != arr.shape[1:] or not np.all(np.isfinite(v)):
                        raise InvalidMarketError(
                            f"agent '{name}': multipliers.{key} must be {arr.shape[1]}×{arr.shape[2]} finite numbers",
                            agent=name,
                            field=f"multipliers.{key}",
                            rule="shape",
                        )
                    arr[j] = v
        inputs.append(U)
        nus.append(BoundMultipliers(**parts))
    return certify_devices(problem, lam, inputs, nus, tol=tol)[0]


__all__ = [
    "CERT_TOL",
    "PRICE_TOL",
    "RULES",
    "Certificate",
    "certify",
    "certify_problem",
    "warm_certificate_kernels",
    "warm_kernels",
]
