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
from matplotlib import colormaps, rcParams, ticker
from matplotlib import dates as mdates
from matplotlib.figure import Figure

rcParams["svg.hashsalt"] = "microclear"
rcParams["svg.fonttype"] = "none"
rcParams["text.parse_math"] = False  # names and labels are plain text: "$\\frac{$" is a name, not TeX

# the formats and their media types live apart from matplotlib (service.domain.plot_formats),
# so that the API's routes can be declared without importing it; here for the plot functions' callers
from service.domain.plot_formats import FORMATS as FORMATS  # noqa: E402
from service.domain.plot_formats import media_type as media_type  # noqa: E402


def render(fig: Figure, fmt: str) -> bytes:
    """The figure as SVG or PNG bytes, without timestamps (reproducible)."""
    if fmt not in FORMATS:
        raise ValueError(f"unknown plot format {fmt!r}; choose svg or png")
    buf = io.BytesIO()
    metadata: dict[str, str | None] = {"Date": None} if fmt == "svg" else {"Software": None}
    fig.savefig(buf, format=fmt, metadata=metadata, dpi=100)
    return buf.getvalue()


#: a price is above λ† when λ*(t) > λ†·(1 + ABOVE_RTOL) + ABOVE_ATOL: the solver's own rule
#: (``solver.RollingResult.above_threshold``, ``ClearingResult.within_threshold``), so that a price
#: shaped to λ† within the solver's accuracy is not marked
ABOVE_RTOL, ABOVE_ATOL = 1e-4, 1e-9
#: λ† is drawn as a line when it lies within this factor of the highest plotted value; higher, it
#: would squash the prices against zero, so it is named in a note at the top of the plot instead
THRESHOLD_IN_RANGE = 3.0
#: ticks and labels of a time axis: ISO-like (2027-06-01, 13:00), 24-hour clock
_DATE_FORMATS = ["%Y", "%Y-%m", "%m-%d", "%H:%M", "%H:%M", "%S.%f"]
_ZERO_FORMATS = ["", "%Y", "%Y-%m", "%m-%d", "%H:%M", "%H:%M"]


def above_threshold(prices: Iterable[float], price_threshold: float | None) -> list[bool]:
    """Per interval: λ*(t) > λ† up to the solver's accuracy (all False without a λ†)."""
    vals = [float(p) for p in prices]
    if price_threshold is None:
        return [False] * len(vals)
    bound = price_threshold * (1.0 + ABOVE_RTOL) + ABOVE_ATOL
    return [p > bound for p in vals]


def _x(times: Sequence[datetime] | None, n: int) -> tuple[list[Any], str]:
    """n + 1 interval edges for n intervals (the last edge extrapolated) and the axis label.

    The label names the local date of the first interval (of the first and last one when the
    series spans several days) and the time zone; the ticks show times (and ``MM-DD`` at midnight).
    """
    if times is None:
        return list(range(n + 1)), "interval t"
    edges: list[Any] = list(times[: n + 1])
    if len(edges) == n and n > 0:
        step = times[1] - times[0] if n > 1 else None
        edges.append(times[-1] + step if step is not None else times[-1])
    if not times:
        return edges, "interval start"
    first, last = times[0].date().isoformat(), times[min(n, len(times)) - 1].date().isoformat()
    days = first if first == last else f"{first} to {last}"
    if times[0].tzinfo is None:
        return edges, f"interval start, {days} (local time)"
    name, key = times[0].tzname() or "", getattr(times[0].tzinfo, "key", None)
    zone = f"{key}, {name}" if key and key != name else name
    return edges, f"interval start, {days} ({zone})"


def _time_axis(ax: Any, times: Sequence[datetime] | None) -> None:
    """Tick labels in the time zone of ``times`` (matplotlib would otherwise print UTC), ISO-like,
    with no offset text in the corner (it would name the last tick's date; the label names the
    first interval's)."""
    if not times or times[0].tzinfo is None:
        return
    tz = times[0].tzinfo
    locator = mdates.AutoDateLocator(tz=tz)  # type: ignore[no-untyped-call]
    formatter = mdates.ConciseDateFormatter(  # type: ignore[no-untyped-call]
        locator,
        tz=tz,
        formats=_DATE_FORMATS,
        zero_formats=_ZERO_FORMATS,
        show_offset=False,
    )
    ax.xaxis.set_major_locator(locator)
    ax.xaxis.set_major_formatter(formatter)


def _steps(values: Iterable[float]) -> list[float]:
    """Values repeated at the final edge so that a post-step covers the last interval."""
    vals = [float(v) for v in values]
    return [*vals, vals[-1]] if vals else vals


def _runs(flags: Sequence[bool]) -> list[tuple[int, int]]:
    """The maximal runs of consecutive True flags as half-open index ranges [i, j)."""
    out: list[tuple[int, int]] = []
    for i, f in enumerate(flags):
        if f and out and out[-1][1] == i:
            out[-1] = (out[-1][0], i + 1)
        elif f:
            out.append((i, i + 1))
    return out


def _price_limits(ax: Any, series: Sequence[Sequence[float]], price_threshold: float | None) -> bool:
    """Scale the price axis to the plotted values; True when λ† lies on that scale.

    The axis runs from min(0, lowest value) to the highest value (λ† included when it is at
    most :data:`THRESHOLD_IN_RANGE` times the highest value, or when every value is 0), with
    room above for the note that names an off-scale λ†.
    """
    vals = [float(v) for s in series for v in s if math.isfinite(float(v))]
    top, bottom = max(vals, default=0.0), min(0.0, min(vals, default=0.0))
    on_scale = price_threshold is not None and (top <= 0.0 or price_threshold <= THRESHOLD_IN_RANGE * top)
    if on_scale and price_threshold is not None:
        top = max(top, price_threshold)
    if top <= bottom:
        top = bottom + 1.0
    room = 0.06 if on_scale or price_threshold is None else 0.14  # room for the note above the prices
    ax.set_ylim(bottom, top + room * (top - bottom))
    return on_scale


def price_figure(
    prices: Sequence[float] | Any,
    *,
    price_threshold: float | None = None,
    binding: Sequence[bool] | Any | None = None,
    times: Sequence[datetime] | None = None,
    currency: str = "currency",
    title: str = "Competitive-equilibrium price λ*(t)",
    import_price: Sequence[float] | None = None,
    export_price: Sequence[float] | None = None,
    zero_after: int | None = None,
    certified: bool | None = None,
) -> Figure:
    """λ*(t) per interval as steps, with a grid connection its import price π(t) and export
    price ρ(t) as thin steps (λ*(t) ≤ π(t) where the import is free to flow, ≥ ρ(t) where the
    export is).

    The price axis is scaled to these values (:func:`_price_limits`): λ† is a dashed line when
    on that scale, else a note at the top says how far above it is.  Intervals priced above λ†
    (:func:`above_threshold`) are drawn thick in red on the price line.  Intervals where the
    supply binds (Σ_i h_i(t) = C(t)) are shaded, one span per run of consecutive intervals, when some
    but not all bind; when all bind, a
    legend note says so instead of shading the whole plot.  For an infinite horizon,
    ``zero_after`` (Theorem 8's N̄: λ*(t) = 0 for t > N̄) is a dotted line and ``certified``
    is in the title.
    """
    fig = Figure(figsize=(8, 4))
    ax = fig.add_subplot()
    n = len(prices)
    xs, xlabel = _x(times, n)
    ax.step(xs, _steps(prices), where="post", color="tab:blue", label="price λ*(t)", gid="prices")
    if import_price is not None:
        ax.step(
            xs, _steps(import_price), where="post", color="tab:purple", lw=1, label="import price π(t)", gid="import"
        )
    if export_price is not None:
        ax.step(
            xs, _steps(export_price), where="post", color="tab:green", lw=1, label="export price ρ(t)", gid="export"
        )
    plotted = [list(prices), *(s for s in (import_price, export_price) if s is not None)]
    on_scale = _price_limits(ax, plotted, price_threshold)
    if price_threshold is not None and on_scale:
        ax.axhline(
            price_threshold, color="tab:red", linestyle="--", label=f"threshold λ† = {price_threshold:g}", gid="cap"
        )
    elif price_threshold is not None:
        top = max((float(v) for s in plotted for v in s), default=0.0)
        ax.text(
            0.99,
            0.97,
            f"↑ threshold λ† = {price_threshold:g} is off the scale ({price_threshold / top:.3g}× the highest price)",
            transform=ax.transAxes,
            ha="right",
            va="top",
            fontsize="small",
            color="tab:red",
            gid="cap-note",
        )
    above = above_threshold(prices, price_threshold)
    if any(above):
        marked = [float(p) if a else math.nan for p, a in zip(prices, above, strict=True)]
        ax.step(
            xs,
            _steps(marked),
            where="post",
            color="tab:red",
            lw=3,
            label=f"above λ† ({sum(above)} of {n} intervals)",
            gid="above",
        )
    if binding is not None:
        binds = [bool(b) for b in binding]
        if binds and all(binds):
            ax.plot([], [], " ", label=f"supply binds in all {n} intervals", gid="binding-note")
        else:
            for k, (i, j) in enumerate(_runs(binds)):
                ax.axvspan(
                    xs[i],
                    xs[j],
                    color="tab:orange",
                    alpha=0.15,
                    lw=0,
                    label="supply binds" if k == 0 else None,
                    gid=f"binding:{i}-{j}",
                )
    if zero_after is not None and zero_after + 1 < len(xs):
        ax.axvline(
            xs[zero_after + 1],
            color="tab:gray",
            linestyle=":",
            label=f"λ*(t) = 0 after t = {zero_after} (zero_after)",
            gid="zero_after",
        )
    if certified is not None:
        title = f"{title} (infinite horizon, {'certified' if certified else 'NOT certified'})"
    ax.set_xlabel(xlabel)
    _time_axis(ax, times)
    ax.set_ylabel(f"price ({currency}/kWh)")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize="small")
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
    soc: Mapping[str, Sequence[float]] | None = None,
) -> Figure:
    """Each agent's energy use h_i(t) (kWh) and trade e_i(t) (kWh, > 0 sells) per interval; with
    ``soc``, a third panel of each storage device's state of charge x_i(t) (kWh) at the interval
    edges t = 0 … N (NaN where an EV is away: a gap)."""
    soc = {name: values for name, values in (soc or {}).items() if name in agents}
    beside = _legend_room(len(agents))
    fig = Figure(figsize=(8 + beside, 8.5 if soc else 6))
    axes = fig.subplots(3 if soc else 2, 1, sharex=True)
    ax_h, ax_e = axes[0], axes[1]
    n = len(next(iter(agents.values()))["h"]) if agents else 0
    xs, xlabel = _x(times, n)
    for (name, data), colour in zip(agents.items(), agent_colours(len(agents)), strict=True):
        ax_h.step(xs, _steps(data["h"]), where="post", label=name, gid=f"h:{name}", color=colour)
        ax_e.step(xs, _steps(data["e"]), where="post", label=name, gid=f"e:{name}", color=colour)
        if name in soc:
            axes[2].plot(xs, [float(v) for v in soc[name]], label=name, gid=f"soc:{name}", color=colour, marker=".")
    ax_h.set_ylabel("energy use hᵢ(t) (kWh)")
    ax_e.set_ylabel("trade eᵢ(t) (kWh, + sells)")
    ax_e.axhline(0.0, color="black", linewidth=0.8)
    if soc:
        axes[2].set_ylabel("state of charge xᵢ(t) (kWh)")
    axes[-1].set_xlabel(xlabel)
    _time_axis(axes[-1], times)
    ax_h.set_title("Schedules at the competitive equilibrium")
    for ax in axes:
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


def _log_ticks(axis: Any, limits: tuple[float, float]) -> None:
    """Labelled ticks of a log axis as plain numbers (``0.02``; text is not parsed as TeX, so
    matplotlib's ``$10^{-2}$`` labels would show as code): up to four evenly spaced ticks within
    half a decade, 1, 2, (3,) 5 per decade up to four decades, else decades (every few beyond
    eight); the minor ticks unlabelled."""
    lo, hi = sorted(limits)
    decades = math.log10(hi / lo) if lo > 0 and hi > lo else 1.0
    if decades < 0.5:  # too narrow for 1-2-5 ticks: a few evenly spaced ones
        axis.set_major_locator(ticker.MaxNLocator(nbins=4, steps=[1, 2, 5, 10]))
    else:
        subs = (1.0, 2.0, 3.0, 5.0) if decades < 1 else (1.0, 2.0, 5.0) if decades <= 4 else (1.0,)
        axis.set_major_locator(ticker.LogLocator(base=10, subs=subs, numticks=9))
    axis.set_major_formatter(ticker.FuncFormatter(lambda v, _pos: f"{v:g}"))
    axis.set_minor_locator(ticker.LogLocator(base=10, subs="auto", numticks=12))
    axis.set_minor_formatter(ticker.NullFormatter())


#: per search: the legend of its points and the figure's title
_SEARCH_LABELS = {
    "bisection": ("bisection steps (Lₖ, λₖ)", "Social shaping: Algorithm 1"),
    "regula-falsi": ("root finder trials (δ, λ̄*(δ))", "Social shaping: Algorithm 1's δ_max by a root finder"),
    "safe": ("scan and narrowing (δ, λ̄*(δ))", "Social shaping: the safe search"),
}


def shaping_figure(
    trace: Sequence[tuple[float, float]],
    *,
    delta_max: float,
    price_threshold: float,
    curve: Sequence[tuple[float, float]] | None = None,
    method: str = "bisection",
) -> Figure:
    """λ̄*(δ) = max_t λ*_t(δ) against δ on a log axis (the points the search ``method`` evaluated
    at the corner q_i = δ, and an optional curve), λ† and δ_max marked; the δ ticks are plain
    numbers, few enough not to overlap."""
    label, title = _SEARCH_LABELS.get(method, _SEARCH_LABELS["bisection"])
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
        label=label,
        gid="trace",
    )
    ax.set_xscale("log")
    _log_ticks(ax.xaxis, ax.get_xlim())
    ax.axhline(price_threshold, color="tab:red", linestyle="--", label=f"λ† = {price_threshold:g}", gid="cap")
    ax.axvline(delta_max, color="tab:purple", linestyle=":", label=f"cap δₘₐₓ = {delta_max:.6g}", gid="delta_max")
    ax.set_xlabel("δ, cap on each comfort weight qᵢ (log scale)")
    ax.set_ylabel("highest price λ̄*(δ) (currency/kWh)")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best")
    fig.tight_layout()
    return fig
