"""The dual d(λ) of one LQ problem on its price box: its value, gradient (the imbalance Σ_i h_i(t) −
C(t)) and Hessian over every agent group, the groups padded together or cut into blocks for the
kernels, the KKT residuals, and the pieces of the extended dual of finite grid limits."""

from __future__ import annotations

import itertools
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .. import kernels
from ..lq import Group, LQProblem, pad_groups
from ..model import FloatArray
from .hessian import (
    _backward,
    _backward_compiled,
    _Data,
    _Gains,
    _hessian_upper,
    _hessian_upper_compiled,
    _resource,
    _rollout,
    _rollout_compiled,
    _symmetrised,
)

#: below this fraction of the energy scale an interval's own scale is floored (the per-interval stop)
INTERVAL_FLOOR = 1e-9


#: agents per vectorised block: large enough to amortise numpy's per-call cost, small
#: enough for one block's per-step arrays to stay in cache (keeps the cost linear in n)
CHUNK = 1024


#: the numpy kernels' cost of one backward sweep of a group, in ms (N = 96, fitted on this
#: machine): a fixed per-call part (numpy's per-call overhead, ~30 calls per interval) and a
#: part per agent growing with the arithmetic d³ + d²m + dm² + m³, more for the LAPACK
#: inverse of m ≥ 3 — what :func:`_merged` weighs when it pads groups together
SWEEP_FIXED_MS = 2.5
SWEEP_UNIT_MS = 0.25e-3
SWEEP_INVERSE_UNITS = 115


def _sweep_cost(d: int, m: int, k: int) -> float:
    units = d**3 + d * d * m + d * m * m + m**3 + (SWEEP_INVERSE_UNITS if m >= 3 else 0)
    return SWEEP_FIXED_MS + SWEEP_UNIT_MS * k * units


def _merged(groups: tuple[Group, ...]) -> list[tuple[Group, list[Group]]]:
    """The groups for the numpy kernels: small groups zero-padded together where that is cheaper.

    Each sweep costs per group a fixed part (numpy's per-call overhead) plus arithmetic per
    agent (:func:`_sweep_cost`); two groups are padded into one of shape (max d, max m)
    (:func:`solver.lq.pad_groups`: the padded states and inputs are exactly 0, the real ones
    unchanged) whenever that lowers the estimate, the best pair first, until no pair does.
    Returns (batch, the groups in it) pairs; a batch of one group is that group itself.
    """
    batches: list[list[Group]] = [[g] for g in groups]

    def shape(b: list[Group]) -> tuple[int, int, int]:
        return max(g.d for g in b), max(g.m for g in b), sum(g.k for g in b)

    while len(batches) > 1:
        best, pair = 0.0, None
        for i, j in itertools.combinations(range(len(batches)), 2):
            gain = _sweep_cost(*shape(batches[i])) + _sweep_cost(*shape(batches[j]))
            gain -= _sweep_cost(*shape(batches[i] + batches[j]))
            if gain > best:
                best, pair = gain, (i, j)
        if pair is None:
            break
        i, j = pair
        batches[i] = batches[i] + batches[j]
        del batches[j]
    return [(b[0] if len(b) == 1 else pad_groups(b), b) for b in batches]


def _chunks_bounds(k: int, size: int) -> list[int]:
    """Bounds of the consecutive blocks of at most ``size`` of k agents (:func:`_chunks`)."""
    parts = max(1, -(-k // size))
    return [int(b) for b in np.linspace(0, k, parts + 1).round()]


def _with_lanes(group: Group, lanes: int) -> Group:
    """The group with :func:`lane_padding` agents appended (the group itself if none).

    Each added agent has no dynamics, weight or initial state (A = B = Q = Q_T = 0, x0 = 0),
    R = I, H = 0 and no linear or constant resource term: its S_t is I, its gains, states,
    inputs, w_t, J_i(λ) and h_i(t) are exactly 0, so every sum over the group's agents (d(λ),
    the imbalance, the Hessian) is the real agents' (up to the order of summation).  Its index
    is −1; the real agents keep the first k positions.
    """
    extra = kernels.lane_padding(group.k, lanes)
    if extra == 0:
        return group

    def grow(value: Any, fill: FloatArray | None = None) -> Any:
        if not (isinstance(value, np.ndarray) and value.ndim >= 1 and value.shape[0] == group.k):
            return value
        tail = np.zeros((extra, *value.shape[1:]), dtype=value.dtype) if fill is None else fill
        return np.concatenate([value, tail])

    eye = np.broadcast_to(np.eye(group.m), (extra, group.m, group.m))
    grown = {f.name: grow(getattr(group, f.name)) for f in fields(Group)}
    grown["R"] = grow(group.R, eye)
    grown["index"] = np.concatenate([group.index, np.full(extra, -1, dtype=group.index.dtype)])
    return Group(**grown)


def _chunks(group: Group, size: int) -> list[Group]:
    """The group split into consecutive blocks of at most ``size`` agents."""
    if group.k <= size:
        return [group]
    bounds = _chunks_bounds(group.k, size)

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
    #: (r(λ), the largest relative interval residual) once :meth:`_Dual.residuals` computed them
    residual: tuple[float, float] | None = None


class _Dual:
    """d(λ), its gradient (the imbalance) and its Hessian for one LQ problem, on the box lo ≤ λ ≤ hi."""

    def __init__(
        self,
        problem: LQProblem,
        lo: FloatArray | None = None,
        hi: FloatArray | None = None,
        C: FloatArray | None = None,
    ) -> None:
        self.problem = problem
        box = price_box(problem)
        self.lo = box[0] if lo is None else lo
        self.hi = box[1] if hi is None else hi
        compiled = kernels.compiled_kernels()
        # the numpy kernels pay per group and interval: small groups are padded together there
        self.batches = [(g, [g]) for g in problem.groups] if compiled else _merged(problem.groups)
        blocks = [c for g, _ in self.batches for c in _chunks(g, CHUNK)]
        #: the real agents of each block: the first ones of its data (the compiled kernels' blocks are
        #: padded to whole vector lanes, :func:`_with_lanes`)
        self.agents = [c.k for c in blocks]
        self.data = [_Data.of(_with_lanes(c, kernels.LANES) if compiled else c) for c in blocks]
        self.C = np.asarray(problem.supply, dtype=np.float64) if C is None else C
        self.c0 = sum((g.c0.sum(axis=0) for g in problem.groups), np.zeros(problem.T))
        self.evaluations = 0
        #: the stopping test's targets (:meth:`distance`), set by :func:`_solve_dual`: the KKT
        #: residual's (tol × the energy scale), and each interval's relative one (None: not tested)
        self.target: float | None = None
        self.tol: float | None = None
        self.scale = 1.0
        # the compiled kernels for every group when numba is installed (the same operations in
        # the same order as the numpy kernels, except S_t⁻¹ for m ≥ 3: Cholesky there, LAPACK's
        # inverse here; the tests hold the two to 1e-12)
        sweeps = (
            (_backward_compiled, _rollout_compiled, _hessian_upper_compiled)
            if compiled
            else (_backward, _rollout, _hessian_upper)
        )
        self.kernels = [sweeps] * len(self.data)

    def residuals(self, pt: _Point) -> tuple[float, float]:
        """At a point whose imbalance is known (:meth:`primal`): the KKT residual r(λ) (absolute) and
        the largest of the intervals' residuals relative to their own scale max(C(t), Σ_i h_i(t)),
        floored at INTERVAL_FLOOR of the energy scale; computed once per point."""
        if pt.residual is None:
            assert pt.grad is not None, "the residuals need the imbalance (primal)"
            r = kkt_residuals(pt.lam, pt.grad, self.lo, self.hi)
            if not r.size:
                pt.residual = (0.0, 0.0)
            else:
                own = np.maximum(np.maximum(np.abs(self.C), pt.grad + self.C), INTERVAL_FLOOR * self.scale)
                pt.residual = (float(np.max(r)), float(np.max(r / own)))
        return pt.residual

    def distance(self, res: float, relative: float) -> float:
        """How far an iterate with these :meth:`residuals` is from passing the stopping test, in units
        of its two targets: max(r(λ) / target, relative / tol) (the first alone where the
        per-interval test does not apply, with finite grid limits)."""
        assert self.target is not None, "the stopping test is set by _solve_dual"
        return max(res / self.target, 0.0 if self.tol is None else relative / self.tol)

    def set_box(self, lo: FloatArray, hi: FloatArray, C: FloatArray) -> None:
        """Another piece of the extended dual: the box lo ≤ λ ≤ hi and the supply C(t) + shift."""
        self.lo, self.hi, self.C = lo, hi, C

    def at(self, lam: FloatArray) -> _Point:
        """d(λ) = Σ_i J_i(λ) + λ'(Σ_i ū'Hū − C) from one backward sweep per group."""
        self.evaluations += 1
        gains = [kern[0](D, lam) for D, kern in zip(self.data, self.kernels, strict=True)]
        J = sum(float(G.value.sum()) for G in gains)
        lin = float(lam @ (self.c0 - self.C))
        scale = sum(float(np.abs(G.value).sum()) for G in gains) + float(lam @ (np.abs(self.c0) + np.abs(self.C)))
        return _Point(lam=lam, value=J + lin, scale=scale, gains=gains)

    def primal(self, pt: _Point) -> FloatArray:
        """Roll out every group at pt; store X, U, w and return ∂d/∂λ = Σ_i h_i − C."""
        if pt.grad is not None:
            return pt.grad
        demand = np.zeros_like(self.C)
        pt.X, pt.U, pt.W = [], [], []
        for D, G, kern in zip(self.data, pt.gains, self.kernels, strict=True):
            X, U = kern[1](D, G)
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
        M = np.zeros((T, T))
        for D, G, W, kern in zip(self.data, pt.gains, pt.W, self.kernels, strict=True):
            kern[2](D, G, W, M)
        return _symmetrised(M)


def kkt_residual(
    lam: FloatArray, imbalance: FloatArray, lo: FloatArray | None = None, hi: FloatArray | None = None
) -> float:
    """The projected-gradient residual r(λ) of the module docstring, absolute.

    ``imbalance`` is ∂d/∂λ = Σh − C; the box is lo ≤ λ ≤ hi (default λ ≥ 0): |Σh − C| where
    λ_t is strictly inside, (Σh − C)⁺ at lo_t, (C − Σh)⁺ at hi_t, 0 where lo_t = hi_t.
    """
    r = kkt_residuals(lam, imbalance, lo, hi)
    return float(np.max(r)) if r.size else 0.0


def kkt_residuals(
    lam: FloatArray, imbalance: FloatArray, lo: FloatArray | None = None, hi: FloatArray | None = None
) -> FloatArray:
    """The projected-gradient residual of each interval (:func:`kkt_residual` is their max)."""
    at_lo = lam <= (0.0 if lo is None else lo)
    at_hi = np.zeros_like(at_lo) if hi is None else lam >= hi
    r = np.abs(imbalance)
    r = np.where(at_lo, np.maximum(imbalance, 0.0), r)
    r = np.where(at_hi, np.maximum(-imbalance, 0.0), r)
    return np.asarray(np.where(at_lo & at_hi, 0.0, r))


def _project(x: FloatArray, lo: FloatArray, hi: FloatArray) -> FloatArray:
    """P(x) = min(max(x, lo), hi), the projection onto the box (max(x, 0) without a grid)."""
    return np.asarray(np.minimum(np.maximum(x, lo), hi))


def price_box(problem: LQProblem) -> tuple[FloatArray, FloatArray]:
    """(lo, hi), the prices the dual allows: (0, ∞) without a grid, the grid's price bounds with one.

    lo_t = max(0, ρ_t) where the export is unlimited, hi_t = π_t where the import is
    unlimited (:meth:`solver.model.GridConnection.price_bounds`); a finite limit leaves its
    side open (the price can pass π_t or ρ_t once the limit binds).
    """
    T = problem.T
    grid = problem.grid
    if grid is None:
        return np.zeros(T), np.full(T, np.inf)
    return grid.price_bounds()


@dataclass(frozen=True, eq=False)
class _Pieces:
    """The extended dual of a grid with finite limits, piece by piece (docs/grid.md).

    Where 0 < G_t < ∞ the dual term −G_t (λ_t − π_t)⁺ has a kink at π_t: below it the
    interval's dual is d's, above it d's with supply C(t) + G_t (the import at its limit);
    where 0 < E_t < ∞ and ρ_t > 0, −E_t (ρ_t − λ_t)⁺ has a kink at ρ_t, and below it the
    supply is C(t) − E_t.  On one piece per interval (``piece`` −1 below ρ, 0 between,
    +1 above π) the dual is smooth on a box, which the projected Newton method solves.
    """

    pi: FloatArray
    rho: FloatArray
    G: FloatArray
    E: FloatArray
    above: NDArray[np.bool_]  # a kink at π_t (0 < G_t < ∞)
    below: NDArray[np.bool_]  # a kink at ρ_t (0 < E_t < ∞, ρ_t > 0)

    @classmethod
    def of(cls, problem: LQProblem) -> _Pieces | None:
        grid = problem.grid
        if grid is None or grid.box_dual:
            return None
        G, E = grid.import_capacity, grid.export_capacity
        rho = grid.export_price
        return cls(
            pi=grid.import_price,
            rho=rho,
            G=G,
            E=E,
            above=(G > 0.0) & np.isfinite(G),
            below=(E > 0.0) & np.isfinite(E) & (rho > 0.0),
        )

    def start(self, lam: FloatArray) -> NDArray[np.int64]:
        """The piece holding λ (the middle one at a kink; above π where the middle is empty, π_t < 0)."""
        piece = np.zeros(lam.shape, dtype=np.int64)
        piece[self.above & ((lam > self.pi) | (self.pi < 0.0))] = 1
        piece[self.below & (lam < self.rho)] = -1
        return piece

    def box(self, piece: NDArray[np.int64]) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(lo, hi, shift) of the pieces: the box and the supply added to C(t) on each."""
        lo = np.where(self.E > 0.0, np.maximum(self.rho, 0.0), 0.0)
        hi = np.where(self.G > 0.0, self.pi, np.inf)
        shift = np.zeros_like(lo)
        up, down = piece > 0, piece < 0
        lo = np.where(up, np.maximum(self.pi, 0.0), np.where(down, 0.0, lo))
        hi = np.where(up, np.inf, np.where(down, self.rho, hi))
        shift = np.where(up, self.G, np.where(down, -self.E, shift))
        return lo, hi, shift

    def switch(
        self, piece: NDArray[np.int64], lam: FloatArray, imbalance: FloatArray, violated: NDArray[np.bool_]
    ) -> NDArray[np.int64]:
        """The pieces after moving every violated interval across its kink.

        At λ_t = π_t the interval is optimal iff 0 ≤ Σh − C ≤ G_t (up to y_t): above G_t it
        moves up, below 0 it moves down; at λ_t = ρ_t likewise with −E_t ≤ Σh − C ≤ 0.
        """
        new = piece.copy()
        at_pi = self.above & (self.pi >= 0.0) & (lam == self.pi)
        at_rho = self.below & (lam == self.rho)
        new[violated & at_pi & (piece == 0) & (imbalance > self.G)] = 1
        new[violated & at_pi & (piece == 1) & (imbalance < 0.0)] = 0
        new[violated & at_rho & (piece == 0) & (imbalance < -self.E)] = -1
        new[violated & at_rho & (piece == -1) & (imbalance > 0.0)] = 0
        return new


def grid_residual(lam: FloatArray, imbalance: FloatArray, problem: LQProblem) -> FloatArray:
    """Per interval, the distance of Σh − C from the imbalances the grid and disposal can take at λ.

    At λ_t the import can be g ∈ {0} (λ < π), [0, G] (λ = π), {G} (λ > π), the export
    y ∈ {E} (λ < ρ), [0, E] (λ = ρ), {0} (λ > ρ), and disposal w ≥ 0 only at λ_t = 0; λ is
    optimal iff Σh − C ∈ g − y − w for every t.  Without a grid this is :func:`kkt_residual`.
    """
    grid = problem.grid
    T = problem.T
    if grid is None:
        zeros = np.zeros(T)
        pi, rho, G, E = np.full(T, np.inf), np.full(T, -np.inf), zeros, zeros
    else:
        pi, rho = grid.import_price, grid.export_price
        G, E = grid.import_capacity, grid.export_capacity
    g_lo = np.where(lam > pi, G, 0.0)
    g_hi = np.where(lam < pi, 0.0, G)
    y_lo = np.where(lam < rho, E, 0.0)
    y_hi = np.where(lam > rho, 0.0, E)
    low = g_lo - y_hi - np.where(lam <= 0.0, np.inf, 0.0)
    high = g_hi - y_lo
    return np.asarray(np.maximum(np.maximum(low - imbalance, imbalance - high), 0.0))
