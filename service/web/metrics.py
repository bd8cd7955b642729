"""Prometheus metrics of one process: request latency, queue depth, job durations, solver iterations.

Each app has its own :class:`prometheus_client.CollectorRegistry` (tests build many apps in
one process).  The queue depth is read from the database when ``/metrics`` is scraped, so
it is the same from every API process; job durations and solver iterations are those of
the jobs this process's embedded worker ran.
"""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.exposition import CONTENT_TYPE_LATEST

LATENCY_BUCKETS = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0)
JOB_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0)
ITERATION_BUCKETS = (1, 2, 5, 10, 20, 50, 100, 200, 500, 1000)

CONTENT_TYPE = CONTENT_TYPE_LATEST


class Metrics:
    """The collectors; :meth:`job_finished` / :meth:`solver_iterations` make it a worker observer."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        self.request_seconds = Histogram(
            "microclear_http_request_duration_seconds",
            "HTTP request latency by route template, method and status code",
            ("method", "route", "status"),
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.in_flight = Gauge(
            "microclear_http_requests_in_flight", "HTTP requests being handled", registry=self.registry
        )
        self.shed = Counter(
            "microclear_http_shed_total",
            "requests refused to protect the service "
            "(reason: rate_limited, overloaded, too_large, slow_body, unauthenticated)",
            ("reason",),
            registry=self.registry,
        )
        self.queue = Gauge(
            "microclear_jobs",
            "jobs in the database by status (queue depth: status=queued)",
            ("status",),
            registry=self.registry,
        )
        self.job_seconds = Histogram(
            "microclear_job_duration_seconds",
            "wall time of solver jobs run by this process, claim to outcome",
            ("kind", "status"),
            buckets=JOB_BUCKETS,
            registry=self.registry,
        )
        self.iterations = Histogram(
            "microclear_solver_iterations",
            "solver iterations per clearing (kind=clear) or bisection steps per δ_max (kind=delta_max)",
            ("kind",),
            buckets=ITERATION_BUCKETS,
            registry=self.registry,
        )

    def job_finished(self, kind: str, status: str, seconds: float) -> None:
        self.job_seconds.labels(kind, status).observe(seconds)

    def solver_iterations(self, kind: str, iterations: int) -> None:
        self.iterations.labels(kind).observe(iterations)

    def set_queue(self, depth: dict[str, int]) -> None:
        for status, n in depth.items():
            self.queue.labels(status).set(n)

    def render(self) -> bytes:
        return generate_latest(self.registry)


__all__ = ["CONTENT_TYPE", "Metrics"]
