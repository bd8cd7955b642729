"""Operations: the readiness checks behind ``GET /readyz`` and the queue depth behind ``GET /metrics``."""

from __future__ import annotations

from datetime import timedelta
from typing import Any

from sqlalchemy import text
from sqlalchemy.exc import SQLAlchemyError
from sqlalchemy.orm import Session

import service.store.queue as queue
from service.problems import ProblemError
from service.store.models import utcnow


def readiness(session: Session, *, embedded_worker: bool | None, heartbeat_seconds: float) -> dict[str, Any]:
    """Ready: the database answers and a worker is alive, else 503 ``not-ready``.

    ``embedded_worker`` is whether this process's worker runs (None: there is none, so a
    ``microclear worker`` must have beaten within 3 heartbeats of ``heartbeat_seconds``).
    """
    try:
        session.execute(text("SELECT 1"))
        checks: dict[str, Any] = {"database": "ok"}
        if embedded_worker is not None:
            checks["worker"] = "embedded, alive" if embedded_worker else "embedded, not running"
            worker_ok = embedded_worker
        else:
            seen = queue.last_worker_beat(session)
            worker_ok = seen is not None and utcnow() - seen < timedelta(seconds=3 * heartbeat_seconds)
            checks["worker"] = "external, heartbeat " + (seen.isoformat().replace("+00:00", "Z") if seen else "never")
        checks["queue"] = queue.depth(session)
    except SQLAlchemyError as exc:
        raise ProblemError(
            503, "not-ready", f"the database does not answer ({type(exc).__name__})", database="error", retry_after=1
        ) from None
    if not worker_ok:
        raise ProblemError(503, "not-ready", f"no live solver worker: {checks['worker']}", retry_after=1, **checks)
    return {"status": "ready", **checks}


def queue_depth(session: Session) -> dict[str, int]:
    """Jobs by status (the queue depth is ``queued``)."""
    return queue.depth(session)


__all__ = ["queue_depth", "readiness"]
