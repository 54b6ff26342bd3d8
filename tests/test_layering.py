"""The layering of the code (issue 15 item 6): the library ``sfmcal`` never imports the application
``pipeline``, and no module imports another that imports it back (directly or round a longer
loop) — at module level or inside a function: found by reading every module's syntax tree, so an
import that the tests never execute still counts."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def imported_modules(path: Path) -> set[str]:
    """Every module name ``path``'s code imports (absolute names; relative imports resolved)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = ".".join(path.relative_to(ROOT).with_suffix("").parts[:-1])
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                if node.module:
                    names.add(".".join(base + [node.module]))
                else:  # from . import name: a module of the package (or a name in its __init__)
                    names |= {".".join(base + [a.name]) for a in node.names}
            elif node.module:
                names.add(node.module)
    return names


def test_the_reader_sees_function_level_and_relative_imports(tmp_path):
    probe = ROOT / "sfmcal" / "_layering_probe_test_only.py"
    probe.write_text("def f():\n    from pipeline.run import x\n    from . import linalg\n", encoding="utf-8")
    try:
        assert {"pipeline.run", "sfmcal.linalg"} <= imported_modules(probe)
    finally:
        probe.unlink()


def test_the_library_never_imports_the_application():
    offenders = {str(p.relative_to(ROOT)): sorted(m for m in imported_modules(p) if m.split(".")[0] == "pipeline")
                 for p in sorted((ROOT / "sfmcal").rglob("*.py"))}
    offenders = {k: v for k, v in offenders.items() if v}
    assert not offenders, offenders


def import_graph() -> dict[str, set[str]]:
    """{module: the project's modules it imports} over sfmcal/ and pipeline/ (a name imported from
    a module counts as that module; a package's __init__ is the package)."""
    mods = {}
    for pkg in ("sfmcal", "pipeline"):
        for p in (ROOT / pkg).rglob("*.py"):
            parts = p.relative_to(ROOT).with_suffix("").parts
            mods[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = p
    graph = {}
    for m, p in mods.items():
        deps = set()
        for d in imported_modules(p):
            parts = d.split(".")
            while parts and ".".join(parts) not in mods:
                parts = parts[:-1]
            if parts and ".".join(parts) != m:
                deps.add(".".join(parts))
        graph[m] = deps
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_cycle_finder_finds_a_loop():
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycles():
    assert cycles(import_graph()) == []
