"""The ``microclear`` command.

Research commands work on scenario files and need only the solver::

    microclear clear FILE [--json] [--engine cvxpy] [--csv PATH]
    microclear shape FILE [--method safe|bisection|theorem2|theorem3|regula-falsi] [--scan N --box B] [--json]
    microclear simulate FILE [--days N] [--window W] [--json] [--csv PATH] [--plot PATH]

Exit codes: 0 success, 2 bad input (one line on stderr naming the problem), 3 the solver
could not produce an optimal, accurate result.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
from collections.abc import Callable, Sequence
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any

import numpy as np

import solver
from service import package_version

EXIT_OK = 0
EXIT_USAGE = 2
EXIT_SOLVER = 3


class _HelpFormatter(argparse.HelpFormatter):
    """Every option's help ends with its default: ``(default: 30)``, ``(default: off)`` for a
    flag; an option whose default is None says in its own help what happens without it."""

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        if not action.option_strings or action.default is argparse.SUPPRESS or "default" in text:
            return text
        if action.nargs == 0:  # a flag
            return f"{text} (default: off)"
        if action.default is None:
            return text
        return f"{text} (default: %(default)s)"


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors and exit code 2; every option's help shows its default."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", _HelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> None:  # type: ignore[override]
        sys.stderr.write(f"microclear: error: {message}\n")
        raise SystemExit(EXIT_USAGE)


def positive_float(text: str) -> float:
    """An argparse type: a positive finite number."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(v) or v <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive finite number, got {text!r}")
    return v


def int_at_least(low: int) -> Callable[[str], int]:
    """An argparse type: an integer ≥ ``low``."""

    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
        if v < low:
            raise argparse.ArgumentTypeError(f"must be ≥ {low}, got {text!r}")
        return v

    return parse


positive_int = int_at_least(1)


def _load(path: str, args: argparse.Namespace) -> solver.Market:
    market = solver.load_market(path)
    if getattr(args, "q", None) is not None:
        market = market.with_uniform_q(args.q)
    if getattr(args, "price_cap", None) is not None:
        market = market.with_price_threshold(args.price_cap)
    return market


def _read_json(path: str) -> Any:
    with open(path, encoding="utf-8") as fh:
        return json.load(fh)


def _interval_times(path: str, horizon: int | None) -> list[datetime] | None:
    """Interval start times from the scenario's grid (``start``, ``resolution`` or
    ``interval_minutes``), shown in its ``timezone`` (else the offset of ``start``); None
    without a ``start``."""
    if horizon is None:
        return None
    grid = solver.scenario_grid(_read_json(path))
    return None if grid.start is None else grid.interval_starts(horizon)


def _print_table(result: solver.ClearingResult, times: list[datetime] | None = None) -> None:
    time_head = f" {'time':<25}" if times else ""
    print(f"{'interval':>8}{time_head} {'price':>14} {'demand':>12} {'supply':>12}  binding")
    for t, (p, dmd, sup, b) in enumerate(zip(result.prices, result.demand, result.supply, result.binding, strict=True)):
        when = f" {times[t].isoformat(timespec='minutes'):<25}" if times else ""
        print(f"{t:>8}{when} {p:>14.6f} {dmd:>12.6f} {sup:>12.6f}  {'yes' if b else 'no'}")
    cap = (
        f" (λ† = {result.price_threshold:g}, {'within' if result.within_threshold else 'ABOVE'} cap)"
        if result.price_threshold
        else ""
    )
    eq = result.equilibrium
    # a stop at the engine's rounding floor (solver.engine.FLOOR_FACTOR) is said where it happened
    floor = " at its rounding floor" if result.solver.detail.get("dual_rounding_floor") else ""
    print(
        f"max price {result.max_price:.6g} at t = {result.argmax_t}{cap}; welfare {result.welfare:.6g}; "
        f"{result.solver.engine} {result.solver.status} in {result.solver.iterations} iterations{floor}, "
        f"{result.solver.seconds:.3f} s; KKT residual {result.kkt_residual:.2e}, "
        f"equilibrium gap {eq.best_response_gap:.2e}"
    )
    if (inf := result.infinite) is not None:
        print(
            f"infinite horizon: {'certified' if inf['certified'] else 'NOT certified'}; zero_after = "
            f"{inf['zero_after']} (λ*(t) = 0 for t > {inf['zero_after']}, u = Kx from there); solved over "
            f"{inf['horizon_used']} intervals with terminal cost P"
        )


def _write_prices_csv(path: str, result: solver.ClearingResult, times: list[datetime] | None = None) -> None:
    with open(path, "w", encoding="utf-8", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t", *(["start"] if times else []), "price_per_kwh", "demand_kwh", "supply_kwh", "binding"])
        for t, (p, dmd, sup, b) in enumerate(
            zip(result.prices, result.demand, result.supply, result.binding, strict=True)
        ):
            when = [times[t].isoformat()] if times else []
            w.writerow([t, *when, repr(float(p)), repr(float(dmd)), repr(float(sup)), int(bool(b))])


def _print_settlement(result: solver.ClearingResult, times: list[datetime] | None = None) -> None:
    """Payments per agent and the grid exchange per interval (a market with a grid connection).

    Signs as in :mod:`solver.result`: a payment > 0 is received by the agent; the grid cost
    π g − ρ y is paid by the community; the merchandising surplus is what the members'
    payments leave after paying the grid.
    """
    grid = result.grid
    if grid is None:
        return
    time_head = f" {'time':<25}" if times else ""
    print()
    print(
        f"{'interval':>8}{time_head} {'import':>12} {'export':>12} {'import price':>13} {'export price':>13} "
        f"{'grid cost':>12} {'surplus':>12}"
    )
    for t in range(result.horizon):
        when = f" {times[t].isoformat(timespec='minutes'):<25}" if times else ""
        print(
            f"{t:>8}{when} {grid.import_energy[t]:>12.6f} {grid.export_energy[t]:>12.6f} "
            f"{grid.import_price[t]:>13.6f} {grid.export_price[t]:>13.6f} {grid.cost[t]:>12.6f} "
            f"{grid.merchandising_surplus[t]:>12.6f}"
        )
    members = sum(a.payment_total for a in result.agents)
    print(
        f"grid: import {float(grid.import_energy.sum()):.6g}, export {float(grid.export_energy.sum()):.6g}, "
        f"cost {grid.total_cost:.6g} (paid by the community); members pay {-members:.6g}; "
        f"merchandising surplus {grid.total_merchandising_surplus:.6g} ({grid.method})"
    )
    width = max(5, *(len(a.name) for a in result.agents))
    print()
    print(f"{'agent':<{width}} {'payment':>14}  (> 0 received, < 0 paid)")
    for a in result.agents:
        print(f"{a.name:<{width}} {a.payment_total:>14.6f}")


def _write_settlement_csv(path: str, result: solver.ClearingResult, times: list[datetime] | None = None) -> None:
    """The settlement rows: per interval one row per agent (e_i, λ_t, λ_t e_i), the grid's import
    (e = g, π_t, π_t g) and export (e = −y, ρ_t, −ρ_t y) rows, and the community's merchandising
    surplus.  Signs: e > 0 delivers to the community, a payment > 0 is received by the party, so
    the payments of an interval sum to zero."""
    grid = result.grid
    assert grid is not None
    with open(path, "w", encoding="utf-8", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t", *(["start"] if times else []), "party", "kind", "e_kwh", "price_per_kwh", "payment"])
        for t in range(result.horizon):
            when = [times[t].isoformat()] if times else []
            lam = float(result.prices[t])
            for a in result.agents:
                w.writerow([t, *when, a.name, "agent", repr(float(a.trades[t])), repr(lam), repr(float(a.payments[t]))])
            g, y = float(grid.import_energy[t]), float(grid.export_energy[t])
            pi, rho = float(grid.import_price[t]), float(grid.export_price[t])
            w.writerow([t, *when, "grid", "import", repr(g), repr(pi), repr(pi * g)])
            w.writerow([t, *when, "grid", "export", repr(0.0 - y), repr(rho), repr(0.0 - rho * y)])
            surplus = float(grid.merchandising_surplus[t])
            w.writerow([t, *when, "community", "merchandising_surplus", "", "", repr(surplus)])


class OutputPathError(Exception):
    """An output file (``--csv``, ``--plot``) cannot be written: one line, exit 2."""


def _check_output(path: str | None, option: str) -> None:
    """Before any work: ``path`` names a file that can be written (its directory exists and is
    writable, and it is not itself a directory)."""
    if path is None:
        return
    target = Path(path)
    parent = target.parent
    if target.is_dir():
        raise OutputPathError(f"{option} {path}: is a directory, not a file")
    if not parent.is_dir():
        raise OutputPathError(f"{option} {path}: the directory {str(parent)!r} does not exist")
    if not os.access(parent, os.W_OK) or (target.exists() and not os.access(target, os.W_OK)):
        raise OutputPathError(f"{option} {path}: not writable")


def _wrote(path: str, what: str) -> None:
    """One line on stderr saying what was written where (stdout stays the table or the JSON)."""
    sys.stderr.write(f"microclear: wrote {what} to {path}\n")


def _plot_format(path: str) -> str:
    ext = path.rsplit(".", 1)[-1].lower() if "." in path else ""
    if ext not in ("png", "svg"):
        raise solver.InvalidMarketError(
            f"--plot {path}: the file name must end in .png or .svg", field="plot", rule="format"
        )
    return ext


def _clearing_json(result: solver.ClearingResult, path: str, times: list[datetime] | None) -> dict[str, Any]:
    """``clear --json``: the result in the HTTP API's words (a run's ``RunRead``: ``intervals``
    with ``price``, ``demand_kwh``, ``supply_kwh``; ``agents`` a list with ``inputs``, ``states``,
    ``trades``, ``resource_use``, ``supply_kwh``), each interval with its ``start`` and ``end``
    when the scenario has a start."""
    out = result.to_dict()
    if times:
        step = timedelta(minutes=solver.scenario_grid(_read_json(path)).interval_minutes)
        for row, start in zip(out["intervals"], times, strict=True):
            row["start"], row["end"] = start.isoformat(), (start + step).isoformat()
    return out


def cmd_clear(args: argparse.Namespace) -> int:
    _check_output(args.csv, "--csv")
    _check_output(args.plot, "--plot")
    market = _load(args.file, args)
    fmt = _plot_format(args.plot) if args.plot else None
    times = _interval_times(args.file, market.horizon)
    result = solver.clear(market, engine=args.engine)
    if args.json:
        print(json.dumps(_clearing_json(result, args.file, times), allow_nan=False))
    else:
        _print_table(result, times)
        _print_settlement(result, times)
    if args.csv:
        if result.grid is not None:
            _write_settlement_csv(args.csv, result, times)
            _wrote(args.csv, f"the settlement rows of {result.horizon} intervals")
        else:
            _write_prices_csv(args.csv, result, times)
            _wrote(args.csv, f"the prices of {result.horizon} intervals")
    if args.plot and fmt:
        import service.domain.charts as plots

        inf = result.infinite or {}
        fig = plots.price_figure(
            result.prices,
            price_threshold=result.price_threshold,
            binding=result.binding,
            times=times,
            zero_after=inf.get("zero_after"),
            certified=inf.get("certified"),
        )
        with open(args.plot, "wb") as fh:
            fh.write(plots.render(fig, fmt))
        _wrote(args.plot, f"the price plot ({fmt})")
    return EXIT_OK


class _Progress:
    """A tqdm progress bar on a terminal for a search's steps (k of K as the search counts them); nothing otherwise."""

    def __init__(self, enabled: bool, total: int, desc: str) -> None:
        self._bar: Any = None
        if enabled:
            from tqdm import tqdm

            self._bar = tqdm(total=total, desc=desc, unit="step", file=sys.stderr, leave=False)

    def __call__(self, k: int, total: int, b: float, d: float, L: float, lam: float) -> None:
        if self._bar is not None:
            self._bar.set_postfix_str(f"δ∈[{b:.6g}, {d:.6g}] λ={lam:.4g}", refresh=False)
            self._bar.total = total
            self._bar.n = min(k, total)
            self._bar.refresh()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


#: what ``shape --plot`` calls each search's plot
_PLOTTED = {"bisection": "bisection", "safe": "safe search", "regula-falsi": "root finder"}


def _shape_options(args: argparse.Namespace) -> dict[str, Any]:
    """The search's options from the command line; ``--scan`` / ``--box`` only with ``--method safe``."""
    for option, value in (("--scan", args.scan), ("--box", args.box)):
        if value is not None and args.method != "safe":
            raise solver.InvalidMarketError(
                f"{option} applies to --method safe only (the scan and box of the safe search), not {args.method}",
                field=option[2:],
                rule="method",
            )
    if args.method not in _PLOTTED:  # a closed-form bound
        return {}
    options: dict[str, Any] = {"initial_upper": args.initial_upper, "steps": args.steps, "engine": args.engine}
    if args.tol is not None:
        options["tol"] = args.tol
    if args.scan is not None:
        options["scan"] = args.scan
    if args.box is not None:
        options["box"] = args.box
    return options


def cmd_shape(args: argparse.Namespace) -> int:
    _check_output(args.plot, "--plot")
    options = _shape_options(args)
    market = _load(args.file, args)
    plot_fmt = _plot_format(args.plot) if args.plot else None
    searched = args.method in _PLOTTED
    total = args.steps + ((args.scan or solver.SCAN_POINTS) if args.method == "safe" else 0)
    progress = _Progress(searched and not args.json and sys.stderr.isatty(), total, _PLOTTED.get(args.method, ""))
    if searched:
        options["progress"] = progress
    try:
        result = solver.delta_max(market, method=args.method, **options)
    finally:
        progress.close()
    out = result.to_dict()
    verification = result.verification
    checked = f"verification: {verification.statement}" if verification is not None else None
    if not result.needed:
        if args.corner_check:
            out["corner_check"] = None
        if args.json:
            print(json.dumps(out, allow_nan=False))
        else:
            what = f"unbounded by {result.method}" if result.unbounded else "not needed"
            print(f"δ_max: {what} — {result.detail.get('reason', 'no cap is needed')}")
            if checked:
                print(checked)
        if args.plot:
            sys.stderr.write("microclear: note: no shaping cap is needed, so there is no search to plot\n")
        return EXIT_OK
    if args.plot and plot_fmt:
        if not searched:
            raise solver.InvalidMarketError(
                "--plot needs a search (--method safe, bisection or regula-falsi)", field="plot", rule="method"
            )
        import service.domain.charts as plots

        scanned = [(p["delta"], p["lambda"]) for p in result.detail.get("scan", [])]
        fig = plots.shaping_figure(
            [*scanned, *result.trace],
            delta_max=result.delta_max,
            price_threshold=result.price_threshold,
            method=result.method,
        )
        with open(args.plot, "wb") as fh:
            fh.write(plots.render(fig, plot_fmt))
        _wrote(args.plot, f"the {_PLOTTED[result.method]} plot ({plot_fmt})")
    if args.corner_check:
        out["corner_check"] = solver.corner_check(market, result.delta_max, samples=args.corner_check)
    if args.json:
        print(json.dumps(out, allow_nan=False))
    else:
        print(f"δ_max = {result.delta_max:.10g} by {result.method} (λ† = {result.price_threshold:g})")
        if searched:
            print(f"λ̄*(δ_max) = {result.lambda_bar:.10g}; bracket {result.bracket}; {result.iterations} steps")
        if checked:
            print(checked)
        if "corner_check" in out:
            cc = out["corner_check"]
            print(
                f"corner check: corner {cc['corner_max_price']:.6g}, worst of {cc['points_evaluated']} points "
                f"{cc['worst_max_price']:.6g}"
            )
    return EXIT_OK


def _simulation_inputs(path: str, market: solver.Market, length: int, seed: int) -> dict[str, Any]:
    """Synthetic series of ``length`` intervals for every agent of a one-day scenario.

    Buildings: PV excess and ambient from :func:`solver.synthetic_days` (each building's clear-day
    peak is the largest value of its ``supply_kwh``; the diurnal cycle spans the scenario's
    ambient range; the clock starts at the scenario's ``start``).  Other agents: their ``supply``
    as a day profile, repeated and scaled by the same day's clearness κ_d (a cloudy day scales
    the whole community's supply, which keeps C(t) > 0 where the scenario's day has it), and
    their per-interval ``offset`` repeated.
    """
    data = solver.resolve_series(_read_json(path))  # series objects as values per interval
    minutes = solver.scenario_grid(data).interval_minutes
    per_day = 1440 // minutes
    if market.horizon != per_day:
        raise solver.InvalidMarketError(
            f"simulate repeats the scenario's day: horizon must be one day, 1440 / interval_minutes = "
            f"{per_day} intervals, got {market.horizon if market.horizon is not None else 'infinite'}",
            field="horizon",
            rule="length",
        )
    buildings = {a["name"]: a["building"] for a in data["agents"] if "building" in a}
    ambient_c = [v for b in buildings.values() for v in _as_list(b["ambient_c"])]
    lo, hi = (min(ambient_c), max(ambient_c)) if ambient_c else (24.0, 36.0)
    start = _interval_times(path, 1)
    days = math.ceil(length / per_day)
    weather = solver.synthetic_days(
        days,
        pv_peak_kwh=[max(_as_list(b.get("supply_kwh", b.get("pv_excess_kwh", 0.0)))) for b in buildings.values()],
        interval_minutes=minutes,
        start_hour=start[0].hour + start[0].minute / 60 if start else 0.0,
        mean_c=(lo + hi) / 2,
        swing_c=(hi - lo) / 2,
        seed=seed,
    )
    row = {name: j for j, name in enumerate(buildings)}
    supply: dict[str, Any] = {}
    ambient: dict[str, Any] = {}
    offset: dict[str, Any] = {}
    for a in market.agents:
        if a.name in row:
            supply[a.name] = weather.pv_excess_kwh[row[a.name], :length]
            ambient[a.name] = weather.ambient_c[:length]
            continue
        supply[a.name] = (np.tile(a.supply, days) * weather.day_factor)[:length]
        if a.offset is not None and a.offset.ndim == 2:
            offset[a.name] = np.tile(a.offset, (days, 1))[:length]
    out: dict[str, Any] = {"supply": supply, "ambient": ambient, "offset": offset}
    if market.grid is not None:  # the day's tariffs and limits, every day
        g = market.grid

        def tile(values: Any) -> Any:
            return None if values is None else np.tile(values, days)[:length]

        out["grid"] = solver.GridConnection(
            import_price=tile(g.import_price),
            export_price=tile(g.export_price),
            import_limit=tile(g.import_limit),
            export_limit=tile(g.export_limit),
        )
    return out


def _as_list(value: Any) -> list[float]:
    return [float(v) for v in value] if isinstance(value, list) else [float(value)]


def cmd_simulate(args: argparse.Namespace) -> int:
    _check_output(args.csv, "--csv")
    _check_output(args.plot, "--plot")
    market = _load(args.file, args)
    fmt = _plot_format(args.plot) if args.plot else None
    if market.horizon is None:
        raise solver.InvalidMarketError(
            "simulate needs a finite-horizon scenario (one day of intervals)", field="horizon", rule="range"
        )
    window = args.window or market.horizon
    steps = args.days * market.horizon
    series = _simulation_inputs(args.file, market, steps + window - 1, args.seed)
    times = _interval_times(args.file, steps)
    result = solver.simulate_rolling(market, window=window, steps=steps, engine=args.engine, **series)
    if args.json:
        out = result.to_dict()
        out.update({"days": args.days, "seed": args.seed})
        if times:
            out["times"] = [t.isoformat() for t in times]
        print(json.dumps(out, allow_nan=False))
    else:
        _print_rolling(result, times)
    if args.csv:
        with open(args.csv, "w", encoding="utf-8", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["t", *(["start"] if times else []), "price_per_kwh", "demand_kwh", "supply_kwh", "certified"])
            for t in range(result.steps):
                when = [times[t].isoformat()] if times else []
                p, dmd, sup = (float(v[t]) for v in (result.prices, result.demand, result.supply))
                w.writerow([t, *when, repr(p), repr(dmd), repr(sup), int(bool(result.certified[t]))])
        _wrote(args.csv, f"the committed prices of {result.steps} intervals")
    if args.plot and fmt:
        import service.domain.charts as plots

        fig = plots.price_figure(
            result.prices,
            price_threshold=result.price_threshold,
            times=times,
            title=f"Rolling operation: committed price λ(s) (window {result.window})",
        )
        with open(args.plot, "wb") as fh:
            fh.write(plots.render(fig, fmt))
        _wrote(args.plot, f"the committed price plot ({fmt})")
    return EXIT_OK


def _print_rolling(result: solver.RollingResult, times: list[datetime] | None) -> None:
    time_head = f" {'time':<25}" if times else ""
    print(f"{'interval':>8}{time_head} {'price':>14} {'demand':>12} {'supply':>12}  certified")
    for t in range(result.steps):
        when = f" {times[t].isoformat(timespec='minutes'):<25}" if times else ""
        print(
            f"{t:>8}{when} {result.prices[t]:>14.6f} {result.demand[t]:>12.6f} {result.supply[t]:>12.6f}  "
            f"{'yes' if result.certified[t] else 'NO'}"
        )
    cap = ""
    if result.price_threshold is not None:
        above = result.above_threshold
        cap = f" (λ† = {result.price_threshold:g}, {f'above on {above} intervals' if above else 'within'})"
    when = f", {times[result.argmax_s].isoformat(timespec='minutes')}" if times else ""
    optimal = sum(st == "optimal" for st in result.status)
    print(
        f"max price {result.max_price:.6g} at t = {result.argmax_s}{when}{cap}; {result.steps} steps of window "
        f"{result.window}, {optimal} optimal, {int(np.count_nonzero(result.certified))} certified; worst "
        f"certificate residual {result.worst_residual:.2e}; {result.engine} {result.seconds:.2f} s"
    )


Command = Callable[[argparse.Namespace], int]

ENGINE_HELP = (
    "clearing engine (default: newton, the structured solver, or interior for a market with devices; "
    "cvxpy with Clarabel to cross-check)"
)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="microclear", description="Competitive-equilibrium market clearing with social shaping.")
    parser.add_argument("--version", action="version", version=f"microclear {package_version()}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("clear", help="clear a scenario file: prices λ*_t, schedules, residuals")
    p.add_argument("file", help="scenario JSON file")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--engine", choices=solver.ENGINES, default=None, help=ENGINE_HELP)
    p.add_argument("--q", type=positive_float, help="override every agent's Q_i = q·I (default: the file's q or Q)")
    p.add_argument("--price-cap", type=positive_float, help="override λ† (default: the file's price_threshold)")
    p.add_argument("--plot", metavar="FILE", help="write the price plot to FILE (.png or .svg; default: no plot)")
    p.add_argument(
        "--csv",
        metavar="FILE",
        help="write the prices per interval to FILE as CSV; with a grid connection the settlement rows "
        "(per interval each agent's e, price and payment, the grid's import and export, the merchandising surplus); "
        "default: no CSV",
    )
    p.set_defaults(func=cmd_clear)

    p = sub.add_parser("shape", help="compute the shaping cap δ_max")
    p.add_argument("file", help="scenario JSON file")
    p.add_argument(
        "--method",
        choices=solver.METHODS,
        default="safe",
        help="safe (λ̄* scanned from below: safe where it is not monotone), bisection (the paper's Algorithm 1, "
        "which assumes λ̄* non-decreasing: the paper's figures), regula-falsi (Algorithm 1's δ_max in fewer "
        "clearings), or the closed-form bounds of Theorems 2 and 3",
    )
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument(
        "--engine", choices=solver.ENGINES, default=None, help=f"clearing engine for the bisection; {ENGINE_HELP}"
    )
    p.add_argument("--initial-upper", type=positive_float, default=1.0, help="d_ϱ, doubled until λ̄* > λ†")
    p.add_argument("--steps", type=positive_int, default=30, help="bisection steps")
    p.add_argument(
        "--tol", type=positive_float, default=None, help="stop when the bracket < tol·d_ϱ (default: run all --steps)"
    )
    p.add_argument(
        "--scan",
        type=int_at_least(2),
        default=None,
        metavar="N",
        help=f"--method safe: points of (0, d_ϱ] on which λ̄* is scanned from below, ≥ 2 "
        f"(default: {solver.SCAN_POINTS})",
    )
    p.add_argument(
        "--box",
        type=int_at_least(0),
        default=None,
        metavar="B",
        help="--method safe: random points of the box (0, δ]ⁿ checked besides its 2n coordinate points, ≥ 0; "
        f"0 checks no box (default: {solver.BOX_SAMPLES} with tracking agents, 0 without)",
    )
    p.add_argument("--price-cap", type=positive_float, help="override λ† (default: the file's price_threshold)")
    p.add_argument(
        "--corner-check",
        type=positive_int,
        nargs="?",
        const=20,
        default=0,
        metavar="SAMPLES",
        help="also search (0, δ_max]ⁿ for prices above the corner's",
    )
    p.add_argument(
        "--plot", metavar="FILE", help="plot λ̄*(δ) against δ with δ_max marked (.png or .svg; default: no plot)"
    )
    p.set_defaults(func=cmd_shape)

    p = sub.add_parser("simulate", help="operate the scenario for days: a rolling (receding-horizon) clearing")
    p.add_argument("file", help="scenario JSON file (one day: the agents' day profiles)")
    p.add_argument("--days", type=positive_int, default=7, help="days to operate (synthetic PV and ambient)")
    p.add_argument("--window", type=positive_int, default=None, help="window W in intervals (default: horizon)")
    p.add_argument("--seed", type=int, default=2024, help="seed of the synthetic days")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--engine", choices=solver.ENGINES, default=None, help=ENGINE_HELP)
    p.add_argument("--price-cap", type=positive_float, help="override λ† (default: the file's price_threshold)")
    p.add_argument(
        "--csv", metavar="FILE", help="write the committed prices per interval to FILE as CSV (default: no CSV)"
    )
    p.add_argument(
        "--plot", metavar="FILE", help="write the committed price plot to FILE (.png or .svg; default: no plot)"
    )
    p.set_defaults(func=cmd_simulate)

    for register in _EXTRA_COMMANDS:
        register(sub)
    return parser


#: hooks that add more sub-commands (the service's serve/worker/db/demo)
_EXTRA_COMMANDS: list[Callable[[Any], None]] = []


def _service_commands(sub: Any) -> None:
    from service.cli.server import register

    register(sub)


_EXTRA_COMMANDS.append(_service_commands)


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    func: Command = args.func
    solver.retain_freed_memory()  # the clearings' arrays reuse freed memory (solver.allocator)
    try:
        return func(args)
    except solver.InvalidMarketError as exc:
        sys.stderr.write(f"microclear: error: {exc}\n")
        return EXIT_USAGE
    except solver.SolverError as exc:
        sys.stderr.write(f"microclear: solver error: {exc}\n")
        return EXIT_SOLVER
    except OutputPathError as exc:
        sys.stderr.write(f"microclear: error: {exc}\n")
        return EXIT_USAGE
    except OSError as exc:  # a write that failed after the checks (disk full, a path that changed)
        where = f" {exc.filename}" if exc.filename else ""
        sys.stderr.write(f"microclear: error: cannot write{where}: {exc.strerror or exc}\n")
        return EXIT_USAGE
    except KeyboardInterrupt:
        sys.stderr.write("microclear: interrupted\n")
        return 130


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
