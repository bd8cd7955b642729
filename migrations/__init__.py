"""The Alembic migrations, shipped as a package so an installed microclear finds them.

:func:`service.store.db.alembic_config` points Alembic at this package's directory
(``env.py``, ``script.py.mako`` and ``versions/``, the latter two as package data);
``alembic`` run from a checkout with ``alembic.ini`` uses the same directory.
"""
