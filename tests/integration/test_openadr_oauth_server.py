"""VENs connect to a real server the way the OpenADR 3 specification says, with OAuth 2.0 client
credentials, through independent libraries only: ``requests-oauthlib`` (RFC 6749's client, the one
``openadr3-client`` uses) fetches the token and ``openadr3`` reads the events with it; then
``openadr3-client`` itself (ElaadNL's VEN library, Python ≥ 3.12, run by a second interpreter in a
venv of its own) connects through the token endpoint and reads the same prices, and subscribes
to its program with a callback it serves, which the server's worker POSTs the run's new event to."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import httpx
import pytest
from oauthlib.oauth2 import BackendApplicationClient, InvalidClientError, InvalidScopeError
from openadr3 import OpenADRClient
from requests_oauthlib import OAuth2Session

from service.web.routes.openadr import BASE

from .server import PAPER_AGENTS, ROOT, THREAD_SOLVES, Clock, Server, register_paper_agents, running_server

ADMIN = "openadr-oauth-admin-token"
T0 = datetime(2027, 6, 1, tzinfo=UTC)  # ahead of the session's clock: every price is firm
H = timedelta(hours=1)
#: the pins of the second interpreter's venv (openadr3-client and what it needs)
VEN_REQUIREMENTS = ROOT / "requirements" / "ven-py312.txt"


@pytest.fixture(scope="module")
def clock(tmp_path_factory: pytest.TempPathFactory) -> Clock:
    """The server's clock, two hours before T0 (every price cleared is firm) until a test reports
    usage of intervals that have ended."""
    return Clock(tmp_path_factory.mktemp("openadr-clock") / "now", T0 - 2 * H)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory, clock: Clock) -> Iterator[Server]:
    """One server for this file: each test makes its own community and reads through one of its
    buildings' VEN client, which sees that community only."""
    tmp = tmp_path_factory.mktemp("openadr-oauth")
    # the worker's periodic task (which sends subscriptions' notifications) every half second
    env = {"MICROCLEAR_SCHEDULE_TICK_SECONDS": "0.5", "MICROCLEAR_CLOCK": f"file:{clock.path}", **THREAD_SOLVES}
    with running_server(tmp / "microclear.sqlite3", admin_token=ADMIN, cwd=tmp, **env) as s:
        yield s


def _ok(r: httpx.Response, status: int = 200) -> Any:
    assert r.status_code == status, r.text
    return r.json()


def _cleared_community(c: httpx.Client, name: str, *, clear: bool = True) -> tuple[int, dict[str, Any], dict[str, Any]]:
    """The paper's community on hourly intervals from T0, cleared once (unless not ``clear``): its
    id, the run (empty when not cleared), and b1's new VEN client credentials (issued with b1's own
    token)."""
    body = {"name": name, "horizon": 6, "price_threshold": 20.0, "start": T0.isoformat(), "resolution": "PT1H"}
    community = _ok(c.post("/communities", json=body), 201)
    cid = community["id"]
    agents = register_paper_agents(c, cid, community["enrollment_key"])
    for a in PAPER_AGENTS:
        aid, token = agents[a["name"]]
        series = {"start": T0.isoformat(), "resolution": "PT1H", "unit": "kWh", "values": a["supply"] * 2}
        own = {"Authorization": f"Bearer {token}"}
        _ok(c.put(f"/communities/{cid}/agents/{aid}/forecast", json=series, headers=own))
    aid, token = agents["b1"]
    credentials = _ok(
        c.post(f"/communities/{cid}/agents/{aid}/ven-client", headers={"Authorization": f"Bearer {token}"}), 201
    )
    return cid, _clear(c, cid) if clear else {}, credentials


def _clear(c: httpx.Client, cid: int) -> dict[str, Any]:
    """The community's first six hours cleared: the run as GET /clearings/{id} reads it."""
    window = {"start": T0.isoformat(), "end": (T0 + 6 * H).isoformat()}
    run = _ok(c.post("/clear", json={"community_id": cid, **window}))
    assert run["status"] == "succeeded"
    out: dict[str, Any] = _ok(c.get(f"/clearings/{run['id']}"))
    return out


def _prices(run: dict[str, Any]) -> list[tuple[str, float]]:
    return [(datetime.fromisoformat(i["start"]).astimezone(UTC).isoformat(), i["price"]) for i in run["intervals"]]


def test_an_oauth_client_fetches_a_ven_token_that_an_openadr3_client_reads_events_with(
    server: Server, monkeypatch: pytest.MonkeyPatch
) -> None:
    # oauthlib refuses plain HTTP unless told: the test talks to the server over loopback
    monkeypatch.setenv("OAUTHLIB_INSECURE_TRANSPORT", "1")
    with server.client(ADMIN) as c:
        cid, run, cred = _cleared_community(c, "Elm Street")
    assert cred["token_url"] == server.base_url + BASE + "/auth/token"

    # client_secret_basic, the library's default (RFC 6749 §2.3.1)
    session = OAuth2Session(client=BackendApplicationClient(client_id=cred["client_id"], scope=["read_all"]))
    token = session.fetch_token(cred["token_url"], client_secret=cred["client_secret"], timeout=30)
    assert token["token_type"] == "Bearer" and token["scope"] == ["read_all"] and token["expires_in"] == 3600
    # client_secret_post: the id and secret in the form body
    posted = OAuth2Session(client=BackendApplicationClient(client_id=cred["client_id"])).fetch_token(
        cred["token_url"], client_secret=cred["client_secret"], include_client_id=True, timeout=30
    )
    assert posted["access_token"] != token["access_token"]

    with OpenADRClient(server.base_url + BASE, token=token["access_token"]) as vtn:
        assert [p.id for p in vtn.programs()] == [str(cid)]
        (event,) = vtn.events()
        assert event.id == str(run["id"]) and event.program_id == str(cid)
        prices = [
            (i.interval_period.start.astimezone(UTC).isoformat(), float(i.payloads[0].values[0]))  # type: ignore[union-attr]
            for i in event.resolved_intervals()
        ]
        assert prices == _prices(run)

    # the library reads RFC 6749's errors as its own exceptions: a wrong secret, a scope not granted
    with pytest.raises(InvalidClientError):
        OAuth2Session(client=BackendApplicationClient(client_id=cred["client_id"])).fetch_token(
            cred["token_url"], client_secret="not-the-secret", timeout=30
        )
    with pytest.raises(InvalidScopeError):
        OAuth2Session(client=BackendApplicationClient(client_id=cred["client_id"], scope=["write_vens"])).fetch_token(
            cred["token_url"], client_secret=cred["client_secret"], timeout=30
        )


def _second_python() -> Path | None:
    """An interpreter ≥ 3.12 on this machine besides the one running the tests (on PATH, or one
    of pyenv's), or None."""
    if sys.version_info >= (3, 12):
        return Path(sys.executable)
    pyenv = Path(os.environ.get("PYENV_ROOT", Path.home() / ".pyenv")) / "versions"
    candidates = [Path(p) for name in ("python3.13", "python3.12") for p in _on_path(name)]
    candidates += sorted(pyenv.glob("3.1[2-9]*/bin/python3"), reverse=True)
    for python in candidates:
        probe = subprocess.run(
            [str(python), "-c", "import sys, venv; print(sys.version_info >= (3, 12))"],
            capture_output=True,
            text=True,
            check=False,
        )
        if probe.returncode == 0 and probe.stdout.strip() == "True":
            return python
    return None


def _on_path(name: str) -> list[str]:
    return [str(Path(d) / name) for d in os.environ.get("PATH", "").split(os.pathsep) if (Path(d) / name).is_file()]


def _ven_venv(python: Path) -> Path:
    """A venv of ``python`` with :data:`VEN_REQUIREMENTS` installed (kept under .venv, made again
    when the pins change): its interpreter."""
    pins = VEN_REQUIREMENTS.read_bytes()
    home = ROOT / ".venv" / "openadr3-client-py312"
    stamp = home / "installed.sha256"
    digest = hashlib.sha256(pins + str(python).encode()).hexdigest()
    interpreter = home / "bin" / "python"
    if stamp.exists() and stamp.read_text() == digest and interpreter.exists():
        return interpreter
    subprocess.run([str(python), "-m", "venv", "--clear", str(home)], check=True, capture_output=True)
    installed = subprocess.run(
        [str(interpreter), "-m", "pip", "install", "-q", "--disable-pip-version-check", "-r", str(VEN_REQUIREMENTS)],
        capture_output=True,
        text=True,
        check=False,
    )
    assert installed.returncode == 0, installed.stderr[-2000:]
    stamp.write_text(digest)
    return interpreter


def _ven_interpreter() -> Path:
    """The interpreter of the openadr3-client venv; the test is skipped, saying why, without one."""
    python = _second_python()
    if python is None:
        pytest.skip("openadr3-client needs Python >= 3.12 and this machine has none besides " + sys.version.split()[0])
    return _ven_venv(python)


def _ven_env() -> dict[str, str]:
    """The environment of a VEN script: oauthlib refuses plain HTTP unless told (loopback only here)."""
    return {**os.environ, "OAUTHLIB_INSECURE_TRANSPORT": "1"}


def _run_ven(interpreter: Path, script: str, *args: str) -> str:
    """``script`` run by the VEN's interpreter with ``args``: its standard output (it must succeed)."""
    out = subprocess.run(
        [str(interpreter), "-c", script, *args],
        capture_output=True,
        text=True,
        env=_ven_env(),
        timeout=120,
        check=False,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout


#: run by the second interpreter: openadr3-client's VEN, through the token endpoint, reads the events
VEN_SCRIPT = """
import json, sys
from openadr3_client.ven.http_factory import VirtualEndNodeHttpClientFactory
from openadr3_client.version import OADRVersion

base, client_id, secret, token_url = sys.argv[1:5]
ven = VirtualEndNodeHttpClientFactory.create_http_ven_client(
    vtn_base_url=base, client_id=client_id, client_secret=secret, token_url=token_url,
    scopes=["read_all"], allow_insecure_http=True, version=OADRVersion.OADR_301,
)
events = ven.events.get_events(target=None, pagination=None, program_id=None)
print(json.dumps([
    {"id": e.id, "programID": e.program_id,
     "intervals": [[str(i.interval_period.start), float(i.payloads[0].values[0])] for i in e.intervals]}
    for e in events
]))
"""


def test_openadr3_client_connects_with_client_credentials_and_reads_the_prices(server: Server) -> None:
    interpreter = _ven_interpreter()
    with server.client(ADMIN) as c:
        cid, run, cred = _cleared_community(c, "Oak Lane")
    args = [server.base_url + BASE, cred["client_id"], cred["client_secret"], cred["token_url"]]
    out = _run_ven(interpreter, VEN_SCRIPT, *args)
    (event,) = json.loads(out)
    assert event["id"] == str(run["id"]) and event["programID"] == str(cid)
    # the library resolves each interval's own start (the event's intervals carry them)
    starts = [datetime.fromisoformat(s).astimezone(UTC).isoformat() for s, _ in event["intervals"]]
    assert list(zip(starts, [p for _, p in event["intervals"]], strict=True)) == _prices(run)


#: run by the second interpreter: openadr3-client's VEN subscribes to its program's events with a
#: callback it serves itself, then waits for the notification and reads its event with the
#: library's own model
SUBSCRIBER_SCRIPT = """
import json, sys, threading
from http.server import BaseHTTPRequestHandler, HTTPServer
from openadr3_client.ven.http_factory import VirtualEndNodeHttpClientFactory
from openadr3_client.version import OADRVersion
from openadr3_client.oadr301.models.event.event import ExistingEvent
from openadr3_client.oadr301.models.subscriptions.subscription import (
    NewSubscription, Object, ObjectOperation, Operation,
)

base, client_id, secret, token_url, program = sys.argv[1:6]
received = []
done = threading.Event()

class Callback(BaseHTTPRequestHandler):
    def do_POST(self):
        body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
        received.append((self.headers.get("Authorization"), body))
        self.send_response(204)
        self.end_headers()
        done.set()
    def log_message(self, *args):
        pass

server = HTTPServer(("127.0.0.1", 0), Callback)
threading.Thread(target=server.serve_forever, daemon=True).start()
ven = VirtualEndNodeHttpClientFactory.create_http_ven_client(
    vtn_base_url=base, client_id=client_id, client_secret=secret, token_url=token_url,
    scopes=["read_all", "write_subscriptions"], allow_insecure_http=True, version=OADRVersion.OADR_301,
)
callback = ObjectOperation(
    objects=(Object.EVENT,), operations=(Operation.POST, Operation.PUT),
    callback_url=f"http://127.0.0.1:{server.server_address[1]}/openadr", bearer_token="callback-secret",
)
created = ven.subscriptions.create_subscription(
    NewSubscription(client_name="b1-ems", program_id=program, object_operations=(callback,))
)
print("subscribed", created.id, flush=True)
if not done.wait(90):
    sys.exit("no notification within 90 s")
auth, note = received[0]
event = ExistingEvent.model_validate(note["object"])
listed = [s.id for s in ven.subscriptions.get_subscriptions(None, None, program, None, None)]
print(json.dumps({
    "authorization": auth, "objectType": note["objectType"], "operation": note["operation"],
    "subscriptions": listed, "id": event.id, "programID": event.program_id,
    "intervals": [[str(i.interval_period.start), float(i.payloads[0].values[0])] for i in event.intervals],
}))
"""


def test_openadr3_client_subscribes_and_its_callback_gets_the_new_event(server: Server) -> None:
    interpreter = _ven_interpreter()
    with server.client(ADMIN) as c:
        cid, _, cred = _cleared_community(c, "Birch Row", clear=False)
        args = [server.base_url + BASE, cred["client_id"], cred["client_secret"], cred["token_url"], str(cid)]
        with subprocess.Popen(
            [str(interpreter), "-c", SUBSCRIBER_SCRIPT, *args],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=_ven_env(),
        ) as ven:
            assert ven.stdout is not None and ven.stderr is not None
            line = ven.stdout.readline()
            assert line.startswith("subscribed "), line + ven.stderr.read()[-3000:]
            run = _clear(c, cid)  # the run's event is new: a POST notification to the callback
            out, err = ven.communicate(timeout=120)
        assert ven.returncode == 0, err[-3000:]
    note = json.loads(out)
    assert note["authorization"] == "Bearer callback-secret"
    assert (note["objectType"], note["operation"]) == ("EVENT", "POST")
    assert note["subscriptions"] == [line.split()[1]]
    assert (note["id"], note["programID"]) == (str(run["id"]), str(cid))
    starts = [datetime.fromisoformat(s).astimezone(UTC).isoformat() for s, _ in note["intervals"]]
    assert list(zip(starts, [p for _, p in note["intervals"]], strict=True)) == _prices(run)


#: run by the second interpreter: openadr3-client's VEN reports its building's usage on an event
REPORTER_SCRIPT = """
import json, sys
from datetime import datetime, timedelta
from openadr3_client.ven.http_factory import VirtualEndNodeHttpClientFactory
from openadr3_client.version import OADRVersion
from openadr3_client._models.common.interval import Interval
from openadr3_client._models.common.interval_period import IntervalPeriod
from openadr3_client.oadr301.models.report.report import NewReport, ReportResource
from openadr3_client.oadr301.models.report.report_payload import ReportPayload, ReportPayloadType

base, client_id, secret, token_url, program, event, start = sys.argv[1:8]
usage = json.loads(sys.argv[8])
ven = VirtualEndNodeHttpClientFactory.create_http_ven_client(
    vtn_base_url=base, client_id=client_id, client_secret=secret, token_url=token_url,
    scopes=["read_all", "write_reports"], allow_insecure_http=True, version=OADRVersion.OADR_301,
)
resource = ReportResource(
    resource_name="main-meter",
    interval_period=IntervalPeriod(start=datetime.fromisoformat(start), duration=timedelta(hours=1)),
    intervals=tuple(
        Interval(id=k, payloads=(ReportPayload(type=ReportPayloadType.USAGE, values=(v,)),))
        for k, v in enumerate(usage)
    ),
)
created = ven.reports.create_report(
    NewReport(program_id=program, event_id=event, client_name="b1-ems", resources=(resource,))
)
print(json.dumps({"id": created.id, "eventID": created.event_id}))
"""


def test_openadr3_client_reports_usage_that_becomes_the_buildings_meters(server: Server, clock: Clock) -> None:
    interpreter = _ven_interpreter()
    usage = [0.5, 0.25, -0.125]  # kWh used in the first three hours (the last: exported)
    with server.client(ADMIN) as c:
        cid, run, cred = _cleared_community(c, "Aspen Court")
        clock.set(T0 + 7 * H)  # the hours reported on have ended
        try:
            _report_with_openadr3_client(c, interpreter, server, cid, run, cred, usage)
        finally:
            clock.set(T0 - 2 * H)  # as the file's other tests expect it


def _report_with_openadr3_client(
    c: httpx.Client,
    interpreter: Path,
    server: Server,
    cid: int,
    run: dict[str, Any],
    cred: dict[str, Any],
    usage: list[float],
) -> None:
    """openadr3-client's VEN reports ``usage`` on the run's event; it becomes b1's meters and
    the statement's imbalance lines."""
    args = [server.base_url + BASE, cred["client_id"], cred["client_secret"], cred["token_url"], str(cid)]
    out = _run_ven(interpreter, REPORTER_SCRIPT, *args, str(run["id"]), T0.isoformat(), json.dumps(usage))
    created = json.loads(out)
    assert created["eventID"] == str(run["id"])
    aid = cred["agent_id"]
    (meters,) = _ok(c.get(f"/communities/{cid}/agents/{aid}/metered"))
    assert meters["metered_kwh"] == [-u for u in usage]  # a meter reading > 0 is energy exported
    assert datetime.fromisoformat(meters["start"]) == T0
    statement = _ok(
        c.get(f"/communities/{cid}/statements", params={"from": T0.isoformat(), "to": (T0 + 6 * H).isoformat()})
    )
    assert [row["metered_kwh"] for row in statement["imbalance"]] == [-u for u in usage]
