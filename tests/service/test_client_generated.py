"""``client/microclear_client/_sync.py`` is generated from ``_async.py`` by ``scripts/unasync.py``: it must be
exactly what the script writes, and every public method of both clients has a docstring."""

from __future__ import annotations

import difflib
import importlib.util
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest

from microclear_client import AsyncClient, Client

SCRIPT = Path(__file__).resolve().parents[2] / "scripts" / "unasync.py"


@pytest.fixture(scope="module")
def unasync() -> ModuleType:
    spec = importlib.util.spec_from_file_location("unasync_script", SCRIPT)
    assert spec is not None and spec.loader is not None, SCRIPT
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_client_sync_is_what_scripts_unasync_generates_from_async(unasync: ModuleType) -> None:
    expected: str = unasync.generated()
    on_disk = unasync.TARGET.read_text(encoding="utf-8")
    if on_disk != expected:
        diff = difflib.unified_diff(
            on_disk.splitlines(), expected.splitlines(), "_sync.py (on disk)", "_sync.py (generated)", lineterm=""
        )
        shown = "\n".join(list(diff)[:60])
        pytest.fail(
            f"{unasync.stale_message()}; edit _async.py, never _sync.py (it is overwritten).\n{shown}",
            pytrace=False,
        )


def test_client_unasync_check_fails_on_a_drifted_file(
    unasync: ModuleType, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    drifted = tmp_path / "_sync.py"
    drifted.write_text(unasync.generated() + "# edited by hand\n", encoding="utf-8")
    monkeypatch.setattr(unasync, "TARGET", drifted)
    monkeypatch.setattr(unasync, "ROOT", tmp_path)
    assert unasync.main(["--check"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "_sync.py" in err and "scripts/unasync.py" in err, err
    assert unasync.main([]) == 0 and unasync.main(["--check"]) == 0
    assert drifted.read_text(encoding="utf-8") == unasync.generated()


def test_client_unasync_refuses_async_code_it_has_no_substitution_for(unasync: ModuleType) -> None:
    source = "import asyncio\n\n\nasync def f() -> None:\n    await asyncio.gather()\n"
    with pytest.raises(ValueError, match="asyncio"):
        unasync.unasync(source)
    assert unasync.unasync("async def f() -> None:\n    await g()\n") == unasync.HEADER + "def f() -> None:\n    g()\n"


@pytest.mark.parametrize("cls", [Client, AsyncClient], ids=lambda c: c.__name__)
def test_client_every_public_method_has_a_docstring(cls: type) -> None:
    public = {n: m for n, m in vars(cls).items() if callable(m) and not n.startswith("_")}
    assert len(public) > 50, sorted(public)
    missing = sorted(n for n, m in public.items() if not (m.__doc__ or "").strip())
    where = "client/microclear_client/_async.py"
    assert not missing, f"{cls.__name__} methods without a docstring (write it in {where}): {missing}"


def test_client_unasync_script_runs_as_a_command() -> None:
    done = subprocess.run([sys.executable, str(SCRIPT), "--check"], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
