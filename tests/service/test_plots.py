"""Plots show the data they claim to show, and render reproducibly."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from datetime import UTC, datetime, timedelta
from pathlib import Path

import numpy as np
import pytest

import solver
from service.domain import charts as plots
from tests.conftest import EXAMPLES


def _result() -> solver.ClearingResult:
    return solver.clear(solver.load_market(EXAMPLES / "paper_finite.json"))


def test_price_figure_plots_prices_cap_and_binding_intervals() -> None:
    r = _result()
    fig = plots.price_figure(r.prices, price_threshold=20.0, binding=r.binding)
    ax = fig.axes[0]
    line = next(ln for ln in ax.get_lines() if ln.get_gid() == "prices")
    y = np.asarray(line.get_ydata(), dtype=float)
    assert np.allclose(y[:-1], r.prices) and y[-1] == r.prices[-1]
    assert list(np.asarray(line.get_xdata())) == list(range(7))
    cap = next(ln for ln in ax.get_lines() if ln.get_gid() == "cap")
    assert set(np.asarray(cap.get_ydata(), dtype=float)) == {20.0}
    assert len(ax.patches) == int(np.sum(r.binding))
    assert "currency/kWh" in ax.get_ylabel()


def test_price_figure_uses_interval_timestamps() -> None:
    start = datetime(2026, 1, 1, tzinfo=UTC)
    times = [start + timedelta(minutes=30 * t) for t in range(4)]
    fig = plots.price_figure([1.0, 2.0, 0.0, 3.0], times=times)
    line = fig.axes[0].get_lines()[0]
    xs = list(line.get_xdata())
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
    assert len(colours) == 25 and len({tuple(np.round(c, 6)) for c in colours.values()}) == 25  # no colour repeats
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


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "service.cli", *args], capture_output=True, text=True, timeout=120)


def test_cli_clear_writes_plot_and_csv(tmp_path: Path) -> None:
    png, csv_path = tmp_path / "prices.png", tmp_path / "prices.csv"
    proc = _cli("clear", str(EXAMPLES / "paper_finite.json"), "--plot", str(png), "--csv", str(csv_path), "--json")
    assert proc.returncode == 0, proc.stderr
    prices = json.loads(proc.stdout)["prices"]
    assert png.read_bytes()[:4] == b"\x89PNG"
    with csv_path.open() as fh:
        rows = list(csv.DictReader(fh))
    assert [float(r["price_per_kwh"]) for r in rows] == prices
    assert [int(r["t"]) for r in rows] == list(range(6))


def test_cli_plot_rejects_unknown_extension(tmp_path: Path) -> None:
    proc = _cli("clear", str(EXAMPLES / "paper_finite.json"), "--plot", str(tmp_path / "p.gif"))
    assert proc.returncode == 2 and ".png or .svg" in proc.stderr
    assert not (tmp_path / "p.gif").exists()


def test_cli_shape_plot_and_no_progress_bar_off_terminal(tmp_path: Path) -> None:
    svg = tmp_path / "shape.svg"
    proc = _cli("shape", str(EXAMPLES / "paper_finite.json"), "--steps", "8", "--plot", str(svg))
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
    assert len({tuple(np.round(ln.get_color(), 6)) for ln in lines.values()}) == 25  # no colour repeats
    bars = {str(p.get_gid())[6:]: p for p in fig.axes[1].patches}
    for name, values in data.items():  # each total is the sum of the building's payments, in its colour
        assert bars[name].get_height() == pytest.approx(sum(values))
        assert np.allclose(bars[name].get_facecolor(), lines[name].get_color())
    assert [t.get_text() for t in fig.axes[1].get_xticklabels()] == list(data)
    (legend,) = fig.legends
    fig.canvas.draw()
    box = legend.get_window_extent()
    assert box.x1 <= fig.bbox.x1 + 1 and all(box.x0 >= ax.get_window_extent().x1 for ax in fig.axes)
    assert "AUD" in fig.axes[0].get_ylabel()
