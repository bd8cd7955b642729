"""``microclear`` run in the test's own process: the same ``main(argv)`` the entry point calls,
with its exit status, standard output and standard error, as ``subprocess.run`` would give them.

A subprocess costs an interpreter and the command's imports (~1.5 s of CPU) for what is usually a
few milliseconds of work; the entry point itself (``python -m service.cli``) is run as a real process
by the integration tests and ``tests/api/test_rough_edges.py``.
"""

from __future__ import annotations

import io
import subprocess
from contextlib import redirect_stderr, redirect_stdout

from service.cli import main


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    """``microclear *args`` as a completed process (argparse's exits give their status too)."""
    out, err = io.StringIO(), io.StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        try:
            code = main(list(args))
        except SystemExit as exc:  # argparse: --help, --version, a usage error
            code = exc.code if isinstance(exc.code, int) else (0 if exc.code is None else 1)
    return subprocess.CompletedProcess(["microclear", *args], code, out.getvalue(), err.getvalue())
