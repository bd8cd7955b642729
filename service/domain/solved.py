"""A succeeded run as the next window reads it: its prices λ*_t and each agent as solved, with its
schedule (u_i(t), x_i(t)) there.  Plain values (no session, no ORM), so the solve process that
cleared a run can build them from the documents it stores and hand them to the process that
freezes the next window (:class:`service.domain.inputs._FirmRuns`), which then need not decode
those documents again (megabytes of JSON for a large community).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime
from typing import Any

import numpy as np
from numpy.typing import NDArray

from service.recent import Recent

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Solved:
    """One agent of a stored run: its A, B and tracking offset c(t) as solved (``AgentInput``) and
    its schedule there (``AgentResult``'s inputs u(t) and states x(t)), read from the run's stored
    documents as they are (they were validated when the run was stored)."""

    A: list[list[float]]
    B: list[list[float]]
    offset: list[Any] | None
    #: u(t), one row per interval of the run's window (N × m)
    inputs: FloatArray
    #: x(t), one row per instant t = 0 … N ((N + 1) × n)
    states: FloatArray
    device: dict[str, Any] | None = None

    def session_state(self, arrival_at: str, soc_at_arrival_kwh: float) -> Solved | None:
        """An EV's state of charge in the session that arrived at ``arrival_at`` with
        ``soc_at_arrival_kwh`` as this run solved it (its component of the block state, carried by all
        the inputs), or None when the run did not have that session."""
        sessions = [] if self.device is None else self.device.get("sessions", [])
        j = next(
            (
                j
                for j, s in enumerate(sessions)
                if s["arrival_at"] == arrival_at and s["soc_at_arrival_kwh"] == soc_at_arrival_kwh
            ),
            None,
        )
        if j is None:
            return None
        return Solved([[1.0]], [self.B[j]], None, self.inputs, self.states[:, j : j + 1])


@dataclass(frozen=True)
class SolvedRun:
    """A succeeded run's prices λ*_t over its whole window and its agents as solved, by agent id."""

    prices: list[float]
    agents: dict[int, Solved]


#: a run without stored results (nothing to carry forward)
EMPTY = SolvedRun([], {})


def solved_run(
    prices: list[float], snapshot_agents: Sequence[Mapping[str, Any]], schedules: Sequence[tuple[Any, Any]]
) -> SolvedRun:
    """The run from its stored documents: the snapshot's ``inputs.agents`` as JSON values and each
    agent's schedule (u(t), x(t)) from the results (the same agents in the same order); each
    schedule as one array, so that the run is handed between processes and kept as a few objects
    per agent."""
    found: dict[int, Solved] = {}
    for a, (u, x) in zip(snapshot_agents, schedules, strict=True):
        tracking = a.get("tracking")
        offset = None if tracking is None else tracking["offset"]
        inputs, states = np.asarray(u, dtype=float), np.asarray(x, dtype=float)
        found[a["id"]] = Solved(a["A"], a["B"], offset, inputs, states, a.get("device"))
    return SolvedRun(prices, found)


#: how many succeeded runs a process keeps (the latest of a few large communities)
SOLVED_RUNS_KEPT = 4

#: (the database's URL, the run's id, when it finished): a succeeded run's documents never change,
#: and another database never meets an entry
RunKey = tuple[str, int, datetime | None]

#: the last few succeeded runs read or recorded in this process, shared by the windows frozen in it:
#: every window of a community after a run reads the same one
_kept: Recent[RunKey, SolvedRun] = Recent(SOLVED_RUNS_KEPT)


def recall(key: RunKey) -> SolvedRun | None:
    """The run kept under ``key``, or None."""
    return _kept.get(key)


def remember(key: RunKey, run: SolvedRun) -> None:
    """Keep ``run`` under ``key`` (the least recently used of more than :data:`SOLVED_RUNS_KEPT` is dropped)."""
    _kept.put(key, run)


__all__ = ["EMPTY", "SOLVED_RUNS_KEPT", "RunKey", "Solved", "SolvedRun", "recall", "remember", "solved_run"]
