"""The interior engine's Riccati sweeps compiled with numba (the ``microclear[fast]`` extra).

The same recursions as :func:`solver.interior_system.factor`, :func:`solver.interior_system.solve` and
:func:`solver.interior_system.schur` on the structure-of-arrays layout of :mod:`solver._compiled`
(every array has the k agents on its last, contiguous axis), written as explicit loops whose
innermost runs over the agents.  The numpy functions stay the reference (tests compare the
two); :mod:`solver.interior` picks these when :func:`solver.kernels.compiled_kernels` is true.
Each small S_t is inverted by its Cholesky factor (S_t = W_u + BᵀP_{t+1}B is SPD: W_u ≻ 0).
"""

# mypy: ignore-errors

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True, error_model="numpy")
def factor(A, Bf, Wu, Wx, Si, K, L, P):  # type: ignore[no-untyped-def]
    """Backward Riccati: P_T = W_x(T), S_t = W_u(t) + BᵀP_{t+1}B, L_t = BᵀP_{t+1}A, K_t = S_t⁻¹L_t,
    P_t = W_x(t) + AᵀP_{t+1}A − L_tᵀK_t.  A (d, d, k); Bf (T, d, m, k); Wu (T, m, m, k); Wx (T, d, d, k)
    (row t: x(t+1)); out Si (T, m, m, k) = S_t⁻¹, K, L (T, m, d, k), P (T, d, d, k) = P_{t+1}.
    Returns False if some S_t is not positive definite."""
    T, d, m, k = Bf.shape
    Pc = np.empty((d, d, k))
    BtP = np.empty((m, d, k))
    St = np.empty((m, m, k))
    Lc = np.empty((m, m, k))
    AP = np.empty((d, d, k))
    for a in range(d):
        for b in range(d):
            for j in range(k):
                Pc[a, b, j] = Wx[T - 1, a, b, j]
    for t in range(T - 1, -1, -1):
        for a in range(d):
            for b in range(d):
                for j in range(k):
                    P[t, a, b, j] = Pc[a, b, j]
        # BtP = Bᵀ P
        for a in range(m):
            for b in range(d):
                for j in range(k):
                    BtP[a, b, j] = 0.0
                for c in range(d):
                    for j in range(k):
                        BtP[a, b, j] += Bf[t, c, a, j] * Pc[c, b, j]
        # S = Wu + BtP B
        for a in range(m):
            for b in range(m):
                for j in range(k):
                    St[a, b, j] = Wu[t, a, b, j]
                for c in range(d):
                    for j in range(k):
                        St[a, b, j] += BtP[a, c, j] * Bf[t, c, b, j]
        # L = BtP A
        for a in range(m):
            for b in range(d):
                for j in range(k):
                    L[t, a, b, j] = 0.0
                for c in range(d):
                    for j in range(k):
                        L[t, a, b, j] += BtP[a, c, j] * A[c, b, j]
        # Cholesky S = Lc Lcᵀ (symmetrised), then S⁻¹ column by column
        for a in range(m):
            for b in range(a + 1):
                for j in range(k):
                    s = 0.5 * (St[a, b, j] + St[b, a, j])
                    for c in range(b):
                        s -= Lc[a, c, j] * Lc[b, c, j]
                    if a == b:
                        if not s > 0.0:
                            return False
                        Lc[a, a, j] = np.sqrt(s)
                    else:
                        Lc[a, b, j] = s / Lc[b, b, j]
        for col in range(m):
            for j in range(k):
                # forward: Lc y = e_col; backward: Lcᵀ z = y; z is column col of S⁻¹
                for a in range(m):
                    s = 1.0 if a == col else 0.0
                    for c in range(a):
                        s -= Lc[a, c, j] * Si[t, c, col, j]
                    Si[t, a, col, j] = s / Lc[a, a, j]
                for a in range(m - 1, -1, -1):
                    s = Si[t, a, col, j]
                    for c in range(a + 1, m):
                        s -= Lc[c, a, j] * Si[t, c, col, j]
                    Si[t, a, col, j] = s / Lc[a, a, j]
        # K = S⁻¹ L
        for a in range(m):
            for b in range(d):
                for j in range(k):
                    K[t, a, b, j] = 0.0
                for c in range(m):
                    for j in range(k):
                        K[t, a, b, j] += Si[t, a, c, j] * L[t, c, b, j]
        if t > 0:
            # P_t = Wx(t−1 row) + AᵀPA − LᵀK
            for a in range(d):
                for b in range(d):
                    for j in range(k):
                        AP[a, b, j] = 0.0
                    for c in range(d):
                        for j in range(k):
                            AP[a, b, j] += A[c, a, j] * Pc[c, b, j]
            for a in range(d):
                for b in range(d):
                    for j in range(k):
                        v = Wx[t - 1, a, b, j]
                        for c in range(d):
                            v += AP[a, c, j] * A[c, b, j]
                        for c in range(m):
                            v -= L[t, c, a, j] * K[t, c, b, j]
                        St_ab = v
                        Pc[a, b, j] = St_ab
            for a in range(d):
                for b in range(a):
                    for j in range(k):
                        v = 0.5 * (Pc[a, b, j] + Pc[b, a, j])
                        Pc[a, b, j] = v
                        Pc[b, a, j] = v
    return True


@numba.njit(cache=True, error_model="numpy")
def solve(A, Bf, Si, K, L, P, rho_u, rho_x, c, affine, du, dx):  # type: ignore[no-untyped-def]
    """One right-hand side of the step's LQ (:func:`solver.interior_system.solve`): rho_u (T, m, k), rho_x (T, d, k),
    c (T, d, k) the dynamics' residual (used when ``affine``); out du (T, m, k), dx (T, d, k) = Δx(1..T)."""
    T, d, m, k = Bf.shape
    p = np.empty((d, k))
    q = np.empty((d, k))
    r = np.empty((m, k))
    kap = np.empty((T, m, k))
    x = np.zeros((d, k))
    xn = np.empty((d, k))
    for a in range(d):
        for j in range(k):
            p[a, j] = rho_x[T - 1, a, j]
    for t in range(T - 1, -1, -1):
        if affine:
            for a in range(d):
                for j in range(k):
                    v = p[a, j]
                    for b in range(d):
                        v += P[t, a, b, j] * c[t, b, j]
                    q[a, j] = v
            for a in range(d):
                for j in range(k):
                    p[a, j] = q[a, j]
        for a in range(m):
            for j in range(k):
                v = rho_u[t, a, j]
                for b in range(d):
                    v += Bf[t, b, a, j] * p[b, j]
                r[a, j] = v
        for a in range(m):
            for j in range(k):
                v = 0.0
                for b in range(m):
                    v += Si[t, a, b, j] * r[b, j]
                kap[t, a, j] = v
        if t > 0:
            for a in range(d):
                for j in range(k):
                    v = rho_x[t - 1, a, j]
                    for b in range(d):
                        v += A[b, a, j] * p[b, j]
                    for b in range(m):
                        v -= L[t, b, a, j] * kap[t, b, j]
                    q[a, j] = v
            for a in range(d):
                for j in range(k):
                    p[a, j] = q[a, j]
    for t in range(T):
        for a in range(m):
            for j in range(k):
                v = -kap[t, a, j]
                for b in range(d):
                    v -= K[t, a, b, j] * x[b, j]
                du[t, a, j] = v
        for a in range(d):
            for j in range(k):
                v = 0.0
                for b in range(d):
                    v += A[a, b, j] * x[b, j]
                for b in range(m):
                    v += Bf[t, a, b, j] * du[t, b, j]
                if affine:
                    v += c[t, a, j]
                xn[a, j] = v
        for a in range(d):
            for j in range(k):
                x[a, j] = xn[a, j]
                dx[t, a, j] = xn[a, j]


@numba.njit(cache=True, error_model="numpy")
def schur(A, Bf, Si, K, L, J, out):  # type: ignore[no-untyped-def]
    """out[t, τ] = −Σ_agents J(t)·Δu^{(τ)}(t), Δu^{(τ)} the step's response to J(τ) at t = τ alone
    (:func:`solver.interior_system.schur`); J (T, m, k); out (T, T), overwritten.  The matrix is symmetric
    (the step's LQ is), so each response is followed forward to t = τ only and mirrored."""
    T, d, m, k = Bf.shape
    p = np.empty((d, k))
    q = np.empty((d, k))
    r = np.empty((m, k))
    kap = np.empty((T, m, k))
    x = np.empty((d, k))
    xn = np.empty((d, k))
    du = np.empty((m, k))
    for t in range(T):
        for s in range(T):
            out[t, s] = 0.0
    for tau in range(T):
        # backward: only t ≤ τ carries the right-hand side
        for a in range(m):
            for j in range(k):
                v = 0.0
                for b in range(m):
                    v += Si[tau, a, b, j] * J[tau, b, j]
                kap[tau, a, j] = v
        for a in range(d):
            for j in range(k):
                v = 0.0
                for b in range(m):
                    v -= L[tau, b, a, j] * kap[tau, b, j]
                p[a, j] = v
        for t in range(tau - 1, -1, -1):
            for a in range(m):
                for j in range(k):
                    v = 0.0
                    for b in range(d):
                        v += Bf[t, b, a, j] * p[b, j]
                    r[a, j] = v
            for a in range(m):
                for j in range(k):
                    v = 0.0
                    for b in range(m):
                        v += Si[t, a, b, j] * r[b, j]
                    kap[t, a, j] = v
            if t > 0:
                for a in range(d):
                    for j in range(k):
                        v = 0.0
                        for b in range(d):
                            v += A[b, a, j] * p[b, j]
                        for b in range(m):
                            v -= L[t, b, a, j] * kap[t, b, j]
                        q[a, j] = v
                for a in range(d):
                    for j in range(k):
                        p[a, j] = q[a, j]
        # forward to t = τ (the entries t > τ are the mirror of column t's)
        for a in range(d):
            for j in range(k):
                x[a, j] = 0.0
        for t in range(tau + 1):
            total = 0.0
            for a in range(m):
                for j in range(k):
                    v = -kap[t, a, j]
                    for b in range(d):
                        v -= K[t, a, b, j] * x[b, j]
                    du[a, j] = v
                    total -= J[t, a, j] * v
            out[t, tau] += total
            if t < tau:
                for a in range(d):
                    for j in range(k):
                        v = 0.0
                        for b in range(d):
                            v += A[a, b, j] * x[b, j]
                        for b in range(m):
                            v += Bf[t, a, b, j] * du[b, j]
                        xn[a, j] = v
                for a in range(d):
                    for j in range(k):
                        x[a, j] = xn[a, j]
    for tau in range(T):
        for t in range(tau + 1, T):
            out[t, tau] = out[tau, t]


def warm() -> None:
    """Compile :func:`factor`, :func:`solve` and :func:`schur` (or load them from numba's persistent cache)
    on a tiny problem: one agent, d = m = 1, T = 2."""
    T, d, m, k = 2, 1, 1, 1
    A = np.ones((d, d, k))
    Bf = np.ones((T, d, m, k))
    Wu = np.ones((T, m, m, k))
    Wx = np.ones((T, d, d, k))
    Si = np.empty((T, m, m, k))
    K = np.empty((T, m, d, k))
    L = np.empty((T, m, d, k))
    P = np.empty((T, d, d, k))
    factor(A, Bf, Wu, Wx, Si, K, L, P)
    rho_u = np.ones((T, m, k))
    rho_x = np.ones((T, d, k))
    solve(A, Bf, Si, K, L, P, rho_u, rho_x, np.zeros((T, d, k)), True, np.empty((T, m, k)), np.empty((T, d, k)))
    schur(A, Bf, Si, K, L, rho_u, np.empty((T, T)))
