"""The compiled kernels' on-disk cache follows every source it depends on (vsplan/_numba.py).

numba's ``cache=True`` alone keys a function's cached machine code on its own file only: with the same two
modules as below but without ``key_cache_on_sources``, the edited dependency was ignored (measured: the
second process printed the old value, 1, from the cache).
"""

from __future__ import annotations

import ast
import importlib
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

import vsplan

PLANNING = Path(vsplan.__file__).parent / "planning"

LEAF = """
import sys
from vsplan._numba import kernel_jit, key_cache_on_sources


@kernel_jit
def f():
    return {value}


key_cache_on_sources(sys.modules[__name__], [])
"""

TOP = """
import sys
from vsplan._numba import kernel_jit, key_cache_on_sources
from kpkg import leaf


@kernel_jit
def g():
    return leaf.f() + 0


key_cache_on_sources(sys.modules[__name__], [leaf])
"""

PROBE = "import kpkg.top as t; v = t.g(); print(v, sum(t.g.stats.cache_hits.values()))"


def _run(root: Path) -> tuple[int, int]:
    env = {**os.environ, "PYTHONPATH": str(root), "NUMBA_CACHE_DIR": str(root / "numba_cache")}
    out = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True, env=env, check=True)
    value, hits = out.stdout.split()
    return int(value), int(hits)


def test_an_edited_dependency_is_compiled_afresh_and_an_unchanged_one_is_loaded(tmp_path):
    pkg = tmp_path / "kpkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "leaf.py").write_text(textwrap.dedent(LEAF.format(value=1)))
    (pkg / "top.py").write_text(textwrap.dedent(TOP))
    assert _run(tmp_path) == (1, 0)  # compiled, then cached
    assert _run(tmp_path) == (1, 1)  # a fresh process loads the cached machine code
    (pkg / "leaf.py").write_text(textwrap.dedent(LEAF.format(value=2)))  # top.py untouched
    assert _run(tmp_path) == (2, 0)  # the edit is seen: compiled afresh, not the stale cache
    assert _run(tmp_path) == (2, 1)


def _kernel_modules() -> list[str]:
    """Modules of vsplan/planning, vsplan/control and vsplan/servo that compile functions with ``kernel_jit``."""
    return sorted(
        f"vsplan.{p.parent.name}.{p.stem}" for d in (PLANNING, PLANNING.parent / "control", PLANNING.parent / "servo")
        for p in d.glob("*.py")
        if p.stem != "_kernel_cache" and "kernel_jit" in p.read_text()
    )  # fmt: skip


def test_the_planner_control_and_plant_kernels_are_the_kernel_modules():
    assert _kernel_modules() == [
        "vsplan.control._kernels", "vsplan.planning._joint_limit_kernels", "vsplan.planning._kernels",
        "vsplan.planning._occlusion_kernels", "vsplan.planning._search_kernels", "vsplan.planning._so3_kernels", "vsplan.servo._kernels",
    ]  # fmt: skip


@pytest.mark.parametrize("name", _kernel_modules())
def test_each_kernel_module_keys_its_cache_on_everything_it_imports(name):
    """Every vsplan module a kernel module imports (its njit callees and the constants it compiles in) is among
    the sources its cache is keyed on, and every compiled function of the module carries that key."""
    pytest.importorskip("numba")
    from numba.core.dispatcher import Dispatcher

    mod = importlib.import_module(name)
    sources = set(mod.__kernel_sources__)
    files = set()
    for node in ast.walk(ast.parse(Path(mod.__file__).read_text())):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("vsplan"):
            for a in node.names:  # ``from pkg import module`` or ``from module import name``
                sub = getattr(importlib.import_module(node.module), a.name)
                files.add(getattr(sub, "__file__", None) or importlib.import_module(node.module).__file__)
        elif isinstance(node, ast.Import):
            files.update(importlib.import_module(a.name).__file__ for a in node.names if a.name.startswith("vsplan"))
    assert files and files <= sources, sorted(files - sources)
    assert str(Path(mod.__file__)) in sources
    stamps = {d._cache._cache_file._source_stamp for d in vars(mod).values()
              if isinstance(d, Dispatcher) and d.py_func.__module__ == name}  # fmt: skip
    assert stamps == {("vsplan-kernel-sources", mod.__kernel_sources_sha256__)}
