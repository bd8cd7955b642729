"""compose.yaml and the Dockerfile, checked without a Docker engine: every command a container
runs is one the ``microclear`` CLI parses (with its own parser), every variable compose sets
is a real setting, and the image is built from the wheel, runs as non-root, has a writable
MPLCONFIGDIR and a health check on /readyz."""

from __future__ import annotations

import argparse
import ast
import re
import shlex
from pathlib import Path
from typing import Any

import pytest
import yaml
from sqlalchemy.engine import make_url

from service.cli.scenarios import build_parser
from service.config import Settings

ROOT = Path(__file__).resolve().parents[2]
COMPOSE: dict[str, Any] = yaml.safe_load((ROOT / "compose.yaml").read_text(encoding="utf-8"))
SERVICES: dict[str, dict[str, Any]] = COMPOSE["services"]
#: the services that run the microclear image
OURS = {name: s for name, s in SERVICES.items() if s.get("image") == "microclear"}


def _subcommand_parser(argv: list[str]) -> argparse.ArgumentParser:
    """The (sub-)parser that reads the options of ``microclear ARGS``."""
    parser: argparse.ArgumentParser = build_parser()
    for word in argv[1:]:
        subs = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        if not subs or word not in subs[0].choices:
            break
        parser = subs[0].choices[word]
    return parser


def _parse(argv: list[str]) -> argparse.Namespace:
    """``microclear ARGS`` as the CLI parses it (an unknown command or option exits 2: a failure
    here), each option spelled in full (argparse would take an abbreviation)."""
    assert argv[0] == "microclear", argv
    try:
        args = build_parser().parse_args(argv[1:])
    except SystemExit as exc:
        pytest.fail(f"microclear rejects {shlex.join(argv)} (exit {exc.code})")
    known = _subcommand_parser(argv)._option_string_actions
    abbreviated = [w for w in argv if w.startswith("-") and w.split("=")[0] not in known]
    assert abbreviated == [], f"{shlex.join(argv)}: not an option as spelled: {abbreviated}"
    return args


def _command(name: str) -> tuple[str, argparse.Namespace]:
    args = _parse(OURS[name]["command"])
    sub = args.command if args.command != "db" else f"db {args.db_command}"
    return sub, args


def test_compose_runs_postgres_a_one_shot_upgrade_two_api_processes_and_two_workers() -> None:
    assert SERVICES["db"]["image"].startswith("postgres:")
    kinds = sorted(_command(name)[0] for name in OURS)
    assert kinds == ["db upgrade", "serve", "serve", "worker", "worker"], kinds
    assert set(SERVICES) == {"db", *OURS}
    for name in OURS:
        assert OURS[name].get("build") == ".", name  # this repository's Dockerfile
        # the image's check is GET /readyz: the API processes keep it, the others have no HTTP
        kept = "healthcheck" not in OURS[name]
        assert kept == (_command(name)[0] == "serve"), name
        assert kept or OURS[name]["healthcheck"] == {"disable": True}, name


def test_every_command_in_compose_is_the_clis_and_the_api_listens_where_it_is_published() -> None:
    published = []
    for name in OURS:
        kind, args = _command(name)
        assert callable(args.func), name
        if kind == "serve":
            # bound to every interface of the container, jobs left to the workers
            assert args.host == "0.0.0.0" and args.no_worker, name
            (mapping,) = OURS[name]["ports"]
            host_port, container_port = mapping.split(":")
            assert int(container_port) == args.port, name
            published.append(int(host_port))
        elif kind == "worker":
            assert args.threads is None or args.threads >= 1
    assert len(set(published)) == 2, published


def test_every_variable_compose_sets_is_a_setting_and_all_processes_share_one_database() -> None:
    settings = set(Settings.model_fields)
    urls = set()
    for name, service in OURS.items():
        env: dict[str, str] = service["environment"]
        unknown = [
            k for k in env if not k.startswith("MICROCLEAR_") or k.removeprefix("MICROCLEAR_").lower() not in settings
        ]
        assert unknown == [], (name, unknown)
        urls.add(env["MICROCLEAR_DATABASE_URL"])
        if _command(name)[0] in ("serve", "worker"):
            # one admin token for every process, required (not generated per process)
            assert re.fullmatch(r"\$\{MICROCLEAR_ADMIN_TOKEN:\?.+\}", env["MICROCLEAR_ADMIN_TOKEN"]), name
    (url,) = urls
    u, db = make_url(url), SERVICES["db"]["environment"]
    assert u.drivername == "postgresql+psycopg" and u.host == "db", url
    assert (u.username, u.password, u.database) == (db["POSTGRES_USER"], db["POSTGRES_PASSWORD"], db["POSTGRES_DB"])


def test_the_migration_runs_once_before_everything_else() -> None:
    assert SERVICES["migrate"]["depends_on"] == {"db": {"condition": "service_healthy"}}
    assert SERVICES["migrate"]["restart"] == "no"
    for name in OURS:
        if name != "migrate":
            assert OURS[name]["depends_on"] == {"migrate": {"condition": "service_completed_successfully"}}, name


# --- the Dockerfile ---------------------------------------------------------------------------


def _instructions() -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) of the Dockerfile, continuation lines joined, comments dropped."""
    text = (ROOT / "Dockerfile").read_text(encoding="utf-8")
    lines = [ln for ln in text.splitlines() if not ln.lstrip().startswith("#")]
    joined = re.sub(r"\\\n\s*", " ", "\n".join(lines))
    out = []
    for line in joined.splitlines():
        if line.strip():
            word, _, rest = line.strip().partition(" ")
            out.append((word.upper(), rest.strip()))
    return out


def _stages() -> list[list[tuple[str, str]]]:
    stages: list[list[tuple[str, str]]] = []
    for ins in _instructions():
        if ins[0] == "FROM":
            stages.append([])
        stages[-1].append(ins)
    return stages


def _exec_form(args: str) -> list[str]:
    value = ast.literal_eval(args)
    assert isinstance(value, list), args
    return [str(v) for v in value]


def test_the_image_is_built_from_the_wheel_and_holds_no_source_tree() -> None:
    build, runtime = _stages()
    build_name = build[0][1].split()[-1]
    assert build[0][1].split()[-2].upper() == "AS"
    (wheels,) = [a for i, a in build if i == "RUN" and "pip wheel" in a and "--wheel-dir /dist" in a]
    # the service requires microclear-client at its exact version: its wheel is built beside it
    assert wheels.split()[-2:] == [".", "./client"], wheels
    copies = [a for i, a in runtime if i == "COPY"]
    assert f"--from={build_name} /dist /tmp/dist" in copies
    assert not any(re.search(r"\b(solver|service|migrations)\b", a) for a in copies), copies
    installs = [a for i, a in runtime if i == "RUN" and "--find-links /tmp/dist" in a]
    assert len(installs) == 1 and "--no-index" in installs[0]
    (extras,) = re.findall(r"microclear\[([a-z,]+)\]", installs[0])
    # PostgreSQL, the compiled kernels and the PV builder (without it PUT …/forecast/pv answers 501)
    assert {"postgres", "fast", "pv"} <= set(extras.split(",")), extras


def test_the_image_compiles_the_kernels_into_a_cache_its_user_can_read() -> None:
    """numba's cache (NUMBA_CACHE_DIR) is made, filled by warm_kernels at build time and owned
    by the image's user, as MPLCONFIGDIR is: a worker loads the kernels instead of compiling them."""
    runtime = _stages()[-1]
    user = [a for i, a in runtime if i == "USER"][-1]
    env = " ".join(a for i, a in runtime if i == "ENV")
    (cache,) = re.findall(r"NUMBA_CACHE_DIR=(\S+)", env)
    setup = " ".join(a for i, a in runtime if i == "RUN")
    assert any(cache in m.split() for m in re.findall(r"mkdir -p ([^&]+)", setup))
    assert "warm_kernels()" in setup
    chowned = re.findall(rf"chown (?:-R )?{user} ([^&]+)", setup)
    assert any(cache.startswith(d.rstrip("/")) for c in chowned for d in c.split()), chowned
    # the build step runs after the install and before the chown, in one RUN
    (step,) = [a for i, a in runtime if i == "RUN" and "warm_kernels()" in a]
    assert step.index("pip install") < step.index("warm_kernels()") < step.index("chown")


def test_the_image_runs_as_a_user_with_a_writable_mplconfigdir() -> None:
    runtime = _stages()[-1]
    users = [a for i, a in runtime if i == "USER"]
    assert users and users[-1] not in ("root", "0"), users
    user = users[-1]
    env = " ".join(a for i, a in runtime if i == "ENV")
    (mpl,) = re.findall(r"MPLCONFIGDIR=(\S+)", env)
    setup = " ".join(a for i, a in runtime if i == "RUN")
    assert re.search(rf"useradd .*\b{user}\b", setup)
    (made,) = [m for m in re.findall(r"mkdir -p ([^&]+)", setup) if mpl in m.split()]
    chowned = re.findall(rf"chown (?:-R )?{user} ([^&]+)", setup)
    assert any(mpl.startswith(d.rstrip("/")) for c in chowned for d in c.split()), (made, chowned)


def test_the_image_health_checks_readyz_and_its_command_is_the_clis() -> None:
    runtime = _stages()[-1]
    (check,) = [a for i, a in runtime if i == "HEALTHCHECK"]
    options, _, cmd = check.partition("CMD ")
    assert "--interval=" in options
    argv = _exec_form(cmd)
    assert argv[:2] == ["python", "-c"]
    compile(argv[2], "HEALTHCHECK", "exec")  # the probe is valid Python
    (port,) = [a for i, a in runtime if i == "EXPOSE"]
    assert f"http://127.0.0.1:{port}/readyz" in argv[2]
    # the default command: each `microclear …` it chains is one the CLI parses
    (command,) = [a for i, a in runtime if i == "CMD"]
    shell = _exec_form(command)
    assert shell[:2] == ["sh", "-c"]
    steps = [shlex.split(step.strip().removeprefix("exec ")) for step in shell[2].split("&&")]
    parsed = [_parse(step) for step in steps]
    assert [p.command for p in parsed] == ["db", "serve"]
    assert parsed[1].port == int(port) and parsed[1].host == "0.0.0.0"
