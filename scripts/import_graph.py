"""The import graph's rules: no circle in solver/, no upward import in service/, a client on its own.

    python scripts/import_graph.py [--root DIR]

Reads every module of ``solver`` and ``service`` with :mod:`ast` (nothing is imported) and
checks, printing one line per breach and exiting 1 if there is any:

* solver/: the imports at module level (``if TYPE_CHECKING:`` blocks aside) form no circle,
  and no function imports a solver module, except the ones that load an optional dependency
  on first use (:data:`OPTIONAL`: numba's kernels, the cvxpy reference);
* service/: no module imports one of a higher layer (:data:`LAYERS`, lowest first; a module
  may import its own layer and any lower one), at module level or inside a function;
* client/microclear_client/ (its own distribution): its modules import the standard library,
  :data:`CLIENT_DEPENDENCIES` and each other only (never ``service``, ``solver`` or numpy).
"""

from __future__ import annotations

import argparse
import ast
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

#: solver modules a function may import lazily: each loads an optional dependency (numba, cvxpy)
OPTIONAL = frozenset(
    {"solver._compiled", "solver._compiled_certificate", "solver._compiled_interior", "solver.welfare"}
)

#: service's layers, lowest first: a module may import its own layer's and lower layers' modules
LAYERS: tuple[tuple[str, ...], ...] = (
    (
        "service",
        "service.problems",
        "service.clock",
        "service.bulk",
        "service.logs",
        "service.timegrid",
        "service.config",
        "service.recent",
    ),
    ("service.bridge",),
    ("service.store", "service.sandbox", "service.kernels"),
    ("service.domain",),
    ("service.worker",),
    ("service.web",),
    ("service.app",),
    ("service.cli", "service.client"),
)

#: what the client distribution installs (client/pyproject.toml) and so may import
CLIENT_DEPENDENCIES = frozenset({"httpx", "pydantic", "pydantic_core", "iso4217"})


@dataclass(frozen=True)
class Import:
    """``importer`` imports ``target`` (a module of the package) at ``line``; ``lazy``: inside a
    function; ``typing``: under ``if TYPE_CHECKING:``."""

    importer: str
    target: str
    line: int
    lazy: bool
    typing: bool


def modules(root: Path, package: str) -> dict[str, Path]:
    """The package's modules by dotted name."""
    out = {}
    for path in sorted((root / package).rglob("*.py")):
        parts = path.relative_to(root).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = path
    return out


def _targets(name: str, path: Path, node: ast.Import | ast.ImportFrom, known: dict[str, Path]) -> set[str]:
    """The package modules one import statement loads."""
    if isinstance(node, ast.Import):
        return {a.name for a in node.names if a.name in known}
    if node.level:
        base = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
        base = base[: len(base) - (node.level - 1)]
        module = ".".join([*base, node.module] if node.module else base)
    else:
        module = node.module or ""
    out = set()
    for alias in node.names:
        full = f"{module}.{alias.name}"
        if full in known:
            out.add(full)
        elif module in known:
            out.add(module)
    return out


def imports(root: Path, package: str) -> Iterator[Import]:
    """Every import of a package module by a package module."""
    known = modules(root, package)
    for name, path in known.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))

        def walk(node: ast.AST, lazy: bool, typing: bool, name: str = name, path: Path = path) -> Iterator[Import]:
            for child in ast.iter_child_nodes(node):
                in_function = lazy or isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef)
                in_typing = typing or (isinstance(child, ast.If) and "TYPE_CHECKING" in ast.unparse(child.test))
                if isinstance(child, ast.Import | ast.ImportFrom):
                    for target in sorted(_targets(name, path, child, known) - {name}):
                        yield Import(name, target, child.lineno, lazy, typing)
                yield from walk(child, in_function, in_typing)

        yield from walk(tree, False, False)


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(edges.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return found


def layer(module: str) -> int | None:
    """The index of the layer that holds ``module`` (its longest matching prefix), None if none."""
    best: tuple[int, int] | None = None
    for i, names in enumerate(LAYERS):
        for prefix in names:
            matches = module == prefix or module.startswith(prefix + ".")
            if matches and (best is None or len(prefix) > best[1]):
                best = (i, len(prefix))
    return None if best is None else best[0]


def breaches(root: Path) -> list[str]:
    """Every breach of the module docstring's rules, one line each."""
    out = []
    solver = list(imports(root, "solver"))
    edges: dict[str, set[str]] = {}
    for imp in solver:
        if imp.lazy and imp.target not in OPTIONAL:
            out.append(f"solver: {imp.importer} imports {imp.target} inside a function (line {imp.line})")
        if not imp.lazy and not imp.typing:
            edges.setdefault(imp.importer, set()).add(imp.target)
    for component in cycles(edges):
        out.append(f"solver: import circle among {', '.join(component)}")
    for imp in imports(root, "service"):
        mine, theirs = layer(imp.importer), layer(imp.target)
        if mine is None:
            out.append(f"service: {imp.importer} is in no layer (scripts/import_graph.py LAYERS)")
        elif theirs is not None and theirs > mine:
            out.append(f"service: {imp.importer} imports {imp.target} from a higher layer (line {imp.line})")
    out.extend(client_breaches(root))
    return sorted(set(out))


def client_breaches(root: Path) -> Iterator[str]:
    """Every import in client/microclear_client of a module its distribution does not install."""
    allowed = CLIENT_DEPENDENCIES | sys.stdlib_module_names | {"microclear_client"}
    for path in sorted((root / "client" / "microclear_client").rglob("*.py")):
        name = ".".join(path.relative_to(root / "client").with_suffix("").parts)
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
            if isinstance(node, ast.Import):
                tops = [a.name.split(".")[0] for a in node.names]
            elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
                tops = [node.module.split(".")[0]]
            else:
                continue
            for top in tops:
                if top not in allowed and top != "__future__":
                    yield f"client: {name} imports {top}, which microclear-client does not install (line {node.lineno})"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=Path(__file__).resolve().parents[1])
    args = parser.parse_args(argv)
    found = breaches(args.root)
    for line in found:
        print(line)
    if not found:
        print("import graph: no circle in solver/, no upward import in service/, the client on its own")
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main())
