"""A succeeded run's outcome (``service.bridge.ClearingOutcome``) as read by the API.

A large community's results document is megabytes of JSON (schedules and states of every agent
and interval).  Reads that list or stitch runs leave it unread (``service.store.repository``
defers the column); :func:`outcome_of` then parses the stored text straight into the model with
pydantic's JSON parser, which is about twice as fast as decoding it to Python objects first
and validating those.
"""

from __future__ import annotations

from sqlalchemy import inspect
from sqlalchemy.orm import Session

import service.store.repository as repo
from microclear_client.enums import JobStatus
from service.bridge import ClearingOutcome
from service.bulk import acyclic
from service.store.models import ClearingRun


def outcome_of(session: Session, run: ClearingRun) -> ClearingOutcome | None:
    """The run's ClearingOutcome (None: not succeeded, or no results stored)."""
    if run.status != JobStatus.SUCCEEDED:
        return None
    with acyclic():
        if "results" not in inspect(run).unloaded:  # already decoded (e.g. by the worker's session)
            return None if run.results is None else ClearingOutcome.model_validate(run.results)
        text = repo.run_results_text(session, run.id)
        return None if text is None else ClearingOutcome.model_validate_json(text)


__all__ = ["outcome_of"]
