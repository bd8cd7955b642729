"""``/dashboard/data`` revalidates: an ETag per body, 304 while nothing changed, gzip when accepted
(issue 35), over a real server (on SQLite: the subject is HTTP revalidation, not the database)."""

from __future__ import annotations

import gzip
import json
from pathlib import Path

from .server import PAPER_AGENTS, THREAD_SOLVES, register_paper_agents, running_server

ADMIN = "dashboard-etag-admin"


def test_dashboard_data_answers_304_while_unchanged_and_gzip_when_accepted(tmp_path: Path) -> None:
    database = tmp_path / "microclear.sqlite3"
    with (
        running_server(database, admin_token=ADMIN, cwd=tmp_path, **THREAD_SOLVES) as server,
        server.client(ADMIN) as c,
    ):
        created = c.post("/communities", json={"name": "etag", "horizon": 6, "price_threshold": 20.0})
        cid, key = created.json()["id"], created.json()["enrollment_key"]
        agents = register_paper_agents(c, cid, key)
        for a in PAPER_AGENTS:
            aid, token = agents[a["name"]]
            put = c.put(
                f"/communities/{cid}/agents/{aid}/forecast",
                json={"supply_kwh": a["supply"]},
                headers={"Authorization": f"Bearer {token}"},
            )
            assert put.status_code == 200, put.text
        assert c.post("/clear", json={"community_id": cid}).json()["status"] == "succeeded"
        path = f"/communities/{cid}/dashboard/data"

        plain = c.get(path, headers={"Accept-Encoding": "identity"})
        assert plain.status_code == 200 and "content-encoding" not in plain.headers
        tag = plain.headers["etag"]
        assert tag.startswith('"') and tag.endswith('"') and not tag.startswith("W/")
        assert plain.headers["cache-control"] == "private, no-cache"
        assert {"authorization", "accept-encoding"} <= {v.strip().lower() for v in plain.headers["vary"].split(",")}

        # the same data gzip-compressed, under its own tag; the raw bytes decompress to the same JSON
        with c.stream("GET", path, headers={"Accept-Encoding": "gzip"}) as zipped:
            raw = b"".join(zipped.iter_raw())
            assert zipped.headers["content-encoding"] == "gzip" and zipped.headers["etag"] != tag
            gzip_tag = zipped.headers["etag"]
        assert json.loads(gzip.decompress(raw)) == plain.json() and len(raw) < len(plain.content)

        # unchanged: 304 without a body, for either representation's tag
        for sent in (tag, gzip_tag, f'W/{tag}, "other"'):
            again = c.get(path, headers={"If-None-Match": sent})
            assert again.status_code == 304 and again.content == b"", sent
            assert again.headers["etag"] == tag
        assert c.get(path, headers={"If-None-Match": '"stale"'}).status_code == 200

        # an agent sees other data: its own tag, and the admin's tag does not match it
        b1 = {"Authorization": f"Bearer {agents['b1'][1]}"}
        mine = c.get(path, headers={**b1, "If-None-Match": tag})
        assert mine.status_code == 200 and mine.headers["etag"] not in (tag, gzip_tag)

        # a change (a new forecast version) changes the tag: the next poll gets the data
        aid, token = agents["b2"]
        more = [v + 0.25 for v in PAPER_AGENTS[1]["supply"]]
        c.put(
            f"/communities/{cid}/agents/{aid}/forecast",
            json={"supply_kwh": more},
            headers={"Authorization": f"Bearer {token}"},
        )
        changed = c.get(path, headers={"If-None-Match": tag, "Accept-Encoding": "identity"})
        assert changed.status_code == 200 and changed.headers["etag"] != tag
