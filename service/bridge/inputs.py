"""What a job solves, frozen at submission: the community, its agents and forecasts, the grid."""

from __future__ import annotations

import math
import pickle
from collections.abc import Callable
from typing import Any, Literal

import numpy as np
from pydantic import Field

import solver
from microclear_client.enums import ShapingMethod
from microclear_client.models.results import Frozen as _Frozen
from microclear_client.models.results import sha256_of
from service.bridge._common import Matrix, ProgressFn, q_norm
from service.bridge.errors import JobCancelledError, problem_from_solver_error
from service.problems import ProblemError
from service.recent import Recent


def battery_over(
    name: str,
    spec: dict[str, Any],
    *,
    horizon: int,
    interval_minutes: int,
    soc_kwh: float | None = None,
    supply: Any = 0.0,
) -> solver.Agent:
    """A battery agent over N = ``horizon`` intervals of ``interval_minutes`` (``solver.devices.battery_agent``),
    from x(0) = ``soc_kwh`` when given (a carried or measured state) else the spec's initial state of
    charge; a 422 names the field the solver refuses."""
    fields = {k: v for k, v in spec.items() if v is not None}
    if soc_kwh is not None:
        # a state carried or measured past the limits is clipped into them: the window starts there
        upper = float(fields.get("soc_max_kwh", fields["capacity_kwh"]))
        fields["initial_soc_kwh"] = min(max(float(soc_kwh), 0.0), upper)
    try:
        return solver.battery_agent(
            name, horizon=horizon, interval_minutes=float(interval_minutes), supply_kwh=supply, **fields
        )
    except solver.InvalidMarketError as exc:
        raise problem_from_solver_error(exc) from None


def ev_over(
    name: str,
    spec: dict[str, Any],
    *,
    sessions: list[dict[str, Any]],
    horizon: int,
    interval_minutes: int,
    soc_weight: float | None = None,
    supply: Any = 0.0,
) -> solver.Agent:
    """An EV over N = ``horizon`` intervals of ``interval_minutes`` with the window's charging
    ``sessions`` (``solver.devices.ev_agent``: one state of charge per session, in time order), each
    ``{"arrival", "departure", "soc_at_arrival_kwh", "target_soc_kwh", "id"}`` in the window's interval
    indices, its state of charge at arrival the carried or measured one for a session under way;
    ``soc_weight`` the solved q (a cap's); a 422 names the session and the field the solver refuses."""
    fields = {k: v for k, v in spec.items() if v is not None}
    if soc_weight is not None:
        fields["soc_weight"] = float(soc_weight)
    upper = float(fields["capacity_kwh"])
    blocks = [
        {
            "arrival": int(s["arrival"]),
            "departure": int(s["departure"]),
            # a state carried or measured past the battery's limits is clipped into them
            "soc_at_arrival_kwh": min(max(float(s["soc_at_arrival_kwh"]), 0.0), upper),
            "target_soc_kwh": float(s["target_soc_kwh"]),
            "label": f"sessions[id={s['id']}]",
        }
        for s in sessions
    ]
    try:
        return solver.ev_agent(
            name,
            horizon=horizon,
            interval_minutes=float(interval_minutes),
            sessions=blocks,
            supply_kwh=supply,
            **fields,
        )
    except solver.InvalidMarketError as exc:
        raise problem_from_solver_error(exc) from None


#: the ambient temperature at which a heat pump's ``cop`` is rated, °C (EN 14511's A7)
COP_RATED_AT_C = 7.0


def heat_pump_cop(spec: dict[str, Any], ambient_c: Any) -> Any:
    """COP(t) = max(1, cop + cop_per_c · (θ_amb(t) − 7 °C)) per interval of ``ambient_c``."""
    theta = np.asarray(ambient_c, dtype=float)
    return np.maximum(1.0, float(spec["cop"]) + float(spec.get("cop_per_c") or 0.0) * (theta - COP_RATED_AT_C))


def heat_pump_over(
    name: str,
    spec: dict[str, Any],
    *,
    horizon: int,
    interval_minutes: int,
    ambient_c: Any,
    indoor_c: float | None = None,
    comfort_weight: float | None = None,
    supply: Any = 0.0,
) -> solver.Agent:
    """A heat-pump building over N = ``horizon`` intervals of ``interval_minutes``
    (``solver.devices.heat_pump_agent``) with the window's ambient θ_amb(t) and the COP it sets
    (:func:`heat_pump_cop`), from x(0) = ``indoor_c`` when given (a carried or measured state) else the
    spec's; ``comfort_weight`` the solved q (a cap's); a 422 names the field the solver refuses."""
    fields = {k: v for k, v in spec.items() if v is not None and k not in ("cop", "cop_per_c")}
    if indoor_c is not None:
        fields["initial_c"] = float(indoor_c)
    if comfort_weight is not None:
        fields["comfort_weight"] = float(comfort_weight)
    try:
        return solver.heat_pump_agent(
            name,
            horizon=horizon,
            interval_minutes=float(interval_minutes),
            ambient_c=ambient_c,
            cop=heat_pump_cop(spec, ambient_c),
            supply_kwh=supply,
            **fields,
        )
    except solver.InvalidMarketError as exc:
        raise problem_from_solver_error(exc) from None


def heat_pump_tracking(spec: dict[str, Any], ambient_c: list[float], *, interval_minutes: int) -> Tracking:
    """A heat pump's tracking terms over the window, as its solver agent has them (:func:`heat_pump_over`):
    x̄ its setpoint and c(t) = (1 − a) θ_amb(t), which carry a measured state along the run's heat."""
    agent = heat_pump_over(
        "heat pump", spec, horizon=len(ambient_c), interval_minutes=interval_minutes, ambient_c=ambient_c
    )
    assert agent.x_ref is not None and agent.offset is not None
    return Tracking(x_ref=agent.x_ref.tolist(), offset=agent.offset.tolist())


class ForecastUsed(_Frozen):
    """The PV excess a job uses, a_i(t) in kWh per interval of its window, and where it came from:
    ``id``/``version``/``created_at`` of the newest upload that contributed, ``uploads`` all of them;
    with a base load, a_i(t) = PV_i(t) − base_i(t) and the base load is recorded beside it."""

    id: int
    version: int
    supply_kwh: list[float]
    created_at: str = Field(description="when the newest contributing upload was recorded, ISO 8601, UTC")
    uploads: list[int] = Field(default_factory=list, description="versions of every upload that contributed")
    filled: list[int] = Field(
        default_factory=list, description="intervals without data, filled with the last value before (hold_last)"
    )
    base_load_kwh: list[float] | None = Field(
        default=None,
        exclude_if=lambda v: v is None,  # snapshots without a base load keep their shape and hash
        description="the base load taken from the PV, kWh per interval (supply_kwh is PV minus it)",
    )
    base_load_uploads: list[int] | None = Field(
        default=None,
        exclude_if=lambda v: v is None,
        description="versions of every base-load upload that contributed",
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
    device: dict[str, Any] | None = Field(
        default=None,
        exclude_if=lambda v: v is None,  # snapshots without devices keep their shape and hash
        description='a device agent\'s description, e.g. {"battery": {...}} (docs/devices.md)',
    )
    tracking: Tracking | None = None
    x0_source: Literal["measurement", "measurement_predicted", "previous_run", "registration", "session"] = Field(
        default="registration",
        description="where x(0) came from: a measurement used as it is (taken at the window's start, or no firm "
        "schedule carries it there), a measurement carried to the window's start along the firm schedule, the state "
        "a run that began after the newest measurement predicted for it, the registration, or (an EV) its first "
        "session's state of charge at arrival (x0_from: the session's id)",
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

    def to_solver(
        self, preference: float | Matrix | None = None, *, interval_minutes: int, horizon: int
    ) -> solver.Agent:
        """The ``solver.Agent`` with ``preference`` (default: the submitted q or Q) over the window's N =
        ``horizon`` intervals of ``interval_minutes``; a device's bounds are derived for it here."""
        if preference is None:
            preference = self.q if self.q is not None else self.Q
        if self.device is not None and "heat_pump" in self.device:
            # the window's ambient is frozen beside the description (service.domain.inputs.freeze_inputs)
            return heat_pump_over(
                self.name,
                self.device["heat_pump"],
                horizon=horizon,
                interval_minutes=interval_minutes,
                ambient_c=self.device["ambient_c"],
                indoor_c=float(self.x0[0]),
                comfort_weight=float(preference) if isinstance(preference, (int, float)) else None,
                supply=0.0 if self.forecast is None else self.forecast.supply_kwh,
            )
        if self.device is not None and "ev" in self.device:
            # the window's sessions are frozen beside the description (service.domain.inputs.freeze_inputs)
            sessions = self.device["sessions"]  # x(0): each session's state of charge at arrival, or carried
            return ev_over(
                self.name,
                self.device["ev"],
                sessions=[{**s, "soc_at_arrival_kwh": x} for s, x in zip(sessions, self.x0, strict=False)],
                horizon=horizon,
                interval_minutes=interval_minutes,
                soc_weight=float(preference) if isinstance(preference, (int, float)) else None,
                supply=0.0 if self.forecast is None else self.forecast.supply_kwh,
            )
        if self.device is not None:
            spec = dict(self.device["battery"])
            if isinstance(preference, (int, float)):
                spec["soc_weight"] = float(preference)
            return battery_over(
                self.name,
                spec,
                horizon=horizon,
                interval_minutes=interval_minutes,
                soc_kwh=float(self.x0[0]),
                supply=0.0 if self.forecast is None else self.forecast.supply_kwh,
            )
        assert self.forecast is not None, "to_solver needs a forecast (JobInputs.require_solvable)"
        window: dict[str, Any] = {
            "x0": self.x0,
            "supply": self.forecast.supply_kwh,
            "x_ref": None if self.tracking is None else self.tracking.x_ref,
            "offset": None if self.tracking is None else self.tracking.offset,
        }
        # the same agent in an earlier window (its matrices as given, in this process): only the
        # window's data is validated again; else nested lists, as stored, which solver.Agent
        # validates and converts at its boundary
        key = None if preference is None else _agent_key(self.name, self.A, self.B, self.H, self.R, preference)
        built = None if key is None else _built_agents.get(key)
        if built is not None:
            return built.over_window(**window)
        given: dict[str, Any] = {"A": self.A, "B": self.B, "H": self.H, "R": self.R, "Q": preference, **window}
        agent = solver.Agent(name=self.name, **given)
        if key is not None:
            _built_agents.put(key, agent)
        return agent


#: the building agents built last in this process, by their name, matrices and preference: the
#: next window's agent is built from one (:meth:`solver.Agent.over_window`) without checking the
#: same matrices again (most of a large community's market build)
_built_agents: Recent[bytes, solver.Agent] = Recent(5_000)


def _agent_key(name: str, *matrices: float | Matrix) -> bytes:
    """What a building agent is built from besides its window's data, as a key: its pickle, which
    holds each number's type and exact bits (−0.0 is not 0.0, nor True 1.0) and each matrix's shape
    (equal keys decode to equal values)."""
    return pickle.dumps((name, matrices), protocol=5)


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
        default=None, description="the latest run of the prices λ̄ is the mean of (None: no run before the window)"
    )
    terminal_source: Literal["previous_run", "own_window"] | None = Field(
        default=None,
        exclude_if=lambda v: v is None,  # snapshots from before it keep their shape and hash
        description="where λ̄ comes from: the prices runs delivered over the day before the window, or the window's "
        "own mean price "
        "(solver.window_price: no run before the window; terminal_price is null until the solve process finds it); "
        "None: stage, or a snapshot from before this field (λ̄ from terminal_run_id, else 0)",
    )

    @property
    def solver_terminal_price(self) -> float | None:
        """``Market.terminal_price``: λ̄ for the cost-to-go terminal, None for the stage weight."""
        return (self.terminal_price or 0.0) if self.terminal == "cost_to_go" else None

    @property
    def own_window_price(self) -> bool:
        """λ̄ is the window's own mean price (:func:`solver.window_price`), whether found yet or not."""
        return self.terminal == "cost_to_go" and self.terminal_source == "own_window"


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
        # lists, as stored: solver.GridConnection validates and converts them at its boundary
        fields: dict[str, Any] = {
            "import_price": self.import_price,
            "export_price": self.export_price,
            "import_limit": _capacity(self.import_limit_kwh),
            "export_limit": _capacity(self.export_limit_kwh),
        }
        return solver.GridConnection(**fields)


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
        (A stage terminal adds nothing, so caps computed before the terminal was hashed stay valid.)
        A λ̄ that is the window's own mean price is hashed as that rule with the submitted preferences
        it depends on, so the fingerprint is the same before and after the solve process finds λ̄."""
        terminal: dict[str, Any] = {}
        if self.community.own_window_price:
            terminal = {
                "terminal": self.community.terminal,
                "terminal_price": "own_window",
                "preferences": [a.q if a.q is not None else a.Q for a in self.agents],
            }
        elif self.community.terminal != "stage":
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
        tracking = any(a.tracking is not None for a in self.agents) or self.has_devices  # the box is checked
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
            agents=tuple(
                a.to_solver(interval_minutes=self.community.interval_minutes, horizon=self.community.horizon)
                for a in self.agents
            ),
            horizon=self.community.horizon,
            price_threshold=self.community.price_threshold,
            grid=None if self.grid is None else self.grid.to_solver(),
            terminal_price=self.community.solver_terminal_price,
        )

    def with_window_price(self, *, engine: str | None, time_limit: float | None) -> JobInputs:
        """These inputs with λ̄ found when it is the window's own mean price and not found yet:
        :func:`solver.window_price` of the market with the submitted preferences (no cap: δ_max and
        the clearings under its cap then price the window's end alike); else these inputs.
        ``SolverError`` propagates."""
        c = self.community
        if not c.own_window_price or c.terminal_price is not None:
            return self
        found = solver.window_price(self.to_market(), engine=self.engine_for(engine), time_limit=time_limit)
        return self.model_copy(update={"community": c.model_copy(update={"terminal_price": found.price})})

    def require_solvable(self) -> None:
        """409 without agents; 422 with an agent lacking a forecast or for a market rule (e.g. C(t) ≤ 0)."""
        cid = self.community.id
        if not self.agents:
            raise ProblemError(409, "no-agents", f"community {cid} has no agents; register agents first")
        missing = [a for a in self.agents if a.forecast is None and a.device is None]  # a battery needs no PV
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
            engine=self.engine_for(engine),
            progress=progress,
            time_limit=time_limit,
            unreachable=unreachable,
            **options,
        )

    @property
    def has_devices(self) -> bool:
        """An agent of these inputs is a device (a battery, a heat pump): bounds the Newton engine does not take."""
        return any(a.device is not None for a in self.agents)

    def engine_for(self, configured: str | None) -> str | None:
        """The engine that clears these inputs: the ``configured`` one (``MICROCLEAR_SOLVER_ENGINE``), except
        that a market with devices is cleared by the interior engine where Newton's (which has no
        bounds) was configured or none was."""
        if self.has_devices and configured in (None, "newton"):
            return "interior"
        return configured
