"""The import graph (scripts/import_graph.py): solver/ has no import circle and imports nothing
inside a function but its optional dependencies; no service module imports a higher layer.  The
check itself is tested on a small tree with each breach in it."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

ROOT = Path(__file__).resolve().parents[2]


def _script() -> ModuleType:
    spec = importlib.util.spec_from_file_location("import_graph", ROOT / "scripts" / "import_graph.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules["import_graph"] = module
    spec.loader.exec_module(module)
    return module


def test_the_repository_keeps_its_import_rules() -> None:
    assert _script().breaches(ROOT) == []


def test_the_check_finds_a_circle_a_lazy_import_and_an_upward_import(tmp_path: Path) -> None:
    files = {
        "solver/__init__.py": "",
        "solver/a.py": "from .b import f\n",
        "solver/b.py": "from . import c\n\ndef f():\n    from .a import g\n",
        "solver/c.py": "from .a import f\n",
        "solver/welfare.py": "",
        "solver/ok.py": "def f():\n    from .welfare import solve\n",
        "service/__init__.py": "",
        "service/bridge.py": "from service.domain import timegrid\n",
        "service/domain/__init__.py": "",
        "service/domain/timegrid.py": "import service.bridge\n",
        "client/microclear_client/__init__.py": "import httpx\nfrom microclear_client import models\n",
        "client/microclear_client/models.py": "import json\n\nimport numpy as np\nfrom service import bridge\n",
    }
    for name, text in files.items():
        path = tmp_path / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text, encoding="utf-8")
    found = _script().breaches(tmp_path)
    assert found == [
        "client: microclear_client.models imports numpy, which microclear-client does not install (line 3)",
        "client: microclear_client.models imports service, which microclear-client does not install (line 4)",
        "service: service.bridge imports service.domain.timegrid from a higher layer (line 1)",
        "solver: import circle among solver.a, solver.b, solver.c",
        "solver: solver.b imports solver.a inside a function (line 4)",
    ]
