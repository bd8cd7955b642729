"""Service settings, read from ``MICROCLEAR_*`` environment variables (never at import)."""

from __future__ import annotations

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
    #: run solver jobs on threads inside the API process (``microclear serve``)
    embedded_worker: bool = True
    worker_threads: int = Field(default=2, ge=1, le=16)
    #: how often an idle worker looks for queued jobs
    worker_poll_seconds: float = Field(default=0.5, gt=0, le=60)
    #: how long ``POST /clear`` waits for its run before answering 202 instead
    wait_timeout_seconds: float = Field(default=300.0, gt=0)
    #: clearing engine passed to ``solver.clear`` (None: the solver's default)
    solver_engine: str | None = None
    #: Algorithm 1 settings used for admin δ_max jobs and automatic cap recomputation
    bisection_steps: int = Field(default=30, ge=1, le=200)
    bisection_initial_upper: float = Field(default=1.0, gt=0)
