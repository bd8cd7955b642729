"""The second window against the first, over HTTP: nothing per request may grow faster than linearly.

    .venv/bin/python bench/bench_window.py [--sizes 50,150,300] [--horizon 96] [--terminal stage] [--windows 6]

For each size n, a community of n copies of the paper's agents on a PT15M grid (each with a PV
forecast for two windows) is created on a real ``microclear serve`` over loopback (SQLite, its own
worker).  The first window is cleared (``POST /clear``, waiting for the run), then the window
that starts one interval later, whose x(0) is carried from the first run (its snapshot and
outcome hold every agent).  Printed: the wall time of each ``POST /clear`` (HTTP in, frozen,
solved, stored, answered), the second's ratio to the first, and each window's time per agent
against the smallest size's — a growth faster than linear shows as a per-agent ratio rising with n.
The community goes on for ``--windows`` windows, each one interval after the last: the last one's
time against the second's shows whether a window's cost grows with the runs before it (in
rolling operation every run of the last day covers the next window's start).
``--terminal cost_to_go`` clears with the terminal cost-to-go (its DAREs in the path).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from datetime import UTC, datetime, timedelta
from pathlib import Path

import httpx
from load import PAPER, start_server, stop_servers

TOKEN = "bench-window-admin"


def _community(c: httpx.Client, n: int, horizon: int, terminal: str, windows: int = 2) -> tuple[int, datetime]:
    start = datetime(2027, 6, 1, tzinfo=UTC)
    r = c.post(
        "/communities",
        json={
            "name": f"window-{n}-{terminal}-{time.monotonic_ns()}",
            "horizon": horizon,
            "price_threshold": 20.0,
            "resolution": "PT15M",
            "start": start.isoformat(),
            "terminal": terminal,
        },
    )
    r.raise_for_status()
    cid = int(r.json()["id"])
    for i in range(n):
        a = PAPER["agents"][i % len(PAPER["agents"])]
        body = {k: a[k] for k in ("A", "B", "H", "R", "x0", "q")} | {"name": f"{a['name']}-{i}"}
        created = c.post(f"/communities/{cid}/agents", json=body)
        created.raise_for_status()
        values = [a["supply"][k % len(a["supply"])] for k in range(horizon + windows)]
        series = {"start": start.isoformat(), "resolution": "PT15M", "values": values, "unit": "kWh"}
        c.put(f"/communities/{cid}/agents/{created.json()['id']}/forecast", json=series).raise_for_status()
    return cid, start


def _clear(c: httpx.Client, cid: int, start: datetime, horizon: int) -> float:
    t0 = time.perf_counter()
    r = c.post("/clear", json={"community_id": cid, "start": start.isoformat(), "intervals": horizon})
    elapsed = time.perf_counter() - t0
    r.raise_for_status()
    assert r.json()["status"] == "succeeded", r.text
    return elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="50,150,300")
    parser.add_argument("--horizon", type=int, default=96)
    parser.add_argument("--terminal", choices=("stage", "cost_to_go"), default="stage")
    parser.add_argument("--windows", type=int, default=6, help="windows cleared in a row, each one interval later")
    args = parser.parse_args()
    sizes = [int(s) for s in args.sizes.split(",")]
    with tempfile.TemporaryDirectory() as tmp:
        limits = {"MICROCLEAR_RATE_LIMIT_PER_SECOND": "100000", "MICROCLEAR_RATE_LIMIT_BURST": "100000"}
        procs, url = start_server(Path(tmp), TOKEN, limits)
        try:
            rows = []
            headers = {"Authorization": f"Bearer {TOKEN}"}
            with httpx.Client(base_url=url, headers=headers, timeout=600) as c:
                warm, warm_start = _community(c, 3, args.horizon, args.terminal)  # the solve process and kernels
                _clear(c, warm, warm_start, args.horizon)
                for n in sizes:
                    cid, start = _community(c, n, args.horizon, args.terminal, args.windows)
                    times = [
                        _clear(c, cid, start + k * timedelta(minutes=15), args.horizon)
                        for k in range(max(2, args.windows))
                    ]
                    rows.append((n, times[0], times[1], times[-1]))
        finally:
            stop_servers(procs)
    n0, f0, s0, _ = rows[0]
    K = max(2, args.windows)
    print(f"bench_window: POST /clear wall time, N = {args.horizon}, terminal {args.terminal}, loopback, SQLite")
    print(
        f"{'n':>6} {'first s':>8} {'second s':>9} {f'#{K} s':>8} {'2nd/1st':>8} {f'#{K}/2nd':>7} "
        f"{'1st/agent vs n0':>16} {'2nd/agent vs n0':>16}"
    )
    for n, first, second, last in rows:
        print(
            f"{n:>6} {first:>8.3f} {second:>9.3f} {last:>8.3f} {second / first:>8.2f} {last / second:>7.2f} "
            f"{(first / n) / (f0 / n0):>16.2f} {(second / n) / (s0 / n0):>16.2f}"
        )
    worst = max((second / n) / (s0 / n0) for n, _, second, _ in rows)
    growth = max(last / second for _, _, second, last in rows)
    summary = {"worst_second_window_per_agent_ratio": round(worst, 2), "worst_last_to_second": round(growth, 2)}
    print(json.dumps({**summary, "sizes": sizes}))


if __name__ == "__main__":
    main()
