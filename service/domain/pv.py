"""A building's PV forecast built from its array and the weather (the optional extra ``microclear[pv]``).

For each interval of the weather series (its mean irradiance, at the interval's midpoint sun):

1. the sun's position at the site (pvlib's SPA);
2. if only GHI is given, its direct and diffuse parts by the Erbs decomposition;
3. the plane-of-array irradiance E_poa on the modules' tilt and azimuth (isotropic sky, ground
   albedo 0.2);
4. the cell temperature T_c from E_poa, the air temperature and the wind (Faiman);
5. PVWatts' DC power P_dc = kWp · E_poa / 1000 W/m² · (1 + γ (T_c − 25 °C)), then the system's
   losses: P = (1 − losses) · P_dc ≥ 0;
6. the energy P · Δt in kWh per interval, stored as the agent's PV upload
   (:func:`service.domain.uploads.put_forecast`, which converts another resolution to the
   community's as any upload).
"""

from __future__ import annotations

from datetime import timedelta

import numpy as np
from sqlalchemy.orm import Session

import service.timegrid as timegrid
from microclear_client.models import ForecastPut, ForecastRead, PVForecastBuild, PVSystem, WeatherSeries
from service.config import Settings
from service.domain import uploads
from service.domain.auth import Principal
from service.problems import ProblemError

#: the ground's reflectance seen by tilted modules (a common default: grass, concrete)
ALBEDO = 0.2
#: the air temperature and wind speed assumed where the weather gives none
DEFAULT_TEMP_AIR_C = 20.0
DEFAULT_WIND_M_S = 1.0


def available() -> bool:
    """Whether pvlib (``microclear[pv]``) is installed."""
    try:
        import pvlib  # noqa: F401  (an optional extra)
    except ImportError:
        return False
    return True


def energy_kwh(system: PVSystem, weather: WeatherSeries) -> list[float]:
    """The array's AC energy per interval of ``weather``, kWh (steps 1–6 of the module docstring)."""
    import pandas as pd
    import pvlib

    step = timegrid.parse_duration(weather.resolution, field="weather.resolution", at_most=timedelta(days=1))
    n = len(weather.ghi_w_m2)
    midpoints = pd.date_range(weather.start + step / 2, periods=n, freq=step)
    site = pvlib.location.Location(system.latitude_deg, system.longitude_deg, altitude=system.altitude_m)
    sun = site.get_solarposition(midpoints)
    ghi = np.asarray(weather.ghi_w_m2, dtype=float)
    if weather.dni_w_m2 is not None and weather.dhi_w_m2 is not None:
        dni, dhi = np.asarray(weather.dni_w_m2, dtype=float), np.asarray(weather.dhi_w_m2, dtype=float)
    else:
        doy = np.asarray(midpoints.day_of_year, dtype=float)  # a day-of-year array: no pandas calendar call
        parts = pvlib.irradiance.erbs(ghi, sun["zenith"].to_numpy(), doy)
        dni, dhi = np.asarray(parts["dni"], dtype=float), np.asarray(parts["dhi"], dtype=float)
    poa = pvlib.irradiance.get_total_irradiance(
        system.tilt_deg,
        system.azimuth_deg,
        sun["apparent_zenith"].to_numpy(),
        sun["azimuth"].to_numpy(),
        dni=dni,
        ghi=ghi,
        dhi=dhi,
        albedo=ALBEDO,
        model="isotropic",
    )
    e_poa = np.nan_to_num(np.asarray(poa["poa_global"], dtype=float), nan=0.0).clip(min=0.0)
    temp_air = np.full(n, DEFAULT_TEMP_AIR_C) if weather.temp_air_c is None else np.asarray(weather.temp_air_c)
    wind = np.full(n, DEFAULT_WIND_M_S) if weather.wind_speed_m_s is None else np.asarray(weather.wind_speed_m_s)
    cell = pvlib.temperature.faiman(e_poa, temp_air, wind)
    p_dc = pvlib.pvsystem.pvwatts_dc(e_poa, cell, pdc0=system.kwp * 1000.0, gamma_pdc=system.gamma_per_c)
    p_ac_kw = (1.0 - system.losses_fraction) * np.clip(np.asarray(p_dc, dtype=float), 0.0, None) / 1000.0
    return [float(v) for v in p_ac_kw * (step / timedelta(hours=1))]


def build_forecast(
    session: Session,
    p: Principal,
    community_id: int,
    agent_id: int,
    body: PVForecastBuild,
    *,
    limits: Settings | None = None,
) -> ForecastRead:
    """The agent's PV forecast built from ``body`` (:func:`energy_kwh`), stored as its upload; 501
    when pvlib is not installed."""
    if not available():
        raise ProblemError(
            501,
            "not-implemented",
            "the PV builder needs pvlib: install the optional extra `microclear[pv]` on the server",
        )
    values = energy_kwh(body.system, body.weather)
    upload = ForecastPut(start=body.weather.start, resolution=body.weather.resolution, values=values, unit="kWh")
    return uploads.put_forecast(session, p, community_id, agent_id, upload, limits=limits)


__all__ = ["ALBEDO", "available", "build_forecast", "energy_kwh"]
