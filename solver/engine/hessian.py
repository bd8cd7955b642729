"""One agent group's sweeps at fixed prices, vectorised over its agents (structure of arrays, time-major
(T, ..., k) with the k agents on the last, contiguous axis): the backward Riccati recursion with
d(λ)'s value, the rollout of the schedules, the resources h_i(t), and the blocked Hessian recursion
of the package docstring (:mod:`solver.engine`) — in numpy and by the compiled kernels."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..kernels import compiled_kernels, compiled_module, einsum, kernel_array, soa
from ..lq import Group
from ..model import FloatArray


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
    kernels = compiled_module()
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
    kernels = compiled_module()
    assert kernels is not None
    kernels.hessian_upper(G.K, W, G.Sinv, D.B, G.Acl, M, block)


def _rollout_compiled(D: _Data, G: _Gains) -> tuple[FloatArray, FloatArray]:
    """:func:`_rollout` by the compiled kernel of :mod:`solver._compiled`."""
    kernels = compiled_module()
    assert kernels is not None
    T = G.K.shape[0]
    X = np.empty((T + 1, D.group.d, D.group.k))
    U = np.empty((T, D.group.m, D.group.k))
    kernels.rollout(D.x0, G.K, G.kff, G.Acl, D.B, X, U)
    return X, U
