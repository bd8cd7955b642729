"""Every query of the service but the job queue's (:mod:`service.store.queue`).

Functions take a Session, flush when they write, never commit.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from datetime import datetime, timedelta
from typing import Any, Literal

from sqlalchemy import Text, and_, cast, delete, func, or_, select, text, update
from sqlalchemy.orm import Session, defer
from sqlalchemy.orm.attributes import set_committed_value

from microclear_client.enums import JobStatus
from service.store.db import EncodedJSON
from service.store.models import (
    UNSUMMARISED,
    Agent,
    AgentChange,
    AgentState,
    Alert,
    AlertDelivery,
    ClearingRun,
    Community,
    CommunityChange,
    EvSession,
    Forecast,
    IdempotencyKey,
    Job,
    NotificationDelivery,
    Schedule,
    SettledDay,
    ShapingRecord,
    Tariff,
    VenAccessToken,
    VenClient,
    VenReport,
    VenSubscription,
    Webhook,
    utcnow,
)

# --- communities -----------------------------------------------------------------------


def add_community(session: Session, community: Community) -> Community:
    session.add(community)
    session.flush()
    return community


def get_community(session: Session, community_id: int) -> Community | None:
    return session.get(Community, community_id)


def list_communities(session: Session, *, limit: int | None = None, after: int | None = None) -> Sequence[Community]:
    stmt = select(Community).order_by(Community.id)
    if after is not None:
        stmt = stmt.where(Community.id > after)
    return session.scalars(stmt.limit(limit)).all()


def community_by_enrollment_hash(session: Session, key_hash: str) -> Community | None:
    return session.scalars(select(Community).where(Community.enrollment_key_hash == key_hash)).first()


def community_by_name(session: Session, name: str) -> Community | None:
    return session.scalars(select(Community).where(Community.name == name).order_by(Community.id)).first()


def set_cap(
    session: Session,
    community: Community,
    *,
    delta_max: float | None,
    method: str,
    fingerprint: str,
    inputs_version: int | None,
    window_start: datetime,
    window_intervals: int,
    unreachable: str = "refuse",
) -> None:
    """The community's shaping cap (``delta_max`` None: computed, and not needed), computed from
    the inputs of ``window_*`` frozen at ``inputs_version`` (None: as of an earlier time)."""
    community.cap_delta_max = delta_max
    community.cap_method = method
    community.cap_fingerprint = fingerprint
    community.cap_updated_at = utcnow()
    community.cap_inputs_version = inputs_version
    community.cap_window_start = window_start
    community.cap_window_intervals = window_intervals
    community.cap_unreachable = unreachable
    session.flush()


def touch_inputs(session: Session, community_id: int) -> None:
    """Count a write that can change what δ_max depends on (one UPDATE: no lost count between
    concurrent writers on PostgreSQL; the session's copy of the row is updated too)."""
    session.execute(
        update(Community)
        .where(Community.id == community_id)
        .values(inputs_version=Community.inputs_version + 1)
        .execution_options(synchronize_session="evaluate")
    )


# --- agents ----------------------------------------------------------------------------


def add_agent(session: Session, agent: Agent) -> Agent:
    session.add(agent)
    session.flush()
    touch_inputs(session, agent.community_id)
    return agent


def get_agent(session: Session, community_id: int, agent_id: int) -> Agent | None:
    agent = session.get(Agent, agent_id)
    return agent if agent is not None and agent.community_id == community_id else None


def agent_by_token_hash(session: Session, token_hash: str) -> Agent | None:
    return session.scalars(select(Agent).where(Agent.token_hash == token_hash)).first()


def community_name_taken(session: Session, name: str, *, exclude_id: int | None = None) -> bool:
    stmt = select(Community.id).where(Community.name == name)
    if exclude_id is not None:
        stmt = stmt.where(Community.id != exclude_id)
    return session.scalars(stmt).first() is not None


def agent_name_taken(session: Session, community_id: int, name: str, *, exclude_id: int | None = None) -> bool:
    stmt = select(Agent.id).where(Agent.community_id == community_id, Agent.name == name)
    if exclude_id is not None:
        stmt = stmt.where(Agent.id != exclude_id)
    return session.scalars(stmt).first() is not None


def households(session: Session, community_id: int) -> dict[int, str]:
    """The household label of each of the community's agents that has one, by agent id."""
    stmt = select(Agent.id, Agent.household).where(Agent.community_id == community_id, Agent.household.is_not(None))
    return {aid: label for aid, label in session.execute(stmt) if label is not None}


def list_agents(session: Session, community_id: int) -> Sequence[Agent]:
    return session.scalars(select(Agent).where(Agent.community_id == community_id).order_by(Agent.id)).all()


def count_agents(session: Session, community_id: int) -> int:
    return int(session.scalar(select(func.count(Agent.id)).where(Agent.community_id == community_id)) or 0)


def delete_agent(session: Session, agent: Agent) -> None:
    community_id = agent.community_id
    session.delete(agent)
    session.flush()
    touch_inputs(session, community_id)


def flush(session: Session) -> None:
    session.flush()


# --- forecasts -------------------------------------------------------------------------


def series_usage(session: Session, agent_id: int) -> tuple[int, int]:
    """(uploads, bytes of their stored values' JSON text) the agent has stored, counted under the
    same row lock on the agent that :func:`add_forecast` takes (PostgreSQL; SQLite writers are
    serialised already), so concurrent uploads cannot both pass a quota."""
    session.execute(select(Agent.id).where(Agent.id == agent_id).with_for_update())
    count, size = session.execute(
        select(func.count(Forecast.id), func.coalesce(func.sum(func.length(cast(Forecast.supply_kwh, Text))), 0)).where(
            Forecast.agent_id == agent_id
        )
    ).one()
    return int(count), int(size)


def _next_version(session: Session, owner: Any, owner_id: int, version: Any, owned_by: Any) -> int:
    """The next version number of an owner's uploads, allocated under a row lock on the owner
    (``owner == owner_id``) on PostgreSQL; SQLite writers are serialised already."""
    session.execute(select(owner).where(owner == owner_id).with_for_update())
    return int(session.scalar(select(func.max(version)).where(owned_by == owner_id)) or 0) + 1


def add_forecast(
    session: Session,
    agent_id: int,
    values: list[float],
    *,
    start_at: datetime,
    resolution_minutes: int,
    quantity: str = "pv_excess_kwh",
    unit: str = "kWh",
    conversion: dict[str, Any] | None = None,
) -> Forecast:
    """A new upload of the agent (the next version number, allocated under a row lock on the
    agent on PostgreSQL; SQLite writers are serialised already); ``conversion``: how an upload at
    another resolution was put on the grid."""
    forecast = Forecast(
        agent_id=agent_id,
        version=_next_version(session, Agent.id, agent_id, Forecast.version, Forecast.agent_id),
        quantity=quantity,
        start_at=start_at,
        end_at=start_at + timedelta(minutes=resolution_minutes * len(values)),
        resolution_minutes=resolution_minutes,
        unit=unit,
        supply_kwh=values,
        recorded_at=utcnow(),
        conversion=conversion,
    )
    session.add(forecast)
    session.flush()
    if quantity != "metered_kwh":  # metered energy settles statements; δ_max never reads it
        community_id = session.scalar(select(Agent.community_id).where(Agent.id == agent_id))
        if community_id is not None:
            touch_inputs(session, community_id)
    return forecast


def latest_forecast(session: Session, agent_id: int, quantity: str = "pv_excess_kwh") -> Forecast | None:
    return session.scalars(
        select(Forecast)
        .where(Forecast.agent_id == agent_id, Forecast.quantity == quantity)
        .order_by(Forecast.version.desc())
        .limit(1)
    ).first()


def latest_forecasts(session: Session, community_id: int, quantity: str = "pv_excess_kwh") -> dict[int, Forecast]:
    """agent id → its latest upload of ``quantity``, for the agents of a community that have one."""
    newest = (
        select(Forecast.agent_id, func.max(Forecast.version).label("version"))
        .join(Agent, Agent.id == Forecast.agent_id)
        .where(Agent.community_id == community_id, Forecast.quantity == quantity)
        .group_by(Forecast.agent_id)
        .subquery()
    )
    rows = session.scalars(
        select(Forecast).join(newest, (Forecast.agent_id == newest.c.agent_id) & (Forecast.version == newest.c.version))
    ).all()
    return {f.agent_id: f for f in rows}


def list_forecasts(session: Session, agent_id: int, quantity: str = "pv_excess_kwh") -> Sequence[Forecast]:
    return session.scalars(
        select(Forecast).where(Forecast.agent_id == agent_id, Forecast.quantity == quantity).order_by(Forecast.version)
    ).all()


def database_of(session: Session) -> str:
    """The URL of the database ``session`` is bound to: what a process-wide cache of its rows keys on,
    so that another database (a test's, say) never meets an entry of the first."""
    return str(session.get_bind().engine.url)


class _UploadValues:
    """The decoded values of uploads, least recently used dropped past ``limit`` values in all.
    An upload row is never changed (a new upload is a new row, and ids are never reused), so its
    values read once serve every later window of its process: decoding them was most of what
    freezing a large community's window held the interpreter for.  An entry is keyed by the
    database and by the row's id, agent, version and recording time, so that another database
    (a test's, say) never meets an entry of the first."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self._values: OrderedDict[tuple[Any, ...], list[Any]] = OrderedDict()
        self._size = 0
        self._lock = threading.Lock()

    def fill(self, session: Session, rows: Sequence[Forecast]) -> list[Forecast]:
        """Set each row's values (loaded deferred) from the cache, reading only the missing ones; the
        rows with values (one deleted meanwhile has none)."""
        where = database_of(session)
        keys = {f.id: (where, f.id, f.agent_id, f.version, f.recorded_at) for f in rows}
        known: dict[int, list[Any]] = {}
        with self._lock:
            for i, key in keys.items():
                if key in self._values:
                    known[i] = self._values[key]
                    self._values.move_to_end(key)
        missing = [i for i in keys if i not in known]
        for chunk in range(0, len(missing), 500):
            ids = missing[chunk : chunk + 500]
            found = session.execute(select(Forecast.id, Forecast.supply_kwh).where(Forecast.id.in_(ids)))
            known.update((i, values) for i, values in found)
        with self._lock:
            for i in missing:
                if i in known and keys[i] not in self._values:
                    self._values[keys[i]] = known[i]
                    self._size += len(known[i])
            while self._size > self.limit and self._values:
                _, dropped = self._values.popitem(last=False)
                self._size -= len(dropped)
        kept = [f for f in rows if f.id in known]
        for f in kept:
            set_committed_value(f, "supply_kwh", known[f.id])
        return kept


#: at most this many values of uploads are kept decoded in a process (~ 50 MB)
UPLOAD_VALUES_CACHED = 2_000_000
_upload_values = _UploadValues(UPLOAD_VALUES_CACHED)


def uploads_overlapping(
    session: Session, community_id: int, quantity: str, *, start: datetime, end: datetime, as_of: datetime
) -> dict[int, list[Forecast]]:
    """agent id → the uploads of ``quantity`` that overlap [start, end) and were recorded by ``as_of``
    (their values shared, read-only, with every other caller in the process)."""
    rows = session.scalars(
        select(Forecast)
        .options(defer(Forecast.supply_kwh))
        .join(Agent, Agent.id == Forecast.agent_id)
        .where(
            Agent.community_id == community_id,
            Forecast.quantity == quantity,
            Forecast.start_at < end,
            Forecast.end_at > start,
            Forecast.recorded_at <= as_of,
        )
        .order_by(Forecast.agent_id, Forecast.version)
    ).all()
    out: dict[int, list[Forecast]] = {}
    for f in _upload_values.fill(session, rows):
        out.setdefault(f.agent_id, []).append(f)
    return out


# --- the grid connection's tariff series ---------------------------------------------------


def add_tariff(
    session: Session,
    community_id: int,
    quantity: str,
    values: list[float],
    *,
    start_at: datetime,
    resolution_minutes: int,
    unit: str,
) -> Tariff:
    """A new upload of the community's grid connection (the next version, under a row lock on the
    community on PostgreSQL; SQLite writers are serialised already)."""
    tariff = Tariff(
        community_id=community_id,
        version=_next_version(session, Community.id, community_id, Tariff.version, Tariff.community_id),
        quantity=quantity,
        start_at=start_at,
        end_at=start_at + timedelta(minutes=resolution_minutes * len(values)),
        resolution_minutes=resolution_minutes,
        unit=unit,
        values=values,
        recorded_at=utcnow(),
    )
    session.add(tariff)
    session.flush()
    touch_inputs(session, community_id)
    return tariff


def list_tariffs(session: Session, community_id: int, quantity: str) -> Sequence[Tariff]:
    return session.scalars(
        select(Tariff).where(Tariff.community_id == community_id, Tariff.quantity == quantity).order_by(Tariff.version)
    ).all()


def tariffs_overlapping(
    session: Session, community_id: int, *, start: datetime, end: datetime, as_of: datetime
) -> dict[str, list[Tariff]]:
    """quantity → the community's tariff uploads that overlap [start, end), recorded by ``as_of``."""
    rows = session.scalars(
        select(Tariff)
        .where(
            Tariff.community_id == community_id,
            Tariff.start_at < end,
            Tariff.end_at > start,
            Tariff.recorded_at <= as_of,
        )
        .order_by(Tariff.version)
    ).all()
    out: dict[str, list[Tariff]] = {}
    for t in rows:
        out.setdefault(t.quantity, []).append(t)
    return out


# --- measured states -------------------------------------------------------------------


def add_state(session: Session, agent_id: int, *, at: datetime, x: list[float]) -> AgentState:
    state = AgentState(agent_id=agent_id, at=at, x=x, recorded_at=utcnow())
    session.add(state)
    session.flush()
    community_id = session.scalar(select(Agent.community_id).where(Agent.id == agent_id))
    if community_id is not None:
        touch_inputs(session, community_id)
    return state


def latest_state(session: Session, agent_id: int, *, at: datetime, as_of: datetime) -> AgentState | None:
    """The agent's latest measurement at or before ``at``, recorded by ``as_of``."""
    return session.scalars(
        select(AgentState)
        .where(AgentState.agent_id == agent_id, AgentState.at <= at, AgentState.recorded_at <= as_of)
        .order_by(AgentState.at.desc(), AgentState.id.desc())
        .limit(1)
    ).first()


def latest_states(
    session: Session, agent_ids: Sequence[int], *, at: datetime, as_of: datetime
) -> dict[int, AgentState]:
    """:func:`latest_state` of each of ``agent_ids`` in one query, by agent id (absent: none)."""
    if not agent_ids:
        return {}
    order = (AgentState.at.desc(), AgentState.id.desc())
    ranked = (
        select(AgentState.id, func.row_number().over(partition_by=AgentState.agent_id, order_by=order).label("rank"))
        .where(AgentState.agent_id.in_(agent_ids), AgentState.at <= at, AgentState.recorded_at <= as_of)
        .subquery()
    )
    rows = session.scalars(select(AgentState).join(ranked, AgentState.id == ranked.c.id).where(ranked.c.rank == 1))
    return {row.agent_id: row for row in rows}


# --- EV sessions -----------------------------------------------------------------------


def _sessions_known(as_of: datetime) -> Any:
    """The sessions an upload had recorded, and none had replaced, by ``as_of``."""
    return and_(EvSession.recorded_at <= as_of, or_(EvSession.replaced_at.is_(None), EvSession.replaced_at > as_of))


def replace_sessions(
    session: Session, agent_id: int, *, start: datetime, end: datetime, sessions: Sequence[dict[str, Any]]
) -> tuple[list[EvSession], int]:
    """Store ``sessions`` as the agent's sessions over [start, end): the sessions known now that
    overlap it are marked replaced; (the new rows, how many were replaced)."""
    now = utcnow()
    replaced = session.execute(
        update(EvSession)
        .where(
            EvSession.agent_id == agent_id,
            EvSession.replaced_at.is_(None),
            EvSession.arrival < end,
            EvSession.departure > start,
        )
        .values(replaced_at=now)
        .execution_options(synchronize_session=False)
    ).rowcount  # type: ignore[attr-defined]
    rows = [EvSession(agent_id=agent_id, recorded_at=now, **s) for s in sessions]
    session.add_all(rows)
    session.flush()
    community_id = session.scalar(select(Agent.community_id).where(Agent.id == agent_id))
    if community_id is not None:
        touch_inputs(session, community_id)
    return rows, int(replaced or 0)


def sessions_overlapping(
    session: Session, agent_ids: Sequence[int], *, start: datetime, end: datetime, as_of: datetime
) -> dict[int, list[EvSession]]:
    """agent id → its sessions overlapping [start, end) as known at ``as_of``, by arrival."""
    if not agent_ids:
        return {}
    rows = session.scalars(
        select(EvSession)
        .where(
            EvSession.agent_id.in_(agent_ids),
            EvSession.arrival < end,
            EvSession.departure > start,
            _sessions_known(as_of),
        )
        .order_by(EvSession.agent_id, EvSession.arrival)
    ).all()
    out: dict[int, list[EvSession]] = {}
    for row in rows:
        out.setdefault(row.agent_id, []).append(row)
    return out


def current_sessions(session: Session, agent_ids: Sequence[int], *, since: datetime) -> dict[int, list[EvSession]]:
    """agent id → its sessions known now (none replaced) that end after ``since``, by arrival."""
    ever = datetime.max.replace(tzinfo=since.tzinfo)
    return sessions_overlapping(session, agent_ids, start=since, end=ever, as_of=ever)


def _documents_unread() -> tuple[Any, ...]:
    """Loader options that leave a run's documents (snapshot, results, summary, failure) unread
    until used: megabytes for a large community, where a query needs only the run's columns."""
    documents = (ClearingRun.snapshot, ClearingRun.results, ClearingRun.summary, ClearingRun.failure)
    return tuple(defer(column) for column in documents)


def queued_runs(session: Session, community_id: int, limit: int = 100) -> Sequence[ClearingRun]:
    """The community's clearing runs still waiting for a worker, oldest first; their documents
    (the snapshot: megabytes for a large community) are read only when used."""
    return session.scalars(
        select(ClearingRun)
        .options(*_documents_unread())
        .where(ClearingRun.community_id == community_id, ClearingRun.status == JobStatus.QUEUED)
        .order_by(ClearingRun.id)
        .limit(limit)
    ).all()


def runs_covering(
    session: Session, community_id: int, *, at: datetime, as_of: datetime, limit: int = 20
) -> Sequence[ClearingRun]:
    """The community's succeeded runs whose window began before ``at`` and reaches it, that
    finished by ``as_of``, latest window first.  Their documents (the snapshot and results,
    megabytes each for a large community; the summary and failure) are read only when used:
    usually only the latest run's snapshot and results are."""
    return session.scalars(
        select(ClearingRun)
        .options(*_documents_unread())
        .where(
            ClearingRun.community_id == community_id,
            ClearingRun.status == JobStatus.SUCCEEDED,
            ClearingRun.window_start < at,
            ClearingRun.window_end >= at,
            ClearingRun.finished_at <= as_of,
        )
        .order_by(ClearingRun.window_start.desc(), ClearingRun.id.desc())
        .limit(limit)
    ).all()


# --- alerts ----------------------------------------------------------------------------


@dataclass(frozen=True)
class AlertQuery:
    """Which alerts of a community to list: of ``kinds`` (None: all), with ``at`` in [since, until),
    acknowledged or not (None: both), at most ``limit`` with ids below ``before`` (the next page)."""

    kinds: tuple[str, ...] | None = None
    since: datetime | None = None
    until: datetime | None = None
    acknowledged: bool | None = None
    limit: int | None = None
    before: int | None = None


def add_alert(session: Session, alert: Alert) -> Alert:
    session.add(alert)
    session.flush()
    return alert


def alert_data(
    session: Session, community_id: int, kind: str, since: datetime, until: datetime
) -> list[dict[str, Any]]:
    """The ``data`` of the community's alerts of ``kind`` with ``since <= at < until``."""
    query = select(Alert.data).where(
        Alert.community_id == community_id, Alert.kind == kind, Alert.at >= since, Alert.at < until
    )
    return list(session.scalars(query))


def get_alert(session: Session, community_id: int, alert_id: int) -> Alert | None:
    alert = session.get(Alert, alert_id)
    return alert if alert is not None and alert.community_id == community_id else None


def list_alerts(session: Session, community_id: int, query: AlertQuery = AlertQuery()) -> Sequence[Alert]:
    """The community's alerts, newest first, as ``query`` selects them."""
    stmt = select(Alert).where(Alert.community_id == community_id)
    if query.kinds is not None:
        stmt = stmt.where(Alert.kind.in_(query.kinds))
    if query.since is not None:
        stmt = stmt.where(Alert.at >= query.since)
    if query.until is not None:
        stmt = stmt.where(Alert.at < query.until)
    if query.acknowledged is not None:
        stmt = stmt.where(Alert.acknowledged_at.is_not(None) if query.acknowledged else Alert.acknowledged_at.is_(None))
    if query.before is not None:
        stmt = stmt.where(Alert.id < query.before)
    stmt = stmt.order_by(Alert.id.desc())
    if query.limit is not None:
        stmt = stmt.limit(query.limit)
    return session.scalars(stmt).all()


# --- webhooks and deliveries ---------------------------------------------------------------


def add_webhook(session: Session, webhook: Webhook) -> Webhook:
    session.add(webhook)
    session.flush()
    return webhook


def list_webhooks(session: Session, community_id: int) -> Sequence[Webhook]:
    return session.scalars(select(Webhook).where(Webhook.community_id == community_id).order_by(Webhook.id)).all()


def get_webhook(session: Session, community_id: int, webhook_id: int) -> Webhook | None:
    hook = session.get(Webhook, webhook_id)
    return hook if hook is not None and hook.community_id == community_id else None


def list_notifications(session: Session, subscription_id: int, *, limit: int = 100) -> Sequence[NotificationDelivery]:
    """A subscription's notifications, newest first."""
    stmt = select(NotificationDelivery).where(NotificationDelivery.subscription_id == subscription_id)
    return session.scalars(stmt.order_by(NotificationDelivery.id.desc()).limit(limit)).all()


def list_deliveries(session: Session, webhook_id: int, *, limit: int = 100) -> Sequence[AlertDelivery]:
    """A webhook's deliveries, newest first."""
    stmt = select(AlertDelivery).where(AlertDelivery.webhook_id == webhook_id).order_by(AlertDelivery.id.desc())
    return session.scalars(stmt.limit(limit)).all()


def due_deliveries(session: Session, now: datetime, *, limit: int) -> Sequence[AlertDelivery]:
    """Pending deliveries whose next attempt is due, oldest first."""
    stmt = (
        select(AlertDelivery)
        .where(AlertDelivery.status == "pending", AlertDelivery.next_attempt_at <= now)
        .order_by(AlertDelivery.next_attempt_at, AlertDelivery.id)
        .limit(limit)
    )
    return session.scalars(stmt).all()


# --- community history -----------------------------------------------------------------


def add_change(session: Session, community_id: int, *, field: str, old: Any, new: Any, by: str) -> None:
    session.add(CommunityChange(community_id=community_id, field=field, old_value=old, new_value=new, changed_by=by))
    session.flush()


def pause_schedules(session: Session, community_id: int) -> None:
    """Pause every schedule of the community."""
    for row in session.scalars(select(Schedule).where(Schedule.community_id == community_id)):
        row.paused = True
    session.flush()


def add_agent_change(session: Session, agent_id: int, *, field: str, old: Any, new: Any, by: str) -> None:
    session.add(AgentChange(agent_id=agent_id, field=field, old_value=old, new_value=new, changed_by=by))
    session.flush()


def list_agent_changes(session: Session, agent_id: int) -> Sequence[AgentChange]:
    return session.scalars(select(AgentChange).where(AgentChange.agent_id == agent_id).order_by(AgentChange.id)).all()


def list_changes(session: Session, community_id: int) -> Sequence[CommunityChange]:
    return session.scalars(
        select(CommunityChange).where(CommunityChange.community_id == community_id).order_by(CommunityChange.id)
    ).all()


# --- clearing runs and shaping results -------------------------------------------------


def expire(session: Session, row: Any, *attributes: str) -> None:
    """Forget the row's ``attributes``: the next use reads them from the database."""
    session.expire(row, list(attributes))


def add_run(session: Session, run: ClearingRun) -> ClearingRun:
    session.add(run)
    session.flush()
    return run


def get_run(session: Session, run_id: int, *, results: bool = True) -> ClearingRun | None:
    """The run; without ``results`` its results document (:func:`run_results_text`) and its
    snapshot are left unread (the snapshot is loaded when first used)."""
    unread = () if results else (defer(ClearingRun.results), defer(ClearingRun.snapshot))
    return session.get(ClearingRun, run_id, options=unread)


def runs_without_summary(session: Session, limit: int) -> list[int]:
    """Up to ``limit`` succeeded runs stored without a summary (finished before migration 0022),
    newest first: the predicate is the partial index's, as literal SQL, so both databases use it."""
    stmt = select(ClearingRun.id).where(text(UNSUMMARISED)).order_by(ClearingRun.id.desc()).limit(limit)
    return list(session.scalars(stmt))


def store_summary(session: Session, run_id: int, summary: dict[str, Any]) -> bool:
    """Store a run's summary unless it has one; whether it was stored."""
    stmt = update(ClearingRun).where(ClearingRun.id == run_id, ClearingRun.summary.is_(None)).values(summary=summary)
    return bool(session.execute(stmt).rowcount)  # type: ignore[attr-defined]


def run_results_text(session: Session, run_id: int) -> tuple[str | None, bytes | None]:
    """The run's stored results document as JSON text, unparsed (None: none stored), and its
    agents' arrays (None: in the document, as before 0031)."""
    row = session.execute(
        select(cast(ClearingRun.results, Text), ClearingRun.agent_arrays).where(ClearingRun.id == run_id)
    ).one()
    return row[0], row[1]


def run_snapshot_text(session: Session, run_id: int) -> str:
    """The run's stored snapshot document as JSON text, unparsed."""
    text: str = session.execute(select(cast(ClearingRun.snapshot, Text)).where(ClearingRun.id == run_id)).scalar_one()
    return text


def run_documents_text(session: Session, run_id: int) -> tuple[str, str | None, bytes | None]:
    """The run's stored snapshot and results documents as JSON text, unparsed, and its agents' arrays."""
    row = session.execute(
        select(cast(ClearingRun.snapshot, Text), cast(ClearingRun.results, Text), ClearingRun.agent_arrays).where(
            ClearingRun.id == run_id
        )
    ).one()
    return row[0], row[1], row[2]


def run_for_job(session: Session, job_id: int) -> ClearingRun | None:
    return session.scalars(select(ClearingRun).where(ClearingRun.job_id == job_id)).first()


@dataclass(frozen=True)
class RunQuery:
    """Which runs of a community to list: at most ``limit``, ids below ``before`` (the next
    page), windows overlapping [window_from, window_to)."""

    limit: int | None = None
    before: int | None = None
    window_from: datetime | None = None
    window_to: datetime | None = None


def list_runs(session: Session, community_id: int, query: RunQuery = RunQuery()) -> Sequence[ClearingRun]:
    """The community's runs, newest first, as ``query`` selects them (their results unread:
    :func:`run_results_text`; their snapshots loaded when first used)."""
    unread = (defer(ClearingRun.results), defer(ClearingRun.snapshot))
    stmt = select(ClearingRun).options(*unread).where(ClearingRun.community_id == community_id)
    if query.before is not None:
        stmt = stmt.where(ClearingRun.id < query.before)
    if query.window_from is not None:
        stmt = stmt.where(ClearingRun.window_end > query.window_from)
    if query.window_to is not None:
        stmt = stmt.where(ClearingRun.window_start < query.window_to)
    stmt = stmt.order_by(ClearingRun.id.desc())
    if query.limit is not None:
        stmt = stmt.limit(query.limit)
    return session.scalars(stmt).all()


def succeeded_runs_overlapping(
    session: Session, community_id: int, *, start: datetime, end: datetime
) -> Sequence[ClearingRun]:
    """The community's succeeded runs whose window overlaps [start, end), oldest finish first (their
    documents unread until used: :func:`run_results_text`)."""
    return session.scalars(
        select(ClearingRun)
        .options(*_documents_unread())
        .where(
            ClearingRun.community_id == community_id,
            ClearingRun.status == JobStatus.SUCCEEDED,
            ClearingRun.window_start < end,
            ClearingRun.window_end > start,
        )
        .order_by(ClearingRun.finished_at, ClearingRun.id)
    ).all()


def succeeded_runs_span(session: Session, community_id: int) -> tuple[datetime, datetime] | None:
    """[earliest window start, latest window end) of the community's succeeded runs (None: no run)."""
    first, last = session.execute(
        select(func.min(ClearingRun.window_start), func.max(ClearingRun.window_end)).where(
            ClearingRun.community_id == community_id, ClearingRun.status == JobStatus.SUCCEEDED
        )
    ).one()
    if first is None or last is None:
        return None
    return first, last  # min/max keep the column's type: aware UTC


def latest_succeeded_run(session: Session, community_id: int) -> ClearingRun | None:
    """The community's latest succeeded run (its results unread: :func:`run_results_text`; its
    snapshot loaded when first used)."""
    return session.scalars(
        select(ClearingRun)
        .options(defer(ClearingRun.results), defer(ClearingRun.snapshot))
        .where(ClearingRun.community_id == community_id, ClearingRun.status == JobStatus.SUCCEEDED)
        .order_by(ClearingRun.id.desc())
        .limit(1)
    ).first()


def add_shaping_result(session: Session, result: ShapingRecord) -> ShapingRecord:
    session.add(result)
    session.flush()
    return result


def latest_shaping_result(session: Session, community_id: int) -> ShapingRecord | None:
    return session.scalars(
        select(ShapingRecord)
        .where(ShapingRecord.community_id == community_id)
        .order_by(ShapingRecord.id.desc())
        .limit(1)
    ).first()


def serialize(session: Session, name: str) -> None:
    """Hold the lock ``name`` until this unit of work ends, so a count and the insert it allows
    are atomic among concurrent requests: a transaction-scoped advisory lock on PostgreSQL (its
    transactions run concurrently); nothing on SQLite, which runs one write transaction at a time."""
    if session.get_bind().dialect.name == "postgresql":
        session.execute(text("SELECT pg_advisory_xact_lock(hashtext(:name))"), {"name": name})


def set_agent_token_hash(session: Session, agent_id: int, token_hash: str) -> bool:
    """Replace an agent's token (its hash): the previous token stops working.  False if it is gone."""
    agent = session.get(Agent, agent_id)
    if agent is None:
        return False
    agent.token_hash = token_hash
    session.flush()
    return True


# --- OpenADR 3 VEN clients (OAuth 2.0 client credentials) ---------------------------------


def replace_ven_client(session: Session, agent_id: int, client_id: str, secret_hash: str, scope: str) -> VenClient:
    """The agent's VEN client, new: a previous one (and every token it was issued) is removed."""
    session.execute(delete(VenClient).where(VenClient.agent_id == agent_id))
    client = VenClient(agent_id=agent_id, client_id=client_id, secret_hash=secret_hash, scope=scope)
    session.add(client)
    session.flush()
    return client


def get_ven_client(session: Session, agent_id: int) -> VenClient | None:
    return session.scalars(select(VenClient).where(VenClient.agent_id == agent_id)).first()


def delete_ven_client(session: Session, agent_id: int) -> bool:
    """Remove the agent's VEN client and its tokens; False if it had none."""
    removed = session.execute(delete(VenClient).where(VenClient.agent_id == agent_id)).rowcount  # type: ignore[attr-defined]
    session.flush()
    return bool(removed)


def ven_client_by_client_id(session: Session, client_id: str) -> VenClient | None:
    return session.scalars(select(VenClient).where(VenClient.client_id == client_id)).first()


def add_ven_access_token(
    session: Session, ven_client_id: int, token_hash: str, scope: str, now: datetime, expires_at: datetime
) -> None:
    """Record an issued token; the client's expired ones are removed (a client holds at most the
    tokens of one lifetime)."""
    session.execute(
        delete(VenAccessToken).where(VenAccessToken.ven_client_id == ven_client_id, VenAccessToken.expires_at <= now)
    )
    session.add(
        VenAccessToken(
            ven_client_id=ven_client_id, token_hash=token_hash, scope=scope, created_at=now, expires_at=expires_at
        )
    )
    session.flush()


def delete_expired_ven_access_tokens(session: Session, now: datetime) -> int:
    """Remove every VEN access token that expired at or before ``now``; how many."""
    result = session.execute(delete(VenAccessToken).where(VenAccessToken.expires_at <= now))
    return int(getattr(result, "rowcount", 0) or 0)


def ven_access_token_by_hash(session: Session, token_hash: str) -> tuple[VenAccessToken, Agent] | None:
    """The issued token with this hash and the agent whose client it was issued to."""
    row = session.execute(
        select(VenAccessToken, Agent)
        .join(VenClient, VenClient.id == VenAccessToken.ven_client_id)
        .join(Agent, Agent.id == VenClient.agent_id)
        .where(VenAccessToken.token_hash == token_hash)
    ).first()
    return None if row is None else (row[0], row[1])


# --- OpenADR 3 subscriptions and their notifications -------------------------------------


def add_subscription(session: Session, subscription: VenSubscription) -> VenSubscription:
    session.add(subscription)
    session.flush()
    return subscription


def get_subscription(session: Session, subscription_id: int) -> VenSubscription | None:
    return session.get(VenSubscription, subscription_id)


def list_subscriptions(
    session: Session,
    *,
    community_id: int | None = None,
    agent_id: int | None = None,
    client_name: str | None = None,
) -> Sequence[VenSubscription]:
    """Subscriptions by id, of one community and / or made by one agent (None: any)."""
    stmt = select(VenSubscription).order_by(VenSubscription.id)
    if community_id is not None:
        stmt = stmt.where(VenSubscription.community_id == community_id)
    if agent_id is not None:
        stmt = stmt.where(VenSubscription.agent_id == agent_id)
    if client_name is not None:
        stmt = stmt.where(VenSubscription.client_name == client_name)
    return session.scalars(stmt).all()


def has_subscriptions(session: Session, community_id: int) -> bool:
    stmt = select(VenSubscription.id).where(VenSubscription.community_id == community_id).limit(1)
    return session.scalars(stmt).first() is not None


def delete_subscription(session: Session, subscription: VenSubscription) -> None:
    session.delete(subscription)
    session.flush()


def add_notifications(session: Session, deliveries: Sequence[NotificationDelivery]) -> None:
    session.add_all(deliveries)
    session.flush()


def due_notifications(session: Session, now: datetime, *, limit: int) -> Sequence[NotificationDelivery]:
    """Pending notifications whose next attempt is due, oldest first."""
    stmt = (
        select(NotificationDelivery)
        .where(NotificationDelivery.status == "pending", NotificationDelivery.next_attempt_at <= now)
        .order_by(NotificationDelivery.next_attempt_at, NotificationDelivery.id)
        .limit(limit)
    )
    return session.scalars(stmt).all()


def add_report(session: Session, report: VenReport) -> VenReport:
    session.add(report)
    session.flush()
    return report


def get_report(session: Session, report_id: int) -> VenReport | None:
    return session.get(VenReport, report_id)


def list_reports(
    session: Session,
    *,
    community_id: int | None = None,
    agent_id: int | None = None,
    event_id: str | None = None,
    client_name: str | None = None,
) -> Sequence[VenReport]:
    """Reports by id, filtered by community, agent, event and client name (None: any)."""
    stmt = select(VenReport).order_by(VenReport.id)
    if community_id is not None:
        stmt = stmt.where(VenReport.community_id == community_id)
    if agent_id is not None:
        stmt = stmt.where(VenReport.agent_id == agent_id)
    if event_id is not None:
        stmt = stmt.where(VenReport.event_id == event_id)
    if client_name is not None:
        stmt = stmt.where(VenReport.client_name == client_name)
    return session.scalars(stmt).all()


def shaping_record_for(session: Session, community_id: int, fingerprint: str) -> ShapingRecord | None:
    """The latest applied δ_max of the community computed from inputs with this fingerprint."""
    return session.scalars(
        select(ShapingRecord)
        .where(
            ShapingRecord.community_id == community_id,
            ShapingRecord.fingerprint == fingerprint,
            ShapingRecord.applied.is_(True),
        )
        .order_by(ShapingRecord.id.desc())
        .limit(1)
    ).first()


def latest_applied_shaping_result(session: Session, community_id: int) -> ShapingRecord | None:
    """The latest shaping result that became the community's cap."""
    return session.scalars(
        select(ShapingRecord)
        .where(ShapingRecord.community_id == community_id, ShapingRecord.applied.is_(True))
        .order_by(ShapingRecord.id.desc())
        .limit(1)
    ).first()


def shaping_for_job(session: Session, job_id: int) -> ShapingRecord | None:
    return session.scalars(select(ShapingRecord).where(ShapingRecord.job_id == job_id)).first()


def row_counts(session: Session) -> dict[str, int]:
    """Rows per table (tests assert a failed request wrote nothing)."""
    out: dict[str, int] = {}
    for model in (
        Community,
        Agent,
        Forecast,
        Tariff,
        Job,
        ClearingRun,
        ShapingRecord,
        VenClient,
        VenAccessToken,
        VenSubscription,
        NotificationDelivery,
    ):
        out[model.__tablename__] = int(session.scalar(select(func.count()).select_from(model)) or 0)
    return out


def mark_run(session: Session, run: ClearingRun, *, status: JobStatus, started_at: datetime | None = None) -> None:
    run.status = status
    if started_at is not None:
        run.started_at = started_at
    session.flush()


def finish_run(
    session: Session,
    run: ClearingRun,
    *,
    status: JobStatus,
    snapshot: dict[str, Any] | None = None,
    snapshot_hash: str | None = None,
    results: dict[str, Any] | EncodedJSON | None = None,
    agent_arrays: bytes | None = None,
    max_price: float | None = None,
    failure: dict[str, Any] | None = None,
    summary: dict[str, Any] | None = None,
) -> None:
    """Record a run's outcome: its results and summary (succeeded) or its problem (failed); the
    snapshot it solved when it differs from the submitted one (a recomputed shaping cap)."""
    run.status = status
    run.results = results  # type: ignore[assignment]  # EncodedJSON: stored as the JSON text it is
    run.agent_arrays = agent_arrays
    run.summary = summary
    run.max_price = max_price
    run.failure = failure
    run.finished_at = utcnow()
    if snapshot is not None:
        run.snapshot = snapshot
        run.snapshot_hash = snapshot_hash
    session.flush()
    if isinstance(results, EncodedJSON):
        session.expire(run, ["results"])  # read back as the document, not the text


# --- idempotency keys --------------------------------------------------------------------
# The rows behind ``Idempotency-Key`` (service/web/idempotency.py): claimed before the
# route runs, then completed with its response or released, each in its own unit of work.

IdempotencyOutcome = Literal["new", "replay", "mismatch", "in_flight", "bound"]


@dataclass(frozen=True)
class StoredResponse:
    """The first answer to a key: what a repeat gets back."""

    status: int
    headers: dict[str, str]
    body: bytes


def _idempotency_key(session: Session, scope: str, key: str, *, for_update: bool = False) -> IdempotencyKey | None:
    query = select(IdempotencyKey).where(IdempotencyKey.scope == scope, IdempotencyKey.key == key)
    return session.scalars(query.with_for_update() if for_update else query).first()


#: on an in-flight key: the run its request queued (set in the unit of work that queued it)
RUN_HEADER = "x-microclear-run"


def bind_idempotency_key(session: Session, *, scope: str, key: str, run_id: int) -> None:
    """Bind an in-flight key to the run its request just queued (same unit of work), so a retry
    after that request's process died answers with the run instead of queueing another."""
    row = _idempotency_key(session, scope, key, for_update=True)
    if row is not None and row.state == "in_flight":
        row.response_headers = {RUN_HEADER: str(run_id)}
        session.flush()


def claim_idempotency_key(
    session: Session,
    *,
    scope: str,
    key: str,
    method: str,
    path: str,
    digest: str,
    lock_seconds: float,
    ttl_seconds: float,
) -> tuple[IdempotencyOutcome, StoredResponse | None]:
    """Claim ``key`` for this request, or say why not (with the stored response to replay).

    Expired keys are deleted first.  A new key is inserted ``in_flight`` and flushed: under
    the unique constraint (``scope, key``) a concurrent claim of the same key raises
    ``IntegrityError`` (then look again, in a new unit of work).
    """
    now = utcnow()
    session.execute(delete(IdempotencyKey).where(IdempotencyKey.expires_at < now))
    row = _idempotency_key(session, scope, key, for_update=True)
    if row is None:
        session.add(
            IdempotencyKey(
                scope=scope,
                key=key,
                method=method,
                path=path,
                request_hash=digest,
                state="in_flight",
                locked_until=now + timedelta(seconds=lock_seconds),
                expires_at=now + timedelta(seconds=ttl_seconds),
            )
        )
        session.flush()
        return "new", None
    if row.request_hash != digest:
        return "mismatch", None
    if row.state == "done" and row.response_status is not None:
        body = (row.response_body or "").encode()
        return "replay", StoredResponse(row.response_status, dict(row.response_headers or {}), body)
    if row.state == "in_flight" and RUN_HEADER in (row.response_headers or {}):
        # the first request queued its run and then died: its answer is that run's, not a new one
        return "bound", StoredResponse(0, dict(row.response_headers or {}), b"")
    if row.locked_until < now:  # the first request's process died: take the key over
        row.locked_until = now + timedelta(seconds=lock_seconds)
        session.flush()
        return "new", None
    return "in_flight", None


def complete_idempotency_key(session: Session, *, scope: str, key: str, response: StoredResponse) -> None:
    """Store the response of the request that owns ``key``."""
    row = _idempotency_key(session, scope, key)
    if row is None:
        return
    row.state = "done"
    row.response_status = response.status
    row.response_headers = response.headers
    row.response_body = response.body.decode("utf-8", errors="replace")
    session.flush()


def release_idempotency_key(session: Session, *, scope: str, key: str) -> None:
    """Forget ``key`` (the request failed in a way worth retrying)."""
    session.execute(delete(IdempotencyKey).where(IdempotencyKey.scope == scope, IdempotencyKey.key == key))


# --- final statements ------------------------------------------------------------------


def latest_settled_day(session: Session, community_id: int) -> SettledDay | None:
    """The community's last final day stored (None: none yet)."""
    return session.scalars(
        select(SettledDay).where(SettledDay.community_id == community_id).order_by(SettledDay.start_at.desc()).limit(1)
    ).first()


def settled_days(session: Session, community_id: int, *, start: datetime, end: datetime) -> Sequence[SettledDay]:
    """The community's final days stored that overlap [start, end), oldest first."""
    return session.scalars(
        select(SettledDay)
        .where(SettledDay.community_id == community_id, SettledDay.start_at < end, SettledDay.end_at > start)
        .order_by(SettledDay.start_at)
    ).all()


def add_settled_day(session: Session, day: SettledDay) -> SettledDay:
    session.add(day)
    session.flush()
    return day


def agents_with_uploads(
    session: Session, community_id: int, quantity: str, *, as_of: datetime | None = None
) -> set[int]:
    """The ids of the community's agents that ever uploaded ``quantity`` (e.g. meters), or by ``as_of``."""
    query = (
        select(Forecast.agent_id)
        .join(Agent, Agent.id == Forecast.agent_id)
        .where(Agent.community_id == community_id, Forecast.quantity == quantity)
    )
    if as_of is not None:
        query = query.where(Forecast.recorded_at <= as_of)
    return set(session.scalars(query.distinct()).all())
