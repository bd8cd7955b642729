"""The payloads of the two job kinds: a clearing and a δ_max."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from microclear_client.enums import ShapingMethod
from microclear_client.models.results import SCHEMA_VERSION, UNREACHABLE, Unreachable
from microclear_client.models.results import Frozen as _Frozen
from service.bridge.inputs import JobInputs


class ClearPayload(_Frozen):
    """A clearing job: its run holds the :class:`Snapshot` it solves."""

    schema_version: Literal[3] = SCHEMA_VERSION
    clearing_run_id: int


class DeltaMaxPayload(_Frozen):
    """A δ_max job: the inputs frozen at submission and how to compute the cap."""

    schema_version: Literal[3] = SCHEMA_VERSION
    inputs: JobInputs
    method: ShapingMethod
    apply: bool = Field(description="make the result the community's shaping cap")
    steps: int | None = Field(description="bisection steps (None: the configured default)")
    scan: int | None = Field(default=None, description="safe: scan points (None: the solver's default)")
    box: int | None = Field(default=None, description="safe: random box points (None: the solver's default)")
    unreachable: Unreachable = Field(default="refuse", description=UNREACHABLE)
