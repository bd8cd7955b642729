"""Plots of clearing results: price trajectories, schedules and the shaping curve λ̄*(δ).

matplotlib with the Agg backend, no global pyplot state (each plot builds its own Figure),
deterministic output (fixed SVG hash salt, no dates in metadata).  Each ``*_figure``
function returns the Figure so that tests can read the plotted data; ``render`` turns a
Figure into SVG or PNG bytes.
"""

from __future__ import annotations

import io
import math
from collections.abc import Iterable, Mapping, Sequence
from datetime import datetime
from typing import Any

import matplotlib

matplotlib.use("Agg", force=True)

import numpy as np
from matplotlib import colormaps, rcParams
from matplotlib import dates as mdates
from matplotlib.figure import Figure

rcParams["svg.hashsalt"] = "microclear"
rcParams["svg.fonttype"] = "none"
rcParams["text.parse_math"] = False  # names and labels are plain text: "$\\frac{$" is a name, not TeX

FORMATS = ("svg", "png")
_MEDIA = {"svg": "image/svg+xml", "png": "image/png"}


def media_type(fmt: str) -> str:
    """The HTTP media type of a plot format."""
    return _MEDIA[fmt]


def render(fig: Figure, fmt: str) -> bytes:
    """The figure as SVG or PNG bytes, without timestamps (reproducible)."""
    if fmt not in FORMATS:
        raise ValueError(f"unknown plot format {fmt!r}; choose svg or png")
    buf = io.BytesIO()
    metadata: dict[str, str | None] = {"Date": None} if fmt == "svg" else {"Software": None}
    fig.savefig(buf, format=fmt, metadata=metadata, dpi=100)
    return buf.getvalue()


def _x(times: Sequence[datetime] | None, n: int) -> tuple[list[Any], str]:
    """n + 1 interval edges for n intervals (the last edge extrapolated) and the axis label."""
    if times is None:
        return list(range(n + 1)), "interval t"
    edges: list[Any] = list(times[: n + 1])
    if len(edges) == n and n > 0:
        step = times[1] - times[0] if n > 1 else None
        edges.append(times[-1] + step if step is not None else times[-1])
    if not times or times[0].tzinfo is None:
        return edges, "interval start (local time)"
    name, key = times[0].tzname() or "", getattr(times[0].tzinfo, "key", None)
    return edges, f"interval start ({key}, {name})" if key and key != name else f"interval start ({name})"


def _time_axis(ax: Any, times: Sequence[datetime] | None) -> None:
    """Tick labels in the time zone of ``times`` (matplotlib would otherwise print UTC)."""
    if not times or times[0].tzinfo is None:
        return
    tz = times[0].tzinfo
    locator = mdates.AutoDateLocator(tz=tz)  # type: ignore[no-untyped-call, arg-type]
    ax.xaxis.set_major_locator(locator)
    ax.xaxis.set_major_formatter(mdates.ConciseDateFormatter(locator, tz=tz))  # type: ignore[no-untyped-call, arg-type]


def _steps(values: Iterable[float]) -> list[float]:
    """Values repeated at the final edge so that a post-step covers the last interval."""
    vals = [float(v) for v in values]
    return [*vals, vals[-1]] if vals else vals


def price_figure(
    prices: Sequence[float] | Any,
    *,
    price_threshold: float | None = None,
    binding: Sequence[bool] | Any | None = None,
    times: Sequence[datetime] | None = None,
    currency: str = "currency",
    title: str = "Competitive-equilibrium price λ*_t",
    import_price: Sequence[float] | None = None,
    export_price: Sequence[float] | None = None,
) -> Figure:
    """λ*_t per interval as steps, λ† as a dashed line, binding intervals shaded; with a grid
    connection its import price π_t and export price ρ_t as thin steps (λ*_t ≤ π_t where the
    import is free to flow, ≥ ρ_t where the export is)."""
    fig = Figure(figsize=(8, 4))
    ax = fig.add_subplot()
    xs, xlabel = _x(times, len(prices))
    ax.step(xs, _steps(prices), where="post", color="tab:blue", label="price λ*_t", gid="prices")
    if import_price is not None:
        ax.step(
            xs, _steps(import_price), where="post", color="tab:purple", lw=1, label="import price π_t", gid="import"
        )
    if export_price is not None:
        ax.step(xs, _steps(export_price), where="post", color="tab:green", lw=1, label="export price ρ_t", gid="export")
    if price_threshold is not None:
        ax.axhline(
            price_threshold, color="tab:red", linestyle="--", label=f"threshold λ† = {price_threshold:g}", gid="cap"
        )
    if binding is not None:
        first = True
        for i, b in enumerate(binding):
            if b:
                ax.axvspan(xs[i], xs[i + 1], color="tab:orange", alpha=0.15, label="supply binds" if first else None)  # type: ignore[arg-type]
                first = False
    ax.set_xlabel(xlabel)
    _time_axis(ax, times)
    ax.set_ylabel(f"price ({currency}/kWh)")
    ax.set_title(title)
    ax.set_ylim(bottom=0)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best")
    if times is not None:
        fig.autofmt_xdate()
    fig.tight_layout()
    return fig


#: legend entries per column beside the schedule plot
LEGEND_ROWS = 20


def agent_colours(n: int) -> list[tuple[float, float, float, float]]:
    """``n`` distinguishable colours: the tab10 cycle up to 10 agents, else evenly spaced hues
    of a perceptual colormap (no colour repeats however many agents)."""
    if n <= 10:
        return [colormaps["tab10"](k) for k in range(n)]
    return [colormaps["turbo"](x) for x in np.linspace(0.05, 0.95, n)]


def _legend_room(n: int) -> float:
    """Inches of legend beside the plots for ``n`` entries (0 up to 10: the legend goes inside)."""
    return 1.6 * max(1, math.ceil(n / LEGEND_ROWS)) if n > 10 else 0.0


def _legend(fig: Figure, ax: Any, n: int, beside: float) -> None:
    """Lay ``fig`` out with one legend: inside ``ax`` up to 10 entries; beyond, beside every plot in
    columns of :data:`LEGEND_ROWS`, never over the lines."""
    right = 1.0 - beside / fig.get_figwidth()
    if n > 10:
        handles, labels = ax.get_legend_handles_labels()
        columns = math.ceil(n / LEGEND_ROWS)
        fig.legend(handles, labels, loc="upper left", bbox_to_anchor=(right, 0.98), fontsize="small", ncols=columns)
    elif n:
        ax.legend(loc="best", fontsize="small")
    fig.tight_layout(rect=(0.0, 0.0, right, 1.0))


def schedule_figure(
    agents: Mapping[str, Mapping[str, Sequence[float]]],
    *,
    times: Sequence[datetime] | None = None,
) -> Figure:
    """Each agent's energy use h_i(t) (kWh) and trade e_i(t) (kWh, > 0 sells) per interval."""
    beside = _legend_room(len(agents))
    fig = Figure(figsize=(8 + beside, 6))
    ax_h, ax_e = fig.subplots(2, 1, sharex=True)
    n = len(next(iter(agents.values()))["h"]) if agents else 0
    xs, xlabel = _x(times, n)
    for (name, data), colour in zip(agents.items(), agent_colours(len(agents)), strict=True):
        ax_h.step(xs, _steps(data["h"]), where="post", label=name, gid=f"h:{name}", color=colour)
        ax_e.step(xs, _steps(data["e"]), where="post", label=name, gid=f"e:{name}", color=colour)
    ax_h.set_ylabel("energy use h_i (kWh)")
    ax_e.set_ylabel("trade e_i (kWh, + sells)")
    ax_e.axhline(0.0, color="black", linewidth=0.8)
    ax_e.set_xlabel(xlabel)
    _time_axis(ax_e, times)
    ax_h.set_title("Schedules at the competitive equilibrium")
    for ax in (ax_h, ax_e):
        ax.grid(True, alpha=0.3)
    _legend(fig, ax_h, len(agents), beside)
    return fig


def payments_figure(
    payments: Mapping[str, Sequence[float]],
    *,
    times: Sequence[datetime] | None = None,
    currency: str = "currency",
    title: str = "Payments per building",
) -> Figure:
    """Each building's payment λ*_t e_i(t) per interval (> 0 paid to it) and its total as a bar,
    one colour per building in both panels (distinct beyond 10, the legend beside)."""
    beside = _legend_room(len(payments))
    fig = Figure(figsize=(8 + beside, 6.5))
    ax_t, ax_b = fig.subplots(2, 1, gridspec_kw={"height_ratios": [3, 2]})
    n = len(next(iter(payments.values()))) if payments else 0
    xs, xlabel = _x(times, n)
    colours = agent_colours(len(payments))
    for (name, values), colour in zip(payments.items(), colours, strict=True):
        ax_t.step(xs, _steps(values), where="post", label=name, gid=f"pay:{name}", color=colour)
    ax_t.axhline(0.0, color="black", linewidth=0.8)
    ax_t.set_ylabel(f"payment ({currency}, + paid to it)")
    ax_t.set_xlabel(xlabel)
    _time_axis(ax_t, times)
    ax_t.set_title(title)
    names = list(payments)
    totals = [float(sum(v)) for v in payments.values()]
    bars = ax_b.bar(range(len(names)), totals, color=colours, gid="totals")
    for bar, name in zip(bars, names, strict=True):
        bar.set_gid(f"total:{name}")
    ax_b.set_xticks(range(len(names)), names, rotation=90 if len(names) > 10 else 0, fontsize="small")
    ax_b.axhline(0.0, color="black", linewidth=0.8)
    ax_b.set_ylabel(f"total ({currency})")
    for ax in (ax_t, ax_b):
        ax.grid(True, alpha=0.3)
    _legend(fig, ax_t, len(payments), beside)
    return fig


def shaping_figure(
    trace: Sequence[tuple[float, float]],
    *,
    delta_max: float,
    price_threshold: float,
    curve: Sequence[tuple[float, float]] | None = None,
) -> Figure:
    """λ̄*(δ) against δ (the bisection points, and an optional curve), λ† and δ_max marked."""
    fig = Figure(figsize=(7, 4))
    ax = fig.add_subplot()
    if curve:
        cs = sorted(curve)
        ax.plot([c[0] for c in cs], [c[1] for c in cs], color="tab:blue", label="λ̄*(δ)", gid="curve")
    pts = sorted(trace)
    ax.plot(
        [p[0] for p in pts],
        [p[1] for p in pts],
        "o-",
        color="tab:green",
        ms=4,
        lw=1,
        label="bisection (L_k, λ_k)",
        gid="trace",
    )
    ax.set_xscale("log")
    ax.axhline(price_threshold, color="tab:red", linestyle="--", label=f"λ† = {price_threshold:g}", gid="cap")
    ax.axvline(delta_max, color="tab:purple", linestyle=":", label=f"δ_max = {delta_max:.6g}", gid="delta_max")
    ax.set_xlabel("δ (cap on q_i)")
    ax.set_ylabel("λ̄*(δ) = max_t λ*_t (currency/kWh)")
    ax.set_title("Social shaping: Algorithm 1")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best")
    fig.tight_layout()
    return fig
