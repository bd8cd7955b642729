"""SQLite writers: one process's writers queue in order for the write lock, within the busy timeout."""

from __future__ import annotations

import threading
import time
from pathlib import Path

import pytest
from sqlalchemy import text
from sqlalchemy.exc import OperationalError

from service.store import db


def _factory(tmp_path: Path, busy_timeout_ms: int) -> tuple[db.SessionFactory, db.SessionFactory]:
    url = f"sqlite:///{tmp_path / 'w.sqlite3'}"
    engine = db.make_engine(url, busy_timeout_ms=busy_timeout_ms)
    with engine.begin() as conn:
        conn.execute(text("CREATE TABLE t (i INTEGER NOT NULL)"))
    return db.make_session_factory(engine), db.make_session_factory(engine, write=False)


def test_db_concurrent_writers_of_one_process_all_commit_one_at_a_time(tmp_path: Path) -> None:
    write, read = _factory(tmp_path, busy_timeout_ms=5000)
    inside, overlaps, errors = [0], [0], []
    guard = threading.Lock()

    def writer(i: int) -> None:
        try:
            with db.unit_of_work(write) as s:
                with guard:
                    inside[0] += 1
                    overlaps[0] = max(overlaps[0], inside[0])
                s.execute(text("INSERT INTO t (i) VALUES (:i)"), {"i": i})
                time.sleep(0.01)
                with guard:
                    inside[0] -= 1
        except Exception as exc:  # pragma: no cover - the assertion below reports it
            errors.append(exc)

    threads = [threading.Thread(target=writer, args=(i,)) for i in range(16)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert overlaps[0] == 1  # never two write transactions of this process at once
    with db.unit_of_work(read) as s:
        assert sorted(s.execute(text("SELECT i FROM t")).scalars()) == list(range(16))


@pytest.mark.serial
def test_db_a_writer_waits_at_most_the_busy_timeout_then_database_is_locked(tmp_path: Path) -> None:
    write, read = _factory(tmp_path, busy_timeout_ms=200)
    holding, release = threading.Event(), threading.Event()

    def hold() -> None:
        with db.unit_of_work(write) as s:
            s.execute(text("INSERT INTO t (i) VALUES (1)"))
            holding.set()
            release.wait(10)

    holder = threading.Thread(target=hold)
    holder.start()
    try:
        assert holding.wait(5)
        started = time.monotonic()
        with pytest.raises(OperationalError, match="database is locked"), db.unit_of_work(write) as s:
            s.execute(text("INSERT INTO t (i) VALUES (2)"))
        assert 0.15 < time.monotonic() - started < 2.0
        with db.unit_of_work(read) as s:  # readers are never queued behind the writer
            assert s.execute(text("SELECT count(*) FROM t")).scalar_one() == 0
    finally:
        release.set()
        holder.join()
    with db.unit_of_work(read) as s:
        assert s.execute(text("SELECT i FROM t")).scalars().all() == [1]
