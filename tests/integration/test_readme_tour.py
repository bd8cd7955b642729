"""The tours, run as a user would: every ``sh`` block of docs/tour.md (the five-minute tour),
docs/operating.md (a community day after day) and the curl tour of docs/api-tour.md, in order,
with bash, curl and jq, against ``microclear demo`` on a fresh database; and the README's taste
of the API, taken from the tour, on its own fresh database.  The docs promise their commands run
as written and print what they show; this holds them to that, reading the blocks from the files
themselves."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
from decimal import ROUND_HALF_EVEN, Decimal
from pathlib import Path
from typing import Any

import httpx
import pytest
from dateutil.parser import isoparse

from .server import ROOT, Process, free_port, service_env
from .test_demo import _serve_until_ready, _wait_for_curl

ADMIN = "tour-admin-token"


def _blocks(path: str, start: str | None = None, end: str | None = None) -> list[str]:
    """The ``sh`` blocks of the file at ``path`` (relative to the repository), from the heading
    ``start`` to the heading ``end`` (or the whole file, or to its end)."""
    text = (ROOT / path).read_text(encoding="utf-8")
    begin = 0 if start is None else text.index(f"\n{start}\n")
    section = text[begin : len(text) if end is None else text.index(f"\n{end}\n", begin)]
    return re.findall(r"```sh\n(.*?)```", section, re.S)


def _documents(line: str) -> list[Any]:
    """The JSON documents on one line of output (curl prints no newline after a body)."""
    decoder, docs, i = json.JSONDecoder(), [], 0
    while i < len(line):
        doc, i = decoder.raw_decode(line, i)
        docs.append(doc)
        while i < len(line) and line[i].isspace():
            i += 1
    return docs


def _need_bash_curl_jq() -> None:
    missing = [t for t in ("bash", "curl", "jq") if shutil.which(t) is None]
    if missing:
        if os.environ.get("CI") == "true":
            pytest.fail(f"the tours need {', '.join(missing)} (scripts/ensure-services.sh installs them)")
        pytest.skip(f"missing {', '.join(missing)}")


def _close(got: Any, shown: Any) -> bool:
    """``got`` is what the docs show: the same keys, strings and booleans, numbers to 1e-9 relative
    (a printed float's last digits may differ between CPUs)."""
    if isinstance(shown, dict):
        return isinstance(got, dict) and got.keys() == shown.keys() and all(_close(got[k], shown[k]) for k in shown)
    if isinstance(shown, list):
        return isinstance(got, list) and len(got) == len(shown) and all(map(_close, got, shown))
    if isinstance(shown, float) and not isinstance(got, bool) and isinstance(got, int | float):
        return got == pytest.approx(shown, rel=1e-9)
    return type(got) is type(shown) and got == shown


def test_readme_taste_of_the_api_runs_as_written_and_prints_what_it_shows(tmp_path: Path) -> None:
    """The README's "A taste of the API": its ``sh`` block, with ``MICROCLEAR_ADMIN_TOKEN`` set as
    it asks, against ``make demo``'s ``microclear demo`` on a fresh database, prints exactly the
    answers it shows under its commands (``# {…}``)."""
    _need_bash_curl_jq()
    (block,) = _blocks("README.md", "## A taste of the API", "## Where to go next")
    shown = [json.loads(ln[2:]) for ln in block.splitlines() if ln.startswith(("# {", "# ["))]
    assert len(shown) >= 3 and "/clear" in block
    port = free_port()
    env = service_env(tmp_path / "microclear.sqlite3", ADMIN)
    proc = Process(
        ["demo", "--port", str(port), "--log-level", "warning"], env=env, cwd=tmp_path, log=tmp_path / "d.log"
    )
    try:
        _wait_for_curl(proc)
        _serve_until_ready(f"http://127.0.0.1:{port}", proc)
        script = "set -euo pipefail\n" + block.replace("http://127.0.0.1:8000", f"http://127.0.0.1:{port}")
        run = subprocess.run(
            ["bash", "-c", script],
            cwd=tmp_path,
            capture_output=True,
            text=True,
            timeout=300,
            env={**os.environ, "MICROCLEAR_ADMIN_TOKEN": ADMIN},
        )
    finally:
        proc.stop()
    assert run.returncode == 0 and run.stderr == "", run.stdout + run.stderr
    got = [json.loads(ln) for ln in run.stdout.splitlines()]
    assert len(got) == len(shown) and all(map(_close, got, shown)), run.stdout


def test_docs_tours_run_as_written(tmp_path: Path) -> None:
    _need_bash_curl_jq()
    tour = _blocks("docs/tour.md", "## 1. Start", "## Who may see what (plots, dashboard, jobs)")
    operating = _blocks("docs/operating.md")  # continues the tour in the same shell
    api = _blocks("docs/api-tour.md", "## API tour (curl)", "## The same tour in Python")
    assert "make demo" in tour[0] and len(tour) >= 7 and len(operating) == 2 and len(api) == 1

    port = free_port()
    env = service_env(tmp_path / "microclear.sqlite3", ADMIN)
    proc = Process(
        ["demo", "--port", str(port), "--log-level", "warning"], env=env, cwd=tmp_path, log=tmp_path / "d.log"
    )
    try:
        _wait_for_curl(proc)
        _serve_until_ready(f"http://127.0.0.1:{port}", proc)
        b1 = re.search(r"agent b1 token: (\S+)", proc.output())
        assert b1 is not None, proc.output()
        script = "\n".join(
            ["set -euo pipefail", *tour[1:], *operating, f"MICROCLEAR_ADMIN_TOKEN={ADMIN}", *api]
        ).replace("http://127.0.0.1:8000", f"http://127.0.0.1:{port}")
        script = script.replace('B1="Authorization: Bearer …"', f'B1="Authorization: Bearer {b1.group(1)}"')
        run = subprocess.run(
            ["bash", "-c", script], cwd=tmp_path, capture_output=True, text=True, timeout=300, env=os.environ.copy()
        )
        assert run.returncode == 0, run.stdout + run.stderr
        out = run.stdout
        statement = json.loads((tmp_path / "statement.json").read_text(encoding="utf-8"))
        with httpx.Client(base_url=f"http://127.0.0.1:{port}", headers={"Authorization": f"Bearer {ADMIN}"}) as c:
            day_runs = [
                c.get(f"/clearings/{r}?include=schedules").json()
                for r in sorted({row["run_id"] for row in statement["rows"]})
            ]
    finally:
        proc.stop()

    # what the docs show, in the order they show it
    docs = [doc for ln in out.splitlines() if ln.startswith(("{", "[")) for doc in _documents(ln)]
    lines = [d for d in docs if isinstance(d, dict)]
    tour_run = next(x for x in lines if x.get("agents") == ["h02"])
    assert tour_run["status"] == "succeeded" and tour_run["within_threshold"] is True
    assert tour_run["prices"] == [0.223, 0.1724, 0.1348, 0.1049, 0.0824, 0.0664]
    money = next(x for x in lines if x.get("name") == "h02" and "payments" in x)
    assert Decimal(money["payment_total"]) == sum(Decimal(p) for p in money["payments"]) < 0  # h02 buys
    settled = next(x for x in lines if "members_total" in x)
    assert settled["grid"] is not None and Decimal(settled["members_total"]) + Decimal(
        settled["grid"]["cost"]
    ) + Decimal(settled["community_balance"]) == Decimal(0)
    caps = [x for x in lines if x.get("method") == "bisection" and "delta_max" in x]
    assert caps[0]["delta_max"] == pytest.approx(0.1815347597002983, rel=1e-9)
    assert caps[-1]["delta_max"] == pytest.approx(0.0240151, abs=5e-8)  # the paper's community
    not_needed = next(x for x in lines if x.get("needed") is False)
    assert not_needed["delta_max"] is None and "no cap is needed" in not_needed["reason"]
    refused = [x for x in lines if x.get("status") == 422]
    assert len(refused) == 2 and all(x["type"].endswith("/shaping-cap-exceeded") for x in refused)
    paper = next(x for x in lines if x.get("agents") == ["b1"])
    assert paper["argmax_t"] == 3 and paper["prices"] == [9.64, 18.4, 12.12, 19.99, 5.48, 2.68]
    assert {"same": True, "max_abs_difference": 0} in lines
    assert "200 image/svg+xml" in out and "event: end" in out
    # a community day after day: two local days, each solved with 12 h (48 quarter-hours) of advisory
    # lookahead and ended in its cost-to-go at the previous day's mean price; the curve stitched from both
    days = [x for x in lines if isinstance(x.get("window"), dict) and "delivery_end" in x["window"]]
    assert [(d["status"], d["window"]["lookahead"], d["advisory"]) for d in days] == [("succeeded", "PT12H", 48)] * 2
    assert days[0]["window"]["delivery_end"] == days[1]["window"]["start"]
    assert [d["terminal"]["from_run"] for d in days] == [None, days[0]["id"]]
    assert days[1]["terminal"]["price"] == pytest.approx(
        sum(i["price"] for i in day_runs[0]["intervals"][:96]) / 96, rel=1e-12
    )
    curve = out[out.index("start,end,price_AUD_per_kWh,run_id,local_start") :].splitlines()[1:5]
    assert [row.split(",")[3] for row in curve] == [str(days[0]["id"])] * 2 + [str(days[1]["id"])] * 2
    # local_start: the same instant in Sydney (+11:00 in December)
    assert all(isoparse(row.split(",")[4]) == isoparse(row.split(",")[0]) for row in curve)
    assert all(row.split(",")[4].endswith("+11:00") for row in curve)
    # and the λ†, π (the day tariff at noon) and ρ each was cleared against
    assert all(row.split(",")[5:] == ["0.3", "0.28", "0.05"] for row in curve), curve
    _two_days_settle_exactly(statement, day_runs)
    # why: an alert per run and cause — the tariff's 20 evening quarter-hours (16:00–21:00, π = 0.45 > λ†)
    # on both days, and the feeder's limit on the second; none for a lookahead's advisory prices
    said = {(x["run_id"], x["cause"]): x["intervals"] for x in lines if "cause" in x and "run_id" in x}
    first, second = days[0]["id"], days[1]["id"]
    assert said[(first, "tariff")] == said[(second, "tariff")] == 20
    assert said.get((second, "feeder_limit"), 0) > 0 and set(said) <= {
        (r, c) for r in (first, second) for c in ("tariff", "feeder_limit")
    }


def _two_days_settle_exactly(statement: dict[str, Any], day_runs: list[dict[str, Any]]) -> None:
    """docs/operating.md's community's two-day statement, checked independently of settlement.py: each
    interval's firm run is the day-ahead run that delivered its day (both finished before either day
    began; a lookahead is never firm), and each row is λ_t·e_i(t) of that run, rounded once to the
    cent; the totals are the exact sums of the rows; the grid lines are the runs' g_t, y_t at their
    π_t, ρ_t; what payments and the grid leave — the runs' merchandising surplus up to the rounding
    of the rows — is returned to the members (return_by_consumption): the community keeps 0."""
    cent = Decimal("0.01")

    def cents(price: float, energy: float) -> Decimal:
        return (Decimal(price) * Decimal(energy)).quantize(cent, rounding=ROUND_HALF_EVEN)

    assert statement["currency"] == "AUD" and statement["unsettled_intervals"] == 0
    assert [(r["window"]["interval_count"], r["window"]["delivery_intervals"]) for r in day_runs] == [(144, 96)] * 2
    expected_rows, expected_grid = [], []
    for run in day_runs:
        for iv in run["intervals"][:96]:
            assert iv["advisory"] is False
            for a in run["agents"]:
                payment = cents(iv["price"], a["trades"][iv["t"]])
                expected_rows.append((iv["start"], a["name"], iv["price"], a["trades"][iv["t"]], payment, run["id"]))
            bought, sold = cents(iv["import_price"], iv["import_kwh"]), cents(iv["export_price"], iv["export_kwh"])
            expected_grid.append((iv["start"], iv["import_kwh"], iv["export_kwh"], bought - sold, run["id"]))
    rows = [
        (r["start"], r["name"], r["price"], r["trade_kwh"], Decimal(r["payment"]), r["run_id"])
        for r in statement["rows"]
    ]
    assert sorted(rows) == sorted(expected_rows) and len(rows) == 2 * 192
    grid = [(g["start"], g["import_kwh"], g["export_kwh"], Decimal(g["cost"]), g["run_id"]) for g in statement["grid"]]
    assert grid == expected_grid
    for total in statement["totals"]:  # the totals are exactly the sums of the rows
        own = [p for _, name, _, _, p, _ in expected_rows if name == total["name"]]
        returned = sum((Decimal(r["amount"]) for r in statement["returns"] if r["name"] == total["name"]), Decimal(0))
        assert Decimal(total["payment"]) == sum(own, Decimal(0))
        assert (
            Decimal(total["returned"]) == returned and Decimal(total["total"]) == Decimal(total["payment"]) + returned
        )
    community = statement["community"]
    payments = sum((p for *_, p, _ in expected_rows), Decimal(0))
    grid_cost = sum((cost for *_, cost, _ in expected_grid), Decimal(0))
    assert Decimal(community["payments"]) == payments and Decimal(community["grid_cost"]) == grid_cost
    assert Decimal(community["returned"]) == -payments - grid_cost and Decimal(community["balance"]) == 0
    surplus = sum(iv["merchandising_surplus"] for run in day_runs for iv in run["intervals"][:96])
    assert surplus > 0 and abs(Decimal(community["returned"]) - Decimal(surplus)) <= cent * 4 * 192
