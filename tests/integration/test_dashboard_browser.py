"""The community dashboard in a real headless Chromium (Debian's package) driven by Playwright.

``microclear serve`` runs as a subprocess; the test clears the paper's community over
HTTP, opens the dashboard with the admin token in the address fragment and with an agent
token through the sign-in form, and checks what the page shows: no console errors, the
prices of the run, an update when a new run finishes, a placeholder before the first run,
an error for an unknown community, the prices above λ† highlighted, ISO-like times in the
community's zone, operator words (the symbols in tooltips) and no sideways scrolling at a
phone's 390 px.  Screenshots at 390 px and 1280 px, before and after the first run, are saved
under ``artifacts/`` (gitignored).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import time
import uuid
from collections.abc import Callable, Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import httpx
import pytest

from .server import ROOT, THREAD_SOLVES, Server, register_paper_agents, running_server

sync_api = pytest.importorskip("playwright.sync_api")

CHROMIUM = os.environ.get("MICROCLEAR_CHROMIUM", "/usr/bin/chromium")
ADMIN = "dashboard-admin-token"
PAPER = json.loads((ROOT / "examples" / "paper_finite.json").read_text(encoding="utf-8"))
ARTIFACTS = ROOT / "artifacts"
#: Playwright adds --headless and a fresh temporary --user-data-dir itself
FLAGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-dev-shm-usage",
]

pytestmark = pytest.mark.skipif(shutil.which(CHROMIUM) is None, reason=f"no Chromium at {CHROMIUM}")


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """One server for the module's tests, each with communities of its own."""
    tmp = tmp_path_factory.mktemp("dashboard")
    with running_server(tmp / "microclear.sqlite3", admin_token=ADMIN, cwd=tmp, **THREAD_SOLVES) as s:
        yield s


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    """One Chromium for the module's tests; each test opens its own pages (a context of its own)."""
    with sync_api.sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=FLAGS)
        try:
            yield b
        finally:
            b.close()


@pytest.fixture(autouse=True)
def _own_pages(browser: Any) -> Iterator[None]:
    """Each test's pages are closed after it, so none polls the server during the next test."""
    yield
    for context in browser.contexts:
        context.close()


def _paper(c: httpx.Client, price_threshold: float = 20) -> tuple[int, dict[str, tuple[int, str]]]:
    """The paper's community under a name of its own (the module's tests share one server)."""
    r = c.post(
        "/communities",
        json={
            "name": f"paper {uuid.uuid4().hex[:8]}",
            "horizon": 6,
            "price_threshold": price_threshold,
            "start": "2027-06-01T00:00:00Z",  # ahead: the default window starts there
            "timezone": "Australia/Sydney",
            "terminal": "stage",  # the paper's finite horizon
        },
    )
    cid, key = r.json()["id"], r.json()["enrollment_key"]
    agents = register_paper_agents(c, cid, key)
    for a in PAPER["agents"]:
        aid, token = agents[a["name"]]
        put = c.put(
            f"/communities/{cid}/agents/{aid}/forecast",
            json={"supply_kwh": a["supply"]},
            headers={"Authorization": f"Bearer {token}"},
        )
        assert put.status_code == 200
    return cid, agents


def _watch(page: Any) -> list[str]:
    problems: list[str] = []
    page.on("console", lambda m: problems.append(f"console.{m.type}: {m.text}") if m.type == "error" else None)
    page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
    page.on("requestfailed", lambda r: problems.append(f"request failed: {r.url} {r.failure}"))
    return problems


def _until(condition: Callable[[], bool], timeout: float = 20.0) -> None:
    """Poll from Python (the page's CSP forbids the string evaluation wait_for_function uses)."""
    deadline = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.1)


def _shown_prices(page: Any) -> list[float]:
    cells = page.locator("#prices-table tbody td.price")
    return [float(cells.nth(i).get_attribute("data-price")) for i in range(cells.count())]


def _screenshot(page: Any, name: str) -> Path:
    ARTIFACTS.mkdir(exist_ok=True)
    path = ARTIFACTS / name
    page.screenshot(path=str(path), full_page=True)
    print(f"dashboard screenshot: {path}")
    return path


def test_dashboard_shows_the_run_and_updates_when_a_new_run_finishes(server: Server, browser: Any) -> None:
    with server.client(ADMIN) as c:
        cid, agents = _paper(c)
        first = c.post("/clear?include=schedules", json={"community_id": cid}).json()
        assert first["status"] == "succeeded"

        page = browser.new_page(viewport={"width": 1200, "height": 1000})
        problems = _watch(page)
        page.goto(f"{server.base_url}/communities/{cid}/dashboard#token={ADMIN}")
        page.wait_for_selector(f'#latest-run[data-run-id="{first["id"]}"]', timeout=20_000)
        assert "#token" not in page.url  # the token left the address bar at once
        assert _shown_prices(page) == first["prices"]
        assert page.locator("#no-alerts").is_visible()  # the paper's run is within λ† = 20
        assert page.locator("#prices-table tbody tr").count() == 6
        assert page.locator("#prices-table tbody tr.binding").count() == sum(i["binding"] for i in first["intervals"])
        _until(lambda: page.locator("#price-plot").evaluate("img => img.naturalWidth") > 0)
        assert page.locator("#agents-table tbody tr").count() == 3  # the admin sees every agent and forecast
        assert "signed in as admin" in page.locator("#summary").inner_text()
        # the header names the run's own window, not the grid's origin; without a grid connection
        # the exchange columns show a dash; each forecast is drawn small, never dumped
        assert "latest run: 6 intervals of 60 min from" in page.locator("#summary").inner_text()
        assert page.locator("#prices-table tbody td.import").all_inner_texts() == ["–"] * 6
        series = page.locator("#agents-table tbody td.series")
        assert series.count() == 3 and page.locator("#agents-table tbody td.series svg polyline").count() == 3
        assert all(t.strip().startswith("6 values, ") and len(t) < 40 for t in series.all_inner_texts())
        # times in the community's zone, whatever the browser's: 00:00 UTC is 10:00 in Sydney
        assert page.locator("#tz").inner_text() == "Australia/Sydney"
        assert "10:00" in page.locator("#prices-table tbody tr").first.inner_text()
        # the money view: each building's payment in the run, and the payments plot
        page.wait_for_selector(f'#money-run[data-run-id="{first["id"]}"]', timeout=20_000)
        shown = {
            a["name"]: page.locator(f'#money-run-table tr[data-agent="{a["name"]}"] td.payment').get_attribute(
                "data-payment"
            )
            for a in first["agents"]
        }
        assert shown == {a["name"]: a["payment_total"] for a in first["agents"]}
        _until(lambda: page.locator("#payments-plot").evaluate("img => img.naturalWidth") > 0)
        assert "EUR" in page.locator("#money-currency").inner_text()

        # a new run (a different q for b1, so different prices) appears without a reload
        aid = agents["b1"][0]
        assert c.patch(f"/communities/{cid}/agents/{aid}", json={"q": 0.05}).status_code == 200
        second = c.post("/clear", json={"community_id": cid}).json()
        assert second["prices"] != first["prices"]
        page.wait_for_selector(f'#latest-run[data-run-id="{second["id"]}"]', timeout=20_000)
        assert _shown_prices(page) == second["prices"]
        runs = page.locator("#runs-table tbody tr")
        assert runs.count() == 2 and runs.first.get_attribute("data-run-id") == str(second["id"])
        # b1 now cares more, so the new run prices above λ† = 20: its alert says why, on the dashboard
        assert second["within_threshold"] is False
        alert = page.wait_for_selector("#alerts li.alert-price_above_threshold", timeout=20_000)
        assert (
            alert is not None and "above λ† = 20" in alert.inner_text() and not page.locator("#no-alerts").is_visible()
        )

        # the cap and each agent's q against it, after the admin computes δ_max
        assert c.post(f"/admin/communities/{cid}/delta-max", json={"method": "bisection"}).status_code == 200
        _until(lambda: page.locator("#cap").get_attribute("data-delta-max") not in (None, ""))
        assert page.locator("#cap").inner_text().startswith("Shaping cap 0.0240")
        page.wait_for_selector('#agents-table tr[data-agent="b1"] .bar.over', timeout=20_000)  # q = 0.05 > δ_max
        _screenshot(page, "dashboard-admin.png")
        assert problems == []


def test_dashboard_for_an_agent_shows_prices_and_only_its_own_data(server: Server, browser: Any) -> None:
    with server.client(ADMIN) as c:
        cid, agents = _paper(c)
        run = c.post("/clear", json={"community_id": cid}).json()
    page = browser.new_page(viewport={"width": 1200, "height": 900})
    problems = _watch(page)
    page.goto(f"{server.base_url}/communities/{cid}/dashboard")
    page.wait_for_selector("#login:not([hidden])")
    page.fill("#token-input", agents["b2"][1])
    page.click("#login-form button[type=submit]")
    page.wait_for_selector(f'#latest-run[data-run-id="{run["id"]}"]', timeout=20_000)
    assert _shown_prices(page) == run["prices"]
    rows = page.locator("#agents-table tbody tr")
    assert rows.count() == 1 and rows.first.get_attribute("data-agent") == "b2"
    assert f"signed in as agent {agents['b2'][0]}" in page.locator("#summary").inner_text()
    assert not page.locator("#alerts-section").is_visible()  # the community's alerts are the admin's
    # the token is in this tab's session storage, not in the address
    assert page.evaluate(f"sessionStorage.getItem('microclear.token.{cid}')") == agents["b2"][1]
    assert agents["b2"][1] not in page.url
    _screenshot(page, "dashboard-agent.png")
    # a wrong token shows the sign-in form again (that 401 is the one expected console error)
    page.click("#forget")
    page.fill("#token-input", "not-a-token")
    page.click("#login-form button[type=submit]")
    _until(lambda: "refused" in page.locator("#login-error").inner_text())
    assert page.locator("#login").is_visible() and not page.locator("#board").is_visible()
    assert [p for p in problems if "401" not in p] == []


def test_dashboard_forget_while_a_refresh_is_in_flight_keeps_the_sign_in_form(server: Server, browser: Any) -> None:
    """The answer to a refresh asked for before "Forget token" must not bring the board back.

    The page's clock is Playwright's (installed before the page loads): the refresh timer fires
    when the test says, and that refresh's request is held in flight until after the click.
    """
    with server.client(ADMIN) as c:
        cid, _ = _paper(c)
    page = browser.new_page(viewport={"width": 1200, "height": 900})
    problems = _watch(page)
    page.clock.install()
    page.goto(f"{server.base_url}/communities/{cid}/dashboard#token={ADMIN}")
    page.wait_for_selector('#board:not([hidden])[aria-busy="false"]', timeout=20_000)
    held: list[Any] = []
    page.route("**/dashboard/data", lambda route: held.append(route))
    page.clock.run_for(2_000)  # the page's next refresh
    deadline = time.monotonic() + 20.0
    while not held:
        assert time.monotonic() < deadline, "the refresh never asked for its data"
        page.wait_for_timeout(20)
    assert page.locator("#board").get_attribute("aria-busy") == "true"
    page.click("#forget")
    assert page.locator("#login").is_visible()
    held[0].continue_()  # the old token's answer arrives after the click
    page.wait_for_selector('#board[aria-busy="false"]', state="attached", timeout=20_000)
    assert page.locator("#login").is_visible() and not page.locator("#board").is_visible()
    page.fill("#token-input", "not-a-token", timeout=5_000)
    assert page.evaluate(f"sessionStorage.getItem('microclear.token.{cid}')") is None
    assert problems == []


def test_dashboard_with_a_grid_connection_shows_its_exchange_and_a_cap_not_needed(server: Server, browser: Any) -> None:
    with server.client(ADMIN) as c:
        cid, _ = _paper(c)
        grid = {"import_price": 15.0, "export_price": 2.0, "import_limit_kwh": None, "export_limit_kwh": None}
        assert c.patch(f"/communities/{cid}", json={"grid": grid}).status_code == 200
        run = c.post("/clear", json={"community_id": cid}).json()
        assert run["status"] == "succeeded" and run["settlement"]["grid"]["import_kwh"] > 0
        shaped = c.post(f"/admin/communities/{cid}/delta-max", json={"method": "bisection"}).json()
        assert shaped["needed"] is False
    page = browser.new_page(viewport={"width": 1200, "height": 1400})
    problems = _watch(page)
    page.goto(f"{server.base_url}/communities/{cid}/dashboard#token={ADMIN}")
    page.wait_for_selector(f'#money-run[data-run-id="{run["id"]}"]', timeout=20_000)
    _until(lambda: page.locator("#cap").get_attribute("data-needed") == "false")
    assert page.locator("#cap").inner_text().startswith("Shaping cap: not needed")
    assert page.locator("#agents-table tbody tr").first.inner_text().count("not needed") == 1
    grid_line = page.locator("#money-run-grid").inner_text()
    assert "kWh imported" in grid_line and f"cost {run['settlement']['grid']['cost']} EUR" in grid_line
    # the price table carries each interval's exchange with the grid, as the run does
    imports = page.locator("#prices-table tbody td.import").all_inner_texts()
    exports = page.locator("#prices-table tbody td.export").all_inner_texts()
    assert [float(x) for x in imports] == pytest.approx([iv["import_kwh"] for iv in run["intervals"]], abs=5e-4)
    assert [float(x) for x in exports] == pytest.approx([iv["export_kwh"] for iv in run["intervals"]], abs=5e-4)
    _until(lambda: page.locator("#price-plot").evaluate("img => img.naturalWidth") > 0)
    _screenshot(page, "dashboard-grid.png")
    assert problems == []


def _no_sideways_scroll(page: Any) -> None:
    """The page is no wider than the window (a wide table scrolls inside its own box)."""
    wide, window = page.evaluate("[document.scrollingElement.scrollWidth, window.innerWidth]")
    assert wide <= window, f"the page scrolls sideways: {wide} px wide in a {window} px window"


def _speaks_an_operators_words(page: Any) -> None:
    """Column heads in words, the paper's symbols in their tooltips; no maths notation on the page."""
    heads = [h.strip() for h in page.locator("th:visible").all_inner_texts()]
    assert {"comfort weight", "PV surplus, kWh per interval", "against the shaping cap"} <= set(heads)
    assert [h for h in heads if any(sym in h for sym in ("‖", "_", "λ", "δ"))] == []
    assert page.locator("th", has_text="comfort weight").get_attribute("title").startswith("q = ‖Q‖₂")
    assert page.locator("th", has_text="PV surplus").get_attribute("title").startswith("aᵢ(t)")
    text = page.locator("body").inner_text()
    assert "_" not in text and "‖" not in text, text


def test_dashboard_before_and_after_the_first_run_at_phone_and_desktop_widths(server: Server, browser: Any) -> None:
    with server.client(ADMIN) as c:
        cid, _ = _paper(c, price_threshold=12)  # λ† = 12: some of the paper's prices above it, some not
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        problems = _watch(page)
        page.goto(f"{server.base_url}/communities/{cid}/dashboard#token={ADMIN}")
        page.wait_for_selector("body[data-loaded=true]", timeout=20_000)
        # before the first run: a placeholder where the prices will be, and no image (no broken-image icon)
        assert page.locator("#no-run").is_visible()
        assert page.locator("#no-run").inner_text().startswith("No runs yet")
        assert page.locator("#no-runs").is_visible() and not page.locator("#runs-table").is_visible()
        assert page.locator("img").evaluate_all("imgs => imgs.filter(i => i.offsetParent !== null).length") == 0
        _speaks_an_operators_words(page)
        for width in (1280, 390):
            page.set_viewport_size({"width": width, "height": 900})
            _no_sideways_scroll(page)
            _screenshot(page, f"dashboard-{width}px-before-the-first-run.png")

        run = c.post("/clear", json={"community_id": cid}).json()
        assert run["status"] == "succeeded"
        page.wait_for_selector(f'#latest-run[data-run-id="{run["id"]}"]', timeout=20_000)
        _until(lambda: page.locator("#price-plot").evaluate("img => img.naturalWidth") > 0)
        _until(lambda: page.locator("#payments-plot").evaluate("img => img.naturalWidth") > 0)
        assert not page.locator("#no-run").is_visible() and page.locator("#runs-table").is_visible()
        # the prices above λ† are highlighted, and only those (the solver's rule, up to its accuracy)
        threshold = run["price_threshold"]
        high = [p for p in run["prices"] if p > threshold * (1 + 1e-4) + 1e-9]
        assert 0 < len(high) < len(run["prices"])
        cells = page.locator("#prices-table td.price.above")
        assert cells.count() == len(high)
        assert [float(cells.nth(i).get_attribute("data-price")) for i in range(cells.count())] == high
        assert page.locator("#above-note").inner_text().startswith(f"{len(high)} of 6 intervals priced above")
        # one date format, ISO-like with a 24-hour clock, in the community's zone (10:00 in Sydney = 00:00 UTC)
        starts = page.locator("#prices-table tbody td:nth-child(2)").all_inner_texts()
        assert starts[0] == "2027-06-01 10:00" and starts[-1] == "2027-06-01 15:00"
        stamps = [*starts, *page.locator("#runs-table tbody td:nth-child(3)").all_inner_texts()]
        assert all(re.fullmatch(r"\d{4}-\d\d-\d\d \d\d:\d\d", s) for s in stamps), stamps
        forecast = page.locator('#agents-table tr[data-agent="b1"] td').nth(3).inner_text()
        assert re.fullmatch(r"v1, recorded \d{4}-\d\d-\d\d \d\d:\d\d", forecast), forecast
        for width in (1280, 390):
            page.set_viewport_size({"width": width, "height": 900})
            if width == 1280:
                _speaks_an_operators_words(page)
            _no_sideways_scroll(page)
            _screenshot(page, f"dashboard-{width}px-after-a-run.png")
        # on a phone each row is a card: a value beside its column's head, the table no wider than the page
        first = page.locator("#prices-table tbody tr").first
        assert first.locator("td.price").get_attribute("data-label") == "price"
        width = page.evaluate("window.innerWidth")
        assert page.locator("#prices-table").evaluate("t => t.getBoundingClientRect().right") <= width
        assert problems == []


def test_dashboard_of_an_unknown_community_says_so_instead_of_loading_forever(server: Server, browser: Any) -> None:
    page = browser.new_page(viewport={"width": 390, "height": 800})
    problems = _watch(page)
    page.goto(f"{server.base_url}/communities/9999/dashboard#token={ADMIN}")
    page.wait_for_selector("#error:not([hidden])", timeout=20_000)
    assert "community 9999 does not exist" in page.locator("#error").inner_text()
    assert page.locator("#summary").inner_text() == "There is no community 9999."
    assert not page.locator("#board").is_visible() and not page.locator("#login").is_visible()
    assert not page.locator("#units").is_visible()
    _no_sideways_scroll(page)
    _screenshot(page, "dashboard-390px-unknown-community.png")
    assert [p for p in problems if "404" not in p] == []  # the one 404 is the expected console error


def test_dashboard_names_each_device_and_an_evs_next_session(server: Server, browser: Any) -> None:
    """Issue 34: a battery and an EV beside the paper's buildings; the agents' table names each
    device after the agent (and the battery's household) and gives the EV's next charging session,
    its times in the community's zone (Australia/Sydney, UTC+10 in June) and its target."""
    with server.client(ADMIN) as c:
        cid, _ = _paper(c)
        key = c.post(f"/communities/{cid}/enrollment-key").json()["enrollment_key"]
        enrolled = {"Authorization": f"Bearer {key}"}
        battery = {"capacity_kwh": 5.0, "max_charge_kw": 2.0, "max_discharge_kw": 2.0, "initial_soc_kwh": 2.5}
        body = {"name": "battery", "battery": battery, "household": "no. 3"}
        r = c.post(f"/communities/{cid}/agents", json=body, headers=enrolled)
        assert r.status_code == 201, r.text
        r = c.post(
            f"/communities/{cid}/agents",
            json={"name": "ev", "ev": {"capacity_kwh": 60, "max_charge_kw": 7.4}},
            headers=enrolled,
        )
        assert r.status_code == 201, r.text
        session = {
            "arrival": "2027-06-01T08:00:00Z",
            "departure": "2027-06-01T20:00:00Z",
            "soc_at_arrival_kwh": 20.0,
            "target_soc_kwh": 45.0,
        }
        put = c.put(f"/communities/{cid}/agents/{r.json()['id']}/sessions", json={"sessions": [session]})
        assert put.status_code == 200, put.text
    page = browser.new_page(viewport={"width": 1200, "height": 900})
    problems = _watch(page)
    page.goto(f"{server.base_url}/communities/{cid}/dashboard#token={ADMIN}")
    page.wait_for_selector('#agents-table tr[data-agent="ev"]', timeout=20_000)
    assert page.locator('#agents-table tr[data-agent="battery"]').get_attribute("data-kind") == "battery"
    assert (
        "battery (battery) · household no. 3"
        in page.locator('#agents-table tr[data-agent="battery"] td').first.inner_text()
    )
    assert page.locator('#agents-table tr[data-agent="battery"]').get_attribute("data-household") == "no. 3"
    ev = page.locator('#agents-table tr[data-agent="ev"] td').first.inner_text()
    assert page.locator('#agents-table tr[data-agent="ev"]').get_attribute("data-kind") == "ev"
    assert "EV: plugged in 2027-06-01 18:00" in ev and "2027-06-02 06:00" in ev and "20 → 45 kWh" in ev, ev
    assert page.locator('#agents-table tr[data-agent="b1"]').get_attribute("data-kind") == "matrices"
    assert problems == []


def test_dashboard_history_draws_two_days_with_hover_zoom_alerts_and_statements(server: Server, browser: Any) -> None:
    """Issue 35: the history over chosen local days, drawn in the browser from the JSON — the firm
    prices with λ†, π and ρ, the alerts' intervals marked, a value under the pointer, zoom from the
    days to an hour and back — with each day's statement and its CSV, at 1280 and 390 px."""
    hour = timedelta(hours=1)
    with server.client(ADMIN) as c:
        cid, agents = _paper(c, price_threshold=12)
        grid = {"import_price": 15.0, "export_price": 2.0, "import_limit_kwh": None, "export_limit_kwh": None}
        assert c.patch(f"/communities/{cid}", json={"grid": grid}).status_code == 200
        t0 = datetime(2027, 6, 1, tzinfo=UTC)  # 10:00 in Sydney: four windows of 6 h are a day from there
        for k in range(4):
            start = (t0 + 6 * k * hour).isoformat()
            for a in PAPER["agents"]:
                aid, token = agents[a["name"]]
                put = c.put(
                    f"/communities/{cid}/agents/{aid}/forecast",
                    json={"start": start, "values": a["supply"]},
                    headers={"Authorization": f"Bearer {token}"},
                )
                assert put.status_code == 200, put.text
            assert c.post("/clear", json={"community_id": cid, "start": start}).json()["status"] == "succeeded"
        h = c.get(f"/communities/{cid}/dashboard/history", params={"from": "2027-06-01", "to": "2027-06-02"}).json()
        curve = h["prices"]["intervals"]
        assert len(curve) == 48 and sum(p["price"] is not None for p in curve) == 24
        assert h["marks"], "π = 15 is above λ† = 12: the alerts name intervals"
        csv = c.get(
            f"/communities/{cid}/statements",
            params={"from": h["days"][0]["start"], "to": h["days"][0]["end"], "format": "csv"},
        ).text

    page = browser.new_page(viewport={"width": 1280, "height": 1000}, accept_downloads=True)
    problems = _watch(page)
    page.goto(f"{server.base_url}/communities/{cid}/dashboard#token={ADMIN}")
    page.wait_for_selector("#history-chart svg[data-to]", state="attached", timeout=20_000)  # the default days
    page.fill("#history-from", "2027-06-01")
    page.fill("#history-to", "2027-06-02")
    page.click("#history-form button[type=submit]")
    page.wait_for_selector('#history-days tr[data-day="2027-06-02"]', timeout=20_000)
    svg = page.locator("#history-chart svg")
    _until(lambda: svg.get_attribute("data-to") == "48")
    assert svg.get_attribute("data-from") == "0"
    assert {page.locator(f"#history-chart path.{k}").count() for k in ("price", "threshold", "import", "export")} == {1}
    assert page.locator("#history-chart rect.chart-mark").count() == len(h["marks"])
    assert page.locator("#history-chart").get_attribute("data-marks") == str(len(h["marks"]))

    def point_at(k: int, span: tuple[int, int]) -> None:
        """The pointer over interval k of the intervals shown (chart.js's margins: 48 px left, 12 right)."""
        box = svg.bounding_box()
        assert box is not None
        a, b = span
        svg.hover(position={"x": 48 + (k - a + 0.5) * (box["width"] - 60) / (b - a), "y": 120})  # scrolled to it

    # hover: the interval under the pointer, its price and the prices it was cleared against
    first = next(k for k, p in enumerate(curve) if p["price"] is not None)
    point_at(first + 2, (0, 48))
    tip = page.locator("#history-tip")
    _until(lambda: tip.get_attribute("data-t") == str(first + 2))
    text = tip.inner_text()
    p = curve[first + 2]
    assert (
        f"price {p['price']:.4f}" in text and "price threshold 12.0000" in text and "grid import price 15.0000" in text
    )
    assert "2027-06-01 " in text and f"run {p['run_id']}" in text
    # zoom: drag across six intervals, then in to a single hour, then back to both days
    svg.scroll_into_view_if_needed()
    box = svg.bounding_box()
    assert box is not None
    step = (box["width"] - 60) / 48
    page.mouse.move(box["x"] + 48 + (first + 0.5) * step, box["y"] + 120)
    page.mouse.down()
    page.mouse.move(box["x"] + 48 + (first + 6.5) * step, box["y"] + 120, steps=5)
    page.mouse.up()
    _until(lambda: (int(svg.get_attribute("data-to")) - int(svg.get_attribute("data-from"))) <= 8)
    a, b = int(svg.get_attribute("data-from")), int(svg.get_attribute("data-to"))
    assert a <= first + 1 and b >= first + 6, (a, b)
    for _ in range(4):
        page.click("#zoom-in")
    _until(lambda: (int(svg.get_attribute("data-to")) - int(svg.get_attribute("data-from"))) == 1)  # an hour
    assert page.locator("#history-view").inner_text().startswith("showing 2027-06-0")
    page.click("#zoom-reset")
    _until(lambda: (svg.get_attribute("data-from"), svg.get_attribute("data-to")) == ("0", "48"))
    # the days: each its statement in brief, and its CSV as the API gives it
    rows = page.locator("#history-days tbody tr")
    assert rows.count() == 2
    for k, d in enumerate(h["days"]):
        assert rows.nth(k).locator("td.payments").inner_text() == f"{d['community']['payments']} EUR"
    with page.expect_download() as caught:
        rows.nth(0).locator("button.download").click()
    download = caught.value
    assert download.suggested_filename == f"statement-{cid}-2027-06-01.csv"
    path = download.path()
    assert path is not None and Path(path).read_text(encoding="utf-8") == csv
    # the admin sees the alerts of these days
    assert page.locator("#history-alerts li").count() == len(h["alerts"]) > 0
    for width in (1280, 390):
        page.set_viewport_size({"width": width, "height": 1000})
        _until(lambda: float(svg.get_attribute("width") or 0) <= page.evaluate("window.innerWidth"))
        _no_sideways_scroll(page)
        _screenshot(page, f"dashboard-{width}px-history.png")
    assert problems == []
