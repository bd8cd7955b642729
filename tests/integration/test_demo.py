"""The README's main job: ``microclear demo`` loads the paper's community and the printed curl clears it."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import httpx
import pytest

from .server import Process, free_port, microclear, service_env


def _curl_request(line: str) -> tuple[str, dict[str, str], str]:
    """(url, headers, body) of the printed ``curl -s -X POST URL -H … -H … -d BODY``."""
    words = shlex.split(line)
    assert words[:4] == ["curl", "-s", "-X", "POST"]
    url, headers, body = words[4], {}, ""
    rest = iter(words[5:])
    for w in rest:
        if w == "-H":
            k, v = next(rest).split(": ", 1)
            headers[k] = v
        elif w == "-d":
            body = next(rest)
    return url, headers, body


def _wait_for_curl(proc: Process, timeout: float = 60) -> str:
    import time

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.proc.poll() is not None:
            raise RuntimeError(proc.output())
        out = proc.output()
        for ln in out.splitlines():
            if ln.strip().startswith("curl "):
                return ln.strip()
        time.sleep(0.1)
    raise RuntimeError(proc.output())


def _serve_until_ready(base: str, proc: Process, timeout: float = 60) -> None:
    import time

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.proc.poll() is not None:
            raise RuntimeError(proc.output())
        try:
            if httpx.get(base + "/healthz", timeout=1).status_code == 200:
                return
        except httpx.HTTPError:
            time.sleep(0.1)
    raise RuntimeError(proc.output())


def test_demo_prints_a_curl_that_clears_the_paper_community(tmp_path: Path) -> None:
    db = tmp_path / "demo.sqlite3"
    env = service_env(db, None)
    for attempt in range(2):  # the second run finds the community already there
        port = free_port()
        proc = Process(
            ["demo", "--port", str(port), "--log-level", "warning"],
            env=env,
            cwd=tmp_path,
            log=tmp_path / f"demo{attempt}.log",
        )
        try:
            line = _wait_for_curl(proc)
            assert "admin token:" in proc.output()
            # why agent tokens are not shown again, and how to get new ones
            out = proc.output()
            assert "stored" in out and "SHA-256" in out and "/agents/{agent_id}/token" in out
            assert ("agent b1 token:" in out) == (attempt == 0) and "MICROCLEAR_ADMIN_TOKEN" in out
            _serve_until_ready(f"http://127.0.0.1:{port}", proc)
            url, headers, body = _curl_request(line)
            assert url == f"http://127.0.0.1:{port}/clear"
            r = httpx.post(url, headers=headers, content=body, timeout=120)
            assert r.status_code == 200, r.text
            assert r.json()["argmax_t"] == 3
            assert r.json()["max_price"] == pytest.approx(20.0, abs=0.05)
            with httpx.Client(
                base_url=f"http://127.0.0.1:{port}", headers={"Authorization": headers["Authorization"]}
            ) as c:
                assert len(c.get("/communities").json()) == 1
        finally:
            proc.stop()


@pytest.mark.parametrize("command", ["demo", "serve"])
def test_a_taken_port_is_one_line_and_exit_2_before_anything_is_printed(tmp_path: Path, command: str) -> None:
    import socket

    db = tmp_path / "demo.sqlite3"
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        out = microclear(command, "--port", str(port), env=service_env(db, None), cwd=tmp_path)
        assert out.returncode == 2 and out.stdout == ""
        assert out.stderr.count("\n") == 1 and "Traceback" not in out.stderr
        assert f"port {port} on 127.0.0.1 is already in use" in out.stderr
        # the port it suggests was free when it said so (the taken one is still held here)
        suggested = re.search(r"--port (\d+) \(make demo PORT=\1\), free now", out.stderr)
        assert suggested is not None, out.stderr
        free = int(suggested.group(1))
        assert free > port
        with socket.socket() as probe:
            probe.bind(("127.0.0.1", free))
    assert not db.exists()  # nothing written either


def test_make_demo_passes_its_port_to_the_command() -> None:
    import subprocess

    root = Path(__file__).resolve().parents[2]
    plan = subprocess.run(
        ["make", "-n", "demo", "PORT=8001"],
        cwd=root,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert plan.returncode == 0, plan.stderr
    assert ".venv/bin/microclear demo --port 8001" in plan.stdout
