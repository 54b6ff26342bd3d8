"""The layering of the code (issue 15 item 6, first half): the library ``sfmcal`` never imports the
application ``pipeline``, at module level or inside a function (found by reading every module's
syntax tree, so an import that is never executed by the tests still counts)."""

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
