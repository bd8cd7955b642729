"""Load test of the HTTP API on loopback: concurrent clients mixing reads, forecast uploads and clears.

    .venv/bin/python bench/load.py                      # starts its own `microclear serve` (SQLite)
    .venv/bin/python bench/load.py --clients 20 --duration 60 --communities 4
    .venv/bin/python bench/load.py --url http://127.0.0.1:8000 --admin-token …   # an existing server
    .venv/bin/python bench/load.py --clients 200 --duration 10 --max-concurrent 32   # above capacity
    .venv/bin/python bench/load.py --workers 1 --database-url postgresql+psycopg://postgres@127.0.0.1/load

Each client loops (bounded by ``--duration`` and ``--max-requests``) over the communities:
70 % reads (a community, an agent's forecast, the list of runs), 20 % forecast uploads
(PUT, with the agent's own token), 10 % clears (``POST /clear``, waiting for the run).
It prints throughput, latency percentiles per kind and every status seen.  Exit 1 when a
5xx other than a load-shedding 503 was seen, a request hung past ``--timeout``, or the
p99 of reads is above ``--read-p99-ms``.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import random
import socket
import subprocess
import sys
import tempfile
import time
from collections import Counter, defaultdict
from pathlib import Path
from typing import Any

import httpx

ROOT = Path(__file__).resolve().parent.parent
PAPER = json.loads((ROOT / "examples" / "paper_finite.json").read_text(encoding="utf-8"))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def stop_servers(procs: list[subprocess.Popen[bytes]], timeout: float = 20.0) -> None:
    """Terminate the processes :func:`start_server` started, and kill any that outlives ``timeout``."""
    for proc in procs:
        proc.terminate()
    for proc in procs:
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()


def start_server(
    workdir: Path,
    token: str,
    extra_env: dict[str, str],
    *,
    workers: int = 0,
    log_level: str = "warning",
    database_url: str | None = None,
) -> tuple[list[subprocess.Popen[bytes]], str]:
    """``microclear serve`` on a free loopback port; with ``workers`` > 0 it runs ``--no-worker``
    and that many ``microclear worker`` processes run the jobs."""
    port = _free_port()
    env = {k: v for k, v in os.environ.items() if not k.startswith("MICROCLEAR_")}
    env.update(
        {
            "MICROCLEAR_DATABASE_URL": database_url or f"sqlite:///{workdir / 'load.sqlite3'}",
            "MICROCLEAR_ADMIN_TOKEN": token,
            "MICROCLEAR_SOLVER_ENGINE": "newton",
            "PYTHONPATH": str(ROOT),
            **extra_env,
        }
    )
    log = (workdir / "serve.log").open("wb")
    cmd = [sys.executable, "-m", "service.cli", "serve", "--migrate", "--port", str(port), "--log-level", log_level]
    if workers:
        cmd.append("--no-worker")
    procs = [subprocess.Popen(cmd, env=env, cwd=workdir, stdout=log, stderr=subprocess.STDOUT)]
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:
            if httpx.get(url + "/healthz", timeout=1).status_code == 200:
                break
        except httpx.HTTPError:
            time.sleep(0.1)
    else:
        procs[0].kill()
        raise SystemExit("the server did not start; see " + str(workdir / "serve.log"))
    for _ in range(workers):  # after `serve --migrate` created the schema
        cmd = [sys.executable, "-m", "service.cli", "worker", "--threads", "1"]
        procs.append(subprocess.Popen(cmd, env=env, cwd=workdir, stdout=log, stderr=subprocess.STDOUT))
    return procs, url


def setup(url: str, token: str, n: int) -> list[dict[str, Any]]:
    """``n`` copies of the paper's community, each agent with a forecast; their ids and tokens."""
    out = []
    with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {token}"}, timeout=60) as c:
        for i in range(n):
            r = c.post(
                "/communities", json={"name": f"load-{i}", "horizon": 6, "price_threshold": 20.0, "terminal": "stage"}
            )
            r.raise_for_status()
            cid = r.json()["id"]
            agents = []
            for a in PAPER["agents"]:
                body = {k: a[k] for k in ("name", "A", "B", "H", "R", "x0", "q")}
                created = c.post(f"/communities/{cid}/agents", json=body)
                created.raise_for_status()
                aid, tok = created.json()["id"], created.json()["token"]
                c.put(f"/communities/{cid}/agents/{aid}/forecast", json={"supply_kwh": a["supply"]}).raise_for_status()
                agents.append({"id": aid, "token": tok, "supply": a["supply"]})
            c.post("/clear", json={"community_id": cid}).raise_for_status()
            out.append({"id": cid, "agents": agents})
    return out


async def client_loop(
    url: str,
    communities: list[dict[str, Any]],
    deadline: float,
    max_requests: int,
    timeout: float,
    rng: random.Random,
    latencies: dict[str, list[float]],
    statuses: Counter[tuple[str, int]],
) -> None:
    async with httpx.AsyncClient(base_url=url, timeout=timeout) as http:
        for _ in range(max_requests):
            if time.monotonic() >= deadline:
                return
            c = rng.choice(communities)
            a = rng.choice(c["agents"])
            auth = {"Authorization": f"Bearer {a['token']}"}
            roll = rng.random()
            if roll < 0.7:
                kind = "read"
                path = rng.choice(
                    [f"/communities/{c['id']}", f"/communities/{c['id']}/agents/{a['id']}/forecast"]
                    + [f"/communities/{c['id']}/clearings"] * (1 if rng.random() < 0.2 else 0)
                )
                request = http.build_request("GET", path, headers=auth)
            elif roll < 0.9:
                kind = "forecast"
                supply = [max(0.05, s * rng.uniform(0.9, 1.1)) for s in a["supply"]]
                request = http.build_request(
                    "PUT",
                    f"/communities/{c['id']}/agents/{a['id']}/forecast",
                    json={"supply_kwh": supply},
                    headers=auth,
                )
            else:
                kind = "clear"
                request = http.build_request("POST", "/clear", json={"community_id": c["id"]}, headers=auth)
            t0 = time.perf_counter()
            try:
                r = await http.send(request)
                status = r.status_code
            except httpx.TimeoutException:
                status = -1  # hung past the timeout
            except httpx.HTTPError:
                status = -2  # connection refused or reset
            latencies[kind].append(time.perf_counter() - t0)
            statuses[(kind, status)] += 1
            if status in (429, 503):
                retry = r.headers.get("retry-after", "1")
                await asyncio.sleep(min(float(retry) if retry.isdigit() else 1.0, 2.0) * rng.uniform(0.5, 1.0))


def percentile(values: list[float], q: float) -> float:
    if not values:
        return float("nan")
    s = sorted(values)
    return s[min(len(s) - 1, int(q / 100 * len(s)))]


async def run(args: argparse.Namespace, url: str, communities: list[dict[str, Any]]) -> int:
    latencies: dict[str, list[float]] = defaultdict(list)
    statuses: Counter[tuple[str, int]] = Counter()
    rng = random.Random(args.seed)
    started = time.monotonic()
    deadline = started + args.duration
    await asyncio.gather(
        *(
            client_loop(
                url,
                communities,
                deadline,
                args.max_requests,
                args.timeout,
                random.Random(rng.random()),
                latencies,
                statuses,
            )
            for _ in range(args.clients)
        )
    )
    elapsed = time.monotonic() - started
    total = sum(statuses.values())
    print(
        f"{args.clients} clients, {elapsed:.1f} s, {len(communities)} communities: {total} requests, "
        f"{total / elapsed:.1f} req/s"
    )
    print(f"{'kind':<9} {'n':>7} {'req/s':>7} {'p50 ms':>8} {'p90 ms':>8} {'p99 ms':>8} {'max ms':>8}")
    for kind in ("read", "forecast", "clear"):
        v = latencies.get(kind, [])
        ms = [x * 1000 for x in v]
        print(
            f"{kind:<9} {len(v):>7} {len(v) / elapsed:>7.1f} {percentile(ms, 50):>8.1f} {percentile(ms, 90):>8.1f} "
            f"{percentile(ms, 99):>8.1f} {max(ms, default=float('nan')):>8.1f}"
        )
    by_status: Counter[int] = Counter()
    for (_kind, status), n in statuses.items():
        by_status[status] += n
    print("statuses:", ", ".join(f"{s}: {n}" for s, n in sorted(by_status.items())))
    bad_5xx = sum(n for s, n in by_status.items() if s >= 500 and s != 503)
    hung = by_status.get(-1, 0) + by_status.get(-2, 0)
    shed = by_status.get(429, 0) + by_status.get(503, 0)
    read_p99 = percentile([x * 1000 for x in latencies.get("read", [])], 99)
    print(
        f"5xx (other than a 503 shed): {bad_5xx}; shed with 429/503: {shed}; hung or refused: {hung}; "
        f"read p99 {read_p99:.1f} ms (target < {args.read_p99_ms:g} ms)"
    )
    ok = bad_5xx == 0 and hung == 0 and (args.no_latency_target or read_p99 < args.read_p99_ms)
    print("OK" if ok else "FAILED")
    return 0 if ok else 1


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--url", help="an existing server on loopback (default: start one)")
    p.add_argument("--admin-token", default="load-admin-token-0123456789abcdef")
    p.add_argument("--clients", type=int, default=20)
    p.add_argument("--duration", type=float, default=60.0)
    p.add_argument("--communities", type=int, default=4)
    p.add_argument("--max-requests", type=int, default=100_000, help="per client, a bound on the loop")
    p.add_argument("--timeout", type=float, default=30.0, help="a request slower than this counts as hung")
    p.add_argument("--read-p99-ms", type=float, default=100.0)
    p.add_argument("--no-latency-target", action="store_true", help="do not fail on the read p99 (overload runs)")
    p.add_argument("--max-concurrent", type=int, default=None, help="MICROCLEAR_MAX_CONCURRENT_REQUESTS of the server")
    p.add_argument(
        "--workers",
        type=int,
        default=0,
        help="run the API with --no-worker and this many `microclear worker` processes (default: embedded worker)",
    )
    p.add_argument(
        "--database-url",
        help="the server's database (default: a fresh SQLite file); an empty PostgreSQL database is migrated",
    )
    p.add_argument("--seed", type=int, default=6)
    args = p.parse_args()
    if args.url and not args.url.startswith(("http://127.0.0.1", "http://localhost", "http://[::1]")):
        raise SystemExit("loopback only: --url must be http://127.0.0.1:… or http://localhost:…")
    procs: list[subprocess.Popen[bytes]] = []
    with tempfile.TemporaryDirectory() as tmp:
        url = args.url
        if url is None:
            extra = {"MICROCLEAR_RATE_LIMIT_PER_SECOND": "50", "MICROCLEAR_RATE_LIMIT_BURST": "100"}
            if args.max_concurrent:
                extra["MICROCLEAR_MAX_CONCURRENT_REQUESTS"] = str(args.max_concurrent)
            procs, url = start_server(
                Path(tmp), args.admin_token, extra, workers=args.workers, database_url=args.database_url
            )
        try:
            communities = setup(url, args.admin_token, args.communities)
            return asyncio.run(run(args, url, communities))
        finally:
            stop_servers(procs)


if __name__ == "__main__":
    raise SystemExit(main())
