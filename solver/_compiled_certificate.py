"""The certificate's best response compiled with numba (the ``microclear[fast]`` extra).

The same recursion as :func:`solver.certificate._respond_group_numpy` on the same layout (every
array has the k agents on its last, contiguous axis), written as explicit loops whose innermost
runs over the agents so that LLVM vectorises them.  Like the numpy code it is another algebraic
form than the engine's (:mod:`solver._compiled`: S_t⁻¹ and P_t = Q + AᵀP_{t+1}A_cl): explicit
Cholesky factors L_t of S_t, forward and back substitution, the Joseph form of the update — the
certificate's independence from the engine is the point.  The numpy code stays the reference
(tests/solver/test_compiled_certificate.py compares the two); :mod:`solver.certificate` picks
this kernel when :func:`solver.kernels.compiled_kernels` is true.  Compiled once into numba's
persistent cache (``cache=True``) and loaded by :func:`warm`.  No fastmath: the sums keep their
order, so the result differs from numpy's by rounding only.
"""

# mypy: ignore-errors

from __future__ import annotations

import numba
import numpy as np

from ._compiled import matmul


@numba.njit(cache=True, error_model="numpy")
def respond(A, B, Q, R, H, QT, qT, x0, g, ubar, lam, linear, sensitivity, X, U, demand, sens):  # type: ignore[no-untyped-def]
    """One group's best responses at λ ≥ 0 into X (T+1, d, k), U (T, m, k), D_t and ∂D_t/∂λ_t sums
    (the latter only if ``sensitivity``; sens is left untouched otherwise).

    In: A (d, d, k), B (d, m, k), Q, Q_T (d, d, k), q_T (d, k), R, H (m, m, k), x(0) (d, k), g(t) and ū(t)
    (T, m, k), λ (T,), ``linear`` (whether g ≠ 0).  Backward (t = T−1, …, 0), with
    R_λ = R + λ_t H, from P_T = Q_T, p_T = q_T:

        S_t = R_λ + BᵀP_{t+1}B = L_t L_tᵀ                    (Cholesky, column by column)
        [K_t, k_t] = −L_t⁻ᵀ L_t⁻¹ [BᵀP_{t+1}A, Bᵀp_{t+1} + λ_t g(t)]
        A_cl = A + BK_t
        P_t = Q + K_tᵀR_λ K_t + A_clᵀP_{t+1}A_cl             (Joseph form, symmetrised)
        p_t = A_clᵀ(p_{t+1} + P_{t+1}B k_t) + K_tᵀ(R_λ k_t + λ_t g(t)).

    Forward from x(0): u(t) = K_t x(t) + k_t, x(t+1) = Ax(t) + Bu(t), w_t = H(u(t) + ū(t)),
    D_t = Σ_i (u(t) + ū(t))ᵀw_t, and with c_t = K_tᵀw_t, G_t = L_t⁻¹Bᵀ, N_0 = 0:

        |∂D_t/∂λ_t| = 2 Σ_i (c_tᵀN_t c_t + ‖L_t⁻¹w_t‖²),   N_{t+1} = A_cl N_t A_clᵀ + G_tᵀG_t.

    Returns False (outputs incomplete) when a pivot of S_t is not positive (or not a number),
    True otherwise.
    """
    d, _, k = A.shape
    m = B.shape[1]
    T = lam.shape[0]
    Ks = np.empty((T, m, d, k))
    kffs = np.empty((T, m, k))
    Ls = np.zeros((T, m, m, k))
    P = QT.copy()
    p = qT.copy()
    Rl = np.empty((m, m, k))
    PB = np.empty((d, m, k))
    S = np.empty((m, m, k))
    Ss = np.empty((m, m, k))
    rhs = np.empty((m, d + 1, k))
    Z = np.empty((m, d + 1, k))
    sol = np.empty((m, d + 1, k))
    Acl = np.empty((d, d, k))
    RK = np.empty((m, d, k))
    PAc = np.empty((d, d, k))
    Pn = np.empty((d, d, k))
    s1 = np.empty(k)
    s2 = np.empty(k)
    Rk = np.empty((m, k))
    q = np.empty((d, k))
    pn = np.empty((d, k))
    piv = np.empty(k)
    for t in range(T - 1, -1, -1):
        lt = lam[t]
        L = Ls[t]
        K = Ks[t]
        kff = kffs[t]
        for i in range(m):
            for l in range(m):
                for j in range(k):
                    Rl[i, l, j] = R[i, l, j] + lt * H[i, l, j]
        # P_{t+1}B
        for a in range(d):
            for i in range(m):
                for j in range(k):
                    PB[a, i, j] = 0.0
                for b in range(d):
                    for j in range(k):
                        PB[a, i, j] += P[a, b, j] * B[b, i, j]
        # S_t = R_λ + BᵀP_{t+1}B, then ½(S_t + S_tᵀ)
        for i in range(m):
            for l in range(m):
                for j in range(k):
                    S[i, l, j] = 0.0
                for a in range(d):
                    for j in range(k):
                        S[i, l, j] += B[a, i, j] * PB[a, l, j]
                for j in range(k):
                    S[i, l, j] = Rl[i, l, j] + S[i, l, j]
        for i in range(m):
            for l in range(m):
                for j in range(k):
                    Ss[i, l, j] = 0.5 * (S[i, l, j] + S[l, i, j])
        # L_t, column by column
        for c in range(m):
            for j in range(k):
                piv[j] = 0.0
            for e in range(c):
                for j in range(k):
                    piv[j] += L[c, e, j] * L[c, e, j]
            for j in range(k):
                piv[j] = Ss[c, c, j] - piv[j]
            for j in range(k):
                if not piv[j] > 0.0:
                    return False
            for j in range(k):
                L[c, c, j] = np.sqrt(piv[j])
            for i in range(c + 1, m):
                for j in range(k):
                    piv[j] = 0.0
                for e in range(c):
                    for j in range(k):
                        piv[j] += L[i, e, j] * L[c, e, j]
                for j in range(k):
                    L[i, c, j] = (Ss[i, c, j] - piv[j]) / L[c, c, j]
        # the right-hand side [BᵀP_{t+1}A, Bᵀp_{t+1} + λ_t g(t)]
        for i in range(m):
            for b in range(d):
                for j in range(k):
                    rhs[i, b, j] = 0.0
                for a in range(d):
                    for j in range(k):
                        rhs[i, b, j] += PB[a, i, j] * A[a, b, j]
            for j in range(k):
                rhs[i, d, j] = 0.0
            for a in range(d):
                for j in range(k):
                    rhs[i, d, j] += B[a, i, j] * p[a, j]
            if linear:
                for j in range(k):
                    rhs[i, d, j] += lt * g[t, i, j]
        # L Z = rhs, then L_tᵀ sol = Z
        for i in range(m):
            for b in range(d + 1):
                for j in range(k):
                    Z[i, b, j] = rhs[i, b, j]
                for e in range(i):
                    for j in range(k):
                        Z[i, b, j] -= L[i, e, j] * Z[e, b, j]
                for j in range(k):
                    Z[i, b, j] = Z[i, b, j] / L[i, i, j]
        for i in range(m - 1, -1, -1):
            for b in range(d + 1):
                for j in range(k):
                    sol[i, b, j] = Z[i, b, j]
                for e in range(i + 1, m):
                    for j in range(k):
                        sol[i, b, j] -= L[e, i, j] * sol[e, b, j]
                for j in range(k):
                    sol[i, b, j] = sol[i, b, j] / L[i, i, j]
        for i in range(m):
            for b in range(d):
                for j in range(k):
                    K[i, b, j] = -sol[i, b, j]
            for j in range(k):
                kff[i, j] = -sol[i, d, j]
        # A_cl = A + BK_t
        for a in range(d):
            for b in range(d):
                for j in range(k):
                    Acl[a, b, j] = 0.0
                for i in range(m):
                    for j in range(k):
                        Acl[a, b, j] += B[a, i, j] * K[i, b, j]
                for j in range(k):
                    Acl[a, b, j] = A[a, b, j] + Acl[a, b, j]
        # R_λ K_t and P_{t+1}A_cl
        matmul(Rl, K, RK)
        matmul(P, Acl, PAc)
        # P_t before symmetrising: Q + K_tᵀ(R_λ K_t) + A_clᵀ(P_{t+1}A_cl)
        for a in range(d):
            for b in range(d):
                for j in range(k):
                    s1[j] = 0.0
                    s2[j] = 0.0
                for i in range(m):
                    for j in range(k):
                        s1[j] += K[i, a, j] * RK[i, b, j]
                for c in range(d):
                    for j in range(k):
                        s2[j] += Acl[c, a, j] * PAc[c, b, j]
                for j in range(k):
                    Pn[a, b, j] = (Q[a, b, j] + s1[j]) + s2[j]
        # p_t = A_clᵀ(p_{t+1} + P_{t+1}B k_t) + K_tᵀ(R_λ k_t + λ_t g(t))
        for i in range(m):
            for j in range(k):
                Rk[i, j] = 0.0
            for l in range(m):
                for j in range(k):
                    Rk[i, j] += Rl[i, l, j] * kff[l, j]
            if linear:
                for j in range(k):
                    Rk[i, j] += lt * g[t, i, j]
        for c in range(d):
            for j in range(k):
                q[c, j] = 0.0
            for i in range(m):
                for j in range(k):
                    q[c, j] += PB[c, i, j] * kff[i, j]
            for j in range(k):
                q[c, j] = p[c, j] + q[c, j]
        for a in range(d):
            for j in range(k):
                s1[j] = 0.0
                s2[j] = 0.0
            for c in range(d):
                for j in range(k):
                    s1[j] += Acl[c, a, j] * q[c, j]
            for i in range(m):
                for j in range(k):
                    s2[j] += K[i, a, j] * Rk[i, j]
            for j in range(k):
                pn[a, j] = s1[j] + s2[j]
        for a in range(d):
            for b in range(d):
                for j in range(k):
                    P[a, b, j] = 0.5 * (Pn[a, b, j] + Pn[b, a, j])
            for j in range(k):
                p[a, j] = pn[a, j]
    # forward: the rollout, D_t and |∂D_t/∂λ_t|
    N = np.zeros((d, d, k))
    AN = np.empty((d, d, k))
    G = np.empty((m, d, k))
    u = np.empty((m, k))
    uo = np.empty((m, k))
    w = np.empty((m, k))
    cv = np.empty((d, k))
    Nc = np.empty((d, k))
    Liw = np.empty((m, k))
    dem = np.empty(k)
    sen = np.empty(k)
    for a in range(d):
        for j in range(k):
            X[0, a, j] = x0[a, j]
    for t in range(T):
        K = Ks[t]
        kff = kffs[t]
        L = Ls[t]
        x = X[t]
        for i in range(m):
            for j in range(k):
                u[i, j] = 0.0
            for b in range(d):
                for j in range(k):
                    u[i, j] += K[i, b, j] * x[b, j]
            for j in range(k):
                u[i, j] = u[i, j] + kff[i, j]
                U[t, i, j] = u[i, j]
                uo[i, j] = u[i, j] + ubar[t, i, j]
        for i in range(m):
            for j in range(k):
                w[i, j] = 0.0
            for l in range(m):
                for j in range(k):
                    w[i, j] += H[i, l, j] * uo[l, j]
        for j in range(k):
            dem[j] = 0.0
        for i in range(m):
            for j in range(k):
                dem[j] += uo[i, j] * w[i, j]
        dsum = 0.0
        for j in range(k):
            dsum += dem[j]
        demand[t] = dsum
        # x(t+1) = Ax(t) + Bu(t)
        xn = X[t + 1]
        for a in range(d):
            for j in range(k):
                s1[j] = 0.0
                s2[j] = 0.0
            for b in range(d):
                for j in range(k):
                    s1[j] += A[a, b, j] * x[b, j]
            for i in range(m):
                for j in range(k):
                    s2[j] += B[a, i, j] * u[i, j]
            for j in range(k):
                xn[a, j] = s1[j] + s2[j]
        if not sensitivity:
            continue
        # c_t = K_tᵀw_t, L_t⁻¹w_t
        for b in range(d):
            for j in range(k):
                cv[b, j] = 0.0
            for i in range(m):
                for j in range(k):
                    cv[b, j] += K[i, b, j] * w[i, j]
        for i in range(m):
            for j in range(k):
                Liw[i, j] = w[i, j]
            for e in range(i):
                for j in range(k):
                    Liw[i, j] -= L[i, e, j] * Liw[e, j]
            for j in range(k):
                Liw[i, j] = Liw[i, j] / L[i, i, j]
        for a in range(d):
            for j in range(k):
                Nc[a, j] = 0.0
            for b in range(d):
                for j in range(k):
                    Nc[a, j] += N[a, b, j] * cv[b, j]
        for j in range(k):
            sen[j] = 0.0
        for a in range(d):
            for j in range(k):
                sen[j] += cv[a, j] * Nc[a, j]
        for i in range(m):
            for j in range(k):
                sen[j] += Liw[i, j] * Liw[i, j]
        ssum = 0.0
        for j in range(k):
            ssum += sen[j]
        sens[t] = 2.0 * ssum
        if t + 1 < T:
            # N_{t+1} = A_cl N_t A_clᵀ + G_tᵀG_t with G_t = L_t⁻¹Bᵀ
            for a in range(d):
                for b in range(d):
                    for j in range(k):
                        Acl[a, b, j] = 0.0
                    for i in range(m):
                        for j in range(k):
                            Acl[a, b, j] += B[a, i, j] * K[i, b, j]
                    for j in range(k):
                        Acl[a, b, j] = A[a, b, j] + Acl[a, b, j]
            for i in range(m):
                for b in range(d):
                    for j in range(k):
                        G[i, b, j] = B[b, i, j]
                    for e in range(i):
                        for j in range(k):
                            G[i, b, j] -= L[i, e, j] * G[e, b, j]
                    for j in range(k):
                        G[i, b, j] = G[i, b, j] / L[i, i, j]
            matmul(Acl, N, AN)
            for a in range(d):
                for b in range(d):
                    for j in range(k):
                        s1[j] = 0.0
                        s2[j] = 0.0
                    for c in range(d):
                        for j in range(k):
                            s1[j] += AN[a, c, j] * Acl[b, c, j]
                    for i in range(m):
                        for j in range(k):
                            s2[j] += G[i, a, j] * G[i, b, j]
                    for j in range(k):
                        N[a, b, j] = s1[j] + s2[j]
    return True


@numba.njit(cache=True, error_model="numpy")
def adjoint(A, QX, mu_T, mus):  # type: ignore[no-untyped-def]
    """:func:`solver.riccati.adjoint_states` compiled, agent by agent (its layout, agents first):
    μ_{t+1} into mus (k, T, d) for t = T−1, …, 0 from μ_T (k, d), μ_t = 2Qx(t) + Aᵀμ_{t+1} with
    2Qx(t) given as QX (k, T, d) and A (k, d, d)."""
    k, T, d = QX.shape
    mu = np.empty(d)
    nxt = np.empty(d)
    for j in range(k):
        for a in range(d):
            mu[a] = mu_T[j, a]
        for t in range(T - 1, -1, -1):
            for a in range(d):
                mus[j, t, a] = mu[a]
            for a in range(d):
                v = 0.0
                for c in range(d):
                    v += A[j, c, a] * mu[c]
                nxt[a] = QX[j, t, a] + v
            for a in range(d):
                mu[a] = nxt[a]


def warm() -> None:
    """Compile :func:`respond` and :func:`adjoint` (or load them from numba's persistent cache) on
    tiny markets, m = 1, 2, 3."""
    rng = np.random.default_rng(0)
    k, d, T = 2, 2, 3
    adjoint(np.ones((k, d, d)), np.ones((k, T, d)), np.ones((k, d)), np.empty((k, T, d)))
    for m in (1, 2, 3):
        eye_d = np.ascontiguousarray(np.repeat(np.eye(d)[:, :, None], k, axis=2))
        eye_m = np.ascontiguousarray(np.repeat(np.eye(m)[:, :, None], k, axis=2))
        respond(
            0.5 * eye_d, rng.standard_normal((d, m, k)), eye_d, eye_m, eye_m, eye_d.copy(), np.ones((d, k)),
            np.ones((d, k)), np.ones((T, m, k)), np.ones((T, m, k)), np.ones(T), True, True,
            np.empty((T + 1, d, k)), np.empty((T, m, k)), np.zeros(T), np.zeros(T),
        )  # fmt: skip
