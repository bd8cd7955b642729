"""The OpenADR 3 programs and PRICE events of a real server, read by an independent OpenADR 3
client library (``openadr3`` from PyPI, not our code): its parsed prices, interval starts and
durations are those of the runs read through our own API.  On SQLite only: the subject is the
protocol, and the runs' times on PostgreSQL are read back in tests/integration/test_operation_server.py."""

from __future__ import annotations

from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import httpx
import pytest
from openadr3 import Event, OpenADRClient, Program
from openadr3.entities.models import EventPayloadDescriptor, ReportPayloadDescriptor

from service.web.routes.openadr import BASE

from .server import PAPER_AGENTS, THREAD_SOLVES, Server, running_server

ADMIN = "openadr-admin-token"
T0 = datetime(2027, 6, 1, tzinfo=UTC)  # ahead of the session's clock

#: the OpenADR 3.0 specification's property names of a program and an event: we send no other
PROGRAM_FIELDS = {
    "id",
    "createdDateTime",
    "modificationDateTime",
    "objectType",
    "programName",
    "programLongName",
    "retailerName",
    "retailerLongName",
    "programType",
    "country",
    "principalSubdivision",
    "timeZoneOffset",
    "intervalPeriod",
    "programDescriptions",
    "bindingEvents",
    "localPrice",
    "payloadDescriptors",
    "targets",
}
EVENT_FIELDS = {
    "id",
    "createdDateTime",
    "modificationDateTime",
    "objectType",
    "programID",
    "eventName",
    "priority",
    "targets",
    "reportDescriptors",
    "payloadDescriptors",
    "intervalPeriod",
    "intervals",
}


@pytest.fixture
def server(tmp_path: Path) -> Iterator[Server]:
    with running_server(tmp_path / "microclear.sqlite3", admin_token=ADMIN, cwd=tmp_path, **THREAD_SOLVES) as s:
        yield s


def _ok(r: httpx.Response, status: int = 200) -> Any:
    assert r.status_code == status, r.text
    return r.json()


def _community(c: httpx.Client, name: str, resolution: str, currency: str) -> tuple[int, str]:
    """The paper's three buildings in a community on ``resolution`` from T0, with 12 intervals of
    PV; its id and b1's token."""
    body = {"name": name, "horizon": 6, "price_threshold": 20.0, "start": T0.isoformat()}
    community = _ok(c.post("/communities", json=body | {"resolution": resolution, "currency": currency}), 201)
    cid, tokens = community["id"], {}
    for a in PAPER_AGENTS:
        agent = {k: a[k] for k in ("name", "A", "B", "H", "R", "x0", "q")}
        key = {"Authorization": f"Bearer {community['enrollment_key']}"}
        created = _ok(c.post(f"/communities/{cid}/agents", json=agent, headers=key), 201)
        tokens[a["name"]] = created["token"]
        series = {"start": T0.isoformat(), "resolution": resolution, "unit": "kWh", "values": a["supply"] * 2}
        own = {"Authorization": f"Bearer {created['token']}"}
        _ok(c.put(f"/communities/{cid}/agents/{created['id']}/forecast", json=series, headers=own))
    return cid, tokens["b1"]


def _clear(c: httpx.Client, cid: int, start: datetime, end: datetime) -> dict[str, Any]:
    run = _ok(c.post("/clear", json={"community_id": cid, "start": start.isoformat(), "end": end.isoformat()}))
    assert run["status"] == "succeeded"
    out: dict[str, Any] = _ok(c.get(f"/clearings/{run['id']}"))
    return out


def _event(d: EventPayloadDescriptor | ReportPayloadDescriptor) -> EventPayloadDescriptor:
    """A program's payload descriptor: an event's (a price has a currency), never a report's."""
    assert isinstance(d, EventPayloadDescriptor), d
    return d


def _at(text: str) -> datetime:
    return datetime.fromisoformat(text)


def _prices(event: Event) -> list[tuple[datetime, timedelta, float]]:
    """(start, duration, price) of each interval, as the library resolves them."""
    out = []
    for interval in event.resolved_intervals():
        period = interval.interval_period
        assert period is not None and period.start is not None and period.duration is not None
        (payload,) = interval.payloads
        assert payload.type == "PRICE"
        (price,) = payload.values  # the library reads a PRICE as a Decimal of the JSON text: exact
        out.append((datetime.fromisoformat(period.start.isoformat()), period.duration.as_timedelta(), float(price)))
    return out


def test_an_openadr3_client_reads_the_communities_as_programs_and_their_prices_as_events(server: Server) -> None:
    h, q = timedelta(hours=1), timedelta(minutes=15)
    with server.client(ADMIN) as c:
        elm, elm_agent = _community(c, "Elm Street", "PT1H", "EUR")
        oak, _ = _community(c, "Oak Lane", "PT15M", "AUD")
        # two overlapping day-ahead windows: the later run's prices hold where they overlap
        first = _clear(c, elm, T0, T0 + 6 * h)
        second = _clear(c, elm, T0 + 3 * h, T0 + 9 * h)
        quarter = _clear(c, oak, T0, T0 + 6 * q)
        curve = _ok(
            c.get(f"/communities/{elm}/prices", params={"from": T0.isoformat(), "to": (T0 + 9 * h).isoformat()})
        )

    with OpenADRClient(server.base_url + BASE, token=ADMIN) as vtn:
        programs = vtn.programs()
        assert all(isinstance(p, Program) for p in programs)
        assert [(p.id, p.program_name) for p in programs] == [(str(elm), "Elm Street"), (str(oak), "Oak Lane")]
        descriptors = {
            p.id: [(d.payload_type, d.units, _event(d).currency) for d in p.payload_descriptors or []] for p in programs
        }
        assert descriptors == {str(elm): [("PRICE", "KWH", "EUR")], str(oak): [("PRICE", "KWH", "AUD")]}
        assert vtn.program(str(oak)).interval_period.duration.as_timedelta() == q  # type: ignore[union-attr]

        events = vtn.events(programID=str(elm))
        assert [(e.id, e.program_id) for e in events] == [(str(first["id"]), str(elm)), (str(second["id"]), str(elm))]
        for e in events:
            assert [(d.payload_type, d.units, d.currency) for d in e.payload_descriptors or []] == [
                ("PRICE", "KWH", "EUR")
            ]
        # run 1 keeps the three hours run 2 did not clear again; run 2 has its six
        expected = [(_at(i["start"]), h, i["price"]) for i in first["intervals"][:3]]
        assert _prices(events[0]) == expected
        assert _prices(events[1]) == [(_at(i["start"]), h, i["price"]) for i in second["intervals"]]
        # together: the price curve, each interval once
        stitched = _prices(events[0]) + _prices(events[1])
        assert [(s, p) for s, _, p in stitched] == [(_at(i["start"]), i["price"]) for i in curve["intervals"]]
        assert vtn.event(str(second["id"])).id == str(second["id"])
        # a page of one, after one
        assert [e.id for e in vtn.events(programID=str(elm), skip=1, limit=1)] == [str(second["id"])]

        (oak_event,) = vtn.events(programID=str(oak))
        assert _prices(oak_event) == [(_at(i["start"]), q, i["price"]) for i in quarter["intervals"]]
        assert [e.id for e in vtn.events()] == [str(first["id"]), str(second["id"]), str(oak_event.id)]

        # the wire format: the specification's field names and nothing else
        for raw in vtn.get_programs().json():
            assert set(raw) <= PROGRAM_FIELDS, set(raw) - PROGRAM_FIELDS
        for raw in vtn.get_events().json():
            assert set(raw) <= EVENT_FIELDS, set(raw) - EVENT_FIELDS
            assert raw["objectType"] == "EVENT" and raw["intervalPeriod"]["duration"] in ("PT1H", "PT15M")

    # an agent's token: its own community only
    with OpenADRClient(server.base_url + BASE, token=elm_agent) as vtn:
        assert [p.id for p in vtn.programs()] == [str(elm)]
        assert [e.id for e in vtn.events()] == [str(first["id"]), str(second["id"])]
        forbidden = vtn.get_events(programID=str(oak))
        assert forbidden.status_code == 403 and forbidden.headers["content-type"].startswith("application/problem+json")
        assert vtn.get_program_by_id(str(oak)).status_code == 403
