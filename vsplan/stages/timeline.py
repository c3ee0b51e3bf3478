"""One timeline per run: each stage's log starts where the previous stage's log ended.

A stage stamps its messages ``start + t`` (``t`` its own simulated time) and records
``vsplan.timeline`` metadata ``{"start_s", "end_s"}``; the next stage starts at that ``end_s``. The calibrate
stage starts at 0, every offset comes from the previous logs, which depend on the config alone, so reruns stay
bit-identical and the stage logs of a run, opened together in Foxglove, play as one recording without
overlapping: calibrate (one second per view), plan (one ``plan_dt`` per path step), servo (one control period
per frame), analyze (an instant at the servo's end).
"""

from __future__ import annotations

from pathlib import Path

from vsplan.logging import LogError, read_metadata
from vsplan.stages.common import stage_path

TIMELINE_METADATA = "vsplan.timeline"
"""Metadata record of a stage log: ``start_s`` and ``end_s`` of its span on the run's time axis (s)."""

STAGE_ORDER = ("calibrate", "plan", "servo", "analyze")

CALIBRATION_VIEW_PERIOD_S = 1.0
"""Time given to each calibration view on the run's time axis (s)."""


def timeline_metadata(start_s: float, end_s: float) -> dict[str, str]:
    """The ``vsplan.timeline`` record (exact float reprs, so the next stage reads back the same numbers)."""
    if not end_s >= start_s >= 0.0:
        raise ValueError(f"a stage spans [{start_s}, {end_s}] s: need 0 <= start <= end")
    return {"start_s": repr(float(start_s)), "end_s": repr(float(end_s))}


def stage_span(path: str | Path) -> tuple[float, float]:
    """``(start_s, end_s)`` recorded in a stage log.

    Raises
    ------
    LogError
        No ``vsplan.timeline`` record (a log written before the run had one timeline: rerun that stage).
    """
    rec = read_metadata(path).get(TIMELINE_METADATA)
    if rec is None:
        raise LogError(path, f"no {TIMELINE_METADATA!r} metadata (written by an older vsplan): rerun this stage")
    return float(rec["start_s"]), float(rec["end_s"])


def stage_start_s(run_dir: str | Path, stage: str) -> float:
    """Where ``stage`` starts on the run's time axis: 0 for calibrate, else the previous stage's ``end_s``."""

    i = STAGE_ORDER.index(stage)
    if i == 0:
        return 0.0
    return stage_span(stage_path(Path(run_dir), STAGE_ORDER[i - 1]))[1]
