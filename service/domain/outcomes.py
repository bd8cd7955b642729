"""A succeeded run's outcome (``service.bridge.ClearingOutcome``) as read by the API.

A large community's results are megabytes (schedules and states of every agent and interval):
the agents' arrays are stored as one blob beside a small document (:mod:`service.bridge.arrays`;
runs stored before 0031 have them in the document).  Reads that list or stitch runs leave both
unread (``service.store.repository`` defers the columns); :func:`outcome_of` then parses the
stored text straight into the model with pydantic's JSON parser and adds the agents.
"""

from __future__ import annotations

from sqlalchemy import inspect
from sqlalchemy.orm import Session

import service.store.repository as repo
from microclear_client.enums import JobStatus
from service.bridge import ClearingOutcome
from service.bridge.arrays import decode_agents
from service.bulk import acyclic
from service.store.models import ClearingRun


def outcome_of(session: Session, run: ClearingRun) -> ClearingOutcome | None:
    """The run's ClearingOutcome (None: not succeeded, or no results stored), its agents read
    from the run's arrays where it has them (:mod:`service.bridge.arrays`)."""
    if run.status != JobStatus.SUCCEEDED:
        return None
    with acyclic():
        if "results" not in inspect(run).unloaded:  # already decoded (e.g. by the worker's session)
            if run.results is None:
                return None
            return with_agents(ClearingOutcome.model_validate(run.results), run.agent_arrays)
        text, blob = repo.run_results_text(session, run.id)
        return None if text is None else with_agents(ClearingOutcome.model_validate_json(text), blob)


def with_agents(outcome: ClearingOutcome, blob: bytes | None) -> ClearingOutcome:
    """``outcome`` with its agents from ``blob`` (None: the document has them)."""
    if blob is None:
        return outcome
    return outcome.model_copy(update={"agents": [a.result() for a in decode_agents(bytes(blob))]})


__all__ = ["outcome_of", "with_agents"]
