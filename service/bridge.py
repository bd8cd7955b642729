"""The seam between the service and the solver: frozen, versioned values, never hand-spelled dicts.

Everything a job needs crosses this module as one of these models, and only here do
service values become ``solver`` objects (and solver errors become HTTP problems):

* :class:`JobInputs` — what both job kinds solve: the community's horizon N and threshold
  λ†, and each agent's A, B, H, R, x(0), submitted preference (q or Q) and forecast a_i(t).
  ``to_market()`` is the market with the submitted preferences; ``fingerprint()`` hashes
  what δ_max depends on (everything but the preferences).
* :class:`ShapingCap` — the shaping cap δ_max in force for a clearing.
* :class:`Snapshot` — the exact input of a clearing run: the inputs, the cap, the
  preference each agent is solved with (at most δ_max), the engine and package versions.
  A run stores one from submission on (queued, running, failed or succeeded alike), so
  ``GET /clearings/{id}/snapshot`` has one schema; ``to_market()`` / ``solve()`` replay it.
* :class:`ClearingOutcome` / :class:`ShapingOutcome` — what a job records, built from the
  solver's ``ClearingResult`` / ``ShapingResult`` by ``from_result``.

Names: ``price_threshold`` is λ† (currency/kWh); ``delta_max`` and ``shaping_cap`` are
about δ_max (the units of q); ``q_norm_*`` is always ‖Q_i‖₂ (= q for Q = q·I).

Prices: ``ClearingOutcome.prices[t]`` is λ*_t ≥ 0, the multiplier of Σ_i h_i(u_i(t)) ≤ C(t),
in currency per kWh (the solver's sign convention, unchanged).
"""

from __future__ import annotations

import functools
import hashlib
import json
import math
import platform
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timedelta
from importlib import metadata
from typing import Any, Final, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

import solver
from service.bulk import acyclic
from service.enums import ShapingMethod
from service.problems import ProblemError
from solver import ClearingResult as SolverClearingResult

#: the version of every stored model below; a change of shape is a new version and an
#: Alembic data migration of the stored rows (never a reader that guesses the shape)
SCHEMA_VERSION: Final = 3
PACKAGES = ("microclear", "numpy", "scipy", "cvxpy", "clarabel")

Matrix = list[list[float]]
#: on_progress(k, K, b_k, d_k, L_k, λ̄*(L_k)) after each bisection step
ProgressFn = Callable[[int, int, float, float, float, float], None]


class _Frozen(BaseModel):
    # as JSON text, ±∞ and NaN are written as json.dumps writes them (Infinity, NaN), not as null
    model_config = ConfigDict(frozen=True, extra="forbid", ser_json_inf_nan="constants")

    def canonical_json(self) -> str:
        return canonical_json(self.model_dump(mode="json"))

    def sha256(self) -> str:
        """SHA-256 of the canonical JSON (sorted keys, no spaces): what a stored hash checks."""
        return sha256_of(self.model_dump(mode="json"))


Unreachable = Literal["refuse", "exempt"]
UNREACHABLE = (
    "where λ† cannot be met even as q → 0 (a tariff above it, a binding feeder, the references' own use): refuse "
    "(422 threshold-unreachable, naming the cause), or exempt those intervals and cap the rest (λ† holds on them)"
)


def canonical_json(value: Any) -> str:
    return json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=False)


def sha256_of(value: Any) -> str:
    return hashlib.sha256(canonical_json(value).encode("utf-8")).hexdigest()


def q_norm(q: float | None, Q: Matrix | None) -> float:
    """‖Q‖₂ of a preference: q for Q = q·I, else the spectral norm of Q (what δ_max bounds)."""
    if q is not None:
        return float(q)
    return float(np.linalg.norm(np.asarray(Q, dtype=float), 2))


# --- errors ----------------------------------------------------------------------------


class JobCancelledError(Exception):
    """The worker is stopping (or lost the job's lease): the job goes back to the queue."""


def problem_from_solver_error(
    exc: solver.SolverError, *, context: str | None = None, window: tuple[str, int] | None = None
) -> ProblemError:
    """The HTTP problem for a solver error: invalid input 422, infeasible 409, numerical 503; a λ†
    no cap reaches 422 ``threshold-unreachable`` with the cause and the first interval (its start
    time too, given the ``window``'s start, ISO 8601, and interval minutes)."""
    detail = f"{context}: {exc}" if context else str(exc)
    if isinstance(exc, solver.ThresholdUnreachableError):
        over = [o.to_dict() for o in exc.over]
        if window is not None:
            start = datetime.fromisoformat(window[0].replace("Z", "+00:00"))
            for o in over:
                o["start"] = (start + o["t"] * timedelta(minutes=window[1])).isoformat().replace("+00:00", "Z")
        first = over[0] if over else {}
        return ProblemError(
            422,
            "threshold-unreachable",
            detail + '; to cap the other intervals, ask for δ_max with "unreachable": "exempt"',
            cause=first.get("cause"),
            interval=first.get("t"),
            interval_start=first.get("start"),
            intervals=over,
        )
    if isinstance(exc, solver.InvalidMarketError):
        return ProblemError(422, "invalid-market", detail, rule=exc.rule, field=exc.field, agent=exc.agent)
    if isinstance(exc, solver.InfeasibleError):
        return ProblemError(409, "infeasible", detail, solver_status=exc.status)
    if isinstance(exc, solver.NumericalError):
        return ProblemError(503, "solver-failure", detail, solver_status=exc.status)
    return ProblemError(422, "invalid-market", detail, rule="solver")


# --- budgets ---------------------------------------------------------------------------


def _size(n: float) -> str:
    for unit, scale in (("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if n >= scale:
            return f"{n / scale:.1f} {unit}"
    return f"{n:.0f} B"


@dataclass(frozen=True)
class Budget:
    """The most one job may cost by :func:`solver.estimate_cost` (``MICROCLEAR_MAX_JOB_MEMORY_BYTES``,
    ``MICROCLEAR_MAX_JOB_FLOPS``); None: no limit."""

    max_bytes: int | None = None
    max_flops: float | None = None

    def require(self, estimate: solver.CostEstimate, *, what: str) -> None:
        """422 ``limit-exceeded`` naming the estimate and the budget when ``estimate`` is over it."""
        e = estimate
        dims = f"{e.agents} agents, d ≤ {e.d}, m ≤ {e.m}, N = {e.horizon}" + (
            f", {e.solves} solves" if e.solves > 1 else ""
        )
        if self.max_bytes is not None and e.bytes > self.max_bytes:
            raise ProblemError(
                422,
                "limit-exceeded",
                f"{what} is estimated to need {_size(e.bytes)} of memory ({dims}), above the budget "
                f"max_job_memory_bytes = {self.max_bytes} ({_size(self.max_bytes)}, MICROCLEAR_MAX_JOB_MEMORY_BYTES)",
                limit="max_job_memory_bytes",
                value=e.bytes,
                max=self.max_bytes,
                estimate=e.to_dict(),
            )
        if self.max_flops is not None and e.flops > self.max_flops:
            raise ProblemError(
                422,
                "limit-exceeded",
                f"{what} is estimated to need {e.flops:.3g} floating-point operations ({dims}), above the budget "
                f"max_job_flops = {self.max_flops:.3g} (MICROCLEAR_MAX_JOB_FLOPS)",
                limit="max_job_flops",
                value=e.flops,
                max=self.max_flops,
                estimate=e.to_dict(),
            )


# --- inputs ----------------------------------------------------------------------------


class ForecastUsed(_Frozen):
    """The PV excess a job uses, a_i(t) in kWh per interval of its window, and where it came from:
    ``id``/``version``/``created_at`` of the newest upload that contributed, ``uploads`` all of them."""

    id: int
    version: int
    supply_kwh: list[float]
    created_at: str = Field(description="when the newest contributing upload was recorded, ISO 8601, UTC")
    uploads: list[int] = Field(default_factory=list, description="versions of every upload that contributed")
    filled: list[int] = Field(
        default_factory=list, description="intervals without data, filled with the last value before (hold_last)"
    )


class Tracking(_Frozen):
    """A building agent's tracking terms: x̄_i (setpoint) and c_i(t) (the ambient's drift)."""

    x_ref: list[float] = Field(description="x̄_i, the reference state (a building: the setpoint, °C)")
    offset: list[Any] = Field(description="c_i(t) in x(t+1) = A x + B u + c: a d-vector, or one per interval")


class Dynamics(_Frozen):
    """An agent's x(t+1) = A x(t) + B u(t) from x(0), resource use uᵀHu and input cost uᵀRu."""

    A: Matrix = Field(description="d×d state matrix (rows)")
    B: Matrix = Field(description="d×m input matrix")
    H: Matrix = Field(description="m×m resource matrix: h(u) = uᵀHu, kWh")
    R: Matrix = Field(description="m×m input cost: uᵀRu, currency")
    x0: list[float] = Field(description="x(0), d values")


class AgentInput(Dynamics):
    """One agent as submitted: dynamics, costs, x(0), preference (q or Q) and forecast."""

    id: int
    name: str
    q: float | None = Field(description="Q = q·I (currency per state unit²), or None when Q is a matrix")
    Q: Matrix | None = Field(description="d×d preference matrix, or None when Q = q·I")
    forecast: ForecastUsed | None = Field(description="the latest forecast version, None when there is none")
    building: dict[str, Any] | None = Field(default=None, description="the physical description, building agents")
    tracking: Tracking | None = None
    x0_source: Literal["measurement", "measurement_predicted", "previous_run", "registration"] = Field(
        default="registration",
        description="where x(0) came from: a measurement used as it is (taken at the window's start, or no firm "
        "schedule carries it there), a measurement carried to the window's start along the firm schedule, the state "
        "a run that began after the newest measurement predicted for it, or the registration",
    )
    x0_from: str | None = Field(
        default=None, description="the measurement's time (ISO 8601) or the previous run's id, per x0_source"
    )
    x0_carried_by: str | None = Field(
        default=None, description="measurement_predicted: the id of the run whose firm schedule carried it"
    )
    x0_age: str | None = Field(default=None, description="a measurement's age at the window's start, ISO 8601 duration")
    x0_stale: bool = Field(
        default=False, description="a measurement older than the community's max_state_age, used as it is"
    )
    x0_deviation: list[float] | None = Field(
        default=None,
        description="measurement_predicted: the measurement minus the firm schedule's state at the interval "
        "boundary at or before it",
    )

    @property
    def q_norm(self) -> float:
        """‖Q_i‖₂ as submitted."""
        return q_norm(self.q, self.Q)

    def to_solver(self, preference: float | Matrix | None = None) -> solver.Agent:
        """The ``solver.Agent`` with ``preference`` (default: the submitted q or Q)."""
        if preference is None:
            preference = self.q if self.q is not None else self.Q
        assert self.forecast is not None, "to_solver needs a forecast (JobInputs.require_solvable)"
        return solver.Agent(
            name=self.name,
            A=self.A,  # type: ignore[arg-type]
            B=self.B,  # type: ignore[arg-type]
            H=self.H,  # type: ignore[arg-type]
            R=self.R,  # type: ignore[arg-type]
            Q=preference,  # type: ignore[arg-type]
            x0=self.x0,  # type: ignore[arg-type]
            supply=self.forecast.supply_kwh,  # type: ignore[arg-type]
            x_ref=None if self.tracking is None else self.tracking.x_ref,  # type: ignore[arg-type]
            offset=None if self.tracking is None else self.tracking.offset,  # type: ignore[arg-type]
        )


class CommunityInput(_Frozen):
    """The community's grid and threshold when the job was submitted."""

    id: int
    name: str
    horizon: int = Field(description="N, the number of intervals of the window")
    price_threshold: float = Field(description="λ†, currency/kWh")
    interval_minutes: int
    start: str = Field(description="start of the window's interval 0, ISO 8601 UTC")
    currency: str = Field(default="EUR", description="ISO 4217 code")
    timezone: str = Field(default="UTC", description="IANA time zone")
    terminal: Literal["stage", "cost_to_go"] = Field(default="stage", description="the window's terminal cost")
    terminal_price: float | None = Field(
        default=None, description="λ̄ of the cost-to-go terminal, currency/kWh (None with the stage terminal)"
    )
    terminal_run_id: int | None = Field(
        default=None, description="the run whose mean firm price λ̄ is (None: no run before the window, λ̄ = 0)"
    )

    @property
    def solver_terminal_price(self) -> float | None:
        """``Market.terminal_price``: λ̄ for the cost-to-go terminal, None for the stage weight."""
        return (self.terminal_price or 0.0) if self.terminal == "cost_to_go" else None


def _capacity(limit: list[float | None] | None) -> list[float] | None:
    """A limit per interval for the solver: None (no limit anywhere) or kWh with ∞ where unlimited."""
    if limit is None or all(v is None for v in limit):
        return None
    return [math.inf if v is None else float(v) for v in limit]


class GridInput(_Frozen):
    """The community's grid connection over the window, one value per interval: import price π_t
    and export price ρ_t ≤ π_t (currency/kWh), and the import and export limits (kWh per
    interval; null: unlimited), from its constants and its uploaded series as recorded by ``as_of``."""

    import_price: list[float] = Field(description="π_t, currency/kWh: what importing g_t costs the community")
    export_price: list[float] = Field(description="ρ_t ≤ π_t, currency/kWh: what exporting y_t earns it")
    import_limit_kwh: list[float | None] = Field(description="G_t, kWh per interval; null: unlimited")
    export_limit_kwh: list[float | None] = Field(description="E_t, kWh per interval; null: unlimited")
    uploads: list[int] = Field(default_factory=list, description="ids of the tariff uploads that contributed")

    def values(self) -> dict[str, Any]:
        """The tariff and limits (what a clearing depends on), without where they came from."""
        return self.model_dump(exclude={"uploads"})

    def to_solver(self) -> solver.GridConnection:
        return solver.GridConnection(
            import_price=self.import_price,  # type: ignore[arg-type]
            export_price=self.export_price,  # type: ignore[arg-type]
            import_limit=_capacity(self.import_limit_kwh),  # type: ignore[arg-type]
            export_limit=_capacity(self.export_limit_kwh),  # type: ignore[arg-type]
        )


class JobInputs(_Frozen):
    """What a clearing or a δ_max job solves, frozen at submission."""

    community: CommunityInput
    agents: list[AgentInput]
    as_of: str | None = Field(
        default=None,
        description="the inputs as recorded at this time (ISO 8601 UTC): uploads and states after it are not used",
    )
    grid: GridInput | None = Field(description="the community's grid connection over the window, None without one")
    initial_prices: list[float] | None = Field(
        default=None,
        description="λ⁰ (currency/kWh), where the Newton engine starts: the latest earlier run's prices for the same "
        "intervals, "
        "its last one held beyond it (solver.aligned_prices); None: a cold start. It moves where the solve starts, "
        "not its answer (the certificate judges the prices)",
    )

    def fingerprint(self) -> str:
        """SHA-256 of what δ_max depends on: the window (its start and N), λ†, the grid
        connection's tariff and limits, the window's terminal cost (with cost_to_go, its λ̄), and
        each agent's A, B, H, R, x(0), tracking terms and forecast (not its preference: Algorithm 1
        sets every q_i = δ).  The window is part of it, so a cap computed for one window is never
        applied to another, nor one computed under another terminal cost: it is recomputed first.
        (A stage terminal adds nothing, so caps computed before the terminal was hashed stay valid.)"""
        terminal: dict[str, Any] = {}
        if self.community.terminal != "stage":
            terminal = {"terminal": self.community.terminal, "terminal_price": self.community.solver_terminal_price}
        return sha256_of(
            {
                **terminal,
                "start": self.community.start,
                "horizon": self.community.horizon,
                "price_threshold": self.community.price_threshold,
                "grid": None if self.grid is None else self.grid.values(),
                "agents": [
                    {
                        "id": a.id,
                        "A": a.A,
                        "B": a.B,
                        "H": a.H,
                        "R": a.R,
                        "x0": a.x0,
                        "supply_kwh": a.forecast.supply_kwh if a.forecast else None,
                        "tracking": a.tracking.model_dump() if a.tracking else None,
                    }
                    for a in self.agents
                ],
            }
        )

    def cost(self, solves: int = 1) -> solver.CostEstimate:
        """:func:`solver.estimate_cost` of ``solves`` clearings of these inputs, from their dimensions alone."""
        shapes = [(len(a.A), len(a.B[0]) if a.B else 0) for a in self.agents]
        return solver.estimate_cost(shapes, self.community.horizon, solves=solves)

    def planned_clearings(
        self, method: ShapingMethod, steps: int, *, scan: int | None = None, box: int | None = None
    ) -> int:
        """:func:`solver.planned_clearings` of a δ_max of these inputs by ``method`` with ``steps``
        (and, for the safe search, ``scan`` and ``box``; None: the solver's defaults)."""
        tracking = any(a.tracking is not None for a in self.agents)
        return solver.planned_clearings(
            str(method),
            len(self.agents),
            tracking=tracking,
            steps=steps,
            scan=solver.SCAN_POINTS if scan is None else scan,
            box=box,
        )

    def to_market(self) -> solver.Market:
        """The market with every agent's submitted preference (no cap applied)."""
        return solver.Market(
            agents=tuple(a.to_solver() for a in self.agents),
            horizon=self.community.horizon,
            price_threshold=self.community.price_threshold,
            grid=None if self.grid is None else self.grid.to_solver(),
            terminal_price=self.community.solver_terminal_price,
        )

    def require_solvable(self) -> None:
        """409 without agents; 422 with an agent lacking a forecast or for a market rule (e.g. C(t) ≤ 0)."""
        cid = self.community.id
        if not self.agents:
            raise ProblemError(409, "no-agents", f"community {cid} has no agents; register agents first")
        missing = [a for a in self.agents if a.forecast is None]
        if missing:
            names = ", ".join(f"'{a.name}' (id {a.id})" for a in missing)
            verb = "agent {} has" if len(missing) == 1 else "agents {} have"
            raise ProblemError(
                422,
                "missing-forecast",
                f"{verb.format(names)} no forecast; PUT /communities/{cid}/agents/{{id}}/forecast first",
                agents=[{"id": a.id, "name": a.name} for a in missing],
            )
        try:
            self.to_market()
        except solver.InvalidMarketError as exc:
            raise problem_from_solver_error(exc) from None

    def delta_max(
        self,
        method: ShapingMethod,
        *,
        steps: int,
        initial_upper: float,
        engine: str | None,
        should_stop: Callable[[], bool] | None = None,
        on_progress: ProgressFn | None = None,
        time_limit: float | None = None,
        scan: int | None = None,
        box: int | None = None,
        unreachable: str = "refuse",
    ) -> solver.ShapingResult:
        """δ_max of these inputs by ``method`` (the safe search, Algorithm 1 or its root finder
        against λ†, or the Theorem 2 / 3 bound).

        ``scan`` and ``box`` are the safe search's (None: the solver's defaults; ignored by the
        other methods, which the request's validation already refused them for).
        ``should_stop`` is asked before each bisection step (True: :class:`JobCancelledError`);
        the whole bisection must finish within ``time_limit`` seconds, else
        ``solver.NumericalError(status="time_limit")``.
        """
        market = self.to_market()
        if not method.searches:
            try:
                return solver.delta_max(market, method=str(method))
            except (OverflowError, FloatingPointError) as exc:  # the closed forms' Python floats
                raise solver.InvalidMarketError(
                    f"the {method} bound overflows double precision for these agents' matrices ({exc}); use bisection",
                    field="method",
                    rule="overflow",
                ) from None

        def progress(k: int, K: int, b: float, d: float, L: float, lam: float) -> None:
            if should_stop is not None and should_stop():
                raise JobCancelledError(f"stopped at bisection step {k}/{K}")
            if on_progress is not None:
                on_progress(k, K, b, d, L, lam)

        options: dict[str, Any] = {}
        if method is ShapingMethod.SAFE:
            options = {k: v for k, v in (("scan", scan), ("box", box)) if v is not None}
        return solver.delta_max(  # bisection, safe or regula-falsi: each reports every step to ``progress``
            market,
            method=str(method),
            steps=steps,
            initial_upper=initial_upper,
            engine=engine,
            progress=progress,
            time_limit=time_limit,
            unreachable=unreachable,
            **options,
        )


# --- the cap and the snapshot ----------------------------------------------------------


class ShapingCap(_Frozen):
    """The shaping cap δ_max in force: no agent is solved with ‖Q_i‖₂ above ``delta_max``
    (None: not needed — the grid's unlimited import at π_t ≤ λ† bounds every price)."""

    delta_max: float | None = Field(description="δ_max, the cap on ‖Q_i‖₂ (the units of q); None: not needed")
    method: ShapingMethod
    fingerprint: str = Field(description="JobInputs.fingerprint() of the inputs δ_max was computed from")
    recomputed: bool = Field(default=False, description="the worker recomputed it for this run (inputs changed)")
    unreachable: Unreachable = Field(default="refuse", description=UNREACHABLE)

    def is_stale_for(self, inputs: JobInputs) -> bool:
        return self.fingerprint != inputs.fingerprint()


class SolvedPreference(_Frozen):
    """The preference an agent is solved with: its own, or scaled down to the cap δ_max."""

    agent_id: int
    name: str
    q_norm_submitted: float = Field(description="‖Q_i‖₂ as submitted")
    q_norm_solved: float = Field(description="‖Q_i‖₂ solved with: min(submitted, δ_max)")
    capped_by_shaping: bool = Field(description="q_norm_submitted > δ_max")
    q: float | None = Field(description="Q = q·I solved with, or None for a matrix")
    Q: Matrix | None = Field(description="Q solved with (scaled to ‖Q‖₂ = δ_max when capped)")

    @classmethod
    def of(cls, agent: AgentInput, cap: ShapingCap | None) -> SolvedPreference:
        submitted = agent.q_norm
        q, Q, capped = agent.q, agent.Q, False
        if cap is not None and cap.delta_max is not None and not solver.check_cap(cap.delta_max, q=submitted).accepted:
            capped = True
            if q is not None:
                q = cap.delta_max
            else:
                scaled = np.asarray(Q, dtype=float) * (cap.delta_max / submitted)
                # rounding can leave ‖Q‖₂ an ulp or two above δ_max: step the scale down until it is not
                factor = 1.0
                for _ in range(64):
                    if q_norm(None, (scaled * factor).tolist()) <= cap.delta_max:
                        break
                    factor *= 1.0 - 2.0**-52
                Q = (scaled * factor).tolist()
        return cls(
            agent_id=agent.id,
            name=agent.name,
            q_norm_submitted=submitted,
            q_norm_solved=q_norm(q, Q),
            capped_by_shaping=capped,
            q=q,
            Q=Q if q is None else None,
        )


@functools.cache
def _installed_versions() -> tuple[tuple[str, str], ...]:
    # importlib.metadata scans sys.path on every call; the versions do not change while the process runs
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


class Snapshot(_Frozen):
    """The exact input of a clearing run: re-solving it alone reproduces the run's prices."""

    schema_version: Literal[3] = Field(default=SCHEMA_VERSION, description="the stored schema's version")
    inputs: JobInputs
    shaping_cap: ShapingCap | None = Field(description="the cap δ_max in force, None without one")
    preferences: list[SolvedPreference] = Field(description="per agent, in the order of inputs.agents")
    engine: str = Field(description="the solver engine (solver.ENGINES)")
    packages: dict[str, str]

    @classmethod
    def build(cls, inputs: JobInputs, cap: ShapingCap | None, *, engine: str | None) -> Snapshot:
        """``inputs`` with ``cap`` applied: an agent above δ_max is solved at it (q = δ_max,
        or Q scaled to ‖Q‖₂ = δ_max)."""
        return cls(
            inputs=inputs,
            shaping_cap=cap,
            preferences=[SolvedPreference.of(a, cap) for a in inputs.agents],
            engine=engine or solver.ENGINES[0],
            packages=package_versions(),
        )

    def same_clearing(self) -> str:
        """SHA-256 of what the clearing solves, without when it was asked (``inputs.as_of``): two
        requests with equal keys would clear to the same prices, so the second joins the first."""
        data = self.model_dump(mode="json")
        data["inputs"].pop("as_of", None)
        data["inputs"].pop("initial_prices", None)  # where the solve starts, not what it solves
        return sha256_of(data)

    def with_cap(self, cap: ShapingCap) -> Snapshot:
        """The same inputs under another cap (a recomputed δ_max)."""
        return Snapshot.build(self.inputs, cap, engine=self.engine)

    def to_market(self) -> solver.Market:
        """The market with the preferences solved with."""
        agents = tuple(
            a.to_solver(p.q if p.q is not None else p.Q)
            for a, p in zip(self.inputs.agents, self.preferences, strict=True)
        )
        grid = self.inputs.grid
        return solver.Market(
            agents=agents,
            horizon=self.inputs.community.horizon,
            price_threshold=self.inputs.community.price_threshold,
            grid=None if grid is None else grid.to_solver(),
            terminal_price=self.inputs.community.solver_terminal_price,
        )

    def solve(self, *, time_limit: float | None = None) -> solver.ClearingResult:
        """Clear the market this snapshot describes, within ``time_limit`` seconds of wall time.

        Over the limit, or not optimal: ``solver.NumericalError`` with the status
        (``time_limit``, ``iteration_limit``, …); nothing non-optimal becomes a price.
        """
        hint = self.inputs.initial_prices
        market = self.to_market()
        return require_optimal(solver.clear(market, engine=self.engine, time_limit=time_limit, initial_prices=hint))


def require_optimal(result: solver.ClearingResult) -> solver.ClearingResult:
    """``result`` if the solver reported an optimal, finite result; else ``NumericalError``."""
    status = result.solver.status
    if status != "optimal":
        raise solver.NumericalError(f"the solver ended with status '{status}', not 'optimal'", status=status)
    if not np.all(np.isfinite(np.asarray(result.prices, dtype=float))):
        raise solver.NumericalError("the solver returned non-finite prices", status="non_finite")
    return result


# --- outcomes --------------------------------------------------------------------------


class AgentResult(_Frozen):
    """One agent at the competitive equilibrium (solver.AgentOutcome)."""

    inputs: list[list[float]] = Field(description="u_i(t), one m-vector per interval")
    states: list[list[float]] = Field(description="x_i(t), t = 0 … N")
    resource_use: list[float] = Field(description="h_i(u_i(t)), kWh")
    trades: list[float] = Field(
        description="e_i(t), kWh per interval; > 0 the building sells to the community, < 0 it buys"
    )
    supply_kwh: list[float] = Field(description="a_i(t), kWh")
    utility: float = Field(description="f_i, currency")
    payoff: float = Field(description="f_i + Σ_t λ*_t e_i(t), currency")


class GridOutcome(_Frozen):
    """The community's exchange with the grid at the equilibrium (solver.GridExchange), per interval."""

    import_kwh: list[float] = Field(description="g_t ≥ 0, kWh imported from the grid")
    export_kwh: list[float] = Field(description="y_t ≥ 0, kWh exported to the grid")
    import_price: list[float] = Field(description="π_t, currency/kWh")
    export_price: list[float] = Field(description="ρ_t, currency/kWh")
    cost: list[float] = Field(description="π_t g_t − ρ_t y_t, currency; > 0 the community pays the grid")
    merchandising_surplus: list[float] = Field(
        description="g_t (λ*_t − π_t) + y_t (ρ_t − λ*_t), currency: what the members' payments leave the community "
        "after the grid (zero unless a limit binds)"
    )
    method: str = Field(description="how the solver handled the grid: price_bounds, extended_dual or reference")

    @classmethod
    def from_exchange(cls, g: solver.GridExchange) -> GridOutcome:
        return cls(
            import_kwh=g.import_energy.tolist(),
            export_kwh=g.export_energy.tolist(),
            import_price=g.import_price.tolist(),
            export_price=g.export_price.tolist(),
            cost=g.cost.tolist(),
            merchandising_surplus=g.merchandising_surplus.tolist(),
            method=g.method,
        )


class SolverReport(_Frozen):
    """How the numbers were obtained (solver.SolverInfo)."""

    model_config = ConfigDict(frozen=True, extra="allow")

    engine: str
    status: str
    iterations: int
    seconds: float


class CertificateVerdict(_Frozen):
    """solver.certify's verdict on a run's prices (solver.Certificate, without the per-interval arrays)."""

    certified: bool = Field(description="every per-interval residual ≤ tol: the prices are a competitive equilibrium")
    worst_interval: int | None = Field(description="the interval t of the largest residual")
    rule: str | None = Field(description="the rule of the largest residual: primal, complementarity, sign, price_bound")
    max_residual: float | None = Field(description="the largest residual, relative to its interval's own scale")
    tol: float = Field(description="the certificate's tolerance (solver.CERT_TOL)")

    @classmethod
    def from_certificate(cls, c: solver.Certificate) -> CertificateVerdict:
        return cls(
            certified=c.certified,
            worst_interval=c.worst_interval,
            rule=c.rule,
            max_residual=float(c.max_residual) if math.isfinite(c.max_residual) else None,
            tol=c.tol,
        )


def problem_uncertified(c: solver.Certificate) -> ProblemError:
    """The problem of a result whose certificate fails: 503 ``uncertified``, naming the interval and rule."""
    return ProblemError(
        503,
        "uncertified",
        f"the prices are not a certified competitive equilibrium: {c.summary()}",
        solver_status="uncertified",
        interval=c.worst_interval,
        rule=c.rule,
        max_residual=float(c.max_residual) if math.isfinite(c.max_residual) else None,
    )


class OverThresholdInterval(_Frozen):
    """An interval priced above λ† and why (:mod:`solver.affordability`)."""

    t: int = Field(description="interval index of the window")
    price: float = Field(description="λ*_t, currency/kWh")
    cause: Literal["tariff", "feeder_limit", "tracking", "supply", "terminal"] = Field(
        description="tariff: the grid's tariff sets the price (no cap lowers it while the community imports); "
        "feeder_limit: the import is at its limit and the price above the tariff; tracking: the agents' references "
        "alone use more than the supply; supply: the supply is short of the agents' demand (a smaller q lowers it)"
    )


class ClearingOutcome(_Frozen):
    """A succeeded clearing: prices λ*_t ≥ 0 (currency/kWh), schedules, residuals, solver report."""

    schema_version: Literal[3] = SCHEMA_VERSION
    prices: list[float]
    max_price: float
    argmax_t: int
    price_threshold: float | None
    within_threshold: bool | None
    demand_kwh: list[float]
    supply_kwh: list[float]
    binding: list[bool]
    welfare: float
    agents: list[AgentResult] = Field(description="in the order of Snapshot.preferences")
    equilibrium: dict[str, float]
    kkt: dict[str, float]
    solver: SolverReport
    grid: GridOutcome | None = Field(description="the exchange with the grid; None without a grid connection")
    certificate: CertificateVerdict | None = Field(
        default=None, description="solver.certify's verdict (absent in runs stored before it existed)"
    )
    over_threshold: list[OverThresholdInterval] | None = Field(
        default=None, description="every interval priced above λ†, with its cause (absent in runs stored before it)"
    )

    @classmethod
    def from_result(cls, result: SolverClearingResult) -> ClearingOutcome:
        """The solver's result as stored.  Each agent's arrays are the solver's own float64 arrays as
        lists, built without a second validation (megabytes for a large community)."""
        with acyclic():
            return cls._from_result(result)

    @classmethod
    def _from_result(cls, result: SolverClearingResult) -> ClearingOutcome:
        return cls(
            prices=result.prices.tolist(),
            max_price=result.max_price,
            argmax_t=result.argmax_t,
            price_threshold=result.price_threshold,
            within_threshold=result.within_threshold,
            demand_kwh=result.demand.tolist(),
            supply_kwh=result.supply.tolist(),
            binding=[bool(b) for b in result.binding],
            welfare=result.welfare,
            agents=[
                AgentResult.model_construct(
                    inputs=np.asarray(a.inputs, dtype=np.float64).tolist(),
                    states=np.asarray(a.states, dtype=np.float64).tolist(),
                    resource_use=np.asarray(a.resource_use, dtype=np.float64).tolist(),
                    trades=np.asarray(a.trades, dtype=np.float64).tolist(),
                    supply_kwh=np.asarray(a.supply, dtype=np.float64).tolist(),
                    utility=float(a.utility),
                    payoff=float(a.payoff),
                )
                for a in result.agents
            ],
            equilibrium=result.equilibrium.to_dict(),
            kkt=result.kkt.to_dict(),
            solver=SolverReport(**result.solver.to_dict()),
            grid=None if result.grid is None else GridOutcome.from_exchange(result.grid),
            certificate=CertificateVerdict.from_certificate(result.certificate),
            over_threshold=[
                OverThresholdInterval(t=o.t, price=o.price, cause=o.cause)  # type: ignore[arg-type]
                for o in result.over_threshold
            ],
        )


class BisectionOptions(_Frozen):
    """The settings the search (safe, Algorithm 1 or its root finder) ran with."""

    steps: int = Field(description="K, the bisection steps configured")
    initial_upper: float = Field(description="d_0, the first upper bracket on δ (q units)")
    engine: str | None = Field(description="the solver engine of each λ̄* evaluation (None: the default)")
    scan: int | None = Field(
        default=None, description="safe: the scan points asked for (None: the solver's default, 24)"
    )
    box: int | None = Field(
        default=None,
        description="safe: the random box points asked for (None: the solver's default, 8 with tracking agents "
        "and 0 without)",
    )
    unreachable: Unreachable = Field(default="refuse", description=UNREACHABLE)


class VerifiedPoints(_Frozen):
    """Where δ_max was checked against λ† (solver.VerifiedOn), counted from what the search did."""

    scan_points: int = Field(
        description="corner points q = δ·1 of the safe search's scan, δ ≤ δ_max, with λ̄*(δ) ≤ λ† (0 without a scan)"
    )
    box_points: int = Field(
        description="points q = δ·u of the box (0, δ]ⁿ, δ ≤ δ_max, with max_t λ*_t ≤ λ† (0: the box not checked)"
    )
    box_steps: int = Field(description="halvings of [0, δ] by which the box check lowered δ_max (0: none)")
    bracket: list[float] | None = Field(
        description="[b, d] with λ̄*(b) ≤ λ† < λ̄*(d), both evaluated (q units); None for a closed form or the "
        "grid's verdict"
    )


class ShapingVerification(_Frozen):
    """How a δ_max was verified against λ† (solver.Verification), and what it assumes."""

    verified: bool = Field(
        description="λ̄* ≤ λ† was checked at points below δ_max placed to find a crossing (the safe search's scan "
        "and box), not only at the bracket's lower end"
    )
    assumes_monotone: bool = Field(
        description="the cap holds only if λ̄*(δ) is non-decreasing (bisection, regula-falsi: a crossing below "
        "the bracket is assumed absent); false for safe"
    )
    basis: Literal["search", "theorem", "grid"] = Field(
        description="search: λ̄* evaluated by clearing; theorem: a closed-form sufficient bound, not evaluated; "
        "grid: unlimited import at π_t ≤ λ† bounds every price, nothing to evaluate"
    )
    verified_on: VerifiedPoints
    statement: str = Field(description="all of it in one line")


class ShapingOutcome(_Frozen):
    """A computed δ_max (solver.ShapingResult) and the options it was computed with."""

    model_config = ConfigDict(frozen=True, extra="allow")

    schema_version: Literal[3] = Field(default=SCHEMA_VERSION, description="the stored schema's version")
    delta_max: float | None = Field(description="δ_max, the cap on ‖Q_i‖₂ (q units); None when not needed")
    needed: bool = Field(
        description="False when no cap is needed: the grid's unlimited import at π_t ≤ λ† bounds every price "
        "(the reason says so)"
    )
    method: ShapingMethod
    price_threshold: float = Field(description="λ†, currency/kWh")
    seconds: float = Field(description="wall time of the computation, s")
    unbounded: bool = Field(
        default=False,
        description="the closed-form bound (theorem2 / theorem3) is ∞: its condition holds for every δ, so no "
        "finite cap is implied by the theorem; then delta_max is None and needed False (never an infinite cap)",
    )
    reason: str | None = Field(default=None, description="why no cap is needed (needed False)")
    lambda_bar: float | None = Field(default=None, description="λ̄*(δ_max), bisection")
    bracket: list[float] | None = Field(default=None, description="the final [b_k, d_k], bisection")
    initial_upper: float | None = Field(default=None, description="d_0, the first upper bracket (q units)")
    steps: int | None = Field(default=None, description="bisection steps taken")
    trace: list[dict[str, float]] | None = Field(default=None, description="(L_k, λ̄*(L_k)), bisection")
    options: BisectionOptions | None = Field(default=None, description="the bisection's settings")
    window_start: str | None = Field(
        default=None, description="the window δ_max was computed for: its first interval, ISO 8601 UTC"
    )
    window_intervals: int | None = Field(default=None, description="the window's number of intervals N")
    verification: ShapingVerification | None = Field(
        default=None,
        description="how δ_max was verified against λ† and what it assumes (null in results stored before it existed)",
    )
    exempt: list[dict[str, Any]] | None = Field(
        default=None,
        description="unreachable exempt: the intervals above λ† even as q → 0 that δ_max leaves out of its promise, "
        "each {t, price, cause}; λ† holds on the others",
    )

    @classmethod
    def from_result(
        cls, result: solver.ShapingResult, options: BisectionOptions | None, inputs: JobInputs | None = None
    ) -> ShapingOutcome:
        window: dict[str, Any] = {}
        if inputs is not None:
            window = {"window_start": inputs.community.start, "window_intervals": inputs.community.horizon}
        searched = ShapingMethod(result.method).searches
        return cls(**result.to_dict(), options=options if searched else None, **window)


# --- agents: checks with the solver's own rules ----------------------------------------


def validate_agent(fields: dict[str, Any], *, horizon: int) -> float:
    """Check an agent's matrices with the solver's rules (shape, symmetry, definiteness); ‖Q‖₂.

    ``fields`` has ``name, A, B, H, R, x0`` and one of ``q`` / ``Q``; a 422 names the field.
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


class DerivedBuilding(Dynamics):
    """A building's matrices, comfort weight q and tracking terms, from ``solver.building_from_dict``."""

    q: float = Field(description="the comfort weight, Q = q·I (currency/°C²)")
    tracking: Tracking


def derive_building(name: str, spec: dict[str, Any], *, horizon: int, interval_minutes: int) -> DerivedBuilding:
    """A building's A, B, H, R, x(0), q and tracking terms (the first-order TCL of
    ``solver/microgrid.py``) over the community's N intervals of ``interval_minutes``.

    ``spec`` holds the ``BuildingSpec`` fields; ``supply_kwh`` is checked for its length
    and sign only (the matrices do not depend on it: it becomes a forecast).
    """
    description = {k: v for k, v in spec.items() if v is not None} | {"interval_minutes": interval_minutes}
    try:
        agent = solver.building_from_dict(name, description, horizon=horizon)
    except solver.InvalidMarketError as exc:
        raise problem_from_solver_error(exc) from None
    assert agent.x_ref is not None and agent.offset is not None and agent.q is not None
    return DerivedBuilding(
        A=agent.A.tolist(),
        B=agent.B.tolist(),
        H=agent.H.tolist(),
        R=agent.R.tolist(),
        x0=agent.x0.tolist(),
        q=float(agent.q),
        tracking=Tracking(x_ref=agent.x_ref.tolist(), offset=agent.offset.tolist()),
    )


# --- job payloads ----------------------------------------------------------------------


class ClearPayload(_Frozen):
    """A clearing job: its run holds the :class:`Snapshot` it solves."""

    schema_version: Literal[3] = SCHEMA_VERSION
    clearing_run_id: int


class DeltaMaxPayload(_Frozen):
    """A δ_max job: the inputs frozen at submission and how to compute the cap."""

    schema_version: Literal[3] = SCHEMA_VERSION
    inputs: JobInputs
    method: ShapingMethod
    apply: bool = Field(description="make the result the community's shaping cap")
    steps: int | None = Field(description="bisection steps (None: the configured default)")
    scan: int | None = Field(default=None, description="safe: scan points (None: the solver's default)")
    box: int | None = Field(default=None, description="safe: random box points (None: the solver's default)")
    unreachable: Unreachable = Field(default="refuse", description=UNREACHABLE)


__all__ = [
    "SCHEMA_VERSION",
    "AgentInput",
    "AgentResult",
    "BisectionOptions",
    "Budget",
    "ClearPayload",
    "ClearingOutcome",
    "CommunityInput",
    "DeltaMaxPayload",
    "DerivedBuilding",
    "Dynamics",
    "ForecastUsed",
    "GridInput",
    "GridOutcome",
    "JobCancelledError",
    "JobInputs",
    "OverThresholdInterval",
    "ShapingCap",
    "ShapingOutcome",
    "ShapingVerification",
    "Snapshot",
    "SolvedPreference",
    "SolverReport",
    "Tracking",
    "VerifiedPoints",
    "canonical_json",
    "derive_building",
    "package_versions",
    "problem_from_solver_error",
    "q_norm",
    "require_optimal",
    "sha256_of",
    "validate_agent",
]
