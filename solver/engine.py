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
One forward sweep per agent group computes it in O(T² d²) per agent, vectorised over
agents; the Riccati recursion and the rollout are O(T d³).

d(λ) itself comes out of the backward sweep: J_i(λ) = x0'P_0 x0 + 2 p_0'x0 + r_0 with
r_t = r_{t+1} − k_t'S_t k_t.

**Iteration.**  Newton on the bound-constrained model: each iteration steps to the
maximiser y ≥ 0 of the quadratic model of d at λ (a primal-dual active-set solve,
:func:`_bound_qp`), so the set of binding intervals is found at once, not one interval at a
time.  The model is first tried at full length with the balance written as
(Σ_i h_i)^{-1/2} = C^{-1/2} (demand falls roughly like λ⁻² at high prices, so this form
is nearly linear in λ and halves the iterations from a cold start), then with the plain
balance under an Armijo search along λ(α) = max(0, λ + α D) (with an allowance for
rounding in d).  Only when neither gives an ascent step does the safeguard run:
Bertsekas' projected Newton step, where the ε-active set A = {t : λ_t ≤ ε, ∂d/∂λ_t < 0}
takes a diagonally scaled gradient step and the free set a Newton step on the reduced
Hessian (:func:`_newton_step`).  ``warm_start`` starts from given prices (Algorithm 1 passes the
prices interpolated from the δ already solved).  The method stops when the KKT residual

    r(λ) = max( max_{λ_t > 0} |Σ_i h_i(t) − C(t)|,  max_{λ_t = 0} (Σ_i h_i(t) − C(t))⁺ )

is at most ``tol`` · max_t C(t) (default 1e-10), and raises :class:`NumericalError`
otherwise — it never returns a non-optimal point.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .errors import NumericalError
from .lq import Group, LQProblem
from .model import FloatArray

#: default stopping tolerance on the KKT residual, relative to max_t C(t)
KKT_TOL = 1e-10
#: Armijo sufficient-increase constant
ARMIJO = 1e-4
#: relative rounding allowance in comparisons of d(λ)
ROUNDING = 1e-13


# ----------------------------------------------------------------------------------------
# kernels on one group, time-major arrays (T, k, ...) so each time step is contiguous


def _mv(M: FloatArray, v: FloatArray) -> FloatArray:
    """Batched matrix-vector product M @ v for M (k, a, b), v (k, b) (einsum beats matmul here)."""
    return np.asarray(np.einsum("kij,kj->ki", M, v))


_SIGN2 = np.array([[1.0, -1.0], [-1.0, 1.0]])


def _spd_inverse(S: FloatArray) -> FloatArray:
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
class _Data:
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
    def of(cls, group: Group) -> _Data:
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
class _Gains:
    """Riccati solution of one group at fixed λ: u(t) = K_t x(t) + k_t, value x0'P0x0 + 2p0'x0 + r0."""

    K: FloatArray  # (T, k, m, d)
    kff: FloatArray  # (T, k, m)
    Sinv: FloatArray  # (T, k, m, m) S_t⁻¹
    Acl: FloatArray  # (T, k, d, d) A + B K_t
    value: FloatArray  # (k,) J_i(λ)


def _backward(D: _Data, lam: FloatArray) -> _Gains:
    """Backward Riccati recursion (eq. ``eq_p``) with the linear term λ_t g(t), and J_i(λ).

    P_T = Q_T, p_T = 0, r_T = 0; S_t = R + λ_t H + B'P_{t+1}B, K_t = −S_t⁻¹B'P_{t+1}A,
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
    p = np.zeros((k, d))
    r = np.zeros(k)
    for t in range(T - 1, -1, -1):
        BtPBA = (Bt @ P) @ BA  # [B'PB, 0, B'PA]
        Si = _spd_inverse(Rlam[t] + BtPBA[:, :, :m])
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
    return _Gains(K=K, kff=kff, Sinv=Sinv, Acl=Acl, value=value)


def _rollout(D: _Data, G: _Gains) -> tuple[FloatArray, FloatArray]:
    """States X (T+1, k, d) and inputs U (T, k, m) under u(t) = K_t x(t) + k_t."""
    grp = D.group
    T = G.K.shape[0]
    X = np.empty((T + 1, grp.k, grp.d))
    U = np.empty((T, grp.k, grp.m))
    X[0] = grp.x0
    for t in range(T):
        U[t] = _mv(G.K[t], X[t]) + G.kff[t]
        X[t + 1] = _mv(G.Acl[t], X[t]) + _mv(D.B, G.kff[t])
    return X, U


def _resource(D: _Data, U: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Σ over the group's agents of h_i(t) = u'Hu + 2g'u + ū'Hū, and w_t = Hu + g: ((T,), (T, k, m))."""
    HU = D.group.H @ U.transpose(1, 2, 0)  # (k, m, T)
    W = HU.transpose(2, 0, 1) + D.g
    h = np.einsum("tki,tki->t", U, W + D.g) + D.group.c0.sum(axis=0)
    return np.asarray(h), np.asarray(W)


def _hessian(D: _Data, G: _Gains, W: FloatArray) -> FloatArray:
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


# ----------------------------------------------------------------------------------------
# the dual problem

#: agents per vectorised block: large enough to amortise numpy's per-call cost, small
#: enough for one block's per-step arrays to stay in cache (keeps the cost linear in n)
CHUNK = 1024


def _chunks(group: Group, size: int) -> list[Group]:
    """The group split into consecutive blocks of at most ``size`` agents."""
    if group.k <= size:
        return [group]
    parts = -(-group.k // size)
    bounds = np.linspace(0, group.k, parts + 1).round().astype(int)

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


class _Dual:
    """d(λ), its gradient (the imbalance) and its Hessian for one LQ problem."""

    def __init__(self, problem: LQProblem) -> None:
        self.problem = problem
        self.data = [_Data.of(c) for g in problem.groups for c in _chunks(g, CHUNK)]
        self.C = np.asarray(problem.supply, dtype=np.float64)
        self.c0 = sum((g.c0.sum(axis=0) for g in problem.groups), np.zeros(problem.T))
        self.evaluations = 0

    def at(self, lam: FloatArray) -> _Point:
        """d(λ) = Σ_i J_i(λ) + λ'(Σ_i ū'Hū − C) from one backward sweep per group."""
        self.evaluations += 1
        gains = [_backward(D, lam) for D in self.data]
        J = sum(float(G.value.sum()) for G in gains)
        lin = float(lam @ (self.c0 - self.C))
        scale = sum(float(np.abs(G.value).sum()) for G in gains) + float(lam @ (self.c0 + self.C))
        return _Point(lam=lam, value=J + lin, scale=scale, gains=gains)

    def primal(self, pt: _Point) -> FloatArray:
        """Roll out every group at pt; store X, U, w and return ∂d/∂λ = Σ_i h_i − C."""
        if pt.grad is not None:
            return pt.grad
        demand = np.zeros_like(self.C)
        pt.X, pt.U, pt.W = [], [], []
        for D, G in zip(self.data, pt.gains, strict=True):
            X, U = _rollout(D, G)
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
        return sum((_hessian(D, G, W) for D, G, W in zip(self.data, pt.gains, pt.W, strict=True)), np.zeros((T, T)))


def kkt_residual(lam: FloatArray, imbalance: FloatArray) -> float:
    """max(|Σh − C| where λ_t > 0, (Σh − C)⁺ where λ_t = 0), absolute."""
    pos = lam > 0.0
    r_pos = float(np.max(np.abs(imbalance[pos]))) if np.any(pos) else 0.0
    r_zero = float(np.max(np.maximum(imbalance[~pos], 0.0))) if np.any(~pos) else 0.0
    return max(r_pos, r_zero)


@dataclass(frozen=True, eq=False)
class NewtonSolution:
    """λ* and the agents' schedules (deviation variables, market order) with the solver report."""

    states: list[FloatArray]  # X_i (T+1, d_i)
    inputs: list[FloatArray]  # U_i (T, m_i)
    prices: FloatArray  # λ*_t ≥ 0
    status: str
    iterations: int
    evaluations: int  # backward sweeps (d(λ) evaluations), line search included
    residual: float  # KKT residual r(λ*) relative to max C
    dual_value: float
    seconds: float


def _reduced_newton(M: FloatArray, rhs: FloatArray) -> FloatArray:
    """Solve (2M) D = rhs (rhs one column per right-hand side) for a PSD M, regularised if singular."""
    n = M.shape[0]
    if n == 0:
        return np.zeros_like(rhs)
    if not (np.all(np.isfinite(M)) and np.all(np.isfinite(rhs))):
        raise NumericalError("the dual Hessian or gradient is not finite (overflow)", status="non_finite")
    Mh = 2.0 * M
    diag = float(np.max(np.diag(Mh)))
    mu = 0.0
    for _ in range(40):
        try:
            L = np.linalg.cholesky(Mh + mu * np.eye(n))
        except np.linalg.LinAlgError:
            mu = max(4.0 * mu, 1e-14 * max(diag, 1e-300))
            continue
        try:
            return np.asarray(np.linalg.solve(L.T, np.linalg.solve(L, rhs)))
        except np.linalg.LinAlgError:
            mu = max(4.0 * mu, 1e-14 * max(diag, 1e-300))
    raise NumericalError("the dual Hessian is singular on the free set", status="singular_hessian")


def solve_dual(
    problem: LQProblem,
    *,
    warm_start: FloatArray | None = None,
    tol: float = KKT_TOL,
    max_iter: int = 100,
    time_limit: float | None = None,
) -> NewtonSolution:
    """λ* = argmax_{λ ≥ 0} d(λ) by projected Newton; the schedules U_i(λ*) from the Riccati gains.

    ``warm_start`` is an initial λ (e.g. the previous bisection step's prices).  Stops when
    the KKT residual r(λ) ≤ ``tol`` · max_t C(t); raises :class:`NumericalError` with status
    ``"iteration_limit"``, ``"time_limit"`` (more than ``time_limit`` seconds of wall time),
    ``"line_search_failed"`` or ``"singular_hessian"`` otherwise.
    """
    t0 = time.perf_counter()
    T = problem.T
    dual = _Dual(problem)
    C = dual.C
    target = tol * float(np.max(np.abs(C)))
    lam = np.zeros(T) if warm_start is None else np.maximum(np.asarray(warm_start, dtype=np.float64).copy(), 0.0)
    if lam.shape != (T,) or not np.all(np.isfinite(lam)):
        lam = np.zeros(T)
    pt = dual.at(lam)
    grad = dual.primal(pt)
    it = 0
    while True:
        if not (np.all(np.isfinite(grad)) and np.isfinite(pt.value)):
            raise NumericalError(
                "the dual function is not finite at these prices (the problem overflows in double precision)",
                status="non_finite",
            )
        res = kkt_residual(pt.lam, grad)
        if res <= target:
            break
        if it >= max_iter:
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
        pt = _newton_step(dual, pt, grad)
        grad = dual.primal(pt)
    x_parts, u_parts = pt.X, pt.U
    assert x_parts is not None and u_parts is not None
    states: list[FloatArray] = [np.zeros(0)] * problem.n
    inputs: list[FloatArray] = [np.zeros(0)] * problem.n
    for data, X, U in zip(dual.data, x_parts, u_parts, strict=True):
        for j, i in enumerate(data.group.index):
            states[int(i)] = np.ascontiguousarray(X[:, j])
            inputs[int(i)] = np.ascontiguousarray(U[:, j])
    return NewtonSolution(
        states=states,
        inputs=inputs,
        prices=pt.lam,
        status="optimal",
        iterations=it,
        evaluations=dual.evaluations,
        residual=res / float(np.max(np.abs(C))),
        dual_value=pt.value,
        seconds=time.perf_counter() - t0,
    )


def _bound_qp(M: FloatArray, rhs: FloatArray, lam: FloatArray, *, max_iter: int = 50) -> FloatArray | None:
    """The maximiser y ≥ 0 of the Newton model rhs'(y − λ) − (y − λ)'M(y − λ), or None.

    Equivalently min ½ y'Hy − b'y s.t. y ≥ 0 with H = 2M, b = rhs + Hλ, solved by the
    primal-dual active-set method (a semismooth Newton method on its KKT system):
    F = {t : y_t − μ_t / H_tt > 0}, H_FF y_F = b_F, y_A = 0, μ = Hy − b, until F repeats
    (then y_F > 0, μ_A ≥ 0: the KKT conditions hold).  None if F has not settled.
    """
    H = 2.0 * M
    b = rhs + H @ lam
    dH = np.maximum(np.diag(H), 1e-300)
    free = (lam > 0.0) | (rhs > 0.0)
    for _ in range(max_iter):
        y = np.zeros_like(lam)
        if np.any(free):
            y[free] = _reduced_newton(M[np.ix_(free, free)], b[free])
        mu = H @ y - b
        settled = (y - mu / dH) > 0.0
        if np.array_equal(settled, free):
            return np.maximum(y, 0.0)
        free = settled
    return None


def _newton_step(dual: _Dual, pt: _Point, grad: FloatArray) -> _Point:
    """One Newton iteration from pt: the exact bound-constrained Newton model, then a safeguard.

    The step goes to the maximiser y ≥ 0 of the quadratic model of d at λ (:func:`_bound_qp`),
    so the intervals where the balance binds are identified in one iteration, not one at
    a time.  First tried, at full length: the same model with the right-hand side of the
    balance written as (Σ_i h_i(t))^{-1/2} = C(t)^{-1/2}, i.e. 2 Σh (√(Σh / C) − 1) in place
    of Σh − C — demand falls roughly like λ⁻² where prices are high, so this form is nearly
    linear in λ and takes far longer steps from a cold start.  It is kept only if it passes
    the Armijo test; otherwise the plain model's step is searched (it is an ascent direction:
    ∇d'D ≥ D'MD ≥ 0).  If neither yields a step, Bertsekas' projected Newton step with the
    ε-active set A = {t : λ_t ≤ ε, ∂d/∂λ_t < 0} is searched.
    """
    lam = pt.lam
    C = dual.C
    M = dual.hessian(pt)
    everywhere = np.ones(lam.shape, dtype=bool)
    demand = np.maximum(grad + C, 0.0)
    sqrt_rhs = 2.0 * demand * (np.sqrt(demand / C) - 1.0)
    for rhs, halvings in ((sqrt_rhs, 0), (grad, 60)):
        y = _bound_qp(M, rhs, lam)
        if y is not None:
            trial = _armijo(dual, pt, grad, y - lam, everywhere, halvings=halvings)
            if trial is not None:
                return trial
    # safeguard: Bertsekas' projected Newton step (1982)
    dM = np.maximum(np.diag(M), 1e-300)
    scaled = np.maximum(lam + grad / (2.0 * dM), 0.0) - lam
    eps = min(float(np.max(np.abs(scaled))), 1e-3 * max(1.0, float(np.max(lam))))
    active = (lam <= eps) & (grad < 0.0)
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
    """Armijo search on the projection arc λ(α) = max(0, λ + α D), α = 1, ½, … (Bertsekas 1982).

    Accepts d(λ(α)) − d(λ) ≥ σ [α ∇d_F'D_F + ∇d_A'(λ(α) − λ)_A] − (rounding allowance on d).
    """
    lam = pt.lam
    alpha = 1.0
    for _ in range(halvings + 1):
        trial = np.maximum(lam + alpha * direction, 0.0)
        step = trial - lam
        predicted = alpha * float(grad[free] @ direction[free]) + float(grad[~free] @ step[~free])
        if not np.any(step) or predicted <= 0.0:
            return None
        new = dual.at(trial)
        slack = ROUNDING * max(pt.scale, new.scale)
        if new.value - pt.value >= ARMIJO * predicted - slack:
            return new
        alpha *= 0.5
    return None
