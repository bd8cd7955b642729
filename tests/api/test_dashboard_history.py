"""GET /communities/{cid}/dashboard/history: whole local days (a DST day has 25 hours), the firm
price curve with the λ†, π and ρ each interval was cleared against, each day's statement in brief
equal to the statement itself, and the admin's alerts with the intervals they name."""

from __future__ import annotations

import itertools
from datetime import UTC, date, datetime, timedelta
from typing import Any
from zoneinfo import ZoneInfo

import numpy as np
import pytest

from service import clock

from .support import PAPER, AppClient, Community, assert_problem, paper_community

BERLIN = ZoneInfo("Europe/Berlin")
H = timedelta(hours=1)
#: 2027-10-31 is the October change in Berlin: 25 hours
DAYS = [date(2027, 10, 30), date(2027, 10, 31), date(2027, 11, 1)]
THRESHOLD = 12.0
GRID = {"import_price": 15.0, "export_price": 2.0, "import_limit_kwh": None, "export_limit_kwh": None}


def _midnight(day: date) -> datetime:
    return datetime(day.year, day.month, day.day, tzinfo=BERLIN)


def _operated(client: AppClient) -> tuple[Community, list[dict[str, Any]]]:
    """The paper's buildings in Berlin on an hourly grid with a grid connection, one run per local day."""
    origin = _midnight(DAYS[0])
    c = paper_community(
        client,
        forecasts=False,
        start=origin.isoformat(),
        horizon=24,
        price_threshold=THRESHOLD,
        timezone="Europe/Berlin",
        grid=GRID,
    )
    hours = 24 + 25 + 24
    for a in PAPER["agents"]:
        values = [float(v) for v in np.resize(np.asarray(a["supply"], dtype=float), hours)]
        r = client.put(
            f"/communities/{c.id}/agents/{c.agents[a['name']]}/forecast",
            json={"start": origin.isoformat(), "values": values},
            token=c.tokens[a["name"]],
        )
        assert r.status_code == 200, r.text
    runs = []
    for day in DAYS:
        window = {"start": _midnight(day).isoformat(), "end": _midnight(day + timedelta(days=1)).isoformat()}
        r = client.post("/clear", json={"community_id": c.id, **window})
        assert r.status_code == 200 and r.json()["status"] == "succeeded", r.text
        runs.append(r.json())
    return c, runs


def _history(client: AppClient, c: Community, token: str | None = None, **params: str) -> Any:
    url = f"/communities/{c.id}/dashboard/history"
    r = client.get(url, params=params) if token is None else client.get(url, params=params, token=token)
    assert r.status_code == 200, r.text
    return r.json()


def test_history_shows_local_days_firm_prices_with_their_bounds_and_daily_statements(client: AppClient) -> None:
    c, runs = _operated(client)
    h = _history(client, c, **{"from": "2027-10-30", "to": "2027-11-01"})
    assert (h["first_day"], h["last_day"], h["timezone"], h["currency"]) == (
        "2027-10-30",
        "2027-11-01",
        "Europe/Berlin",
        "EUR",
    )
    # local midnight to local midnight: 24, 25 (the clocks go back) and 24 hours
    assert [d["intervals"] for d in h["days"]] == [24, 25, 24]
    starts = [datetime.fromisoformat(d["start"]) for d in h["days"]]
    assert starts == [_midnight(d).astimezone(UTC) for d in DAYS]
    assert [d["day"] for d in h["days"]] == [d.isoformat() for d in DAYS]
    curve = h["prices"]["intervals"]
    assert len(curve) == 73 and h["prices"]["resolution"] == "PT1H"
    # each interval's price is its day's run's, with the λ†, π and ρ that run cleared against
    expected = [p for run in runs for p in run["prices"]]
    assert [p["price"] for p in curve] == expected
    assert [p["run_id"] for p in curve] == [run["id"] for run in runs for _ in run["prices"]]
    assert {(p["price_threshold"], p["import_price"], p["export_price"]) for p in curve} == {(THRESHOLD, 15.0, 2.0)}
    # a day in brief is the statement over that day, exactly
    for d in h["days"]:
        s = client.get(f"/communities/{c.id}/statements", params={"from": d["start"], "to": d["end"]}).json()
        assert d["community"] == s["community"] and d["own"] is None
        assert (d["unsettled_intervals"], d["final_intervals"]) == (s["unsettled_intervals"], s["final_intervals"])
    # the alerts: every interval above λ† is marked, by the alert that says why, and nothing else is
    above = {p["start"] for p in curve if p["price"] > THRESHOLD * (1 + 1e-4) + 1e-9}
    assert above, "the grid's import price 15 is above λ† = 12: some intervals must be above it"
    priced = [m for m in h["marks"] if m["kind"] == "price_above_threshold"]
    assert {datetime.fromisoformat(m["start"]) for m in priced} == {datetime.fromisoformat(s) for s in above}
    assert {m["cause"] for m in priced} <= {"tariff", "feeder_limit", "supply", "tracking"}
    ids = {a["id"] for a in h["alerts"]}
    assert {m["alert_id"] for m in h["marks"]} <= ids
    assert [a["at"] for a in h["alerts"]] == sorted(a["at"] for a in h["alerts"])  # oldest first
    assert {a["run_id"] for a in h["alerts"] if a["kind"] == "price_above_threshold"} == {r["id"] for r in runs}


def test_a_statement_validates_each_runs_snapshot_once_not_once_per_interval(
    client: AppClient, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Each day's statement reads its run's snapshot (every agent) once: per interval it was
    O(intervals × agents), and the history asks for one statement per day."""
    from service.bridge import Snapshot

    c, runs = _operated(client)
    reads: list[int] = []
    real = Snapshot.model_validate

    def counting(obj: Any, *args: Any, **kwargs: Any) -> Any:
        reads.append(1)
        return real(obj, *args, **kwargs)

    monkeypatch.setattr(Snapshot, "model_validate", counting)
    period = {"from": _midnight(DAYS[0]).isoformat(), "to": _midnight(DAYS[2] + timedelta(days=1)).isoformat()}
    s = client.get(f"/communities/{c.id}/statements", params=period).json()
    assert len({r["run_id"] for r in s["rows"]}) == len(runs) == 3
    assert len(reads) == len(runs)


def test_history_answers_304_while_nothing_changed_and_200_after_a_run(client: AppClient) -> None:
    c, _ = _operated(client)
    url, params = f"/communities/{c.id}/dashboard/history", {"from": "2027-10-30", "to": "2027-11-01"}
    first = client.get(url, params=params)
    tag = first.headers["etag"]
    again = client.get(url, params=params, headers={"If-None-Match": tag})
    assert again.status_code == 304 and again.content == b""
    r = client.post("/clear", json={"community_id": c.id, "start": _midnight(DAYS[2]).isoformat(), "intervals": 6})
    assert r.status_code == 200, r.text
    changed = client.get(url, params=params, headers={"If-None-Match": tag})
    assert changed.status_code == 200 and changed.headers["etag"] != tag


def test_history_for_an_agent_is_its_own_money_without_the_alerts(client: AppClient) -> None:
    c, _ = _operated(client)
    token = c.tokens["b2"]
    h = _history(client, c, token=token, **{"from": "2027-10-30", "to": "2027-10-31"})
    assert h["alerts"] == [] and h["marks"] == []
    assert len(h["prices"]["intervals"]) == 49  # the prices are the community's, for every member
    for d in h["days"]:
        assert d["community"] is None and d["own"]["agent_id"] == c.agents["b2"]
        s = client.get(
            f"/communities/{c.id}/statements", params={"from": d["start"], "to": d["end"]}, token=token
        ).json()
        assert [d["own"]] == s["totals"]


def test_history_defaults_to_the_week_up_to_tomorrow_in_the_communitys_zone(client: AppClient) -> None:
    c, _ = _operated(client)
    today = clock.now().astimezone(BERLIN).date()
    h = _history(client, c)
    assert (h["first_day"], h["last_day"]) == (
        (today - timedelta(days=6)).isoformat(),
        (today + timedelta(days=1)).isoformat(),
    )
    assert len(h["days"]) == 8
    h = _history(client, c, **{"from": "2027-10-30"})
    assert (h["first_day"], h["last_day"]) == ("2027-10-30", "2027-11-06")


def test_history_days_partition_the_range_where_midnight_is_off_the_grid(client: AppClient) -> None:
    """Kolkata's midnight is 18:30Z, half-way through an hourly interval of a grid on whole UTC hours:
    each day starts at the interval its midnight falls in, and the days still tile the range."""
    c = paper_community(client, forecasts=False, timezone="Asia/Kolkata", start="2027-01-01T00:00:00Z")
    h = _history(client, c, **{"from": "2027-01-02", "to": "2027-01-04"})
    days = h["days"]
    assert [d["intervals"] for d in days] == [24, 24, 24]
    assert days[0]["start"] == "2027-01-01T18:00:00Z"
    assert all(a["end"] == b["start"] for a, b in itertools.pairwise(days))
    assert h["prices"]["start"] == days[0]["start"] and h["prices"]["end"] == days[-1]["end"]


@pytest.mark.parametrize(
    ("params", "field"),
    [
        ({"from": "2027-11-01", "to": "2027-10-30"}, "to"),
        ({"from": "2027-10-01", "to": "2027-11-01"}, "to"),  # 32 days
        ({"from": "2027-10-32"}, "from"),
        ({"to": "yesterday"}, "to"),
    ],
)
def test_history_refuses_days_out_of_order_too_many_or_not_dates_naming_the_field(
    client: AppClient, params: dict[str, str], field: str
) -> None:
    c = paper_community(client, forecasts=False, timezone="Europe/Berlin")
    body = assert_problem(client.get(f"/communities/{c.id}/dashboard/history", params=params), 422, "validation")
    assert field in body["detail"] or any(field in str(e.get("loc", e)) for e in body.get("errors", [])), body
