"""clearing_run.agent_arrays: a run's agents' results as one columnar float64 blob

Revision ID: 0031
Revises: 0030
Create Date: 2026-12-25 14:00:00

A succeeded run's results document held every agent's schedule, states and trades as JSON
numbers (megabytes for a large community, written, read and parsed as text). They move to one
blob per run (``service.bridge.arrays``, float64 exactly), and the document's ``agents`` becomes
empty. The upgrade moves the stored runs' agents the same way, one run at a time; the downgrade
puts them back into the documents, as they were.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from typing import Any

import sqlalchemy as sa
from alembic import op

revision: str = "0031"
down_revision: str | None = "0030"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_run = sa.table(
    "clearing_run",
    sa.column("id", sa.Integer),
    sa.column("results", sa.JSON),
    sa.column("agent_arrays", sa.LargeBinary),
)


def _document(value: Any) -> dict[str, Any]:
    return json.loads(value) if isinstance(value, str) else value


class _Outcome:
    """An agent of a stored document as ``service.bridge.arrays.encode_agents`` reads it."""

    def __init__(self, a: dict[str, Any]) -> None:
        self.inputs, self.states, self.resource_use = a["inputs"], a["states"], a["resource_use"]
        self.trades, self.supply = a["trades"], a["supply_kwh"]
        self.utility, self.payoff = a["utility"], a["payoff"]
        self.bound_multipliers = a.get("bound_multipliers")


def upgrade() -> None:
    from service.bridge.arrays import encode_agents

    with op.batch_alter_table("clearing_run", schema=None) as batch_op:
        batch_op.add_column(sa.Column("agent_arrays", sa.LargeBinary(), nullable=True))
    bind = op.get_bind()
    ids = bind.execute(sa.select(_run.c.id).where(_run.c.results.is_not(None)).order_by(_run.c.id)).scalars().all()
    for run_id in ids:  # one document in memory at a time
        document = _document(bind.execute(sa.select(_run.c.results).where(_run.c.id == run_id)).scalar_one())
        agents = document.get("agents")
        if not agents or document.get("schema_version") != 3:
            continue  # nothing to move, or a document of an older schema, read as it is
        blob = encode_agents([_Outcome(a) for a in agents])
        document["agents"] = []
        bind.execute(_run.update().where(_run.c.id == run_id).values(results=document, agent_arrays=blob))


def downgrade() -> None:
    from service.bridge.arrays import decode_agents

    bind = op.get_bind()
    rows = bind.execute(sa.select(_run.c.id).where(_run.c.agent_arrays.is_not(None)).order_by(_run.c.id))
    for run_id in rows.scalars().all():
        results, blob = bind.execute(sa.select(_run.c.results, _run.c.agent_arrays).where(_run.c.id == run_id)).one()
        document = _document(results)
        document["agents"] = [a.result().model_dump(mode="json") for a in decode_agents(bytes(blob))]
        bind.execute(_run.update().where(_run.c.id == run_id).values(results=document))
    with op.batch_alter_table("clearing_run", schema=None) as batch_op:
        batch_op.drop_column("agent_arrays")
