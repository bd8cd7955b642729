"""The Alembic migrations, shipped as a package so an installed microclear finds them.

:func:`service.store.db.alembic_config` points Alembic at this package's directory
(``env.py``, ``script.py.mako`` as package data, and ``versions/``, listed as a package of
its own); ``alembic`` run from a checkout with ``alembic.ini`` uses the same directory.
"""
