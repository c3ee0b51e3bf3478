"""Generate ``docs/config.md``, the configuration reference, from the pydantic models.

Run ``python -m vsplan.config_doc > docs/config.md`` (or ``python -m vsplan.config_doc --write``);
``tests/test_config_doc.py`` fails when the checked-in file is not what this prints. Every key is documented
once, in the model: its type and constraints from the annotation, its default from the field, its meaning
from the ``#:`` comment above it (or the class docstring's first paragraph for a section).
"""

from __future__ import annotations

import argparse
import inspect
import math
import re
import sys
import textwrap
import types
import typing
from pathlib import Path
from typing import Any, Literal, get_args, get_origin

from pydantic import BaseModel

from vsplan.config import ExperimentConfig
from vsplan.sweep.sweep_config import SweepConfig

DOC_PATH = Path(__file__).resolve().parents[1] / "docs" / "config.md"


def field_comments(cls: type[BaseModel]) -> dict[str, str]:
    """``field -> text`` of the ``#:`` comments above (or after) each field in ``cls``'s source and its bases'."""
    out: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not (isinstance(klass, type) and issubclass(klass, BaseModel)) or klass is BaseModel:
            continue
        try:
            lines = inspect.getsource(klass).splitlines()
        except (OSError, TypeError):
            continue
        pending: list[str] = []
        for line in lines:
            s = line.strip()
            if s.startswith("#:"):
                pending.append(s[2:].strip())
                continue
            m = re.match(r"^    ([a-z_][a-z0-9_]*)\s*:", line)
            if m:
                trailing = re.search(r"#:\s*(.*)$", line)
                text = " ".join(pending + ([trailing.group(1)] if trailing else []))
                if text:
                    out[m.group(1)] = text
            if s and not s.startswith("#"):
                pending = []
    return out


def _constraints(metadata: list[Any]) -> str:
    parts = []
    for c in metadata:
        for attr, sym in (("gt", ">"), ("ge", ">="), ("lt", "<"), ("le", "<=")):
            v = getattr(c, attr, None)
            if v is not None:
                parts.append(f"{sym} {v:g}" if isinstance(v, float | int) else f"{sym} {v}")
    return ", ".join(parts)


def type_name(annotation: Any) -> str:
    """A short readable name of a field's type."""
    origin = get_origin(annotation)
    if origin is typing.Annotated:
        base, *meta = get_args(annotation)
        inner = type_name(base)
        if getattr(base, "__name__", "") in ("_Dist", "_IntDist"):
            return inner
        flat = []
        for m in meta:
            flat.extend(getattr(m, "metadata", [m]))
        c = _constraints(flat)
        return f"{inner} ({c})" if c else inner
    if origin is Literal:
        return " \\| ".join(f'`"{a}"`' if isinstance(a, str) else f"`{a}`" for a in get_args(annotation))
    if origin in (typing.Union, types.UnionType):
        args = [a for a in get_args(annotation) if a is not type(None)]
        name = " or ".join(type_name(a) for a in args)
        return f"{name}, optional" if len(args) < len(get_args(annotation)) else name
    if origin in (list, tuple):
        args = get_args(annotation)
        if origin is tuple and args and args[-1] is not Ellipsis:
            return f"[{', '.join(type_name(a) for a in args)}]"
        return f"list of {type_name(args[0])}" if args else "list"
    name = getattr(annotation, "__name__", str(annotation))
    return {"_Dist": "number or distribution", "_IntDist": "integer or distribution", "float": "number",
            "int": "integer", "bool": "boolean", "str": "string"}.get(name, name)  # fmt: skip


def _default(field: Any) -> str:
    if field.default_factory is not None:
        value = field.default_factory()
    else:
        value = field.default
    if isinstance(value, BaseModel):
        dumped = value.model_dump()
        if set(dumped) == {"value", "range", "levels"}:
            value = dumped["value"]
        else:
            return "(table)"
    if value is None:
        return "--"
    if isinstance(value, float) and math.isfinite(value):
        return f"`{value:g}`"
    if isinstance(value, bool):
        return f"`{str(value).lower()}`"
    if isinstance(value, str):
        return f'`"{value}"`'
    if isinstance(value, list | tuple):
        return "`[" + ", ".join(f'"{v}"' if isinstance(v, str) else f"{v:g}" for v in value) + "]`"
    return f"`{value}`"


def _section_model(annotation: Any) -> type[BaseModel] | None:
    """The model of a sub-table (a distribution is a value, not a table)."""
    if isinstance(annotation, type) and issubclass(annotation, BaseModel) and not hasattr(annotation, "sample"):
        return annotation
    return None


def _rst(text: str) -> str:
    """Sphinx roles and double backquotes as markdown."""
    text = re.sub(r":[a-z]+:`~?([^`]+)`", r"`\1`", text)
    return text.replace("``", "`")


def _intro(cls: type[BaseModel]) -> str:
    doc = inspect.getdoc(cls) or ""
    return _rst(textwrap.dedent(doc.split("\n\n")[0]).replace("\n", " ").strip())


def section(title: str, cls: type[BaseModel], same_as: str | None = None) -> list[str]:
    """The markdown of one TOML table: a heading, the model's summary and one row per key."""
    out = [f"### `{title}`", "", _intro(cls)]
    if same_as:
        out += ["", f"The same model as {same_as} ({cls.__module__}.{cls.__name__})."]
    out += ["", "| key | type | default | meaning |", "|---|---|---|---|"]
    comments = field_comments(cls)
    for name, field in cls.model_fields.items():
        if _section_model(field.annotation) is not None:
            continue
        text = _rst(comments.get(name, "")).replace("|", "\\|")
        kind = type_name(field.annotation)
        c = _constraints(field.metadata)
        kind = f"{kind} ({c})" if c and "(" not in kind else kind
        out.append(f"| `{name}` | {kind} | {_default(field)} | {text} |")
    return out + [""]


def _tables(prefix: str, cls: type[BaseModel], shared: dict[type, str], seen: dict[type, str]) -> list[str]:
    out: list[str] = []
    for name, field in cls.model_fields.items():
        sub = _section_model(field.annotation)
        if sub is None:
            continue
        title = f"{prefix}{name}"
        out += section(title, sub, shared.get(sub) if sub in shared else None)
        seen.setdefault(sub, f"`[{title}]`")
        out += _tables(f"{title}.", sub, shared, seen)
    return out


def render() -> str:
    """The whole ``docs/config.md``."""
    out = [
        "# Configuration reference",
        "",
        "<!-- Generated by `python -m vsplan.config_doc --write` from the pydantic models in vsplan/config.py",
        "and vsplan/sweep/sweep_config.py; tests/test_config_doc.py checks it is current. Edit the models, not this",
        "file. -->",
        "",
        "Two kinds of TOML file: an **experiment** (`vsplan run` / `calibrate` / `plan` / `servo`, `configs/paper`,",
        "`configs/small`, `configs/ci`) and a **sweep** (`vsplan sweep`, `configs/sweeps`). They share the",
        "camera, planner, closed-loop, calibration-error and fault settings: the same keys, units, validation",
        "and defaults (one model each). Units are in the key names (`_m`, `_mm`, `_deg`, `_px`, `_s`, `_hz`);",
        "unknown keys are refused with the file and the dotted key named. Overrides: `--set section.key=value`.",
        "",
        "A sweep value marked *number or distribution* is a number (fixed), `{ range = [lo, hi] }` (uniform) or",
        "`{ levels = [a, b, ...] }` (one of them, equally likely), drawn per trial.",
        "",
        "## Experiment",
        "",
    ]
    seen: dict[type, str] = {}
    out += section("(top level)", ExperimentConfig)
    out += _tables("", ExperimentConfig, {}, seen)
    out += ["## Sweep", ""]
    out += section("(top level)", SweepConfig)
    shared = {cls: where for cls, where in seen.items()}
    for name, field in SweepConfig.model_fields.items():
        sub = _section_model(field.annotation)
        if sub is None:
            continue
        if sub in shared:
            out += [f"### `{name}`", "", f"The experiment's {shared[sub]} table: same keys and defaults "
                    f"({sub.__module__}.{sub.__name__}).", ""]  # fmt: skip
            continue
        base = next((b for b in sub.__mro__[1:] if b in shared), None)
        parent = next((c for c in shared if issubclass(c, sub) and c is not sub), None)
        if parent is not None:
            out += [f"### `{name}`", "", f"The experiment's {shared[parent]} table without `method` "
                    f"({sub.__module__}.{sub.__name__}).", ""]  # fmt: skip
            continue
        out += section(name, sub, shared[base] if base is not None else None)
    return "\n".join(out).rstrip() + "\n"


def main(argv: list[str] | None = None) -> int:
    """Print the reference, or write it to ``docs/config.md`` with ``--write``."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--write", action="store_true", help=f"write {DOC_PATH}")
    args = ap.parse_args(argv)
    text = render()
    if args.write:
        DOC_PATH.write_text(text)
    else:
        sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
