"""The service's sub-commands of ``microclear``: serve, worker, db, demo.

Heavy imports (FastAPI, SQLAlchemy, uvicorn) happen inside the commands, so the research
commands (``clear``, ``shape``) stay fast.

    microclear db upgrade [--revision head]     apply the Alembic migrations
    microclear db current                       print the database's revision
    microclear serve [--host --port --migrate --no-worker]
    microclear worker [--threads N]             a standalone solver worker
    microclear demo [--host --port]             the README's main job
    microclear import FILE --url URL --token ADMIN_TOKEN [--name NAME] [--json]
                                                a scenario file as a community of a running service
"""

from __future__ import annotations

import argparse
import gc
import json
import shlex
import signal
import sys
import threading
from importlib.resources import files
from importlib.resources.abc import Traversable
from typing import TYPE_CHECKING, Any

from service.cli.scenarios import _HelpFormatter, positive_float

if TYPE_CHECKING:
    from service.config import Settings

EXIT_OK = 0
EXIT_REFUSED = 1  # microclear import: the service refused a request or could not be reached
EXIT_USAGE = 2

#: the paper's finite-horizon scenario, shipped in the package: a verbatim copy of
#: examples/paper_finite.json (the source of truth; tests/integration/test_wheel.py checks)
EXAMPLE: Traversable = files("service.cli") / "paper_finite.json"
DEMO_COMMUNITY = "paper-finite"
LOG_LEVELS = ["critical", "error", "warning", "info", "debug"]


def _port(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a port number: {text!r}") from None
    if not 0 <= v <= 65535:
        raise argparse.ArgumentTypeError(f"port must be in 0..65535, got {v}")
    return v


def _err(message: str) -> int:
    sys.stderr.write(f"microclear: error: {message}\n")
    return EXIT_USAGE


def _settings(**overrides: Any) -> Settings:
    """The settings from the environment; installs the process's clock (MICROCLEAR_CLOCK) first
    thing, so everything a command writes (a demo's uploads included) carries that clock's time."""
    import service.clock as clock
    from service.config import Settings

    settings = Settings()
    if settings.clock != "system":
        clock.use(clock.from_setting(settings.clock))
    return settings.model_copy(update=overrides) if overrides else settings


def _with_admin_token(settings: Settings) -> tuple[Settings, bool]:
    """Settings with an admin token: MICROCLEAR_ADMIN_TOKEN, or a new one (True when generated)."""
    from pydantic import SecretStr

    from service.domain.auth import new_token

    if settings.admin_token is not None and settings.admin_token.get_secret_value():
        return settings, False
    return settings.model_copy(update={"admin_token": SecretStr(new_token())}), True


def _url_problem(url: str, exc: Exception) -> str:
    """One line for a database URL SQLAlchemy cannot use: unparsable, an unknown dialect, or a
    driver that is not installed (the password is never printed)."""
    from sqlalchemy.engine import make_url
    from sqlalchemy.exc import ArgumentError

    try:
        where = make_url(url).render_as_string(hide_password=True)
    except ArgumentError:
        where = "(not a URL)"
    cause = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return (
        f"MICROCLEAR_DATABASE_URL {where} is not a database this service can use ({cause}); "
        "use sqlite:///PATH or postgresql+psycopg://USER:PASSWORD@HOST/DB"
    )


def _check_database(settings: Settings, *, migrate: bool) -> str | None:
    """None when the database is at head (migrating it first with ``migrate``) and accepts writes;
    else the error, one line (a read-only file is not a traceback)."""
    from sqlalchemy.exc import ArgumentError, DBAPIError

    from service.store.db import (
        DatabaseNotMigratedError,
        DatabaseUnusableError,
        database_problem,
        make_engine,
        require_migrated,
        require_writable,
        upgrade,
    )

    try:
        if migrate:
            upgrade(settings.database_url)
        engine = make_engine(settings.database_url)
        try:
            require_migrated(engine)
            require_writable(engine)
        finally:
            engine.dispose()
    except (DatabaseNotMigratedError, DatabaseUnusableError) as exc:
        return str(exc)
    except DBAPIError as exc:
        return str(database_problem(settings.database_url, exc))
    except (ArgumentError, ImportError) as exc:  # an unknown dialect or a driver not installed
        return _url_problem(settings.database_url, exc)
    return None


def _port_taken(host: str, port: int) -> str | None:
    """None when ``host:port`` can be listened on now; else why not, one line.

    Bound the way uvicorn binds (``SO_REUSEADDR``, so a port in TIME_WAIT is free), then
    released at once; a race with another process is still possible, and uvicorn's own
    error then follows, but the usual case — a demo already running — is caught before
    anything is printed."""
    import errno
    import socket

    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as exc:
        return f"--host {host}: not an address of this machine ({exc.strerror})"
    family, kind, proto, _name, address = infos[0]
    with socket.socket(family, kind, proto) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind(address)
        except OSError as exc:
            if exc.errno == errno.EADDRINUSE:
                free = next((p for p in range(port + 1, min(port + 21, 65536)) if _can_listen(address, p)), None)
                if free is None:
                    hint = "choose a free port with --port"
                else:
                    hint = f"choose another port: --port {free} (make demo PORT={free}), free now"
                return f"port {port} on {host} is already in use (a demo or server still running?); stop it or {hint}"
            return f"cannot listen on {host}:{port}: {exc.strerror or exc}"
    return None


def _can_listen(address: tuple[Any, ...], port: int) -> bool:
    """Whether ``address`` (a ``getaddrinfo`` socket address) can be listened on at ``port`` now."""
    import socket

    family = socket.AF_INET6 if len(address) == 4 else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sock.bind((address[0], port, *address[2:]))
        except OSError:
            return False
    return True


#: what ``serve``, ``worker`` and ``demo`` read from the environment, shown by their --help
SETTINGS_HELP = """settings (environment variables; every one with its default: docs/service.md):
  MICROCLEAR_DATABASE_URL     the database (default: sqlite:///./microclear.sqlite3; PostgreSQL:
                              postgresql+psycopg://user:password@host/db)
  MICROCLEAR_ADMIN_TOKEN      the coordinator's bearer token (serve and demo print a new one when unset)
  MICROCLEAR_CLOCK            system (default), file:PATH (an ISO 8601 instant in a file) or offset:SECONDS
  MICROCLEAR_WORKER_THREADS   solver jobs run at once by a worker (default 2)
  MICROCLEAR_LOG_FORMAT       json (default) or text
  MICROCLEAR_SOLVER_TIME_LIMIT_SECONDS, MICROCLEAR_MAX_JOB_MEMORY_BYTES,
  MICROCLEAR_MAX_RUNNING_JOB_MEMORY_BYTES, MICROCLEAR_MAX_CONNECTIONS, MICROCLEAR_HEAD_TIMEOUT_SECONDS
                              the limits (docs/service.md, "Reliability, limits and operations")"""


def _freeze_heap() -> None:
    """Move everything allocated so far (numpy, scipy, cvxpy, matplotlib, the app) out of the
    garbage collector's reach: a full collection then scans only what requests allocate.

    Measured under bench/load.py: full collections of this process took 80–120 ms (every
    few seconds, stalling every request in flight) before, 10–12 ms after.
    """
    gc.collect()
    gc.freeze()


def _serve(settings: Settings, host: str, port: int, log_level: str) -> int:
    import uvicorn

    import service.logs as logs
    from service.app import create_app
    from service.web.connguard import ConnectionGuard

    # our JSON lines for everything (the RequestId middleware writes the access log, with the request id)
    logs.configure(settings.log_format, log_level)
    guard = ConnectionGuard(
        head_timeout=settings.head_timeout_seconds,
        max_per_peer=settings.max_connections_per_peer,
        max_total=settings.max_connections,
    )
    app = create_app(settings, connections=guard)
    _freeze_heap()
    uvicorn.run(
        app,
        host=host,
        port=port,
        log_level=log_level,
        log_config=None,
        access_log=False,
        timeout_graceful_shutdown=10,
        http=guard.protocol(),
        timeout_keep_alive=settings.keep_alive_seconds,
    )
    return EXIT_OK


def cmd_serve(args: argparse.Namespace) -> int:
    taken = _port_taken(args.host, args.port)
    if taken:
        return _err(taken)
    settings = _settings(embedded_worker=False) if args.no_worker else _settings()
    problem = _check_database(settings, migrate=args.migrate)
    if problem:
        return _err(problem)
    settings, generated = _with_admin_token(settings)
    if generated:
        assert settings.admin_token is not None
        token = settings.admin_token.get_secret_value()
        print(f"admin token (generated; set MICROCLEAR_ADMIN_TOKEN to choose one): {token}")
        sys.stdout.flush()
    if settings.metrics_token is None and not _loopback(args.host):
        settings = settings.model_copy(update={"metrics_public": False})  # the admin token then reads /metrics
    return _serve(settings, args.host, args.port, args.log_level)


def _loopback(host: str) -> bool:
    """Whether ``host`` (a bind address) is this machine only: 127.0.0.0/8, ::1 or localhost."""
    import ipaddress

    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def cmd_worker(args: argparse.Namespace) -> int:
    import logging

    from service.store.db import make_engine, make_session_factory
    from service.worker import Worker

    settings = _settings()
    problem = _check_database(settings, migrate=False)
    if problem:
        return _err(problem)
    import service.logs as logs

    logs.configure(settings.log_format, logging.INFO)
    engine = make_engine(settings.database_url, busy_timeout_ms=settings.sqlite_busy_timeout_ms)
    import service.clock as clock
    import service.domain.oauth as oauth
    import service.domain.runs as runs
    import service.domain.schedules as schedules
    import service.domain.settlement as settlement
    import service.domain.subscriptions as subscriptions
    import service.domain.webhooks as webhooks

    if settings.clock != "system":
        clock.use(clock.from_setting(settings.clock))
    factory = make_session_factory(engine)
    worker = Worker(
        factory,
        settings,
        threads=args.threads,
        periodic=lambda: (
            schedules.tick(factory, settings),
            webhooks.deliver_due(factory, hosts=settings.webhook_hosts),
            subscriptions.deliver_due(factory, hosts=settings.webhook_hosts),
            oauth.purge_expired(factory),
            settlement.settle_all(factory),
            runs.backfill_summaries(factory),
        ),
    )
    _freeze_heap()
    stop = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        stop.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    worker.start()
    print(f"worker {worker.id} running {worker.threads} thread(s) on {engine.url.render_as_string(hide_password=True)}")
    sys.stdout.flush()
    try:
        stop.wait()
    finally:
        worker.stop()
        engine.dispose()
    return EXIT_OK


def cmd_db(args: argparse.Namespace) -> int:
    from sqlalchemy.exc import ArgumentError, DBAPIError

    from service.store.db import current_revision, database_problem, downgrade, head_revision, make_engine, upgrade

    settings = _settings()
    url = settings.database_url
    try:
        if args.db_command == "upgrade":
            upgrade(url, args.revision)
        elif args.db_command == "downgrade":
            downgrade(url, args.revision)
        engine = make_engine(url)
        try:
            where = engine.url.render_as_string(hide_password=True)
            print(f"database {where}: revision {current_revision(engine)} (head {head_revision()})")
        finally:
            engine.dispose()
    except DBAPIError as exc:  # a read-only or unreachable database: one line, exit 2
        return _err(str(database_problem(url, exc)))
    except (ArgumentError, ImportError) as exc:  # an unknown dialect or a driver not installed
        return _err(_url_problem(url, exc))
    return EXIT_OK


def load_demo(settings: Settings, example: Traversable = EXAMPLE) -> tuple[int, dict[str, str]]:
    """Create the paper's community with its agents and forecasts unless present.

    Returns (community id, agent name → token for newly created agents).
    """
    import service.domain.agents as agents
    import service.domain.communities as communities
    import service.domain.uploads as uploads
    import service.store.repository as repo
    from microclear_client.models import AgentCreate, CommunityCreate, ForecastPut
    from service.domain.auth import Principal
    from service.store.db import make_engine, make_session_factory, unit_of_work

    scenario = json.loads(example.read_text(encoding="utf-8"))
    engine = make_engine(settings.database_url)
    admin = Principal("admin")
    tokens: dict[str, str] = {}
    try:
        with unit_of_work(make_session_factory(engine)) as session:
            existing = repo.community_by_name(session, DEMO_COMMUNITY)
            if existing is not None:
                return existing.id, tokens
            community = communities.create_community(
                session,
                admin,
                CommunityCreate(
                    name=DEMO_COMMUNITY,
                    horizon=scenario["horizon"],
                    price_threshold=scenario["price_threshold"],
                    interval_minutes=60,
                    terminal="stage",  # the paper's finite horizon (Assumption 2): its figures
                ),
            )
            for a in scenario["agents"]:
                created = agents.register_agent(
                    session,
                    admin,
                    community.id,
                    AgentCreate(**{k: a[k] for k in ("name", "A", "B", "H", "R", "x0", "q")}),
                )
                uploads.put_forecast(session, admin, community.id, created.id, ForecastPut(supply_kwh=a["supply"]))
                tokens[created.name] = created.token
            return community.id, tokens
    finally:
        engine.dispose()


def cmd_demo(args: argparse.Namespace) -> int:
    taken = _port_taken(args.host, args.port)  # before anything is printed or written
    if taken:
        return _err(taken)
    settings = _settings()
    problem = _check_database(settings, migrate=True)
    if problem:
        return _err(problem)
    settings, generated = _with_admin_token(settings)
    assert settings.admin_token is not None
    token = settings.admin_token.get_secret_value()
    community_id, agent_tokens = load_demo(settings)
    base = f"http://{args.host}:{args.port}"
    body = json.dumps({"community_id": community_id})
    print("microclear demo: the paper's community (Salehi et al., Section VI.A: N = 6, λ† = 20, q = 0.024)")
    print(f"  database:        {settings.database_url}")
    print(f"  community id:    {community_id}")
    print(f"  admin token:     {token}")
    if generated:
        print("                   (new at every start; set MICROCLEAR_ADMIN_TOKEN to keep one)")
    for name, t in agent_tokens.items():
        print(f"  agent {name} token: {t}")
    print(
        "  agent tokens are shown once, when an agent is created: they are stored only as their SHA-256 hash,\n"
        "  so a restart cannot show them again. A new one, as the admin (the old one stops working):\n"
        f"    POST {base}/communities/{community_id}/agents/{{agent_id}}/token\n"
        f"    (and a new enrollment key: POST {base}/communities/{community_id}/enrollment-key)"
    )
    print("clear it (max price ≈ 20 at t = 3):")
    print(
        f"  curl -s -X POST {base}/clear -H {shlex.quote('Authorization: Bearer ' + token)} "
        f"-H 'Content-Type: application/json' -d {shlex.quote(body)}"
    )
    print(f"API docs: {base}/docs")
    sys.stdout.flush()
    return _serve(settings, args.host, args.port, args.log_level)


def cmd_import(args: argparse.Namespace) -> int:
    from pathlib import Path

    import solver
    from service.cli.importer import ImportFailedError, import_scenario

    path = Path(args.file)
    solver.load_market(path)  # the file's own errors first: one line, exit 2
    data = json.loads(path.read_text(encoding="utf-8"))
    name = args.name or data.get("name") or path.stem
    try:
        imported = import_scenario(data, url=args.url, token=args.token, name=name, timeout=args.timeout)
    except ImportFailedError as exc:
        sys.stderr.write(f"microclear: error: {exc}\n")
        return EXIT_REFUSED
    if args.json:
        print(json.dumps(imported.to_dict()))
        return EXIT_OK
    print(f"community {imported.name!r}: id {imported.id}")
    print(f"  enrollment key:  {imported.enrollment_key}  (shown once)")
    for a in imported.agents:
        print(f"  agent {a.name}: id {a.id}, token {a.token}")
    print("the tokens are shown only once: keep them")
    return EXIT_OK


def register(sub: Any) -> None:
    """Add the service's sub-commands to the ``microclear`` parser."""
    raw = {"epilog": SETTINGS_HELP, "formatter_class": _SettingsHelpFormatter}
    p = sub.add_parser("serve", help="run the HTTP API (with an in-process solver worker)", **raw)
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (0.0.0.0: every interface)")
    p.add_argument("--port", type=_port, default=8000, help="TCP port to listen on")
    p.add_argument("--migrate", action="store_true", help="apply database migrations first")
    p.add_argument("--no-worker", action="store_true", help="do not run jobs here (use `microclear worker`)")
    p.add_argument("--log-level", default="info", choices=LOG_LEVELS, help="the least severe log lines written")
    p.set_defaults(func=cmd_serve)

    p = sub.add_parser("worker", help="run a standalone solver worker on the service database", **raw)
    p.add_argument("--threads", type=int, default=None, help="worker threads (default MICROCLEAR_WORKER_THREADS)")
    p.set_defaults(func=cmd_worker)

    p = sub.add_parser("db", help="database migrations")
    dbsub = p.add_subparsers(dest="db_command", required=True, parser_class=type(p))
    up = dbsub.add_parser("upgrade", help="apply migrations (default: to the latest)")
    up.add_argument("--revision", default="head", help="target revision")
    down = dbsub.add_parser("downgrade", help="revert migrations")
    down.add_argument("revision", help="target revision, e.g. base")
    dbsub.add_parser("current", help="print the database's revision")
    p.set_defaults(func=cmd_db)

    p = sub.add_parser("demo", help="the paper's community on a SQLite file, then serve (README main job)", **raw)
    p.add_argument("--host", default="127.0.0.1", help="address to listen on")
    p.add_argument("--port", type=_port, default=8000, help="TCP port to listen on (make demo PORT=…)")
    p.add_argument("--log-level", default="info", choices=LOG_LEVELS, help="the least severe log lines written")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("import", help="load a scenario file into a running service as a community")
    p.add_argument("file", help="scenario JSON file (with a start)")
    p.add_argument("--url", required=True, help="the service's base URL, e.g. http://127.0.0.1:8000 (required)")
    p.add_argument("--token", required=True, help="the admin token (required; no default)")
    p.add_argument("--name", help="the community's name (default: the file's name, else its stem)")
    p.add_argument("--json", action="store_true", help="print one JSON object (ids and the once-shown secrets)")
    p.add_argument("--timeout", type=positive_float, default=30.0, help="seconds to wait for each answer")
    p.set_defaults(func=cmd_import)


class _SettingsHelpFormatter(_HelpFormatter):
    """The sub-commands' help, its settings epilog (:data:`SETTINGS_HELP`) laid out as written."""

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        return "".join(indent + line for line in text.splitlines(keepends=True))
