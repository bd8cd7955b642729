"""Per-caller rate limit, declared on the route: ``dependencies=[RATE_LIMITED]``.

:func:`rate_limit` takes a token from the caller's bucket (``rate_limit_per_second``,
``rate_limit_burst``; the buckets are :attr:`Runtime.rate_limits
<service.web.runtime.Runtime.rate_limits>`, one set per process) or refuses the request
with 429 ``rate-limited`` and ``Retry-After``.  It runs before the route's other
dependencies (the bearer token is not checked yet: a flood of bad tokens is limited too).

Which routes carry it: ``POST /clear``, ``POST /communities``, agent registration and
every ``/admin/*`` route (the admin router declares it for all its routes);
``tests/api/test_policies.py`` fails when one of them loses it.
"""

from __future__ import annotations

import hashlib
import math
import threading
import time
from collections.abc import MutableMapping
from typing import TYPE_CHECKING, Any

from fastapi import Depends, Request

from service.problems import ProblemError

if TYPE_CHECKING:
    from service.web.runtime import Runtime


class TokenBuckets:
    """Per-caller token buckets (in this process): ``rate`` tokens a second, at most ``burst``."""

    def __init__(self, rate: float, burst: int) -> None:
        self.rate = rate
        self.burst = float(burst)
        self._buckets: dict[str, tuple[float, float]] = {}
        self._lock = threading.Lock()

    def take(self, who: str) -> float:
        """0 when a token was taken; else the seconds until one is available."""
        now = time.monotonic()
        with self._lock:
            tokens, last = self._buckets.get(who, (self.burst, now))
            tokens = min(self.burst, tokens + (now - last) * self.rate)
            if tokens >= 1.0:
                self._buckets[who] = (tokens - 1.0, now)
                wait = 0.0
            else:
                self._buckets[who] = (tokens, now)
                wait = (1.0 - tokens) / self.rate
            if len(self._buckets) > 10_000:  # forget callers whose bucket is full again
                horizon = self.burst / self.rate
                self._buckets = {k: v for k, v in self._buckets.items() if now - v[1] < horizon}
        return wait


def bearer_credentials(value: bytes) -> bytes | None:
    """The token of an ``Authorization: Bearer <token>`` header, however it is spelled (the
    scheme is case-insensitive, RFC 9110 §11.1; spaces around the token are not part of it)."""
    scheme, _, rest = value.strip().partition(b" ")
    token = rest.strip()
    return token if scheme.lower() == b"bearer" and token else None


def caller_key(scope: MutableMapping[str, Any]) -> str:
    """SHA-256 of the caller's bearer token (one key for every spelling of the header), of any
    other Authorization value, or of the client address without one.

    The caller's rate-limit bucket and the scope of its idempotency keys (never the token itself).
    """
    auth = b""
    for name, value in scope.get("headers", []):
        if name == b"authorization":
            auth = value
            break
    if auth:
        token = bearer_credentials(auth)
        return hashlib.sha256(b"bearer:" + token if token is not None else b"other:" + auth.strip()).hexdigest()
    client = scope.get("client") or ("?", 0)
    return hashlib.sha256(f"anonymous:{client[0]}".encode()).hexdigest()


async def rate_limit(request: Request) -> None:
    """Take a token from the caller's bucket, or refuse with 429 ``rate-limited`` + Retry-After."""
    runtime: Runtime = request.app.state.runtime
    wait = runtime.rate_limits.take(caller_key(request.scope))
    if wait <= 0:
        return
    if runtime.metrics is not None:
        runtime.metrics.shed.labels("rate_limited").inc()
    settings = runtime.settings
    raise ProblemError(
        429,
        "rate-limited",
        f"more than {settings.rate_limit_per_second:g} requests a second (burst "
        f"{settings.rate_limit_burst}) on this route for this token; retry after {wait:.2f} s",
        limit="rate_limit_per_second",
        retry_after=max(1, math.ceil(wait)),
    )


#: the declaration a rate-limited route carries: ``@router.post(..., dependencies=[RATE_LIMITED])``
RATE_LIMITED = Depends(rate_limit)

__all__ = ["RATE_LIMITED", "TokenBuckets", "bearer_credentials", "caller_key", "rate_limit"]
