"""The house rules of docs/architecture.md, checked on the source: imports flow one way (no circles,
no lower layer importing a higher one), one process pool, rooms of a readable size, lint clean."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "ltdata"
MAX_MODULE_LINES = 500
MAX_FUNCTION_LINES = 60

# Lower layers first: a module may import its own layer and the ones before it, never a later one.
LAYERS = [
    {"errors", "schema", "ids", "locks", "extras", "progress", "_lazy", "workspace", "stats", "config", "executor",
     "video", "store", "frames", "files", "overrides"},
    {"sources", "sync", "labels"},
    {"formats"},
    {"stages"},
    {"policy", "sim"},
    {"load", "load_torch", "load_ray", "robot", "web", "annotate", "demo"},
]
LAYER_OF = {name: i for i, names in enumerate(LAYERS) for name in names}


def _modules() -> dict[str, Path]:
    out = {}
    for path in PACKAGE.rglob("*.py"):
        parts = path.relative_to(REPO).with_suffix("").parts
        out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


MODULES = _modules()


def _imported(name: str) -> set[str]:
    """ltdata modules `name` imports anywhere (functions included, TYPE_CHECKING blocks not)."""
    path = MODULES[name]
    package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
    found: set[str] = set()
    tree = ast.parse(path.read_text())
    type_only = {id(n) for top in ast.walk(tree) if isinstance(top, ast.If) and "TYPE_CHECKING" in ast.unparse(top.test)
                 for stmt in top.body for n in ast.walk(stmt)}  # what only type checkers see
    for node in ast.walk(tree):
        if id(node) in type_only:
            continue
        if isinstance(node, ast.Import):
            candidates = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(up + ([node.module] if node.module else []))
            candidates = [f"{base}.{a.name}" for a in node.names] + [base]
        else:
            continue
        for c in candidates:
            while c and c not in MODULES and "." in c:
                c = c.rsplit(".", 1)[0]
            if c in MODULES and c != name and not c.startswith(name + "."):
                found.add(c)
    return found


GRAPH = {name: _imported(name) for name in MODULES}


def _layer(module: str) -> int | None:
    parts = module.split(".")
    return LAYER_OF.get(parts[1]) if len(parts) > 1 else None


def test_every_top_level_module_has_a_layer():
    tops = {m.split(".")[1] for m in MODULES if m.count(".") >= 1}
    assert tops <= set(LAYER_OF), f"add {sorted(tops - set(LAYER_OF))} to LAYERS (and docs/architecture.md)"


def test_no_lower_layer_imports_a_higher_one():
    bad = [f"{m} -> {d}" for m, deps in GRAPH.items() for d in deps
           if _layer(m) is not None and _layer(d) is not None and _layer(d) > _layer(m)]
    assert not bad, "\n".join(bad)


def test_the_import_graph_has_no_circles():
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    circles = []

    def visit(v: str) -> None:  # Tarjan's strongly connected components
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in GRAPH[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while (w := stack.pop()) != v:
                comp.append(w)
            if comp:
                circles.append(sorted([v, *comp]))

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10_000))
    for v in GRAPH:
        if v not in index:
            visit(v)
    assert not circles, circles


def test_ltdata_never_imports_the_cli():
    assert not [m for m, deps in GRAPH.items() for d in deps if d.startswith("ltdata_cli")]
    for path in MODULES.values():
        assert "ltdata_cli" not in path.read_text(), path


def test_one_process_pool():
    pools = ("ProcessPoolExecutor", "import multiprocessing", "from multiprocessing")
    users = [p for p in MODULES.values() if "executor" not in p.parts and any(s in p.read_text() for s in pools)]
    assert not users, f"worker processes outside ltdata/executor/: {users}"


def _functions(path: Path):
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            yield node.name, node.lineno, node.end_lineno - node.lineno + 1


@pytest.mark.parametrize("root", ["ltdata", "cli"])
def test_rooms_of_a_readable_size(root):
    files = sorted((REPO / root).rglob("*.py"))
    big_modules = [f"{p}: {n}" for p in files if (n := len(p.read_text().splitlines())) > MAX_MODULE_LINES]
    long_functions = [f"{p}:{line} {name}: {n}" for p in files for name, line, n in _functions(p)
                      if n > MAX_FUNCTION_LINES]
    assert not big_modules and not long_functions, "\n".join(big_modules + long_functions)


def test_lint_clean():
    proc = subprocess.run([sys.executable, "-m", "ruff", "check", "--no-cache", str(REPO)], capture_output=True,
                          text=True)
    assert proc.returncode == 0, proc.stdout[-4000:] + proc.stderr[-2000:]
