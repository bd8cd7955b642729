"""GET /clearings/{id}/prices.svg|png and schedule.svg: the plotted data, the auth, the time axis."""

from __future__ import annotations

import re
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any
from zoneinfo import ZoneInfo

import numpy as np
import pytest
from matplotlib.figure import Figure

from .support import AppClient, Community, assert_problem, paper_community, rendered_figures, running_app


@pytest.fixture
def figures(monkeypatch: pytest.MonkeyPatch) -> list[Figure]:
    """Every figure the service renders, so that the test reads the data behind the bytes."""
    return rendered_figures(monkeypatch)


def _cleared(client: AppClient, **extra: Any) -> tuple[Community, dict[str, Any]]:
    c = paper_community(client, start="2027-06-01T00:00:00+02:00", **extra)  # ahead: the default window
    r = client.post("/clear?include=schedules", json={"community_id": c.id})
    assert r.status_code == 200, r.text
    return c, r.json()


def _line(fig: Figure, gid: str, axis: int = 0) -> Any:
    return next(ln for ln in fig.axes[axis].get_lines() if ln.get_gid() == gid)


def test_prices_svg_plots_the_run_prices_cap_and_binding_intervals(client: AppClient, figures: list[Figure]) -> None:
    _, run = _cleared(client)
    r = client.get(f"/clearings/{run['id']}/prices.svg")
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "image/svg+xml"
    assert r.content.lstrip().startswith(b"<?xml") and b"<svg" in r.content
    (fig,) = figures
    ax = fig.axes[0]
    y = np.asarray(_line(fig, "prices").get_ydata(), dtype=float)
    assert np.allclose(y[:-1], run["prices"], rtol=0, atol=0)
    assert set(np.asarray(_line(fig, "cap").get_ydata(), dtype=float)) == {run["price_threshold"]}
    assert all(i["binding"] for i in run["intervals"])  # every interval binds: a note, not a plot shaded all over
    assert len(ax.patches) == 0 and "supply binds in all 6 intervals" in r.text
    assert ax.get_title() == f"Clearing run {run['id']}: price λ*(t)"
    assert "EUR/kWh" in ax.get_ylabel()  # the community's currency
    # the x axis is the interval start times (UTC by default), plus the end of the last interval
    xs = list(_line(fig, "prices").get_xdata())
    starts = [datetime.fromisoformat(i["start"].replace("Z", "+00:00")) for i in run["intervals"]]
    assert xs[:-1] == starts and xs[-1] == starts[-1] + timedelta(hours=1)
    assert "UTC" in ax.get_xlabel()
    # the text in the SVG is real text (svg.fonttype none): the legend names λ†
    assert "threshold λ† = 20" in r.text


def test_prices_png_is_a_png_of_the_same_plot(client: AppClient, figures: list[Figure]) -> None:
    _, run = _cleared(client)
    r = client.get(f"/clearings/{run['id']}/prices.png")
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "image/png"
    assert r.content[:8] == b"\x89PNG\r\n\x1a\n"
    y = np.asarray(_line(figures[0], "prices").get_ydata(), dtype=float)
    assert np.allclose(y[:-1], run["prices"])


def test_prices_plot_in_the_community_local_time_zone(client: AppClient, figures: list[Figure]) -> None:
    _, run = _cleared(client)
    r = client.get(f"/clearings/{run['id']}/prices.svg", params={"tz": "Europe/Berlin"})
    assert r.status_code == 200, r.text
    ax = figures[0].axes[0]
    xs = list(_line(figures[0], "prices").get_xdata())
    berlin = ZoneInfo("Europe/Berlin")
    assert xs[0] == datetime(2027, 6, 1, 0, 0, tzinfo=berlin) and xs[0].utcoffset() == timedelta(hours=2)
    assert "Europe/Berlin" in ax.get_xlabel() and "CEST" in ax.get_xlabel()
    # tick labels are formatted in that zone, not in UTC
    assert ax.xaxis.get_major_formatter()._tz == berlin  # type: ignore[attr-defined]
    bad = assert_problem(
        client.get(f"/clearings/{run['id']}/prices.svg", params={"tz": "Mars/Olympus"}), 422, "validation"
    )
    assert bad["detail"].startswith("query.tz:") and "Mars/Olympus" in bad["detail"]


def test_plots_default_to_the_community_time_zone(client: AppClient, figures: list[Figure]) -> None:
    c, run = _cleared(client, timezone="Australia/Sydney")
    assert client.get(f"/communities/{c.id}").json()["timezone"] == "Australia/Sydney"
    sydney = ZoneInfo("Australia/Sydney")
    for path in (f"/clearings/{run['id']}/prices.svg", f"/clearings/{run['id']}/schedule.svg"):
        figures.clear()
        assert client.get(path, token=c.tokens["b1"]).status_code == 200
        ax = figures[0].axes[-1]  # the bottom axis carries the time labels
        assert ax.xaxis.get_major_formatter()._tz == sydney  # type: ignore[attr-defined]
        assert "Australia/Sydney" in ax.get_xlabel()
    figures.clear()
    assert client.get(f"/clearings/{run['id']}/prices.svg", params={"tz": "UTC"}).status_code == 200
    xs = list(_line(figures[0], "prices").get_xdata())
    assert xs[0].utcoffset() == timedelta(0) and "UTC" in figures[0].axes[0].get_xlabel()


def test_community_time_zone_must_be_an_iana_name(client: AppClient) -> None:
    base = {"name": "tz", "horizon": 6, "price_threshold": 20.0}
    for bad in ("Mars/Olympus", "", 5, "../../etc/passwd"):
        problem = assert_problem(client.post("/communities", json={**base, "timezone": bad}), 422, "validation")
        assert any(e["loc"][-1] == "timezone" or "timezone" in str(e["loc"]) for e in problem["errors"]), problem
    assert client.post("/communities", json=base).json()["timezone"] == "UTC"


def test_schedule_svg_admin_sees_every_agent_an_agent_only_itself(client: AppClient, figures: list[Figure]) -> None:
    c, run = _cleared(client)
    r = client.get(f"/clearings/{run['id']}/schedule.svg")
    assert r.status_code == 200 and r.headers["content-type"] == "image/svg+xml"
    gids = {ln.get_gid() for ax in figures[0].axes for ln in ax.get_lines()}
    assert {"h:b1", "e:b1", "h:b2", "e:b2", "h:b3", "e:b3"} <= gids
    trades = {a["name"]: a["trades"] for a in run["agents"]}
    e_b2 = np.asarray(_line(figures[0], "e:b2", axis=1).get_ydata(), dtype=float)
    assert np.allclose(e_b2[:-1], trades["b2"])

    r = client.get(f"/clearings/{run['id']}/schedule.svg", token=c.tokens["b2"])
    assert r.status_code == 200, r.text
    gids = {ln.get_gid() for ax in figures[1].axes for ln in ax.get_lines()}
    assert {g for g in gids if g and re.match(r"[he]:", g)} == {"h:b2", "e:b2"}
    # nothing of the others in the SVG: no line (gid) and no text naming them (ids are hashes, so
    # a bare b"b1" may occur by chance)
    for other in (b"b1", b"b3"):
        assert b"h:" + other not in r.content and b"e:" + other not in r.content
        assert b">" + other + b"<" not in r.content
    # an agent sees the community's prices too
    assert client.get(f"/clearings/{run['id']}/prices.svg", token=c.tokens["b1"]).status_code == 200


def test_plots_need_the_same_auth_as_the_run(client: AppClient) -> None:
    c, run = _cleared(client)
    other = paper_community(client, "other")
    url = f"/clearings/{run['id']}/prices.svg"
    assert_problem(client.get(url, token=None), 401, "unauthorized")
    assert_problem(client.get(url, token=other.tokens["b1"]), 403, "forbidden")
    assert_problem(client.get(url, token=c.enrollment_key), 403, "forbidden")
    assert_problem(client.get(f"/clearings/{run['id']}/schedule.svg", token=other.tokens["b1"]), 403, "forbidden")
    assert_problem(client.get("/clearings/9999/prices.png"), 404, "not-found")


def test_plot_of_a_queued_run_is_409(db_path: Path) -> None:
    with running_app(db_path, embedded_worker=False) as client:  # no worker: the run stays queued
        c = paper_community(client)
        r = client.post("/clear?include=schedules", json={"community_id": c.id, "wait": False})
        assert r.status_code == 202
        body = assert_problem(client.get(f"/clearings/{r.json()['id']}/prices.svg"), 409, "conflict")
        assert "queued" in body["detail"] and "no prices" in body["detail"]
