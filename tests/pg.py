"""A private, throwaway PostgreSQL server for one test session — never the machine's own cluster.

``start()`` runs ``initdb`` into a fresh temporary directory (trust auth, superuser
``postgres``, no fsync) and ``pg_ctl start`` on a free loopback port with the unix socket in
that directory; ``PostgresServer.stop()`` stops it (``pg_ctl stop -m fast``) and removes the
directory. ``PostgresServer.database()`` creates a fresh database ``t_<uuid>`` and drops it
afterwards.

``initdb`` and ``postgres`` refuse to run as root (CI and the developers' machines run as
root): then they run as the unprivileged ``postgres`` system user (``runuser -u postgres --``)
in a directory created for the session and ``chown``ed to it. That directory is made with
``tempfile.mkdtemp``, not under pytest's ``tmp_path``: pytest's base temporary directory is
mode 0700, so another user cannot enter it. The server's log is copied to ``log_dir`` on stop.
"""

from __future__ import annotations

import contextlib
import glob
import os
import pwd
import shlex
import shutil
import socket
import subprocess
import tempfile
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from sqlalchemy import create_engine, text
from sqlalchemy.pool import NullPool

SUPERUSER = "postgres"  # the database role initdb creates (-U); trust auth, no password
RUN_AS = "postgres"  # the system user initdb and postgres run as when we are root
BINARIES = ("initdb", "pg_ctl", "postgres", "pg_isready")
READY_TIMEOUT_S = 30.0


class PostgresUnavailableError(RuntimeError):
    """No PostgreSQL server binaries here (or, as root, no unprivileged user to run them as)."""


def _version_key(bindir: str) -> tuple[int, ...]:
    """``/usr/lib/postgresql/15/bin`` → (15,); unparsable versions sort first."""
    name = Path(bindir).parent.name
    try:
        return tuple(int(part) for part in name.split("."))
    except ValueError:
        return ()


def find_bindir() -> Path | None:
    """The directory holding initdb, pg_ctl, postgres and pg_isready: ``pg_config --bindir``,
    else the highest ``/usr/lib/postgresql/<ver>/bin`` (Debian), else where ``initdb`` on PATH is."""
    candidates: list[Path] = []
    pg_config = shutil.which("pg_config")
    if pg_config:
        out = subprocess.run([pg_config, "--bindir"], capture_output=True, text=True, check=False, timeout=10)
        if out.returncode == 0 and out.stdout.strip():
            candidates.append(Path(out.stdout.strip()))
    candidates += [Path(d) for d in sorted(glob.glob("/usr/lib/postgresql/*/bin"), key=_version_key, reverse=True)]
    initdb = shutil.which("initdb")
    if initdb:
        candidates.append(Path(initdb).resolve().parent)
    for bindir in candidates:
        if all(os.access(bindir / name, os.X_OK) for name in BINARIES):
            return bindir
    return None


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _clean_env() -> dict[str, str]:
    """The environment without PG* variables, so nothing points the tools at another server."""
    return {k: v for k, v in os.environ.items() if not k.startswith("PG")}


@dataclass(frozen=True)
class PostgresServer:
    """A running private server: ``postgres`` superuser on 127.0.0.1:``port``, trust auth."""

    bindir: Path
    base: Path  # data/, socket/, server.log — removed by stop()
    port: int
    run_as: str | None  # the system user the server runs as; None: as ourselves
    log_dir: Path

    @property
    def data_dir(self) -> Path:
        return self.base / "data"

    @property
    def socket_dir(self) -> Path:
        return self.base / "socket"

    @property
    def log_file(self) -> Path:
        return self.base / "server.log"

    def url(self, database: str = "postgres") -> str:
        """The SQLAlchemy URL of ``database`` on this server (TCP, so subprocesses can use it as is)."""
        return f"postgresql+psycopg://{SUPERUSER}@127.0.0.1:{self.port}/{database}"

    def run(self, tool: str, *args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
        """Run one of the server's binaries, as ``run_as`` when that is set."""
        cmd = [str(self.bindir / tool), *args]
        if self.run_as is not None:
            cmd = [_runuser(), "-u", self.run_as, "--", *cmd]
        return subprocess.run(
            cmd, cwd=self.base, env=_clean_env(), capture_output=True, text=True, check=False, timeout=timeout
        )

    def log_tail(self, lines: int = 30) -> str:
        try:
            return "\n".join(self.log_file.read_text(encoding="utf-8", errors="replace").splitlines()[-lines:])
        except OSError:
            return "(no server log)"

    @contextlib.contextmanager
    def database(self) -> Iterator[str]:
        """A fresh, empty database ``t_<uuid>``; its URL, dropped (connections and all) afterwards."""
        name = f"t_{uuid.uuid4().hex}"
        admin = create_engine(self.url(), isolation_level="AUTOCOMMIT", poolclass=NullPool)
        try:
            with admin.connect() as conn:
                conn.execute(text(f'CREATE DATABASE "{name}"'))
            try:
                yield self.url(name)
            finally:
                with admin.connect() as conn:
                    conn.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        finally:
            admin.dispose()

    def stop(self) -> None:
        """``pg_ctl stop -m fast`` (``-m immediate`` if that does not finish), keep the log, remove the directory."""
        try:
            if self.data_dir.joinpath("postmaster.pid").exists():
                done = self.run("pg_ctl", "stop", "-D", str(self.data_dir), "-m", "fast", "-w", "-t", "30", timeout=40)
                if done.returncode != 0:
                    self.run("pg_ctl", "stop", "-D", str(self.data_dir), "-m", "immediate", "-w", timeout=40)
        finally:
            with contextlib.suppress(OSError):
                shutil.copyfile(self.log_file, self.log_dir / "server.log")
            shutil.rmtree(self.base, ignore_errors=True)


def _runuser() -> str:
    """util-linux's runuser (in /usr/sbin, which a root PATH may lack)."""
    found = shutil.which("runuser") or shutil.which("runuser", path="/usr/sbin:/sbin")
    if found is None:
        raise PostgresUnavailableError("running as root and there is no runuser to drop to the postgres user")
    return found


def _server_user() -> str | None:
    """None when we are not root; else the unprivileged user to run the server as."""
    if os.geteuid() != 0:
        return None
    try:
        pwd.getpwnam(RUN_AS)
    except KeyError:
        raise PostgresUnavailableError(
            f"running as root and there is no {RUN_AS!r} system user to run initdb/postgres as "
            "(it comes with Debian's postgresql package)"
        ) from None
    _runuser()
    return RUN_AS


def start(log_dir: Path) -> PostgresServer:
    """initdb + pg_ctl start a private server; ready (``pg_isready``) when this returns.

    Raises PostgresUnavailableError when there are no server binaries, RuntimeError when they are
    there but the server does not come up (with initdb's output or the server log's tail).
    """
    bindir = find_bindir()
    if bindir is None:
        raise PostgresUnavailableError(
            "no PostgreSQL server binaries (initdb, pg_ctl, postgres, pg_isready) found via pg_config, "
            "/usr/lib/postgresql/*/bin or PATH; install them (Debian: apt-get install postgresql)"
        )
    run_as = _server_user()
    base = Path(tempfile.mkdtemp(prefix="microclear-pg-"))
    (base / "socket").mkdir()
    if run_as is not None:
        for path in (base, base / "socket"):
            shutil.chown(path, user=run_as)
    server = PostgresServer(bindir=bindir, base=base, port=0, run_as=run_as, log_dir=log_dir)
    try:
        init = server.run(
            "initdb",
            "-D",
            str(server.data_dir),
            "-U",
            SUPERUSER,
            "-A",
            "trust",
            "--auth-local=trust",
            "-E",
            "UTF8",
            "--locale=C",
            "--no-sync",
            "--no-instructions",
        )
        if init.returncode != 0:
            raise RuntimeError(f"initdb failed ({init.returncode}):\n{init.stdout}\n{init.stderr}")
        for _attempt in range(3):  # a free port can be taken between the probe and the bind
            server = PostgresServer(bindir=bindir, base=base, port=_free_port(), run_as=run_as, log_dir=log_dir)
            options = (
                f"-k {shlex.quote(str(server.socket_dir))} -p {server.port} -c listen_addresses=127.0.0.1 "
                "-c fsync=off -c full_page_writes=off -c synchronous_commit=off"
            )
            started = server.run(
                "pg_ctl",
                "start",
                "-D",
                str(server.data_dir),
                "-l",
                str(server.log_file),
                "-w",
                "-t",
                str(int(READY_TIMEOUT_S)),
                "-o",
                options,
                timeout=READY_TIMEOUT_S + 10,
            )
            if started.returncode == 0:
                break
            if "already in use" not in server.log_tail():
                raise RuntimeError(f"pg_ctl start failed:\n{started.stderr}\n{server.log_tail()}")
        else:
            raise RuntimeError(f"pg_ctl start failed three times:\n{server.log_tail()}")
        _wait_ready(server)
    except BaseException:
        server.stop()
        raise
    return server


def _wait_ready(server: PostgresServer) -> None:
    """Poll ``pg_isready`` on the TCP port, bounded by READY_TIMEOUT_S."""
    deadline = time.monotonic() + READY_TIMEOUT_S
    while True:
        ready = server.run("pg_isready", "-q", "-h", "127.0.0.1", "-p", str(server.port), "-U", SUPERUSER, timeout=10)
        if ready.returncode == 0:
            return
        if time.monotonic() > deadline:
            raise RuntimeError(f"PostgreSQL on 127.0.0.1:{server.port} not ready after {READY_TIMEOUT_S:.0f} s")
        time.sleep(0.05)
