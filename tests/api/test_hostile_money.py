"""Issue 31, finding 1: no member's data can make a statement fail.  Every quantity that reaches
money is refused outside its physical range (422 naming the value and the bound), and over the
whole accepted range a statement (JSON and CSV) and the dashboard's data always answer, with their
totals exact (real app, worker and solver; a manual clock)."""

from __future__ import annotations

from decimal import Decimal
from typing import Any

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import service.clock as clock

from . import clocked
from .clocked import T0, H
from .clocked import cleared as _clear
from .support import AppClient, assert_problem, paper_community

now, client = clocked.now, clocked.client  # the shared clocked fixtures

ENERGY = st.floats(-1e5, 1e5, allow_nan=False, allow_infinity=False)
PRICE = st.floats(0.0, 1e4, allow_nan=False, allow_infinity=False)


def _statement(client: AppClient, cid: int) -> dict[str, Any]:
    span = {"from": T0.isoformat(), "to": (T0 + 6 * H).isoformat()}
    r = client.get(f"/communities/{cid}/statements", params=span)
    assert r.status_code == 200, r.text
    csv = client.get(f"/communities/{cid}/statements", params={**span, "format": "csv"})
    assert csv.status_code == 200, csv.text
    body: dict[str, Any] = r.json()
    return body


def test_values_outside_their_physical_range_are_refused_naming_the_value_and_the_bound(
    client: AppClient, now: clock.ManualClock
) -> None:
    grid = {"import_price": 0.3, "export_price": 0.05, "import_limit_kwh": 2.0}
    c = paper_community(client, start=T0.isoformat(), grid=grid)
    _clear(client, c.id)
    now.current = T0 + 7 * H
    b1, token = c.agents["b1"], c.tokens["b1"]
    url = f"/communities/{c.id}/agents/{b1}"
    got = assert_problem(
        client.put(f"{url}/metered", json={"start": T0.isoformat(), "values": [0.1, 1e27]}, token=token),
        422,
        "validation",
    )
    assert (got["field"], got["rule"], got["bound"]) == ("values[1]", "range", 1e5) and "1e+27" in got["detail"]
    assert_problem(client.put(f"{url}/metered", json={"start": T0.isoformat(), "values": [2e8], "unit": "Wh"},
                              token=token), 422, "validation")  # fmt: skip  # 2·10⁵ kWh once converted
    later = {"start": (T0 + 8 * H).isoformat(), "values": [1e6]}
    assert assert_problem(client.put(f"{url}/forecast", json=later, token=token), 422, "validation")["rule"] == "range"
    for bad in ({"shortfall": 1e300, "surplus": "price"}, {"shortfall": 0.4, "surplus": 1e5}):
        assert_problem(client.patch(f"/communities/{c.id}", json={"imbalance_price": bad}), 422, "validation")
    tariff = {"start": T0.isoformat(), "values": [1e300], "unit": "EUR/kWh"}
    got = assert_problem(client.put(f"/communities/{c.id}/grid/series/import_price", json=tariff), 422, "validation")
    assert got["field"] == "values[0]"
    mwh = {"start": T0.isoformat(), "values": [2e7], "unit": "EUR/MWh"}  # 2·10⁴ EUR/kWh
    assert_problem(client.put(f"/communities/{c.id}/grid/series/import_price", json=mwh), 422, "validation")
    huge = {"grid": {**grid, "import_price": 1e5}}
    assert_problem(client.patch(f"/communities/{c.id}", json=huge), 422, "validation")
    state = {"at": T0.isoformat(), "x": [1e12, 0.0, 0.0]}
    assert assert_problem(client.put(f"{url}/state", json=state, token=token), 422, "validation")["field"] == "x[0]"
    # nothing refused was kept: the statement is the clean one, and it answers
    s = _statement(client, c.id)
    assert s["imbalance"] == [] and client.get(f"/communities/{c.id}/dashboard/data").status_code == 200


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    meters=st.lists(ENERGY, min_size=6, max_size=6),
    shortfall=PRICE,
    surplus=PRICE,
    rule=st.sampled_from(["keep", "return_by_consumption", "return_equally"]),
)
def test_every_accepted_meter_and_price_settles_exactly_and_never_fails(
    client: AppClient, now: clock.ManualClock, meters: list[float], shortfall: float, surplus: float, rule: str
) -> None:
    cid = _community_once(client, now)
    for name in ("b1", "b2"):
        aid, token = _AGENTS[name]
        r = client.put(f"/communities/{cid}/agents/{aid}/metered", json={"start": T0.isoformat(), "values": meters},
                       token=token)  # fmt: skip
        assert r.status_code == 200, r.text
    body = {"imbalance_price": {"shortfall": shortfall, "surplus": surplus}, "surplus": rule}
    assert client.patch(f"/communities/{cid}", json=body).status_code == 200
    s = _statement(client, cid)
    community = s["community"]
    parts = ("payments", "imbalance", "grid_cost", "returned", "balance")
    assert sum((Decimal(community[k]) for k in parts), Decimal(0)) == 0
    assert sum((Decimal(r["amount"]) for r in s["imbalance"]), Decimal(0)) == Decimal(community["imbalance"])
    if rule != "keep":
        assert Decimal(community["balance"]) == 0
    assert client.get(f"/communities/{cid}/dashboard/data").status_code == 200


_AGENTS: dict[str, tuple[int, str]] = {}
_COMMUNITY: dict[int, int] = {}


def _community_once(client: AppClient, now: clock.ManualClock) -> int:
    """One community per app (hypothesis runs many examples on one test's fixtures): the paper's
    behind a feeder at 0.3 EUR/kWh, cleared while its window was ahead, the clock then past it."""
    key = id(client)
    if key not in _COMMUNITY:
        grid = {"import_price": 0.3, "export_price": 0.05, "import_limit_kwh": 2.0}
        c = paper_community(client, f"hostile-{key}", start=T0.isoformat(), grid=grid)
        now.current = T0 - 2 * H
        _clear(client, c.id)
        now.current = T0 + 7 * H
        _COMMUNITY.clear()
        _COMMUNITY[key] = c.id
        _AGENTS.update({n: (c.agents[n], c.tokens[n]) for n in ("b1", "b2")})
    return _COMMUNITY[key]
