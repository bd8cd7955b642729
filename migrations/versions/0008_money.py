"""Money: a grid connection with tariffs, imbalance prices, metered energy; stored JSON version 3

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-16 08:00:00

* ``community.grid``: the grid connection's constants (import / export price, limits; null: no
  connection) and ``tariff``: its uploaded series (one row per upload, with its belief time).
* ``community.imbalance_price``: how statements price a member's metered deviation from its trade
  (``{"shortfall": …, "surplus": …}``; null: the default).
* Metered net energy is a series in ``forecast`` (``quantity = 'metered_kwh'``): no new column.
* ``shaping_result.delta_max`` may be null: no cap is needed (the grid's unlimited import at
  π_t ≤ λ† bounds every price).
* Stored JSON becomes schema version 3 (``service.bridge``): a snapshot's inputs and a δ_max job's
  payload gain ``grid`` (null: cleared without one), a run's results gain ``grid`` and carry the
  physical trades e_i(t) = a_i(t) − h_i(t) (version 2 stored eq_e_3's, which spread the surplus
  Σ_i h_i − C over the agents: the payments λ·e are the same, because λ*_t > 0 only where the
  balance binds); δ_max results gain ``needed`` (true) and ``reason``.  Snapshot hashes are
  recomputed.  The downgrade converts back, and refuses while a community has a grid connection
  or anything was computed with one: version 0007 cannot represent it.  It deletes metered uploads
  (0007 knows PV and ambient ones only).

This file does not import the service: it converts with its own code, so later changes of the
models cannot change what it does.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from typing import Any

import sqlalchemy as sa
from alembic import op

revision: str = "0008"
down_revision: str | None = "0007"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def _table(name: str, **columns: type[sa.types.TypeEngine[Any]]) -> sa.TableClause:
    """A lightweight table of ``id`` and the named columns (as this migration sees them)."""
    return sa.table(name, sa.column("id", sa.Integer()), *(sa.column(c, t()) for c, t in columns.items()))


_community = _table("community", grid=sa.JSON, cap_delta_max=sa.Float, cap_method=sa.String)
_run = _table("clearing_run", snapshot=sa.JSON, snapshot_hash=sa.String, results=sa.JSON)
_job = _table("job", kind=sa.String, payload=sa.JSON)
_shaping = _table("shaping_result", result=sa.JSON, delta_max=sa.Float)


def _json(value: Any) -> Any:
    return json.loads(value) if isinstance(value, str) else value


def _sha256(value: Any) -> str:
    text = json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


# --- version 2 ⇄ 3 ---------------------------------------------------------------------


def _inputs_v3(inputs: dict[str, Any]) -> dict[str, Any]:
    return {**inputs, "grid": inputs.get("grid")}


def _results_v3(old: dict[str, Any]) -> dict[str, Any]:
    agents = [
        {**a, "trades": [s - h for s, h in zip(a["supply_kwh"], a["resource_use"], strict=True)]} for a in old["agents"]
    ]
    return {**old, "schema_version": 3, "agents": agents, "grid": old.get("grid")}


def _results_v2(new: dict[str, Any]) -> dict[str, Any]:
    """eq_e_3's trades a_i − h_i + (Σ_j h_j − C)/n, the shape version 2 stored."""
    n = len(new["agents"])
    spread = [(d - c) / n for d, c in zip(new["demand_kwh"], new["supply_kwh"], strict=True)] if n else []
    agents = [
        {**a, "trades": [s - h + x for s, h, x in zip(a["supply_kwh"], a["resource_use"], spread, strict=True)]}
        for a in new["agents"]
    ]
    out = {k: v for k, v in new.items() if k != "grid"}
    return {**out, "schema_version": 2, "agents": agents}


def _refuse_grids(bind: sa.Connection) -> None:
    """Stop the downgrade while anything has a grid connection (0007 cannot represent it)."""
    found: list[str] = []
    for cid, grid in bind.execute(sa.select(_community.c.id, _community.c.grid)).all():
        if _json(grid) is not None:  # a JSON column may hold SQL NULL or JSON null
            found.append(f"community {cid}")
    for run_id, snap in bind.execute(sa.select(_run.c.id, _run.c.snapshot)).all():
        if (_json(snap).get("inputs") or {}).get("grid") is not None:
            found.append(f"clearing run {run_id}")
    for jid, payload in bind.execute(sa.select(_job.c.id, _job.c.payload)).all():
        if ((_json(payload) or {}).get("inputs") or {}).get("grid") is not None:
            found.append(f"job {jid}")
    found += [
        f"shaping result {i}" for (i,) in bind.execute(sa.select(_shaping.c.id).where(_shaping.c.delta_max.is_(None)))
    ]
    if found:
        raise RuntimeError(
            "cannot downgrade below 0008: version 0007 has no grid connection, and these were set up or computed "
            f"with one: {', '.join(found[:20])}{' …' if len(found) > 20 else ''}"
        )


def _convert(bind: sa.Connection, *, up: bool) -> None:
    version = 3 if up else 2
    for run_id, snap, results in bind.execute(sa.select(_run.c.id, _run.c.snapshot, _run.c.results)).all():
        snap, results = _json(snap), _json(results)
        if up:
            new_snap = {**snap, "schema_version": 3, "inputs": _inputs_v3(snap["inputs"])}
            new_results = None if results is None else _results_v3(results)
        else:
            inputs = {k: v for k, v in snap["inputs"].items() if k != "grid"}
            new_snap = {**snap, "schema_version": 2, "inputs": inputs}
            new_results = None if results is None else _results_v2(results)
        bind.execute(
            _run.update()
            .where(_run.c.id == run_id)
            .values(
                snapshot=new_snap,
                snapshot_hash=_sha256(new_snap),
                results=sa.null() if new_results is None else new_results,
            )
        )
    for jid, payload in bind.execute(sa.select(_job.c.id, _job.c.payload)).all():
        payload = dict(_json(payload) or {})
        if "schema_version" in payload:
            payload["schema_version"] = version
        if isinstance(payload.get("inputs"), dict):
            inputs = payload["inputs"]
            payload["inputs"] = _inputs_v3(inputs) if up else {k: v for k, v in inputs.items() if k != "grid"}
        bind.execute(_job.update().where(_job.c.id == jid).values(payload=payload))
    for sid, result in bind.execute(sa.select(_shaping.c.id, _shaping.c.result)).all():
        result = dict(_json(result))
        if up:
            result = {**result, "schema_version": 3, "needed": True, "reason": result.get("reason")}
        else:
            result = {k: v for k, v in result.items() if k not in ("needed", "reason")} | {"schema_version": 2}
        bind.execute(_shaping.update().where(_shaping.c.id == sid).values(result=result))


def upgrade() -> None:
    with op.batch_alter_table("community", schema=None) as batch_op:
        batch_op.add_column(sa.Column("imbalance_price", sa.JSON(), nullable=True))
        batch_op.add_column(sa.Column("grid", sa.JSON(), nullable=True))
    with op.batch_alter_table("shaping_result", schema=None) as batch_op:
        batch_op.alter_column("delta_max", existing_type=sa.Float(), nullable=True)
    op.create_table(
        "tariff",
        sa.Column("id", sa.Integer(), nullable=False),
        sa.Column("community_id", sa.Integer(), nullable=False),
        sa.Column("version", sa.Integer(), nullable=False),
        sa.Column("quantity", sa.String(length=20), nullable=False),
        sa.Column("start_at", sa.DateTime(), nullable=False),
        sa.Column("end_at", sa.DateTime(), nullable=False),
        sa.Column("resolution_minutes", sa.Integer(), nullable=False),
        sa.Column("unit", sa.String(length=10), nullable=False),
        sa.Column("values", sa.JSON(), nullable=False),
        sa.Column("recorded_at", sa.DateTime(), nullable=False),
        sa.ForeignKeyConstraint(
            ["community_id"], ["community.id"], name=op.f("fk_tariff_community_id_community"), ondelete="CASCADE"
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_tariff")),
        sa.UniqueConstraint("community_id", "version", name=op.f("uq_tariff_community_id_version")),
    )
    op.create_index("ix_tariff_community_quantity_end", "tariff", ["community_id", "quantity", "end_at"], unique=False)
    _convert(op.get_bind(), up=True)


def downgrade() -> None:
    bind = op.get_bind()
    _refuse_grids(bind)
    _convert(bind, up=False)
    op.drop_index("ix_tariff_community_quantity_end", table_name="tariff")
    op.drop_table("tariff")
    op.execute("DELETE FROM forecast WHERE quantity = 'metered_kwh'")  # 0007 knows PV and ambient only
    with op.batch_alter_table("shaping_result", schema=None) as batch_op:
        batch_op.alter_column("delta_max", existing_type=sa.Float(), nullable=False)
    with op.batch_alter_table("community", schema=None) as batch_op:
        batch_op.drop_column("grid")
        batch_op.drop_column("imbalance_price")
