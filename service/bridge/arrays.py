"""A succeeded run's agents' results as one compact columnar blob, and back.

The results document (``ClearingOutcome``) keeps the run's prices, residuals and report; each
agent's :class:`AgentResult` (u_i(t), x_i(t), h_i(u_i(t)), e_i(t), a_i(t), f_i, payoff and a
device's bound multipliers) is stored beside it as float64 arrays, exactly (no decimal text):

    MAGIC, a little-endian uint32 n, n bytes of JSON header, zero padding to 8 bytes, then the data:
    little-endian float64.

The header groups the agents whose fields have the same shapes: ``{"version": 1, "agents": n,
"groups": [{"members": [i, …], "fields": [[name, shape], …]}, …]}``; for each group in order and
each of its fields in order the data holds one C-ordered array of shape ``(len(members), *shape)``
(a column of the group).  A bound multiplier's field is named ``bound_multipliers.<key>``.
"""

from __future__ import annotations

import json
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

import solver
from microclear_client.models.results import AgentResult

#: the blob's first bytes (format version 1)
MAGIC = b"microclear-agents\x00v1"
_BOUND = "bound_multipliers."
#: the fields every agent has, in AgentResult's order, as (stored name, solver attribute)
_FIELDS = (
    ("inputs", "inputs"),
    ("states", "states"),
    ("resource_use", "resource_use"),
    ("trades", "trades"),
    ("supply_kwh", "supply"),
    ("utility", "utility"),
    ("payoff", "payoff"),
)


class ArraysError(ValueError):
    """A blob that is not an agents' arrays blob of a known version."""


@dataclass(frozen=True)
class AgentArrays:
    """One agent's results as float64 arrays (views into the blob's data, read-only)."""

    fields: dict[str, np.ndarray]

    def result(self) -> AgentResult:
        """The agent's :class:`AgentResult`, its arrays as lists, built without a second validation
        (the values were validated when the run was stored)."""
        f = self.fields
        bounds = {k[len(_BOUND) :]: v.tolist() for k, v in f.items() if k.startswith(_BOUND)}
        return AgentResult.model_construct(
            inputs=f["inputs"].tolist(),
            states=f["states"].tolist(),
            resource_use=f["resource_use"].tolist(),
            trades=f["trades"].tolist(),
            supply_kwh=f["supply_kwh"].tolist(),
            utility=float(f["utility"]),
            payoff=float(f["payoff"]),
            bound_multipliers=bounds or None,
        )


def _agent_fields(a: solver.AgentOutcome) -> list[tuple[str, np.ndarray]]:
    out = [(name, np.asarray(getattr(a, attr), dtype="<f8")) for name, attr in _FIELDS]
    if a.bound_multipliers is not None:
        out += [(_BOUND + k, np.asarray(v, dtype="<f8")) for k, v in a.bound_multipliers.items()]
    return out


def encode_agents(agents: Sequence[solver.AgentOutcome]) -> bytes:
    """The agents' results (:class:`solver.AgentOutcome`, in the run's order) as one blob."""
    fields = [_agent_fields(a) for a in agents]
    groups: dict[tuple[tuple[str, tuple[int, ...]], ...], list[int]] = {}
    for i, f in enumerate(fields):
        groups.setdefault(tuple((name, v.shape) for name, v in f), []).append(i)
    header = {
        "version": 1,
        "agents": len(agents),
        "groups": [
            {"members": members, "fields": [[name, list(shape)] for name, shape in layout]}
            for layout, members in groups.items()
        ],
    }
    head = json.dumps(header, separators=(",", ":")).encode()
    parts = [MAGIC, struct.pack("<I", len(head)), head]
    parts.append(b"\x00" * (-sum(map(len, parts)) % 8))
    for layout, members in groups.items():
        for k in range(len(layout)):
            parts.append(np.stack([fields[i][k][1] for i in members]).tobytes())
    return b"".join(parts)


def decode_agents(blob: bytes) -> list[AgentArrays]:
    """The agents of :func:`encode_agents`'s blob, in the run's order; ArraysError if it is not one."""
    if not blob.startswith(MAGIC):
        raise ArraysError("not an agents' arrays blob (version 1)")
    try:
        at = len(MAGIC)
        (size,) = struct.unpack_from("<I", blob, at)
        at += 4
        header: dict[str, Any] = json.loads(blob[at : at + size])
        at += size
        at += -at % 8
        layout = [
            (group["members"], [(name, tuple(shape)) for name, shape in group["fields"]]) for group in header["groups"]
        ]
        needed = sum(len(m) * int(np.prod(shape, dtype=np.int64)) for m, fields in layout for _, shape in fields)
        found: list[dict[str, np.ndarray] | None] = [None] * int(header["agents"])
    except (struct.error, ValueError, KeyError, TypeError) as exc:
        raise ArraysError(f"an agents' arrays blob with an unreadable header: {exc}") from None
    if len(blob) - at != 8 * needed:
        raise ArraysError(f"an agents' arrays blob of {len(blob) - at} data bytes where its header needs {8 * needed}")
    data = np.frombuffer(blob, dtype="<f8", offset=at)
    used = 0
    for members, fields in layout:
        columns = []
        for name, shape in fields:
            count = len(members) * int(np.prod(shape, dtype=np.int64))
            columns.append((name, data[used : used + count].reshape(len(members), *shape)))
            used += count
        for j, i in enumerate(members):
            found[i] = {name: column[j] for name, column in columns}
    if any(f is None for f in found):
        raise ArraysError("an agents' arrays blob whose groups do not cover its agents")
    return [AgentArrays(f) for f in found if f is not None]


__all__ = ["MAGIC", "AgentArrays", "ArraysError", "decode_agents", "encode_agents"]
