"""Today's (issue 15, before round 2) engine kernels, kept verbatim as the reference for the new ones.

Agents on a leading axis (array-of-structures): stacks (k, a, b) multiplied with batched
``@``; the Hessian by the plain O(T² d²) forward recursion of the engine's module docstring.
Tests compare the structure-of-arrays kernels of :mod:`solver.engine` against these.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from solver.lq import Group
from solver.model import FloatArray


def mv(M: FloatArray, v: FloatArray) -> FloatArray:
    """Batched matrix-vector product M @ v for M (k, a, b), v (k, b) (einsum beats matmul here)."""
    return np.asarray(np.einsum("kij,kj->ki", M, v))


_SIGN2 = np.array([[1.0, -1.0], [-1.0, 1.0]])


def spd_inverse(S: FloatArray) -> FloatArray:
    """Inverse of a stack (k, m, m) of symmetric positive definite matrices.

    Closed form (adjugate over determinant) for m ≤ 2: the batched LAPACK call costs about
    1 µs per matrix, the closed form a few numpy calls for the whole stack.
    """
    m = S.shape[-1]
    if m == 1:
        return 1.0 / S
    if m == 2:
        det = S[:, 0, 0] * S[:, 1, 1] - S[:, 0, 1] * S[:, 1, 0]
        return np.asarray(S[:, ::-1, ::-1] * (_SIGN2 / det[:, None, None]))
    return np.asarray(np.linalg.inv(0.5 * (S + S.mT)))


@dataclass(frozen=True, eq=False)
class Data:
    """One group's matrices, with the time-varying data time-major."""

    group: Group
    A: FloatArray  # (k, d, d)
    B: FloatArray  # (k, d, m)
    At: FloatArray
    Bt: FloatArray
    BA: FloatArray  # (k, d, m + 1 + d): [B, 0, A], so B'P·BA gives B'PB and B'PA in one product
    g: FloatArray  # (T, k, m)
    linear: bool

    @classmethod
    def of(cls, group: Group) -> Data:
        return cls(
            group=group,
            A=group.A,
            B=group.B,
            At=np.ascontiguousarray(group.A.mT),
            Bt=np.ascontiguousarray(group.B.mT),
            BA=np.concatenate([group.B, np.zeros((group.k, group.d, 1)), group.A], axis=2),
            g=np.ascontiguousarray(np.swapaxes(group.g, 0, 1)),
            linear=group.has_linear,
        )


@dataclass(eq=False)
class Gains:
    """Riccati solution of one group at fixed λ: u(t) = K_t x(t) + k_t, value x0'P0x0 + 2p0'x0 + r0."""

    K: FloatArray  # (T, k, m, d)
    kff: FloatArray  # (T, k, m)
    Sinv: FloatArray  # (T, k, m, m) S_t⁻¹
    Acl: FloatArray  # (T, k, d, d) A + B K_t
    value: FloatArray  # (k,) J_i(λ)


def backward(D: Data, lam: FloatArray) -> Gains:
    """Backward Riccati recursion (eq. ``eq_p``) with the linear term λ_t g(t), and J_i(λ).

    P_T = Q_T, p_T = q_T, r_T = 0; S_t = R + λ_t H + B'P_{t+1}B, K_t = −S_t⁻¹B'P_{t+1}A,
    k_t = −S_t⁻¹(B'p_{t+1} + λ_t g(t)), P_t = Q + A'P_{t+1}(A + BK_t),
    p_t = (A + BK_t)'p_{t+1} + λ_t K_t'g(t), r_t = r_{t+1} − k_t'S_t k_t.
    """
    grp = D.group
    T = lam.shape[0]
    k, d, m = grp.k, grp.d, grp.m
    A, B, At, Bt, BA = D.A, D.B, D.At, D.Bt, D.BA
    K = np.empty((T, k, m, d))
    kff = np.empty((T, k, m))
    Sinv = np.empty((T, k, m, m))
    Acl = np.empty((T, k, d, d))
    Rlam = grp.R[None] + lam[:, None, None, None] * grp.H[None]  # R + λ_t H, (T, k, m, m)
    glam = lam[:, None, None] * D.g if D.linear else None  # λ_t g(t), (T, k, m)
    P = grp.QT.copy()
    p = grp.qT.copy()
    r = np.zeros(k)
    for t in range(T - 1, -1, -1):
        BtPBA = (Bt @ P) @ BA  # [B'PB, 0, B'PA]
        Si = spd_inverse(Rlam[t] + BtPBA[:, :, :m])
        rhs = np.einsum("kij,kj->ki", Bt, p)
        if glam is not None:
            rhs += glam[t]
        BtPBA[:, :, m] = rhs  # reuse the buffer: [rhs, B'PA]
        sol = Si @ BtPBA[:, :, m:]  # S⁻¹[rhs, B'PA] = −[k_t, K_t]
        r -= np.einsum("ki,ki->k", sol[:, :, 0], rhs)
        Kt = np.negative(sol[:, :, 1:], out=K[t])
        Ac = np.subtract(A, B @ sol[:, :, 1:], out=Acl[t])
        Y = At @ (P @ Ac)
        P = grp.Q + 0.5 * (Y + Y.mT)  # Q + A'P(A + BK), symmetrised
        p = np.einsum("kji,kj->ki", Ac, p)
        if glam is not None:
            p += np.einsum("kji,kj->ki", Kt, glam[t])
        np.negative(sol[:, :, 0], out=kff[t])
        Sinv[t] = Si
    x0 = grp.x0
    value = np.einsum("ki,kij,kj->k", x0, P, x0) + 2.0 * np.einsum("ki,ki->k", p, x0) + r
    return Gains(K=K, kff=kff, Sinv=Sinv, Acl=Acl, value=value)


def rollout(D: Data, G: Gains) -> tuple[FloatArray, FloatArray]:
    """States X (T+1, k, d) and inputs U (T, k, m) under u(t) = K_t x(t) + k_t."""
    grp = D.group
    T = G.K.shape[0]
    X = np.empty((T + 1, grp.k, grp.d))
    U = np.empty((T, grp.k, grp.m))
    X[0] = grp.x0
    for t in range(T):
        U[t] = mv(G.K[t], X[t]) + G.kff[t]
        X[t + 1] = mv(G.Acl[t], X[t]) + mv(D.B, G.kff[t])
    return X, U


def resource(D: Data, U: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Σ over the group's agents of h_i(t) = u'Hu + 2g'u + ū'Hū, and w_t = Hu + g: ((T,), (T, k, m))."""
    HU = D.group.H @ U.transpose(1, 2, 0)  # (k, m, T)
    W = HU.transpose(2, 0, 1) + D.g
    h = np.einsum("tki,tki->t", U, W + D.g) + D.group.c0.sum(axis=0)
    return np.asarray(h), np.asarray(W)


def hessian(D: Data, G: Gains, W: FloatArray) -> FloatArray:
    """Σ over the group's agents of M_i (T×T), with ∇²d = −2 Σ_i M_i (see the module docstring)."""
    grp = D.group
    T = G.K.shape[0]
    k, d = grp.k, grp.d
    B, Bt = D.B, D.Bt
    M = np.zeros((T, T))
    N = np.zeros((k, d, d))
    Qb = np.zeros((k, d, T))  # column s holds Φ(t, s+1) a_s for s < t
    Qn = np.zeros((k, d, T))
    C = np.einsum("tkji,tkj->tki", G.K, W)  # c_t = K_t'w_t
    Siw = np.einsum("tkij,tkj->tki", G.Sinv, W)  # S_t⁻¹ w_t
    BSiw = B @ Siw.transpose(1, 2, 0)  # B S_t⁻¹ w_t, (k, d, T)
    M[np.arange(T), np.arange(T)] = np.einsum("tki,tki->t", W, Siw)
    for t in range(T):
        c = C[t]
        Acl = G.Acl[t]
        if t > 0:
            M[:t, t] = c.reshape(-1) @ Qb.reshape(k * d, T)[:, :t]
            np.matmul(Acl, Qb[:, :, :t], out=Qn[:, :, :t])
            Qb, Qn = Qn, Qb
        Nc = np.einsum("kij,kj->ki", N, c)
        M[t, t] += float(np.vdot(c, Nc))
        Qb[:, :, t] = np.einsum("kij,kj->ki", Acl, Nc) + BSiw[:, :, t]
        if t + 1 < T:
            N = (Acl @ N) @ Acl.mT + (B @ G.Sinv[t]) @ Bt
    iu = np.triu_indices(T, 1)
    M[iu[1], iu[0]] = M[iu]
    return M
