"""Backward Riccati recursion for each agent's own problem at given prices (numpy only).

At prices λ agent i solves the LQR problem of eq. ``opt_DLTD_2_3`` (in deviation form,
see :mod:`solver.lq`):

    minimise Σ_t x(t)ᵀQ x(t) + u(t)ᵀ(R + λ_t H) u(t) + 2 λ_t g(t)ᵀu(t) + x(T)ᵀQ_T x(T) + 2q_Tᵀx(T)
    s.t.     x(t+1) = A x(t) + B u(t).

With V_t(x) = xᵀP_t x + 2 p_tᵀx + const, P_T = Q_T, p_T = q_T and
S_t = R + λ_t H + BᵀP_{t+1}B, the optimal input is u(t) = K_t x(t) + k_t with

    K_t = −S_t⁻¹ BᵀP_{t+1}A,        k_t = −S_t⁻¹ (Bᵀp_{t+1} + λ_t g(t)),
    P_t = Q + AᵀP_{t+1}A + AᵀP_{t+1}B K_t  (eq. ``eq_p``),   p_t = Aᵀp_{t+1} + AᵀP_{t+1}B k_t.

Every function works on a :class:`solver.lq.Group`, vectorised over its k agents.  Below them,
the infinite horizon's per-agent DARE (:func:`lqr_gain`, with its PBH stabilisability test).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg as sla

from .errors import InvalidMarketError, NumericalError
from .lq import Group, LQProblem
from .model import Agent, FloatArray

#: relative tolerance of the PBH rank test and of the |z| ≥ 1 test on eigenvalues
PBH_TOL = 1e-9
#: largest relative DARE residual accepted
DARE_TOL = 1e-8


@dataclass(frozen=True, eq=False)
class Gains:
    """Feedback gains of one group: u(t) = K[t] x(t) + k[t]; P, p the value-function terms."""

    K: FloatArray  # (k, T, m, d)
    kff: FloatArray  # (k, T, m)
    P: FloatArray  # (k, T+1, d, d)
    p: FloatArray  # (k, T+1, d)
    S: FloatArray  # (k, T, m, m) the stage Hessians S_t (SPD)


def backward(group: Group, lam: FloatArray) -> Gains:
    """The gains K_t, k_t and Riccati matrices P_t of eq. ``eq_p`` for prices λ (length T)."""
    T = lam.shape[0]
    k, d, m = group.k, group.d, group.m
    A, B = group.A, group.B
    At = np.swapaxes(A, 1, 2)
    Bt = np.swapaxes(B, 1, 2)
    K = np.empty((k, T, m, d))
    kff = np.empty((k, T, m))
    P = np.empty((k, T + 1, d, d))
    p = np.zeros((k, T + 1, d))
    S_all = np.empty((k, T, m, m))
    P[:, T] = group.QT
    p[:, T] = group.qT
    linear = group.has_linear
    for t in range(T - 1, -1, -1):
        Pn = P[:, t + 1]
        BtP = Bt @ Pn  # (k, m, d)
        S = group.R + lam[t] * group.H + BtP @ B
        S = 0.5 * (S + np.swapaxes(S, 1, 2))
        rhs_K = BtP @ A  # (k, m, d)
        rhs_k = np.einsum("kmd,kd->km", Bt, p[:, t + 1])
        if linear:
            rhs_k = rhs_k + lam[t] * group.g[:, t]
        sol = np.linalg.solve(S, np.concatenate([rhs_K, rhs_k[:, :, None]], axis=2))
        K[:, t] = -sol[:, :, :d]
        kff[:, t] = -sol[:, :, d]
        AtPB = np.swapaxes(BtP @ A, 1, 2)  # (k, d, m) = AᵀPB
        Pt = group.Q + At @ Pn @ A + AtPB @ K[:, t]
        P[:, t] = 0.5 * (Pt + np.swapaxes(Pt, 1, 2))
        p[:, t] = np.einsum("kij,kj->ki", At, p[:, t + 1]) + np.einsum("kdm,km->kd", AtPB, kff[:, t])
        S_all[:, t] = S
    return Gains(K=K, kff=kff, P=P, p=p, S=S_all)


def rollout(group: Group, gains: Gains) -> tuple[FloatArray, FloatArray]:
    """States x(t), t = 0..T (k, T+1, d) and inputs u(t), t < T (k, T, m) under the gains."""
    k, d, m = group.k, group.d, group.m
    T = gains.K.shape[1]
    X = np.empty((k, T + 1, d))
    U = np.empty((k, T, m))
    X[:, 0] = group.x0
    for t in range(T):
        U[:, t] = np.einsum("kmd,kd->km", gains.K[:, t], X[:, t]) + gains.kff[:, t]
        X[:, t + 1] = np.einsum("kij,kj->ki", group.A, X[:, t]) + np.einsum("kim,km->ki", group.B, U[:, t])
    return X, U


def best_response(problem: LQProblem, lam: FloatArray) -> list[tuple[FloatArray, FloatArray]]:
    """Each agent's optimal (X_i, U_i) at prices λ (Definition 1 (i)), in deviation variables.

    Returned in market order; X_i is (T+1, d_i), U_i is (T, m_i).
    """
    out: list[tuple[FloatArray, FloatArray] | None] = [None] * problem.n
    lam = np.maximum(np.asarray(lam, dtype=np.float64), 0.0)
    for grp in problem.groups:
        X, U = rollout(grp, backward(grp, lam))
        for j, i in enumerate(grp.index):
            out[int(i)] = (X[j], U[j])
    return [o for o in out if o is not None]


def resource_use(group: Group, U: FloatArray) -> FloatArray:
    """h_i(t) = (u_e + ū)ᵀH(u_e + ū) + g_iᵀ(u_e + ū) for each agent of the group, shape (k, T)."""
    Uo = U + group.ubar
    use = np.einsum("kti,kti->kt", Uo @ group.H, Uo)
    if group.lin is not None:
        use = use + np.einsum("kti,kti->kt", Uo, group.lin)
    return np.asarray(use)


def adjoint_sources(group: Group, X: FloatArray) -> tuple[FloatArray, FloatArray]:
    """2Q x(t) for t < T, shape (k, T, d), and μ_T = 2(Q_T x(T) + q_T), shape (k, d): what the
    adjoint recursion of :func:`adjoint_states` starts from and adds at each step."""
    T = X.shape[1] - 1
    return 2.0 * (X[:, :T] @ group.Q.mT), 2.0 * (np.einsum("kij,kj->ki", group.QT, X[:, T]) + group.qT)


def adjoint_states(group: Group, X: FloatArray) -> FloatArray:
    """μ_{t+1} for t = 0, …, T−1, shape (k, T, d): the adjoint of the dynamics, μ_T = 2(Q_T x(T) + q_T),
    μ_t = 2Q x(t) + Aᵀμ_{t+1} (states X of shape (k, T+1, d))."""
    QX, mu = adjoint_sources(group, X)
    T = QX.shape[1]
    mus = np.empty((group.k, T, group.d))
    A = group.A
    for t in range(T - 1, -1, -1):
        mus[:, t] = mu
        mu = QX[:, t] + np.einsum("kji,kj->ki", A, mu)
    return mus


def gradient_terms(
    group: Group, U: FloatArray, lam: FloatArray, mus: FloatArray
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The three parts of ∂L/∂u(t): 2R u(t), λ_t ∂h/∂u = 2λ_t(H u(t) + g(t)) and Bᵀμ_{t+1}.

    ``mus`` is μ_{t+1}, the adjoint of the dynamics (:func:`adjoint_states`, or the compiled
    kernel :func:`solver._compiled_certificate.adjoint`).  Each has shape (k, T, m).
    """
    adjoint = mus @ group.B  # (Bᵀμ_{t+1})ᵀ = μ_{t+1}ᵀB
    effort = 2.0 * (U @ group.R.mT)
    price = 2.0 * lam[None, :, None] * (U @ group.H.mT + group.g)
    return effort, price, adjoint


# --- the infinite horizon's DARE (Section V, eq. ``eq_u``) -----------------------------------


@dataclass(frozen=True, eq=False)
class LQRGain:
    """One agent's DARE solution P_i and gain K_i (u = K_i x in deviation variables)."""

    name: str
    P: FloatArray
    K: FloatArray
    spectral_radius: float  # of A_i + B_i K_i, < 1


def check_stabilisable(agent: Agent) -> None:
    """PBH test: rank [A − zI, B] = d for every eigenvalue z of A with |z| ≥ 1.

    Raises InvalidMarketError naming the agent and the first unstabilisable mode.
    """
    A, B = agent.A, agent.B
    d = agent.d
    scale = max(1.0, float(np.linalg.norm(np.hstack([A, B]), 2)))
    for z in np.linalg.eigvals(A):
        if abs(z) < 1.0 - PBH_TOL:
            continue
        M = np.hstack([A - z * np.eye(d), B.astype(np.complex128)])
        smin = float(np.linalg.svd(M, compute_uv=False)[-1])
        if smin <= PBH_TOL * scale:
            raise InvalidMarketError(
                f"agent '{agent.name}': (A, B) is not stabilisable: the mode z = {complex(z):.6g} "
                f"(|z| = {abs(z):.6g} ≥ 1) is uncontrollable (PBH: σ_min[A − zI, B] = {smin:.3g}); "
                "the infinite horizon needs every unstable mode reachable by u",
                agent=agent.name,
                field="A",
                rule="stabilisable",
            )


def lqr_gain(agent: Agent) -> LQRGain:
    """P_i from the DARE P = AᵀPA + Q − AᵀPB(BᵀPB + R)⁻¹BᵀPA and K_i of eq. ``eq_u``.

    Checks stabilisability first; the DARE residual and closed-loop stability are verified.
    The DARE is solved for Q/s, R/s with s = max(‖Q‖₂, ‖R‖₂) (P scales with s, K not at
    all), so the unit of money does not matter; its residual is checked relative to max |P|.
    """
    check_stabilisable(agent)
    A, B = agent.A, agent.B
    s = max(float(np.linalg.norm(agent.Q, 2)), float(np.linalg.norm(agent.R, 2)))
    Q, R = agent.Q / s, agent.R / s
    try:
        P = np.asarray(sla.solve_discrete_are(A, B, Q, R), dtype=np.float64)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise NumericalError(
            f"agent '{agent.name}': the discrete algebraic Riccati equation failed: {exc}", status="dare_failed"
        ) from None
    P = 0.5 * (P + P.T)
    S = R + B.T @ P @ B
    K = np.asarray(-np.linalg.solve(S, B.T @ P @ A), dtype=np.float64)
    resid = A.T @ P @ A + Q - A.T @ P @ B @ np.linalg.solve(S, B.T @ P @ A) - P
    rel = float(np.max(np.abs(resid))) / max(float(np.max(np.abs(P))), 1e-300)
    P = s * P
    rho = float(np.max(np.abs(np.linalg.eigvals(A + B @ K))))
    if not (rel <= DARE_TOL and rho < 1.0 and np.all(np.isfinite(P))):
        raise NumericalError(
            f"agent '{agent.name}': the DARE solution is not accurate (relative residual {rel:.3g}, "
            f"closed-loop spectral radius {rho:.6g})",
            status="dare_inaccurate",
        )
    return LQRGain(name=agent.name, P=P, K=K, spectral_radius=rho)
