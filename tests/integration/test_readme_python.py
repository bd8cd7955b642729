"""docs/api-tour.md's "The same tour in Python": its ``python`` block, as written, run by a fresh
interpreter against a real ``microclear serve``, prints exactly the output block under it."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

from .server import ROOT, running_server

ADMIN = "python-tour-admin-token"


def _section() -> tuple[str, str]:
    """The section's Python snippet and the output the doc shows for it."""
    doc = (ROOT / "docs" / "api-tour.md").read_text(encoding="utf-8")
    start = doc.index("\n## The same tour in Python\n")
    end = doc.find("\n## ", start + 1)
    section = doc[start : len(doc) if end < 0 else end]
    blocks = re.findall(r"```python\n(.*?)```\n\n```\n(.*?)```", section, re.S)
    assert len(blocks) == 1, section
    return blocks[0][0], blocks[0][1]


def test_docs_python_tour_runs_as_written_and_prints_what_it_shows(tmp_path: Path) -> None:
    code, shown = _section()
    assert 'Client("http://127.0.0.1:8000"' in code  # the demo's address, replaced by the test server's below
    with running_server(tmp_path / "python-tour.sqlite3", admin_token=ADMIN, cwd=tmp_path) as server:
        script = code.replace("http://127.0.0.1:8000", server.base_url)
        env = {**os.environ, "MICROCLEAR_ADMIN_TOKEN": ADMIN, "PYTHONPATH": str(ROOT)}
        done = subprocess.run(
            [sys.executable, "-c", script], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300
        )
    assert done.returncode == 0 and done.stderr == "", done.stdout + done.stderr
    assert done.stdout.splitlines() == shown.splitlines()
