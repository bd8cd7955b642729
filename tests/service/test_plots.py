"""Plots show the data they claim to show, and render reproducibly."""

from __future__ import annotations

import csv
import itertools
import json
import re
from collections.abc import Iterable
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any, cast
from xml.etree import ElementTree
from zoneinfo import ZoneInfo

import numpy as np
import pytest
from matplotlib.patches import Rectangle

import solver
from service.domain import charts as plots
from tests.cli import run_cli
from tests.conftest import EXAMPLES

#: a line's colour as charts.agent_colours gives it (matplotlib types get_color() as any ColorType)
RGBA = tuple[float, float, float, float]


def _result() -> solver.ClearingResult:
    return solver.clear(solver.load_market(EXAMPLES / "paper_finite.json"))


def test_price_figure_plots_prices_cap_and_binding_intervals() -> None:
    r = _result()
    binding = [True, True, False, True, True, True]  # two runs of binding intervals: two shaded spans
    fig = plots.price_figure(r.prices, price_threshold=20.0, binding=binding)
    ax = fig.axes[0]
    line = next(ln for ln in ax.get_lines() if ln.get_gid() == "prices")
    y = np.asarray(line.get_ydata(), dtype=float)
    assert np.allclose(y[:-1], r.prices) and y[-1] == r.prices[-1]
    assert list(np.asarray(line.get_xdata())) == list(range(7))
    cap = next(ln for ln in ax.get_lines() if ln.get_gid() == "cap")
    assert set(np.asarray(cap.get_ydata(), dtype=float)) == {20.0}
    assert [p.get_gid() for p in ax.patches] == ["binding:0-2", "binding:3-6"]
    assert "currency/kWh" in ax.get_ylabel()


def _svg_texts(svg: bytes) -> list[str]:
    """The text elements of a rendered SVG (real text: ``svg.fonttype`` is none)."""
    root = ElementTree.fromstring(svg)
    return ["".join(t.itertext()).strip() for t in root.iter("{http://www.w3.org/2000/svg}text")]


def _gids(ax: Any) -> set[str]:
    return {str(a.get_gid()) for a in [*ax.get_lines(), *ax.patches, *ax.texts] if a.get_gid()}


def test_price_plot_text_names_lambda_in_unicode_without_a_literal_underscore() -> None:
    r = _result()
    fig = plots.price_figure(r.prices, price_threshold=20.0, binding=r.binding, import_price=[1.0] * 6)
    texts = _svg_texts(plots.render(fig, "svg"))
    assert "Competitive-equilibrium price λ*(t)" in texts
    assert {"price λ*(t)", "import price π(t)", "threshold λ† = 20"} <= set(texts)
    assert not [t for t in texts if "_" in t or "$" in t]  # no "λ*_t", no unparsed TeX
    shaping = _svg_texts(plots.render(plots.shaping_figure([(0.5, 400.0)], delta_max=0.024, price_threshold=20), "svg"))
    schedule = _svg_texts(plots.render(plots.schedule_figure({"b1": {"h": [1.0, 2.0], "e": [0.5, -0.5]}}), "svg"))
    assert "cap δₘₐₓ = 0.024" in shaping and "energy use hᵢ(t) (kWh)" in schedule
    assert not [t for t in shaping + schedule if "_" in t or "$" in t]


def test_price_axis_is_scaled_to_small_prices_and_names_an_off_scale_threshold() -> None:
    small = [0.012, 0.004, 0.0, 0.02]  # a sunny day's prices, far below λ† = 0.3
    fig = plots.price_figure(small, price_threshold=0.3)
    ax = fig.axes[0]
    bottom, top = ax.get_ylim()
    assert bottom == 0.0 and 0.02 < top < 0.03  # the prices fill the axis; λ† does not stretch it
    assert "cap" not in _gids(ax)
    (note,) = [t for t in ax.texts if t.get_gid() == "cap-note"]
    assert "λ† = 0.3 is off the scale (15× the highest price)" in note.get_text()
    assert note.get_text() in _svg_texts(plots.render(fig, "svg"))
    # within 3× of the highest price λ† is a dashed line on the axis
    fig = plots.price_figure([5.0, 9.0, 7.0], price_threshold=20.0)
    assert "cap" in _gids(fig.axes[0]) and fig.axes[0].get_ylim()[1] >= 20.0
    assert "cap-note" not in _gids(fig.axes[0])
    # every price 0: the axis runs up to λ† (there is no data scale to keep)
    assert plots.price_figure([0.0, 0.0], price_threshold=20.0).axes[0].get_ylim()[1] >= 20.0


def test_intervals_above_the_threshold_are_drawn_red_on_the_price_line() -> None:
    r = solver.clear(solver.load_market(EXAMPLES / "paper_infinite_s1.json"))
    fig = plots.price_figure(r.prices, price_threshold=20.0, binding=r.binding)
    ax = fig.axes[0]
    above = next(ln for ln in ax.get_lines() if ln.get_gid() == "above")
    y = np.asarray(above.get_ydata(), dtype=float)[:-1]
    expected = r.prices > 20.0 * (1 + 1e-4) + 1e-9  # the solver's rule for "above λ†"
    assert 0 < expected.sum() < len(r.prices)
    assert np.array_equal(~np.isnan(y), expected) and np.allclose(y[expected], r.prices[expected])
    assert f"above λ† ({int(expected.sum())} of {len(r.prices)} intervals)" in _svg_texts(plots.render(fig, "svg"))
    # a price shaped to λ† within the solver's accuracy is not marked
    fig = plots.price_figure([10.0, 20.0 + 1e-6], price_threshold=20.0)
    assert "above" not in _gids(fig.axes[0])


def test_when_every_interval_binds_the_plot_says_so_instead_of_shading_everything() -> None:
    prices = [30.0, 25.0, 10.0, 5.0]
    fig = plots.price_figure(prices, price_threshold=20.0, binding=[True] * 4)
    ax = fig.axes[0]
    assert len(ax.patches) == 0  # nothing shaded
    texts = _svg_texts(plots.render(fig, "svg"))
    assert "supply binds in all 4 intervals" in texts and "above λ† (2 of 4 intervals)" in texts


def test_a_one_day_series_is_labelled_with_its_start_date_in_iso_form() -> None:
    sydney = ZoneInfo("Australia/Sydney")
    start = datetime(2026, 1, 20, 0, 0, tzinfo=sydney)
    times = [start + timedelta(hours=h) for h in range(24)]  # 00:00 to 24:00: the last edge is 21 Jan
    fig = plots.price_figure([0.1] * 24, times=times)
    ax = fig.axes[0]
    assert ax.get_xlabel() == "interval start, 2026-01-20 (Australia/Sydney, AEDT)"
    fig.canvas.draw()
    ticks = [t.get_text() for t in ax.get_xticklabels() if t.get_text()]
    assert ticks and all(re.fullmatch(r"\d\d:\d\d|\d\d-\d\d", t) for t in ticks), ticks  # 24-hour, ISO dates
    assert ax.xaxis.get_offset_text().get_text() == ""  # no corner date (it named the last tick's day)
    texts = _svg_texts(plots.render(fig, "svg"))
    assert not [t for t in texts if "2026-01-21" in t or "Jan" in t]
    # a series over several days names its first and last day
    days = [start + timedelta(hours=6 * k) for k in range(12)]
    assert (
        plots.price_figure([0.1] * 12, times=days)
        .axes[0]
        .get_xlabel()
        .startswith("interval start, 2026-01-20 to 2026-01-22")
    )


@pytest.mark.parametrize(
    "trace",
    [
        [(0.5, 400.0), (0.25, 200.0), (0.125, 100.0), (0.0625, 50.0), (0.03125, 25.0), (0.0234, 19.0), (0.024, 20.0)],
        [(10.0**k, 10.0 + k) for k in range(-6, 4)],  # nine decades
        [(0.0240, 19.9), (0.0241, 20.0), (0.0242, 20.1)],  # less than a decade
    ],
)
def test_shaping_plot_log_ticks_are_plain_numbers_that_do_not_overlap(trace: list[tuple[float, float]]) -> None:
    fig = plots.shaping_figure(trace, delta_max=trace[-1][0], price_threshold=20.0)
    ax = fig.axes[0]
    fig.canvas.draw()
    lo, hi = ax.get_xlim()
    labels = [t for t in ax.get_xticklabels() if t.get_text() and lo <= t.get_position()[0] <= hi]
    labels += [t for t in ax.xaxis.get_minorticklabels() if t.get_text() and lo <= t.get_position()[0] <= hi]
    assert len(labels) >= 2
    assert all(re.fullmatch(r"[0-9.e+-]+", t.get_text()) for t in labels), [t.get_text() for t in labels]
    boxes = sorted((t.get_window_extent() for t in labels), key=lambda b: b.x0)
    assert all(a.x1 + 3 < b.x0 for a, b in itertools.pairwise(boxes))  # no two labels overlap or touch


def test_cli_clear_of_an_infinite_horizon_shows_zero_after_and_certified(tmp_path: Path) -> None:
    expected = solver.clear(solver.load_market(EXAMPLES / "paper_infinite_s1.json")).infinite
    assert expected is not None and expected["certified"] is True
    k = expected["zero_after"]
    svg = tmp_path / "inf.svg"
    proc = run_cli("clear", str(EXAMPLES / "paper_infinite_s1.json"), "--plot", str(svg))
    assert proc.returncode == 0, proc.stderr
    summary = proc.stdout.splitlines()[-1]
    assert summary.startswith(f"infinite horizon: certified; zero_after = {k} (λ*(t) = 0 for t > {k}")
    assert f"solved over {expected['horizon_used']} intervals" in summary
    texts = _svg_texts(svg.read_bytes())
    assert "Competitive-equilibrium price λ*(t) (infinite horizon, certified)" in texts
    assert f"λ*(t) = 0 after t = {k} (zero_after)" in texts


def test_price_figure_uses_interval_timestamps() -> None:
    start = datetime(2026, 1, 1, tzinfo=UTC)
    times = [start + timedelta(minutes=30 * t) for t in range(4)]
    fig = plots.price_figure([1.0, 2.0, 0.0, 3.0], times=times)
    line = fig.axes[0].get_lines()[0]
    xs = list(cast("Iterable[datetime]", line.get_xdata()))  # the x data as given: matplotlib types it ArrayLike
    assert xs[0] == times[0] and xs[-1] == times[-1] + timedelta(minutes=30)
    assert "UTC" in fig.axes[0].get_xlabel()


def test_render_is_deterministic_and_typed() -> None:
    r = _result()
    svg1 = plots.render(plots.price_figure(r.prices, price_threshold=20.0), "svg")
    svg2 = plots.render(plots.price_figure(r.prices, price_threshold=20.0), "svg")
    assert svg1 == svg2 and svg1.lstrip().startswith(b"<?xml")
    png = plots.render(plots.price_figure(r.prices), "png")
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    assert plots.media_type("svg") == "image/svg+xml"


def test_schedule_figure_has_one_line_per_agent_and_quantity() -> None:
    r = _result()
    data = {a.name: {"h": a.resource_use.tolist(), "e": a.trades.tolist()} for a in r.agents}
    fig = plots.schedule_figure(data)
    gids = {ln.get_gid() for ax in fig.axes for ln in ax.get_lines()}
    assert {"h:b1", "e:b1", "h:b3", "e:b3"} <= gids
    e_b2 = next(ln for ln in fig.axes[1].get_lines() if ln.get_gid() == "e:b2")
    assert np.allclose(np.asarray(e_b2.get_ydata(), dtype=float)[:-1], r.agent("b2").trades)


def test_schedule_figure_with_25_agents_has_distinct_colours_and_a_legend_inside_the_figure() -> None:
    rng = np.random.default_rng(0)
    data = {f"h{k:02d}": {"h": rng.uniform(0, 1, 6).tolist(), "e": rng.uniform(-1, 1, 6).tolist()} for k in range(25)}
    fig = plots.schedule_figure(data)
    colours = {ln.get_gid(): ln.get_color() for ln in fig.axes[0].get_lines() if str(ln.get_gid()).startswith("h:")}
    assert len(colours) == 25
    assert len({tuple(np.round(cast(RGBA, c), 6)) for c in colours.values()}) == 25  # no colour repeats
    assert all(
        ln.get_color() == colours["h:" + str(ln.get_gid())[2:]]
        for ln in fig.axes[1].get_lines()
        if str(ln.get_gid()).startswith("e:")
    )  # an agent has one colour in both panels
    (legend,) = fig.legends
    assert [t.get_text() for t in legend.get_texts()] == list(data)
    fig.canvas.draw()  # lay out, then check the legend sits inside the figure and beside both plots
    box = legend.get_window_extent()
    figure_box = fig.bbox
    assert box.x0 >= figure_box.x0 and box.x1 <= figure_box.x1 + 1 and box.y0 >= figure_box.y0 - 1
    assert all(box.x0 >= ax.get_window_extent().x1 for ax in fig.axes)


def test_shaping_figure_marks_delta_max() -> None:
    fig = plots.shaping_figure([(0.5, 400.0), (0.25, 200.0)], delta_max=0.024, price_threshold=20.0)
    dm = next(ln for ln in fig.axes[0].get_lines() if ln.get_gid() == "delta_max")
    assert set(np.asarray(dm.get_xdata(), dtype=float)) == {0.024}
    tr = next(ln for ln in fig.axes[0].get_lines() if ln.get_gid() == "trace")
    assert list(np.asarray(tr.get_xdata(), dtype=float)) == [0.25, 0.5]


def test_cli_clear_writes_plot_and_csv(tmp_path: Path) -> None:
    png, csv_path = tmp_path / "prices.png", tmp_path / "prices.csv"
    proc = run_cli("clear", str(EXAMPLES / "paper_finite.json"), "--plot", str(png), "--csv", str(csv_path), "--json")
    assert proc.returncode == 0, proc.stderr
    prices = json.loads(proc.stdout)["prices"]
    assert png.read_bytes()[:4] == b"\x89PNG"
    with csv_path.open() as fh:
        rows = list(csv.DictReader(fh))
    assert [float(r["price_per_kwh"]) for r in rows] == prices
    assert [int(r["t"]) for r in rows] == list(range(6))


def test_cli_plot_rejects_unknown_extension(tmp_path: Path) -> None:
    proc = run_cli("clear", str(EXAMPLES / "paper_finite.json"), "--plot", str(tmp_path / "p.gif"))
    assert proc.returncode == 2 and ".png or .svg" in proc.stderr
    assert not (tmp_path / "p.gif").exists()


def test_cli_shape_plot_and_no_progress_bar_off_terminal(tmp_path: Path) -> None:
    svg = tmp_path / "shape.svg"
    proc = run_cli(
        "shape", str(EXAMPLES / "paper_finite.json"), "--method", "bisection", "--steps", "8", "--plot", str(svg)
    )
    assert proc.returncode == 0, proc.stderr
    # not a terminal: no progress bar, only the line saying what was written
    assert proc.stderr == f"microclear: wrote the bisection plot (svg) to {svg}\n"
    assert b"<svg" in svg.read_bytes()


def test_payments_figure_with_25_buildings_has_distinct_colours_totals_and_a_legend_beside() -> None:
    rng = np.random.default_rng(1)
    data = {f"h{k:02d}": rng.uniform(-2, 2, 8).tolist() for k in range(25)}
    fig = plots.payments_figure(data, currency="AUD")
    lines = {str(ln.get_gid())[4:]: ln for ln in fig.axes[0].get_lines() if str(ln.get_gid()).startswith("pay:")}
    assert list(lines) == list(data)
    assert len({tuple(np.round(cast(RGBA, ln.get_color()), 6)) for ln in lines.values()}) == 25  # no colour repeats
    bars = {str(p.get_gid())[6:]: p for p in fig.axes[1].patches}
    for name, values in data.items():  # each total is the sum of the building's payments, in its colour
        bar = bars[name]
        assert isinstance(bar, Rectangle) and bar.get_height() == pytest.approx(sum(values))
        assert np.allclose(bar.get_facecolor(), lines[name].get_color())
    assert [t.get_text() for t in fig.axes[1].get_xticklabels()] == list(data)
    (legend,) = fig.legends
    fig.canvas.draw()
    box = legend.get_window_extent()
    assert box.x1 <= fig.bbox.x1 + 1 and all(box.x0 >= ax.get_window_extent().x1 for ax in fig.axes)
    assert "AUD" in fig.axes[0].get_ylabel()
