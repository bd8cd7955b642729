"""The structured clearing engine: projected Newton on the dual with the exact Hessian.

For prices λ ≥ 0 the social-welfare problem (eq. ``opt_social_DLD_1``, in the deviation
form of :mod:`solver.lq`) separates into one LQR problem per agent (Section IV.B, eq.
``opt_DLTD_2_3``):

    J_i(λ) = min  Σ_t x'Q x + u'(R + λ_t H) u + 2 λ_t g(t)'u + x(T)'Q_T x(T),  x(t+1) = A x + B u.

The dual function d(λ) = Σ_i J_i(λ) + Σ_t λ_t (Σ_i ūᵢ'Hūᵢ(t) − C(t)) is concave and twice
differentiable, and (Danskin) ∂d/∂λ_t = Σ_i h_i(t) − C(t): the imbalance of demand over
supply.  λ* maximises d over λ ≥ 0 (Proposition 1: these are the competitive prices).

**Exact Hessian.**  With the Riccati gains K_t, S_t = R + λ_t H + B'P_{t+1}B and the
closed-loop matrices A_cl(t) = A + B K_t, the agent's quadratic form in U factors as
G = L'SL with (LU)_t = u(t) − K_t x(t) (completion of squares).  Writing
w_t = H u(t) + g(t) and c_t = K_t'w_t, the sensitivity ∂u(t)/∂λ_s = −[G⁻¹]_{ts} w_s
gives ∇²d = −2 Σ_i M_i with the semiseparable T×T matrix

    M_tt  = c_t'N_t c_t + w_t'S_t⁻¹w_t,
    M_tt' = a_t' Φ(t', t+1)' c_t'   (t < t'),   a_t = A_cl(t) N_t c_t + B S_t⁻¹ w_t,

where N_0 = 0, N_{t+1} = A_cl(t) N_t A_cl(t)' + B S_t⁻¹ B' and Φ(t', s) = A_cl(t'−1)⋯A_cl(s).
One forward sweep per agent group computes it, vectorised over agents and blocked in time
(:func:`_hessian`): with blocks of L intervals the entries across blocks are one GEMM per
block, O(T² d) per agent in BLAS, plus O(T² d² / L + T L d²) for moving the stored vectors;
the Riccati recursion and the rollout are O(T d³).  The kernels keep the agents on the last,
contiguous axis (structure of arrays), so every product is one einsum over all of a group's
agents; with numba installed they run compiled (:mod:`solver._compiled`).

d(λ) itself comes out of the backward sweep: J_i(λ) = x0'P_0 x0 + 2 p_0'x0 + r_0 with
r_t = r_{t+1} − k_t'S_t k_t.

**Box bounds (a grid connection).**  Without a grid the feasible prices are λ ≥ 0.  With
a grid connection of unlimited capacities (docs/grid.md) the dual of the extended problem
is d(λ) over the box lo ≤ λ ≤ hi with lo_t = max(0, ρ_t) where the export is unlimited
(else 0) and hi_t = π_t where the import is unlimited (else ∞): minimising the Lagrangian
over g_t ≥ 0 with cost (π_t − λ_t) g_t is −∞ unless λ_t ≤ π_t, and over y_t ≥ 0 with cost
(λ_t − ρ_t) y_t unless λ_t ≥ ρ_t.  Everything below works on this box; without a grid it is
lo = 0, hi = ∞ and every step is the λ ≥ 0 method.  Finite limits add the piecewise-linear
terms −G_t (λ_t − π_t)⁺ − E_t (ρ_t − λ_t)⁺ to the dual; a zero limit removes its term, a
limit strictly between 0 and ∞ makes the dual non-smooth and this engine refuses it
(:func:`solver.clearing.solve_lq` sends such markets to the reference path).

**Iteration.**  Newton on the bound-constrained model: each iteration steps to the
maximiser lo ≤ y ≤ hi of the quadratic model of d at λ (a primal-dual active-set solve,
:func:`_bound_qp`), so the set of binding intervals is found at once, not one interval at a
time.  The model is first tried at full length with the balance written as
1/Σ_i h_i = 1/C where an interval is about to be priced and (Σ_i h_i)^{-1/2} = C^{-1/2}
where it is (demand falls steeply with the price where supply is short, so these forms are
nearer linear in λ and take far fewer iterations from a cold start), then with the plain
balance under an Armijo search along the projection arc λ(α) = P(λ + α D), P the
projection onto the box (with an allowance for rounding in d).  Only when neither gives
an ascent step does the safeguard run: Bertsekas' projected Newton step, where the
ε-active set A = {t : λ_t ≤ lo_t + ε, ∂d/∂λ_t < 0} ∪ {t : λ_t ≥ hi_t − ε, ∂d/∂λ_t > 0}
takes a diagonally scaled gradient step and the free set a Newton step on the reduced
Hessian (:func:`_newton_step`).  ``warm_start`` starts from given prices (Algorithm 1 passes the
prices interpolated from the δ already solved).  The method stops when the projected-gradient
(KKT) residual, with ∂d/∂λ_t = Σ_i h_i(t) − C(t),

    r(λ) = max_t  |∂d/∂λ_t| (lo_t < λ_t < hi_t),  (∂d/∂λ_t)⁺ (λ_t = lo_t),  (−∂d/∂λ_t)⁺ (λ_t = hi_t),
                  0 (lo_t = hi_t)

is at most ``tol`` times an energy scale (default 1e-10): max_t C(t) without a grid; with
one (C(t) may be 0) max(max_t C(t), the largest finite import limit, the largest demand at
λ = 0), which is positive — and (without finite grid limits) when each interval's residual
is at most ``tol`` times that interval's own scale max(C(t), Σ_i h_i(t)), floored at 1e-9
of the energy scale, so an interval whose C(t) is tiny is solved to its own relative
accuracy (what :func:`solver.certify` checks).  Where rounding keeps the residual above that
target (an ill-conditioned H leaves Σ_i h_i(t) itself accurate only to ~1e-10–1e-8 of max C)
the method stops at its **rounding floor**: once an iterate's residual lies within
:data:`FLOOR_FACTOR` of the target (overall and per interval), after :data:`FLOOR_ITERATIONS`
iterations without one in that band below half the best before them (an iterate the run wanders
to outside the band counts as such an iteration), or when the line search or the iteration limit
gives up after the band was reached, it returns the band's iterate of the lowest residual and says so
(``NewtonSolution.rounding_floor``; ``detail["dual_rounding_floor"]`` of the result), with that
residual reported; the certificate judges such a stop (:func:`solver.clearing.solve_lq` falls
back to the reference if it refuses).  A run still converging at 0.87 or faster per iteration is never stopped
there, and Newton's quadratic convergence crosses the band in one or two iterations.  It raises
:class:`NumericalError` otherwise — it never returns a point outside that band.
"""

from __future__ import annotations

import itertools
import os
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, fields
from functools import cache
from types import ModuleType
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import cho_factor, cho_solve
from threadpoolctl import ThreadpoolController

from .errors import NumericalError
from .lq import Group, LQProblem, pad_groups
from .model import FloatArray

try:  # numpy ≥ 2
    from numpy._core.multiarray import c_einsum
except ImportError:  # pragma: no cover - numpy 1.26
    from numpy.core.multiarray import c_einsum  # type: ignore[no-redef]

#: ``np.einsum`` without its Python wrapper: with ``optimize=False`` (its default) np.einsum only
#: hands its arguments on to this, its C implementation, so the results are the same bit for bit.
#: The numpy kernels make ~40 000 such small products per clearing of the bench's mixed-shape
#: market, and the wrapper's dispatch was 13 % of that clearing's engine time
einsum: Any = c_einsum

#: default stopping tolerance on the KKT residual, relative to max_t C(t)
KKT_TOL = 1e-10
#: below this fraction of the energy scale an interval's own scale is floored (the per-interval stop)
INTERVAL_FLOOR = 1e-9
#: Armijo sufficient-increase constant
ARMIJO = 1e-4
#: relative rounding allowance in comparisons of d(λ)
ROUNDING = 1e-13
#: relative noise level of d(λ): below it the value cannot rank two points (ill-conditioned H
#: leaves d accurate to ~1e-10 of its terms while the gradient Σh − C is still exact), so a
#: step is judged on the KKT residual instead (:func:`_armijo`)
VALUE_NOISE = 1e-9
#: the residual-based acceptance asks the KKT residual to fall at least by this factor
RESIDUAL_DECREASE = 0.5
#: the rounding floor's band: an iterate whose KKT residual (overall and per interval) is within
#: this factor of the target has converged as far as double precision lets it when the
#: iterations stop improving it (:data:`FLOOR_ITERATIONS`); an ill-conditioned H (cond 8e7) or
#: R (1e8) leaves Σ_i h_i(t) itself accurate only to ~1e-10–1e-8 of max C, above the default
#: target.  The certificate judges such a stop (:func:`solver.clearing.solve_lq` falls back to
#: the reference if it refuses)
FLOOR_FACTOR = 1000.0
#: iterations, once the band is reached, without a new best residual in it (smaller by ``1 / RESIDUAL_DECREASE``)
#: after which the engine stops at its best iterate (the rounding floor; any method that still
#: converges at a rate of 0.87 or faster per iteration makes such a new best within them)
FLOOR_ITERATIONS = 5


# ----------------------------------------------------------------------------------------
# kernels on one group: structure-of-arrays, time-major (T, ..., k) with the k agents on the
# last, contiguous axis, so every product is an einsum whose inner loop runs over the agents


def _spd_inverse(S: FloatArray) -> FloatArray:
    """Inverse of a stack (m, m, k) of symmetric positive definite matrices, agents last.

    Closed form (adjugate over determinant) for m ≤ 2, each entry one ufunc over the agents;
    the batched LAPACK inverse of the symmetrised S for larger m (a 3×3 adjugate loses digits
    where cond(S) is large).  The compiled kernel (:func:`solver._compiled.spd_inverse`) uses
    the Cholesky factor instead, S⁻¹ = L⁻ᵀL⁻¹: the two agree to rounding, not bit for bit.
    """
    m = S.shape[0]
    if m == 1:
        return 1.0 / S
    if m == 2:
        a, b, c = S[0, 0], 0.5 * (S[0, 1] + S[1, 0]), S[1, 1]
        inv_det = 1.0 / (a * c - b * b)
        nb = -b * inv_det
        return np.array([[c * inv_det, nb], [nb, a * inv_det]])
    # transposed views, not np.moveaxis: its axis bookkeeping cost as much as the inverse of a
    # few dozen 4×4 matrices (the mixed-shape bench market: 46 → 25 µs per interval and group)
    try:
        inv = np.linalg.inv((0.5 * (S + S.transpose(1, 0, 2))).transpose(2, 0, 1))
    except np.linalg.LinAlgError:  # singular in double precision (overflow upstream): nan, as m ≤ 2 gives inf
        return np.full_like(S, np.nan)
    return np.ascontiguousarray(inv.transpose(1, 2, 0))


def kernel_array(x: Any) -> FloatArray:
    """``x`` as every array the compiled kernels are given: float64, C-contiguous and writeable (a copy
    only where it is not already).  numba types a read-only array apart from a writeable one, so a
    read-only argument (an agent's own arrays are frozen; ``np.broadcast_to`` views are read-only)
    would compile a new signature on the caller's clock (~25 s) instead of using the warmed ones."""
    return np.require(x, dtype=np.float64, requirements=["C", "W"])


def soa(x: FloatArray) -> FloatArray:
    """An agent-leading stack (k, ...) as structure-of-arrays (..., k): the agents last and contiguous
    (and writeable: :func:`kernel_array`); the certificate's kernels take the same layout."""
    return kernel_array(np.moveaxis(x, 0, -1))


@dataclass(frozen=True, eq=False)
class _Data:
    """One group's matrices as structure-of-arrays: every array has the k agents on its last axis."""

    group: Group
    A: FloatArray  # (d, d, k)
    B: FloatArray  # (d, m, k)
    Q: FloatArray  # (d, d, k)
    QT: FloatArray  # (d, d, k)
    qT: FloatArray  # (d, k)
    R: FloatArray  # (m, m, k)
    H: FloatArray  # (m, m, k)
    x0: FloatArray  # (d, k)
    g: FloatArray  # (T, m, k)
    c0: FloatArray  # (T,) Σ over the group of ū'Hū
    linear: bool

    @classmethod
    def of(cls, group: Group) -> _Data:
        return cls(
            group=group,
            A=soa(group.A),
            B=soa(group.B),
            Q=soa(group.Q),
            QT=soa(group.QT),
            qT=soa(group.qT),
            R=soa(group.R),
            H=soa(group.H),
            x0=soa(group.x0),
            g=kernel_array(np.moveaxis(group.g, 0, -1)),
            c0=group.c0.sum(axis=0),
            linear=group.has_linear,
        )


@dataclass(eq=False)
class _Gains:
    """Riccati solution of one group at fixed λ: u(t) = K_t x(t) + k_t, value x0'P0x0 + 2p0'x0 + r0."""

    K: FloatArray  # (T, m, d, k)
    kff: FloatArray  # (T, m, k)
    Sinv: FloatArray  # (T, m, m, k) S_t⁻¹
    Acl: FloatArray  # (T, d, d, k) A + B K_t
    value: FloatArray  # (k,) J_i(λ)


def _backward(D: _Data, lam: FloatArray) -> _Gains:
    """Backward Riccati recursion (eq. ``eq_p``) with the linear term λ_t g(t), and J_i(λ).

    P_T = Q_T, p_T = q_T, r_T = 0; S_t = R + λ_t H + B'P_{t+1}B, K_t = −S_t⁻¹B'P_{t+1}A,
    k_t = −S_t⁻¹(B'p_{t+1} + λ_t g(t)), P_t = Q + A'P_{t+1}(A + BK_t),
    p_t = (A + BK_t)'p_{t+1} + λ_t K_t'g(t), r_t = r_{t+1} − k_t'S_t k_t.
    Every product is one einsum over the agents' (last, contiguous) axis.
    """
    T = lam.shape[0]
    k, d, m = D.group.k, D.group.d, D.group.m
    A, B = D.A, D.B
    K = np.empty((T, m, d, k))
    kff = np.empty((T, m, k))
    Sinv = np.empty((T, m, m, k))
    Acl = np.empty((T, d, d, k))
    linear = D.linear
    P = D.QT.copy()
    p = D.qT.copy()
    r = np.zeros(k)
    for t in range(T - 1, -1, -1):
        BtP = einsum("jik,jlk->ilk", B, P)  # B'P (m, d)
        Si = _spd_inverse(D.R + lam[t] * D.H + einsum("ijk,jlk->ilk", BtP, B))
        BtPA = einsum("ijk,jlk->ilk", BtP, A)
        rhs = einsum("jik,jk->ik", B, p)  # B'p + λ_t g(t)
        if linear:
            rhs += lam[t] * D.g[t]
        kt = einsum("ijk,jk->ik", Si, rhs)  # −k_t
        r -= einsum("ik,ik->k", kt, rhs)
        Kt = einsum("ijk,jlk->ilk", Si, BtPA, out=K[t])
        np.negative(Kt, out=Kt)
        Ac = einsum("ijk,jlk->ilk", B, Kt, out=Acl[t])
        Ac += A
        Y = einsum("jik,jlk->ilk", A, einsum("ijk,jlk->ilk", P, Ac))
        P = D.Q + 0.5 * (Y + Y.transpose(1, 0, 2))  # Q + A'P(A + BK), symmetrised
        p = einsum("jik,jk->ik", Ac, p)
        if linear:
            p += lam[t] * einsum("jik,jk->ik", Kt, D.g[t])
        np.negative(kt, out=kff[t])
        Sinv[t] = Si
    x0 = D.x0
    value = einsum("ik,ijk,jk->k", x0, P, x0) + 2.0 * einsum("ik,ik->k", p, x0) + r
    return _Gains(K=K, kff=kff, Sinv=Sinv, Acl=Acl, value=value)


def _rollout(D: _Data, G: _Gains) -> tuple[FloatArray, FloatArray]:
    """States X (T+1, d, k) and inputs U (T, m, k) under u(t) = K_t x(t) + k_t."""
    T = G.K.shape[0]
    X = np.empty((T + 1, D.group.d, D.group.k))
    U = np.empty((T, D.group.m, D.group.k))
    Bk = einsum("ijk,tjk->tik", D.B, G.kff)  # B k_t
    X[0] = x = D.x0
    for t in range(T):
        einsum("ijk,jk->ik", G.K[t], x, out=U[t])
        x = einsum("ijk,jk->ik", G.Acl[t], x, out=X[t + 1])
        x += Bk[t]
    U += G.kff
    return X, U


def _resource(D: _Data, U: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Σ over the group's agents of h_i(t) = u'Hu + 2g'u + ū'Hū, and w_t = Hu + g: ((T,), (T, m, k))."""
    W = einsum("ijk,tjk->tik", D.H, U)
    W += D.g
    h = einsum("tik,tik->t", U, W + D.g) + D.c0
    return np.asarray(h), W


#: intervals per block of the time-blocked Hessian (:func:`_hessian`)
HESSIAN_BLOCK = 12


def _hessian(D: _Data, G: _Gains, W: FloatArray, block: int = HESSIAN_BLOCK) -> FloatArray:
    """Σ over the group's agents of M_i (T×T), with ∇²d = −2 Σ_i M_i (see the module docstring):
    :func:`_hessian_upper` into zeros, symmetrised."""
    M = np.zeros((W.shape[0], W.shape[0]))
    _hessian_upper(D, G, W, M, block)
    return _symmetrised(M)


def _symmetrised(M: FloatArray) -> FloatArray:
    """M, whose strict lower triangle is zero, with it set from the upper one (in place)."""
    M += np.triu(M, 1).T
    return M


def _hessian_upper(D: _Data, G: _Gains, W: FloatArray, M: FloatArray, block: int = HESSIAN_BLOCK) -> None:
    """Adds the upper triangle and diagonal of Σ over the group's agents of M_i (T×T) to M.

    Time-blocked: for a block of L intervals t0 ≤ t < t1, the entries M_st with s < t0 are
    M_st = (Φ(t, t0)'c_t)·q_s with q_s = Φ(t0, s+1) a_s (summed over agents and states), one
    GEMM (t0 × kd)·(kd × L) per block; Φ(t, t0) is the product of the forward transition
    matrices A_cl, carried through the block (no inversion), and the stored q_s move to the
    next block by Φ(t1, t0) once.  Entries with t0 ≤ s < t inside the block, and the
    diagonal c_t'N_t c_t + w_t'S_t⁻¹w_t, come from the recursion of the module docstring.
    """
    T = G.K.shape[0]
    k, d = D.group.k, D.group.d
    B = D.B
    C = einsum("tjik,tjk->tik", G.K, W)  # c_t = K_t'w_t, (T, d, k)
    Siw = einsum("tijk,tjk->tik", G.Sinv, W)  # S_t⁻¹ w_t
    BSiw = einsum("ijk,tjk->tik", B, Siw)  # B S_t⁻¹ w_t, (T, d, k)
    BSiBt = einsum("tilk,mlk->timk", einsum("ijk,tjlk->tilk", B, G.Sinv), B)  # B S_t⁻¹ B'
    diag = einsum("tik,tik->t", W, Siw)
    q = np.empty((T, d, k))  # rows s < t0: Φ(t0, s+1) a_s
    N = np.zeros((d, d, k))
    eye = np.broadcast_to(np.eye(d)[:, :, None], (d, d, k))
    for t0 in range(0, T, block):
        t1 = min(T, t0 + block)
        F = eye  # Φ(t, t0)
        E = np.empty((t1 - t0, d, k))  # Φ(t, t0)'c_t
        loc = q[t0:t1]  # rows t0 ≤ s < t: Φ(t, s+1) a_s
        for t in range(t0, t1):
            c = C[t]
            Acl = G.Acl[t]
            j = t - t0
            einsum("jik,jk->ik", F, c, out=E[j])
            if j > 0:
                M[t0:t, t] += einsum("sik,ik->s", loc[:j], c)
                loc[:j] = einsum("ijk,sjk->sik", Acl, loc[:j])
            Nc = einsum("ijk,jk->ik", N, c)
            diag[t] += float(np.vdot(c, Nc))
            loc[j] = einsum("ijk,jk->ik", Acl, Nc) + BSiw[t]
            if t + 1 < T:
                N = einsum("ijk,ljk->ilk", einsum("ijk,jlk->ilk", Acl, N), Acl) + BSiBt[t]
            if t + 1 < t1:
                F = einsum("ijk,jlk->ilk", Acl, F)
        if t0 > 0:
            M[:t0, t0:t1] += q[:t0].reshape(t0, d * k) @ E.reshape(t1 - t0, d * k).T
            if t1 < T:
                F = einsum("ijk,jlk->ilk", G.Acl[t1 - 1], F)  # Φ(t1, t0)
                q[:t0] = einsum("ijk,sjk->sik", F, q[:t0])
    M[np.arange(T), np.arange(T)] += diag


# ----------------------------------------------------------------------------------------
# the same kernels compiled (solver/_compiled.py, numba: the microclear[fast] extra)

#: which kernels :class:`_Dual` uses for the backward sweep, the rollout and the Hessian's
#: recursion: ``"numpy"``, or anything else (default ``"auto"``) for the compiled ones of
#: :mod:`solver._compiled` when numba is installed (numpy otherwise); the default comes from
#: the environment variable MICROCLEAR_KERNELS
KERNELS = os.environ.get("MICROCLEAR_KERNELS", "auto")


@cache
def _compiled_kernels() -> ModuleType | None:
    """:mod:`solver._compiled` if numba is installed (imported once, on first use), else None."""
    try:
        from . import _compiled
    except ImportError:
        return None
    return _compiled


def compiled_kernels() -> bool:
    """Whether solves use the compiled kernels: numba is installed and ``KERNELS`` is not ``"numpy"``."""
    return KERNELS != "numpy" and _compiled_kernels() is not None


def warm_engine_kernels() -> bool:
    """Compile (or load from numba's persistent cache) the engine's compiled kernels now; True if
    in use (:func:`solver.certificate.warm_kernels` warms the certificate's too)."""
    if not compiled_kernels():
        return False
    rng = np.random.default_rng(0)
    for d, m in ((2, 1), (2, 3)):  # the m ≤ 2 closed form and the LAPACK inverse
        A = 0.5 * np.eye(d)[None].repeat(2, axis=0)
        group = Group(
            index=np.arange(2),
            A=A,
            B=rng.standard_normal((2, d, m)),
            Q=np.eye(d)[None].repeat(2, axis=0),
            R=np.eye(m)[None].repeat(2, axis=0),
            H=np.eye(m)[None].repeat(2, axis=0),
            QT=np.eye(d)[None].repeat(2, axis=0),
            qT=np.ones((2, d)),
            x0=np.ones((2, d)),
            g=np.ones((2, 3, m)),
            ubar=np.ones((2, 3, m)),
            xref=np.zeros((2, d)),
            c0=np.ones((2, 3)),
        )
        D = _Data.of(group)
        G = _backward_compiled(D, np.ones(3))
        _, U = _rollout_compiled(D, G)
        _hessian_compiled(D, G, _resource(D, U)[1], block=2)
    return True


def _backward_compiled(D: _Data, lam: FloatArray) -> _Gains:
    """:func:`_backward` by the compiled kernel of :mod:`solver._compiled`."""
    kernels = _compiled_kernels()
    assert kernels is not None
    T = lam.shape[0]
    k, d, m = D.group.k, D.group.d, D.group.m
    G = _Gains(
        K=np.empty((T, m, d, k)),
        kff=np.empty((T, m, k)),
        Sinv=np.empty((T, m, m, k)),
        Acl=np.empty((T, d, d, k)),
        value=np.empty(k),
    )
    g = D.g if D.linear else np.zeros((1, m, k))
    kernels.backward(
        D.A, D.B, D.Q, D.QT, D.qT, D.R, D.H, g, D.x0, kernel_array(lam), D.linear,
        G.K, G.kff, G.Sinv, G.Acl, G.value,
    )  # fmt: skip
    return G


def _hessian_compiled(D: _Data, G: _Gains, W: FloatArray, block: int = HESSIAN_BLOCK) -> FloatArray:
    """:func:`_hessian` by the compiled kernels."""
    M = np.zeros((W.shape[0], W.shape[0]))
    _hessian_upper_compiled(D, G, W, M, block)
    return _symmetrised(M)


def _hessian_upper_compiled(D: _Data, G: _Gains, W: FloatArray, M: FloatArray, block: int = HESSIAN_BLOCK) -> None:
    """:func:`_hessian_upper` by one call of the compiled kernel (its GEMMs still BLAS)."""
    kernels = _compiled_kernels()
    assert kernels is not None
    kernels.hessian_upper(G.K, W, G.Sinv, D.B, G.Acl, M, block)


def _rollout_compiled(D: _Data, G: _Gains) -> tuple[FloatArray, FloatArray]:
    """:func:`_rollout` by the compiled kernel of :mod:`solver._compiled`."""
    kernels = _compiled_kernels()
    assert kernels is not None
    T = G.K.shape[0]
    X = np.empty((T + 1, D.group.d, D.group.k))
    U = np.empty((T, D.group.m, D.group.k))
    kernels.rollout(D.x0, G.K, G.kff, G.Acl, D.B, X, U)
    return X, U


# ----------------------------------------------------------------------------------------
# the dual problem

#: agents per vectorised block: large enough to amortise numpy's per-call cost, small
#: enough for one block's per-step arrays to stay in cache (keeps the cost linear in n)
CHUNK = 1024
#: the compiled kernels' blocks hold a multiple of this many agents where that adds at most an
#: eighth to their work (:func:`_with_lanes`): their loops over the agents run at full vector
#: width only then (measured on a (6, 6, k) product: ~1.6–1.7 GFMA/s at k = 36–38 against
#: ~2.5–2.7 at k = 32, 40, 48; the bench's mixed-shape market, groups of 37–38 agents, sweeps
#: 23 % and builds its Hessian 28 % faster padded to 40)
LANES = 8


#: the numpy kernels' cost of one backward sweep of a group, in ms (N = 96, fitted on this
#: machine): a fixed per-call part (numpy's per-call overhead, ~30 calls per interval) and a
#: part per agent growing with the arithmetic d³ + d²m + dm² + m³, more for the LAPACK
#: inverse of m ≥ 3 — what :func:`_merged` weighs when it pads groups together
SWEEP_FIXED_MS = 2.5
SWEEP_UNIT_MS = 0.25e-3
SWEEP_INVERSE_UNITS = 115


def _sweep_cost(d: int, m: int, k: int) -> float:
    units = d**3 + d * d * m + d * m * m + m**3 + (SWEEP_INVERSE_UNITS if m >= 3 else 0)
    return SWEEP_FIXED_MS + SWEEP_UNIT_MS * k * units


def _merged(groups: tuple[Group, ...]) -> list[tuple[Group, list[Group]]]:
    """The groups for the numpy kernels: small groups zero-padded together where that is cheaper.

    Each sweep costs per group a fixed part (numpy's per-call overhead) plus arithmetic per
    agent (:func:`_sweep_cost`); two groups are padded into one of shape (max d, max m)
    (:func:`solver.lq.pad_groups`: the padded states and inputs are exactly 0, the real ones
    unchanged) whenever that lowers the estimate, the best pair first, until no pair does.
    Returns (batch, the groups in it) pairs; a batch of one group is that group itself.
    """
    batches: list[list[Group]] = [[g] for g in groups]

    def shape(b: list[Group]) -> tuple[int, int, int]:
        return max(g.d for g in b), max(g.m for g in b), sum(g.k for g in b)

    while len(batches) > 1:
        best, pair = 0.0, None
        for i, j in itertools.combinations(range(len(batches)), 2):
            gain = _sweep_cost(*shape(batches[i])) + _sweep_cost(*shape(batches[j]))
            gain -= _sweep_cost(*shape(batches[i] + batches[j]))
            if gain > best:
                best, pair = gain, (i, j)
        if pair is None:
            break
        i, j = pair
        batches[i] = batches[i] + batches[j]
        del batches[j]
    return [(b[0] if len(b) == 1 else pad_groups(b), b) for b in batches]


def _chunks_bounds(k: int, size: int) -> list[int]:
    """Bounds of the consecutive blocks of at most ``size`` of k agents (:func:`_chunks`)."""
    parts = max(1, -(-k // size))
    return [int(b) for b in np.linspace(0, k, parts + 1).round()]


def lane_padding(k: int, lanes: int | None = None) -> int:
    """How many agents a compiled block of k gets appended: up to a multiple of ``lanes`` (default
    :data:`LANES`) if that adds at most k/8 of them, else none (a small block would only multiply its work)."""
    extra = -k % (LANES if lanes is None else lanes)
    return 0 if 8 * extra > k else extra


def _with_lanes(group: Group, lanes: int) -> Group:
    """The group with :func:`lane_padding` agents appended (the group itself if none).

    Each added agent has no dynamics, weight or initial state (A = B = Q = Q_T = 0, x0 = 0),
    R = I, H = 0 and no linear or constant resource term: its S_t is I, its gains, states,
    inputs, w_t, J_i(λ) and h_i(t) are exactly 0, so every sum over the group's agents (d(λ),
    the imbalance, the Hessian) is the real agents' (up to the order of summation).  Its index
    is −1; the real agents keep the first k positions.
    """
    extra = lane_padding(group.k, lanes)
    if extra == 0:
        return group

    def grow(value: Any, fill: FloatArray | None = None) -> Any:
        if not (isinstance(value, np.ndarray) and value.ndim >= 1 and value.shape[0] == group.k):
            return value
        tail = np.zeros((extra, *value.shape[1:]), dtype=value.dtype) if fill is None else fill
        return np.concatenate([value, tail])

    eye = np.broadcast_to(np.eye(group.m), (extra, group.m, group.m))
    grown = {f.name: grow(getattr(group, f.name)) for f in fields(Group)}
    grown["R"] = grow(group.R, eye)
    grown["index"] = np.concatenate([group.index, np.full(extra, -1, dtype=group.index.dtype)])
    return Group(**grown)


def _chunks(group: Group, size: int) -> list[Group]:
    """The group split into consecutive blocks of at most ``size`` agents."""
    if group.k <= size:
        return [group]
    bounds = _chunks_bounds(group.k, size)

    def part(value: Any, a: int, b: int) -> Any:
        per_agent = isinstance(value, np.ndarray) and value.ndim >= 1 and value.shape[0] == group.k
        return value[a:b] if per_agent else value

    return [
        Group(**{f.name: part(getattr(group, f.name), a, b) for f in fields(Group)})
        for a, b in itertools.pairwise(bounds)
    ]


@dataclass(eq=False)
class _Point:
    """The dual at one λ: d(λ), the gains per group and (after :meth:`primal`) the imbalance."""

    lam: FloatArray
    value: float
    scale: float  # Σ |terms| of d, for the rounding allowance
    gains: list[_Gains]
    grad: FloatArray | None = None
    X: list[FloatArray] | None = None
    U: list[FloatArray] | None = None
    W: list[FloatArray] | None = None
    #: (r(λ), the largest relative interval residual) once :meth:`_Dual.residuals` computed them
    residual: tuple[float, float] | None = None


class _Dual:
    """d(λ), its gradient (the imbalance) and its Hessian for one LQ problem, on the box lo ≤ λ ≤ hi."""

    def __init__(
        self,
        problem: LQProblem,
        lo: FloatArray | None = None,
        hi: FloatArray | None = None,
        C: FloatArray | None = None,
    ) -> None:
        self.problem = problem
        box = price_box(problem)
        self.lo = box[0] if lo is None else lo
        self.hi = box[1] if hi is None else hi
        compiled = compiled_kernels()
        # the numpy kernels pay per group and interval: small groups are padded together there
        self.batches = [(g, [g]) for g in problem.groups] if compiled else _merged(problem.groups)
        blocks = [c for g, _ in self.batches for c in _chunks(g, CHUNK)]
        #: the real agents of each block: the first ones of its data (the compiled kernels' blocks are
        #: padded to whole vector lanes, :func:`_with_lanes`)
        self.agents = [c.k for c in blocks]
        self.data = [_Data.of(_with_lanes(c, LANES) if compiled else c) for c in blocks]
        self.C = np.asarray(problem.supply, dtype=np.float64) if C is None else C
        self.c0 = sum((g.c0.sum(axis=0) for g in problem.groups), np.zeros(problem.T))
        self.evaluations = 0
        #: the stopping test's targets (:meth:`distance`), set by :func:`_solve_dual`: the KKT
        #: residual's (tol × the energy scale), and each interval's relative one (None: not tested)
        self.target: float | None = None
        self.tol: float | None = None
        self.scale = 1.0
        # the compiled kernels for every group when numba is installed (the same operations in
        # the same order as the numpy kernels, except S_t⁻¹ for m ≥ 3: Cholesky there, LAPACK's
        # inverse here; the tests hold the two to 1e-12)
        kernels = (
            (_backward_compiled, _rollout_compiled, _hessian_upper_compiled)
            if compiled
            else (_backward, _rollout, _hessian_upper)
        )
        self.kernels = [kernels] * len(self.data)

    def residuals(self, pt: _Point) -> tuple[float, float]:
        """At a point whose imbalance is known (:meth:`primal`): the KKT residual r(λ) (absolute) and
        the largest of the intervals' residuals relative to their own scale max(C(t), Σ_i h_i(t)),
        floored at INTERVAL_FLOOR of the energy scale; computed once per point."""
        if pt.residual is None:
            assert pt.grad is not None, "the residuals need the imbalance (primal)"
            r = kkt_residuals(pt.lam, pt.grad, self.lo, self.hi)
            if not r.size:
                pt.residual = (0.0, 0.0)
            else:
                own = np.maximum(np.maximum(np.abs(self.C), pt.grad + self.C), INTERVAL_FLOOR * self.scale)
                pt.residual = (float(np.max(r)), float(np.max(r / own)))
        return pt.residual

    def distance(self, res: float, relative: float) -> float:
        """How far an iterate with these :meth:`residuals` is from passing the stopping test, in units
        of its two targets: max(r(λ) / target, relative / tol) (the first alone where the
        per-interval test does not apply, with finite grid limits)."""
        assert self.target is not None, "the stopping test is set by _solve_dual"
        return max(res / self.target, 0.0 if self.tol is None else relative / self.tol)

    def set_box(self, lo: FloatArray, hi: FloatArray, C: FloatArray) -> None:
        """Another piece of the extended dual: the box lo ≤ λ ≤ hi and the supply C(t) + shift."""
        self.lo, self.hi, self.C = lo, hi, C

    def at(self, lam: FloatArray) -> _Point:
        """d(λ) = Σ_i J_i(λ) + λ'(Σ_i ū'Hū − C) from one backward sweep per group."""
        self.evaluations += 1
        gains = [kern[0](D, lam) for D, kern in zip(self.data, self.kernels, strict=True)]
        J = sum(float(G.value.sum()) for G in gains)
        lin = float(lam @ (self.c0 - self.C))
        scale = sum(float(np.abs(G.value).sum()) for G in gains) + float(lam @ (np.abs(self.c0) + np.abs(self.C)))
        return _Point(lam=lam, value=J + lin, scale=scale, gains=gains)

    def primal(self, pt: _Point) -> FloatArray:
        """Roll out every group at pt; store X, U, w and return ∂d/∂λ = Σ_i h_i − C."""
        if pt.grad is not None:
            return pt.grad
        demand = np.zeros_like(self.C)
        pt.X, pt.U, pt.W = [], [], []
        for D, G, kern in zip(self.data, pt.gains, self.kernels, strict=True):
            X, U = kern[1](D, G)
            h, W = _resource(D, U)
            demand += h
            pt.X.append(X)
            pt.U.append(U)
            pt.W.append(W)
        pt.grad = demand - self.C
        return pt.grad

    def hessian(self, pt: _Point) -> FloatArray:
        """M = −½ ∇²d(λ) = Σ_i M_i (symmetric positive semidefinite)."""
        assert pt.W is not None
        T = self.problem.T
        M = np.zeros((T, T))
        for D, G, W, kern in zip(self.data, pt.gains, pt.W, self.kernels, strict=True):
            kern[2](D, G, W, M)
        return _symmetrised(M)


def kkt_residual(
    lam: FloatArray, imbalance: FloatArray, lo: FloatArray | None = None, hi: FloatArray | None = None
) -> float:
    """The projected-gradient residual r(λ) of the module docstring, absolute.

    ``imbalance`` is ∂d/∂λ = Σh − C; the box is lo ≤ λ ≤ hi (default λ ≥ 0): |Σh − C| where
    λ_t is strictly inside, (Σh − C)⁺ at lo_t, (C − Σh)⁺ at hi_t, 0 where lo_t = hi_t.
    """
    r = kkt_residuals(lam, imbalance, lo, hi)
    return float(np.max(r)) if r.size else 0.0


def kkt_residuals(
    lam: FloatArray, imbalance: FloatArray, lo: FloatArray | None = None, hi: FloatArray | None = None
) -> FloatArray:
    """The projected-gradient residual of each interval (:func:`kkt_residual` is their max)."""
    at_lo = lam <= (0.0 if lo is None else lo)
    at_hi = np.zeros_like(at_lo) if hi is None else lam >= hi
    r = np.abs(imbalance)
    r = np.where(at_lo, np.maximum(imbalance, 0.0), r)
    r = np.where(at_hi, np.maximum(-imbalance, 0.0), r)
    return np.asarray(np.where(at_lo & at_hi, 0.0, r))


def _project(x: FloatArray, lo: FloatArray, hi: FloatArray) -> FloatArray:
    """P(x) = min(max(x, lo), hi), the projection onto the box (max(x, 0) without a grid)."""
    return np.asarray(np.minimum(np.maximum(x, lo), hi))


def price_box(problem: LQProblem) -> tuple[FloatArray, FloatArray]:
    """(lo, hi), the prices the dual allows: (0, ∞) without a grid, the grid's price bounds with one.

    lo_t = max(0, ρ_t) where the export is unlimited, hi_t = π_t where the import is
    unlimited (:meth:`solver.model.GridConnection.price_bounds`); a finite limit leaves its
    side open (the price can pass π_t or ρ_t once the limit binds).
    """
    T = problem.T
    grid = problem.grid
    if grid is None:
        return np.zeros(T), np.full(T, np.inf)
    return grid.price_bounds()


@dataclass(frozen=True, eq=False)
class _Pieces:
    """The extended dual of a grid with finite limits, piece by piece (docs/grid.md).

    Where 0 < G_t < ∞ the dual term −G_t (λ_t − π_t)⁺ has a kink at π_t: below it the
    interval's dual is d's, above it d's with supply C(t) + G_t (the import at its limit);
    where 0 < E_t < ∞ and ρ_t > 0, −E_t (ρ_t − λ_t)⁺ has a kink at ρ_t, and below it the
    supply is C(t) − E_t.  On one piece per interval (``piece`` −1 below ρ, 0 between,
    +1 above π) the dual is smooth on a box, which the projected Newton method solves.
    """

    pi: FloatArray
    rho: FloatArray
    G: FloatArray
    E: FloatArray
    above: NDArray[np.bool_]  # a kink at π_t (0 < G_t < ∞)
    below: NDArray[np.bool_]  # a kink at ρ_t (0 < E_t < ∞, ρ_t > 0)

    @classmethod
    def of(cls, problem: LQProblem) -> _Pieces | None:
        grid = problem.grid
        if grid is None or grid.box_dual:
            return None
        G, E = grid.import_capacity, grid.export_capacity
        rho = grid.export_price
        return cls(
            pi=grid.import_price,
            rho=rho,
            G=G,
            E=E,
            above=(G > 0.0) & np.isfinite(G),
            below=(E > 0.0) & np.isfinite(E) & (rho > 0.0),
        )

    def start(self, lam: FloatArray) -> NDArray[np.int64]:
        """The piece holding λ (the middle one at a kink; above π where the middle is empty, π_t < 0)."""
        piece = np.zeros(lam.shape, dtype=np.int64)
        piece[self.above & ((lam > self.pi) | (self.pi < 0.0))] = 1
        piece[self.below & (lam < self.rho)] = -1
        return piece

    def box(self, piece: NDArray[np.int64]) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(lo, hi, shift) of the pieces: the box and the supply added to C(t) on each."""
        lo = np.where(self.E > 0.0, np.maximum(self.rho, 0.0), 0.0)
        hi = np.where(self.G > 0.0, self.pi, np.inf)
        shift = np.zeros_like(lo)
        up, down = piece > 0, piece < 0
        lo = np.where(up, np.maximum(self.pi, 0.0), np.where(down, 0.0, lo))
        hi = np.where(up, np.inf, np.where(down, self.rho, hi))
        shift = np.where(up, self.G, np.where(down, -self.E, shift))
        return lo, hi, shift

    def switch(
        self, piece: NDArray[np.int64], lam: FloatArray, imbalance: FloatArray, violated: NDArray[np.bool_]
    ) -> NDArray[np.int64]:
        """The pieces after moving every violated interval across its kink.

        At λ_t = π_t the interval is optimal iff 0 ≤ Σh − C ≤ G_t (up to y_t): above G_t it
        moves up, below 0 it moves down; at λ_t = ρ_t likewise with −E_t ≤ Σh − C ≤ 0.
        """
        new = piece.copy()
        at_pi = self.above & (self.pi >= 0.0) & (lam == self.pi)
        at_rho = self.below & (lam == self.rho)
        new[violated & at_pi & (piece == 0) & (imbalance > self.G)] = 1
        new[violated & at_pi & (piece == 1) & (imbalance < 0.0)] = 0
        new[violated & at_rho & (piece == 0) & (imbalance < -self.E)] = -1
        new[violated & at_rho & (piece == -1) & (imbalance > 0.0)] = 0
        return new


def grid_residual(lam: FloatArray, imbalance: FloatArray, problem: LQProblem) -> FloatArray:
    """Per interval, the distance of Σh − C from the imbalances the grid and disposal can take at λ.

    At λ_t the import can be g ∈ {0} (λ < π), [0, G] (λ = π), {G} (λ > π), the export
    y ∈ {E} (λ < ρ), [0, E] (λ = ρ), {0} (λ > ρ), and disposal w ≥ 0 only at λ_t = 0; λ is
    optimal iff Σh − C ∈ g − y − w for every t.  Without a grid this is :func:`kkt_residual`.
    """
    grid = problem.grid
    T = problem.T
    if grid is None:
        zeros = np.zeros(T)
        pi, rho, G, E = np.full(T, np.inf), np.full(T, -np.inf), zeros, zeros
    else:
        pi, rho = grid.import_price, grid.export_price
        G, E = grid.import_capacity, grid.export_capacity
    g_lo = np.where(lam > pi, G, 0.0)
    g_hi = np.where(lam < pi, 0.0, G)
    y_lo = np.where(lam < rho, E, 0.0)
    y_hi = np.where(lam > rho, 0.0, E)
    low = g_lo - y_hi - np.where(lam <= 0.0, np.inf, 0.0)
    high = g_hi - y_lo
    return np.asarray(np.maximum(np.maximum(low - imbalance, imbalance - high), 0.0))


@dataclass(frozen=True, eq=False)
class NewtonSolution:
    """λ* and the agents' schedules (deviation variables, market order) with the solver report."""

    states: list[FloatArray]  # X_i (T+1, d_i)
    inputs: list[FloatArray]  # U_i (T, m_i)
    prices: FloatArray  # λ*_t in the box lo ≤ λ ≤ hi (λ ≥ 0 without a grid)
    status: str
    iterations: int
    evaluations: int  # backward sweeps (d(λ) evaluations), line search included
    residual: float  # KKT residual r(λ*) relative to the energy scale
    dual_value: float
    seconds: float
    passes: int = 1  # pieces of the extended dual solved (1 without finite positive grid limits)
    #: the same schedules stacked per group of the problem, agents first: X (k, T+1, d), U (k, T, m)
    stacked: tuple[list[FloatArray], list[FloatArray]] | None = None
    #: stopped at the rounding floor (:class:`_Floor`): ``residual`` (and each interval's) is within
    #: FLOOR_FACTOR of the target but not below it everywhere, and the iterations stopped lowering it
    rounding_floor: bool = False


def _reduced_newton(M: FloatArray, rhs: FloatArray) -> FloatArray:
    """Solve (2M) D = rhs (rhs one column per right-hand side) for a PSD M, regularised if singular.

    By the Cholesky factor of M (+ μ/2 I, μ raised from 0 until it exists) and two triangular
    solves (LAPACK potrf/potrs): one N×N copy for the factor, no inverse.
    """
    n = M.shape[0]
    if n == 0:
        return np.zeros_like(rhs)
    if not (np.all(np.isfinite(M)) and np.all(np.isfinite(rhs))):
        raise NumericalError("the dual Hessian or gradient is not finite (overflow)", status="non_finite")
    diag = 2.0 * float(np.max(np.diag(M)))
    half = 0.5 * rhs
    mu = 0.0
    for _ in range(40):
        try:
            factor = cho_factor(M if mu == 0.0 else M + 0.5 * mu * np.eye(n), lower=True, check_finite=False)
            D = cho_solve(factor, half, check_finite=False)
        except np.linalg.LinAlgError:
            mu = max(4.0 * mu, 1e-14 * max(diag, 1e-300))
            continue
        if np.all(np.isfinite(D)):
            return np.asarray(D)
        mu = max(4.0 * mu, 1e-14 * max(diag, 1e-300))
    raise NumericalError("the dual Hessian is singular on the free set", status="singular_hessian")


_blas_lock = threading.Lock()
_blas_users = 0
_blas_restore: Any = None
_blas_controller: ThreadpoolController | None = None


@contextmanager
def one_blas_thread() -> Iterator[None]:
    """BLAS limited to one thread while any solve runs in this process (threadpoolctl).

    The engine's BLAS calls (the Hessian's GEMMs, the Cholesky factorisations of
    :func:`_reduced_newton`) are small: a multi-threaded OpenBLAS spins its threads for far
    longer than the call takes when the cores are shared.  The limit is process-wide, so it is
    counted: the first solve to enter sets it, the last to leave restores the previous limits.
    """
    global _blas_users, _blas_restore, _blas_controller
    with _blas_lock:
        if _blas_users == 0:
            if _blas_controller is None:
                _blas_controller = ThreadpoolController()
            _blas_restore = _blas_controller.limit(limits=1, user_api="blas")
        _blas_users += 1
    try:
        yield
    finally:
        with _blas_lock:
            _blas_users -= 1
            if _blas_users == 0 and _blas_restore is not None:
                _blas_restore.restore_original_limits()
                _blas_restore = None


def solve_dual(
    problem: LQProblem,
    *,
    warm_start: FloatArray | None = None,
    tol: float = KKT_TOL,
    max_iter: int = 100,
    time_limit: float | None = None,
) -> NewtonSolution:
    """λ* = argmax of the dual by projected Newton; the schedules U_i(λ*) from the Riccati gains.

    The dual is d(λ) on the box of :func:`price_box` (λ ≥ 0 without a grid).  With finite
    positive grid limits it is the extended dual d(λ) − Σ_t [G_t (λ_t − π_t)⁺ + E_t (ρ_t −
    λ_t)⁺], maximised piece by piece (:class:`_Pieces`): each pass solves the smooth dual on
    one piece per interval, warm-started at the last prices, then moves every interval whose
    kink condition fails to the next piece; the dual value rises strictly with every move,
    so no choice of pieces repeats and the passes end.  ``warm_start`` is an initial λ
    (e.g. the previous bisection step's prices), projected onto the box.  Stops when the
    KKT residual (:func:`grid_residual`, the projected-gradient residual of the module
    docstring on a box) is ≤ ``tol`` · scale (max_t C(t) without a grid, see the module
    docstring), or at the rounding floor within FLOOR_FACTOR of it (module docstring,
    ``rounding_floor`` of the solution); raises :class:`NumericalError` with status ``"iteration_limit"``,
    ``"time_limit"`` (more than ``time_limit`` seconds of wall time), ``"line_search_failed"``
    or ``"singular_hessian"`` otherwise.  BLAS runs on one thread throughout
    (:func:`one_blas_thread`).
    """
    with one_blas_thread():
        return _solve_dual(problem, warm_start=warm_start, tol=tol, max_iter=max_iter, time_limit=time_limit)


def _solve_dual(
    problem: LQProblem,
    *,
    warm_start: FloatArray | None,
    tol: float,
    max_iter: int,
    time_limit: float | None,
) -> NewtonSolution:
    """:func:`solve_dual` inside :func:`one_blas_thread`."""
    t0 = time.perf_counter()
    T = problem.T
    lo, hi = price_box(problem)
    pieces = _Pieces.of(problem)
    C = np.asarray(problem.supply, dtype=np.float64)
    lam = np.zeros(T) if warm_start is None else np.asarray(warm_start, dtype=np.float64).copy()
    if lam.shape != (T,) or not np.all(np.isfinite(lam)):
        lam = np.zeros(T)
    lam = _project(lam, lo, hi)
    piece = None if pieces is None else pieces.start(lam)
    if pieces is not None and piece is not None:
        lo, hi, shift = pieces.box(piece)
        lam = _project(lam, lo, hi)
    else:
        shift = np.zeros(T)
    dual = _Dual(problem, lo, hi, C + shift)
    pt = dual.at(lam)
    grad = dual.primal(pt)
    scale = float(np.max(np.abs(C)))
    if problem.grid is not None:
        zero = pt if not np.any(lam) else dual.at(np.zeros(T))
        demand0 = dual.primal(zero) + dual.C  # Σ_i h_i(t) at λ = 0
        limits = problem.grid.import_capacity
        finite = limits[np.isfinite(limits)]
        scale = max(scale, float(np.max(finite)) if finite.size else 0.0, float(np.max(demand0)))
        if not scale > 0.0:
            scale = 1.0  # nothing to supply, nothing demanded: any residual is rounding
    target = tol * scale
    dual.target, dual.tol, dual.scale = target, (tol if pieces is None else None), scale
    it = 0
    passes = 1
    floor = _Floor(FLOOR_FACTOR * target, FLOOR_FACTOR * tol)
    while True:
        if not (np.all(np.isfinite(grad)) and np.isfinite(pt.value)):
            raise NumericalError(
                "the dual function is not finite at these prices (the problem overflows in double precision)",
                status="non_finite",
            )
        # relative: per interval, to its own scale max(C(t), Σh(t)) (floored at INTERVAL_FLOOR of
        # the energy scale), so a tiny C(t) is not judged against max C
        res, relative = dual.residuals(pt)
        if res <= target and pieces is not None and piece is not None:
            # the piece's optimum: is it the extended dual's?  (kink conditions at π_t and ρ_t)
            imbalance = grad + dual.C - C
            full = grid_residual(pt.lam, imbalance, problem)
            res = float(np.max(full))
            if res > target:
                moved = pieces.switch(piece, pt.lam, imbalance, full > target)
                if np.array_equal(moved, piece) or passes > 2 * T + 2:
                    raise NumericalError(
                        f"the extended dual's pieces did not settle after {passes} passes (KKT residual {res:.3g}, "
                        f"target {target:.3g})",
                        status="iteration_limit",
                    )
                piece = moved
                passes += 1
                lo, hi, shift = pieces.box(piece)
                dual.set_box(lo, hi, C + shift)
                pt = dual.at(_project(pt.lam, lo, hi))
                grad = dual.primal(pt)
                continue
        if res <= target and (pieces is not None or relative <= tol):
            break
        if pieces is None and floor.stalled(pt, grad, res, relative):
            pt, grad, res = floor.best()
            break
        if it >= max_iter:
            if floor.reached:
                pt, grad, res = floor.best()
                break
            raise NumericalError(
                f"the dual Newton method did not converge in {max_iter} iterations (KKT residual {res:.3g}, "
                f"target {target:.3g})",
                status="iteration_limit",
            )
        if time_limit is not None and time.perf_counter() - t0 > time_limit:
            raise NumericalError(
                f"the dual Newton method hit its time limit of {time_limit:g} s after {it} iterations "
                f"(KKT residual {res:.3g}, target {target:.3g})",
                status="time_limit",
            )
        it += 1
        try:
            pt = _newton_step(dual, pt, grad)
        except NumericalError as exc:
            # no ascent step from an iterate in the band: rounding, not the method, stops it
            if exc.status != "line_search_failed" or not floor.reached:
                raise
            pt, grad, res = floor.best()
            break
        grad = dual.primal(pt)
    x_parts, u_parts = pt.X, pt.U
    assert x_parts is not None and u_parts is not None
    states: list[FloatArray] = [np.zeros(0)] * problem.n
    inputs: list[FloatArray] = [np.zeros(0)] * problem.n
    # agents first, one copy per chunk, back together per batch: each agent's schedule is a
    # row (a view) of it, cut to the agent's own (d, m) where its group was padded
    xs = [np.ascontiguousarray(np.moveaxis(X, -1, 0)[:k]) for X, k in zip(x_parts, dual.agents, strict=True)]
    us = [np.ascontiguousarray(np.moveaxis(U, -1, 0)[:k]) for U, k in zip(u_parts, dual.agents, strict=True)]
    by_group: dict[int, tuple[FloatArray, FloatArray]] = {}  # id of a problem group → its (X, U)
    pos = 0
    for batch, members in dual.batches:
        parts = len(_chunks_bounds(batch.k, CHUNK)) - 1
        Xb = xs[pos] if parts == 1 else np.concatenate(xs[pos : pos + parts])
        Ub = us[pos] if parts == 1 else np.concatenate(us[pos : pos + parts])
        pos += parts
        start = 0
        for g in members:
            if len(members) == 1:
                by_group[id(g)] = (Xb, Ub)
            else:
                rows = slice(start, start + g.k)
                by_group[id(g)] = (
                    np.ascontiguousarray(Xb[rows, :, : g.d]),
                    np.ascontiguousarray(Ub[rows, :, : g.m]),
                )
            start += g.k
    stacked_x = [by_group[id(g)][0] for g in problem.groups]
    stacked_u = [by_group[id(g)][1] for g in problem.groups]
    for g, Xg, Ug in zip(problem.groups, stacked_x, stacked_u, strict=True):
        for j, i in enumerate(g.index.tolist()):
            states[i] = Xg[j]
            inputs[i] = Ug[j]
    return NewtonSolution(
        states=states,
        inputs=inputs,
        prices=pt.lam,
        status="optimal",
        iterations=it,
        evaluations=dual.evaluations,
        residual=res / scale,
        dual_value=pt.value,
        seconds=time.perf_counter() - t0,
        passes=passes,
        stacked=(stacked_x, stacked_u),
        rounding_floor=floor.stopped,
    )


class _Floor:
    """The iterates of a Newton run inside the rounding floor's band (:data:`FLOOR_FACTOR`).

    An iterate is in the band when its KKT residual is at most ``band`` (FLOOR_FACTOR × the
    target) and at most ``relative_band`` of each interval's own scale.  The run has stalled
    there when :data:`FLOOR_ITERATIONS` consecutive iterates since it entered the band brought no
    residual in the band below RESIDUAL_DECREASE × the best so far; it then stops at the best
    iterate of the band (the lowest residual), which is what double precision allows.  An iterate
    the run wanders to outside the band (a step accepted within the noise of d) counts as one more
    without a new best, and the band's best is kept: forgetting the band there let runs wander in
    and out of it for long (ill-conditioned agents of tests/solver/markets.py, seeds 40 and 60:
    247 and 313 evaluations on the numpy kernels, 67 and 170 now; the audit's classes and those
    agents, 800 markets: 2 % fewer evaluations in all).
    """

    def __init__(self, band: float, relative_band: float) -> None:
        self.band = band
        self.relative_band = relative_band
        #: whether the run was stopped here (set by :func:`_solve_dual`)
        self.stopped = False
        self._best: tuple[_Point, FloatArray, float] | None = None
        self._mark = np.inf  # the residual a new best must beat by 1 / RESIDUAL_DECREASE
        self._since = 0

    @property
    def reached(self) -> bool:
        """Whether an iterate was in the band (and so there is a best one)."""
        return self._best is not None

    def stalled(self, pt: _Point, grad: FloatArray, res: float, relative: float) -> bool:
        """Record the iterate; True when the run has stalled in the band."""
        if res <= self.band and relative <= self.relative_band:
            if self._best is None or res < self._best[2]:
                self._best = (pt, grad, res)
            if res <= RESIDUAL_DECREASE * self._mark:
                self._mark, self._since = res, 0
                return False
        elif self._best is None:
            return False
        self._since += 1
        return self._since >= FLOOR_ITERATIONS

    def best(self) -> tuple[_Point, FloatArray, float]:
        """The band's iterate of the lowest KKT residual, where the run stops: (point, gradient, residual)."""
        assert self._best is not None
        self.stopped = True
        return self._best


def _bound_qp(
    M: FloatArray, rhs: FloatArray, lam: FloatArray, lo: FloatArray, hi: FloatArray, *, max_iter: int = 50
) -> FloatArray | None:
    """The maximiser lo ≤ y ≤ hi of the Newton model rhs'(y − λ) − (y − λ)'M(y − λ), or None.

    Equivalently min ½ y'Hy − b'y s.t. lo ≤ y ≤ hi with H = 2M, b = rhs + Hλ, solved by the
    primal-dual active-set method (a semismooth Newton method on its KKT system): with
    μ = Hy − b and z = y − μ / diag(H), the free set F = {t : lo_t < z_t < hi_t}, the upper set
    U = {t : z_t ≥ hi_t} and the lower set L (the rest, and every t with lo_t = hi_t);
    y_L = lo, y_U = hi, H_FF y_F = b_F − H_F,(L∪U) y_(L∪U), until (F, U) repeats (then μ_F = 0,
    μ_L ≥ 0, μ_U ≤ 0: the KKT conditions hold).  None if the sets have not settled.  With
    lo = 0, hi = ∞ this is the method for y ≥ 0.
    """
    b = rhs + 2.0 * (M @ lam)  # H = 2M, never formed
    dH = np.maximum(2.0 * np.diag(M), 1e-300)
    fixed = lo >= hi
    free = ((lam > lo) | (rhs > 0.0)) & ((lam < hi) | (rhs < 0.0)) & ~fixed
    upper = ~free & ~fixed & (lam >= hi)
    for _ in range(max_iter):
        y = np.where(upper, hi, lo)
        if np.any(free):
            bF = b[free]
            bound = ~free & (y != 0.0)
            if np.any(bound):
                bF = bF - 2.0 * (M[np.ix_(free, bound)] @ y[bound])
            y[free] = _reduced_newton(M[np.ix_(free, free)], bF)
        mu = 2.0 * (M @ y) - b
        z = y - mu / dH
        settled = (z > lo) & (z < hi) & ~fixed
        settled_upper = ~settled & ~fixed & (z >= hi)
        if np.array_equal(settled, free) and np.array_equal(settled_upper, upper):
            return _project(y, lo, hi)
        free, upper = settled, settled_upper
    return None


def _newton_step(dual: _Dual, pt: _Point, grad: FloatArray) -> _Point:
    """One Newton iteration from pt: the exact bound-constrained Newton model, then a safeguard.

    The step goes to the maximiser lo ≤ y ≤ hi of the quadratic model of d at λ (:func:`_bound_qp`),
    so the intervals where the balance binds are identified in one iteration, not one at
    a time.  First tried, at full length: the same model with the right-hand side of the
    balance written, at an interval still at its lower bound, as 1/Σ_i h_i(t) = 1/C(t), i.e.
    Σh (Σh / C − 1) in place of Σh − C (Newton on that equation), and at an interval already
    priced as (Σ_i h_i(t))^{-1/2} = C(t)^{-1/2}, i.e. 2 Σh (√(Σh / C) − 1) — demand falls
    steeply where supply is short, so these forms take far longer steps from a cold start.
    (On the step-rule battery, scripts/measure_step_rule.py, 72 markets: 395 evaluations
    against 415 with the square-root form everywhere and 384 with the reciprocal form
    everywhere; the latter stopped one grid market of the audit 1.2e-6 away from the
    reference's price, at an interval whose demand barely moves with the price.)  The step
    is kept only if it passes the Armijo test; otherwise the plain model's step is searched
    (it is an ascent direction: ∇d'D ≥ D'MD ≥ 0).  These forms are used only where demand exceeds supply
    (Σh > C) or the price is already above its lower bound (λ_t > lo_t); at a slack interval
    at its bound the plain imbalance Σh − C is used (the two agree to first order at Σh = C),
    so a step from λ = 0 does not price the intervals where supply is far above demand.
    Where C(t) ≤ 0 (an interval supplied only by the grid) these forms are undefined
    and the plain imbalance is used there too.  If neither yields a step,
    Bertsekas' projected Newton step with the ε-active set
    A = {t : λ_t ≤ lo_t + ε, ∂d/∂λ_t < 0} ∪ {t : λ_t ≥ hi_t − ε, ∂d/∂λ_t > 0} is searched.
    """
    lam = pt.lam
    lo, hi = dual.lo, dual.hi
    C = dual.C
    M = dual.hessian(pt)
    everywhere = np.ones(lam.shape, dtype=bool)
    demand = np.maximum(grad + C, 0.0)
    # the reciprocal form where an interval is about to be priced, the square-root form where
    # it is priced; at a slack interval (demand below supply at the lower bound) the plain
    # imbalance, which resists pricing it by the full C − Σh where the others offer ~Σh
    priced = ((grad > 0.0) | (lam > lo)) & (C > 0.0)
    C_safe = np.where(priced, C, 1.0)
    ratio = demand / C_safe
    first = np.where(lam > lo, 2.0 * demand * (np.sqrt(ratio) - 1.0), demand * (ratio - 1.0))
    first = np.where(priced, first, grad)
    for rhs, halvings in ((first, 0), (grad, 60)):
        y = _bound_qp(M, rhs, lam, lo, hi)
        if y is not None:
            trial = _armijo(dual, pt, grad, y - lam, everywhere, halvings=halvings)
            if trial is not None:
                return trial
    # safeguard: Bertsekas' projected Newton step (1982)
    dM = np.maximum(np.diag(M), 1e-300)
    scaled = _project(lam + grad / (2.0 * dM), lo, hi) - lam
    eps = min(float(np.max(np.abs(scaled))), 1e-3 * max(1.0, float(np.max(lam))))
    active = ((lam <= lo + eps) & (grad < 0.0)) | ((lam >= hi - eps) & (grad > 0.0)) | (lo >= hi)
    free = ~active
    direction = np.empty_like(lam)
    direction[active] = grad[active] / (2.0 * dM[active])
    direction[free] = _reduced_newton(M[np.ix_(free, free)], grad[free])
    trial = _armijo(dual, pt, grad, direction, free, halvings=60)
    if trial is None:
        raise NumericalError(
            "the dual line search found no ascent step (the Hessian or gradient is inaccurate at this λ)",
            status="line_search_failed",
        )
    return trial


def _armijo(
    dual: _Dual, pt: _Point, grad: FloatArray, direction: FloatArray, free: NDArray[np.bool_], *, halvings: int
) -> _Point | None:
    """Armijo search on the projection arc λ(α) = P(λ + α D) onto the box, α = 1, ½, … (Bertsekas 1982).

    Accepts d(λ(α)) − d(λ) ≥ σ [α ∇d_F'D_F + ∇d_A'(λ(α) − λ)_A] − (rounding allowance on d).

    When the predicted increase is below the noise level of d (``VALUE_NOISE`` of its terms'
    size) the value cannot decide: the step is then accepted if d did not fall by more than
    that noise and the iterate comes nearer the stopping test — its KKT residual (exact where d
    is not) falls by ``RESIDUAL_DECREASE``, or its distance from the test (:meth:`_Dual.distance`,
    each interval's relative residual included) does.  (Without the second, the audit's cond(R)
    ~1e8 market, seed 3, stayed on the numpy kernels at 1e-10 of max C overall but 3e-5 of one
    small interval's own scale: the full Newton step that brought that interval to 5e-10 raised
    the overall residual to 1.5e-10, and was refused.)
    """
    lam = pt.lam
    alpha = 1.0
    res, relative = dual.residuals(pt)
    distance = dual.distance(res, relative)
    for _ in range(halvings + 1):
        trial = _project(lam + alpha * direction, dual.lo, dual.hi)
        step = trial - lam
        predicted = alpha * float(grad[free] @ direction[free]) + float(grad[~free] @ step[~free])
        if not np.any(step) or predicted <= 0.0:
            return None
        new = dual.at(trial)
        size = max(pt.scale, new.scale)
        if new.value - pt.value >= ARMIJO * predicted - ROUNDING * size:
            return new
        noise = VALUE_NOISE * size
        if predicted <= noise and new.value - pt.value >= -noise:
            new_grad = dual.primal(new)
            if np.all(np.isfinite(new_grad)):
                new_res, new_relative = dual.residuals(new)
                if new_res <= RESIDUAL_DECREASE * res or (
                    dual.distance(new_res, new_relative) <= RESIDUAL_DECREASE * distance
                ):
                    return new
        alpha *= 0.5
    return None
