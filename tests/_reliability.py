"""Helpers shared by the reliability tests (regression, determinism, SIGKILL, safe outputs, bad input)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from vsplan.config import load_config
from vsplan.logging import McapLog, read_mcap

ROOT = Path(__file__).resolve().parent.parent
CI_CONFIGS = ROOT / "configs" / "ci"
GOLDEN = Path(__file__).resolve().parent / "golden"

#: Fields that hold wall-clock measurements: they differ between identical runs.
WALL_TIME_FIELDS = frozenset({"planning_time_s", "wall_time_s"})
#: Metadata entries that describe the machine or the work tree, not the run.
VOLATILE_METADATA = frozenset({"git_dirty", "git_commit", "python_version", "mcap_library", "vsplan_version"})


def ci_config(name: str) -> Path:
    """Path of ``configs/ci/<name>.toml``."""
    return CI_CONFIGS / f"{name}.toml"


def run_stages(
    config: Path,
    out: Path,
    stages: tuple[str, ...] = ("calibrate", "plan", "servo", "analyze"),
    overrides: dict[str, Any] | None = None,
    force: bool = False,
) -> Path:
    """Run the given pipeline stages in-process (the functions the CLI calls) into ``out``."""
    from vsplan.stages.analyze import run_analyze
    from vsplan.stages.calibrate import run_calibrate
    from vsplan.stages.plan import run_plan
    from vsplan.stages.servo import run_servo_stage

    cfg = load_config(config, overrides)
    for stage in stages:
        if stage == "calibrate":
            run_calibrate(cfg, out, force=force)
        elif stage == "plan":
            run_plan(cfg, out, force=force)
        elif stage == "servo":
            run_servo_stage(cfg, out, force=force)
        elif stage == "analyze":
            run_analyze(out, force=force)
        else:  # pragma: no cover - a typo in a test
            raise ValueError(stage)
    return out


def _strip(value: Any, ignore: frozenset[str]) -> Any:
    if isinstance(value, dict):
        out = {k: _strip(v, ignore) for k, v in value.items() if k not in ignore}
        if isinstance(out.get("metrics_json"), str):  # analyze.mcap embeds metrics.json (with wall_time_s)
            out["metrics_json"] = _strip(json.loads(out["metrics_json"]), ignore)
        return out
    if isinstance(value, list):
        return [_strip(v, ignore) for v in value]
    return value


def decoded(log: McapLog | Path, ignore: frozenset[str] = WALL_TIME_FIELDS) -> dict[str, Any]:
    """Everything a log says, decoded, without wall-clock fields and machine metadata.

    Returns
    -------
    dict
        ``topics``: topic -> list of ``(t, message)``; ``schemas``: topic -> schema name; ``metadata``:
        name -> record (minus :data:`VOLATILE_METADATA`; the ``vsplan.run`` config is parsed).
    """
    log = read_mcap(log) if isinstance(log, Path) else log
    meta: dict[str, Any] = {}
    for name, rec in log.metadata.items():
        rec = {k: v for k, v in rec.items() if k not in VOLATILE_METADATA}
        if "config" in rec:
            rec["config"] = json.loads(rec["config"])
        meta[name] = rec
    return {
        "topics": {t: [(ts, _strip(m, ignore)) for ts, m in msgs] for t, msgs in log.topics.items()},
        "schemas": dict(log.schemas),
        "metadata": meta,
    }


def first_difference(a: Any, b: Any, path: str = "") -> str | None:
    """Where two decoded structures first differ (``None`` if equal; NaN never occurs: JSON null)."""
    if type(a) is not type(b):
        return f"{path}: {type(a).__name__} vs {type(b).__name__}"
    if isinstance(a, dict):
        if a.keys() != b.keys():
            return f"{path}: keys {sorted(set(a) ^ set(b))} differ"
        for k in a:
            d = first_difference(a[k], b[k], f"{path}.{k}" if path else str(k))
            if d:
                return d
        return None
    if isinstance(a, list | tuple):
        if len(a) != len(b):
            return f"{path}: length {len(a)} vs {len(b)}"
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            d = first_difference(x, y, f"{path}[{i}]")
            if d:
                return d
        return None
    return None if a == b else f"{path}: {a!r} vs {b!r}"


def snapshot(directory: Path) -> dict[str, bytes]:
    """Every file under ``directory`` (relative path -> bytes)."""
    return {str(p.relative_to(directory)): p.read_bytes() for p in sorted(directory.rglob("*")) if p.is_file()}
