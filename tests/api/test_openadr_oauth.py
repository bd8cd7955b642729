"""OpenADR 3's OAuth 2.0 client credentials in process (RFC 6749 §4.4, §5): an agent's VEN client
exchanges its id and secret for a short-lived bearer token that reads its own community's program
and events and nothing else; every refusal is RFC 6749's error code, never cached.  An
independent OAuth client and the ``openadr3`` library use the endpoint against a real server in
tests/integration/test_openadr_server.py."""

from __future__ import annotations

import base64
from datetime import timedelta
from pathlib import Path
from typing import Any

import httpx

import service.domain.oauth as oauth
from service import clock
from service.store import db
from service.store import repository as repo
from service.web.routes.openadr import BASE

from . import clocked
from .clocked import T0
from .support import AppClient, assert_problem, paper_community, sqlite_url

now, client = clocked.now, clocked.client  # the shared clocked fixtures

TOKEN = f"{BASE}/auth/token"
FORM = {"Content-Type": "application/x-www-form-urlencoded"}


def _basic(client_id: str, secret: str) -> dict[str, str]:
    return {"Authorization": "Basic " + base64.b64encode(f"{client_id}:{secret}".encode()).decode(), **FORM}


def _oauth_error(r: httpx.Response, status: int, error: str) -> dict[str, Any]:
    """RFC 6749 §5.2: the status, ``application/json`` with ``error``, never cached."""
    assert r.status_code == status, r.text
    assert r.headers["content-type"].startswith("application/json"), r.headers
    assert r.headers["cache-control"] == "no-store" and r.headers["pragma"] == "no-cache"
    body: dict[str, Any] = r.json()
    assert body["error"] == error and body["error_description"], body
    assert body["status"] == status and body["type"].endswith("oauth-" + error.replace("_", "-"))
    if status == 401:
        assert r.headers["www-authenticate"].startswith("Basic")
    return body


def _rows(path: Path, table: str) -> int:
    engine = db.make_engine(sqlite_url(path))
    try:
        with db.make_session_factory(engine)() as session:
            return repo.row_counts(session)[table]
    finally:
        engine.dispose()


def test_a_ven_client_gets_a_token_that_reads_its_own_program_and_events_only(
    client: AppClient, now: clock.ManualClock, db_path: Path
) -> None:
    elm = paper_community(client, "Elm Street", start=T0.isoformat())
    oak = paper_community(client, "Oak Lane", start=T0.isoformat())
    for c in (elm, oak):
        assert client.post("/clear", json={"community_id": c.id}).status_code == 200
    b1, b2 = elm.tokens["b1"], elm.tokens["b2"]
    ven = f"/communities/{elm.id}/agents/{elm.agents['b1']}/ven-client"
    # another building of the same community may not issue b1's credentials
    assert_problem(client.post(ven, token=b2), 403, "forbidden")
    issued = client.post(ven, token=b1)
    assert issued.status_code == 201, issued.text
    cred = issued.json()
    assert (
        cred["scope"] == "read_all write_reports write_subscriptions"
        and cred["token_url"] == f"http://testserver{TOKEN}"
    )
    assert client.get(f"{BASE}/auth/server", token=None).json() == {"tokenURL": cred["token_url"]}

    # client_secret_basic (RFC 6749 §2.3.1), the grant of §4.4.2
    r = client.post(
        TOKEN,
        token=None,
        headers=_basic(cred["client_id"], cred["client_secret"]),
        content=b"grant_type=client_credentials",
    )
    assert r.status_code == 200, r.text
    assert r.headers["cache-control"] == "no-store" and r.headers["pragma"] == "no-cache"
    token = r.json()
    # no scope asked for: all of the client's (RFC 6749 §3.3)
    assert token["token_type"] == "Bearer" and token["expires_in"] == 3600
    assert token["scope"] == "read_all write_reports write_subscriptions"
    access = token["access_token"]
    assert [p["id"] for p in client.get(f"{BASE}/programs", token=access).json()] == [str(elm.id)]
    events = client.get(f"{BASE}/events", token=access).json()
    assert [e["programID"] for e in events] == [str(elm.id)]
    assert client.get(f"{BASE}/events", token=b1).json() == events  # the agent's own view, no more
    assert_problem(client.get(f"{BASE}/programs/{oak.id}", token=access), 403, "forbidden")
    # the token is for the OpenADR routes only: not the service's own, reads or writes
    body = assert_problem(client.get(f"/communities/{elm.id}", token=access), 403, "forbidden")
    assert "OpenADR 3 routes only" in body["detail"]
    assert_problem(client.post("/clear", json={"community_id": elm.id}, token=access), 403, "forbidden")
    assert_problem(client.post(ven, token=access), 403, "forbidden")

    # client_secret_post, with the scope asked for
    form = {
        "grant_type": "client_credentials",
        "client_id": cred["client_id"],
        "client_secret": cred["client_secret"],
        "scope": "read_all",
    }
    second = client.post(TOKEN, token=None, data=form)
    assert second.status_code == 200 and second.json()["access_token"] != access

    # short-lived: after expires_in the token is refused, and a new one is issued
    now.advance(timedelta(seconds=3600))
    body = assert_problem(client.get(f"{BASE}/events", token=access), 401, "unauthorized")
    assert "expired" in body["detail"]
    assert _rows(db_path, "ven_access_token") == 2
    third = client.post(TOKEN, token=None, data=form).json()["access_token"]
    assert _rows(db_path, "ven_access_token") == 1  # the client's expired tokens are removed as it gets a new one
    assert client.get(f"{BASE}/events", token=third).status_code == 200

    # new credentials: the old secret and every token of the old client stop working
    renewed = client.post(ven).json()  # the admin may issue them too
    assert renewed["client_id"] != cred["client_id"]
    _oauth_error(client.post(TOKEN, token=None, data=form), 401, "invalid_client")
    assert_problem(client.get(f"{BASE}/events", token=third), 401, "unauthorized")
    # removed: its tokens stop working; removing it again is 404
    fresh = {**form, "client_id": renewed["client_id"], "client_secret": renewed["client_secret"]}
    fourth = client.post(TOKEN, token=None, data=fresh).json()["access_token"]
    assert client.delete(ven, token=b1).status_code == 204
    assert_problem(client.get(f"{BASE}/events", token=fourth), 401, "unauthorized")
    assert_problem(client.delete(ven, token=b1), 404, "not-found")
    # removing the agent removes its client (cascade): nothing is left behind
    client.post(ven, token=b1)
    assert client.delete(f"/communities/{elm.id}/agents/{elm.agents['b1']}", token=b1).status_code == 204
    assert _rows(db_path, "ven_client") == 0


def test_token_requests_that_break_rfc_6749_are_its_errors_naming_the_rule(client: AppClient) -> None:
    elm = paper_community(client, "Elm Street", start=T0.isoformat(), forecasts=False)
    cred = client.post(f"/communities/{elm.id}/agents/{elm.agents['b1']}/ven-client").json()
    cid, secret = cred["client_id"], cred["client_secret"]
    good = {"grant_type": "client_credentials", "client_id": cid, "client_secret": secret}

    # not a form (RFC 6749 §4.4.2): the service's 415, naming what the route reads
    body = assert_problem(client.post(TOKEN, token=None, json=good), 415, "unsupported-media-type")
    assert body["accepted"] == ["application/x-www-form-urlencoded"]
    assert "Content-Type: application/json" not in body["detail"]
    _oauth_error(client.post(TOKEN, token=None, data={**good, "grant_type": ""}), 400, "invalid_request")
    body = _oauth_error(
        client.post(TOKEN, token=None, data={**good, "grant_type": "password"}), 400, "unsupported_grant_type"
    )
    assert "'password'" in body["error_description"]
    _oauth_error(client.post(TOKEN, token=None, data={**good, "client_secret": "wrong"}), 401, "invalid_client")
    _oauth_error(client.post(TOKEN, token=None, data={**good, "client_id": "ven-0-unknown"}), 401, "invalid_client")
    _oauth_error(client.post(TOKEN, token=None, data={"grant_type": "client_credentials"}), 401, "invalid_client")
    # Basic with a wrong secret, Basic that is not base64, and two ways of authenticating at once
    _oauth_error(
        client.post(TOKEN, token=None, headers=_basic(cid, "wrong"), content=b"grant_type=client_credentials"),
        401,
        "invalid_client",
    )
    bad = {"Authorization": "Basic not-base64!", **FORM}
    _oauth_error(
        client.post(TOKEN, token=None, headers=bad, content=b"grant_type=client_credentials"), 401, "invalid_client"
    )
    both = client.post(
        TOKEN,
        token=None,
        headers=_basic(cid, secret),
        content=f"grant_type=client_credentials&client_secret={secret}".encode(),
    )
    assert "twice" in _oauth_error(both, 400, "invalid_request")["error_description"]
    # §3.2: a parameter given twice
    twice = client.post(
        TOKEN, token=None, headers=FORM, content=b"grant_type=client_credentials&grant_type=client_credentials"
    )
    assert "more than once" in _oauth_error(twice, 400, "invalid_request")["error_description"]
    # scopes: one of the specification this VTN does not grant names why; an unknown one the offer
    body = _oauth_error(
        client.post(TOKEN, token=None, data={**good, "scope": "read_all write_vens"}), 400, "invalid_scope"
    )
    assert "VEN objects are not implemented" in body["error_description"]
    body = _oauth_error(client.post(TOKEN, token=None, data={**good, "scope": "everything"}), 400, "invalid_scope")
    assert "read_all, write_reports, write_subscriptions" in body["error_description"]
    # and the right request still works
    assert client.post(TOKEN, token=None, data=good).status_code == 200


def test_the_workers_tick_removes_every_clients_expired_tokens_and_keeps_the_live_ones(
    client: AppClient, now: clock.ManualClock, db_path: Path
) -> None:
    """A VEN that never asks for a new token does not keep its expired ones: the worker's periodic
    task (oauth.purge_expired) removes them, whoever's they are, and nothing that still works."""
    elm = paper_community(client, "Elm Street", start=T0.isoformat())
    creds = [client.post(f"/communities/{elm.id}/agents/{elm.agents[b]}/ven-client").json() for b in ("b1", "b2")]

    def token(cred: dict[str, Any]) -> str:
        form = {
            "grant_type": "client_credentials",
            "client_id": cred["client_id"],
            "client_secret": cred["client_secret"],
        }
        r = client.post(TOKEN, token=None, data=form)
        assert r.status_code == 200, r.text
        return str(r.json()["access_token"])

    old = token(creds[0])
    now.advance(timedelta(seconds=1800))
    live = token(creds[1])
    now.advance(timedelta(seconds=1800))  # the first has expired, the second has half its life left
    engine = db.make_engine(sqlite_url(db_path))
    try:
        assert oauth.purge_expired(db.make_session_factory(engine)) == 1
        assert oauth.purge_expired(db.make_session_factory(engine)) == 0
    finally:
        engine.dispose()
    assert _rows(db_path, "ven_access_token") == 1
    assert client.get(f"{BASE}/events", token=live).status_code == 200
    assert_problem(client.get(f"{BASE}/events", token=old), 401, "unauthorized")
