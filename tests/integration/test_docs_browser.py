"""/docs and /redoc without internet: a headless Chromium that may reach nothing but the server on
loopback (every other request is aborted and recorded) loads them from a real ``microclear
serve`` and shows the routes; the page asks for nothing off loopback."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import pytest

from .server import THREAD_SOLVES, Server, running_server
from .test_dashboard_browser import ARTIFACTS, CHROMIUM, FLAGS, _watch, sync_api

ADMIN = "docs-admin-token"

pytestmark = pytest.mark.skipif(not Path(CHROMIUM).exists(), reason=f"no Chromium at {CHROMIUM}")


def _screenshot(page: Any, name: str) -> None:
    """The first screen (the whole document is tens of thousands of pixels tall)."""
    ARTIFACTS.mkdir(exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / name))


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    tmp = tmp_path_factory.mktemp("docs")
    with running_server(tmp / "microclear.sqlite3", admin_token=ADMIN, cwd=tmp, **THREAD_SOLVES) as s:
        yield s


@pytest.fixture
def offline_page() -> Iterator[tuple[Any, list[str], list[str]]]:
    """A page whose requests off 127.0.0.1 are aborted (no network), the URLs it tried off
    loopback, and its console errors, page errors and failed requests."""
    with sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=FLAGS)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 1000})
            outside: list[str] = []

            def only_loopback(route: Any) -> None:
                if urlsplit(route.request.url).hostname == "127.0.0.1":
                    route.continue_()
                else:
                    outside.append(route.request.url)
                    route.abort("internetdisconnected")

            page.route("**/*", only_loopback)
            problems = _watch(page)
            yield page, outside, problems
        finally:
            browser.close()


def test_swagger_ui_at_docs_renders_the_routes_with_no_request_off_loopback(
    server: Server, offline_page: tuple[Any, list[str], list[str]]
) -> None:
    page, outside, problems = offline_page
    page.goto(f"{server.base_url}/docs")
    clear = page.locator(".opblock-post").filter(has=page.locator('[data-path="/clear"]'))
    clear.first.wait_for(timeout=30_000)
    assert clear.first.locator(".opblock-summary-method").inner_text() == "POST"
    assert page.locator('.opblock-get [data-path="/openadr3/3.0.1/events"]').count() == 1
    _screenshot(page, "docs-offline.png")
    assert outside == [], f"requests off loopback: {outside}"
    assert problems == []


def test_redoc_at_redoc_renders_the_routes_with_no_request_off_loopback(
    server: Server, offline_page: tuple[Any, list[str], list[str]]
) -> None:
    page, outside, problems = offline_page
    page.goto(f"{server.base_url}/redoc")
    # ReDoc renders each operation as a section headed by its summary, with its method and path
    heading = page.locator("h2", has_text="Clear a community (admin or any of its agents)")
    heading.first.wait_for(state="visible", timeout=30_000)
    section = page.locator("[data-section-id]", has=heading.first).last
    assert "/clear" in section.inner_text()
    assert page.locator("h2", has_text="OpenADR 3: the communities as programs").count() == 1
    _screenshot(page, "redoc-offline.png")
    assert outside == [], f"requests off loopback: {outside}"
    # the bundle's badge image (cdn.redoc.ly) is refused by the page's policy, not requested
    refused = [p for p in problems if "Content Security Policy" in p or p.endswith(" csp")]
    assert all("cdn.redoc.ly" in p for p in refused), refused
    assert [p for p in problems if p not in refused] == []
