"""docs/api-tour.md's "The same tour in Python": its ``python`` block, as written, run against a real
``microclear serve`` by a fresh venv that holds the ``microclear-client`` distribution alone, prints
exactly the output block under it.

The venv is what ``pip install microclear-client`` gives: the client's wheel, built from a copy of
``client/`` and installed with ``--no-deps``, and the distributions its wheel's own metadata requires,
followed transitively (``Requires-Dist``, markers evaluated for this interpreter), linked in from
this venv's site-packages. Nothing else is on its path: not the checkout, not the server, not
numpy. A dependency added to ``client/pyproject.toml`` is followed too, so a numerical one fails the
check below, and one missing would fail the tour.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from importlib import metadata
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.utils import canonicalize_name

from .server import ROOT, running_server
from .venvs import install_wheels, outside_env, run, site_packages

ADMIN = "python-tour-admin-token"
#: what a building's EMS must not have to install to talk to the service
NUMERICAL = ("numpy", "scipy", "cvxpy", "clarabel", "matplotlib", "numba", "pandas", "osqp", "ecos", "scs")


def _section() -> tuple[str, str]:
    """The section's Python snippet and the output the doc shows for it."""
    doc = (ROOT / "docs" / "api-tour.md").read_text(encoding="utf-8")
    start = doc.index("\n## The same tour in Python\n")
    end = doc.find("\n## ", start + 1)
    section = doc[start : len(doc) if end < 0 else end]
    blocks = re.findall(r"```python\n(.*?)```\n\n```\n(.*?)```", section, re.S)
    assert len(blocks) == 1, section
    return blocks[0][0], blocks[0][1]


def _requirements(dist: metadata.Distribution) -> list[str]:
    """The names of the distributions ``dist`` requires on this interpreter, no extra asked for."""
    out = []
    for line in dist.requires or []:
        req = Requirement(line)
        if req.marker is None or req.marker.evaluate({"extra": ""}):
            out.append(req.name)
    return out


def _closure(root: metadata.Distribution) -> dict[str, metadata.Distribution]:
    """Every distribution ``root`` requires, transitively, as installed in this venv, by canonical name."""
    found: dict[str, metadata.Distribution] = {}
    todo = _requirements(root)
    while todo:
        name = canonicalize_name(todo.pop())
        if name in found:
            continue
        found[name] = metadata.distribution(name)
        todo.extend(_requirements(found[name]))
    return found


def _link_installed(dist: metadata.Distribution, site: Path) -> None:
    """The top-level files and directories of installed ``dist`` (its packages, modules and
    ``.dist-info``), linked into ``site``."""
    for top in sorted({Path(str(f)).parts[0] for f in dist.files or ()}):
        if top in ("..", "__pycache__") or top.endswith(".pth"):
            continue
        source = Path(str(dist.locate_file(top)))
        if source.exists() and not (site / top).exists():
            (site / top).symlink_to(source)


@pytest.fixture(scope="module")
def client_venv(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A fresh venv with microclear-client and what its wheel requires, nothing more: its python."""
    tmp = tmp_path_factory.mktemp("client-dist")
    src, dist, venv = tmp / "src", tmp / "dist", tmp / "venv"
    shutil.copytree(ROOT / "client", src, ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))
    (wheel,) = install_wheels([src], dist, venv)
    assert wheel.name.startswith("microclear_client-"), wheel
    site = site_packages(venv)
    installed = metadata.Distribution.at(next(site.glob("microclear_client-*.dist-info")))
    for needed in _closure(installed).values():
        _link_installed(needed, site)
    return venv / "bin" / "python"


def test_client_distribution_installs_no_numerical_package(client_venv: Path, tmp_path: Path) -> None:
    code = (
        "import importlib.metadata as m, importlib.util as u, json, microclear_client; "
        "print(json.dumps({'installed': sorted(d.metadata['Name'].lower() for d in m.distributions()), "
        "'file': microclear_client.__file__, 'numpy': u.find_spec('numpy') is not None, "
        "'server': [n for n in ('service', 'solver') if u.find_spec(n) is not None]}))"
    )
    where = json.loads(run(client_venv, "-c", code, env=outside_env(), cwd=tmp_path))
    assert "microclear-client" in where["installed"] and "httpx" in where["installed"], where
    assert "microclear" not in where["installed"], where
    assert not [n for n in where["installed"] if n in NUMERICAL], where["installed"]
    assert where["numpy"] is False and where["server"] == [], where
    assert not Path(where["file"]).resolve().is_relative_to(ROOT / "client"), where["file"]


def test_docs_python_tour_runs_as_written_on_the_client_alone_and_prints_what_it_shows(
    client_venv: Path, tmp_path: Path
) -> None:
    code, shown = _section()
    assert 'Client("http://127.0.0.1:8000"' in code  # the demo's address, replaced by the test server's below
    assert "from microclear_client import" in code
    with running_server(tmp_path / "python-tour.sqlite3", admin_token=ADMIN, cwd=tmp_path) as server:
        script = code.replace("http://127.0.0.1:8000", server.base_url)
        env = {**outside_env(), "MICROCLEAR_ADMIN_TOKEN": ADMIN}
        done = subprocess.run(
            [str(client_venv), "-c", script], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300
        )
    assert done.returncode == 0 and done.stderr == "", done.stdout + done.stderr
    assert done.stdout.splitlines() == shown.splitlines()
