"""No import cycles between the files of ``src/sawam``.

The module graph is read with ``ast`` (nothing is imported or executed): every ``import`` and ``from ... import``
anywhere in a file, at the top or inside a function, is an edge from that file to each ``sawam`` file it names
(``from pkg import sub`` names ``pkg/__init__.py`` and ``pkg/sub.py``). Dynamic imports (``importlib.import_module``
in the packages' lazy ``__getattr__``) are not edges. A cycle is a strongly connected component of two or more
files; each is reported with its edges and their line numbers.
"""
from __future__ import annotations

import ast
from pathlib import Path

SRC = Path(__file__).resolve().parents[1] / "src"

# Cycles that remain in files this redesign could not change, each named, as the frozenset of its modules.
# Empty: every cycle found before (sawam.cli <-> sawam.train.cli / sawam.data.cache_cli through the private
# _parse_overrides, sawam.data.hdf5 <-> sawam.data.hdf5_write) is gone. A new cycle fails the test; so does a
# listed one that no longer exists (remove it from here).
KNOWN_CYCLES: dict[str, frozenset[str]] = {}


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _base(module: str, is_package: bool, level: int, name: str | None) -> str:
    """The absolute module a ``from`` import of ``level`` dots names, seen from ``module``."""
    if level == 0:
        return name or ""
    package = module.split(".") if is_package else module.split(".")[:-1]
    package = package[:len(package) - (level - 1)]
    return ".".join(package + ([name] if name else []))


def _named(node: ast.AST, module: str, is_package: bool) -> list[str]:
    """Dotted names an import node may load: for ``from X import a, b`` X, X.a and X.b."""
    if isinstance(node, ast.Import):
        return [alias.name for alias in node.names]
    if isinstance(node, ast.ImportFrom):
        base = _base(module, is_package, node.level, node.module)
        return [base, *(f"{base}.{alias.name}" for alias in node.names if alias.name != "*")]
    return []


def _deepest_file(name: str, modules: set[str]) -> str | None:
    """``a.b.c`` -> the longest prefix that is a file of the tree (``a.b.c``, else ``a.b``, ...)."""
    while name:
        if name in modules:
            return name
        name = name.rpartition(".")[0]
    return None


def import_graph(root: Path, package: str = "sawam") -> dict[str, dict[str, int]]:
    """``{module: {imported module: first line}}`` for every ``.py`` file under ``root/package``."""
    files = {module_name(p, root): p for p in sorted((root / package).rglob("*.py"))}
    graph: dict[str, dict[str, int]] = {}
    for mod, path in files.items():
        edges: dict[str, int] = {}
        is_package = path.name == "__init__.py"
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            for name in _named(node, mod, is_package):
                target = _deepest_file(name, set(files))
                if target is not None and target != mod and target.split(".")[0] == package:
                    edges.setdefault(target, node.lineno)
        graph[mod] = edges
    return graph


def cycles(graph: dict[str, dict[str, int]]) -> list[frozenset[str]]:
    """The strongly connected components of two or more modules (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[frozenset[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, {}):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.add(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(frozenset(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def describe(component: frozenset[str], graph: dict[str, dict[str, int]]) -> str:
    return "; ".join(f"{a} -> {b} (line {graph[a][b]})" for a in sorted(component) for b in sorted(graph[a])
                     if b in component)


def _write(root: Path, files: dict[str, str]) -> None:
    for rel, text in files.items():
        path = root / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)


def test_the_graph_reads_every_kind_of_import_and_finds_cycles(tmp_path):
    """A made-up package: top-level, function-level, relative, package and submodule imports all become edges,
    and the two cycles in it are found (one of them only through a function-level import)."""
    _write(tmp_path, {
        "pkg/__init__.py": "",
        "pkg/a.py": "from . import b\nimport os\n",
        "pkg/b.py": "def f():\n    from .sub import c\n",
        "pkg/sub/__init__.py": "from .c import X\n",
        "pkg/sub/c.py": "X = 1\ndef g():\n    import pkg.a\n",
        "pkg/d.py": "from pkg.sub.c import X\nfrom .e import *\n",
        "pkg/e.py": "from . import d\n",
        "pkg/f.py": "import pkg.nothing_here\n",
    })
    graph = import_graph(tmp_path, "pkg")
    assert graph["pkg.a"] == {"pkg": 1, "pkg.b": 1}
    assert graph["pkg.b"] == {"pkg.sub": 2, "pkg.sub.c": 2}
    assert graph["pkg.sub"] == {"pkg.sub.c": 1}
    assert graph["pkg.sub.c"] == {"pkg.a": 3}
    assert graph["pkg.d"] == {"pkg.sub.c": 1, "pkg.e": 2}
    assert graph["pkg.e"] == {"pkg": 1, "pkg.d": 1}
    assert graph["pkg.f"] == {"pkg": 1}  # a name that is no file falls back to the package that holds it
    first = frozenset({"pkg.a", "pkg.b", "pkg.sub", "pkg.sub.c"})  # closed by pkg.sub.c's function-level import
    assert set(cycles(graph)) == {first, frozenset({"pkg.d", "pkg.e"})}
    assert "pkg.sub.c -> pkg.a (line 3)" in describe(first, graph)


def test_sawam_has_no_import_cycles_beyond_the_known_ones():
    graph = import_graph(SRC)
    assert {"sawam.cli", "sawam.train.builder", "sawam.data.hdf5"} <= set(graph)  # the tree was read
    found = cycles(graph)
    new = [c for c in found if c not in KNOWN_CYCLES.values()]
    assert not new, "import cycle(s) between files: " + " | ".join(describe(c, graph) for c in new)
    gone = sorted(name for name, c in KNOWN_CYCLES.items() if c not in found)
    assert not gone, f"KNOWN_CYCLES {gone} no longer exist: remove them from the list"


def test_the_layers_point_one_way():
    """The library never imports the command line: no module imports ``sawam.cli``, the demo / ablation
    pipeline is below both commands (``sawam.analysis.ablate`` imports ``sawam.pipeline``, not ``sawam.demo``),
    and ``sawam.train.builder`` imports no command module."""
    graph = import_graph(SRC)
    assert [m for m, edges in graph.items() if "sawam.cli" in edges] == []
    assert "sawam.demo" not in graph["sawam.analysis.ablate"] and "sawam.pipeline" in graph["sawam.analysis.ablate"]
    commands = {m for m in graph if m.endswith("cli")}
    assert commands & set(graph["sawam.train.builder"]) == set()
