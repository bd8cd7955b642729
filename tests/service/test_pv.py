"""The PV forecast builder (service.domain.pv) on the weather pvlib ships: a typical
meteorological year of Greensboro, NC (TMY3 723170). Properties a PV engineer checks: the
array's specific yield is the region's (PVWatts-class models give about 1400 kWh/kWp a year
there at latitude tilt), nothing at night, energy linear in the rating, a south face beats a
north one, and GHI alone (its parts by Erbs) stays close to the measured parts."""

from __future__ import annotations

import os
from datetime import timedelta
from functools import cache

import pytest

pvlib = pytest.importorskip("pvlib")

from microclear_client.models import PVSystem, WeatherSeries  # noqa: E402
from service.domain import pv  # noqa: E402


@cache
def _tmy() -> WeatherSeries:
    """The year as one hourly series; TMY3 stamps each hour at its end."""
    path = os.path.join(os.path.dirname(pvlib.__file__), "data", "723170TYA.CSV")
    data, _ = pvlib.iotools.read_tmy3(path, map_variables=True)
    start = data.index[0].to_pydatetime() - timedelta(hours=1)
    return WeatherSeries(
        start=start.isoformat(),
        resolution="PT1H",
        ghi_w_m2=[float(v) for v in data["ghi"]],
        dni_w_m2=[float(v) for v in data["dni"]],
        dhi_w_m2=[float(v) for v in data["dhi"]],
        temp_air_c=[float(v) for v in data["temp_air"]],
        wind_speed_m_s=[float(v) for v in data["wind_speed"]],
    )


def _system(**changes: float) -> PVSystem:
    base = {"kwp": 5.0, "tilt_deg": 36.0, "azimuth_deg": 180.0, "latitude_deg": 36.1, "longitude_deg": -79.95}
    return PVSystem.model_validate(base | {"altitude_m": 273.0} | changes)


def test_a_years_yield_is_the_regions_and_nothing_comes_at_night() -> None:
    weather = _tmy()
    energy = pv.energy_kwh(_system(), weather)
    assert len(energy) == len(weather.ghi_w_m2) == 8760
    specific = sum(energy) / 5.0
    assert 1250.0 <= specific <= 1600.0, specific  # kWh/kWp·year
    assert weather.dni_w_m2 is not None and weather.dhi_w_m2 is not None
    dark = zip(energy, weather.ghi_w_m2, weather.dni_w_m2, weather.dhi_w_m2, strict=True)
    night = [e for e, *light in dark if not any(light)]
    assert len(night) > 3000 and max(night) == 0.0
    assert max(energy) <= 5.0 * 1.1  # an hour's energy stays near the rating (irradiance ~1000 W/m²)


def test_energy_is_linear_in_the_rating_and_a_south_face_beats_a_north_one() -> None:
    weather = _tmy()
    one, two = pv.energy_kwh(_system(kwp=1.0), weather), pv.energy_kwh(_system(kwp=2.0), weather)
    assert all(b == pytest.approx(2.0 * a, abs=1e-12) for a, b in zip(one, two, strict=True))
    north = sum(pv.energy_kwh(_system(azimuth_deg=0.0), weather))
    assert north < 0.75 * sum(pv.energy_kwh(_system(), weather))
    flat = sum(pv.energy_kwh(_system(tilt_deg=0.0), weather))
    assert flat < sum(pv.energy_kwh(_system(), weather))  # at 36° N a latitude tilt gathers more than flat


def test_ghi_alone_is_split_by_erbs_and_stays_close_to_the_measured_parts() -> None:
    weather = _tmy()
    measured = sum(pv.energy_kwh(_system(), weather))
    alone = weather.model_copy(update={"dni_w_m2": None, "dhi_w_m2": None})
    assert sum(pv.energy_kwh(_system(), alone)) == pytest.approx(measured, rel=0.06)
