"""The service around the solve: server CPU per ``POST /clear`` and per δ_max against the solver's own.

    .venv/bin/python bench/bench_service.py [--sizes 50,300,1000] [--horizon 96] [--backends sqlite,postgresql]

For each backend (SQLite, and a throwaway PostgreSQL server started in a temporary directory) a real
``microclear serve`` (with its worker) runs on loopback.  For each size n, a community of n copies of
the paper's agents on a PT15M grid clears its first window, then the window one interval later (as
in every operated community, its x(0) is carried from the first run).  For that second window it
prints:

* the wall time of ``POST /clear`` (HTTP in, frozen, queued, solved in the sandbox, stored, answered)
  and the CPU the server's processes spent on it (the serve process and its solve processes, read
  from /proc), beside the solver's own CPU for the same inputs (the run's snapshot solved in this
  process, best of three): the service's overhead is the server CPU less the solve's, and its ratio
  to the solve; the median of ``--repeat`` such windows, each one interval after the one before;
* a ``GET /clearings/{id}`` of the summary (median of 20) and the default answer's size;
* ``POST …/delta-max`` (bisection) wall and server CPU, beside the solver's own CPU;
* at the size ``--throughput-size``: clears per second with four clients clearing distinct windows.

The last line is JSON with the worst of the backends for each target (bench/README.md, "Service").
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import threading
import time
from contextlib import ExitStack
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any

import httpx
from bench_window import _community
from load import ROOT, start_server, stop_servers

sys.path.insert(0, str(ROOT))

from microclear_client.enums import ShapingMethod
from service.bridge import Snapshot
from service.config import Settings

TOKEN = "bench-service-admin"
TICK = os.sysconf("SC_CLK_TCK")
Q = timedelta(minutes=15)


def tree_cpu(root: int) -> float:
    """CPU seconds (user + system) of process ``root`` and its live descendants."""
    children: dict[int, list[int]] = {}
    stats: dict[int, float] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            raw = Path(f"/proc/{entry}/stat").read_text()
        except OSError:
            continue
        fields = raw[raw.rindex(")") + 2 :].split()  # after "pid (comm) "
        pid, ppid = int(entry), int(fields[1])
        children.setdefault(ppid, []).append(pid)
        stats[pid] = (int(fields[11]) + int(fields[12])) / TICK
    total, todo = 0.0, [root]
    while todo:
        pid = todo.pop()
        total += stats.get(pid, 0.0)
        todo += children.get(pid, [])
    return total


def _clear(c: httpx.Client, cid: int, start: datetime, horizon: int) -> dict[str, Any]:
    r = c.post("/clear", json={"community_id": cid, "start": start.isoformat(), "intervals": horizon})
    r.raise_for_status()
    run: dict[str, Any] = r.json()
    assert run["status"] == "succeeded", r.text
    return run


def _measured(pid: int, call: Any) -> tuple[Any, float, float]:
    """``call()``'s result, wall seconds and the server's CPU seconds."""
    cpu0, t0 = tree_cpu(pid), time.perf_counter()
    out = call()
    return out, time.perf_counter() - t0, tree_cpu(pid) - cpu0


def _solver_cpu(snapshot: dict[str, Any]) -> tuple[float, float]:
    """The solver's own CPU for a run's inputs, best of three: (clearing, bisection δ_max)."""
    snap = Snapshot.model_validate(snapshot)
    s = Settings()
    clears, caps = [], []
    for _ in range(3):
        t0 = time.process_time()
        snap.solve()
        clears.append(time.process_time() - t0)
    t0 = time.process_time()
    snap.inputs.delta_max(
        ShapingMethod.BISECTION,
        steps=s.bisection_steps,
        initial_upper=s.bisection_initial_upper,
        engine=s.solver_engine,
    )
    caps.append(time.process_time() - t0)
    return min(clears), min(caps)


def _throughput(url: str, cid: int, start: datetime, horizon: int, clients: int, per_client: int, after: int) -> float:
    """Clears per second of ``clients`` threads, each clearing ``per_client`` windows of its own."""
    errors: list[BaseException] = []

    def loop(k: int) -> None:
        try:
            with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=600) as c:
                for j in range(per_client):
                    _clear(c, cid, start + (after + 1 + k * per_client + j) * Q, horizon)
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=loop, args=(k,)) for k in range(clients)]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if errors:
        raise errors[0]
    return clients * per_client / (time.perf_counter() - t0)


def _backend(name: str, stack: ExitStack, tmp: Path) -> str | None:
    if name == "sqlite":
        return None
    import tests.pg as pg

    server = pg.start(tmp)
    stack.callback(server.stop)
    return stack.enter_context(server.database())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="50,300,1000")
    parser.add_argument("--horizon", type=int, default=96)
    parser.add_argument("--backends", default="sqlite,postgresql")
    parser.add_argument("--throughput-size", type=int, default=300)
    parser.add_argument("--clients", type=int, default=4)
    parser.add_argument("--per-client", type=int, default=3)
    parser.add_argument("--repeat", type=int, default=5, help="second windows measured (their median)")
    args = parser.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    windows = 1 + args.repeat + args.clients * args.per_client
    rows: list[dict[str, Any]] = []
    for backend in args.backends.split(","):
        with tempfile.TemporaryDirectory() as tmp, ExitStack() as stack:
            url_db = _backend(backend, stack, Path(tmp))
            limits = {"MICROCLEAR_RATE_LIMIT_PER_SECOND": "100000", "MICROCLEAR_RATE_LIMIT_BURST": "100000"}
            procs, url = start_server(Path(tmp), TOKEN, limits, database_url=url_db)
            stack.callback(stop_servers, procs)
            pid = procs[0].pid
            with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=600) as c:
                warm, warm_start = _community(c, 3, args.horizon, "stage")  # the solve process and kernels
                _clear(c, warm, warm_start, args.horizon)
                for n in sizes:
                    cid, start = _community(c, n, args.horizon, "stage", windows)
                    _clear(c, cid, start, args.horizon)
                    measured = []
                    for k in range(1, args.repeat + 1):  # each window one interval after the last one's start
                        window = start + k * Q
                        run, wall, cpu = _measured(pid, lambda: _clear(c, cid, window, args.horizon))  # noqa: B023
                        snapshot = c.get(f"/clearings/{run['id']}/snapshot").json()
                        solve, bisection = _solver_cpu(snapshot)
                        measured.append((cpu - solve, wall, cpu, solve, bisection, run))
                    measured.sort(key=lambda m: m[0])
                    _, wall, cpu, solve, bisection, run = measured[len(measured) // 2]
                    gets = []
                    for _ in range(20):
                        t0 = time.perf_counter()
                        got = c.get(f"/clearings/{run['id']}")
                        gets.append(time.perf_counter() - t0)
                    size = len(got.content)
                    throughput = None
                    if n == args.throughput_size:  # before δ_max, whose cap each later window would recompute
                        throughput = _throughput(
                            url, cid, start, args.horizon, args.clients, args.per_client, args.repeat
                        )
                    body = {"method": "bisection"}
                    path = f"/admin/communities/{cid}/delta-max"
                    _, cap_wall, cap_cpu = _measured(pid, lambda: c.post(path, json=body).raise_for_status())  # noqa: B023
                    row = {
                        "backend": backend,
                        "n": n,
                        "clear_wall": wall,
                        "clear_cpu": cpu,
                        "solve_cpu": solve,
                        "overhead": cpu - solve,
                        "get_ms": 1000 * statistics.median(gets),
                        "answer_kib": size / 1024,
                        "cap_wall": cap_wall,
                        "cap_cpu": cap_cpu,
                        "cap_solver_cpu": bisection,
                        "throughput": throughput,
                    }
                    rows.append(row)
    print(f"bench_service: N = {args.horizon} (PT15M), second window, loopback, {os.cpu_count()} CPUs")
    print(
        f"{'backend':>10} {'n':>5} {'wall s':>7} {'srv CPU':>8} {'solve':>7} {'overhd':>7} {'ovh/sol':>7} "
        f"{'GET ms':>7} {'KiB':>6} {'δ wall':>7} {'δ CPU':>7} {'δ solv':>7} {'clr/s':>6}"
    )
    for r in rows:
        tp = "" if r["throughput"] is None else f"{r['throughput']:.2f}"
        print(
            f"{r['backend']:>10} {r['n']:>5} {r['clear_wall']:>7.3f} {r['clear_cpu']:>8.3f} {r['solve_cpu']:>7.3f} "
            f"{r['overhead']:>7.3f} {r['overhead'] / r['solve_cpu']:>7.2f} {r['get_ms']:>7.1f} {r['answer_kib']:>6.1f} "
            f"{r['cap_wall']:>7.3f} {r['cap_cpu']:>7.3f} {r['cap_solver_cpu']:>7.3f} {tp:>6}"
        )
    at = [r for r in rows if r["n"] == args.throughput_size]
    worst = {
        "overhead_to_solve": max(r["overhead"] / r["solve_cpu"] for r in at) if at else None,
        "overhead_s": max(r["overhead"] for r in at) if at else None,
        "get_summary_ms": max(r["get_ms"] for r in at) if at else None,
        "answer_kib": max(r["answer_kib"] for r in rows),
        "clears_per_s": min(r["throughput"] for r in at if r["throughput"] is not None) if at else None,
        "per_agent_overhead_growth": max(
            (r["overhead"] / r["n"]) / (s["overhead"] / s["n"])
            for r in rows
            for s in rows
            if s["backend"] == r["backend"] and s["n"] == min(sizes)
        ),
    }
    print(json.dumps({k: None if v is None else round(v, 3) for k, v in worst.items()} | {"n": args.throughput_size}))


if __name__ == "__main__":
    main()
