"""The PV forecast builder over HTTP: an hourly weather series (a clear June morning in Berlin)
into a quarter-hour community is built by pvlib, stored as the building's PV upload on the
community's grid (each hour's energy split in four, as any hourly upload), and its refusals
name the field; another building may not build one for it."""

from __future__ import annotations

import itertools
from typing import Any

import pytest

from .support import AppClient, assert_problem, create_community, paper_agent, register

pytest.importorskip("pvlib")

START = "2027-06-21T04:00:00+02:00"  # sunrise in Berlin is about 04:45 local time
SYSTEM = {"kwp": 4.0, "tilt_deg": 35.0, "azimuth_deg": 180.0, "latitude_deg": 52.52, "longitude_deg": 13.40}
#: a clear morning's global horizontal irradiance, W/m², hour by hour from 04:00
GHI = [0.0, 60.0, 210.0, 380.0, 540.0, 680.0, 790.0, 860.0]


def test_an_hourly_weather_series_becomes_the_buildings_quarter_hour_pv_forecast(client: AppClient) -> None:
    c = create_community(client, "berlin-pv", resolution="PT15M", start=START, timezone="Europe/Berlin")
    aid = register(client, c, paper_agent("b1"))
    url = f"/communities/{c.id}/agents/{aid}/forecast/pv"
    weather: dict[str, Any] = {"start": START, "resolution": "PT1H", "ghi_w_m2": GHI}
    body: dict[str, Any] = {"system": SYSTEM, "weather": weather}
    r = client.put(url, json=body, token=c.tokens["b1"])
    assert r.status_code == 200, r.text
    stored = r.json()
    quarters = stored["supply_kwh"]
    assert len(quarters) == 4 * len(GHI) and stored["resolution"] == "PT15M"
    hours = [sum(quarters[4 * k : 4 * k + 4]) for k in range(len(GHI))]
    assert hours[0] == 0.0 and all(b > a for a, b in itertools.pairwise(hours[1:]))  # the sun rises
    assert all(quarters[4 * k] == pytest.approx(hours[k] / 4) for k in range(len(GHI)))  # split evenly
    assert 0.5 * 4.0 < hours[-1] < 4.0  # near noon: most of the rating, never above it
    assert stored["converted_from"] == {"resolution": "PT1H", "values": len(GHI), "rule": "split"}
    assert client.get(f"/communities/{c.id}/agents/{aid}/forecast").json()["version"] == stored["version"]

    p = assert_problem(
        client.put(url, json=body | {"weather": weather | {"temp_air_c": [20.0]}}, token=c.tokens["b1"]),
        422,
        "validation",
    )
    assert "temp_air_c has 1 values" in p["detail"]
    p = assert_problem(
        client.put(url, json=body | {"weather": weather | {"ghi_w_m2": [2000.0] * 8}}, token=c.tokens["b1"]),
        422,
        "validation",
    )
    assert "ghi_w_m2[0]" in p["detail"]
    p = assert_problem(client.put(url, json=body | {"system": SYSTEM | {"kwp": 0}}), 422, "validation")
    assert "kwp" in str(p["errors"])
    other = register(client, c, paper_agent("b2"))
    assert other != aid
    assert_problem(client.put(url, json=body, token=c.tokens["b2"]), 403, "forbidden")
