"""The server's logs as a newcomer sees them: ``microclear serve`` on a terminal (a pseudo-terminal)
writes JSON lines without ANSI colour codes, and the dashboard's 2-second poll writes no access
line at the default level (issue 16)."""

from __future__ import annotations

import json
import os
import pty
import select
import subprocess
import sys
import time
from pathlib import Path

import httpx

from .server import free_port, service_env

ADMIN = "terminal-admin-token-0123456789"


def _read_until(fd: int, needle: bytes, seconds: float) -> bytes:
    """What the terminal showed until ``needle`` (or ``seconds`` passed, or it closed)."""
    out = b""
    deadline = time.monotonic() + seconds
    while needle not in out and time.monotonic() < deadline:
        ready, _, _ = select.select([fd], [], [], max(0.0, deadline - time.monotonic()))
        if not ready:
            break
        try:
            chunk = os.read(fd, 65536)
        except OSError:  # the other end closed
            break
        if not chunk:
            break
        out += chunk
    return out


def test_serve_on_a_terminal_writes_json_lines_without_colour_and_polls_at_debug_only(tmp_path: Path) -> None:
    port = free_port()
    master, slave = pty.openpty()
    proc = subprocess.Popen(
        [sys.executable, "-m", "service.cli", "serve", "--migrate", "--port", str(port), "--log-level", "info"],
        env=service_env(tmp_path / "t.sqlite3", ADMIN),
        cwd=tmp_path,
        stdin=subprocess.DEVNULL,
        stdout=slave,
        stderr=slave,
    )
    os.close(slave)
    try:
        shown = _read_until(master, b"Uvicorn running on", 90)
        assert b"Uvicorn running on" in shown, shown.decode(errors="replace")
        base = f"http://127.0.0.1:{port}"
        auth = {"Authorization": f"Bearer {ADMIN}"}
        cid = httpx.post(
            f"{base}/communities", json={"name": "t", "horizon": 2, "price_threshold": 1.0}, headers=auth
        ).json()["id"]
        for _ in range(3):  # the dashboard's poll
            assert httpx.get(f"{base}/communities/{cid}/dashboard/data", headers=auth).status_code == 200
        assert httpx.get(f"{base}/communities/{cid}/dashboard/data").status_code == 401  # a refusal: logged
        assert httpx.get(f"{base}/communities", headers=auth).status_code == 200  # the marker line
        # the GET's own line (the POST's line has the same path and route, and may come later)
        shown += _read_until(master, b'"msg": "GET /communities 200 ', 30)
    finally:
        proc.terminate()
        proc.wait(timeout=30)
        os.close(master)
    assert b"\x1b[" not in shown, shown.decode(errors="replace")
    lines = [json.loads(ln) for ln in shown.decode().splitlines() if ln.startswith("{")]
    assert any(ln["msg"].startswith("Uvicorn running on") for ln in lines) and "color_message" not in str(lines)
    access = [(ln["path"], ln["status"]) for ln in lines if ln.get("logger") == "microclear.http"]
    dashboard = f"/communities/{cid}/dashboard/data"
    assert (dashboard, 200) not in access and (dashboard, 401) in access and ("/communities", 200) in access
