"""The one translator between the database and the solver, and between SolverError and HTTP.

* :func:`freeze_inputs` turns a community's rows into plain JSON values (agents, their
  latest forecasts, horizon, λ†) with a fingerprint of what the shaping cap depends on.
* :func:`build_snapshot` adds the cap that applies (agents above it are cleared at it),
  the solver settings and package versions: the exact input of a clearing run.
* :func:`market_from_snapshot` / :func:`replay` rebuild the ``solver.Market`` from a
  snapshot alone, so a run can be re-solved and compared.
* :func:`problem_from_solver_error`: invalid input → 422, infeasible → 409, numerical
  failure → 503 with the solver's status.
"""

from __future__ import annotations

import functools
import hashlib
import json
import platform
from collections.abc import Callable
from datetime import datetime, timedelta
from importlib import metadata
from typing import Any

import numpy as np

import service.store.repository as repo
import solver
from service.domain.auth import Principal, can_see_agent
from service.problems import ProblemError
from service.schemas import AgentSchedule, CapApplied, CappedAgent, IntervalPrice, RunRead
from service.store.models import Agent, ClearingRun, Community

SNAPSHOT_SCHEMA = 1
PACKAGES = ("microclear", "numpy", "scipy", "cvxpy", "clarabel")


# --- errors ----------------------------------------------------------------------------


def problem_from_solver_error(exc: solver.SolverError, *, context: str | None = None) -> ProblemError:
    """The HTTP problem for a solver error (never a bare 500)."""
    detail = f"{context}: {exc}" if context else str(exc)
    if isinstance(exc, solver.InvalidMarketError):
        return ProblemError(422, "invalid-market", detail, rule=exc.rule, field=exc.field, agent=exc.agent)
    if isinstance(exc, solver.InfeasibleError):
        return ProblemError(409, "infeasible", detail, solver_status=exc.status)
    if isinstance(exc, solver.NumericalError):
        return ProblemError(503, "solver-failure", detail, solver_status=exc.status)
    return ProblemError(422, "invalid-market", detail, rule="solver")


def canonical_json(value: Any) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=False)


def sha256_of(value: Any) -> str:
    return hashlib.sha256(canonical_json(value).encode("utf-8")).hexdigest()


# --- agents: validation and the cap ----------------------------------------------------


def validate_agent(fields: dict[str, Any], *, horizon: int) -> float:
    """Check an agent's data with the solver's own rules; return ‖Q‖₂.

    ``fields`` has ``name, A, B, H, R, x0`` and one of ``q`` / ``Q``.
    """
    try:
        agent = solver.Agent(
            name=fields["name"],
            A=fields["A"],
            B=fields["B"],
            H=fields["H"],
            R=fields["R"],
            Q=fields["q"] if fields.get("q") is not None else fields["Q"],
            x0=fields["x0"],
            supply=np.ones(horizon),
        )
    except solver.InvalidMarketError as exc:
        raise problem_from_solver_error(exc) from None
    return agent.q_norm


def preference_norm(q: float | None, Q: list[Any] | None) -> float:
    """‖Q‖₂ of a stored preference (q for Q = q·I)."""
    if q is not None:
        return float(q)
    return float(np.linalg.norm(np.asarray(Q, dtype=float), 2))


def enforce_cap(community: Community, *, q: float | None, Q: list[Any] | None) -> None:
    """422 ``cap-exceeded`` when the community has a cap and q (or ‖Q‖₂) is above it."""
    if community.cap_delta_max is None:
        return
    check = (
        solver.check_cap(community.cap_delta_max, q=q)
        if q is not None
        else solver.check_cap(community.cap_delta_max, Q=np.asarray(Q, dtype=float))
    )
    if not check.accepted:
        raise ProblemError(
            422,
            "cap-exceeded",
            f"{check.reason}; submit a value ≤ {check.cap:.6g}",
            field="q" if q is not None else "Q",
            value=check.value,
            cap=check.cap,
            cap_method=community.cap_method,
        )


# --- buildings: a physical description instead of matrices ------------------------------
#
# A building agent stores its derived A, B, H, R, x0 and q in the usual columns (so the cap,
# the fingerprint and every reader work unchanged) and its description and tracking terms
# in ``agent.building``: ``{"building": {...}, "x_ref": [...], "offset": [...]}``.


def stored_building(agent: Agent) -> dict[str, Any] | None:
    """The building record of a building agent (description, x_ref, offset), else None."""
    return agent.building


def stored_Q(agent: Agent) -> list[Any] | None:
    """The agent's preference matrix Q, or None (Q = q·I, or a building)."""
    return agent.q_matrix


def _series_length(value: Any, horizon: int, *, name: str, agent: str) -> None:
    if isinstance(value, list) and len(value) != horizon:
        raise ProblemError(
            422,
            "invalid-market",
            f"agent '{agent}': building.{name} must be one number or N = {horizon} values (one per interval), "
            f"got {len(value)}",
            rule="length",
            field=name,
            agent=agent,
        )


def derive_building(name: str, spec: dict[str, Any], *, horizon: int, interval_minutes: int) -> dict[str, Any]:
    """A building's matrices and tracking terms, built by the solver's own TCL builder.

    ``spec`` is the physical description (``BuildingSpec`` fields; ``pv_excess_kwh`` is not
    used: the matrices do not depend on it).  Returns ``A, B, H, R, x0, q`` and the record
    to store: ``{"building": spec without PV, "x_ref": [...], "offset": [...]}``.
    """
    for key in ("ambient_c", "pv_excess_kwh"):
        _series_length(spec.get(key), horizon, name=key, agent=name)
    desc = {k: v for k, v in spec.items() if v is not None and k != "pv_excess_kwh"}
    scenario = {
        "horizon": horizon,
        # a placeholder PV of 1 kWh keeps Assumption 1 out of the way; the forecast comes separately
        "agents": [{"name": name, "building": {**desc, "interval_minutes": interval_minutes, "pv_excess_kwh": 1.0}}],
    }
    try:
        agent = solver.market_from_dict(scenario).agents[0]
    except solver.InvalidMarketError as exc:
        raise problem_from_solver_error(exc) from None
    assert agent.x_ref is not None and agent.offset is not None and agent.q is not None
    return {
        "A": agent.A.tolist(),
        "B": agent.B.tolist(),
        "H": agent.H.tolist(),
        "R": agent.R.tolist(),
        "x0": agent.x0.tolist(),
        "q": float(agent.q),
        "record": {"building": desc, "x_ref": agent.x_ref.tolist(), "offset": agent.offset.tolist()},
    }


# --- freezing rows into values ---------------------------------------------------------


def _iso(dt: datetime) -> str:
    return dt.isoformat().replace("+00:00", "Z")


def freeze_inputs(session: Any, community: Community) -> dict[str, Any]:
    """A community's current inputs as plain JSON values, with the cap fingerprint."""
    forecasts = repo.latest_forecasts(session, community.id)
    agents = []
    for a in repo.list_agents(session, community.id):
        f = forecasts.get(a.id)
        frozen: dict[str, Any] = {
            "id": a.id,
            "name": a.name,
            "A": a.a_matrix,
            "B": a.b_matrix,
            "H": a.h_matrix,
            "R": a.r_matrix,
            "x0": a.x0,
            "q": a.q,
            "Q": stored_Q(a),
            "forecast": None
            if f is None
            else {"id": f.id, "version": f.version, "supply_kwh": f.supply_kwh, "created_at": _iso(f.created_at)},
        }
        building = stored_building(a)
        if building is not None:  # tracking terms (only building agents carry these keys)
            frozen.update(building=building["building"], x_ref=building["x_ref"], offset=building["offset"])
        agents.append(frozen)
    inputs = {
        "community": {
            "id": community.id,
            "name": community.name,
            "horizon": community.horizon,
            "price_cap": community.price_cap,
            "interval_minutes": community.interval_minutes,
            "start": _iso(community.start_at),
        },
        "agents": agents,
    }
    inputs["fingerprint"] = cap_fingerprint(inputs)
    return inputs


def cap_fingerprint(inputs: dict[str, Any]) -> str:
    """Hash of what δ_max depends on: horizon, λ†, and each agent's A, B, H, R, x0 and forecast."""
    return sha256_of(
        {
            "horizon": inputs["community"]["horizon"],
            "price_cap": inputs["community"]["price_cap"],
            "agents": [
                {
                    "id": a["id"],
                    "A": a["A"],
                    "B": a["B"],
                    "H": a["H"],
                    "R": a["R"],
                    "x0": a["x0"],
                    "supply_kwh": a["forecast"]["supply_kwh"] if a["forecast"] else None,
                    **({"x_ref": a["x_ref"], "offset": a["offset"]} if "x_ref" in a else {}),
                }
                for a in inputs["agents"]
            ],
        }
    )


def current_fingerprint(session: Any, community: Community) -> str:
    return str(freeze_inputs(session, community)["fingerprint"])


def require_solvable(inputs: dict[str, Any]) -> None:
    """409 when there are no agents or an agent has no forecast; 422 for a rule (e.g. C(t) ≤ 0)."""
    cid = inputs["community"]["id"]
    if not inputs["agents"]:
        raise ProblemError(409, "no-agents", f"community {cid} has no agents; register agents first")
    missing = [a for a in inputs["agents"] if a["forecast"] is None]
    if missing:
        names = ", ".join(f"'{a['name']}' (id {a['id']})" for a in missing)
        verb = "agent {} has" if len(missing) == 1 else "agents {} have"
        raise ProblemError(
            409,
            "missing-forecast",
            f"{verb.format(names)} no forecast; PUT /communities/{cid}/agents/{{id}}/forecast first",
            agents=[{"id": a["id"], "name": a["name"]} for a in missing],
        )
    try:
        market_from_inputs(inputs)
    except solver.InvalidMarketError as exc:
        raise problem_from_solver_error(exc) from None


def _agent(a: dict[str, Any], preference: float | list[Any]) -> solver.Agent:
    return solver.Agent(
        name=a["name"],
        A=a["A"],
        B=a["B"],
        H=a["H"],
        R=a["R"],
        Q=preference,  # type: ignore[arg-type]
        x0=a["x0"],
        supply=a["forecast"]["supply_kwh"],
        x_ref=a.get("x_ref"),
        offset=a.get("offset"),
    )


def market_from_inputs(inputs: dict[str, Any]) -> solver.Market:
    """The market with every agent's stored preference (no cap applied)."""
    c = inputs["community"]
    agents = tuple(_agent(a, a["q"] if a["q"] is not None else a["Q"]) for a in inputs["agents"])
    return solver.Market(agents=agents, horizon=c["horizon"], price_cap=c["price_cap"])


# --- snapshots -------------------------------------------------------------------------


@functools.cache
def _installed_versions() -> tuple[tuple[str, str], ...]:
    # importlib.metadata scans sys.path on every call (milliseconds under the GIL); the
    # installed versions do not change while the process runs
    out = [("python", platform.python_version())]
    for name in PACKAGES:
        try:
            out.append((name, metadata.version(name)))
        except metadata.PackageNotFoundError:
            out.append((name, "unknown"))
    return tuple(out)


def package_versions() -> dict[str, str]:
    """The Python and package versions a snapshot records (read once per process)."""
    return dict(_installed_versions())


def build_snapshot(inputs: dict[str, Any], cap: dict[str, Any] | None, *, engine: str | None) -> dict[str, Any]:
    """The exact input of a clearing: ``inputs`` plus the preference each agent is solved with.

    With a cap δ_max, an agent whose q (or ‖Q‖₂) exceeds it is solved at the cap: q = δ_max,
    or Q scaled to ‖Q‖₂ = δ_max.
    """
    agents = []
    for a in inputs["agents"]:
        submitted = preference_norm(a["q"], a["Q"])
        used_q, used_Q, capped = a["q"], a["Q"], False
        if cap is not None:
            delta = float(cap["delta_max"])
            check = solver.check_cap(delta, q=submitted)
            if not check.accepted:
                capped = True
                if a["q"] is not None:
                    used_q = delta
                else:
                    used_Q = (np.asarray(a["Q"], dtype=float) * (delta / submitted)).tolist()
        agents.append(
            {
                **a,
                "q_submitted": submitted,
                "q_used": used_q,
                "Q_used": used_Q if used_q is None else None,
                "q_norm_used": preference_norm(used_q, used_Q),
                "capped": capped,
            }
        )
    return {
        "schema": SNAPSHOT_SCHEMA,
        "community": inputs["community"],
        "fingerprint": inputs["fingerprint"],
        "agents": agents,
        "cap": cap,
        "solver": {"function": "solver.clear", "engine": engine},
        "packages": package_versions(),
    }


def market_from_snapshot(snapshot: dict[str, Any]) -> solver.Market:
    """The market a snapshot describes, with the preferences it was solved with."""
    c = snapshot["community"]
    agents = tuple(_agent(a, a["q_used"] if a["q_used"] is not None else a["Q_used"]) for a in snapshot["agents"])
    return solver.Market(agents=agents, horizon=c["horizon"], price_cap=c["price_cap"])


def require_optimal(result: solver.ClearingResult) -> solver.ClearingResult:
    """Raise ``NumericalError`` unless the solver reported an optimal, finite result.

    Nothing non-optimal is ever stored as a price.
    """
    status = result.solver.status
    if status != "optimal":
        raise solver.NumericalError(f"the solver ended with status '{status}', not 'optimal'", status=status)
    if not np.all(np.isfinite(np.asarray(result.prices, dtype=float))):
        raise solver.NumericalError("the solver returned non-finite prices", status="non_finite")
    return result


def solve_snapshot(snapshot: dict[str, Any], *, time_limit: float | None = None) -> solver.ClearingResult:
    """Clear the market a snapshot describes, within ``time_limit`` seconds of wall time.

    Over the limit, or not optimal: ``solver.NumericalError`` with the status
    (``time_limit``, ``iteration_limit``, …); the solver enforces the limit itself.
    """
    engine = snapshot["solver"].get("engine")
    if engine is not None and engine not in solver.ENGINES:
        engine = None
    market = market_from_snapshot(snapshot)
    return require_optimal(solver.clear(market, engine=engine, time_limit=time_limit))


def replay(snapshot: dict[str, Any]) -> solver.ClearingResult:
    """Re-solve a run from its snapshot alone."""
    return solve_snapshot(snapshot)


# --- shaping ---------------------------------------------------------------------------


class JobCancelledError(Exception):
    """The worker is stopping; the job goes back to the queue."""


def compute_delta_max(
    inputs: dict[str, Any],
    method: str,
    *,
    steps: int,
    initial_upper: float,
    engine: str | None,
    should_stop: Callable[[], bool] | None = None,
    on_progress: Callable[[int, int, float, float, float, float], None] | None = None,
    time_limit: float | None = None,
) -> solver.ShapingResult:
    """δ_max of a community's inputs by ``method`` (Algorithm 1 uses the community's λ†).

    ``on_progress(k, K, b, d, L, λ̄*(L))`` is called after each bisection step.  The whole
    bisection must finish within ``time_limit`` seconds (the solver checks before every
    evaluation of λ̄*), else ``solver.NumericalError(status="time_limit")``.
    """
    market = market_from_inputs(inputs)
    if method != "bisection":
        return solver.delta_max(market, method=method)

    def progress(k: int, K: int, b: float, d: float, L: float, lam: float) -> None:
        if should_stop is not None and should_stop():
            raise JobCancelledError(f"stopped at bisection step {k}/{K}")
        if on_progress is not None:
            on_progress(k, K, b, d, L, lam)

    return solver.delta_max(
        market,
        method="bisection",
        steps=steps,
        initial_upper=initial_upper,
        engine=engine,
        progress=progress,
        time_limit=time_limit,
    )


# --- reading runs ----------------------------------------------------------------------


def run_read(run: ClearingRun, principal: Principal) -> RunRead:
    """A run as the caller may see it: an agent sees its own schedule only, the admin all."""
    out = RunRead(
        id=run.id,
        community_id=run.community_id,
        status=run.status,  # type: ignore[arg-type]
        created_at=run.created_at,
        started_at=run.started_at,
        finished_at=run.finished_at,
        snapshot_hash=run.snapshot_hash,
        failure=run.failure,
    )
    if run.status != "succeeded" or run.results is None:
        return out
    snap, res = run.snapshot, run.results
    c = snap["community"]
    start = datetime.fromisoformat(c["start"].replace("Z", "+00:00"))
    step = timedelta(minutes=c["interval_minutes"])
    out.prices = res["prices"]
    out.max_price = res["max_price"]
    out.argmax_t = res["argmax_t"]
    out.price_cap = res["price_cap"]
    out.within_cap = res["within_cap"]
    out.welfare = res["welfare"]
    out.equilibrium = res["equilibrium"]
    out.kkt = res["kkt"]
    out.solver = res["solver"]
    out.intervals = [
        IntervalPrice(t=t, start=start + t * step, price=p, demand_kwh=dm, supply_kwh=sp, binding=b)
        for t, (p, dm, sp, b) in enumerate(
            zip(res["prices"], res["demand"], res["supply"], res["binding"], strict=True)
        )
    ]
    schedules = []
    capped: list[CappedAgent] = []
    for a in snap["agents"]:
        if not can_see_agent(principal, a["id"]):
            continue
        r = res["agents"][a["name"]]
        schedules.append(
            AgentSchedule(
                agent_id=a["id"],
                name=a["name"],
                q_submitted=a["q_submitted"],
                q_used=a["q_norm_used"],
                capped=a["capped"],
                inputs=r["u"],
                states=r["x"],
                resource_use=r["h"],
                trades=r["e"],
                supply_kwh=r["supply"],
                utility=r["utility"],
                payoff=r["payoff"],
            )
        )
        if a["capped"]:
            capped.append(
                CappedAgent(agent_id=a["id"], name=a["name"], submitted=a["q_submitted"], used=a["q_norm_used"])
            )
    out.agents = schedules
    if snap["cap"] is not None:
        out.cap = CapApplied(
            delta_max=snap["cap"]["delta_max"],
            method=snap["cap"]["method"],
            recomputed=bool(snap["cap"].get("recomputed", False)),
            capped_agents=capped,
        )
    return out


def agent_fields(agent: Agent) -> dict[str, Any]:
    """An agent row as the solver's field names."""
    return {
        "name": agent.name,
        "A": agent.a_matrix,
        "B": agent.b_matrix,
        "H": agent.h_matrix,
        "R": agent.r_matrix,
        "x0": agent.x0,
        "q": agent.q,
        "Q": stored_Q(agent),
    }
