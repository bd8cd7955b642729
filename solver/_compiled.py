"""The engine's structure-of-arrays kernels compiled with numba (the ``microclear[fast]`` extra).

The same recursions as :func:`solver.engine._backward` and :func:`solver.engine._rollout` on the
same layout (every array has the k agents on its last, contiguous axis), written as explicit
loops whose innermost runs over the agents so that LLVM vectorises them.  The numpy kernels
stay the reference (tests compare the two); :mod:`solver.engine` picks these when numba is
installed (``MICROCLEAR_KERNELS=numpy`` turns them off).  ``error_model="numpy"``: a division by
zero gives inf or nan as in numpy (the engine then reports ``non_finite``), never a Python
ZeroDivisionError out of a kernel.  Compiled once into numba's
persistent cache (``cache=True``) and loaded by :func:`solver.certificate.warm_kernels`, which the
worker calls when it starts.
"""

# mypy: ignore-errors

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, error_model="numpy")
def matmul(X, Y, out):  # type: ignore[no-untyped-def]
    """out = XY for every agent: (a, c, k)·(c, b, k) → (a, b, k), summed over c = 0, 1, … in order."""
    na, nc, k = X.shape
    nb = Y.shape[1]
    for a in range(na):
        for b in range(nb):
            for j in range(k):
                out[a, b, j] = 0.0
            for c in range(nc):
                for j in range(k):
                    out[a, b, j] += X[a, c, j] * Y[c, b, j]


@numba.njit(cache=True, error_model="numpy")
def tmatmul(X, Y, out):  # type: ignore[no-untyped-def]
    """out = XᵀY for every agent: (c, a, k)·(c, b, k) → (a, b, k), summed over c in order."""
    nc, na, k = X.shape
    nb = Y.shape[1]
    for a in range(na):
        for b in range(nb):
            for j in range(k):
                out[a, b, j] = 0.0
            for c in range(nc):
                for j in range(k):
                    out[a, b, j] += X[c, a, j] * Y[c, b, j]


@numba.njit(cache=True, error_model="numpy")
def matvec(X, v, out):  # type: ignore[no-untyped-def]
    """out = Xv for every agent: (a, c, k)·(c, k) → (a, k), summed over c in order."""
    na, nc, k = X.shape
    for a in range(na):
        for j in range(k):
            out[a, j] = 0.0
        for c in range(nc):
            for j in range(k):
                out[a, j] += X[a, c, j] * v[c, j]


@numba.njit(cache=True, error_model="numpy")
def spd_inverse(S, out, L, Li):  # type: ignore[no-untyped-def]
    """S⁻¹ for a stack (m, m, k) of symmetric positive definite S, m ≥ 3, agents last:
    S⁻¹ = L⁻ᵀL⁻¹ from the Cholesky factor L of the symmetrised S (column by column) and L⁻¹
    by forward substitution, backward stable (:func:`solver.engine._spd_inverse` uses the
    batched LAPACK inverse there; they agree to rounding).  L and Li are work arrays."""
    m, _, k = S.shape
    acc = np.empty(k)
    for j in range(m):
        for a in range(k):
            acc[a] = S[j, j, a]
        for c in range(j):
            for a in range(k):
                acc[a] -= L[j, c, a] * L[j, c, a]
        for a in range(k):
            L[j, j, a] = np.sqrt(acc[a])
        for i in range(j + 1, m):
            for a in range(k):
                acc[a] = 0.5 * (S[i, j, a] + S[j, i, a])
            for c in range(j):
                for a in range(k):
                    acc[a] -= L[i, c, a] * L[j, c, a]
            for a in range(k):
                L[i, j, a] = acc[a] / L[j, j, a]
    for i in range(m):
        for a in range(k):
            Li[i, i, a] = 1.0 / L[i, i, a]
        for j in range(i):
            for a in range(k):
                acc[a] = L[i, j, a] * Li[j, j, a]
            for c in range(j + 1, i):
                for a in range(k):
                    acc[a] += L[i, c, a] * Li[c, j, a]
            for a in range(k):
                Li[i, j, a] = -acc[a] * Li[i, i, a]
    for i in range(m):
        for j in range(i + 1):
            for a in range(k):
                acc[a] = Li[i, i, a] * Li[i, j, a]
            for c in range(i + 1, m):
                for a in range(k):
                    acc[a] += Li[c, i, a] * Li[c, j, a]
            for a in range(k):
                out[i, j, a] = acc[a]
                out[j, i, a] = acc[a]


@numba.njit(cache=True, error_model="numpy")
def backward(A, B, Q, QT, qT, R, H, g, x0, lam, linear, K, kff, Sinv, Acl, value):  # type: ignore[no-untyped-def]
    """:func:`solver.engine._backward` compiled: the same recursion, inner loops over the agents."""
    d, _, k = A.shape
    m = B.shape[1]
    T = lam.shape[0]
    P = QT.copy()
    p = qT.copy()
    r = np.zeros(k)
    BtP = np.empty((m, d, k))
    S = np.empty((m, m, k))
    BtPA = np.empty((m, d, k))
    rhs = np.empty((m, k))
    PAc = np.empty((d, d, k))
    Pn = np.empty((d, d, k))
    pn = np.empty((d, k))
    Lw = np.zeros((m, m, k))
    Liw = np.zeros((m, m, k))
    for t in range(T - 1, -1, -1):
        lt = lam[t]
        Si = Sinv[t]
        Kt = K[t]
        Ac = Acl[t]
        for i in range(m):
            for b in range(d):
                for j in range(k):
                    BtP[i, b, j] = B[0, i, j] * P[0, b, j]
                for a in range(1, d):
                    for j in range(k):
                        BtP[i, b, j] += B[a, i, j] * P[a, b, j]
        for i in range(m):
            for l in range(m):
                for j in range(k):
                    S[i, l, j] = R[i, l, j] + lt * H[i, l, j]
                for b in range(d):
                    for j in range(k):
                        S[i, l, j] += BtP[i, b, j] * B[b, l, j]
            for l in range(d):
                for j in range(k):
                    BtPA[i, l, j] = 0.0
                for b in range(d):
                    for j in range(k):
                        BtPA[i, l, j] += BtP[i, b, j] * A[b, l, j]
            for j in range(k):
                rhs[i, j] = lt * g[t, i, j] if linear else 0.0
            for a in range(d):
                for j in range(k):
                    rhs[i, j] += B[a, i, j] * p[a, j]
        if m == 1:
            for j in range(k):
                Si[0, 0, j] = 1.0 / S[0, 0, j]
        elif m == 2:
            for j in range(k):
                bb = 0.5 * (S[0, 1, j] + S[1, 0, j])
                idet = 1.0 / (S[0, 0, j] * S[1, 1, j] - bb * bb)
                Si[0, 0, j] = S[1, 1, j] * idet
                Si[1, 1, j] = S[0, 0, j] * idet
                Si[0, 1, j] = -bb * idet
                Si[1, 0, j] = -bb * idet
        else:
            spd_inverse(S, Si, Lw, Liw)
        for i in range(m):
            for j in range(k):
                kff[t, i, j] = 0.0
            for l in range(m):
                for j in range(k):
                    kff[t, i, j] -= Si[i, l, j] * rhs[l, j]
            for j in range(k):
                r[j] += kff[t, i, j] * rhs[i, j]
            for b in range(d):
                for j in range(k):
                    Kt[i, b, j] = 0.0
                for l in range(m):
                    for j in range(k):
                        Kt[i, b, j] -= Si[i, l, j] * BtPA[l, b, j]
        for a in range(d):
            for b in range(d):
                for j in range(k):
                    Ac[a, b, j] = A[a, b, j]
                for i in range(m):
                    for j in range(k):
                        Ac[a, b, j] += B[a, i, j] * Kt[i, b, j]
        matmul(P, Ac, PAc)
        tmatmul(A, PAc, Pn)
        for a in range(d):
            for b in range(d):
                for j in range(k):
                    P[a, b, j] = Q[a, b, j] + 0.5 * (Pn[a, b, j] + Pn[b, a, j])
            for j in range(k):
                pn[a, j] = 0.0
            for c in range(d):
                for j in range(k):
                    pn[a, j] += Ac[c, a, j] * p[c, j]
            if linear:
                for i in range(m):
                    for j in range(k):
                        pn[a, j] += lt * Kt[i, a, j] * g[t, i, j]
        p[:, :] = pn
    for j in range(k):
        v = r[j]
        for a in range(d):
            v += 2.0 * p[a, j] * x0[a, j]
            for b in range(d):
                v += x0[a, j] * P[a, b, j] * x0[b, j]
        value[j] = v


@numba.njit(cache=True, error_model="numpy")
def rollout(x0, K, kff, Acl, B, X, U):  # type: ignore[no-untyped-def]
    """:func:`solver.engine._rollout` compiled: X (T+1, d, k), U (T, m, k) under u = K_t x + k_t."""
    T, m, d, k = K.shape
    X[0] = x0
    for t in range(T):
        for i in range(m):
            for j in range(k):
                U[t, i, j] = kff[t, i, j]
            for b in range(d):
                for j in range(k):
                    U[t, i, j] += K[t, i, b, j] * X[t, b, j]
        for a in range(d):
            for j in range(k):
                X[t + 1, a, j] = 0.0
            for b in range(d):
                for j in range(k):
                    X[t + 1, a, j] += Acl[t, a, b, j] * X[t, b, j]
            for i in range(m):
                for j in range(k):
                    X[t + 1, a, j] += B[a, i, j] * kff[t, i, j]


@numba.njit(cache=True, error_model="numpy")
def hessian_block(t0, t1, K, W, Sinv, B, Acl, N, q, M, diag, E, F):  # type: ignore[no-untyped-def]
    """One block t0 ≤ t < t1 of :func:`solver.engine._hessian` compiled, without its GEMM.

    In: the gains K_t, S_t⁻¹ (Sinv), A_cl(t), w_t (W) and N_{t0} (N, updated in place); the
    terms c_t = K_t'w_t, S_t⁻¹w_t and B S_t⁻¹ B' are formed interval by interval.
    Out: M_st for t0 ≤ s < t < t1, diag[t] = Σ_agents (c_t'N_t c_t + w_t'S_t⁻¹w_t), the rows
    q_s = Φ(t1, s+1) a_s for t0 ≤ s < t1, E_t = Φ(t, t0)'c_t and F = Φ(t1, t0).
    """
    T, m, d, k = K.shape
    tmp = np.empty((d, k))
    Nc = np.empty((d, k))
    c = np.empty((d, k))
    Siw = np.empty((m, k))
    BSi = np.empty((d, m, k))
    Fn = np.empty((d, d, k))
    part = np.empty(k)
    for a in range(d):
        for b in range(d):
            v = 1.0 if a == b else 0.0
            for j in range(k):
                F[a, b, j] = v
    for t in range(t0, t1):
        e = t - t0
        # c_t = K_t'w_t, S_t⁻¹w_t
        for b in range(d):
            for j in range(k):
                c[b, j] = 0.0
            for i in range(m):
                for j in range(k):
                    c[b, j] += K[t, i, b, j] * W[t, i, j]
        for j in range(k):
            part[j] = 0.0
        for i in range(m):
            for j in range(k):
                Siw[i, j] = 0.0
            for l in range(m):
                for j in range(k):
                    Siw[i, j] += Sinv[t, i, l, j] * W[t, l, j]
            for j in range(k):
                part[j] += W[t, i, j] * Siw[i, j]
        for i in range(d):
            for j in range(k):
                E[e, i, j] = 0.0
            for a in range(d):
                for j in range(k):
                    E[e, i, j] += F[a, i, j] * c[a, j]
        for s in range(t0, t):
            acc = 0.0
            for i in range(d):
                for j in range(k):
                    acc += q[s, i, j] * c[i, j]
            M[s, t] += acc
            matvec(Acl[t], q[s], tmp)
            q[s] = tmp
        for i in range(d):
            for j in range(k):
                Nc[i, j] = 0.0
            for b in range(d):
                for j in range(k):
                    Nc[i, j] += N[i, b, j] * c[b, j]
            for j in range(k):
                part[j] += c[i, j] * Nc[i, j]
        acc = 0.0
        for j in range(k):
            acc += part[j]
        diag[t] = acc
        # a_t = A_cl N_t c_t + B S_t⁻¹ w_t
        for i in range(d):
            for j in range(k):
                q[t, i, j] = 0.0
            for l in range(m):
                for j in range(k):
                    q[t, i, j] += B[i, l, j] * Siw[l, j]
            for b in range(d):
                for j in range(k):
                    q[t, i, j] += Acl[t, i, b, j] * Nc[b, j]
        if t + 1 < T:
            # N ← A_cl N A_cl' + B S⁻¹ B'  (Fn holds A_cl N, BSi B S⁻¹)
            matmul(Acl[t], N, Fn)
            for i in range(d):
                for l in range(m):
                    for j in range(k):
                        BSi[i, l, j] = 0.0
                    for r in range(m):
                        for j in range(k):
                            BSi[i, l, j] += B[i, r, j] * Sinv[t, r, l, j]
            for i in range(d):
                for b in range(d):
                    for j in range(k):
                        N[i, b, j] = 0.0
                    for l in range(m):
                        for j in range(k):
                            N[i, b, j] += BSi[i, l, j] * B[b, l, j]
                    for cc in range(d):
                        for j in range(k):
                            N[i, b, j] += Fn[i, cc, j] * Acl[t, b, cc, j]
        # F ← A_cl(t) F
        matmul(Acl[t], F, Fn)
        F[:] = Fn


@numba.njit(cache=True, error_model="numpy")
def transport(F, q, t0):  # type: ignore[no-untyped-def]
    """q_s ← F q_s for s < t0 (the stored rows moved to the next block by F = Φ(t1, t0))."""
    d, _, k = F.shape
    tmp = np.empty((d, k))
    for s in range(t0):
        matvec(F, q[s], tmp)
        q[s] = tmp


@numba.njit(cache=True, error_model="numpy")
def hessian_upper(K, W, Sinv, B, Acl, M, block):  # type: ignore[no-untyped-def]
    """Adds the upper triangle and diagonal of the group's Σ_i M_i to M (:func:`solver.engine._hessian_upper`):
    :func:`hessian_block` per block of ``block`` intervals, the entries across blocks one GEMM
    per block (BLAS through numba's np.dot), the stored rows moved on by :func:`transport`."""
    T, _, d, k = K.shape
    diag = np.empty(T)
    q = np.empty((T, d, k))
    N = np.zeros((d, d, k))
    F = np.empty((d, d, k))
    E = np.empty((block, d, k))
    for t0 in range(0, T, block):
        t1 = min(T, t0 + block)
        hessian_block(t0, t1, K, W, Sinv, B, Acl, N, q, M, diag, E, F)
        if t0 > 0:
            L = t1 - t0
            cross = np.dot(q[:t0].reshape(t0, d * k), E[:L].reshape(L, d * k).T)
            for s in range(t0):
                for t in range(L):
                    M[s, t0 + t] += cross[s, t]
            if t1 < T:
                transport(F, q, t0)
    for t in range(T):
        M[t, t] += diag[t]
