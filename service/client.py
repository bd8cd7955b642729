"""Deprecated: the Python client is :mod:`microclear_client`, its own distribution ``microclear-client``.

``from service.client import Client`` keeps working for one minor release, with a
``DeprecationWarning``; write ``from microclear_client import Client`` (docs/api-tour.md).
"""

from __future__ import annotations

import warnings

from microclear_client import (
    ROUTES,
    AsyncClient,
    Call,
    Client,
    JobEvent,
    MicroclearError,
    RetryPolicy,
    Route,
)

__all__ = ["ROUTES", "AsyncClient", "Call", "Client", "JobEvent", "MicroclearError", "RetryPolicy", "Route"]

warnings.warn(
    "service.client is deprecated: the client is microclear_client (pip install ./client, the microclear-client "
    "distribution); write `from microclear_client import Client`",
    DeprecationWarning,
    stacklevel=2,
)
