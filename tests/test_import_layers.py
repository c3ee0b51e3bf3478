"""The import graph of ``vsplan/``, built from the sources with ``ast``: no cycle, no upward import.

Layers (docs/DESIGN.md, "Layers"), lowest first; a module may import its own layer and the ones below::

    0 base      _types, errors, _numba (the compiled kernels' cache)
    1 math      geometry, camera, homography, scenarios, estimates
    2 math      planning, control, kinematics (URDF chains, numpy)
    3 settings  config (pydantic models of the TOML files, the defaults of the layers above), plant (interface)
    4 world     vision, sim, robot_models (URDF assets)
    5 loop      servo (plant interface, loop, projection plant, faults)
    6 methods   methods (registry), experiment (one closed-loop run on the simulator)
    7 glue      stages, sweep
    8 edge      cli, __main__, config_doc

``logging`` (MCAP) stands aside: it may import layers 0-1 and is imported by stages, sweep and cli only.
Every import counts, also those inside functions (they run too).
"""

from __future__ import annotations

import ast
import io
import pkgutil
import tokenize
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1] / "vsplan"

LAYERS: list[tuple[str, ...]] = [
    ("vsplan", "vsplan._types", "vsplan.errors", "vsplan._numba"),
    ("vsplan.geometry", "vsplan.camera", "vsplan.homography", "vsplan.cases", "vsplan.estimates"),
    ("vsplan.planning", "vsplan.control", "vsplan.kinematics"),
    ("vsplan.config", "vsplan.plant", "vsplan.teach"),
    ("vsplan.vision", "vsplan.sim", "vsplan.robot_models"),
    ("vsplan.servo",),
    ("vsplan.methods", "vsplan.experiment"),
    ("vsplan.stages", "vsplan.sweep"),
    ("vsplan.cli", "vsplan.__main__", "vsplan.config_doc"),
]
LOGGING = "vsplan.logging"
LOGGING_USERS = ("vsplan.stages", "vsplan.sweep", "vsplan.cli")
LOGGING_MAY_IMPORT = 1  # the highest layer logging may import


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def import_graph() -> dict[str, set[str]]:
    """``module -> vsplan modules it imports`` (``from pkg import sub`` counts as importing ``pkg.sub``)."""
    files = {module_name(p): p for p in ROOT.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for mod, path in files.items():
        deps: set[str] = set()
        is_pkg = path.name == "__init__.py"
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                deps.update(a.name for a in node.names if a.name.startswith("vsplan"))
            elif isinstance(node, ast.ImportFrom):
                if node.level:  # relative import
                    base = mod.split(".") if is_pkg else mod.split(".")[:-1]
                    base = base[: len(base) - (node.level - 1)]
                    target = ".".join(base + ([node.module] if node.module else []))
                else:
                    target = node.module or ""
                if not target.startswith("vsplan"):
                    continue
                for a in node.names:
                    sub = f"{target}.{a.name}"
                    deps.add(sub if sub in files else target)
        deps.discard(mod)
        graph[mod] = {d for d in deps if d in files}
    return graph


def layer_of(mod: str) -> int | None:
    best: tuple[int, int] | None = None  # (prefix length, layer)
    for i, names in enumerate(LAYERS):
        for name in names:
            if mod == name or mod.startswith(name + "."):
                if name == "vsplan" and mod != "vsplan":
                    continue
                if best is None or len(name) > best[0]:
                    best = (len(name), i)
    return None if best is None else best[1]


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for d in sorted(graph.get(m, ())):
            if state.get(d) == 1:
                return stack[stack.index(d) :] + [d]
            if d not in state:
                found = visit(d)
                if found:
                    return found
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state:
            found = visit(m)
            if found:
                return found
    return None


def modules_by_finder() -> set[str]:
    """vsplan's modules as the import system's finders list them (``pkgutil``, not the graph's ``rglob``)."""
    found = {"vsplan"}

    def walk(path: Path, prefix: str) -> None:
        for info in pkgutil.iter_modules([str(path)], prefix):
            found.add(info.name)
            if info.ispkg:
                walk(path / info.name.rpartition(".")[2], info.name + ".")

    walk(ROOT, "vsplan.")
    return found


def _dotted(toks: list[tokenize.TokenInfo], i: int) -> tuple[str, int]:
    """The dotted name starting at ``toks[i]`` and the index after it."""
    parts = [toks[i].string]
    i += 1
    while i + 1 < len(toks) and toks[i].string == "." and toks[i + 1].type == tokenize.NAME:
        parts.append(toks[i + 1].string)
        i += 2
    return ".".join(parts), i


def imports_by_tokens(path: Path, modules: set[str]) -> set[str]:
    """The vsplan modules the import statements of ``path`` name, read token by token (not with ``ast``).

    ``import a.b [as c], ...`` names ``a.b``; ``from a import x, ...`` names ``a.x`` where that is a module,
    else ``a`` (also for ``*``). Strings and comments are single tokens, so an import written in a docstring does not count.
    """
    toks = [t for t in tokenize.generate_tokens(io.StringIO(path.read_text()).readline)
            if t.type in (tokenize.NAME, tokenize.OP, tokenize.NEWLINE)]  # fmt: skip
    out: set[str] = set()
    i = 0
    while i < len(toks):
        word = toks[i].string
        if word == "from" and i + 1 < len(toks) and toks[i + 1].type == tokenize.NAME:
            base, i = _dotted(toks, i + 1)
            if i < len(toks) and toks[i].string == "import":  # not `raise X from Y` / `yield from g`
                i += 1
                while i < len(toks) and toks[i].type != tokenize.NEWLINE and toks[i].string != ";":
                    t = toks[i]
                    if t.string == "*":
                        out.add(base)
                    elif t.type == tokenize.NAME and t.string != "as" and toks[i - 1].string != "as":
                        out.add(f"{base}.{t.string}" if f"{base}.{t.string}" in modules else base)
                    i += 1
            continue
        if word == "import":
            i += 1
            while i < len(toks) and toks[i].type == tokenize.NAME:
                name, i = _dotted(toks, i)
                out.add(name)
                if i < len(toks) and toks[i].string == "as":
                    i += 2
                if i < len(toks) and toks[i].string == ",":
                    i += 1
            continue
        i += 1
    return {m for m in out if m in modules}


def test_the_graph_is_built_from_every_module():
    """Every module the finders see is a node, and the edges are the import statements read token by token."""
    g = import_graph()
    modules = modules_by_finder()
    assert set(g) == modules and len(modules) > 90  # measured: 100 modules
    by_tokens = {}
    for mod in modules:
        path = ROOT.parent.joinpath(*mod.split("."))
        path = path / "__init__.py" if path.is_dir() else path.with_suffix(".py")
        by_tokens[mod] = imports_by_tokens(path, modules) - {mod}
    assert g == by_tokens, {m: (g[m] ^ by_tokens[m]) for m in g if g[m] != by_tokens[m]}
    assert sum(map(len, g.values())) > 300  # measured: 448 edges (function-level imports included)
    assert "vsplan.planning.core" in g["vsplan.planning.known"]
    assert "vsplan.methods" in g["vsplan.sweep.trial"]
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]  # the detector works


def test_no_import_cycle():
    cycle = find_cycle(import_graph())
    assert cycle is None, " -> ".join(cycle or [])


def test_every_module_has_a_layer():
    missing = [m for m in import_graph() if layer_of(m) is None and not m.startswith(LOGGING)]
    assert not missing, missing


def test_no_upward_import():
    bad = []
    for mod, deps in import_graph().items():
        if mod.startswith(LOGGING):
            for d in deps:
                if not d.startswith(LOGGING) and (layer_of(d) or 0) > LOGGING_MAY_IMPORT:
                    bad.append(f"{mod} -> {d}")
            continue
        lm = layer_of(mod)
        for d in deps:
            if d.startswith(LOGGING):
                if not mod.startswith(LOGGING_USERS):
                    bad.append(f"{mod} -> {d} (logging is for stages, sweep and cli)")
            elif (layer_of(d) or 0) > (lm or 0):
                bad.append(f"{mod} (layer {lm}) -> {d} (layer {layer_of(d)})")
    assert not bad, "\n".join(sorted(bad))


def test_the_math_imports_neither_pybullet_nor_mcap():
    for path in ROOT.rglob("*.py"):
        mod = module_name(path)
        if (layer_of(mod) or 0) > 3 or mod.startswith(LOGGING):
            continue
        tree = ast.parse(path.read_text())
        names = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
        names |= {n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
        assert not {n for n in names if n.split(".")[0] in ("pybullet", "mcap", "pybullet_data")}, mod
