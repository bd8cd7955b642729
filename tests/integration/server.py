"""Start ``microclear serve`` / ``microclear worker`` as real subprocesses on a free loopback port."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from datetime import datetime
from pathlib import Path
from typing import IO, Any

import httpx

from microclear_client import Client
from tests.clocks import hour_start_offset

ROOT = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def database_url(db: Path | str) -> str:
    """A SQLite file path, or a database URL as it is."""
    return db if isinstance(db, str) else f"sqlite:///{db}"


#: the hosts a test server may send webhooks to
LOOPBACK_HOSTS = "127.0.0.1,localhost,::1"


#: for a server or worker whose subject is not the solve pool: its solves on its own threads
#: (``MICROCLEAR_ISOLATE_SOLVES=false``, a supported setting), as the in-process API tests do. A pool
#: costs each process ~2.5 s of CPU at start (its forkserver's imports) and the suite is CPU-bound;
#: the pool itself is tested behind real servers where it is the subject or on the user's path (the
#: isolation, budget and fault files, the paper flow and restarts, the standalone worker, the
#: wheel, the demo and the tours), all with the default (a pool).
THREAD_SOLVES = {"MICROCLEAR_ISOLATE_SOLVES": "false"}


def service_env(db_path: Path | str, admin_token: str | None, **extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("MICROCLEAR_")}
    env["MICROCLEAR_DATABASE_URL"] = database_url(db_path)
    # every process of the session reads the same "now" (tests/clocks.py)
    env["MICROCLEAR_CLOCK"] = f"offset:{hour_start_offset():.6f}"
    if admin_token is not None:
        env["MICROCLEAR_ADMIN_TOKEN"] = admin_token
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    # a test server sends webhooks to this machine only (the fuzzer registers webhooks at random hosts)
    env["MICROCLEAR_WEBHOOK_HOSTS"] = LOOPBACK_HOSTS
    env.update(extra)
    return env


def microclear(*args: str, env: dict[str, str], cwd: Path, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "service.cli", *args], env=env, cwd=cwd, capture_output=True, text=True, timeout=timeout
    )


class Process:
    """A ``microclear`` subprocess; output goes to a log file read on failure."""

    def __init__(self, args: list[str], *, env: dict[str, str], cwd: Path, log: Path) -> None:
        self.log_path = log
        self._log: IO[str] = log.open("w", encoding="utf-8")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "service.cli", *args], env=env, cwd=cwd, stdout=self._log, stderr=subprocess.STDOUT
        )

    def output(self) -> str:
        if not self._log.closed:
            self._log.flush()
        return self.log_path.read_text(encoding="utf-8")

    def kill(self) -> None:
        """kill -9: no shutdown handler runs."""
        self.proc.kill()
        self.proc.wait(20)
        self._log.close()

    def stop(self, timeout: float = 20) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout)
        self._log.close()
        return int(self.proc.returncode)


class Server(Process):
    """``microclear serve`` on 127.0.0.1:<free port>, ready when /healthz answers."""

    def __init__(
        self,
        db_path: Path | str,
        *,
        admin_token: str | None,
        cwd: Path,
        extra_args: tuple[str, ...] = (),
        log_level: str = "warning",
        **env: str,
    ) -> None:
        self._args, self._env, self._cwd = [*extra_args], service_env(db_path, admin_token, **env), cwd
        self._log_level = log_level
        self._start()

    def _start(self) -> None:
        self.port = free_port()
        self.base_url = f"http://127.0.0.1:{self.port}"
        super().__init__(
            ["serve", "--host", "127.0.0.1", "--port", str(self.port), "--log-level", self._log_level, *self._args],
            env=self._env,
            cwd=self._cwd,
            log=self._cwd / f"serve-{self.port}.log",
        )

    def _listens(self) -> bool:
        """This process holds the listening socket on its port: the /healthz that answered is its own,
        not another test's server that took the free port first (Linux: /proc/net/tcp and its fds)."""
        try:
            mine = {os.readlink(f"/proc/{self.proc.pid}/fd/{fd}") for fd in os.listdir(f"/proc/{self.proc.pid}/fd")}
            rows = Path("/proc/net/tcp").read_text().splitlines()[1:]
        except OSError:
            return False
        port = f"{self.port:04X}"
        return any(
            f[1].endswith(f":{port}") and f[3] == "0A" and f"socket:[{f[9]}]" in mine for f in (r.split() for r in rows)
        )

    def wait_ready(self, timeout: float = 60) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                if "address already in use" in self.output():  # another process took the free port: another
                    self._log.close()
                    self._start()
                    continue
                raise RuntimeError(f"microclear serve exited with {self.proc.returncode}:\n{self.output()}")
            try:
                if httpx.get(self.base_url + "/healthz", timeout=1).status_code == 200 and self._listens():
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.1)
        raise RuntimeError(f"microclear serve did not become ready:\n{self.output()}")

    def client(self, token: str | None = None, **kw: Any) -> httpx.Client:
        """Raw httpx, for tests about the wire (headers, malformed bodies, attacks)."""
        headers = {"Authorization": f"Bearer {token}"} if token else {}
        return httpx.Client(base_url=self.base_url, headers=headers, timeout=120, **kw)

    def api(self, token: str | None = None, **kw: Any) -> Client:
        """The Python client (``microclear_client``) as the caller ``token``: how a user drives the API."""
        return Client(self.base_url, token, **kw)


@contextmanager
def running_server(db_path: Path | str, *, admin_token: str, cwd: Path, **env: str) -> Iterator[Server]:
    """``microclear serve --migrate`` on ``db_path``, ready, stopped on exit."""
    server = Server(db_path, admin_token=admin_token, cwd=cwd, extra_args=("--migrate",), **env)
    try:
        server.wait_ready()
        yield server
    finally:
        server.stop()


PAPER_AGENTS: list[dict[str, Any]] = json.loads((ROOT / "examples" / "paper_finite.json").read_text("utf-8"))["agents"]


def register_paper_agents(c: httpx.Client, cid: int, key: str) -> dict[str, tuple[int, str]]:
    """The paper's b1, b2, b3 registered with the enrollment key ``key``: name → (id, token)."""
    agents = {}
    for a in PAPER_AGENTS:
        body = {k: a[k] for k in ("name", "A", "B", "H", "R", "x0", "q")}
        r = c.post(f"/communities/{cid}/agents", json=body, headers={"Authorization": f"Bearer {key}"})
        assert r.status_code == 201, r.text
        agents[a["name"]] = (int(r.json()["id"]), str(r.json()["token"]))
    return agents


def enroll_paper_agents(api: Client, cid: int, key: str) -> dict[str, tuple[int, str]]:
    """:func:`register_paper_agents` through the Python client: name → (id, token)."""
    enrolled = api.with_token(key)
    agents = {}
    for a in PAPER_AGENTS:
        agent = enrolled.register_agent(cid, {k: a[k] for k in ("name", "A", "B", "H", "R", "x0", "q")})
        agents[agent.name] = (agent.id, agent.token)
    return agents


class Clock:
    """The servers' clock: an instant in a file (``MICROCLEAR_CLOCK=file:…``), replaced atomically,
    so a reader never sees half a time."""

    def __init__(self, path: Path, start: datetime) -> None:
        self.path = path
        self.set(start)

    def set(self, at: datetime) -> None:
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(at.isoformat(), encoding="utf-8")
        tmp.replace(self.path)


def until(what: str, check: Callable[[], Any], timeout: float = 60.0) -> Any:
    """Poll ``check`` until it returns something truthy (bounded; the server works meanwhile)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = check()
        if value:
            return value
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")
