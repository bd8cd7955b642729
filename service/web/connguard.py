"""The connections a server accepts: a deadline on each request head, and caps per peer and in total.

uvicorn keeps a connection that sent part of a request head, and then nothing, open for ever (its
keep-alive timeout runs only between requests), so anyone without a token could hold every file
descriptor of the process (issue 31, finding 2).  :class:`ConnectionGuard` gives ``microclear
serve`` an HTTP protocol (uvicorn's h11 one, :meth:`ConnectionGuard.protocol`) that

* closes a connection whose request head is not complete ``head_timeout`` seconds after it began
  waiting for one (at connect, or at the first byte after a response) — a trickled head gets no
  more time than a silent one;
* refuses a new connection at once (``503``, then closed) when its peer address already holds
  ``max_per_peer`` connections, or the process ``max_total``;

and counts each for ``/metrics`` (``microclear_connections_refused_total{reason}``,
``microclear_connections_open``).  Idle keep-alive connections are closed by uvicorn after its
``timeout_keep_alive``.  One guard per server: no state is shared between servers of a process.
"""

from __future__ import annotations

import asyncio
import threading
from collections import Counter
from collections.abc import Iterator
from typing import Any

from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
from prometheus_client.registry import Collector
from uvicorn.protocols.http.h11_impl import H11Protocol

REFUSED = b"HTTP/1.1 503 Service Unavailable\r\nConnection: close\r\nContent-Length: 0\r\nRetry-After: 1\r\n\r\n"
TIMED_OUT = b"HTTP/1.1 408 Request Timeout\r\nConnection: close\r\nContent-Length: 0\r\n\r\n"
REASONS = ("head_timeout", "per_peer", "total")


class ConnectionGuard(Collector):
    """The limits of one server's connections and what they refused (a Prometheus collector)."""

    def __init__(self, *, head_timeout: float, max_per_peer: int, max_total: int) -> None:
        self.head_timeout = head_timeout
        self.max_per_peer = max_per_peer
        self.max_total = max_total
        self.by_peer: Counter[str] = Counter()
        self.refused: Counter[str] = Counter()
        self._lock = threading.Lock()  # the event loop's thread writes, a scrape's thread reads

    @property
    def open(self) -> int:
        return sum(self.by_peer.values())

    def admit(self, peer: str) -> str | None:
        """Count a new connection from ``peer``; or the reason it is refused (not counted)."""
        with self._lock:
            if self.open >= self.max_total:
                reason = "total"
            elif self.by_peer[peer] >= self.max_per_peer:
                reason = "per_peer"
            else:
                self.by_peer[peer] += 1
                return None
            self.refused[reason] += 1
            return reason

    def release(self, peer: str) -> None:
        with self._lock:
            self.by_peer[peer] -= 1
            if self.by_peer[peer] <= 0:
                del self.by_peer[peer]

    def timed_out(self) -> None:
        with self._lock:
            self.refused["head_timeout"] += 1

    def collect(self) -> Iterator[Any]:
        refused = CounterMetricFamily(
            "microclear_connections_refused",
            "connections closed to protect the service (reason: head_timeout, per_peer, total)",
            labels=["reason"],
        )
        with self._lock:
            for reason in REASONS:
                refused.add_metric([reason], self.refused[reason])
            open_now = self.open
        yield refused
        yield GaugeMetricFamily("microclear_connections_open", "HTTP connections open now", value=open_now)

    def protocol(self) -> type[H11Protocol]:
        """uvicorn's h11 protocol under this guard's limits (``uvicorn.run(..., http=...)``)."""
        guard = self

        class Guarded(H11Protocol):  # type: ignore[misc]  # uvicorn ships no types for it
            _peer: str | None = None
            _head_timer: asyncio.TimerHandle | None = None

            def connection_made(self, transport: asyncio.Transport) -> None:
                super().connection_made(transport)
                peer = self.client[0] if self.client else "unknown"
                if guard.admit(peer) is not None:
                    transport.write(REFUSED)
                    transport.close()
                    return
                self._peer = peer
                self._arm()

            def connection_lost(self, exc: Exception | None) -> None:
                self._disarm()
                if self._peer is not None:
                    guard.release(self._peer)
                    self._peer = None
                super().connection_lost(exc)

            def data_received(self, data: bytes) -> None:
                if self._peer is None:  # refused: nothing it sends is read
                    return
                super().data_received(data)
                if self.cycle is None or self.cycle.response_complete:
                    self._arm()  # still (or again) waiting for a whole head: the deadline stands
                else:
                    self._disarm()  # the head is in: the body has its own deadline (the middleware)

            def _arm(self) -> None:
                if self._head_timer is None:
                    self._head_timer = self.loop.call_later(guard.head_timeout, self._expired)

            def _disarm(self) -> None:
                if self._head_timer is not None:
                    self._head_timer.cancel()
                    self._head_timer = None

            def _expired(self) -> None:
                self._head_timer = None
                if self.cycle is None or self.cycle.response_complete:
                    guard.timed_out()
                    if not self.transport.is_closing():
                        if self.cycle is None:  # a head that never came: say why before closing
                            self.transport.write(TIMED_OUT)
                        self.transport.close()

        return Guarded


__all__ = ["REASONS", "ConnectionGuard"]
