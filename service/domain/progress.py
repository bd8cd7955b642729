"""Progress of long jobs: Algorithm 1's bisection steps written to ``job.progress``, throttled.

The worker hands a :func:`bisection_recorder` to each job computation (:class:`service.domain.compute.JobContext`);
each step calls it with (k, K, b, d, L, λ̄*(L)).  It writes one small UPDATE at most every
``min_interval`` seconds (always the first and the last step), in its own short unit of
work, so a fast bisection does not hammer the database and a slow one is visible at
``GET /jobs/{id}`` and ``GET /jobs/{id}/events`` while it runs.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

from sqlalchemy.exc import SQLAlchemyError

import service.store.queue as queue
from service.store.db import SessionFactory, unit_of_work
from service.store.models import utcnow

log = logging.getLogger("microclear.progress")

#: default minimum time between two progress writes of one job, seconds
MIN_INTERVAL = 0.5

ProgressFn = Callable[[int, int, float, float, float, float], None]


def bisection_progress(
    k: int, steps: int, b: float, d: float, L: float, lam: float, *, phase: str, price_threshold: float | None
) -> dict[str, Any]:
    """The ``job.progress`` document of bisection step k of K (JSON values only)."""
    return {
        "phase": phase,
        "step": k,
        "steps": steps,
        "bracket": [b, d],
        "delta": L,
        "lambda_bar": lam,
        "price_threshold": price_threshold,
        "updated_at": utcnow().isoformat().replace("+00:00", "Z"),
    }


def bisection_recorder(
    factory: SessionFactory,
    job_id: int,
    *,
    phase: str = "bisection",
    price_threshold: float | None = None,
    min_interval: float = MIN_INTERVAL,
    clock: Callable[[], float] = time.monotonic,
) -> ProgressFn:
    """A ``progress`` callback that records the step in ``job.progress`` (throttled).

    A failed write is logged and skipped: progress is advisory and must never fail a job.
    """
    last = [float("-inf")]

    def record(k: int, steps: int, b: float, d: float, L: float, lam: float) -> None:
        now = clock()
        # always the first step and the last (k = K, or b = d: the bracket collapsed and the bisection stops)
        if k != 1 and k != steps and b != d and now - last[0] < min_interval:
            return
        last[0] = now
        doc = bisection_progress(k, steps, b, d, L, lam, phase=phase, price_threshold=price_threshold)
        try:
            with unit_of_work(factory) as session:
                queue.set_progress(session, job_id, doc)
        except SQLAlchemyError as exc:
            log.warning("job %d: progress not recorded (%s)", job_id, type(exc).__name__)

    return record


__all__ = ["MIN_INTERVAL", "bisection_progress", "bisection_recorder"]
