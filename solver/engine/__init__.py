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

**Modules.**  :mod:`solver.engine.hessian`: one group's sweeps at fixed λ (the Riccati recursion,
the rollout, the Hessian), numpy and compiled; :mod:`solver.engine.dual`: d(λ), its gradient and
Hessian over all groups, the price box, the KKT residuals and the pieces of the extended dual;
:mod:`solver.engine.newton`: the iteration, the rounding floor and the tolerances.  The kernels'
plumbing (the compiled/numpy choice, the arrays they take, BLAS on one thread) is
:mod:`solver.kernels`, below this package.
"""

from __future__ import annotations

from ..kernels import compiled_kernels, einsum, kernel_array, lane_padding, one_blas_thread, soa
from .dual import (
    CHUNK,
    INTERVAL_FLOOR,
    _chunks,
    _Dual,
    _merged,
    _Pieces,
    _Point,
    _with_lanes,
    grid_residual,
    kkt_residual,
    kkt_residuals,
    price_box,
)
from .hessian import (
    HESSIAN_BLOCK,
    _backward,
    _backward_compiled,
    _Data,
    _Gains,
    _hessian,
    _hessian_compiled,
    _hessian_upper,
    _resource,
    _rollout,
    _rollout_compiled,
    _spd_inverse,
    warm_engine_kernels,
)
from .newton import (
    ARMIJO,
    FLOOR_FACTOR,
    FLOOR_ITERATIONS,
    KKT_TOL,
    ROUNDING,
    NewtonSolution,
    _Floor,
    solve_dual,
)

__all__ = [
    "ARMIJO",
    "CHUNK",
    "FLOOR_FACTOR",
    "FLOOR_ITERATIONS",
    "HESSIAN_BLOCK",
    "INTERVAL_FLOOR",
    "KKT_TOL",
    "ROUNDING",
    "NewtonSolution",
    "_Data",
    "_Dual",
    "_Floor",
    "_Gains",
    "_Pieces",
    "_Point",
    "_backward",
    "_backward_compiled",
    "_chunks",
    "_hessian",
    "_hessian_compiled",
    "_hessian_upper",
    "_merged",
    "_resource",
    "_rollout",
    "_rollout_compiled",
    "_spd_inverse",
    "_with_lanes",
    "compiled_kernels",
    "einsum",
    "grid_residual",
    "kernel_array",
    "kkt_residual",
    "kkt_residuals",
    "lane_padding",
    "one_blas_thread",
    "price_box",
    "soa",
    "solve_dual",
    "warm_engine_kernels",
]
