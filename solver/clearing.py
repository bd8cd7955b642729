"""The competitive equilibrium of a finite-horizon market's LQ problem (Proposition 1):
:func:`solve_lq`, which :func:`solver.clear` (:mod:`solver.dispatch`) calls.

Engines: ``"newton"`` (the default) maximises the dual by projected Newton with the exact
Hessian, vectorised Riccati recursions per agent group (:mod:`solver.engine`);
``"cvxpy"`` solves the social-welfare problem with cvxpy + Clarabel (:mod:`solver.welfare`),
the reference, at tolerances 1e-10 on a problem scaled per interval (then 1e-12, then
1e-12 unscaled, then Clarabel's defaults unscaled: :data:`REFERENCE_LADDER`; a rung where
Clarabel fails goes on to the next), each answer polished on its own active set
(:mod:`solver.polish`; ``detail["polish"]`` says "accepted" or why not); Clarabel's "optimal"
or "optimal_inaccurate" answers are both judged by the certificate alone, the first certified one is returned, and
prices that fail every attempt raise :class:`NumericalError` with status ``"inaccurate"`` — the
reference never returns uncertified prices.  Every engine ends in
:func:`solver.equilibrium.assemble`, so every result carries the same residuals and the
same verdict, ``ClearingResult.certificate`` (:func:`solver.certify`).

When the Newton engine fails with a status of :data:`FALLBACK_STATUSES` (its line search
or iteration limit, a singular Hessian; or ``"not_certified"``: it stopped at its rounding
floor, :data:`solver.engine.FLOOR_FACTOR`, with prices the certificate refuses), the
reference engine is tried before giving up:
its prices are returned only if certified, with ``SolverInfo.engine == "cvxpy"`` and
``SolverInfo.detail["fallback"]`` saying why; otherwise the Newton error is raised.

A grid connection (docs/grid.md) is handled as ``SolverInfo.detail["grid_method"]`` says:
``"price_bounds"`` — import and export limits each 0 or ∞ (unlimited, or none at that
interval), whose dual is d(λ) on the box max(0, ρ_t) ≤ λ_t ≤ π_t (a bound dropped where its
limit is 0), solved by the Newton engine; ``"extended_dual"`` — a limit strictly between 0
and ∞ somewhere, whose dual gains the non-smooth terms −G_t (λ_t − π_t)⁺ − E_t (ρ_t − λ_t)⁺,
maximised by the Newton engine piece by piece (:func:`solver.engine.solve_dual`);
``"reference"`` — the ``"cvxpy"`` engine, which models g and y as variables.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np
from numpy.typing import ArrayLike

from .engine import solve_dual
from .equilibrium import assemble
from .errors import InvalidMarketError, NumericalError
from .interior import solve_interior
from .kernels import one_blas_thread
from .lq import LQProblem
from .model import FloatArray
from .result import ClearingResult, SolverInfo

ENGINES = ("newton", "cvxpy", "interior")
DEFAULT_ENGINE = "newton"
#: the engine of a market with devices (bounds or a linear resource term, docs/devices.md)
DEVICE_ENGINE = "interior"
#: the reference engine's attempts, in order, until one certifies: (Clarabel's gap and
#: feasibility tolerances — its default is 1e-8 —, the problem scaled per interval or not)
REFERENCE_LADDER: tuple[tuple[float | None, bool], ...] = (
    (1e-10, True),
    (1e-12, True),
    (1e-12, False),
    (None, False),
)
#: Newton failures after which the reference engine is tried (with its certificate) before
#: giving up; a time limit or an overflow is raised as it is.  ``"not_certified"`` is a stop at
#: the rounding floor whose prices the certificate refuses (here and in δ_max's λ̄*(δ))
FALLBACK_STATUSES = frozenset({"line_search_failed", "iteration_limit", "singular_hessian", "not_certified"})


def solve_lq(
    problem: LQProblem,
    *,
    engine: str | None = None,
    price_threshold: float | None = None,
    warm_start: FloatArray | None = None,
    time_limit: float | None = None,
) -> ClearingResult:
    """Clear a canonical LQ problem with the named engine (``None``: the default).

    ``warm_start``: initial prices λ for the ``"newton"`` engine (ignored by ``"cvxpy"``).
    ``time_limit``: wall-time limit in seconds; exceeding it raises ``NumericalError`` with
    status ``"time_limit"``.
    """
    devices = problem.has_devices
    engine = engine or (DEVICE_ENGINE if devices else DEFAULT_ENGINE)
    if engine not in ENGINES:
        raise InvalidMarketError(
            f"unknown engine '{engine}'; choose one of {', '.join(ENGINES)}", field="engine", rule="choice"
        )
    if devices and engine == "newton":
        raise InvalidMarketError(
            "the newton engine does not model bounds or a linear resource term; a market with devices is cleared "
            "by the interior engine (or the cvxpy reference), docs/devices.md",
            field="engine",
            rule="devices",
        )
    t0 = time.perf_counter()
    grid = problem.grid
    if engine == "interior":
        try:
            return _interior(problem, price_threshold=price_threshold, time_limit=time_limit, t0=t0)
        except NumericalError as exc:  # infeasibility is an answer, a time limit a limit: both raised
            if exc.status not in FALLBACK_STATUSES:
                raise
            return _fallback(problem, exc, price_threshold=price_threshold, time_limit=time_limit, t0=t0, engine=engine)
    if engine == "newton":
        try:
            dual = solve_dual(problem, warm_start=warm_start, time_limit=time_limit)
        except NumericalError as exc:
            if exc.status not in FALLBACK_STATUSES:
                raise
            return _fallback(problem, exc, price_threshold=price_threshold, time_limit=time_limit, t0=t0)
        detail: dict[str, object] = {"dual_evaluations": dual.evaluations, "dual_kkt_residual": dual.residual}
        if dual.rounding_floor:
            detail["dual_rounding_floor"] = True
        if grid is not None:
            detail["grid_method"] = "price_bounds" if grid.box_dual else "extended_dual"
            detail["dual_pieces"] = dual.passes
        info = SolverInfo(
            engine="newton",
            status=dual.status,
            iterations=dual.iterations,
            seconds=time.perf_counter() - t0,
            detail=detail,
        )
        with one_blas_thread():  # the certificate's small products, as in the engine
            result = assemble(
                problem,
                dual.states,
                dual.inputs,
                dual.prices,
                info,
                price_threshold=price_threshold,
                stacked=dual.stacked,
            )
        if dual.rounding_floor and not result.certificate.certified:
            # a stop at the rounding floor is only as good as its certificate
            failure = NumericalError(
                f"the Newton engine stopped at its rounding floor (KKT residual {dual.residual:.3g} of the "
                f"energy scale) with prices the certificate refuses: {result.certificate.summary()}",
                status="not_certified",
            )
            return _fallback(problem, failure, price_threshold=price_threshold, time_limit=time_limit, t0=t0)
        return result
    return _reference(problem, price_threshold=price_threshold, time_limit=time_limit, t0=t0)


def _interior(
    problem: LQProblem, *, price_threshold: float | None, time_limit: float | None, t0: float
) -> ClearingResult:
    """The ``"interior"`` engine (:mod:`solver.interior`), certified on its prices, schedules and bound multipliers."""
    sol = solve_interior(problem, time_limit=time_limit)
    detail: dict[str, object] = {"residual": sol.residual}
    if sol.status == "rounding_floor":  # stopped at rounding: certified below, or refused
        detail["rounding_floor"] = True
    flows = None
    if problem.grid is not None:
        detail["grid_method"] = "interior"
        assert sol.import_energy is not None and sol.export_energy is not None
        flows = (sol.import_energy, sol.export_energy)
    info = SolverInfo(
        engine="interior", status="optimal", iterations=sol.iterations, seconds=time.perf_counter() - t0, detail=detail
    )
    result = assemble(
        problem,
        [],
        [],
        sol.prices,
        info,
        price_threshold=price_threshold,
        flows=flows,
        stacked=(sol.states, sol.inputs),
        # without devices the verdict is the prices' own (solver.certify): the agents' best responses
        # recomputed by Riccati, whatever engine found the prices
        multipliers=sol.multipliers if problem.has_devices else None,
    )
    if not result.certificate.certified:
        raise NumericalError(
            f"the interior-point engine's prices are not certified: {result.certificate.summary()}",
            status="not_certified",
        )
    return result


def _fallback(
    problem: LQProblem,
    failure: NumericalError,
    *,
    price_threshold: float | None,
    time_limit: float | None,
    t0: float,
    engine: str = "newton",
) -> ClearingResult:
    """The reference engine's certified prices after the Newton (or interior) ``engine`` failed with
    ``failure``.

    The result says so in ``SolverInfo.detail["fallback"]`` (and ``"<engine>_status"``); if the
    reference cannot certify its prices either, the engine's error is raised, with the
    reference's verdict added to its message.
    """
    try:
        result = _reference(problem, price_threshold=price_threshold, time_limit=time_limit, t0=t0)
    except NumericalError as exc:
        raise NumericalError(
            f"{failure} — and the reference engine, tried as a fallback, failed too: {exc}", status=failure.status
        ) from None
    note = (
        f"the {engine} engine failed ({failure.status}: {failure}); these are the reference engine's prices, "
        "certified by solver.certify"
    )
    info = replace(result.solver, detail={**result.solver.detail, "fallback": note, f"{engine}_status": failure.status})
    return replace(result, solver=info)


def _reference(
    problem: LQProblem, *, price_threshold: float | None, time_limit: float | None, t0: float
) -> ClearingResult:
    """The ``"cvxpy"`` engine: the first certified attempt of :data:`REFERENCE_LADDER`."""
    # cvxpy on first use: a third of a second of every import of the solver otherwise, paid by
    # each server and CLI run that never asks for the reference engine (the service's solve
    # pool preloads it, service.sandbox.PRELOAD)
    from .welfare import solve_welfare

    grid = problem.grid
    best: tuple[ClearingResult, str] | None = None
    failures: list[str] = []
    for accuracy, scaled in REFERENCE_LADDER:
        left = None if time_limit is None else max(time_limit - (time.perf_counter() - t0), 1e-3)
        try:
            sol = solve_welfare(
                problem, time_limit=left, accuracy=accuracy, accept_inaccurate=True, scaled=scaled, polish=True
            )
        except NumericalError as exc:  # Clarabel failed on this rung: the next one may not
            if exc.status == "time_limit":
                raise
            failures.append(f"tolerance {accuracy or 'default'}{'' if scaled else ' unscaled'}: {exc.status}")
            continue
        detail = {
            "solver": "CLARABEL",
            "clarabel_status": sol.status,
            "polish": sol.polish,
            "setup_seconds": sol.setup_seconds,
            "accuracy": accuracy,
            "scaled": scaled,
        }
        flows = None
        if grid is not None:
            detail["grid_method"] = "reference"
            assert sol.import_energy is not None and sol.export_energy is not None
            flows = (sol.import_energy, sol.export_energy)
        seconds = time.perf_counter() - t0
        # the certificate, not Clarabel's status, is the judge: certified prices are "optimal"
        info = SolverInfo(engine="cvxpy", status="optimal", iterations=sol.iterations, seconds=seconds, detail=detail)
        result = assemble(
            problem,
            sol.states,
            sol.inputs,
            sol.prices,
            info,
            price_threshold=price_threshold,
            flows=flows,
            multipliers=sol.multipliers,
        )
        if result.certificate.certified:
            return result
        if best is None or result.certificate.max_residual < best[0].certificate.max_residual:
            best = (result, sol.status)
    if best is None:
        raise NumericalError(
            f"the reference engine failed at every attempt ({'; '.join(failures)})", status="inaccurate"
        )
    raise NumericalError(
        f"the reference engine's prices are inaccurate (Clarabel status '{best[1]}'): {best[0].certificate.summary()}",
        status="inaccurate",
    )


def checked_initial_prices(values: ArrayLike, horizon: int) -> FloatArray:
    """``initial_prices`` checked at the boundary: N finite values ≥ 0."""
    try:
        lam = np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError):
        raise InvalidMarketError(
            "initial_prices must be a list of numbers, one per interval", field="initial_prices", rule="numeric"
        ) from None
    if lam.shape != (horizon,):
        raise InvalidMarketError(
            f"initial_prices must have one value per interval (N = {horizon}), got shape {lam.shape}",
            field="initial_prices",
            rule="length",
        )
    if not np.all(np.isfinite(lam)) or np.any(lam < 0.0):
        raise InvalidMarketError(
            "initial_prices must be finite and ≥ 0 (currency per unit)", field="initial_prices", rule="range"
        )
    return lam


def aligned_prices(previous: ArrayLike, shift: int, horizon: int) -> FloatArray:
    """λ⁰ for a window that starts ``shift`` intervals after a window priced ``previous``: the
    previous prices of the same intervals, λ⁰_t = previous[t + shift], and for the intervals it did
    not price the last price it gave (held), 0 where it priced none of them.  The receding-horizon
    warm start of :func:`clear`'s ``initial_prices``."""
    prev = np.asarray(previous, dtype=np.float64)
    out = np.zeros(horizon)
    if shift < 0:
        raise ValueError("shift must be ≥ 0")
    common = max(0, min(horizon, prev.shape[0] - shift))
    out[:common] = np.maximum(prev[shift : shift + common], 0.0)
    if 0 < common < horizon:
        out[common:] = out[common - 1]
    return out
