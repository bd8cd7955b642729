"""The interior-point engine: the welfare problem with bounds (devices), Riccati steps per agent.

The problem (docs/devices.md, deviation variables of :mod:`solver.lq`) is

    minimise  Σ_i [ Σ_{t<T} x_iᵀQ_i x_i + u_iᵀR_i u_i + x_i(T)ᵀQ_T,i x_i(T) + 2q_T,iᵀx_i(T) ] + Σ_t (π_t g_t − ρ_t y_t)
    s.t.      x_i(t+1) = A_i x_i(t) + B_i u_i(t),   x_i(0) given,
              u_lo ≤ u_i(t) ≤ u_hi,   x_lo ≤ x_i(t+1) ≤ x_hi,
              Σ_i h_i(t) ≤ C(t) + g_t − y_t   (λ_t ≥ 0),   0 ≤ g_t ≤ G_t,  0 ≤ y_t ≤ E_t,

with h_i(t) = u_iᵀH_i u_i + 2 g_i(t)ᵀu_i + c_i(t), H_i ⪰ 0, R_i ≻ 0: a convex QCQP whose
balance multipliers λ*_t are the competitive prices (Proposition 1 carries over: the
Lagrangian still separates per agent at fixed λ, each agent's problem being its own with
its bounds).  A component with u_lo = u_hi (an EV away from its charger) is fixed there.

The method is a primal-dual interior point (Mehrotra's predictor-corrector) on the whole
problem.  Each Newton system is solved by structure, never stacked: the inputs are kept
strictly inside their bounds and the states follow the dynamics exactly, so the step of
every agent is one LQ problem in its Δu, Δx with time-varying weights 2Q + D_x(t) and
2R + 2λ_t H + D_u(t) (D the barrier's z/s), solved by a backward Riccati recursion;
the coupling through the balance is the T×T Schur complement S = Σ_i J_i M_i in Δλ (J_i(t)
= 2(H u_i(t) + g_i(t))ᵀ, M_i the agent's response to a unit Δλ_τ, one multi-right-hand-side
Riccati pass per group), SPD, factored by Cholesky.  Every sweep is vectorised over the
agents of a group.  The iteration stops when the balance and bound residuals are below
:data:`IPM_TOL` of their scales and the mean complementarity below it relative to the
objective; the result carries each agent's bound multipliers for the certificate
(:func:`solver.certificate.certify_devices`).  The Newton system's blocks, factorisations and
Schur complement are :mod:`solver.interior_system`; this module is the iteration around them.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np
import scipy.linalg as sla

from . import interior_system as kkt
from .errors import NumericalError
from .kernels import compiled_kernels
from .lq import LQProblem
from .model import FloatArray

#: stopping tolerance: balance, bound and stationarity residuals relative to their scales,
#: complementarity relative to the objective's scale
IPM_TOL = 1e-10
#: fraction of the way to the boundary a step may go
STEP_FRACTION = 0.995
MAX_ITERATIONS = 200
#: iterates with a residual at most KEEP_BELOW are kept; one DIVERGED_FACTOR times worse than the best
#: kept ends the iteration there, at the best, for the certificate to judge
KEEP_BELOW = 1e-5
DIVERGED_FACTOR = 1e3
#: where rounding keeps the residual above IPM_TOL: stop once it is below FLOOR_TOL and has not halved
#: for FLOOR_ITERATIONS iterations (``status`` "rounding_floor"; the certificate is the judge)
FLOOR_TOL = 1e-8
FLOOR_ITERATIONS = 5
#: a multiplier this many times the price scale, while the constraints stay unmet, means none can be
INFEASIBLE_GROWTH = 1e12


@dataclass(frozen=True, eq=False)
class BoundMultipliers:
    """One group's bound multipliers (k agents), ≥ 0, zero where a bound is absent or fixed:
    ``u_lo``/``u_hi`` (k, T, m) of u_lo ≤ u(t) ≤ u_hi, ``x_lo``/``x_hi`` (k, T, d) of
    x_lo ≤ x(t+1) ≤ x_hi, in currency per unit of input (state)."""

    u_lo: FloatArray
    u_hi: FloatArray
    x_lo: FloatArray
    x_hi: FloatArray


@dataclass(frozen=True, eq=False)
class InteriorSolution:
    """λ*, the schedules stacked per group (deviation variables), bound multipliers, grid flows, report."""

    prices: FloatArray
    states: list[FloatArray]  # per group (k, T+1, d)
    inputs: list[FloatArray]  # per group (k, T, m)
    multipliers: list[BoundMultipliers]
    import_energy: FloatArray | None
    export_energy: FloatArray | None
    status: str
    iterations: int
    residual: float
    seconds: float


@dataclass(eq=False)
class _Point:
    """The iterate's residuals: the balance r_b, each block's bound residuals, gradients and Jacobians,
    the complementarity pairs and their mean μ, and the stopping measures."""

    r_b: FloatArray
    r_bnd: list[tuple[FloatArray, FloatArray, FloatArray, FloatArray]]
    r_dyn: list[FloatArray]  # per block A x(t) + B u(t) − x(t+1), (k, T, d)
    grads: list[tuple[FloatArray, FloatArray]]
    Js: list[FloatArray]
    pairs: list[tuple[FloatArray, FloatArray, FloatArray]]
    count: float
    mu: float
    primal: float
    residual: float


@dataclass(eq=False)
class _State:
    """The iterate: the blocks (inputs, states, bound slacks and multipliers), λ, the balance slack, the grid."""

    problem: LQProblem
    blocks: list[kkt.Block]
    ex: kkt.Exchange | None
    lam: FloatArray
    sb: FloatArray
    escale: float

    @classmethod
    def start(cls, problem: LQProblem) -> _State:
        T = problem.T
        blocks = [kkt.block(g, T) for g in problem.groups]
        C = problem.supply
        h = sum((kkt.resource(b).sum(axis=0) for b in blocks), np.zeros(T))
        escale = max(float(np.max(np.abs(C))), float(np.max(np.abs(h))), 1e-12)
        ex = kkt.Exchange.start(problem, escale) if problem.grid is not None else None
        lam = np.full(T, max(float(np.mean(np.abs(ex.pi))), 1e-3)) if ex is not None else np.ones(T)
        return cls(problem=problem, blocks=blocks, ex=ex, lam=lam, sb=np.maximum(C - h, 0.1 * escale), escale=escale)

    def measure(self) -> _Point:
        """The residuals at this iterate, each relative to its own scale (stationarity to its largest
        term, the balance to the energy scale, the bounds to the inputs' and states' scale, the mean
        complementarity to the objective's value)."""
        T, lam, ex, blocks = self.problem.T, self.lam, self.ex, self.blocks
        C = self.problem.supply
        h = sum((kkt.resource(b).sum(axis=0) for b in blocks), np.zeros(T))
        flows = np.zeros(T) if ex is None else ex.on_g * ex.g - ex.on_y * ex.y
        r_b = h - C - flows + self.sb
        pairs = kkt.pairs(blocks) + [(self.sb, lam, np.ones(T))] + ([] if ex is None else ex.pairs())
        count = sum(float(np.sum(mk)) for _, _, mk in pairs)
        mu = sum(float(np.sum(s * z * mk)) for s, z, mk in pairs) / count
        r_bnd = [kkt.bound_residuals(b) for b in blocks]
        r_dyn = [kkt.dynamics_residual(b) for b in blocks]
        grads = [kkt.gradients(b) for b in blocks]
        Js = [kkt.jacobian(b) for b in blocks]
        measured = [kkt.stationarity(b, lam, gu, J) for b, (gu, _), J in zip(blocks, grads, Js, strict=True)]
        gscale = max(scale for _, scale in measured)
        stat = max(float(np.max(np.abs(grad))) for grad, _ in measured) / max(gscale, 1e-300)
        vscale = max([1.0] + [max(float(np.max(np.abs(b.X))), float(np.max(np.abs(b.U)))) for b in blocks])
        bound_res = max(max(float(np.max(np.abs(r))) for r in rs) for rs in r_bnd) / vscale
        bound_res = max(bound_res, max(float(np.max(np.abs(r))) for r in r_dyn) / vscale)
        primal = max(float(np.max(np.abs(r_b))) / self.escale, bound_res)
        grid_res = 0.0
        if ex is not None:
            rg, ry, rgc, ryc = ex.residuals(lam)
            pscale = max(float(np.max(np.abs(ex.pi))), float(np.max(np.abs(lam))), 1e-300)
            grid_res = max(float(np.max(np.abs(rg))), float(np.max(np.abs(ry)))) / pscale
            primal = max(primal, max(float(np.max(np.abs(rgc))), float(np.max(np.abs(ryc)))) / self.escale)
        value = sum(
            float(np.einsum("kti,ktj,kij->", b.U, b.U, b.grp.R))
            + float(np.einsum("kti,ktj,kij->", b.X[:, 1:], b.X[:, 1:], b.grp.Q))
            for b in blocks
        ) + float(np.sum(np.abs(lam * C)))
        residual = max(stat, primal, grid_res, mu * count / max(value, 1e-300))
        return _Point(
            r_b=r_b,
            r_bnd=r_bnd,
            r_dyn=r_dyn,
            grads=grads,
            Js=Js,
            pairs=pairs,
            count=count,
            mu=mu,
            primal=primal,
            residual=residual,
        )

    def kept(self) -> _State:
        """A copy of this iterate that later steps leave as it is (they rebind every array but the states)."""
        blocks = [replace(b, X=b.X.copy()) for b in self.blocks]
        return replace(self, blocks=blocks, ex=None if self.ex is None else replace(self.ex))

    def advance(self, step: _Step, ap: float, ad: float) -> None:
        """Move the primal variables (inputs, states, slacks, g, y) by α_p times their step and the
        multipliers (bound multipliers, λ) by α_d times theirs."""
        for j, (b, (du, dx)) in enumerate(zip(self.blocks, step.primal, strict=True)):
            b.U = b.U + ap * du * b.free
            b.X[:, 1:] = b.X[:, 1:] + ap * dx  # not a new rollout: open loop, rounding grows with A^t
            (d_sul, d_zul), (d_suh, d_zuh), (d_sxl, d_zxl), (d_sxh, d_zxh) = step.pairs[4 * j : 4 * j + 4]
            b.s_ulo, b.z_ulo = b.s_ulo + ap * d_sul, b.z_ulo + ad * d_zul
            b.s_uhi, b.z_uhi = b.s_uhi + ap * d_suh, b.z_uhi + ad * d_zuh
            b.s_xlo, b.z_xlo = b.s_xlo + ap * d_sxl, b.z_xlo + ad * d_zxl
            b.s_xhi, b.z_xhi = b.s_xhi + ap * d_sxh, b.z_xhi + ad * d_zxh
        nb = 4 * len(self.blocks)
        self.sb = self.sb + ap * step.pairs[nb][0]
        self.lam = self.lam + ad * step.dlam
        ex = self.ex
        if ex is not None:
            (dg, dz0), (dsg, dzG), (dy, dy0), (dsy, dzE) = step.pairs[nb + 1 :]
            ex.g, ex.z_g0 = ex.g + ap * dg, ex.z_g0 + ad * dz0
            ex.s_g, ex.z_gG = ex.s_g + ap * dsg, ex.z_gG + ad * dzG
            ex.y, ex.z_y0 = ex.y + ap * dy, ex.z_y0 + ad * dy0
            ex.s_y, ex.z_yE = ex.s_y + ap * dsy, ex.z_yE + ad * dzE


@dataclass(eq=False)
class _Step:
    """A Newton step: (Δu, Δx) per block, (Δs, Δz) per complementarity pair (order of :class:`_Point`), Δλ."""

    primal: list[tuple[FloatArray, FloatArray]]
    pairs: list[tuple[FloatArray, FloatArray]]
    dlam: FloatArray


class _Newton:
    """The Newton system at an iterate, factored once: each block's Riccati factor and the Cholesky
    factor of the Schur complement S + diag(s_b/λ + 1/D_g + 1/D_y) in Δλ (docs/devices.md)."""

    def __init__(self, state: _State, point: _Point) -> None:
        self.state, self.point = state, point
        T = state.problem.T
        self.factors = [kkt.factor(b, state.lam) for b in state.blocks]
        Sm = sum(
            (kkt.schur(b, f, J) for b, f, J in zip(state.blocks, self.factors, point.Js, strict=True)), np.zeros((T, T))
        )
        diag = state.sb / state.lam
        self.Dg = self.Dy = np.ones(T)
        if state.ex is not None:
            self.Dg, self.Dy = state.ex.weights()
            diag = diag + state.ex.on_g / self.Dg + state.ex.on_y / self.Dy
        try:
            # equilibrated: where λ_t → 0 the diagonal s_b/λ_t grows without bound, and the factor of the
            # unscaled matrix would lose the binding intervals' digits to it
            M = 0.5 * (Sm + Sm.T) + np.diag(diag)
            if not np.all(np.diag(M) > 0.0):  # rounding has taken a diagonal entry: not positive definite
                raise np.linalg.LinAlgError("a diagonal entry is not positive")
            self.scale = 1.0 / np.sqrt(np.diag(M))
            self.chol = sla.cho_factor(M * self.scale[:, None] * self.scale[None, :], lower=True)
        except (np.linalg.LinAlgError, ValueError):
            raise NumericalError(
                "the interior point's Schur complement is not positive definite", status="singular_hessian"
            ) from None

    def direction(self, targets: list[FloatArray]) -> _Step:
        """The step for complementarity targets s∘z = t per pair (0: the affine step)."""
        st, pt = self.state, self.point
        lam, sb, ex = st.lam, st.sb, st.ex
        T = st.problem.T
        nb = 4 * len(st.blocks)
        rhs = pt.r_b + (targets[nb] - lam * sb) / lam
        e_g = e_y = np.zeros(T)
        if ex is not None:
            e_g, e_y = ex.shifts(lam, targets[nb + 1 :])
            rhs = rhs - ex.on_g * e_g / self.Dg + ex.on_y * e_y / self.Dy
        linear = []
        for j, (b, f, J) in enumerate(zip(st.blocks, self.factors, pt.Js, strict=True)):
            tul, tuh, txl, txh = targets[4 * j : 4 * j + 4]
            rul, ruh, rxl, rxh = pt.r_bnd[j]
            gu, gx = pt.grads[j]
            Dul, Duh = b.m_ulo * b.z_ulo / b.s_ulo, b.m_uhi * b.z_uhi / b.s_uhi
            Dxl, Dxh = b.m_xlo * b.z_xlo / b.s_xlo, b.m_xhi * b.z_xhi / b.s_xhi
            rho_u = gu + lam[None, :, None] * J
            rho_u = rho_u - b.m_ulo * tul / b.s_ulo + Dul * rul + b.m_uhi * tuh / b.s_uhi - Duh * ruh
            rho_u = rho_u * b.free
            rho_x = gx - b.m_xlo * txl / b.s_xlo + Dxl * rxl + b.m_xhi * txh / b.s_xhi - Dxh * rxh
            du0, _ = kkt.solve(b, f, rho_u, rho_x, pt.r_dyn[j])
            linear.append((rho_u, rho_x))
            rhs = rhs + np.einsum("ktm,ktm->t", J, du0)
        dlam = self.scale * sla.cho_solve(self.chol, self.scale * rhs)
        primal = []
        pairs: list[tuple[FloatArray, FloatArray]] = []
        dJ = np.zeros(T)
        for j, (b, f, J, (rho_u, rho_x)) in enumerate(zip(st.blocks, self.factors, pt.Js, linear, strict=True)):
            du, dx = kkt.solve(b, f, rho_u + dlam[None, :, None] * J, rho_x, pt.r_dyn[j])
            primal.append((du, dx))
            dJ += np.einsum("ktm,ktm->t", J, du)
            rul, ruh, rxl, rxh = pt.r_bnd[j]
            moves = (du + rul, -du + ruh, dx + rxl, -dx + rxh)
            for (s, z, mk), ds, tgt in zip(pt.pairs[4 * j : 4 * j + 4], moves, targets[4 * j : 4 * j + 4], strict=True):
                ds = ds * mk
                pairs.append((ds, mk * (tgt / s - z - z / s * ds)))
        dg = dy = np.zeros(T)
        if ex is not None:
            dg = ex.on_g * (dlam + e_g) / self.Dg
            dy = ex.on_y * (-dlam + e_y) / self.Dy
        dsb = -pt.r_b - dJ + (0.0 if ex is None else ex.on_g * dg - ex.on_y * dy)
        pairs.append((dsb, dlam))
        if ex is not None:
            _, _, rgc, ryc = ex.residuals(lam)
            moves_g = (dg, -dg + rgc, dy, -dy + ryc)
            for (s, z, mk), ds, tgt in zip(pt.pairs[nb + 1 :], moves_g, targets[nb + 1 :], strict=True):
                ds = ds * mk
                pairs.append((ds, mk * (tgt / s - z - z / s * ds)))
        return _Step(primal=primal, pairs=pairs, dlam=dlam)


def solve_interior(problem: LQProblem, *, time_limit: float | None = None) -> InteriorSolution:
    """λ* and the schedules of a market with bounds (docs/devices.md), by the interior-point method above.

    Raises :class:`NumericalError` with status ``"infeasible"`` when the iterates show no
    schedule meets the bounds and the balance (a state bound no input reaches, or demand that
    supply and import cannot meet), ``"iteration_limit"`` or ``"time_limit"`` otherwise.
    """
    t0 = time.perf_counter()
    state = _State.start(problem)
    scale_z = max(1.0, 0.0 if state.ex is None else float(np.max(np.abs(state.ex.pi))))
    status = "iteration_limit"
    point = state.measure()
    iterations = 0
    best, stalled = math.inf, 0
    kept: tuple[_State, _Point] | None = None
    unbounded = False  # the multipliers' growth that shows infeasibility (not a mere iteration limit)
    while iterations < MAX_ITERATIONS:
        if point.residual <= IPM_TOL:
            status = "optimal"
            break
        if kept is not None and point.residual > DIVERGED_FACTOR * kept[1].residual:
            # the steps lost the digits they had (barrier weights far above the effort weights at a
            # degenerate corner, e.g. a battery at a bound charging and discharging nothing): the
            # best iterate is the answer, judged by the certificate as a rounding-floor stop is
            state, point = kept
            status = "rounding_floor"
            break
        if point.residual <= KEEP_BELOW and (kept is None or point.residual < kept[1].residual):
            kept = (state.kept(), point)
        # the rounding floor: within FLOOR_TOL and no longer halving — the certificate judges the answer
        stalled = 0 if point.residual < 0.5 * best else stalled + 1
        best = min(best, point.residual)
        if point.residual <= FLOOR_TOL and stalled >= FLOOR_ITERATIONS:
            status = "rounding_floor"
            break
        if point.primal > 1e-6 and max(float(np.max(z * mk)) for _, z, mk in point.pairs) > INFEASIBLE_GROWTH * scale_z:
            unbounded = True
            break  # multipliers without bound while the constraints stay unmet: no point meets them
        if time_limit is not None and time.perf_counter() - t0 > time_limit:
            raise NumericalError(
                f"the interior-point engine hit its time limit of {time_limit:g} s", status="time_limit"
            )
        iterations += 1
        newton = _Newton(state, point)
        # Mehrotra: the affine step (targets 0), then the centred and corrected one
        affine = newton.direction([np.zeros_like(s) for s, _, _ in point.pairs])
        ap_aff = ad_aff = min(kkt.max_step(point.pairs, affine.pairs))
        mu_aff = (
            sum(
                float(np.sum(mk * (s + ap_aff * ds) * (z + ad_aff * dz)))
                for (s, z, mk), (ds, dz) in zip(point.pairs, affine.pairs, strict=True)
            )
            / point.count
        )
        sigma = min(1.0, (mu_aff / point.mu) ** 3)
        targets = [
            mk * (sigma * point.mu - ds * dz) for (_, _, mk), (ds, dz) in zip(point.pairs, affine.pairs, strict=True)
        ]
        step = newton.direction(targets)
        # one step length for all: λ enters the Hessian (2λ_t H), and separate primal and dual lengths
        # were measured to stall on the device markets of the tests
        alpha = min(1.0, STEP_FRACTION * min(kkt.max_step(point.pairs, step.pairs)))
        state.advance(step, alpha, alpha)
        if not (all(np.all(np.isfinite(b.U)) for b in state.blocks) and np.all(np.isfinite(state.lam))):
            raise NumericalError("the interior-point iterates are not finite (overflow)", status="non_finite")
        point = state.measure()
    if status not in ("optimal", "rounding_floor"):
        if unbounded:
            raise NumericalError(
                "no schedule meets the bounds and the balance together: the interior point stopped after "
                f"{iterations} iterations with a constraint residual of {point.primal:.3g} of its scale (a state "
                "bound no input can reach, or demand that supply and import cannot meet)",
                status="infeasible",
            )
        raise NumericalError(
            f"the interior-point engine stopped after {iterations} iterations at residual {point.residual:.3g}",
            status="iteration_limit",
        )
    ex = state.ex
    mults = [
        BoundMultipliers(u_lo=b.z_ulo * b.m_ulo, u_hi=b.z_uhi * b.m_uhi, x_lo=b.z_xlo * b.m_xlo, x_hi=b.z_xhi * b.m_xhi)
        for b in state.blocks
    ]
    return InteriorSolution(
        prices=np.maximum(state.lam, 0.0),
        states=[b.X for b in state.blocks],
        inputs=[b.U for b in state.blocks],
        multipliers=mults,
        import_energy=None if ex is None else ex.on_g * ex.g,
        export_energy=None if ex is None else ex.on_y * ex.y,
        status=status,
        iterations=iterations,
        residual=point.residual,
        seconds=time.perf_counter() - t0,
    )


def warm_interior_kernels() -> bool:
    """Compile (or load from numba's persistent cache) the interior engine's kernels now; True if in use."""
    if not compiled_kernels():
        return False
    from . import _compiled_interior

    _compiled_interior.warm()
    return True


__all__ = ["IPM_TOL", "BoundMultipliers", "InteriorSolution", "solve_interior", "warm_interior_kernels"]
