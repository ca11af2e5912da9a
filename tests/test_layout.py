"""The layout rules of ``docs/design.md`` section 2, checked on the source: no import cycle (imports inside
functions count), no private name used across modules, and the chain never imports what sits beside it."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "lidar_fg"
#: io -> pipeline -> guarantee -> estimation -> sync -> integrity -> live -> report (and the core modules below them)
CHAIN = ("io", "pipeline", "guarantee", "estimation", "sync", "integrity", "live", "report")
#: beside the chain: they import it, it never imports them (the report, at its end, reads metrics)
BESIDE = ("metrics", "attacks", "calib", "sim", "bench", "cli", "demo")
READS_METRICS = ("report",)


def _module_name(path: Path, package: Path) -> str:
    parts = path.relative_to(package.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports(path: Path, package: Path, modules: set[str]) -> list[tuple[str, str, int]]:
    """(imported module, imported name or '', line) of every lidar_fg import in the file, anywhere in it."""
    name = _module_name(path, package)
    is_pkg = path.name == "__init__.py"
    out = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parts = name.split(".")[: len(name.split(".")) - node.level + (1 if is_pkg else 0)]
                base = ".".join(parts + ([base] if base else []))
            if not base.startswith("lidar_fg"):
                continue
            for a in node.names:
                sub = f"{base}.{a.name}"
                out.append((sub, "", node.lineno) if sub in modules else (base, a.name, node.lineno))
        elif isinstance(node, ast.Import):
            out += [(a.name, "", node.lineno) for a in node.names if a.name.startswith("lidar_fg")]
    return out


def import_graph(package: Path) -> dict[str, list[tuple[str, str, int]]]:
    files = {_module_name(p, package): p for p in package.rglob("*.py")}
    return {m: _imports(p, package, set(files)) for m, p in files.items()}


def find_cycle(graph: dict[str, list[tuple[str, str, int]]]) -> list[str] | None:
    """One import cycle (module names, first repeated at the end), or None."""
    edges = {m: sorted({t for t, _, _ in imps if t in graph and t != m}) for m, imps in graph.items()}
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for t in edges[m]:
            if state.get(t) == 1:
                return stack[stack.index(t):] + [t]
            if t not in state and (found := visit(t)):
                return found
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(edges):
        if m not in state and (found := visit(m)):
            return found
    return None


@pytest.fixture(scope="module")
def graph() -> dict[str, list[tuple[str, str, int]]]:
    return import_graph(PACKAGE)


def _part(module: str) -> str:
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def test_no_import_cycle(graph):
    cycle = find_cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle or [])


def test_no_private_names_across_modules(graph):
    bad = [f"{m}:{line} imports {name} from {t}" for m, imps in graph.items() for t, name, line in imps
           if name.startswith("_") and not name.startswith("__") and t != m]
    assert not bad, bad


def test_the_chain_never_imports_what_sits_beside_it(graph):
    bad = [f"{m}:{line} imports {t}" for m, imps in graph.items() for t, _, line in imps
           if _part(m) in CHAIN and _part(t) in BESIDE and not (_part(m) in READS_METRICS and _part(t) == "metrics")]
    assert not bad, bad


def test_the_chain_flows_one_way(graph):
    order = {p: i for i, p in enumerate(CHAIN)}
    bad = [f"{m}:{line} imports {t}" for m, imps in graph.items() for t, _, line in imps
           if _part(m) in order and _part(t) in order and order[_part(t)] > order[_part(m)]]
    assert not bad, bad


def test_the_checks_find_what_they_look_for(tmp_path):
    """A two-module cycle hidden inside a function, and a private name imported across modules, are found."""
    pkg = tmp_path / "lidar_fg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from lidar_fg.b import g, _h\n")
    (pkg / "b.py").write_text("def g():\n    from lidar_fg import a\n    return a\n\n\ndef _h():\n    pass\n")
    g = import_graph(pkg)
    assert g["lidar_fg.b"] == [("lidar_fg.a", "", 2)]
    assert find_cycle(g) in (["lidar_fg.a", "lidar_fg.b", "lidar_fg.a"], ["lidar_fg.b", "lidar_fg.a", "lidar_fg.b"])
    assert ("lidar_fg.b", "_h", 1) in g["lidar_fg.a"]
    (pkg / "b.py").write_text("def g():\n    pass\n")
    assert find_cycle(import_graph(pkg)) is None
