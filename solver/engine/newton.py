"""λ* by projected Newton on the dual (the package docstring, :mod:`solver.engine`): the bound-constrained
model step, the Armijo search along the projection arc, the projected Newton safeguard, the
rounding floor, and the stopping tolerances."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import cho_factor, cho_solve

from ..errors import NumericalError
from ..kernels import one_blas_thread
from ..lq import LQProblem
from ..model import FloatArray
from .dual import CHUNK, _chunks_bounds, _Dual, _Pieces, _Point, _project, grid_residual, price_box

#: default stopping tolerance on the KKT residual, relative to max_t C(t)
KKT_TOL = 1e-10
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
