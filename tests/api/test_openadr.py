"""The OpenADR 3 VTN subset in process: who sees which program and event, the spec's paging
bounds as problems, and the events of a community as exactly its stitched price curve."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta

from service.web.routes.openadr import BASE

from .support import (
    AppClient,
    assert_problem,
    create_community,
    paper_agent,
    paper_community,
    paper_supply,
    register,
)

T0 = datetime(2027, 6, 1, tzinfo=UTC)  # ahead of the session's clock: every price is the latest run's
H = timedelta(hours=1)


def _iso(t: datetime) -> str:
    return t.isoformat().replace("+00:00", "Z")


def test_programs_and_events_are_visible_to_the_admin_and_to_a_communitys_own_agents(client: AppClient) -> None:
    a = paper_community(client, "Elm Street", start=_iso(T0))
    b = paper_community(client, "Oak Lane", start=_iso(T0), currency="AUD")
    for c in (a, b):
        assert client.post("/clear", json={"community_id": c.id}).status_code == 200
    programs = client.get(f"{BASE}/programs").json()
    assert [(p["id"], p["programName"]) for p in programs] == [(str(a.id), "Elm Street"), (str(b.id), "Oak Lane")]
    assert programs[1]["payloadDescriptors"] == [
        {"objectType": "EVENT_PAYLOAD_DESCRIPTOR", "payloadType": "PRICE", "units": "KWH", "currency": "AUD"}
    ]
    assert [e["programID"] for e in client.get(f"{BASE}/events").json()] == [str(a.id), str(b.id)]

    agent = a.tokens["b1"]
    assert [p["id"] for p in client.get(f"{BASE}/programs", token=agent).json()] == [str(a.id)]
    assert [e["programID"] for e in client.get(f"{BASE}/events", token=agent).json()] == [str(a.id)]
    assert client.get(f"{BASE}/programs/{a.id}", token=agent).json()["id"] == str(a.id)
    # another community's program, events or event: 403, whether or not it exists
    assert_problem(client.get(f"{BASE}/programs/{b.id}", token=agent), 403, "forbidden")
    assert_problem(client.get(f"{BASE}/programs/999", token=agent), 403, "forbidden")
    assert_problem(client.get(f"{BASE}/events", params={"programID": str(b.id)}, token=agent), 403, "forbidden")
    b_event = client.get(f"{BASE}/events", params={"programID": str(b.id)}).json()[0]["id"]
    assert_problem(client.get(f"{BASE}/events/{b_event}", token=agent), 403, "forbidden")
    # no token: 401; the enrollment key only registers agents: 403
    assert_problem(client.get(f"{BASE}/programs", token=None), 401, "unauthorized")
    assert_problem(client.get(f"{BASE}/events", token=a.enrollment_key), 403, "forbidden")
    # the admin: an unknown program is 404, an unknown programID filters to nothing
    assert_problem(client.get(f"{BASE}/programs/999"), 404, "not-found")
    assert_problem(client.get(f"{BASE}/programs/program-999"), 404, "not-found")
    assert client.get(f"{BASE}/events", params={"programID": "program-999"}).json() == []


def test_paging_follows_the_specification_and_bad_values_are_problems_naming_the_parameter(client: AppClient) -> None:
    cs = [create_community(client, f"c{k}") for k in range(3)]
    ids = [str(c.id) for c in cs]
    assert [p["id"] for p in client.get(f"{BASE}/programs", params={"skip": 1, "limit": 1}).json()] == ids[1:2]
    assert client.get(f"{BASE}/programs", params={"limit": 0}).json() == []
    # read-only: the specification's writes are not served
    r = client.post(f"{BASE}/programs", json={"programName": "x"})
    assert_problem(r, 405, "method-not-allowed")
    assert "POST" not in r.headers["allow"]
    for params, name in (({"limit": 51}, "limit"), ({"skip": -1}, "skip"), ({"limit": "many"}, "limit")):
        for path in ("/programs", "/events"):
            body = assert_problem(client.get(BASE + path, params=params), 422, "validation")
            assert body["detail"].startswith(f"query.{name}:"), body


def test_the_events_are_the_stitched_price_curve_without_overlap(client: AppClient) -> None:
    """Two overlapping windows cleared one after the other (both ahead): the later run's prices
    win where they overlap, so run 1's event keeps its first three hours and run 2's has all
    six; together they are GET …/prices, interval by interval."""
    c = create_community(client, "Elm Street", start=_iso(T0))
    for name in ("b1", "b2", "b3"):
        aid = register(client, c, paper_agent(name))
        series = {"start": _iso(T0), "resolution": "PT1H", "unit": "kWh", "values": paper_supply(name) * 2}
        r = client.put(f"/communities/{c.id}/agents/{aid}/forecast", json=series, token=c.tokens[name])
        assert r.status_code == 200, r.text
    first = client.post("/clear", json={"community_id": c.id, "start": _iso(T0), "end": _iso(T0 + 6 * H)}).json()
    second = client.post(
        "/clear", json={"community_id": c.id, "start": _iso(T0 + 3 * H), "end": _iso(T0 + 9 * H)}
    ).json()
    assert first["status"] == second["status"] == "succeeded"

    events = client.get(f"{BASE}/events", params={"programID": str(c.id)}).json()
    assert [e["id"] for e in events] == [str(first["id"]), str(second["id"])]
    assert [i["id"] for i in events[0]["intervals"]] == [0, 1, 2]
    assert [i["id"] for i in events[1]["intervals"]] == [0, 1, 2, 3, 4, 5]
    # run 1 changed when run 2 took its last three hours over
    assert events[0]["modificationDateTime"] == second["finished_at"].replace("+00:00", "Z")
    assert client.get(f"{BASE}/events/{first['id']}").json() == events[0]

    stitched = [(i["intervalPeriod"]["start"], i["payloads"][0]["values"][0]) for e in events for i in e["intervals"]]
    curve = client.get(f"/communities/{c.id}/prices", params={"from": _iso(T0), "to": _iso(T0 + 9 * H)}).json()
    assert stitched == [(p["start"].replace("+00:00", "Z"), p["price"]) for p in curve["intervals"]]
    assert len({start for start, _ in stitched}) == 9  # no interval in two events
