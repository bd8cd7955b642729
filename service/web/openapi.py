"""The OpenAPI document: an example on every schema, and errors as RFC 9457 problems.

FastAPI builds the document from the routes and the pydantic schemas (their docstrings
and field descriptions carry the units); :func:`install` then

* adds ``examples`` to every component schema from :data:`EXAMPLES` (one place, taken
  from the paper's community: N = 6, λ† = 20 currency/kWh, q = 0.024);
* adds the ``Problem`` schema and documents every 4xx/5xx answer as
  ``application/problem+json`` with it, replacing FastAPI's ``HTTPValidationError``
  (the service never answers with that shape); authenticated routes list 401 and 403.

``tests/api/test_openapi_docs.py`` validates every example against its schema.
"""

from __future__ import annotations

import copy
from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from pydantic import BaseModel

from microclear_client.enums import ShapingMethod
from microclear_client.models import AmbientPut, BaseLoadPut, ForecastPut, MeteredPut, TariffPut
from service import bridge
from service.problems import MEDIA_TYPE, PROBLEM_BASE, TYPES
from service.store.db import head_revision

T0 = "2025-06-01T00:00:00Z"
CREATED = "2025-06-01T08:15:02Z"
WINDOW = {
    "start": T0,
    "end": "2025-06-01T06:00:00Z",
    "interval_count": 6,
    "resolution": "PT1H",
    "delivery_end": "2025-06-01T06:00:00Z",
    "delivery_intervals": 6,
    "lookahead": "PT0S",
}
PRICES = [9.6408, 18.4011, 12.1172, 19.9874, 5.4817, 2.6755]
BATTERY = {
    "capacity_kwh": 10.0,
    "max_charge_kw": 3.0,
    "max_discharge_kw": 3.0,
    "initial_soc_kwh": 5.0,
    "charge_efficiency": 0.95,
    "discharge_efficiency": 0.95,
    "soc_min_kwh": 1.0,
    "soc_max_kwh": None,
    "cycle_cost_per_kwh": 0.01,
}
HEAT_PUMP = {
    "thermal_resistance_c_per_kw": 4.0,
    "thermal_capacitance_kwh_per_c": 12.0,
    "cop": 3.5,
    "cop_per_c": 0.08,
    "rated_kw": 3.0,
    "setpoint_c": 21.0,
    "initial_c": 20.0,
    "comfort_weight": 0.05,
    "effort_weight": 0.001,
    "comfort_band_c": [19.0, 23.0],
}
EV = {
    "capacity_kwh": 60.0,
    "max_charge_kw": 7.4,
    "charge_efficiency": 0.9,
    "max_discharge_kw": 0.0,
    "discharge_efficiency": 0.9,
    "soc_weight": 0.0001,
    "effort_weight": 0.001,
}
EV_SESSION = {
    "arrival": "2025-06-01T18:00:00+02:00",
    "departure": "2025-06-02T07:00:00+02:00",
    "soc_at_arrival_kwh": 24.0,
    "target_soc_kwh": 45.0,
}
EV_SESSION_READ = {
    "id": 3,
    "agent_id": 9,
    "arrival": "2025-06-01T16:00:00Z",
    "departure": "2025-06-02T05:00:00Z",
    "soc_at_arrival_kwh": 24.0,
    "target_soc_kwh": 45.0,
    "recorded_at": CREATED,
}
BUILDING = {
    "thermal_resistance_c_per_kw": 3.274,
    "thermal_capacitance_kwh_per_c": 14.396,
    "cop": 3.796,
    "setpoint_c": 23.0,
    "ambient_c": [25.8, 24.8, 24.2, 24.0, 27.0, 31.6],
    "initial_c": 26.2,
    "comfort_weight": 0.0952,
    "effort_weight": 0.0488,
    "resource_weight": 1.0,
    "supply_kwh": [0.0, 0.0, 1.02, 2.6, 3.5, 1.88],
}
MATRIX_AGENT = {
    "name": "b1",
    "A": [[0.4, -0.1, 0.2], [0.2, 0.3, 0.1], [0.3, -0.1, -0.2]],
    "B": [[4, 5], [2, 1], [3, 5]],
    "H": [[2, 3], [3, 6]],
    "R": [[0.3, 0], [0, 0.3]],
    "x0": [25, 35, 75],
    "q": 0.024,
}
FINGERPRINT = "9f2c4e7a1b3d5f60718293a4b5c6d7e8f9a0b1c2d3e4f5a6b7c8d9e0f1a2b3c4"
CAP = {
    "delta_max": 0.0240151,
    "needed": True,
    "reason": None,
    "method": "bisection",
    "computed_at": CREATED,
    "stale": False,
    "window_start": T0,
    "fingerprint": FINGERPRINT,
}
OADR_PRICE = {"objectType": "EVENT_PAYLOAD_DESCRIPTOR", "payloadType": "PRICE", "units": "KWH", "currency": "EUR"}
GRID = {"import_price": 0.3, "export_price": 0.05, "import_limit_kwh": None, "export_limit_kwh": 20.0}
COMMUNITY = {
    "id": 1,
    "name": "Elm Street",
    "horizon": 6,
    "price_threshold": 20.0,
    "interval_minutes": 60,
    "resolution": "PT1H",
    "start": T0,
    "timezone": "Europe/Berlin",
    "currency": "EUR",
    "missing_data": "refuse",
    "max_state_age": "PT6H",
    "lookahead": "PT0S",
    "settle_after": "PT48H",
    "archived_at": None,
    "terminal": "stage",
    "feeder_alert_share": 0.5,
    "max_state_deviation": None,
    "surplus": "keep",
    "imbalance_price": None,
    "grid": GRID,
    "created_at": CREATED,
    "agent_count": 3,
    "shaping_cap": CAP,
}
AGENT = {
    **{k: v for k, v in MATRIX_AGENT.items() if k != "q"},
    "A": [[0.4, -0.1, 0.2], [0.2, 0.3, 0.1], [0.3, -0.1, -0.2]],
    "B": [[4.0, 5.0], [2.0, 1.0], [3.0, 5.0]],
    "H": [[2.0, 3.0], [3.0, 6.0]],
    "R": [[0.3, 0.0], [0.0, 0.3]],
    "x0": [25.0, 35.0, 75.0],
    "id": 4,
    "community_id": 1,
    "q": 0.024,
    "Q": None,
    "q_norm": 0.024,
    "forecast_version": 1,
    "building": None,
    "created_at": CREATED,
    "updated_at": CREATED,
}
SERIES = {
    "agent_id": 4,
    "version": 1,
    "start": T0,
    "end": "2025-06-01T06:00:00Z",
    "resolution": "PT1H",
    "unit": "kWh",
    "recorded_at": CREATED,
}
FORECAST = {**SERIES, "supply_kwh": [1.2, 0.7, 0.334, 0.2, 0.334, 0.7]}
INTERVAL = {
    "t": 3,
    "start": "2025-06-01T03:00:00Z",
    "end": "2025-06-01T04:00:00Z",
    "price": 19.9874,
    "demand_kwh": 0.4,
    "supply_kwh": 0.4,
    "binding": True,
    "advisory": False,
    "import_kwh": 0.0,
    "export_kwh": 0.0,
    "import_price": 0.3,
    "export_price": 0.05,
    "grid_cost": "0.00",
    "community_balance": "0.00",
    "merchandising_surplus": 0.0,
}
SCHEDULE = {
    "agent_id": 4,
    "name": "b1",
    "q_norm_submitted": 0.024,
    "q_norm_solved": 0.024,
    "capped_by_shaping": False,
    "x0_source": "measurement_predicted",
    "x0_from": "2025-05-31T18:00:00Z",
    "x0_carried_by": "41",
    "x0_age": "PT6H",
    "x0_stale": False,
    "x0_deviation": [0.4, -0.2, 0.1],
    "inputs": [[-1.29, 0.94]] * 6,
    "states": [[25.0, 35.0, 75.0]] * 7,
    "resource_use": [1.2, 0.55, 0.27, 0.13, 0.27, 0.55],
    "trades": [0.0, 0.15, 0.064, 0.07, 0.064, 0.15],
    "supply_kwh": [1.2, 0.7, 0.334, 0.2, 0.334, 0.7],
    "utility": -171.3,
    "payoff": -164.9,
    "payments": ["0.00", "2.76", "0.78", "1.40", "0.35", "0.40"],
    "payment_total": "5.69",
}
RUN_GRID = {
    "import_kwh": 1.8,
    "export_kwh": 0.4,
    "cost": "0.52",
    "merchandising_surplus": 0.0,
    "method": "price_bounds",
}
SETTLEMENT = {"currency": "EUR", "members_total": "-0.52", "grid": RUN_GRID, "community_balance": "0.00"}
CAPPED = {"agent_id": 5, "name": "b2", "q_norm_submitted": 0.05, "q_norm_solved": 0.0240151}
CAP_APPLIED = {
    "delta_max": 0.0240151,
    "needed": True,
    "method": "bisection",
    "recomputed": False,
    "computed_for": {"start": T0, "end": "2025-06-01T06:00:00Z", "interval_count": 6, "resolution": "PT1H"},
    "fingerprint": FINGERPRINT,
    "capped_agents": [CAPPED],
}
RUN = {
    "id": 7,
    "community_id": 1,
    "status": "succeeded",
    "created_at": CREATED,
    "started_at": CREATED,
    "finished_at": "2025-06-01T08:15:03Z",
    "snapshot_hash": "9f2c4e0b7a1d6c3e5f8a9b0c1d2e3f4a5b6c7d8e9f0a1b2c3d4e5f6a7b8c9d0e",
    "window": WINDOW,
    "terminal": {"kind": "stage", "price": None, "from_run": None},
    "prices": PRICES,
    "max_price": 19.9874,
    "argmax_t": 3,
    "price_threshold": 20.0,
    "within_threshold": True,
    "intervals": [INTERVAL],
    "agents": [SCHEDULE],
    "shaping_cap": CAP_APPLIED,
    "settlement": SETTLEMENT,
    "welfare": -512.4,
    "equilibrium": {"best_response_gap": 2.1e-7, "balance_residual": 1.0e-9},
    "kkt": {"stationarity": 3.0e-9, "complementarity": 1.0e-10},
    "certificate": {"certified": True, "worst_interval": 3, "rule": "primal", "max_residual": 4.2e-11, "tol": 1e-5},
    "solver": {"engine": "newton", "status": "optimal", "iterations": 9, "seconds": 0.004},
    "failure": None,
}
PROGRESS = {
    "phase": "bisection",
    "step": 12,
    "steps": 30,
    "bracket": [0.0239258, 0.0241699],
    "delta": 0.0239258,
    "lambda_bar": 19.94,
    "price_threshold": 20.0,
    "updated_at": CREATED,
}
JOB = {
    "id": 12,
    "kind": "delta_max",
    "status": "running",
    "community_id": 1,
    "created_at": CREATED,
    "started_at": CREATED,
    "finished_at": None,
    "result": None,
    "error": None,
    "progress": PROGRESS,
}
PROBLEM = {
    "type": PROBLEM_BASE + "shaping-cap-exceeded",
    "title": TYPES["shaping-cap-exceeded"],
    "status": 422,
    "detail": "q = 0.03 exceeds the shaping cap δ_max = 0.0240151; submit a value ≤ 0.0240151",
    "field": "q",
    "value": 0.03,
    "delta_max": 0.0240151,
    "method": "bisection",
}

# --- the solver seam's models, built with the models themselves ------------------------

FORECAST_USED = {"id": 9, "version": 1, "supply_kwh": FORECAST["supply_kwh"], "created_at": CREATED, "uploads": [1]}
_INPUT_AGENT = bridge.AgentInput(
    id=4,
    **{k: v for k, v in AGENT.items() if k in ("name", "A", "B", "H", "R", "x0", "q", "Q")},
    forecast=bridge.ForecastUsed.model_validate(FORECAST_USED),
)
_GRID_INPUT = bridge.GridInput(
    import_price=[0.3] * 6,
    export_price=[0.05] * 6,
    import_limit_kwh=[None] * 6,
    export_limit_kwh=[20.0] * 6,
    uploads=[3],
)
_INPUTS = bridge.JobInputs(
    community=bridge.CommunityInput(
        id=1, name="Elm Street", horizon=6, price_threshold=20.0, interval_minutes=60, start=T0
    ),
    agents=[_INPUT_AGENT],
    grid=_GRID_INPUT,
)
_CAP = bridge.ShapingCap(delta_max=0.0240151, method=ShapingMethod.BISECTION, fingerprint="3b1f…", recomputed=False)
_SNAPSHOT = bridge.Snapshot(
    inputs=_INPUTS,
    shaping_cap=_CAP,
    preferences=[bridge.SolvedPreference.of(_INPUT_AGENT, _CAP)],
    engine="newton",
    packages={"python": "3.11.7", "microclear": "0.2.0", "numpy": "2.2.1"},
)
_OPTIONS = bridge.BisectionOptions(steps=30, initial_upper=1.0, engine=None)
_VERIFIED_ON = bridge.VerifiedPoints(scan_points=0, box_points=0, box_steps=0, bracket=[0.0240151, 0.0240152])
_VERIFICATION = bridge.ShapingVerification(
    verified=False,
    assumes_monotone=True,
    basis="search",
    verified_on=_VERIFIED_ON,
    statement="assumes λ̄*(δ) non-decreasing (Algorithm 1); verified only at the bracket's lower end b = 0.0240151 "
    "(λ̄* = 19.9999 ≤ λ† = 20) and above λ† at d = 0.0240152; not checked for a crossing below b",
)
_SHAPING = bridge.ShapingOutcome(
    delta_max=0.0240151,
    needed=True,
    method=ShapingMethod.BISECTION,
    price_threshold=20.0,
    seconds=0.41,
    lambda_bar=19.9999,
    bracket=[0.0240151, 0.0240152],
    initial_upper=1.0,
    steps=30,
    trace=[{"L": 0.5, "lambda": 411.2}, {"L": 0.25, "lambda": 205.9}],
    options=_OPTIONS,
    window_start=T0,
    window_intervals=6,
    verification=_VERIFICATION,
)


def _dump(model: BaseModel) -> Any:
    return model.model_dump(mode="json")


STATEMENT_ROW = {
    "start": T0,
    "end": "2025-06-01T01:00:00Z",
    "agent_id": 4,
    "name": "b1",
    "price": 18.4011,
    "trade_kwh": 0.15,
    "payment": "2.76",
    "run_id": 7,
}

IMBALANCE_ROW = {
    "start": T0,
    "end": "2025-06-01T01:00:00Z",
    "agent_id": 4,
    "name": "b1",
    "metered_kwh": 0.12,
    "trade_kwh": 0.15,
    "deviation_kwh": -0.03,
    "side": "shortfall",
    "basis": "price",
    "price": 18.4011,
    "amount": "-0.55",
    "run_id": 7,
}
TOTAL = {
    "agent_id": 4,
    "name": "b1",
    "trade_kwh": 0.15,
    "payment": "2.76",
    "imbalance_kwh": -0.03,
    "imbalance": "-0.55",
    "total": "2.21",
    "household": "Lindenstr. 4",
}

HOUSEHOLD = {
    "household": "Lindenstr. 4",
    "agent_ids": [4, 5],
    "trade_kwh": 0.35,
    "payment": "5.02",
    "imbalance_kwh": -0.03,
    "imbalance": "-0.55",
    "returned": "0",
    "total": "4.47",
}

BUILDING_MONEY = {
    "agent_id": 4,
    "name": "b1",
    "trade_kwh": 0.498,
    "payment": "5.69",
    "imbalance": None,
    "total": "5.69",
    "household": "Lindenstr. 4",
}
GRID_MONEY = {"import_kwh": 1.8, "export_kwh": 0.4, "cost": "0.52"}
MONEY_RUN = {
    "start": T0,
    "end": "2025-06-01T06:00:00Z",
    "run_id": 7,
    "unsettled_intervals": 0,
    "buildings": [BUILDING_MONEY],
    "grid": GRID_MONEY,
    "community_balance": "0.00",
}
DASHBOARD_MONEY = {
    "currency": "EUR",
    "last_run": MONEY_RUN,
    "today": {
        **MONEY_RUN,
        "end": "2025-06-01T22:00:00Z",
        "start": "2025-05-31T22:00:00Z",
        "run_id": None,
        "unsettled_intervals": 18,
        "buildings": [{**BUILDING_MONEY, "imbalance": "-0.55", "total": "5.14"}],
        "community_balance": "-5.14",
    },
}

GRID_ROW = {
    "start": T0,
    "end": "2025-06-01T01:00:00Z",
    "import_kwh": 0.0,
    "export_kwh": 0.15,
    "import_price": 0.3,
    "export_price": 0.05,
    "import_cost": "0.00",
    "export_revenue": "0.01",
    "cost": "-0.01",
    "run_id": 7,
}
COMMUNITY_SIDE = {"payments": "2.76", "imbalance": "-0.55", "grid_cost": "-0.01", "balance": "-2.20"}

#: component schema name → one example (it must validate against the schema)
#: a subscription's callback for new and changed PRICE events (docs/openadr.md)
_EVENT_CALLBACK = {
    "objects": ["EVENT"],
    "operations": ["POST", "PUT"],
    "callbackUrl": "https://ems.example.org/openadr/notifications",
    "bearerToken": "a-token-the-callback-checks",
}

#: one quarter-hour of a building's usage, as an OpenADR 3 report carries it
_REPORT_INTERVAL = {"id": 0, "payloads": [{"type": "USAGE", "values": [0.42]}]}
_REPORT_RESOURCE = {
    "resourceName": "main-meter",
    "intervalPeriod": {"start": "2026-12-25T08:00:00Z", "duration": "PT15M"},
    "intervals": [_REPORT_INTERVAL, {"id": 1, "payloads": [{"type": "USAGE", "values": [-0.1]}]}],
}
_REPORT_WRITE = {
    "programID": "1",
    "eventID": "7",
    "clientName": "b1-ems",
    "payloadDescriptors": [{"payloadType": "USAGE", "units": "KWH"}],
    "resources": [_REPORT_RESOURCE],
}

#: a 4 kWp south-facing array in Berlin (the PV builder)
_PV_SYSTEM = {"kwp": 4.0, "tilt_deg": 35.0, "azimuth_deg": 180.0, "latitude_deg": 52.52, "longitude_deg": 13.40}
_PV_WEATHER = {"start": "2027-06-21T10:00:00+02:00", "resolution": "PT1H", "ghi_w_m2": [540.0, 680.0, 790.0]}

CURVE: dict[str, Any] = {
    "community_id": 1,
    "currency": "EUR",
    "timezone": "Europe/Berlin",
    "resolution": "PT1H",
    "start": T0,
    "end": "2025-06-01T02:00:00Z",
    "intervals": [
        {
            "start": T0,
            "end": "2025-06-01T01:00:00Z",
            "price": 9.6408,
            "run_id": 7,
            "price_threshold": 20.0,
            "import_price": 15.0,
            "export_price": 2.0,
        },
        {
            "start": "2025-06-01T01:00:00Z",
            "end": "2025-06-01T02:00:00Z",
            "price": None,
            "run_id": None,
            "price_threshold": None,
            "import_price": None,
            "export_price": None,
        },
    ],
}
ALERT = {
    "id": 7,
    "community_id": 1,
    "kind": "price_above_threshold",
    "at": "2025-06-01T18:00:00Z",
    "detail": "run 41: 3 intervals above λ† = 0.35 from 2025-06-01T18:00:00Z (highest 0.39): the grid's tariff "
    "sets the price (no cap lowers it while the community imports)",
    "data": {
        "cause": "tariff",
        "price_threshold": 0.35,
        "intervals": [{"t": 18, "start": "2025-06-01T18:00:00Z", "price": 0.39}],
        "already_reported": 0,
    },
    "run_id": 41,
    "created_at": "2025-05-31T12:00:03Z",
    "acknowledged_at": None,
    "acknowledged_by": None,
}
HISTORY_DAY = {
    "day": "2025-06-01",
    "start": "2025-05-31T22:00:00Z",
    "end": "2025-06-01T22:00:00Z",
    "intervals": 24,
    "unsettled_intervals": 0,
    "final_intervals": 24,
    "community": COMMUNITY_SIDE,
    "own": None,
}
HISTORY_MARK = {
    "start": "2025-06-01T18:00:00Z",
    "end": "2025-06-01T19:00:00Z",
    "alert_id": 7,
    "kind": "price_above_threshold",
    "cause": "tariff",
}


EXAMPLES: dict[str, Any] = {
    "CommunityCreate": {
        "name": "Elm Street",
        "horizon": 6,
        "price_threshold": 20.0,
        "interval_minutes": 60,
        "start": "2025-06-01T00:00:00+02:00",
        "resolution": "PT1H",
        "timezone": "Europe/Berlin",
        "currency": "EUR",
    },
    "CommunityUpdate": {"price_threshold": 18.0, "horizon": 24},
    "CommunityChangeRead": {
        "field": "price_threshold",
        "old_value": 20.0,
        "new_value": 18.0,
        "changed_by": "admin",
        "changed_at": CREATED,
    },
    "AgentChangeRead": {
        "field": "building.cop",
        "old_value": 3.5,
        "new_value": 4.5,
        "changed_by": "agent 4",
        "changed_at": CREATED,
    },
    "BuildingUpdate": {"cop": 4.5, "setpoint_c": 24.5},
    "AmbientPut": {"start": "2025-06-01T02:00:00+02:00", "resolution": "PT1H", "values": [25.8, 24.8], "unit": "°C"},
    "AmbientRead": {**SERIES, "unit": "°C", "end": "2025-06-01T02:00:00Z", "ambient_c": [25.8, 24.8]},
    "MeteredPut": {"start": "2025-06-01T02:00:00+02:00", "resolution": "PT1H", "values": [150, -420], "unit": "Wh"},
    "MeteredRead": {**SERIES, "end": "2025-06-01T02:00:00Z", "unit": "Wh", "metered_kwh": [0.15, -0.42]},
    "BaseLoadPut": {"start": "2025-06-01T00:00:00+02:00", "resolution": "PT1H", "values": [0.4, 0.3], "unit": "kWh"},
    "BaseLoadRead": {
        **SERIES,
        "end": "2025-06-01T00:00:00Z",
        "unit": "kWh",
        "base_load_kwh": [0.1, 0.1, 0.1, 0.1, 0.075, 0.075, 0.075, 0.075],
        "converted_from": {"resolution": "PT1H", "values": 2, "rule": "split"},
    },
    "StatePut": {"at": "2025-06-01T02:00:00+02:00", "x": [25.0, 35.0, 75.0]},
    "StateRead": {"agent_id": 4, "at": T0, "x": [25.0, 35.0, 75.0], "recorded_at": CREATED},
    "CurvePoint": CURVE["intervals"][0],
    "PriceCurveRead": CURVE,
    "OpenADRIntervalPeriod": {"start": T0, "duration": "PT1H"},
    "OpenADRValuesMap": {"type": "PRICE", "values": [9.6408]},
    "OpenADRInterval": {
        "id": 0,
        "intervalPeriod": {"start": T0, "duration": "PT1H"},
        "payloads": [{"type": "PRICE", "values": [9.6408]}],
    },
    "OpenADRPayloadDescriptor": OADR_PRICE,
    "OpenADRProgram": {
        "id": "1",
        "createdDateTime": CREATED,
        "modificationDateTime": CREATED,
        "objectType": "PROGRAM",
        "programName": "Elm Street",
        "programLongName": "Elm Street: competitive-equilibrium prices λ*_t, EUR/kWh (microclear)",
        "programType": "PRICING_TARIFF",
        "intervalPeriod": {"start": T0, "duration": "PT1H"},
        "bindingEvents": False,
        "payloadDescriptors": [OADR_PRICE],
    },
    "OpenADREvent": {
        "id": "7",
        "createdDateTime": CREATED,
        "modificationDateTime": CREATED,
        "objectType": "EVENT",
        "programID": "1",
        "eventName": "Elm Street: prices of run 7",
        "payloadDescriptors": [OADR_PRICE],
        "intervalPeriod": {"start": T0, "duration": "PT1H"},
        "intervals": [
            {
                "id": k,
                "intervalPeriod": {"start": f"2025-06-01T0{k}:00:00Z", "duration": "PT1H"},
                "payloads": [{"type": "PRICE", "values": [price]}],
            }
            for k, price in enumerate(PRICES[:2])
        ],
    },
    "ScheduleCreate": {"kind": "day_ahead", "gate_closure": "12:00", "delivery": "next_day"},
    "ScheduleUpdate": {"paused": True},
    "ScheduleRead": {
        "id": 2,
        "community_id": 1,
        "kind": "rolling",
        "spec": {"kind": "rolling", "every": "PT15M", "lead": "PT5M", "window": "PT24H"},
        "paused": False,
        "created_by": "admin",
        "created_at": CREATED,
        "last_window_start": "2025-06-01T09:00:00Z",
    },
    "ScheduleSlotRead": {
        "window_start": "2025-06-01T09:00:00Z",
        "window_end": "2025-06-02T09:00:00Z",
        "fire_at": "2025-06-01T08:55:00Z",
        "action": "fire",
        "run_id": 8,
        "problem": None,
        "decided_at": "2025-06-01T08:55:02Z",
    },
    "StatementRow": STATEMENT_ROW,
    "ImbalanceRow": IMBALANCE_ROW,
    "ImbalancePrice": {"shortfall": 0.35, "surplus": "price"},
    "StatementTotal": TOTAL,
    "HouseholdTotal": HOUSEHOLD,
    "StatementCommunity": COMMUNITY_SIDE,
    "GridRow": GRID_ROW,
    "GridSettings": GRID,
    "TariffPut": {"start": "2025-06-01T02:00:00+02:00", "resolution": "PT1H", "values": [310, 285], "unit": "EUR/MWh"},
    "TariffRead": {
        "community_id": 1,
        "quantity": "import_price",
        "version": 3,
        "start": T0,
        "end": "2025-06-01T02:00:00Z",
        "resolution": "PT1H",
        "unit": "EUR/MWh",
        "values": [0.31, 0.285],
        "recorded_at": CREATED,
    },
    "RunGridSettlement": RUN_GRID,
    "GridInput": _dump(_GRID_INPUT),
    "GridOutcome": {
        "import_kwh": [1.8, 0.0],
        "export_kwh": [0.0, 0.4],
        "import_price": [0.3, 0.3],
        "export_price": [0.05, 0.05],
        "cost": [0.54, -0.02],
        "merchandising_surplus": [0.0, 0.0],
        "method": "price_bounds",
    },
    "StatementRead": {
        "community_id": 1,
        "currency": "EUR",
        "timezone": "Europe/Berlin",
        "start": T0,
        "end": "2025-06-01T01:00:00Z",
        "sign": "payment = price × trade, imbalance = imbalance price × (metered − trade); trade and metered > 0: "
        "the member sells (kWh); an amount > 0: the community pays the member",
        "unsettled_intervals": 0,
        "final_until": "2025-06-01T00:00:00Z",
        "final_intervals": 0,
        "unmetered": 0,
        "rows": [STATEMENT_ROW],
        "imbalance": [IMBALANCE_ROW],
        "grid": [GRID_ROW],
        "totals": [TOTAL],
        "households": [HOUSEHOLD],
        "community": COMMUNITY_SIDE,
    },
    "RunWindow": WINDOW,
    "ShapingCapRead": CAP,
    "CommunityRead": COMMUNITY,
    "CommunityCreated": {**COMMUNITY, "shaping_cap": None, "agent_count": 0, "enrollment_key": "kY3…shown-once"},
    "BuildingSpec": BUILDING,
    "BatterySpec": BATTERY,
    "HeatPumpSpec": HEAT_PUMP,
    "EvSpec": EV,
    "EvSessionPut": EV_SESSION,
    "EvSessionsPut": {"sessions": [EV_SESSION]},
    "EvSessionRead": EV_SESSION_READ,
    "SessionOutcome": {
        "id": 3,
        "arrival": "2025-06-01T16:00:00Z",
        "departure": "2025-06-02T05:00:00Z",
        "column": 0,
        "target_soc_kwh": 45.0,
        "target_requested_kwh": None,
        "soc_at_departure_kwh": 45.0,
        "met": True,
    },
    "EvSessionsRead": {"agent_id": 9, "sessions": [EV_SESSION_READ], "replaced": 0},
    "AgentCreate": MATRIX_AGENT,
    "TokenIssued": {"community_id": 1, "agent_id": 3, "token": "Qm2…shown-once"},
    "EnrollmentKeyIssued": {"community_id": 1, "enrollment_key": "Ew8…shown-once"},
    "VenClientIssued": {
        "community_id": 1,
        "agent_id": 3,
        "client_id": "ven-3-5f0c9a1e2b7d",
        "client_secret": "Vq4…shown-once",
        "scope": "read_all",
        "token_url": "http://127.0.0.1:8137/openadr3/3.0.1/auth/token",
    },
    "OpenADRAuthServer": {"tokenURL": "http://127.0.0.1:8137/openadr3/3.0.1/auth/token"},
    "OpenADRObjectOperation": _EVENT_CALLBACK,
    "PVSystem": _PV_SYSTEM,
    "WeatherSeries": _PV_WEATHER,
    "PVForecastBuild": {"system": _PV_SYSTEM, "weather": _PV_WEATHER},
    "OpenADRReportValues": {"type": "USAGE", "values": [0.42]},
    "OpenADRReportInterval": _REPORT_INTERVAL,
    "OpenADRReportResource": _REPORT_RESOURCE,
    "OpenADRReportPayloadDescriptor": {"payloadType": "USAGE", "units": "KWH"},
    "OpenADRReportWrite": _REPORT_WRITE,
    "OpenADRReport": {
        "id": "3",
        "createdDateTime": "2026-12-25T08:31:00Z",
        "modificationDateTime": "2026-12-25T08:31:00Z",
        "objectType": "REPORT",
        **_REPORT_WRITE,
    },
    "OpenADRSubscriptionWrite": {"clientName": "b1-ems", "programID": "1", "objectOperations": [_EVENT_CALLBACK]},
    "NotificationRead": {
        "id": 12,
        "subscription_id": 3,
        "object_type": "EVENT",
        "operation": "PUT",
        "object_id": "7",
        "url": "https://ven.example.org/callbacks/events",
        "status": "pending",
        "attempts": 1,
        "next_attempt_at": "2025-06-01T08:16:03Z",
        "last_error": "HTTP 503",
        "delivered_at": None,
        "created_at": CREATED,
    },
    "OpenADRSubscription": {
        "id": "4",
        "createdDateTime": "2026-12-25T08:00:00Z",
        "modificationDateTime": "2026-12-25T08:00:00Z",
        "objectType": "SUBSCRIPTION",
        "clientName": "b1-ems",
        "programID": "1",
        "objectOperations": [_EVENT_CALLBACK],
    },
    "OAuthToken": {"access_token": "Tk9…", "token_type": "Bearer", "expires_in": 3600, "scope": "read_all"},
    "OAuthTokenError": {
        "error": "invalid_client",
        "error_description": "unknown client or wrong secret",
        "type": "https://microclear.dev/problems/oauth-invalid-client",
        "title": "invalid client",
        "status": 401,
        "detail": "unknown client or wrong secret",
    },
    "AgentUpdate": {"q": 0.02},
    "AgentRead": AGENT,
    "AgentCreated": {**AGENT, "forecast_version": None, "token": "Zk9…shown-once"},
    "ForecastPut": {
        "start": "2025-06-01T02:00:00+02:00",
        "resolution": "PT1H",
        "values": [1200, 700, 334, 200, 334, 700],
        "unit": "Wh",
    },
    "SeriesRead": SERIES,
    "ForecastRead": FORECAST,
    "ClearRequest": {"community_id": 1, "wait": True, "start": "2025-06-01T02:00:00+02:00", "intervals": 6},
    "IntervalPrice": INTERVAL,
    "ReturnRow": {
        "start": "2025-06-01T18:00:00Z",
        "end": "2025-06-01T19:00:00Z",
        "agent_id": 4,
        "name": "b1",
        "weight": 0.62,
        "amount": "0.41",
        "run_id": 7,
    },
    "RunTerminal": {"kind": "cost_to_go", "price": 0.29, "from_run": 40, "source": "previous_run"},
    "SeriesConversion": {"resolution": "PT1H", "values": 24, "rule": "split"},
    "OverThresholdRead": {"t": 18, "start": "2025-06-01T18:00:00Z", "price": 0.39, "cause": "tariff"},
    "WebhookCreate": {"url": "https://coordinator.example/hooks/microclear", "secret": "a-long-shared-secret-1234"},
    "WebhookRead": {
        "id": 2,
        "community_id": 1,
        "url": "https://coordinator.example/hooks/microclear",
        "created_at": "2025-05-31T09:00:00Z",
    },
    "DeliveryRead": {
        "id": 11,
        "alert_id": 7,
        "webhook_id": 2,
        "status": "pending",
        "attempts": 1,
        "next_attempt_at": "2025-05-31T12:00:08Z",
        "last_error": "ConnectError: [Errno 111] Connection refused",
        "delivered_at": None,
        "created_at": "2025-05-31T12:00:03Z",
    },
    "AlertRead": ALERT,
    "AgentSchedule": SCHEDULE,
    "CappedAgent": CAPPED,
    "ShapingCapApplied": CAP_APPLIED,
    "RunSettlement": SETTLEMENT,
    "RunRead": RUN,
    "ReplayRead": {
        "run_id": 7,
        "snapshot_hash": RUN["snapshot_hash"],
        "prices": PRICES,
        "recorded_prices": PRICES,
        "max_abs_difference": 0.0,
        "same": True,
    },
    "DeltaMaxRequest": {
        "method": "safe",
        "scan": 48,
        "wait": False,
        "start": "2025-06-01T02:00:00+02:00",
        "intervals": 6,
    },
    "ShapingRead": {
        "id": 3,
        "community_id": 1,
        "method": "bisection",
        "delta_max": 0.0240151,
        "needed": True,
        "reason": None,
        "applied": True,
        "price_threshold": 20.0,
        "created_at": CREATED,
        "result": _dump(_SHAPING),
    },
    "JobProgress": PROGRESS,
    "JobRead": JOB,
    "Viewer": {"role": "agent", "agent_id": 4},
    "DashboardAgent": {
        "id": 4,
        "name": "b1",
        "q_norm": 0.024,
        "above_shaping_cap": False,
        "forecast": FORECAST,
        "kind": "matrices",
        "sessions": None,
        "household": "Lindenstr. 4",
    },
    "RunSummary": {
        "id": 7,
        "status": "succeeded",
        "created_at": CREATED,
        "finished_at": "2025-06-01T08:15:03Z",
        "max_price": 19.9874,
        "within_threshold": True,
        "failure_detail": None,
    },
    "BuildingMoney": BUILDING_MONEY,
    "GridMoney": GRID_MONEY,
    "MoneyPeriod": MONEY_RUN,
    "DashboardMoney": DASHBOARD_MONEY,
    "HistoryDay": HISTORY_DAY,
    "HistoryMark": HISTORY_MARK,
    "DashboardHistory": {
        "community_id": 1,
        "timezone": "Europe/Berlin",
        "currency": "EUR",
        "first_day": "2025-06-01",
        "last_day": "2025-06-01",
        "prices": CURVE,
        "alerts": [ALERT],
        "marks": [HISTORY_MARK],
        "days": [HISTORY_DAY],
    },
    "DashboardRead": {
        "community": COMMUNITY,
        "viewer": {"role": "admin", "agent_id": None},
        "latest_run": RUN,
        "agents": [{"id": 4, "name": "b1", "q_norm": 0.024, "above_shaping_cap": False, "forecast": FORECAST}],
        "runs": [
            {
                "id": 7,
                "status": "succeeded",
                "created_at": CREATED,
                "finished_at": CREATED,
                "max_price": 19.9874,
                "within_threshold": True,
                "failure_detail": None,
            }
        ],
        "jobs": [JOB],
        "money": DASHBOARD_MONEY,
    },
    #: revision: the head migration, filled in by document()
    "Health": {"status": "ok", "database": "sqlite", "revision": None, "worker": True},
    "Problem": PROBLEM,
    "Snapshot": _dump(_SNAPSHOT),
    "JobInputs": _dump(_INPUTS),
    "AgentInput": _dump(_INPUT_AGENT),
    "Dynamics": {k: AGENT[k] for k in ("A", "B", "H", "R", "x0")},
    "CommunityInput": _dump(_INPUTS.community),
    "ForecastUsed": FORECAST_USED,
    "Tracking": {"x_ref": [23.0], "offset": [[1.83], [1.76]]},
    "ShapingCap": _dump(_CAP),
    "SolvedPreference": _dump(_SNAPSHOT.preferences[0]),
    "ShapingOutcome": _dump(_SHAPING),
    "BisectionOptions": _dump(_OPTIONS),
    "ShapingVerification": _dump(_VERIFICATION),
    "VerifiedPoints": _dump(_VERIFIED_ON),
    "JobKind": "delta_max",
    "JobStatus": "running",
    "ShapingMethod": "bisection",
}

PROBLEM_SCHEMA: dict[str, Any] = {
    "title": "Problem",
    "description": "RFC 9457 problem details, the body of every 4xx and 5xx answer (`application/problem+json`). "
    "Extension members name what went wrong: `errors` (validation: loc, msg, type), `rule`, `field`, "
    "`agent`, `value` and `delta_max` (q units), `limit`, `solver_status`, `run_id`.",
    "type": "object",
    "required": ["type", "title", "status", "detail"],
    "properties": {
        "type": {"type": "string", "format": "uri", "description": f"{PROBLEM_BASE}<slug>, stable"},
        "title": {"type": "string", "description": "depends only on the type"},
        "status": {"type": "integer", "description": "the HTTP status code"},
        "detail": {"type": "string", "description": "what went wrong, naming the agent, field or interval"},
    },
    "additionalProperties": True,
}

#: schemas documented with several named examples: the schema's ``examples`` list holds them all,
#: and a request body of that schema gets them by name (Swagger UI offers a choice)
NAMED_EXAMPLES: dict[str, dict[str, dict[str, Any]]] = {
    "AgentCreate": {
        "matrices": {"summary": "the paper's form: A, B, H, R, x(0) and q (Q = q·I)", "value": MATRIX_AGENT},
        "building": {
            "summary": "a building described physically: the service derives the matrices",
            "value": {"name": "house-7", "building": BUILDING},
        },
        "battery": {
            "summary": "a home battery: the service derives the matrices and each window's bounds",
            "value": {"name": "battery-7", "battery": BATTERY},
        },
        "heat_pump": {
            "summary": "a heat-pump building: the service derives the matrices, each window's COP and bounds",
            "value": {"name": "house-8", "heat_pump": HEAT_PUMP},
        },
        "ev": {
            "summary": "an EV and its charger: its sessions (PUT …/sessions) set each window's matrices and bounds",
            "value": {"name": "ev-9", "ev": EV},
        },
    },
}

_AUTH_ERRORS = {401: "no bearer token, or an unknown one", 403: "a valid token without the right to this"}
#: answered on any route by the middlewares (service/web/middleware.py) and the exception handlers
_SERVICE_ERRORS = {
    400: "malformed JSON or invalid UTF-8",
    404: "unknown id or route",
    409: "conflict with the current state, or an Idempotency-Key still in flight",
    413: "request body above max_body_bytes",
    422: "validation, a modelling rule or a configured limit",
    429: "rate limited (Retry-After)",
    503: "busy, overloaded or not ready (Retry-After)",
    507: "the database is out of space (Retry-After)",
}


#: request bodies parsed by the route (``application/json`` or ``text/csv``), documented here
BODIES_BY_HAND: tuple[type[BaseModel], ...] = (ForecastPut, AmbientPut, MeteredPut, BaseLoadPut, TariffPut)


def _problem_content() -> dict[str, Any]:
    return {MEDIA_TYPE: {"schema": {"$ref": "#/components/schemas/Problem"}}}


def _oauth_error(response: dict[str, Any]) -> bool:
    """The response is OAuth 2.0's own error (the token endpoint's 400 / 401, RFC 6749 §5.2), not a problem."""
    schema = response.get("content", {}).get("application/json", {}).get("schema", {})
    return bool(schema.get("$ref", "").endswith("/OAuthTokenError"))


def document(app: FastAPI) -> dict[str, Any]:
    """The app's OpenAPI document with examples and problem responses."""
    doc = get_openapi(
        title=app.title, version=app.version, description=app.description, routes=app.routes, tags=app.openapi_tags
    )
    schemas: dict[str, Any] = doc.setdefault("components", {}).setdefault("schemas", {})
    for name in ("HTTPValidationError", "ValidationError"):
        schemas.pop(name, None)
    schemas["Problem"] = copy.deepcopy(PROBLEM_SCHEMA)
    for model in BODIES_BY_HAND:  # bodies the routes parse themselves (JSON or text/csv)
        schema = model.model_json_schema(ref_template="#/components/schemas/{model}")
        for name, sub in schema.pop("$defs", {}).items():
            schemas.setdefault(name, sub)
        schemas.setdefault(model.__name__, schema)
    examples = {**EXAMPLES, "Health": {**EXAMPLES["Health"], "revision": head_revision()}}
    for name, schema in schemas.items():
        if name in NAMED_EXAMPLES:
            schema["examples"] = [copy.deepcopy(e["value"]) for e in NAMED_EXAMPLES[name].values()]
        elif name in examples:
            schema["examples"] = [copy.deepcopy(examples[name])]
    for path_item in doc.get("paths", {}).values():
        for op in path_item.values():
            body = op.get("requestBody", {}).get("content", {}).get("application/json", {})
            named = NAMED_EXAMPLES.get(body.get("schema", {}).get("$ref", "").rsplit("/", 1)[-1])
            if named:
                body["examples"] = copy.deepcopy(named)
            responses: dict[str, Any] = op.setdefault("responses", {})
            if "requestBody" in op:
                responses.setdefault("415", {"description": "a body of a Content-Type the route does not read"})
            if op.get("security"):
                for status, why in _AUTH_ERRORS.items():
                    responses.setdefault(str(status), {"description": why})
            for status, why in _SERVICE_ERRORS.items():
                responses.setdefault(str(status), {"description": why})
            for code, response in responses.items():
                if code[0] in "45" and not _oauth_error(response):
                    response["content"] = _problem_content()
                    if response.get("description") in (None, "", "Validation Error", "Successful Response"):
                        response["description"] = "a problem (see the Problem schema and its type)"
    return doc


def install(app: FastAPI) -> None:
    """Serve :func:`document` at ``/openapi.json`` (built once, on first use)."""
    cached: dict[str, Any] = {}

    def openapi() -> dict[str, Any]:
        if not cached:
            cached.update(document(app))
        return cached

    app.openapi = openapi  # type: ignore[method-assign]


__all__ = ["EXAMPLES", "NAMED_EXAMPLES", "document", "install"]
