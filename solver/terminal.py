"""The terminal cost that carries the future: each agent's infinite-horizon cost-to-go at a price λ̄.

A finite window ends the world at N unless its terminal cost says what the state x(N) costs
afterwards.  With the stage weight φ_i(x) = xᵀQ_i x (Assumption 2, the paper's finite horizon)
an agent that cleared one window lets its state drift at the window's end and starts the next
one far from where it should be.  Beyond the window the agent pays, as far as the window knows,
a price λ̄ for its resource; from x at N its optimal cost is then that of the infinite-horizon
LQR of Section V with stage cost xᵀQ_i x + uᵀ(R_i + λ̄H_i)u,

    V_i(x) = xᵀ P_i(λ̄) x,   P = AᵀPA + Q − AᵀPB (BᵀPB + R + λ̄H)⁻¹ BᵀPA    (the DARE, eq. ``eq_u``)

with P_i(λ̄) the stabilising solution; :func:`cost_to_go` computes it for a group of agents at
once.  ``Market.terminal_price`` = λ̄ makes it every agent's terminal weight Q_T,i (None: the
stage weight Q_i).  λ̄ = 0 is the zero-price cost-to-go (effort costs R_i only); at λ̄ > 0 the
effort costs R_i + λ̄H_i, as it will.

For a tracking agent (deviation variables of :mod:`solver.lq`, h_i = (u_e + ū)ᵀH_i(u_e + ū)) the
priced stage cost has the linear term 2λ̄ ūᵀH_i u_e, which moves the agent's steady state off its
reference x̄_i (at a positive price a building holds a little less than its setpoint).  Its
cost-to-go is then V_i(x) = xᵀP_i x + 2q_iᵀx (up to a constant, the average cost per interval),
with P_i(λ̄) as above and the linear term of :func:`linear_term`, ū taken at the window's last
interval.  Regulation agents have q_i = 0.  The certificate checks the prices of whatever
terminal cost the market has.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg as sla

from .errors import InvalidMarketError, NumericalError
from .model import FloatArray

#: largest relative DARE residual accepted (as :data:`solver.riccati.DARE_TOL`)
DARE_TOL = 1e-8
#: doubling steps before an agent is handed to scipy's Schur-method solver
DOUBLING_STEPS = 60


def _scale(Q: FloatArray, R: FloatArray) -> FloatArray:
    """s_i = max(‖Q_i‖₂, ‖R_i‖₂) per agent (k,): P scales with s, the gain not at all."""
    return np.asarray(np.maximum(np.linalg.norm(Q, 2, axis=(1, 2)), np.linalg.norm(R, 2, axis=(1, 2))))


def _residual(
    A: FloatArray, B: FloatArray, Q: FloatArray, R: FloatArray, P: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Per agent: the DARE's relative residual and the spectral radius of A + BK, K = −S⁻¹BᵀPA."""
    Bt = B.transpose(0, 2, 1)
    S = R + Bt @ P @ B
    BPA = Bt @ P @ A
    K = -np.linalg.solve(S, BPA)
    resid = A.transpose(0, 2, 1) @ P @ A + Q - BPA.transpose(0, 2, 1) @ np.linalg.solve(S, BPA) - P
    rel = np.max(np.abs(resid), axis=(1, 2)) / np.maximum(np.max(np.abs(P), axis=(1, 2)), 1e-300)
    rho = np.max(np.abs(np.linalg.eigvals(A + B @ K)), axis=1)
    return rel, rho


def _doubling(A: FloatArray, B: FloatArray, Q: FloatArray, R: FloatArray) -> FloatArray:
    """The structure-preserving doubling algorithm (Chu, Fan & Lin 2005), batched over agents:
    A_0 = A, G_0 = BR⁻¹Bᵀ, H_0 = Q;  W = I + G_k H_k,  A_{k+1} = A_k W⁻¹A_k,
    G_{k+1} = G_k + A_k W⁻¹ G_k A_kᵀ,  H_{k+1} = H_k + A_kᵀ H_k W⁻¹ A_k;  H_k → P quadratically."""
    k, d, _ = A.shape
    eye = np.broadcast_to(np.eye(d), (k, d, d))
    Ak = A.copy()
    G = B @ np.linalg.solve(R, B.transpose(0, 2, 1))
    G = 0.5 * (G + G.transpose(0, 2, 1))
    H = Q.copy()
    for _ in range(DOUBLING_STEPS):
        W = eye + G @ H
        WA = np.linalg.solve(W, Ak)
        WG = np.linalg.solve(W, G)
        H_next = H + Ak.transpose(0, 2, 1) @ H @ WA
        G = G + Ak @ WG @ Ak.transpose(0, 2, 1)
        G = 0.5 * (G + G.transpose(0, 2, 1))
        Ak = Ak @ WA
        H_next = 0.5 * (H_next + H_next.transpose(0, 2, 1))
        change = np.max(np.abs(H_next - H), axis=(1, 2)) / np.maximum(np.max(np.abs(H_next), axis=(1, 2)), 1e-300)
        H = H_next
        if not np.all(np.isfinite(H)) or np.max(change) <= 1e-15:
            break
    return H


def cost_to_go(
    A: FloatArray,
    B: FloatArray,
    Q: FloatArray,
    R: FloatArray,
    H: FloatArray,
    price: float,
    *,
    names: tuple[str, ...] | None = None,
) -> FloatArray:
    """P_i(λ̄) (k, d, d): the stabilising DARE solution with Q_i and R_i + λ̄H_i (module docstring)
    for k agents of one shape, stacked on the first axis.

    Each is verified (relative residual ≤ :data:`DARE_TOL`, A + BK stable); one that the batched
    doubling did not solve is solved alone by scipy's Schur method, and one neither solves raises
    :class:`NumericalError` naming the agent (``names``).
    """
    lam = float(price)
    if not np.isfinite(lam) or lam < 0.0:
        raise InvalidMarketError(
            f"the terminal price λ̄ must be a finite number ≥ 0, got {price!r}", field="terminal_price", rule="range"
        )
    A, B, Q = (np.asarray(M, dtype=np.float64) for M in (A, B, Q))
    Rl = np.asarray(R, dtype=np.float64) + lam * np.asarray(H, dtype=np.float64)
    s = _scale(Q, Rl)[:, None, None]
    Qs, Rs = Q / s, Rl / s
    with np.errstate(all="ignore"):
        try:
            P = _doubling(A, B, Qs, Rs)
        except np.linalg.LinAlgError:  # one agent's W singular stops the batch: each is then solved alone
            P = np.full_like(Qs, np.nan)
        ok = np.all(np.isfinite(P), axis=(1, 2))
        rel = np.full(len(P), np.inf)
        rho = np.full(len(P), np.inf)
        if np.any(ok):
            rel[ok], rho[ok] = _residual(A[ok], B[ok], Qs[ok], Rs[ok], P[ok])
    for j in np.flatnonzero(~((rel <= DARE_TOL) & (rho < 1.0))):
        name = names[j] if names is not None else str(j)
        try:
            Pj = np.asarray(sla.solve_discrete_are(A[j], B[j], Qs[j], Rs[j]), dtype=np.float64)
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise NumericalError(
                f"agent '{name}': the terminal cost-to-go's Riccati equation (λ̄ = {lam:g}) failed: {exc}",
                status="dare_failed",
            ) from None
        Pj = 0.5 * (Pj + Pj.T)
        rj, pj = _residual(A[j : j + 1], B[j : j + 1], Qs[j : j + 1], Rs[j : j + 1], Pj[None])
        if not (rj[0] <= DARE_TOL and pj[0] < 1.0):
            raise NumericalError(
                f"agent '{name}': the terminal cost-to-go at λ̄ = {lam:g} is not accurate (relative residual "
                f"{rj[0]:.3g}, closed-loop spectral radius {pj[0]:.6g}); is (A, B) stabilisable?",
                status="dare_inaccurate",
            )
        P[j] = Pj
    return np.asarray(s * P, dtype=np.float64)


def linear_term(
    A: FloatArray, B: FloatArray, R: FloatArray, H: FloatArray, P: FloatArray, g: FloatArray, price: float
) -> FloatArray:
    """q_i (k, d): the linear term of the cost-to-go V_i(x) = xᵀP_i x + 2q_iᵀx at the price λ̄ of a
    tracking agent whose stage cost has the linear term 2λ̄ g_iᵀu_e (g_i = H_i ū_i, ū_i its steady
    input beyond the window), for k agents of one shape with P_i = P_i(λ̄) of :func:`cost_to_go`.

    The Bellman equation's linear part, p = (A + BK)ᵀp + λ̄Kᵀg with K = −S⁻¹BᵀPA and
    S = R + λ̄H + BᵀPB (the stationary form of the backward recursion's p_t), gives

        q_i = (I − A_cl,iᵀ)⁻¹ λ̄ K_iᵀ g_i,   A_cl,i = A_i + B_i K_i  (stable, so I − A_clᵀ is regular).
    """
    lam = float(price)
    Bt = B.transpose(0, 2, 1)
    S = R + lam * H + Bt @ P @ B
    K = -np.linalg.solve(0.5 * (S + S.transpose(0, 2, 1)), Bt @ P @ A)
    Acl = A + B @ K
    d = A.shape[1]
    rhs = lam * np.einsum("kmd,km->kd", K, g)
    return np.asarray(np.linalg.solve(np.eye(d)[None] - Acl.transpose(0, 2, 1), rhs[:, :, None])[:, :, 0])


__all__ = ["DARE_TOL", "cost_to_go", "linear_term"]
