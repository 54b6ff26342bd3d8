"""No function in sfmcal/ or pipeline/ is longer than 60 lines without a stated reason (issue 15, item 5).

A function may be longer when the line just before its ``def`` (or before its first decorator)
is a comment, or the first line of its docstring holds a note, of the form ``long function: <why>``.
Otherwise it must be split into named steps. The functions still being split in issue 15 are
listed in :data:`BEING_SPLIT` with who splits them; an entry must go when its function has been
split (the test fails on an entry whose function is no longer long), so the list only shrinks.
"""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("sfmcal", "pipeline")
MAX_LINES = 60
REASON = re.compile(r"long function:\s*\S", re.IGNORECASE)

#: (file, qualified name) -> who is splitting it (issue 15, item 5); delete an entry once split
BEING_SPLIT: dict[tuple[str, str], str] = {}  # none left


def _functions(tree: ast.Module):
    """(qualified name, node) of every function and method, nested ones included."""
    stack: list[tuple[str, ast.AST]] = [("", tree)]
    while stack:
        prefix, node = stack.pop()
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                name = f"{prefix}{child.name}"
                if not isinstance(child, ast.ClassDef):
                    yield name, child
                stack.append((f"{name}.", child))
            else:
                stack.append((prefix, child))


def _has_reason(node: ast.FunctionDef, lines: list[str]) -> bool:
    """Whether the line before the def (or its decorators) or the docstring's first line says why."""
    first = min([node.lineno] + [d.lineno for d in node.decorator_list])
    before = lines[first - 2].strip() if first >= 2 else ""
    if before.startswith("#") and REASON.search(before):
        return True
    doc = ast.get_docstring(node, clean=False)
    return bool(doc) and bool(REASON.search(doc.strip().splitlines()[0]))


def long_functions(root: Path = ROOT) -> dict[tuple[str, str], int]:
    """(file relative to root, qualified name) -> lines of every function over MAX_LINES lines
    (from ``def`` to its last line) that does not say why it is long."""
    out = {}
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            text = path.read_text(encoding="utf-8")
            lines = text.splitlines()
            for name, node in _functions(ast.parse(text, filename=str(path))):
                n = node.end_lineno - node.lineno + 1
                if n > MAX_LINES and not _has_reason(node, lines):
                    out[(path.relative_to(root).as_posix(), name)] = n
    return out


def test_no_function_over_60_lines_without_a_reason():
    found = long_functions()
    unexpected = {k: n for k, n in found.items() if k not in BEING_SPLIT}
    assert not unexpected, (
        "functions over 60 lines: split them into named steps, or put a comment "
        "'# long function: <why>' on the line before the def: "
        + ", ".join(f"{f}:{name} ({n} lines)" for (f, name), n in sorted(unexpected.items())))


def test_the_list_of_functions_being_split_only_shrinks():
    found = long_functions()
    done = sorted(k for k in BEING_SPLIT if k not in found)
    assert not done, ("split (or gone) and still listed in BEING_SPLIT, delete: "
                      + ", ".join(f"{f}:{name}" for f, name in done))


@pytest.mark.parametrize("marker", ["comment", "docstring", "none"])
def test_a_long_function_passes_only_with_its_reason(tmp_path, marker):
    body = "".join(f"    x{i} = {i}\n" for i in range(MAX_LINES))
    before = "# long function: one formula of the paper, step by step\n" if marker == "comment" else ""
    doc = '    """Long function: the steps share twenty locals."""\n' if marker == "docstring" else ""
    (tmp_path / "sfmcal").mkdir()
    (tmp_path / "pipeline").mkdir()
    (tmp_path / "sfmcal" / "m.py").write_text(
        f"class C:\n    def short(self):\n        return 1\n\n\n{before}@register\ndef f():\n{doc}{body}"
        "    def inner():\n        return 0\n    return inner\n", encoding="utf-8")
    found = long_functions(tmp_path)
    if marker == "none":
        assert found == {("sfmcal/m.py", "f"): MAX_LINES + 4}
    else:
        assert found == {}
