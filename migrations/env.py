"""Alembic environment: the ORM metadata of :mod:`service.store.models`, SQLite in batch mode.

On SQLite, migrations run with foreign keys off: a batch migration rebuilds a table
(copy, drop, rename), and dropping ``community`` with foreign keys on would cascade-delete
every agent, forecast and run.  ``PRAGMA foreign_key_check`` must be clean afterwards.

The database URL comes from ``config.attributes["database_url"]`` (set by
:func:`service.store.db.alembic_config`), else ``sqlalchemy.url`` in alembic.ini, else
``MICROCLEAR_DATABASE_URL`` / the default of :class:`service.config.Settings`.
"""

from __future__ import annotations

from alembic import context

from service.config import Settings
from service.store.db import make_engine
from service.store.models import Base

config = context.config
target_metadata = Base.metadata


def _url() -> str:
    url = config.attributes.get("database_url") or config.get_main_option("sqlalchemy.url")
    return str(url) if url else Settings().database_url


def run_migrations_offline() -> None:
    context.configure(
        url=_url(), target_metadata=target_metadata, literal_binds=True, render_as_batch=True, compare_type=True
    )
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    engine = make_engine(_url(), foreign_keys=False)
    try:
        with engine.connect() as connection:
            context.configure(
                connection=connection, target_metadata=target_metadata, render_as_batch=True, compare_type=True
            )
            with context.begin_transaction():
                context.run_migrations()
                if connection.dialect.name == "sqlite":
                    broken = connection.exec_driver_sql("PRAGMA foreign_key_check").all()
                    if broken:
                        raise RuntimeError(f"the migration left rows that violate foreign keys: {broken[:5]}")
    finally:
        engine.dispose()


if context.is_offline_mode():
    run_migrations_offline()
else:
    run_migrations_online()
