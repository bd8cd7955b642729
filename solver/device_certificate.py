"""The certificate of a market with devices (docs/devices.md): prices, schedules and bound multipliers.

With bounds an agent's best response at λ is a constrained problem; convexity makes its KKT
conditions sufficient, so the claim "these schedules are every agent's own optimum at λ
and the market balances" is checked from the schedules U_i and the bound multipliers
ν_i ≥ 0 given with the prices.  The states are recomputed from x_i(0) and U_i (never taken
as given).  For every agent and interval, in deviation variables (:mod:`solver.lq`), with
μ_T = 2(Q_T x(T) + q_T) − ν_xlo(T) + ν_xhi(T) and μ_t = 2Q x(t) − ν_xlo(t) + ν_xhi(t) + Aᵀμ_{t+1}:

* ``stationarity``           |2R u(t) + r + 2λ_t (H u(t) + g(t)) + Bᵀμ_{t+1} − ν_ulo(t) + ν_uhi(t)| on the
  inputs that are not fixed (u_lo < u_hi), relative to the largest of its terms;
* ``dynamics``               |A x(t) + B u(t) − x(t+1)| (and x(0) the agent's) relative to its scale, when
  the states are given rather than recomputed;
* ``bound``                  (u_lo − u)⁺, (u − u_hi)⁺, (x_lo − x)⁺, (x − x_hi)⁺ relative to the agent's
  scale of inputs and states (max |u|, |x| and its finite bounds);
* ``bound_sign``             (−ν)⁺ relative to the stationarity scale;
* ``bound_complementarity``  ν · (distance to its bound) relative to both scales;

the maximum over the agents at each interval, next to the balance's rules of
:mod:`solver.certificate` computed from the demand D_t = Σ_i h_i(u_i(t)) of the schedules:
``primal`` (D_t − S_t)⁺/s_t, ``complementarity`` min((S_t − D_t)⁺/s_t, λ_t/p) (unused supply
only where the price is zero in effect), ``sign`` λ_t⁻/p and ``price_bound`` as there, with
p = max(max |λ|, max π, max(|2R u + r|, |Bᵀμ|, |ν|)/max |∂h/∂u|) the market's scale of value and
the grid's flows the ones the prices imply (:func:`solver.lq.grid_flows`), and s_t floored at
:data:`SCALE_FLOOR` of its largest value over the horizon (an interior point leaves ~1e-10 of the
energy scale where the exact answer is 0: an empty interval is judged at the market's scale, so
the certificate accepts 1e-8 of the largest interval's energy there, and nothing coarser).  Certified when every
residual at every interval is at most ``tol``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from .errors import InvalidMarketError
from .interior import BoundMultipliers
from .lq import LQProblem, grid_flows
from .model import FloatArray
from .result import CERT_TOL, DEVICE_RULES, PRICE_TOL, RULES, Certificate

__all__ = ["SCALE_FLOOR", "certify_devices"]

#: the smallest per-interval energy scale, as a fraction of the horizon's largest
SCALE_FLOOR = 1e-3


def _pos(v: FloatArray) -> FloatArray:
    return np.maximum(v, 0.0)


def certify_devices(
    problem: LQProblem,
    prices: FloatArray,
    inputs: Sequence[FloatArray],
    multipliers: Sequence[BoundMultipliers],
    *,
    states: Sequence[FloatArray] | None = None,
    tol: float = CERT_TOL,
) -> tuple[Certificate, list[FloatArray]]:
    """The verdict on (λ, U, ν) for a problem with devices, and the states it was judged on.

    ``inputs`` (k, T, m) and ``multipliers`` one per group of ``problem``, deviation variables.
    ``states`` (k, T+1, d) per group, when given (an engine's), are checked against the dynamics
    (rule ``dynamics``: |A x(t) + B u(t) − x(t+1)| relative to the agent's scale) instead of recomputed:
    a rollout in open loop multiplies the inputs' rounding by A^t, which an unstable agent over a long
    window makes large; without them the states are recomputed from x(0) and U.
    """
    T = problem.T
    lam = np.asarray(prices, dtype=np.float64).reshape(-1)
    if lam.shape != (T,):
        raise InvalidMarketError(
            f"prices must have one value per interval ({T}), got {lam.size}", field="prices", rule="shape"
        )
    if len(inputs) != len(problem.groups) or len(multipliers) != len(problem.groups):
        raise InvalidMarketError(
            "one schedule and one set of bound multipliers per agent", field="schedules", rule="shape"
        )
    finite = bool(np.all(np.isfinite(lam)))
    lam_pos = np.where(np.isfinite(lam), np.maximum(lam, 0.0), 0.0)
    per_rule = {rule: np.zeros(T) for rule in DEVICE_RULES}
    demand = np.zeros(T)
    value_scale = 0.0  # currency per unit of resource: the marginal values over max |∂h/∂u|, per group
    judged: list[FloatArray] = []
    for grp, U, nu in zip(problem.groups, inputs, multipliers, strict=True):
        U = np.asarray(U, dtype=np.float64)
        k, d, m = grp.k, grp.d, grp.m
        if U.shape != (k, T, m) or nu.u_lo.shape != (k, T, m) or nu.x_lo.shape != (k, T, d):
            raise InvalidMarketError("a schedule or multiplier has the wrong shape", field="schedules", rule="shape")
        if states is None:
            X = np.empty((k, T + 1, d))
            X[:, 0] = grp.x0
            for t in range(T):
                X[:, t + 1] = np.einsum("kij,kj->ki", grp.A, X[:, t]) + np.einsum("kim,km->ki", grp.B, U[:, t])
        else:
            X = np.asarray(states[len(judged)], dtype=np.float64)
            if X.shape != (k, T + 1, d):
                raise InvalidMarketError("a state trajectory has the wrong shape", field="states", rule="shape")
        judged.append(X)
        dyn = np.abs(np.einsum("kij,ktj->kti", grp.A, X[:, :-1]) + np.einsum("kim,ktm->kti", grp.B, U) - X[:, 1:])
        dyn = np.maximum(dyn, np.abs(X[:, 0] - grp.x0)[:, None, :] * (np.arange(T) == 0)[None, :, None])
        demand += (np.einsum("kti,kti->kt", U @ grp.H.mT + 2.0 * grp.g, U) + grp.c0).sum(axis=0)
        inf = np.inf
        ulo, uhi, xlo, xhi, fixed = grp.bound_arrays()
        # multipliers count only where their bound exists (a multiplier of an absent bound must be 0)
        zl = {"u_lo": nu.u_lo, "u_hi": nu.u_hi, "x_lo": nu.x_lo, "x_hi": nu.x_hi}
        xs = X[:, 1:]
        zx = nu.x_hi - nu.x_lo
        mus = np.empty((k, T, d))
        mu = 2.0 * (np.einsum("kij,kj->ki", grp.QT, X[:, T]) + grp.qT) + zx[:, T - 1]
        for t in range(T - 1, -1, -1):
            mus[:, t] = mu
            if t > 0:
                mu = 2.0 * np.einsum("kij,kj->ki", grp.Q, X[:, t]) + zx[:, t - 1] + np.einsum("kji,kj->ki", grp.A, mu)
        effort = 2.0 * (U @ grp.R.mT)
        if grp.cost is not None:
            effort = effort + grp.cost[:, None, :]
        price = 2.0 * lam_pos[None, :, None] * (U @ grp.H.mT + grp.g)
        adjoint = mus @ grp.B
        bound_terms = nu.u_hi - nu.u_lo
        jac = float(np.max(np.abs(2.0 * (U @ grp.H.mT + grp.g))))
        if jac > 0.0:  # the marginal values the price is traded against: effort, dynamics, bounds
            marginal = max(float(np.max(np.abs(t))) for t in (effort, adjoint, bound_terms))
            value_scale = max(value_scale, marginal / jac)
        grad = np.where(fixed, 0.0, effort + price + adjoint + bound_terms)
        gscale = max(
            float(np.max(np.abs(effort))),
            float(np.max(np.abs(price))),
            float(np.max(np.abs(adjoint))),
            float(np.max(np.abs(bound_terms))),
            1e-300,
        )
        per_rule["stationarity"] = np.maximum(per_rule["stationarity"], np.max(np.abs(grad), axis=(0, 2)) / gscale)
        bounds_abs = [np.abs(np.where(np.isfinite(b), b, 0.0)) for b in (ulo, uhi, xlo, xhi)]
        vscale = max(
            float(np.max(np.abs(U))), float(np.max(np.abs(X))), *(float(np.max(b)) for b in bounds_abs), 1e-300
        )
        per_rule["dynamics"] = np.maximum(per_rule["dynamics"], np.max(dyn, axis=(0, 2)) / vscale)
        gaps = {
            "u_lo": np.where(np.isfinite(ulo), U - ulo, inf),
            "u_hi": np.where(np.isfinite(uhi), uhi - U, inf),
            "x_lo": np.where(np.isfinite(xlo), xs - xlo, inf),
            "x_hi": np.where(np.isfinite(xhi), xhi - xs, inf),
        }
        for key, gap in gaps.items():
            z = zl[key]
            if key.startswith("u"):
                z = np.where(fixed, 0.0, z)  # a fixed input's bounds are one equality: any sign
            absent = np.isinf(gap)
            gap = np.where(absent, 0.0, gap)
            viol = np.where(absent, 0.0, _pos(-gap)) / vscale
            sign = _pos(-z) / gscale
            stray = np.where(absent, np.abs(z), 0.0) / gscale  # a multiplier of no bound
            comp = np.where(absent, 0.0, (_pos(z) / gscale) * (_pos(gap) / vscale))  # each scaled: no underflow
            per_rule["bound"] = np.maximum(per_rule["bound"], np.max(viol, axis=(0, 2)))
            per_rule["bound_sign"] = np.maximum(per_rule["bound_sign"], np.max(np.maximum(sign, stray), axis=(0, 2)))
            per_rule["bound_complementarity"] = np.maximum(per_rule["bound_complementarity"], np.max(comp, axis=(0, 2)))
    C = np.asarray(problem.supply, dtype=np.float64)
    grid = problem.grid
    lam_max = float(np.max(lam_pos)) if T else 0.0
    gin = np.zeros(T)
    yout = np.zeros(T)
    bound = np.zeros(T)
    if grid is not None:
        pi, rho = grid.import_price, grid.export_price
        band = PRICE_TOL * np.maximum.reduce([np.abs(pi), np.abs(rho), np.full(T, lam_max)])
        gin, yout = grid_flows(grid, lam_pos, demand - C, tol=band)
        over = _pos(lam_pos - pi) / np.maximum(np.maximum(np.abs(pi), lam_pos), 1e-300)
        under = _pos(rho - lam_pos) / np.maximum(np.maximum(np.abs(rho), lam_pos), 1e-300)
        bound = np.maximum(
            np.where(np.isinf(grid.import_capacity), over, 0.0), np.where(np.isinf(grid.export_capacity), under, 0.0)
        )
    available = C + gin - yout
    scale = np.maximum.reduce([np.abs(C), np.abs(demand), gin, yout])
    # floored at SCALE_FLOOR of the horizon's largest: an interior point's schedules are never exactly 0,
    # and an interval where nothing is supplied or drawn but 1e-9 kWh is judged at the market's scale
    scale = np.maximum(scale, SCALE_FLOOR * float(np.max(scale, initial=0.0)))
    scale = np.where(scale > 0.0, scale, 1.0)
    lam_abs = float(np.max(np.abs(np.where(np.isfinite(lam), lam, 0.0)))) if T else 0.0
    primal = _pos(demand - available) / scale
    unused = _pos(available - demand) / scale
    # a price is judged against the market's own scale of value, not only against the other prices
    # (a window priced 1e-14 everywhere is priced zero)
    pscale = max(lam_abs, value_scale, 0.0 if grid is None else float(np.max(np.abs(grid.import_price))))
    weight = lam_pos / pscale if pscale > 0.0 else np.zeros(T)
    complementarity = np.minimum(unused, weight)
    sign = np.minimum(1.0, _pos(-np.where(np.isfinite(lam), lam, 0.0)) / pscale) if pscale > 0.0 else np.zeros(T)
    rules = {"primal": primal, "complementarity": complementarity, "sign": sign, "price_bound": bound, **per_rule}
    names = (*RULES, *DEVICE_RULES)
    table = np.vstack([rules[r] for r in names])
    worst: int | None = None
    rule: str | None = None
    largest = 0.0
    if T:
        r, worst = divmod(int(np.argmax(table)), T)
        rule, largest = names[r], float(table[r, worst])
    if not finite:
        worst = int(np.flatnonzero(~np.isfinite(lam))[0])
        rule, largest = "non_finite", float("inf")
    cert = Certificate(
        certified=bool(finite and largest <= tol),
        worst_interval=worst,
        rule=rule,
        max_residual=largest,
        primal=primal,
        complementarity=complementarity,
        sign=sign,
        price_bound=bound,
        scale=scale,
        demand=demand,
        available=available,
        tol=tol,
        devices={r: per_rule[r] for r in DEVICE_RULES},
    )
    return cert, judged
