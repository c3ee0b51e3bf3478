"""The code's shape a reader can hold, measured with ``ast`` on vsplan/'s sources: no function longer than 80
lines outside the compiled kernels (``_kernels.py`` files), no module basename twice (``__init__.py`` and
``_kernels.py`` excepted), no docstring longer than 60 lines.

A function's length is its body's lines without its docstring: from the first statement after it to the
function's last line (nested functions count in their parent too)."""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "vsplan"
MAX_FUNCTION_LINES = 80
MAX_DOCSTRING_LINES = 60
SHARED_BASENAMES = {"__init__.py", "_kernels.py"}


def _sources() -> list[Path]:
    return sorted(PACKAGE.rglob("*.py"))


def _tree(path: Path) -> ast.Module:
    return ast.parse(path.read_text(), filename=str(path))


def function_lengths(path: Path) -> list[tuple[str, int, int]]:
    """``(qualified name, first line, body lines without the docstring)`` of every function in ``path``."""
    out: list[tuple[str, int, int]] = []

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef):
                body = child.body[1:] if ast.get_docstring(child) is not None else child.body
                if body:
                    out.append((prefix + child.name, child.lineno, child.end_lineno - body[0].lineno + 1))
                visit(child, f"{prefix}{child.name}.")
            elif isinstance(child, ast.ClassDef):
                visit(child, f"{prefix}{child.name}.")

    visit(_tree(path), "")
    return out


def docstring_lengths(path: Path) -> list[tuple[str, int]]:
    """``(name, lines)`` of the module's and every class's and function's docstring in ``path``."""
    out = []
    for node in ast.walk(_tree(path)):
        if isinstance(node, ast.Module | ast.ClassDef | ast.FunctionDef | ast.AsyncFunctionDef):
            doc = ast.get_docstring(node, clean=True)
            if doc is not None:
                out.append((getattr(node, "name", "<module>"), len(doc.splitlines())))
    return out


def test_the_measure_counts_a_body_without_its_docstring(tmp_path):
    src = tmp_path / "m.py"
    src.write_text(
        'def f():\n    """Doc\n\n    more.\n    """\n    a = 1\n    return a\n\n\nclass C:\n'
        "    def g(self):\n        pass\n"
    )
    assert function_lengths(src) == [("f", 1, 2), ("C.g", 11, 1)]
    assert docstring_lengths(src) == [("f", 3)]


def test_no_function_longer_than_80_lines_outside_the_kernels():
    long = [
        f"{p.relative_to(ROOT)}:{line} {name} ({n} lines)"
        for p in _sources()
        if p.name != "_kernels.py"
        for name, line, n in function_lengths(p)
        if n > MAX_FUNCTION_LINES
    ]
    assert long == [], "split these functions:\n" + "\n".join(long)


def test_no_module_basename_twice():
    where: dict[str, list[str]] = defaultdict(list)
    for p in _sources():
        if p.name not in SHARED_BASENAMES:
            where[p.name].append(str(p.relative_to(ROOT)))
    twice = {name: paths for name, paths in where.items() if len(paths) > 1}
    assert twice == {}, twice


def test_no_docstring_longer_than_60_lines():
    long = [
        f"{p.relative_to(ROOT)} {name} ({n} lines)"
        for p in _sources()
        for name, n in docstring_lengths(p)
        if n > MAX_DOCSTRING_LINES
    ]
    assert long == [], "shorten these docstrings (history goes to docs/DESIGN.md or CHANGELOG.md):\n" + "\n".join(long)
