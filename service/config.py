"""Service settings, read from ``MICROCLEAR_*`` environment variables (never at import)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, SecretStr
from pydantic_settings import BaseSettings, SettingsConfigDict

DEFAULT_DATABASE_URL = "sqlite:///./microclear.sqlite3"


class Settings(BaseSettings):
    """Everything the service reads from its environment.

    ``MICROCLEAR_DATABASE_URL`` (default: ``microclear.sqlite3`` in the working directory),
    ``MICROCLEAR_ADMIN_TOKEN`` (the coordinator's bearer token; ``microclear serve``
    generates and prints one when unset), and the worker's knobs.
    """

    model_config = SettingsConfigDict(env_prefix="MICROCLEAR_", extra="ignore")

    database_url: str = DEFAULT_DATABASE_URL
    admin_token: SecretStr | None = None
    #: a bearer token for GET /metrics (the admin token works too); without one /metrics is
    #: public only when ``metrics_public`` (``microclear serve`` sets it for loopback binds)
    metrics_token: SecretStr | None = None
    metrics_public: bool = True
    #: run solver jobs on threads inside the API process (``microclear serve``)
    embedded_worker: bool = True
    worker_threads: int = Field(default=2, ge=1, le=16)
    #: how often an idle worker looks for queued jobs
    worker_poll_seconds: float = Field(default=0.5, gt=0, le=60)
    #: how long ``POST /clear`` waits for its run before answering 202 instead
    wait_timeout_seconds: float = Field(default=300.0, gt=0)
    #: the process's clock: ``system``, ``file:PATH`` (an ISO 8601 instant in a file) or
    #: ``offset:SECONDS`` (the machine's time shifted by SECONDS); the last two are for tests
    clock: str = Field(default="system", pattern=r"^(system|file:.+|offset:-?[0-9]+(\.[0-9]+)?)$")
    #: how often the worker fires the communities' due schedules
    schedule_tick_seconds: float = Field(default=5.0, gt=0, le=3600)
    #: clearing engine passed to ``solver.clear`` (None: the solver's default)
    solver_engine: str | None = None
    #: Algorithm 1 settings used for admin δ_max jobs and automatic cap recomputation
    bisection_steps: int = Field(default=30, ge=1, le=200)
    bisection_initial_upper: float = Field(default=1.0, gt=0)

    # --- the database and the job queue -------------------------------------------------
    #: how long a SQLite writer waits for the write lock before the request answers 503
    sqlite_busy_timeout_ms: int = Field(default=5000, ge=0, le=600_000)
    #: connections per API process on PostgreSQL (and as many again in overflow)
    database_pool_size: int = Field(default=10, ge=1, le=200)
    #: a claimed job's lease; a job whose lease expired (its worker died) is claimed again
    lease_seconds: float = Field(default=30.0, gt=0)
    #: how often a worker renews the leases of its running jobs and its own heartbeat
    heartbeat_seconds: float = Field(default=5.0, gt=0)
    #: a job claimed this many times without finishing (its worker died each time) fails
    max_attempts: int = Field(default=5, ge=1, le=100)
    #: at most this many jobs queued; beyond, POST /clear and δ_max answer 503 + Retry-After
    max_queued_jobs: int = Field(default=1000, ge=1)
    #: jobs one community may have queued (its clearings, scheduled ones too, and δ_max)
    max_queued_per_community: int = Field(default=50, ge=1)

    # --- limits ---------------------------------------------------------------------------
    #: request bodies above this many bytes are refused with 413
    max_body_bytes: int = Field(default=1_000_000, ge=1024)
    #: a request body must arrive whole within this many seconds (else 408); until it has, the
    #: request holds none of the max_concurrent_requests slots
    body_timeout_seconds: float = Field(default=10.0, gt=0)
    #: a request head (line and headers) must arrive whole within this many seconds of the
    #: connection (or of its first byte after a response), else 408 and closed (microclear serve)
    head_timeout_seconds: float = Field(default=5.0, gt=0)
    #: connections one peer address may hold open at once; a new one beyond is refused (503, closed)
    max_connections_per_peer: int = Field(default=64, ge=1)
    #: connections the process holds open at once; a new one beyond is refused (503, closed)
    max_connections: int = Field(default=1024, ge=1)
    #: seconds an idle keep-alive connection stays open after a response
    keep_alive_seconds: int = Field(default=5, ge=1)
    max_agents_per_community: int = Field(default=1000, ge=1)
    max_horizon: int = Field(default=10_000, ge=1)
    #: d, the length of x (rows of A, B)
    max_state_dim: int = Field(default=64, ge=1)
    #: m, the length of u (columns of B)
    max_input_dim: int = Field(default=64, ge=1)
    #: series uploads (PV, ambient, metered) one agent may have stored; beyond, 422 limit-exceeded
    max_series_versions_per_agent: int = Field(default=10_000, ge=1)
    #: bytes of stored series values (their JSON text) one agent may have; beyond, 422 limit-exceeded
    max_series_bytes_per_agent: int = Field(default=10_000_000, ge=1)
    #: wall time of one solve (a clearing, or a whole δ_max bisection); None: no limit
    solver_time_limit_seconds: float | None = Field(default=300.0, gt=0)
    #: run each job's solve (and each replay) in a child process of a warm pool, with the limits
    #: below (service/sandbox.py); off, it runs on the worker's thread with none of them
    isolate_solves: bool = True
    #: address space a solve process may add to what it had when it started (RLIMIT_AS); past it
    #: the job fails ``resources-exceeded`` (memory) and the process is replaced; None: no limit
    solve_memory_bytes: int | None = Field(default=8 * 2**30, ge=16 * 2**20)
    #: CPU time one solve may use (RLIMIT_CPU, all its threads); past it the job fails
    #: ``resources-exceeded`` (cpu); None: no limit
    solve_cpu_seconds: float | None = Field(default=1200.0, gt=0)
    #: a solve still running solver_time_limit_seconds + this many seconds after it started is
    #: killed (the solver's own check runs only between evaluations): ``solver-failure`` time_limit
    solve_grace_seconds: float = Field(default=2.0, ge=0)
    #: a job whose estimated peak memory (solver.estimate_cost, from n, d, m and N) is above this
    #: is refused at submission (POST /clear, δ_max, replay) with 422 limit-exceeded; None: no budget
    max_job_memory_bytes: int | None = Field(default=4 * 2**30, ge=1)
    #: the jobs a worker process runs at once may together be estimated at most this much peak
    #: memory: a job that does not fit what is free waits for it (alone, any job runs); None: the
    #: per-job budget max_job_memory_bytes (and no limit when that is None too)
    max_running_job_memory_bytes: int | None = Field(default=None, ge=1)
    #: likewise for its estimated floating-point work (a δ_max counts each bisection step's solve)
    max_job_flops: float | None = Field(default=1e13, gt=0)
    #: the most bisection steps a δ_max request may ask for
    max_bisection_steps: int = Field(default=200, ge=1, le=1000)
    #: the most scan points a safe δ_max request may ask for (``"scan"``; the solver's default is 24)
    max_scan_points: int = Field(default=200, ge=2, le=10_000)
    #: the most random box points a safe δ_max request may ask for (``"box"``; the default is 8 with tracking agents)
    max_box_samples: int = Field(default=200, ge=0, le=10_000)
    #: requests handled at once per API process; beyond, 503 + Retry-After
    max_concurrent_requests: int = Field(default=256, ge=1)

    #: the hosts a webhook may point at, comma-separated (``127.0.0.1,localhost``); unset: any.
    #: Checked when one is registered and again before every delivery
    webhook_hosts: str | None = Field(default=None, max_length=2000)

    # --- abuse ----------------------------------------------------------------------------
    #: per-token rate of POST /clear, agent registration and /admin/* (token bucket, per process)
    rate_limit_per_second: float = Field(default=20.0, gt=0)
    rate_limit_burst: int = Field(default=40, ge=1)
    #: open job event streams (GET /jobs/{id}/events) per caller, and in all, per API process
    max_event_streams_per_caller: int = Field(default=4, ge=1)
    max_event_streams: int = Field(default=200, ge=1)
    #: how long an OpenADR 3 access token of the token endpoint is valid (OAuth 2.0 ``expires_in``)
    ven_token_seconds: int = Field(default=3600, ge=60, le=86_400)
    #: an Idempotency-Key is remembered this long
    idempotency_ttl_seconds: float = Field(default=86_400.0, gt=0)
    #: a request holding a key this long without finishing (its process died) gives it up
    idempotency_lock_seconds: float = Field(default=600.0, gt=0)

    # --- operations -----------------------------------------------------------------------
    #: ``json`` (one object per line, with the request id) or ``text``
    log_format: Literal["json", "text"] = "json"
