"""Database engine, sessions and the migration state.

SQLite gets WAL journaling, foreign keys and a busy timeout on every connection, and
writers begin with ``BEGIN IMMEDIATE``: the write lock is taken (or waited for, up to the
busy timeout, then ``database is locked`` → 503) before anything is read.  Writers of one
process first queue on a lock of their own (:func:`unit_of_work`): SQLite's busy handler
polls with sleeps of up to 100 ms, so under contention a writer would sleep long after the
lock was released; queued in-process writers are handed the lock at once, and only writers
of other processes meet the busy handler.  A unit of work (:func:`unit_of_work`) is one
session, committed once at the end and rolled back on any error; repositories only flush.
"""

from __future__ import annotations

import json
import threading
import weakref
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Engine, create_engine, event, make_url
from sqlalchemy.exc import DBAPIError, OperationalError
from sqlalchemy.orm import Session, sessionmaker

import migrations

#: the directory of the ``migrations`` package (env.py, script.py.mako, versions/), wherever
#: it is installed: Alembic reads it from the file system, so it must not be zipped
MIGRATIONS_DIR = Path(migrations.__file__).resolve().parent

SessionFactory = sessionmaker[Session]

#: the key, in a write session factory's ``info``, of its engine's in-process writer lock
#: and how long a writer waits for it (the busy timeout, seconds)
WRITE_LOCK = "microclear.sqlite_writer"

# each SQLite engine of :func:`make_engine`: its in-process writer lock and busy timeout (s)
# (weak: an engine that is garbage-collected takes its lock along)
_writers: weakref.WeakKeyDictionary[Engine, tuple[threading.RLock, float]] = weakref.WeakKeyDictionary()


def _sqlite_connect(busy_timeout_ms: int, foreign_keys: bool) -> Any:
    def on_connect(dbapi_connection: Any, _record: Any) -> None:
        cursor = dbapi_connection.cursor()
        try:
            cursor.execute("PRAGMA journal_mode=WAL")
            cursor.execute(f"PRAGMA foreign_keys={'ON' if foreign_keys else 'OFF'}")
            cursor.execute(f"PRAGMA busy_timeout={int(busy_timeout_ms)}")
            cursor.execute("PRAGMA synchronous=NORMAL")
        finally:
            cursor.close()
        # SQLAlchemy emits BEGIN itself (see _sqlite_begin): the driver must not
        dbapi_connection.isolation_level = None

    return on_connect


def _sqlite_begin(conn: Any) -> None:
    """``BEGIN IMMEDIATE`` for writers (take the write lock up front, waiting up to the busy
    timeout, so two writers never deadlock on a lock upgrade); plain ``BEGIN`` for readers."""
    mode = conn.get_execution_options().get("sqlite_begin", "DEFERRED")
    conn.exec_driver_sql("BEGIN IMMEDIATE" if mode == "IMMEDIATE" else "BEGIN")


class EncodedJSON(str):
    """A JSON column's value already encoded as JSON text (e.g. by pydantic's ``model_dump_json``,
    which is several times faster than building Python objects for ``json.dumps``): stored as it
    is.  Read back, the column gives the decoded document as usual."""


def _json_dumps(value: Any) -> str:
    """The JSON columns' serializer: ``json.dumps`` (SQLAlchemy's default), EncodedJSON as it is."""
    return value if isinstance(value, EncodedJSON) else json.dumps(value)


def is_sqlite(engine: Engine) -> bool:
    return engine.dialect.name == "sqlite"


def make_engine(
    url: str, *, busy_timeout_ms: int = 30000, pool_size: int | None = None, foreign_keys: bool = True
) -> Engine:
    """An Engine for ``url``.

    SQLite connections get WAL, foreign keys (``foreign_keys=False``: off, for migrations,
    whose batch table rebuilds would otherwise cascade deletes) and a busy timeout; transactions begin with
    ``BEGIN`` (readers) or ``BEGIN IMMEDIATE`` (sessions of :func:`make_session_factory`
    with ``write=True``).  PostgreSQL connections are pinged before use.
    """
    if url.startswith("sqlite"):
        engine = create_engine(
            url,
            connect_args={"check_same_thread": False, "timeout": max(busy_timeout_ms, 1) / 1000.0},
            json_serializer=_json_dumps,
        )
        event.listen(engine, "connect", _sqlite_connect(busy_timeout_ms, foreign_keys))
        event.listen(engine, "begin", _sqlite_begin)
        _writers[engine] = (threading.RLock(), max(busy_timeout_ms, 1) / 1000.0)
        return engine
    extra: dict[str, Any] = {} if pool_size is None else {"pool_size": pool_size, "max_overflow": pool_size}
    return create_engine(url, pool_pre_ping=True, json_serializer=_json_dumps, **extra)


def make_session_factory(engine: Engine, *, write: bool = True) -> SessionFactory:
    """Sessions on ``engine``; on SQLite a writer's transaction is ``BEGIN IMMEDIATE`` and
    its units of work queue on the engine's in-process writer lock."""
    if not (write and is_sqlite(engine)):
        return sessionmaker(bind=engine, expire_on_commit=False, autoflush=True)
    writer = _writers.get(engine)
    info = {WRITE_LOCK: writer} if writer is not None else {}
    bind = engine.execution_options(sqlite_begin="IMMEDIATE")
    return sessionmaker(bind=bind, expire_on_commit=False, autoflush=True, info=info)


@contextmanager
def unit_of_work(factory: SessionFactory) -> Iterator[Session]:
    """One session: committed once when the block ends, rolled back if it raises.

    A SQLite writer first takes its engine's in-process writer lock (waiting at most the
    busy timeout, then ``database is locked`` as SQLite itself would say).
    """
    writer: tuple[threading.RLock, float] | None = (factory.kw.get("info") or {}).get(WRITE_LOCK)
    lock = writer[0] if writer is not None else None
    if writer is not None and not writer[0].acquire(timeout=writer[1]):
        raise OperationalError("BEGIN IMMEDIATE", None, Exception("database is locked (in-process writer queue)"))
    try:
        with factory() as session:
            try:
                yield session
                session.commit()
            except BaseException:
                session.rollback()
                raise
    finally:
        if lock is not None:
            lock.release()


def alembic_config(url: str) -> Config:
    """The Alembic configuration for ``url`` (no alembic.ini needed)."""
    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS_DIR))
    cfg.attributes["database_url"] = url
    return cfg


def head_revision() -> str | None:
    return ScriptDirectory.from_config(alembic_config("sqlite://")).get_current_head()


def current_revision(engine: Engine) -> str | None:
    with engine.connect() as conn:
        return MigrationContext.configure(conn).get_current_revision()


class DatabaseNotMigratedError(RuntimeError):
    """The database schema is not at the head revision."""


def require_migrated(engine: Engine) -> None:
    """Raise :class:`DatabaseNotMigratedError` (naming the command to run) unless at head."""
    current, head = current_revision(engine), head_revision()
    if current != head:
        state = "not migrated" if current is None else f"at revision {current}, not the latest {head}"
        raise DatabaseNotMigratedError(
            f"the database {engine.url.render_as_string(hide_password=True)} is {state}; "
            "run `microclear db upgrade` (or start with `microclear serve --migrate`)"
        )


class DatabaseUnusableError(RuntimeError):
    """The database cannot be opened or written (a read-only file or directory, a read-only
    transaction or replica, a missing directory): one line, naming the database and the cause."""


def database_problem(url: str, exc: DBAPIError) -> DatabaseUnusableError:
    """A :class:`DatabaseUnusableError` of ``exc`` (the driver's own message, first line only)."""
    where = make_url(url).render_as_string(hide_password=True)
    cause = str(exc.orig).strip().splitlines()[0] if exc.orig is not None else type(exc).__name__
    hint = (
        "; the service needs to write it (and, for SQLite, the directory it is in)"
        if "readonly" in cause.replace("-", "").replace(" ", "").lower() or "read-only" in cause.lower()
        else ""
    )
    return DatabaseUnusableError(f"the database {where} cannot be used: {cause}{hint}")


def require_writable(engine: Engine) -> None:
    """Raise :class:`DatabaseUnusableError` unless the database accepts a write: an update that
    changes nothing, rolled back (a read-only SQLite file, or a read-only PostgreSQL, refuses it)."""
    try:
        with engine.connect() as conn:
            conn.exec_driver_sql("UPDATE alembic_version SET version_num = version_num")
            conn.rollback()
    except DBAPIError as exc:
        raise database_problem(engine.url.render_as_string(hide_password=False), exc) from None


def upgrade(url: str, revision: str = "head") -> None:
    """Apply migrations up to ``revision``."""
    from alembic import command

    command.upgrade(alembic_config(url), revision)


def downgrade(url: str, revision: str) -> None:
    from alembic import command

    command.downgrade(alembic_config(url), revision)
