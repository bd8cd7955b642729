"""OpenADR 3 reports in process: a building's VEN reports its usage on an event of its program,
and the statement settles exactly what the same values uploaded as meters settle (the opposite
sign: usage is energy drawn); resources add up, intervals inherit their periods as the
specification says, a corrected report wins, and each refusal names the report's field."""

from __future__ import annotations

import json
from typing import Any

from service import clock
from service.web.routes.openadr import BASE

from . import clocked
from .clocked import T0, H
from .clocked import cleared as _clear
from .support import AppClient, Community, assert_problem, paper_community, ven_token

now, client = clocked.now, clocked.client  # the shared clocked fixtures

REPORTS = f"{BASE}/reports"


def _usage(values: list[float], *, name: str = "main-meter", **period: Any) -> dict[str, Any]:
    """A resource: its intervals' USAGE, periods inherited from the resource's (hourly from T0)."""
    return {
        "resourceName": name,
        "intervalPeriod": {"start": T0.isoformat(), "duration": "PT1H", **period},
        "intervals": [{"id": k, "payloads": [{"type": "USAGE", "values": [v]}]} for k, v in enumerate(values)],
    }


def _report(c: Community, event: str, *resources: dict[str, Any]) -> dict[str, Any]:
    return {"programID": str(c.id), "eventID": event, "clientName": "b1-ems", "resources": list(resources)}


def _statement(client: AppClient, cid: int) -> dict[str, Any]:
    span = {"from": T0.isoformat(), "to": (T0 + 6 * H).isoformat()}
    r = client.get(f"/communities/{cid}/statements", params=span)
    assert r.status_code == 200, r.text
    out: dict[str, Any] = r.json()
    return out


def test_a_usage_report_settles_as_the_same_meters_do(client: AppClient, now: clock.ManualClock) -> None:
    reported = paper_community(client, "reported", start=T0.isoformat())
    metered = paper_community(client, "metered", start=T0.isoformat())
    runs = {c.id: _clear(client, c.id) for c in (reported, metered)}
    now.current = T0 + 7 * H  # every interval has ended
    ven = ven_token(client, reported, "b1")
    # two resources (the house and its heat pump) add up; the second's intervals give their own periods
    pump = _usage([0.125, 0.125, 0.0, 0.25], name="heat-pump")  # binary fractions: sums are exact
    pump["intervals"] = [
        {"id": k, "intervalPeriod": {"start": (T0 + k * H).isoformat(), "duration": "PT1H"}, **i}
        for k, i in enumerate(pump["intervals"])
    ]
    pump.pop("intervalPeriod")
    body = _report(reported, str(runs[reported.id]["id"]), _usage([0.375, 0.25, 0.125, -0.25]), pump)
    created = client.post(REPORTS, token=ven, json=body)
    assert created.status_code == 201, created.text
    report = created.json()
    assert report["objectType"] == "REPORT" and report["eventID"] == body["eventID"]
    assert report["resources"][0]["intervals"] == body["resources"][0]["intervals"]
    # the building's metered energy: minus its usage (> 0 exported)
    aid = reported.agents["b1"]
    meters = client.get(f"/communities/{reported.id}/agents/{aid}/metered").json()
    assert meters[-1]["metered_kwh"] == [-0.5, -0.375, -0.125, 0.0]
    # the same values uploaded as meters in a twin community settle to the same imbalance lines
    same = {"start": T0.isoformat(), "values": [-0.5, -0.375, -0.125, 0.0]}
    twin = metered.agents["b1"]
    assert client.put(f"/communities/{metered.id}/agents/{twin}/metered", json=same).status_code == 200
    lines = {c.id: _statement(client, c.id)["imbalance"] for c in (reported, metered)}
    own = ("agent_id", "run_id")  # each community's own ids
    assert len(lines[reported.id]) == 4 and [
        {k: v for k, v in row.items() if k not in own} for row in lines[reported.id]
    ] == [{k: v for k, v in row.items() if k not in own} for row in lines[metered.id]]

    # listed and read back by its building; a corrected report (PUT, as openadr3-client sends the
    # object it read back) wins
    assert [r["id"] for r in client.get(REPORTS, token=ven).json()] == [report["id"]]
    assert client.get(f"{REPORTS}/{report['id']}", token=reported.tokens["b1"]).json() == report
    corrected = report | {"resources": [_usage([0.5, 0.5, 0.5, 0.5])]}
    put = client.put(f"{REPORTS}/{report['id']}", token=ven, json=corrected)
    assert put.status_code == 200, put.text
    meters = client.get(f"/communities/{reported.id}/agents/{aid}/metered").json()
    assert meters[-1]["metered_kwh"] == [-0.5, -0.5, -0.5, -0.5]
    # another building sees nothing of it; the admin sees every report
    assert client.get(REPORTS, token=reported.tokens["b2"]).json() == []
    assert_problem(client.get(f"{REPORTS}/{report['id']}", token=reported.tokens["b2"]), 403, "forbidden")
    assert [r["id"] for r in client.get(REPORTS, params={"programID": str(reported.id)}).json()] == [report["id"]]


def test_reports_that_cannot_be_meters_are_refused_naming_the_field(client: AppClient, now: clock.ManualClock) -> None:
    c = paper_community(client, "refusals", start=T0.isoformat())
    other = paper_community(client, "other", start=T0.isoformat(), forecasts=False)
    event = str(_clear(client, c.id)["id"])
    now.current = T0 + 3 * H  # three hours have ended
    ven = ven_token(client, c, "b1")

    def refused(body: dict[str, Any], status: int, slug: str, needle: str, token: str | None = ven) -> None:
        p = assert_problem(client.post(REPORTS, token=token, json=body), status, slug)
        assert needle in json.dumps(p), (needle, p)

    ok = _usage([0.1, 0.2])
    # a reader's token, the admin (a report is a building's), another program, an unknown event
    reader = ven_token(client, c, "b2", scope="read_all")
    refused(_report(c, event, ok), 403, "forbidden", "write_reports", token=reader)
    refused(_report(c, event, ok), 403, "forbidden", "a report is a building's", token="default")
    refused(_report(other, event, ok), 403, "forbidden", "own community")
    refused(_report(c, "999", ok), 404, "not-found", "999")
    # intervals that are not one series of the community's
    gap = _usage([0.1, 0.2])
    gap["intervals"][1]["intervalPeriod"] = {"start": (T0 + 2 * H).isoformat()}
    refused(_report(c, event, gap), 422, "validation", "resources[0].intervals[1].intervalPeriod.start")
    mixed = _usage([0.1, 0.2])
    mixed["intervals"][1]["intervalPeriod"] = {"start": (T0 + H).isoformat(), "duration": "PT30M"}
    refused(_report(c, event, mixed), 422, "validation", "resources[0].intervals[1].intervalPeriod.duration")
    bare = _usage([0.1])
    bare.pop("intervalPeriod")
    refused(_report(c, event, bare), 422, "validation", "resources[0].intervals[0].intervalPeriod")
    refused(_report(c, event, ok, _usage([0.1, 0.2, 0.3])), 422, "validation", "resources[1]")
    no_usage = _usage([0.1])
    no_usage["intervals"][0]["payloads"] = [{"type": "DEMAND", "values": [2.0]}]
    refused(_report(c, event, no_usage), 422, "validation", "resources[0].intervals[0].payloads")
    watts = _report(c, event, ok) | {"payloadDescriptors": [{"payloadType": "USAGE", "units": "WH"}]}
    refused(watts, 422, "validation", "payloadDescriptors[0].units")
    # the meter's own rules, named in the report's terms: an interval that has not ended
    refused(_report(c, event, _usage([0.1, 0.1, 0.1, 0.1])), 422, "validation", "resources[*].intervals[3]")
    refused(_report(c, event, ok) | {"colour": "blue"}, 422, "validation", "colour")
    assert client.get(REPORTS).json() == []  # nothing of it was kept
