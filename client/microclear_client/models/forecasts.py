"""Uploaded series (PV forecasts, ambient temperatures, meters, grid tariffs) and measured states."""

from __future__ import annotations

from datetime import datetime
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from microclear_client.models._common import FiniteFloat, NonNegativeFloat, Resolution, Timestamp, Vector, _Request

EnergyUnit = Literal["kWh", "Wh", "kW", "W"]


class ForecastPut(_Request):
    """A new forecast of the agent's PV excess a_i(t): a time series, or (the short form) N values
    for the default window (from the next interval boundary after now).

    Series: ``{"start": "2026-10-25T00:00:00+02:00", "resolution": "PT15M", "values": [...],
    "unit": "kWh"}`` — ``start`` on the community's grid, ``resolution`` the community's or a
    multiple or divisor of it (``PT1H`` into a PT15M community: each kWh split in four, each kW
    held); energy per interval in kWh or Wh, or average power in kW or W.
    Uploads may overlap and extend each other: for each interval the latest one recorded wins.
    """

    supply_kwh: Vector | None = Field(
        default=None, description="the short form: N values, kWh per interval, for the default window"
    )
    start: Timestamp | None = Field(default=None, description="the first interval's start, ISO 8601 with offset")
    resolution: Resolution | None = Field(
        default=None,
        description="the series' interval: the community's (the default), or a multiple or a divisor of it, "
        "converted to it (energy split or summed, power and temperature held or averaged)",
    )
    values: Vector | None = Field(default=None, description="one value per interval, in unit")
    unit: EnergyUnit = Field(default="kWh", description="kWh or Wh per interval, or kW or W average power")

    @model_validator(mode="after")
    def _one_form(self) -> ForecastPut:
        if (self.supply_kwh is None) == (self.values is None):
            raise ValueError("give either values (with start) or supply_kwh (N values for the default window)")
        if self.values is not None and self.start is None:
            raise ValueError("a series needs its start (ISO 8601 with offset)")
        if self.supply_kwh is not None and (self.start is not None or self.unit != "kWh"):
            raise ValueError("supply_kwh is in kWh over the default window: use values with start and unit")
        return self


class AmbientPut(_Request):
    """A building's ambient-temperature forecast θ_amb(t) as a series (°C), like ``ForecastPut``."""

    start: Timestamp = Field(description="the first interval's start, ISO 8601 with offset")
    resolution: Resolution | None = Field(
        default=None,
        description="the series' interval: the community's (the default), or a multiple or a divisor of it, "
        "converted to it (energy split or summed, power and temperature held or averaged)",
    )
    values: Vector = Field(description="θ_amb(t), °C, one per interval")
    unit: Literal["°C", "degC"] = Field(default="°C", description="degrees Celsius")


class BaseLoadPut(_Request):
    """An agent's base load: the electricity it uses whatever the price (lighting, cooking, a
    fridge), energy per interval ≥ 0, as a series like ``ForecastPut``.  It is taken from the
    agent's PV in every window it covers, a_i(t) = PV_i(t) − base_i(t), so it enters the
    community's supply C(t) (docs/service.md).

    ``{"start": "2026-10-25T00:00:00+02:00", "resolution": "PT1H", "values": [...], "unit": "kWh"}``
    (or ``text/csv``).  Once an agent has uploaded a base load, every window needs one (else 422
    ``missing-forecast`` naming ``base_load_kwh``, or the community's missing-data policy); an agent
    that never uploaded one has none.  Uploads may overlap: for each interval the latest one wins.
    """

    start: Timestamp = Field(description="the first interval's start, ISO 8601 with offset")
    resolution: Resolution | None = Field(
        default=None,
        description="the series' interval: the community's (the default), or a multiple or a divisor of it, "
        "converted to it (energy split or summed, power held or averaged)",
    )
    values: Vector = Field(description="one value per interval, in unit, ≥ 0")
    unit: EnergyUnit = Field(default="kWh", description="kWh or Wh per interval, or kW or W average power")


class MeteredPut(_Request):
    """A building's metered net energy per interval, as a series like ``ForecastPut``: the energy it
    exported to the community (> 0, the sign of a trade e_i(t)) or drew from it (< 0).

    ``{"start": "2026-10-25T00:00:00+02:00", "resolution": "PT15M", "values": [...], "unit": "kWh"}``
    (or ``text/csv`` with a ``start,<unit>`` header); only intervals that have ended can be metered.
    Uploads may overlap and correct each other: for each interval the latest one recorded wins.
    """

    start: Timestamp = Field(description="the first interval's start, ISO 8601 with offset")
    resolution: Resolution | None = Field(
        default=None,
        description="the series' interval: the community's (the default), or a multiple or a divisor of it, "
        "converted to it (energy split or summed, power and temperature held or averaged)",
    )
    values: Vector = Field(description="one value per interval, in unit; > 0 exported to the community")
    unit: EnergyUnit = Field(default="kWh", description="kWh or Wh per interval, or kW or W average power")


class SeriesConversion(BaseModel):
    """How an upload at another resolution was put on the community's grid (the stored values are on it)."""

    resolution: str = Field(description="the upload's own interval, ISO 8601 duration")
    values: int = Field(description="how many values it had")
    rule: Literal["split", "hold", "sum", "average"] = Field(
        description="split: an energy per coarse interval shared equally; hold: a power or temperature kept over "
        "it; sum: fine energies added; average: fine powers or temperatures averaged"
    )


class SeriesRead(BaseModel):
    """One uploaded series (older uploads are kept): where it sits on the grid and when it was recorded."""

    agent_id: int
    version: int = Field(description="1, 2, …: every upload of the agent adds one")
    start: datetime = Field(description="start of its first interval, UTC")
    end: datetime = Field(description="end of its last interval, UTC")
    resolution: str = Field(description="ISO 8601 duration of one interval")
    unit: str = Field(description="the unit it was uploaded in")
    recorded_at: datetime = Field(description="when the service received it (its belief time)")
    converted_from: SeriesConversion | None = Field(
        default=None, description="an upload at another resolution: how it was put on the community's grid"
    )


class ForecastRead(SeriesRead):
    """One PV forecast upload."""

    supply_kwh: list[float] = Field(description="PV excess a_i(t), kWh per interval")


class AmbientRead(SeriesRead):
    """One ambient-temperature upload of a building."""

    ambient_c: list[float] = Field(description="θ_amb(t), °C per interval")


TariffQuantity = Literal["import_price", "export_price", "import_limit_kwh", "export_limit_kwh"]


class TariffPut(_Request):
    """A series of the community's grid connection, like ``ForecastPut``: ``import_price`` or
    ``export_price`` in ``<currency>/kWh`` or ``<currency>/MWh`` (the community's currency), or
    ``import_limit_kwh`` / ``export_limit_kwh`` in kWh or Wh per interval (or kW, W average power).
    Uploads overlap and extend each other: for each interval the latest one recorded wins, else the
    community's constant."""

    start: Timestamp = Field(description="the first interval's start, ISO 8601 with offset")
    resolution: Resolution | None = Field(default=None, description="the series' interval (the community's)")
    values: Vector = Field(description="one value per interval, in unit")
    unit: str = Field(
        min_length=1, max_length=10, description="EUR/kWh, EUR/MWh (prices, the community's currency); kWh, Wh, kW, W"
    )


class TariffRead(BaseModel):
    """One upload of a grid connection's series (older uploads are kept)."""

    community_id: int
    quantity: TariffQuantity
    version: int = Field(description="1, 2, …: every tariff upload of the community adds one")
    start: datetime = Field(description="start of its first interval, UTC")
    end: datetime = Field(description="end of its last interval, UTC")
    resolution: str = Field(description="ISO 8601 duration of one interval")
    unit: str = Field(description="the unit it was uploaded in")
    values: list[float] = Field(description="per interval: currency/kWh (prices) or kWh per interval (limits)")
    recorded_at: datetime = Field(description="when the service received it (its belief time)")


class BaseLoadRead(SeriesRead):
    """One base-load upload of an agent."""

    base_load_kwh: list[float] = Field(description="base load per interval, kWh (≥ 0), taken from its PV")


class MeteredRead(SeriesRead):
    """One upload of a building's metered net energy."""

    metered_kwh: list[float] = Field(
        description="net energy per interval, kWh; > 0 the building exported to the community (the sign of a trade)"
    )


class StatePut(_Request):
    """A measured state of the agent at a time: ``x`` (d values), or a building's ``indoor_c``."""

    at: Timestamp = Field(description="when it was measured, ISO 8601 with offset")
    x: Vector | None = Field(default=None, description="x_i, d values in the agent's state units")
    indoor_c: FiniteFloat | None = Field(default=None, description="a building's indoor temperature, °C")
    soc_kwh: NonNegativeFloat | None = Field(
        default=None, description="a battery's or a plugged-in EV's state of charge, kWh"
    )

    @model_validator(mode="after")
    def _one_form(self) -> StatePut:
        if sum(v is not None for v in (self.x, self.indoor_c, self.soc_kwh)) != 1:
            raise ValueError("give exactly one of x (d values), indoor_c (a building) or soc_kwh (a battery, an EV)")
        return self


#: the most sessions one upload may hold (a year of daily sessions)
MAX_SESSIONS = 400


class EvSessionPut(_Request):
    """One charging session: the EV is plugged in from ``arrival`` to ``departure`` and charges only
    in the community's intervals wholly inside it."""

    arrival: Timestamp = Field(description="when the car is plugged in, ISO 8601 with offset")
    departure: Timestamp = Field(description="when it leaves, ISO 8601 with offset (after the arrival)")
    soc_at_arrival_kwh: NonNegativeFloat = Field(
        description="its state of charge when plugged in, kWh (expected; a measured state, PUT …/state, replaces it)"
    )
    target_soc_kwh: NonNegativeFloat = Field(
        description="the state of charge it must have when it leaves, kWh: a hard bound, not a preference"
    )


class EvSessionsPut(_Request):
    """An EV's sessions over a span: every session known before that overlaps [from, to) is replaced
    by these (an empty list cancels them); the span defaults to the first arrival … the last departure."""

    model_config = ConfigDict(populate_by_name=True)

    start: Timestamp | None = Field(
        default=None, alias="from", description="start of the span replaced, ISO 8601 (default: the first arrival)"
    )
    end: Timestamp | None = Field(
        default=None, alias="to", description="its end, exclusive (default: the last departure)"
    )
    sessions: list[EvSessionPut] = Field(max_length=MAX_SESSIONS, description="the sessions, at most one at a time")


class EvSessionRead(BaseModel):
    """A charging session as stored."""

    model_config = ConfigDict(from_attributes=True)

    id: int
    agent_id: int
    arrival: datetime = Field(description="UTC")
    departure: datetime = Field(description="UTC")
    soc_at_arrival_kwh: float
    target_soc_kwh: float
    recorded_at: datetime = Field(description="when the service received it, UTC")


class EvSessionsRead(BaseModel):
    """An EV's sessions after an upload, or as known now: the sessions not yet over, by arrival."""

    agent_id: int
    sessions: list[EvSessionRead]
    replaced: int = Field(default=0, description="how many sessions known before this upload it replaced")


class StateRead(BaseModel):
    """A measured state: a clearing whose window starts at T uses the latest one at or before T."""

    model_config = ConfigDict(from_attributes=True)

    agent_id: int
    at: datetime = Field(description="when it was measured, UTC")
    x: list[float] = Field(description="x_i, d values (a building: indoor °C)")
    recorded_at: datetime = Field(description="when the service received it")


class PVSystem(_Request):
    """A building's PV array as the PV builder models it (pvlib, PVWatts): its DC rating, its plane
    and where it stands."""

    kwp: float = Field(gt=0, le=100_000, description="DC rating at standard test conditions, kWp")
    tilt_deg: float = Field(ge=0, le=90, description="the modules' tilt from horizontal, degrees")
    azimuth_deg: float = Field(ge=0, lt=360, description="where the modules face, degrees from north (180: south)")
    latitude_deg: float = Field(ge=-90, le=90, description="site latitude, degrees north")
    longitude_deg: float = Field(ge=-180, le=180, description="site longitude, degrees east")
    altitude_m: float = Field(default=0.0, ge=-500, le=9000, description="site altitude, m")
    losses_fraction: float = Field(
        default=0.14, ge=0, lt=1, description="system losses (soiling, wiring, inverter…), a fraction: PVWatts' 14 %"
    )
    gamma_per_c: float = Field(
        default=-0.004, ge=-0.02, le=0, description="the modules' power temperature coefficient, 1/°C"
    )


#: the physical range of each weather quantity (irradiance above the solar constant is an error)
WEATHER_RANGES = {
    "ghi_w_m2": (0.0, 1500.0),
    "dni_w_m2": (0.0, 1500.0),
    "dhi_w_m2": (0.0, 1500.0),
    "temp_air_c": (-90.0, 60.0),
    "wind_speed_m_s": (0.0, 100.0),
}


class WeatherSeries(_Request):
    """Measured or forecast weather at the site, one value per interval (the interval's mean):
    global horizontal irradiance, and optionally its direct and diffuse parts, air temperature and
    wind speed."""

    start: Timestamp = Field(description="the first interval's start, ISO 8601 with offset")
    resolution: Resolution = Field(description="the series' interval, e.g. PT1H (converted to the community's)")
    ghi_w_m2: Vector = Field(description="global horizontal irradiance, W/m²")
    dni_w_m2: Vector | None = Field(default=None, description="direct normal irradiance, W/m² (else Erbs)")
    dhi_w_m2: Vector | None = Field(default=None, description="diffuse horizontal irradiance, W/m² (else Erbs)")
    temp_air_c: Vector | None = Field(default=None, description="air temperature, °C (else 20 °C)")
    wind_speed_m_s: Vector | None = Field(default=None, description="wind speed, m/s (else 1 m/s)")

    @model_validator(mode="after")
    def _physical(self) -> WeatherSeries:
        n = len(self.ghi_w_m2)
        for name, (low, high) in WEATHER_RANGES.items():
            values = getattr(self, name)
            if values is None:
                continue
            if len(values) != n:
                raise ValueError(f"{name} has {len(values)} values, ghi_w_m2 {n}: one per interval each")
            for k, v in enumerate(values):
                if not low <= v <= high:
                    raise ValueError(f"{name}[{k}] = {v:g} is outside [{low:g}, {high:g}]")
        return self


class PVForecastBuild(_Request):
    """``PUT …/agents/{aid}/forecast/pv``: a PV forecast built from the array and the weather
    (pvlib: the sun's position, the plane-of-array irradiance, the cell temperature and PVWatts), stored
    as the agent's PV upload."""

    system: PVSystem
    weather: WeatherSeries
