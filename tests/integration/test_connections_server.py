"""Issue 31, finding 2, against a real ``microclear serve``: sockets that send part of a request head
and then nothing no longer hold the process's file descriptors.  A peer gets at most
``MICROCLEAR_MAX_CONNECTIONS_PER_PEER`` connections (the rest refused at once, 503), a head must be
whole within ``MICROCLEAR_HEAD_TIMEOUT_SECONDS`` (else 408 and closed), and a bystander from another
address is served throughout; /metrics counts what was refused."""

from __future__ import annotations

import socket
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from .server import THREAD_SOLVES, Server, running_server

ADMIN = "connections-admin-token"
IDLE = 300  # above the per-peer cap, and above the 256 file descriptors the finding ran with
PER_PEER = 20
RESET = b"<reset>"


@pytest.fixture
def server(tmp_path: Path) -> Iterator[Server]:
    env = {
        **THREAD_SOLVES,
        "MICROCLEAR_HEAD_TIMEOUT_SECONDS": "1.5",
        "MICROCLEAR_MAX_CONNECTIONS_PER_PEER": str(PER_PEER),
        "MICROCLEAR_MAX_CONNECTIONS": "100",
    }
    with running_server(tmp_path / "microclear.sqlite3", admin_token=ADMIN, cwd=tmp_path, **env) as s:
        yield s


def _answer(sock: socket.socket, timeout: float) -> bytes:
    """What the server sent before closing ``sock``: b"" if it closed without a word, RESET if it
    reset it (a refused connection's unread head makes the kernel send a reset, which may overtake
    the 503); a timeout here is a socket the server left open."""
    sock.settimeout(timeout)
    got = b""
    while True:
        try:
            chunk = sock.recv(4096)
        except ConnectionResetError:
            return got or RESET
        if not chunk:
            return got
        got += chunk


def test_idle_heads_are_capped_per_peer_timed_out_and_a_bystander_is_served(server: Server) -> None:
    idle: list[socket.socket] = []
    try:
        for _ in range(IDLE):
            s = socket.create_connection(("127.0.0.1", server.port), timeout=5)
            s.sendall(b"GET /healthz HTTP/1.1\r\nHost: x\r\n")  # and then nothing
            idle.append(s)
        # a bystander on another address of this machine is served at once
        bystander = httpx.HTTPTransport(local_address="127.0.0.2")
        with httpx.Client(base_url=server.base_url, transport=bystander, timeout=5) as c:
            started = time.monotonic()
            assert c.get("/healthz").status_code == 200
            assert time.monotonic() - started < 1.0
            # every idle socket is closed by the server: refused beyond the cap, timed out within it
            answers = [_answer(s, timeout=10) for s in idle]
            refused = [a for a in answers if a.startswith(b"HTTP/1.1 503") or a == RESET]
            timed_out = [a for a in answers if a.startswith(b"HTTP/1.1 408")]
            assert len(timed_out) == PER_PEER and len(refused) == IDLE - PER_PEER, {a[:12] for a in answers}
            assert c.get("/healthz").status_code == 200
            metrics = c.get("/metrics", headers={"Authorization": f"Bearer {ADMIN}"}).text
    finally:
        for s in idle:
            s.close()
    assert f'microclear_connections_refused_total{{reason="per_peer"}} {float(IDLE - PER_PEER)}' in metrics
    assert f'microclear_connections_refused_total{{reason="head_timeout"}} {float(PER_PEER)}' in metrics
    assert "microclear_connections_open 1.0" in metrics  # the bystander's own


def test_a_trickled_head_gets_no_more_time_than_a_silent_one(server: Server) -> None:
    s = socket.create_connection(("127.0.0.1", server.port), timeout=5)
    try:
        started = time.monotonic()
        for part in (b"GET /healthz", b" HTTP/1.1\r\n", b"Host: x\r\n"):
            s.sendall(part)
            time.sleep(0.5)  # the attack itself: a byte now and then
        answer = _answer(s, timeout=10)
        assert answer.startswith(b"HTTP/1.1 408") and time.monotonic() - started < 3.0
    finally:
        s.close()
    with httpx.Client(base_url=server.base_url, timeout=5) as c:  # a whole head is answered as ever
        assert c.get("/healthz").status_code == 200
