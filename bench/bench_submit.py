"""How long a ``POST /clear`` with ``wait=false`` takes while the worker is busy (issue 31, finding 7).

    .venv/bin/python bench/bench_submit.py [--agents 300] [--horizon 96] [--submissions 40]

A real ``microclear serve`` (SQLite, its embedded worker) on loopback.  Two large communities (n
copies of the paper's agents, PT15M) keep the worker's solves busy; small communities (the paper's
three agents) are submitted one after another with ``wait=false``, each a new window so that none
joins a queued one.  Printed: p50 and p99 of those submissions with the worker idle (the baseline,
measured in the same run) and with two large solves running, and their ratio.  The target is a
p99 of at most 0.3 s with two solves running.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import threading
import time
from datetime import UTC, datetime, timedelta
from pathlib import Path

import httpx
from load import PAPER, start_server, stop_servers

TOKEN = "bench-submit-admin"
START = datetime(2027, 6, 1, tzinfo=UTC)


def _community(c: httpx.Client, name: str, n: int, horizon: int, minutes: int, length: int) -> int:
    body = {
        "name": name,
        "horizon": horizon,
        "price_threshold": 20.0,
        "interval_minutes": minutes,
        "start": START.isoformat(),
        "terminal": "stage",
    }
    r = c.post("/communities", json=body)
    r.raise_for_status()
    cid = int(r.json()["id"])
    for i in range(n):
        a = PAPER["agents"][i % len(PAPER["agents"])]
        agent = {k: a[k] for k in ("A", "B", "H", "R", "x0", "q")} | {"name": f"{a['name']}-{i}"}
        made = c.post(f"/communities/{cid}/agents", json=agent)
        made.raise_for_status()
        values = [a["supply"][k % len(a["supply"])] for k in range(length)]
        series = {"start": START.isoformat(), "values": values, "unit": "kWh"}
        c.put(f"/communities/{cid}/agents/{made.json()['id']}/forecast", json=series).raise_for_status()
    return cid


def _submit(c: httpx.Client, cid: int, k: int, horizon: int, minutes: int) -> float:
    start = START + k * timedelta(minutes=minutes)
    t0 = time.perf_counter()
    r = c.post("/clear", json={"community_id": cid, "wait": False, "start": start.isoformat(), "intervals": horizon})
    elapsed = time.perf_counter() - t0
    assert r.status_code in (200, 202), r.text
    return elapsed


def _p(values: list[float], q: float) -> float:
    ordered = sorted(values)
    return ordered[min(len(ordered) - 1, round(q * (len(ordered) - 1)))]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, default=300)
    parser.add_argument("--horizon", type=int, default=96)
    parser.add_argument("--submissions", type=int, default=40)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        limits = {"MICROCLEAR_RATE_LIMIT_PER_SECOND": "100000", "MICROCLEAR_RATE_LIMIT_BURST": "100000"}
        procs, url = start_server(Path(tmp), TOKEN, limits)
        try:
            with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=600) as c:
                small = _community(c, "small", 3, 6, 60, 2 * args.submissions + 16)
                big = [_community(c, f"big-{j}", args.agents, args.horizon, 15, args.horizon * 8) for j in range(2)]
                c.post("/clear", json={"community_id": small, "start": START.isoformat()}).raise_for_status()  # warm
                idle = []
                for k in range(args.submissions):
                    idle.append(_submit(c, small, k + 1, 6, 60))
                    c.get(f"/communities/{small}/clearings", params={"limit": 1})  # let the worker drain
                    time.sleep(0.05)
                stop = threading.Event()
                solving: list[int] = []

                def keep_busy(cid: int) -> None:
                    k = 0
                    with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {TOKEN}"}, timeout=600) as b:
                        while not stop.is_set():
                            k += 1
                            window = {
                                "start": (START + k * timedelta(minutes=15)).isoformat(),
                                "intervals": args.horizon,
                            }
                            b.post("/clear", json={"community_id": cid, **window})
                            solving.append(cid)

                threads = [threading.Thread(target=keep_busy, args=(cid,), daemon=True) for cid in big]
                for t in threads:
                    t.start()
                time.sleep(2.0)  # both large solves under way
                busy = [_submit(c, small, args.submissions + 1 + k, 6, 60) for k in range(args.submissions)]
                stop.set()
        finally:
            stop_servers(procs)
    for name, xs in (("worker idle (baseline)", idle), ("two large solves running", busy)):
        print(f"{name:28s} p50 {1000 * statistics.median(xs):7.1f} ms   p99 {1000 * _p(xs, 0.99):7.1f} ms")
    ratio = _p(busy, 0.99) / _p(idle, 0.99)
    print(f"p99 busy / idle: {ratio:.1f}x; target p99 ≤ 300 ms busy: {'met' if _p(busy, 0.99) <= 0.3 else 'not met'}")
    print(f"large clearings finished meanwhile: {len(solving)}")


if __name__ == "__main__":
    main()
