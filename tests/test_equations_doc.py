"""docs/equations.md names, for every equation of the paper, functions that exist and cite it."""

import importlib
import re
from pathlib import Path

import pytest

DOC = Path(__file__).resolve().parents[1] / "docs" / "equations.md"
LINE = re.compile(r"^- Eq\. \((\d+)\)(?:-\((\d+)\))?")
NAME = re.compile(r"`(vsplan(?:\.\w+)+)`")


def resolve(dotted: str):
    """The object named ``dotted`` (module path, then attributes)."""
    parts = dotted.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        for attr in parts[i:]:
            obj = getattr(obj, attr)
        return obj
    raise ImportError(dotted)


def rows():
    out = []
    for line in DOC.read_text().splitlines():
        m = LINE.match(line)
        if m:
            eqs = list(range(int(m.group(1)), int(m.group(2) or m.group(1)) + 1))
            out.append((eqs, NAME.findall(line)))
    return out


def test_every_equation_has_a_line():
    covered = {e for eqs, _ in rows() for e in eqs}
    assert covered == set(range(1, 17))


@pytest.mark.parametrize(("eqs", "names"), rows(), ids=lambda x: str(x))
def test_listed_functions_exist(eqs, names):
    assert names
    for name in names:
        obj = resolve(name)
        assert callable(obj), name
        assert obj.__doc__, f"{name} has no docstring"


def test_first_function_of_each_line_cites_its_equation():
    """The line's main function names its equation number in its docstring (Eq. (n), or its module's)."""
    for eqs, names in rows():
        obj = resolve(names[0])
        doc = obj.__doc__ + (importlib.import_module(obj.__module__).__doc__ or "")
        cited = {int(n) for n in re.findall(r"Eq\. ?\(?(\d+)", doc)} | {int(n) for n in re.findall(r"\((\d+)\)", doc)}
        assert cited & set(eqs), f"{names[0]} does not cite Eq. {eqs}"
