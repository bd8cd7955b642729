"""``pip install ./client .`` (not editable) gives a working service: the wheel carries the migrations
and the demo scenario, the client's wheel the API's models, and nothing is read from the checkout.

The wheel is built from a copy of the tree (so no ``build/`` or ``*.egg-info`` is written into
the checkout, and no stale ``build/lib`` leaks into the wheel) and installed with ``--no-deps``
into a fresh venv outside the checkout.  Its dependencies come from this venv's site-packages
through a ``.pth`` file of plain paths: a path line in a ``.pth`` is only appended to
``sys.path``, so the ``.pth`` files inside it — the editable install's ``__editable__`` finder
among them — are not run, and the fresh venv cannot see the checkout.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import subprocess
import sysconfig
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import pytest

import solver
from tests.clocks import hour_start_offset

from .server import free_port
from .venvs import install_wheels, ok, outside_env, run, site_packages

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "examples" / "paper_finite.json"
PACKAGED_PAPER = ROOT / "service" / "cli" / "paper_finite.json"
JUNK = (
    ".git",
    ".venv",
    "build",
    "dist",
    "*.egg-info",
    "__pycache__",
    ".*_cache",
    ".hypothesis",
    "*.sqlite3*",
    "artifacts",
)


@dataclass(frozen=True)
class Installed:
    venv: Path
    site: Path
    env: dict[str, str]
    cwd: Path

    def run(self, *args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
        """``args[0]`` from the venv's bin/, run outside the checkout."""
        return subprocess.run(
            [str(self.venv / "bin" / args[0]), *args[1:]],
            env=self.env,
            cwd=self.cwd,
            capture_output=True,
            text=True,
            timeout=timeout,
        )


def _build_and_install(tmp: Path) -> Path:
    """The wheel built from a copy of the tree, installed into a fresh venv ``tmp/venv`` and its
    compiled kernels put into its numba cache: the venv."""
    src, dist, venv = tmp / "src", tmp / "dist", tmp / "venv"
    shutil.copytree(ROOT, src, ignore=shutil.ignore_patterns(*JUNK))
    # the service's wheel and the client's (microclear-client, which it requires at its exact version),
    # into the empty venv before the .pth below: pip must not see this venv's (editable) microclear
    wheels = install_wheels([src, src / "client"], dist, venv)
    assert [w.name.split("-")[0] for w in wheels] == ["microclear", "microclear_client"], wheels
    site = site_packages(venv)
    deps = dict.fromkeys(sysconfig.get_paths()[k] for k in ("purelib", "platlib"))
    (site / "_microclear_test_deps.pth").write_text("".join(f"{p}\n" for p in deps), encoding="utf-8")
    # the compiled kernels into the installed package's numba cache, as the image's build does
    # (Dockerfile): compiling them is ~27 s of CPU, which under make test's parallel workers could
    # run a first `microclear clear` past its 60 s timeout; the tests load them from the cache.
    # The checkout's cache (make test's warm-up) is seeded first: numba keys an entry by its source
    # file's content, which the wheel copies, and compiles anew whatever it finds missing or stale
    cache = site / "solver" / "__pycache__"
    cache.mkdir(exist_ok=True)
    for entry in (ROOT / "solver" / "__pycache__").glob("*.nb[ic]"):
        shutil.copy2(entry, cache / entry.name)
    warm = [str(venv / "bin" / "python"), "-c", "import solver; assert solver.warm_kernels()"]
    run(*warm, env=outside_env(), cwd=tmp, timeout=600)
    return venv


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Installed]:
    """The installed wheel, and a working directory of this module's own.  Under pytest-xdist the
    workers that run tests of this module share one build (the first builds it, under a lock, in
    the session's common temporary directory; it is ~50 s of CPU): only the venv is shared, each
    worker has its own working directory and databases."""
    if os.environ.get("PYTEST_XDIST_WORKER"):
        shared = tmp_path_factory.getbasetemp().parent / "wheel"
        with (tmp_path_factory.getbasetemp().parent / "wheel.lock").open("w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            if not (shared / "installed").exists():
                shutil.rmtree(shared, ignore_errors=True)  # a build that failed half-way
                shared.mkdir()
                _build_and_install(shared)
                (shared / "installed").touch()
        venv = shared / "venv"
    else:
        venv = _build_and_install(tmp_path_factory.mktemp("wheel"))
    work = tmp_path_factory.mktemp("wheel-work")
    env = outside_env()
    env["MICROCLEAR_DATABASE_URL"] = f"sqlite:///{work / 'microclear.sqlite3'}"
    env["MICROCLEAR_ADMIN_TOKEN"] = "wheel-admin-token"
    # the session clock (one second into a whole hour), so the demo's window never straddles an hour
    env["MICROCLEAR_CLOCK"] = f"offset:{hour_start_offset():.6f}"
    yield Installed(venv=venv, site=site_packages(venv).resolve(), env=env, cwd=work)


def _paper_prices() -> list[float]:
    """The paper's prices as the checkout's solver computes them (≈ [9.64, 18.40, 12.12, 19.99, 5.48, 2.68])."""
    return [float(p) for p in solver.clear(solver.load_market(PAPER)).prices]


def test_wheel_demo_scenario_is_a_verbatim_copy_of_the_examples_file() -> None:
    # examples/paper_finite.json is the source of truth; the packaged copy is what `microclear demo` loads
    assert PACKAGED_PAPER.read_bytes() == PAPER.read_bytes(), (
        "service/cli/paper_finite.json differs from examples/paper_finite.json: copy the example over it"
    )


def test_wheel_imports_from_the_venv_not_the_checkout(installed: Installed) -> None:
    code = (
        "import json, migrations, service, solver, service.cli.server as s, service.store.db as db, "
        "microclear_client as client; "
        "print(json.dumps({'service': service.__file__, 'solver': solver.__file__, 'client': client.__file__, "
        "'migrations': migrations.__file__, 'migrations_dir': str(db.MIGRATIONS_DIR), 'demo': str(s.EXAMPLE), "
        "'head': db.head_revision()}))"
    )
    where = json.loads(ok(installed.run("python", "-c", code)))
    head = where.pop("head")
    for name, path in where.items():
        assert Path(path).resolve().is_relative_to(installed.site), f"{name} imported from {path}"
    assert Path(where["demo"]).read_bytes() == PAPER.read_bytes()
    from service.store.db import head_revision

    assert head == head_revision()


def test_wheel_db_upgrade_and_demo_help(installed: Installed) -> None:
    ok(installed.run("microclear", "db", "upgrade"))
    from service.store.db import head_revision

    assert f"revision {head_revision()} (head {head_revision()})" in ok(installed.run("microclear", "db", "current"))
    assert "demo" in ok(installed.run("microclear", "demo", "--help"))


def test_wheel_clear_packaged_scenario_gives_the_paper_prices(installed: Installed) -> None:
    path = ok(installed.run("python", "-c", "import service.cli.server as s; print(s.EXAMPLE)")).strip()
    out = json.loads(ok(installed.run("microclear", "clear", path, "--json")))
    assert out["solver"]["status"] == "optimal"
    assert out["argmax_t"] == 3 and out["max_price"] == pytest.approx(20.0, abs=0.05)
    assert out["prices"] == pytest.approx(_paper_prices(), rel=1e-9, abs=1e-9)


def test_wheel_demo_serves_the_paper_community(installed: Installed) -> None:
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    env = {**installed.env, "MICROCLEAR_DATABASE_URL": f"sqlite:///{installed.cwd / 'demo.sqlite3'}"}
    log_path = installed.cwd / "demo.log"
    with log_path.open("w", encoding="utf-8") as log:
        proc = subprocess.Popen(
            [str(installed.venv / "bin" / "microclear"), "demo", "--port", str(port), "--log-level", "warning"],
            env=env,
            cwd=installed.cwd,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
        try:
            deadline = time.monotonic() + 60
            while True:
                assert proc.poll() is None, log_path.read_text(encoding="utf-8")
                assert time.monotonic() < deadline, log_path.read_text(encoding="utf-8")
                try:
                    if httpx.get(base + "/healthz", timeout=1).status_code == 200:
                        break
                except httpx.HTTPError:
                    time.sleep(0.1)
            admin = {"Authorization": f"Bearer {installed.env['MICROCLEAR_ADMIN_TOKEN']}"}
            r = httpx.post(base + "/clear", headers=admin, json={"community_id": 1}, timeout=120)
            assert r.status_code == 200, r.text
            assert r.json()["prices"] == pytest.approx(_paper_prices(), rel=1e-6, abs=1e-6)
            page = httpx.get(base + "/communities/1/dashboard", timeout=10)  # package data: web/static
            assert page.status_code == 200, page.text
        finally:
            proc.terminate()
            proc.wait(20)
