"""Agents: the matrices or a building's physical description, their changes, tokens and keys."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import AliasChoices, BaseModel, ConfigDict, Field, model_validator

from microclear_client.models._common import (
    FiniteFloat,
    Matrix,
    Name,
    NonNegativeFloat,
    PositiveFloat,
    Vector,
    _Request,
)


class BuildingSpec(_Request):
    """A building's physical description (first-order TCL with rooftop PV, ``solver/microgrid.py``).

    x(t+1) = a x(t) + (1 − a)(θ_amb(t) − η R_th P(t)), a = exp(−Δt/(R_th C_th)), Δt the
    community's interval; the input is the cooling energy u = P·Δt (kWh), the reference is
    the setpoint.  The service derives A, B, H, R, x0, q and the tracking terms x_ref, offset.
    """

    thermal_resistance_c_per_kw: PositiveFloat = Field(description="R_th, °C/kW")
    thermal_capacitance_kwh_per_c: PositiveFloat = Field(description="C_th, kWh/°C")
    cop: PositiveFloat = Field(description="η, cooling efficiency (kW of heat removed per kW of electricity)")
    setpoint_c: FiniteFloat = Field(description="x̄, the indoor setpoint, °C")
    ambient_c: FiniteFloat | Vector = Field(
        description="θ_amb(t), the ambient temperature forecast, °C: one number, or one value per interval"
    )
    initial_c: FiniteFloat | None = Field(
        default=None, description="x(0), the indoor temperature now, °C (default: the setpoint)"
    )
    comfort_weight: PositiveFloat = Field(
        description="q, currency/°C² per interval: the preference the shaping cap bounds"
    )
    effort_weight: PositiveFloat = Field(description="R, currency/kWh²: the cost of deviating from the steady cooling")
    resource_weight: PositiveFloat | None = Field(
        default=None,
        description="H in h(u) = H u², 1/kWh; default Σ|ū(t)|/Σū(t)² with ū(t) = (θ_amb(t) − x̄)Δt/(η R_th) the "
        "energy that holds the setpoint over the ambient given, so that h adds up to the electricity drawn (kWh "
        "per interval) on that operating schedule",
    )
    supply_kwh: FiniteFloat | Vector | None = Field(
        default=None,
        validation_alias=AliasChoices("supply_kwh", "pv_excess_kwh"),
        description="a_i(t), PV energy left after the base load, kWh per interval (≥ 0) — the same name as a "
        "forecast's supply_kwh; when given it becomes the agent's first forecast version, otherwise PUT "
        "…/forecast before clearing. `pv_excess_kwh` is its old name, still accepted",
    )

    @model_validator(mode="before")
    @classmethod
    def _one_name_for_the_supply(cls, data: Any) -> Any:
        if isinstance(data, dict) and "supply_kwh" in data and "pv_excess_kwh" in data:
            raise ValueError("give supply_kwh only (pv_excess_kwh is its old name)")
        return data


Efficiency = Annotated[float, Field(strict=True, allow_inf_nan=False, gt=0, le=1)]


class BatterySpec(_Request):
    """A home battery (``solver.devices.battery_agent``, docs/devices.md): its state is the state of
    charge (kWh), its input the energy charged and discharged per interval (kWh), its electricity
    charge − discharge.  The service derives its matrices and, for each window, its bounds."""

    capacity_kwh: PositiveFloat = Field(description="usable capacity, kWh")
    max_charge_kw: NonNegativeFloat = Field(description="largest charging power, kW")
    max_discharge_kw: NonNegativeFloat = Field(description="largest discharging power, kW")
    initial_soc_kwh: NonNegativeFloat = Field(
        description="the state of charge now, kWh (a measured state, PUT …/state, replaces it for later windows)"
    )
    charge_efficiency: Efficiency = Field(default=0.95, description="η_c in (0, 1]")
    discharge_efficiency: Efficiency = Field(default=0.95, description="η_d in (0, 1]")
    soc_min_kwh: NonNegativeFloat = Field(default=0.0, description="the lowest state of charge allowed, kWh")
    soc_max_kwh: NonNegativeFloat | None = Field(default=None, description="the highest, kWh (default: the capacity)")
    cycle_cost_per_kwh: NonNegativeFloat = Field(
        default=0.0, description="wear per kWh through the battery (charged or discharged), currency/kWh"
    )


class HeatPumpSpec(_Request):
    """A building heated by a heat pump (``solver.devices.heat_pump_agent``, docs/devices.md): its state
    is the indoor temperature (°C), its input the heat delivered per interval (kWh), its electricity
    that heat over the COP, between 0 and the rated electric power.  The ambient temperature comes
    from its uploads (``PUT …/ambient``), as a building's does, and sets the COP of each interval:
    COP(t) = max(1, cop + cop_per_c · (θ_amb(t) − 7 °C)), ``cop`` being the rating at 7 °C outside."""

    thermal_resistance_c_per_kw: PositiveFloat = Field(description="R_th, °C/kW")
    thermal_capacitance_kwh_per_c: PositiveFloat = Field(description="C_th, kWh/°C")
    cop: PositiveFloat = Field(description="the COP at an ambient 7 °C (heat out per electricity in)")
    cop_per_c: FiniteFloat = Field(default=0.0, description="the COP's change per °C of ambient, 1/°C")
    rated_kw: PositiveFloat = Field(description="the largest electric power, kW")
    setpoint_c: FiniteFloat = Field(description="x̄, the indoor setpoint, °C")
    initial_c: FiniteFloat = Field(
        description="the indoor temperature now, °C (a measured state, PUT …/state, replaces it for later windows)"
    )
    comfort_weight: PositiveFloat = Field(description="q, currency/°C² per interval")
    effort_weight: PositiveFloat = Field(default=1e-3, description="w in −w (u − ū)², currency/kWh² of heat")
    comfort_band_c: list[FiniteFloat] | None = Field(
        default=None, min_length=2, max_length=2, description="[low, high]: hard bounds on the indoor temperature, °C"
    )


class EvSpec(_Request):
    """An EV and its charger (``solver.devices.ev_agent``, docs/devices.md): it charges only while
    plugged in, in the sessions its agent uploads (``PUT …/sessions``), each with its state of charge
    at arrival and a target it must hold when it leaves.  Its state is the state of charge (kWh), its
    input the energy charged (and, with ``max_discharge_kw`` > 0, discharged) per interval."""

    capacity_kwh: PositiveFloat = Field(description="usable battery capacity, kWh")
    max_charge_kw: PositiveFloat = Field(description="the charger's largest power, kW")
    charge_efficiency: Efficiency = Field(default=0.9, description="η_c in (0, 1]: energy stored per kWh drawn")
    max_discharge_kw: NonNegativeFloat = Field(
        default=0.0, description="the largest power back to the community while plugged in (V2G), kW; 0: none"
    )
    discharge_efficiency: Efficiency = Field(default=0.9, description="η_d in (0, 1]")
    soc_weight: PositiveFloat = Field(
        default=1e-4,
        description="q, currency/kWh² per interval: the weight of the state of charge around the target (Q = q·I, "
        "the preference the shaping cap bounds)",
    )
    effort_weight: PositiveFloat = Field(default=1e-3, description="w in −w u², currency/kWh²")


class BuildingUpdate(_Request):
    """A change of a building's physical description: any of its fields but its PV (a forecast).
    The service derives A, B, H, R, q and the tracking terms again; windows cleared after the change
    use them (a run keeps the snapshot it solved), and each changed field is kept in the agent's
    history."""

    thermal_resistance_c_per_kw: PositiveFloat | None = Field(default=None, description="R_th, °C/kW")
    thermal_capacitance_kwh_per_c: PositiveFloat | None = Field(default=None, description="C_th, kWh/°C")
    cop: PositiveFloat | None = Field(default=None, description="η, cooling efficiency")
    setpoint_c: FiniteFloat | None = Field(default=None, description="x̄, the indoor setpoint, °C")
    ambient_c: FiniteFloat | None = Field(
        default=None, description="θ_amb, one ambient temperature for every window, °C (a series: PUT …/ambient)"
    )
    comfort_weight: PositiveFloat | None = Field(default=None, description="q, currency/°C² per interval")
    effort_weight: PositiveFloat | None = Field(default=None, description="R, currency/kWh²")
    resource_weight: PositiveFloat | None = Field(default=None, description="H in h(u) = H u², 1/kWh")

    @model_validator(mode="after")
    def _something(self) -> BuildingUpdate:
        for name in self.model_fields_set:
            if getattr(self, name) is None:
                raise ValueError(f"building.{name} may not be null")
        if not self.model_fields_set:
            raise ValueError("nothing to update in building")
        return self


#: the descriptions an agent may register with instead of its matrices
DESCRIBED = ("building", "battery", "heat_pump", "ev")
#: how an agent registered: its matrices, or one of :data:`DESCRIBED`
AgentKind = Literal["matrices", "building", "battery", "heat_pump", "ev"]


class AgentCreate(_Request):
    """An agent, in one of two forms.

    Matrices: x(t+1) = A x(t) + B u(t), resource use uᵀHu, input cost uᵀRu, x(0) = ``x0`` and
    exactly one of q (Q = q·I) or Q.  Or a physical ``building`` description (and nothing
    else but ``name``): the service derives the matrices and the tracking terms.
    """

    name: Name = Field(description="unique within the community")
    A: Matrix | None = Field(default=None, description="d×d state matrix (rows)")
    B: Matrix | None = Field(default=None, description="d×m input matrix")
    H: Matrix | None = Field(
        default=None,
        description="m×m SPD resource matrix: h(u) = uᵀHu is the agent's energy use per interval, kWh (the unit of "
        "its supply a_i(t), which the market balances it against)",
    )
    R: Matrix | None = Field(default=None, description="m×m SPD input cost: uᵀRu, currency")
    x0: Vector | None = Field(default=None, description="x(0), d values")
    q: PositiveFloat | None = Field(default=None, description="Q = q·I, currency per state unit² (the capped value)")
    Q: Matrix | None = Field(default=None, description="d×d SPD preference matrix (instead of q)")
    building: BuildingSpec | None = Field(default=None, description="a physical description instead of the matrices")
    battery: BatterySpec | None = Field(
        default=None, description="a home battery instead of the matrices (docs/devices.md)"
    )
    heat_pump: HeatPumpSpec | None = Field(
        default=None, description="a building heated by a heat pump instead of the matrices (docs/devices.md)"
    )
    ev: EvSpec | None = Field(
        default=None, description="an EV and its charger instead of the matrices; its sessions: PUT …/sessions"
    )
    household: Name | None = Field(
        default=None,
        description="the household this agent belongs to (e.g. a building, its battery and its EV): agents with "
        "the same label are one member of the statements, their lines summed in `households`; null: a member by itself",
    )

    @model_validator(mode="after")
    def _one_form(self) -> AgentCreate:
        matrices = [k for k in ("A", "B", "H", "R", "x0", "q", "Q") if getattr(self, k) is not None]
        forms = [k for k in DESCRIBED if getattr(self, k) is not None]
        if len(forms) > 1:
            raise ValueError(f"give one of building, battery, heat_pump or ev, not {' and '.join(forms)}")
        for form in DESCRIBED:
            if getattr(self, form) is not None:
                if matrices:
                    raise ValueError(f"give either {form} or the matrices, not both (also got {', '.join(matrices)})")
                return self
        missing = [k for k in ("A", "B", "H", "R", "x0") if getattr(self, k) is None]
        if missing:
            raise ValueError(
                f"give the matrices A, B, H, R, x0 (missing {', '.join(missing)}) or a building, a battery, a "
                "heat_pump or an ev"
            )
        if (self.q is None) == (self.Q is None):
            raise ValueError("give exactly one of q (Q = q·I) or Q (a d×d matrix)")
        return self


class AgentUpdate(_Request):
    """Any subset of an agent's fields; ``q`` replaces ``Q`` and vice versa."""

    name: Name | None = None
    A: Matrix | None = Field(default=None, description="d×d state matrix")
    B: Matrix | None = Field(default=None, description="d×m input matrix")
    H: Matrix | None = Field(default=None, description="m×m SPD resource matrix: h(u) = uᵀHu, kWh per interval")
    R: Matrix | None = Field(default=None, description="m×m SPD input cost, currency")
    x0: Vector | None = Field(default=None, description="x(0)")
    q: PositiveFloat | None = Field(default=None, description="Q = q·I; above the community's cap it is refused")
    Q: Matrix | None = Field(default=None, description="d×d SPD preference matrix")
    building: BuildingUpdate | None = Field(
        default=None, description="a building agent: a change of its physical description (kept in its history)"
    )
    household: Name | None = Field(
        default=None, description="the household it settles in (any agent, devices included); null: none"
    )

    @model_validator(mode="after")
    def _no_nulls(self) -> AgentUpdate:
        for name in self.model_fields_set - {"household"}:
            if getattr(self, name) is None:
                raise ValueError(f"{name} may not be null")
        if self.q is not None and self.Q is not None:
            raise ValueError("give at most one of q or Q")
        if not self.model_fields_set:
            raise ValueError("nothing to update")
        return self


class AgentChangeRead(BaseModel):
    """One change of an agent's description (a building's physical parameters), oldest first."""

    model_config = ConfigDict(from_attributes=True)

    field: str = Field(description="what changed: building.<field> (e.g. building.cop), q, or name")
    old_value: Any = Field(description="its value before")
    new_value: Any = Field(description="its value after")
    changed_by: str
    changed_at: datetime = Field(description="UTC: windows frozen after it use the new value")


class AgentRead(BaseModel):
    """An agent as stored (matrices derived from its building description when it has one)."""

    id: int
    community_id: int
    name: str
    A: list[list[float]] = Field(description="d×d state matrix")
    B: list[list[float]] = Field(description="d×m input matrix")
    H: list[list[float]] = Field(
        description="m×m resource matrix: h(u) = uᵀHu, the energy use per interval, kWh (a building: calibrated so "
        "that h is the electricity drawn at its operating point)"
    )
    R: list[list[float]] = Field(description="m×m input cost, currency")
    x0: list[float] = Field(description="x(0)")
    q: float | None = Field(description="Q = q·I, or null when Q is a matrix")
    Q: list[list[float]] | None = Field(description="the preference matrix, or null when Q = q·I")
    q_norm: float = Field(description="‖Q‖₂, the quantity the shaping cap bounds")
    forecast_version: int | None = Field(description="the latest forecast's version (the one a clearing uses)")
    building: BuildingSpec | None = Field(
        default=None, description="the physical description the matrices were derived from (building agents)"
    )
    battery: BatterySpec | None = Field(
        default=None, description="the battery the matrices and each window's bounds are derived from"
    )
    heat_pump: HeatPumpSpec | None = Field(
        default=None, description="the heat pump the matrices and each window's bounds are derived from"
    )
    ev: EvSpec | None = Field(
        default=None, description="the EV each window's matrices and bounds are derived from, with its sessions"
    )
    household: str | None = Field(default=None, description="the household it settles in; null: a member by itself")
    created_at: datetime
    updated_at: datetime


class AgentCreated(AgentRead):
    """A new agent, with its bearer token (shown only in this answer)."""

    token: str = Field(description="shown once: the agent's bearer token")


class TokenIssued(BaseModel):
    """A new bearer token for an agent (the previous one no longer works)."""

    community_id: int
    agent_id: int
    token: str = Field(description="shown once: the agent's new bearer token (stored only as its SHA-256)")


class EnrollmentKeyIssued(BaseModel):
    """A new enrollment key for a community (the previous one no longer works)."""

    community_id: int
    enrollment_key: str = Field(description="shown once: the new key buildings register with")
