"""Fresh virtual environments for the installation tests (the service's wheel, the client's): wheels
built from a copy of the tree with this venv's setuptools, installed with ``--no-deps`` into an
empty venv, and the subprocess plumbing around them."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

#: this venv's pip, quiet; ``--python`` points it at another venv
PIP = (sys.executable, "-m", "pip", "--disable-pip-version-check", "--quiet")


def ok(proc: subprocess.CompletedProcess[str]) -> str:
    """The process's stdout; it must have exited 0 (else its output is the assertion's message)."""
    assert proc.returncode == 0, f"{proc.args} exited {proc.returncode}:\n{proc.stdout}\n{proc.stderr}"
    return proc.stdout


def run(*args: str | Path, env: dict[str, str] | None = None, cwd: Path | None = None, timeout: float = 120) -> str:
    """``args`` run to completion: its stdout (:func:`ok`)."""
    return ok(subprocess.run([str(a) for a in args], capture_output=True, text=True, timeout=timeout, env=env, cwd=cwd))


def outside_env() -> dict[str, str]:
    """This process's environment without its MICROCLEAR_ and PYTHON settings (no PYTHONPATH into
    the checkout)."""
    return {k: v for k, v in os.environ.items() if not k.startswith(("MICROCLEAR_", "PYTHON"))}


def site_packages(venv: Path) -> Path:
    return venv / "lib" / f"python{sys.version_info[0]}.{sys.version_info[1]}" / "site-packages"


def install_wheels(sources: list[Path], dist: Path, venv: Path) -> list[Path]:
    """The wheels of ``sources`` (project directories) built into ``dist`` without their
    dependencies, and installed into a new empty venv ``venv`` (pip runs from this venv, so it never
    sees this venv's editable installs through the new one's path): the wheels, by name."""
    run(*PIP, "wheel", "--no-deps", "--no-build-isolation", "-w", dist, *sources)
    wheels = sorted(dist.glob("*.whl"))
    run(sys.executable, "-m", "venv", "--without-pip", venv)
    run(*PIP, "--python", venv / "bin" / "python", "install", "--no-deps", "--no-index", *wheels)
    return wheels
