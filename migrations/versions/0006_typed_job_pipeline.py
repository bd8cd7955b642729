"""Typed job pipeline: one snapshot schema (version 2), names that cannot be confused

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-15 07:30:00

* ``community.price_cap`` (λ†) is renamed ``price_threshold``.
* ``clearing_run.cap_applied``, ``capped_agents`` and ``within_cap`` were written and never
  read (the snapshot and the results hold them): dropped.
* Stored JSON is rewritten to schema version 2 (``service.bridge``): every clearing run's
  snapshot — a queued or failed run's ``{"inputs": …}`` and a succeeded run's full version 1
  snapshot alike — becomes one ``Snapshot`` (its ``snapshot_hash`` recomputed); run results,
  δ_max results, job payloads and progress documents get the new names (``price_threshold``,
  ``within_threshold``, ``q_norm_submitted`` / ``q_norm_solved`` / ``capped_by_shaping``).
  A queued run of version 1 had no cap yet: it gets the community's cap as it is now.
* Shaping-cap fingerprints are computed differently from now on, so an existing cap reads
  ``stale`` and is recomputed once, before the next clearing.

This file does not import the service: it converts with its own code, so later changes of
the models cannot change what it does.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from typing import Any

import numpy as np
import sqlalchemy as sa
from alembic import op

revision: str = "0006"
down_revision: str | None = "0005"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def _table(name: str, **columns: type[sa.types.TypeEngine[Any]]) -> sa.TableClause:
    """A lightweight table of ``id`` and the named columns (as this migration sees them)."""
    return sa.table(name, sa.column("id", sa.Integer()), *(sa.column(c, t()) for c, t in columns.items()))


_community = _table("community", cap_delta_max=sa.Float, cap_method=sa.String, cap_fingerprint=sa.String)
_run = _table("clearing_run", community_id=sa.Integer, snapshot=sa.JSON, snapshot_hash=sa.String, results=sa.JSON)
_job = _table("job", kind=sa.String, payload=sa.JSON, progress=sa.JSON)
_shaping = _table("shaping_result", result=sa.JSON)


def _json(value: Any) -> Any:
    return json.loads(value) if isinstance(value, str) else value


def _sha256(value: Any) -> str:
    text = json.dumps(value, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode("utf-8")).hexdigest()


def _norm(q: float | None, Q: Any) -> float:
    return float(q) if q is not None else float(np.linalg.norm(np.asarray(Q, dtype=float), 2))


# --- version 1 → 2 ---------------------------------------------------------------------


def _inputs_v2(inputs: dict[str, Any]) -> dict[str, Any]:
    c = dict(inputs["community"])
    c["price_threshold"] = c.pop("price_cap")
    agents = []
    for a in inputs["agents"]:
        tracking = {"x_ref": a["x_ref"], "offset": a["offset"]} if "x_ref" in a else None
        agents.append(
            {
                **{k: a[k] for k in ("id", "name", "A", "B", "H", "R", "x0", "q", "Q", "forecast")},
                "building": a.get("building"),
                "tracking": tracking,
            }
        )
    return {"community": c, "agents": agents}


def _preference(a: dict[str, Any], cap: dict[str, Any] | None) -> dict[str, Any]:
    submitted = _norm(a["q"], a["Q"])
    q, Q, capped = a["q"], a["Q"], False
    if cap is not None and submitted > cap["delta_max"] * (1 + 1e-12):
        capped = True
        if q is not None:
            q = cap["delta_max"]
        else:
            Q = (np.asarray(Q, dtype=float) * (cap["delta_max"] / submitted)).tolist()
    return {
        "agent_id": a["id"],
        "name": a["name"],
        "q_norm_submitted": submitted,
        "q_norm_solved": _norm(q, Q),
        "capped_by_shaping": capped,
        "q": q,
        "Q": Q if q is None else None,
    }


def _snapshot_v2(old: dict[str, Any], community_cap: dict[str, Any] | None) -> dict[str, Any]:
    if old.get("schema_version") == 2:
        return old
    if "inputs" in old:  # submitted, never solved: the cap in force now
        inputs, cap, engine, packages = old["inputs"], community_cap, "newton", {}
        preferences = [_preference(a, cap) for a in inputs["agents"]]
    else:
        inputs, cap = old, old.get("cap")
        engine = (old.get("solver") or {}).get("engine") or "newton"
        packages = old.get("packages") or {}
        preferences = [
            {
                "agent_id": a["id"],
                "name": a["name"],
                "q_norm_submitted": a["q_submitted"],
                "q_norm_solved": a["q_norm_used"],
                "capped_by_shaping": a["capped"],
                "q": a["q_used"],
                "Q": a["Q_used"],
            }
            for a in old["agents"]
        ]
    if cap is not None:
        cap = {k: cap[k] for k in ("delta_max", "method", "fingerprint")} | {
            "recomputed": bool(cap.get("recomputed", False))
        }
    return {
        "schema_version": 2,
        "inputs": _inputs_v2(inputs),
        "shaping_cap": cap,
        "preferences": preferences,
        "engine": engine,
        "packages": packages,
    }


def _certificate(doc: dict[str, Any]) -> dict[str, Any]:
    """The certificate verdict of a run's results (added after 0006, optional), kept both ways."""
    return {"certificate": doc["certificate"]} if "certificate" in doc else {}


def _results_v2(old: dict[str, Any], names: list[str]) -> dict[str, Any]:
    if old.get("schema_version") == 2:
        return old
    agents = [
        {
            "inputs": r["u"],
            "states": r["x"],
            "resource_use": r["h"],
            "trades": r["e"],
            "supply_kwh": r["supply"],
            "utility": r["utility"],
            "payoff": r["payoff"],
        }
        for r in (old["agents"][n] for n in names)
    ]
    return {
        "schema_version": 2,
        "prices": old["prices"],
        "max_price": old["max_price"],
        "argmax_t": old["argmax_t"],
        "price_threshold": old.get("price_cap"),
        "within_threshold": old.get("within_cap"),
        "demand_kwh": old["demand"],
        "supply_kwh": old["supply"],
        "binding": old["binding"],
        "welfare": old["welfare"],
        "agents": agents,
        "equilibrium": old["equilibrium"],
        "kkt": old["kkt"],
        "solver": old["solver"],
        **_certificate(old),
    }


def _shaping_v2(old: dict[str, Any]) -> dict[str, Any]:
    if old.get("schema_version") == 2:
        return old
    out = {k: v for k, v in old.items() if k not in ("price_cap", "options")}
    out["price_threshold"] = old.get("price_cap")
    out["options"] = old.get("options") or None
    out["schema_version"] = 2
    return out


def _renamed(doc: dict[str, Any] | None, old: str, new: str) -> dict[str, Any] | None:
    if not isinstance(doc, dict) or old not in doc:
        return doc
    return {(new if k == old else k): v for k, v in doc.items()}


# --- version 2 → 1 (downgrade) ---------------------------------------------------------


def _snapshot_v1(new: dict[str, Any]) -> dict[str, Any]:
    if new.get("schema_version") != 2:
        return new
    c = dict(new["inputs"]["community"])
    c["price_cap"] = c.pop("price_threshold")
    agents = []
    for a, p in zip(new["inputs"]["agents"], new["preferences"], strict=True):
        row = {k: a[k] for k in ("id", "name", "A", "B", "H", "R", "x0", "q", "Q", "forecast")}
        if a.get("tracking"):
            row.update(building=a.get("building"), **a["tracking"])
        row.update(
            q_submitted=p["q_norm_submitted"],
            q_used=p["q"],
            Q_used=p["Q"],
            q_norm_used=p["q_norm_solved"],
            capped=p["capped_by_shaping"],
        )
        agents.append(row)
    return {
        "schema": 1,
        "community": c,
        "fingerprint": "",
        "agents": agents,
        "cap": new["shaping_cap"],
        "solver": {"function": "solver.clear", "engine": new["engine"]},
        "packages": new["packages"],
    }


def _results_v1(new: dict[str, Any], names: list[str]) -> dict[str, Any]:
    if new.get("schema_version") != 2:
        return new
    return {
        "prices": new["prices"],
        "max_price": new["max_price"],
        "argmax_t": new["argmax_t"],
        "price_cap": new["price_threshold"],
        "within_cap": new["within_threshold"],
        "demand": new["demand_kwh"],
        "supply": new["supply_kwh"],
        "binding": new["binding"],
        "welfare": new["welfare"],
        "agents": {
            n: {
                "u": r["inputs"],
                "x": r["states"],
                "e": r["trades"],
                "h": r["resource_use"],
                "supply": r["supply_kwh"],
                "utility": r["utility"],
                "payoff": r["payoff"],
            }
            for n, r in zip(names, new["agents"], strict=True)
        },
        "equilibrium": new["equilibrium"],
        "kkt": new["kkt"],
        "solver": new["solver"],
        **_certificate(new),
    }


# --- the steps -------------------------------------------------------------------------


def _caps(bind: sa.Connection) -> dict[int, dict[str, Any] | None]:
    out: dict[int, dict[str, Any] | None] = {}
    for cid, delta, method, fp in bind.execute(
        sa.select(_community.c.id, _community.c.cap_delta_max, _community.c.cap_method, _community.c.cap_fingerprint)
    ):
        ok = delta is not None and method is not None and fp is not None
        out[cid] = {"delta_max": delta, "method": method, "fingerprint": fp, "recomputed": False} if ok else None
    return out


def _convert_data(*, up: bool) -> None:
    bind = op.get_bind()
    caps = _caps(bind) if up else {}
    for run_id, cid, snap, results in bind.execute(
        sa.select(_run.c.id, _run.c.community_id, _run.c.snapshot, _run.c.results)
    ).all():
        snap, results = _json(snap), _json(results)
        new_snap = _snapshot_v2(snap, caps.get(cid)) if up else _snapshot_v1(snap)
        names = [p["name"] for p in (new_snap if up else snap).get("preferences", [])]
        new_results = None
        if results is not None:
            new_results = _results_v2(results, names) if up else _results_v1(results, names)
        bind.execute(
            _run.update()
            .where(_run.c.id == run_id)
            .values(
                snapshot=new_snap,
                snapshot_hash=_sha256(new_snap),
                results=sa.null() if new_results is None else new_results,
            )
        )
    for sid, result in bind.execute(sa.select(_shaping.c.id, _shaping.c.result)).all():
        result = _json(result)
        if up:
            new = _shaping_v2(result)
        else:
            new = {k: v for k, v in result.items() if k not in ("schema_version", "price_threshold")}
            new["price_cap"] = result.get("price_threshold")
            new["options"] = result.get("options") or {}
        bind.execute(_shaping.update().where(_shaping.c.id == sid).values(result=new))
    for jid, kind, payload, progress in bind.execute(
        sa.select(_job.c.id, _job.c.kind, _job.c.payload, _job.c.progress)
    ).all():
        payload, progress = _json(payload) or {}, _json(progress)
        if up:
            if kind == "delta_max" and "inputs" in payload and payload.get("schema_version") != 2:
                payload = {**payload, "inputs": _inputs_v2(payload["inputs"])}
            payload = {**payload, "schema_version": 2}
            progress = _renamed(progress, "price_cap", "price_threshold")
        else:
            payload = {k: v for k, v in payload.items() if k != "schema_version"}
            if kind == "delta_max" and "inputs" in payload:
                inputs = payload["inputs"]
                c = dict(inputs["community"])
                c["price_cap"] = c.pop("price_threshold")
                agents = []
                for a in inputs["agents"]:
                    row = {k: v for k, v in a.items() if k not in ("tracking", "building")}
                    if a.get("tracking"):
                        row.update(building=a.get("building"), **a["tracking"])
                    agents.append(row)
                payload["inputs"] = {"community": c, "agents": agents, "fingerprint": ""}
            progress = _renamed(progress, "price_threshold", "price_cap")
        bind.execute(
            _job.update()
            .where(_job.c.id == jid)
            .values(payload=payload, progress=sa.null() if progress is None else progress)
        )


def upgrade() -> None:
    with op.batch_alter_table("community", schema=None) as batch_op:
        batch_op.alter_column("price_cap", new_column_name="price_threshold")
    with op.batch_alter_table("clearing_run", schema=None) as batch_op:
        batch_op.drop_column("cap_applied")
        batch_op.drop_column("capped_agents")
        batch_op.drop_column("within_cap")
    _convert_data(up=True)


def downgrade() -> None:
    _convert_data(up=False)
    with op.batch_alter_table("clearing_run", schema=None) as batch_op:
        batch_op.add_column(sa.Column("within_cap", sa.Boolean(), nullable=True))
        batch_op.add_column(sa.Column("capped_agents", sa.JSON(), nullable=True))
        batch_op.add_column(sa.Column("cap_applied", sa.Float(), nullable=True))
    with op.batch_alter_table("community", schema=None) as batch_op:
        batch_op.alter_column("price_threshold", new_column_name="price_cap")
