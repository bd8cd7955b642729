"""Schedules: clearings the service fires itself, and the slots they decided."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

from microclear_client.models._common import LOOKAHEAD, Lookahead, Resolution, _Request


class ScheduleCreate(_Request):
    """A clearing the service fires itself, in the community's local time.

    ``day_ahead``: at ``gate_closure`` (local ``HH:MM``) each day, clear the whole next local day.
    ``rolling``: every ``every``, ``lead`` before each slot, clear ``window`` from the slot.
    """

    kind: Literal["day_ahead", "rolling"]
    gate_closure: str | None = Field(default=None, description="day_ahead: local time of the gate, e.g. 12:00")
    delivery: Literal["next_day"] | None = Field(default=None, description="day_ahead: what is cleared")
    every: Resolution | None = Field(default=None, description="rolling: the slot interval, e.g. PT15M")
    lead: str | None = Field(default=None, description="rolling: how long before a slot it fires, e.g. PT5M")
    window: str | None = Field(default=None, description="rolling: the window cleared from each slot, e.g. PT24H")
    lookahead: Lookahead | None = Field(
        default=None, description="each window's lookahead (default: the community's at each firing): " + LOOKAHEAD
    )

    @model_validator(mode="after")
    def _fields_of_the_kind(self) -> ScheduleCreate:
        own = {"day_ahead": {"gate_closure", "delivery"}, "rolling": {"every", "lead", "window"}}[self.kind]
        needed = {"day_ahead": {"gate_closure"}, "rolling": {"every", "lead", "window"}}[self.kind]
        given = {k for k in ("gate_closure", "delivery", "every", "lead", "window") if getattr(self, k) is not None}
        if given - own:
            raise ValueError(
                f"a {self.kind} schedule takes {', '.join(sorted(own))}, not {', '.join(sorted(given - own))}"
            )
        if needed - given:
            raise ValueError(f"a {self.kind} schedule needs {', '.join(sorted(needed - given))}")
        return self


class ScheduleUpdate(_Request):
    """Pause or resume a schedule (a resumed schedule does not fire the slots it missed)."""

    paused: Annotated[bool, Field(strict=True)]


class ScheduleRead(BaseModel):
    """A schedule of a community."""

    model_config = ConfigDict(from_attributes=True)

    id: int
    community_id: int
    kind: str = Field(description="day_ahead or rolling")
    spec: dict[str, Any] = Field(description="its settings, as created")
    paused: bool
    created_by: str
    created_at: datetime
    last_window_start: datetime | None = Field(description="the start of the last window it decided, UTC")


class ScheduleSlotRead(BaseModel):
    """One decision of a schedule: ``fire`` (on time), ``late`` (after a downtime, before the
    window began), ``skip`` (the window had begun) or ``failed`` (the window lacked data)."""

    model_config = ConfigDict(from_attributes=True)

    window_start: datetime = Field(description="UTC")
    window_end: datetime = Field(description="UTC")
    fire_at: datetime = Field(description="when it was due, UTC")
    action: str
    run_id: int | None = Field(description="the clearing it submitted")
    problem: dict[str, Any] | None = Field(description="why a failed slot was not cleared")
    decided_at: datetime
