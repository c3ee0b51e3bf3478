"""One sweep trial: one scenario x every method of the sweep, one results row per method.

For each method: plan first if it is a planned method (:func:`vsplan.methods.plan`, with the *estimated*
intrinsics ``K_hat`` and ``d*-hat``; a planning failure is the outcome ``planning_failed:<class>``, its class
from :func:`vsplan.planning.failure_class`, also in the ``planning_failure`` column), then
one closed-loop run from the initial pose on a fresh plant of the trial's backend
(:mod:`vsplan.sweep.backends`: projection or rendered), its controller built by the method registry.

The planners and controllers see *measured* initial and desired images (with the trial's pixel noise),
never the exact projections. Every method of a trial gets the same scenario and the same noise stream.
Everything in a row is deterministic in the sweep's seed and the trial index, except the wall times
(``plan_time_s``, ``wall_time_s``).

This module imports neither PyBullet nor MCAP (the rendered backend and the logs import them on use).
"""

from __future__ import annotations

import math
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from vsplan._types import Array
from vsplan.errors import InvalidInputError, UnreachableScenarioError, ViewError
from vsplan.geometry import inv_pose, pose_error
from vsplan.methods import get_method
from vsplan.methods import plan as plan_method
from vsplan.planning import failure_class
from vsplan.servo.loop import ServoResult
from vsplan.sweep.backends import Backend, knowledge, make_backend
from vsplan.sweep.occluders import trial_occluders, with_occluders
from vsplan.sweep.scenarios import Scenario, draw_scenario
from vsplan.sweep.sweep_config import SweepConfig
from vsplan.teach import view_pose

#: Outcome groups of the report; ``planning_failed:*`` and the rest (``error:*``, ``unreachable``,
#: ``detection_failed``) are grouped.
OUTCOME_CATEGORIES = ("converged", "feature_lost", "diverged", "joint_limit", "timeout", "planning_failed", "other")

#: Per-method columns of a row (besides the scenario's :meth:`~vsplan.sweep.scenarios.Scenario.params`).
METRIC_COLUMNS = (
    "final_error_px",
    "final_translation_error_mm",
    "final_rotation_error_deg",
    "max_tracking_error_px",
    "min_margin_px",
    "max_distance_m",
    "initial_distance_m",
    "iterations",
    "sim_time_s",
    "wall_time_s",
)
PLAN_COLUMNS = ("plan_status", "plan_steps", "plan_time_s", "plan_min_margin_px", "planning_failure")
#: The measured desired image's own pose (:func:`goal_view_pose_error`), one value per trial in every row.
GOAL_VIEW_COLUMNS = ("goal_view_pose_error_mm", "goal_view_pose_error_deg", "goal_view_beyond_tolerance")

#: What the rendered camera sees of the trial's marks, one value per trial in every row (:func:`view_columns`):
#: whether every disk is in front of both cameras and entirely inside both images, the narrowest disk image
#: of the two views (px, its minor axis; NaN in projection mode), and the sensor model's centroid noise at
#: rest at the initial pose (px, largest per-mark std; NaN without images or when the views failed).
VIEW_COLUMNS = ("marks_visible", "min_disk_axis_px", "centroid_noise_px")

#: Columns that differ between two runs of the same trial (timings).
NONDETERMINISTIC_COLUMNS = ("wall_time_s", "plan_time_s")
MESSAGE_CHARS = 240


#: Outcome of every method on a scenario-file row that fails the acceptance (its own category: not a trial).
INVALID_SCENARIO = "invalid_scenario"


def outcome_category(outcome: str) -> str:
    """The report group of an outcome string (one of :data:`OUTCOME_CATEGORIES`, or :data:`INVALID_SCENARIO`)."""
    if outcome.startswith("planning_failed"):
        return "planning_failed"
    if outcome == INVALID_SCENARIO:
        return INVALID_SCENARIO
    return outcome if outcome in OUTCOME_CATEGORIES else "other"


def _empty_row(cfg: SweepConfig, sc: Scenario, method: str) -> dict[str, Any]:
    row: dict[str, Any] = {"method": method, "mode": cfg.mode, "seed": cfg.seed}
    row.update(sc.params())
    row.update({"outcome": "", "category": "", "message": ""})
    row.update({"plan_status": "", "plan_steps": -1, "plan_time_s": math.nan, "plan_min_margin_px": math.nan,
                "planning_failure": ""})  # fmt: skip
    row.update({k: math.nan for k in METRIC_COLUMNS})
    row["iterations"] = -1
    row["gain"] = math.nan
    row["n_occluders"] = len(trial_occluders(cfg, sc)) if not sc.invalid else 0
    row.update(_goal_view_columns(cfg, math.nan, math.nan))
    row.update(view_columns(cfg, sc) if not sc.invalid else {"marks_visible": False, "min_disk_axis_px": math.nan})
    row["centroid_noise_px"] = math.nan
    return row


def view_columns(cfg: SweepConfig, sc: Scenario) -> dict[str, Any]:
    """``marks_visible`` and ``min_disk_axis_px`` of :data:`VIEW_COLUMNS` from the true geometry.

    A disk of radius ``R`` (``target.disk_radius_mm`` in rendered mode, 0 in projection mode) is visible in a
    view when its centre is in front of the camera and its image ellipse (major semi-axis ``a``,
    :func:`~vsplan.vision.disk_projection.disk_image_semi_axes`) lies inside the image: the centre's
    distance to the border exceeds ``a``.
    """
    from vsplan.camera import image_margin, project_points
    from vsplan.geometry import transform_points
    from vsplan.sweep.backends import mark_radius_m
    from vsplan.vision.disk_projection import disk_image_semi_axes

    radius = mark_radius_m(cfg)
    visible, axis = True, math.inf
    K, size = sc.intrinsics.K, sc.intrinsics.image_size
    for cMo in (sc.gMo, inv_pose(sc.gMi) @ sc.gMo):
        cP = transform_points(cMo, sc.model_points)
        if np.any(cP[:, 2] <= 0):
            return {"marks_visible": False, "min_disk_axis_px": math.nan}
        p, _ = project_points(cP, K)
        semi = disk_image_semi_axes(cMo, sc.model_points, radius, K) if radius > 0 else np.zeros((len(p), 2))
        visible = visible and bool(np.all(image_margin(p, size) > semi[:, 0]))
        axis = min(axis, 2.0 * float(semi[:, 1].min()))
    return {"marks_visible": visible, "min_disk_axis_px": axis if radius > 0 else math.nan}


def _goal_view_columns(cfg: SweepConfig, err_mm: float, err_deg: float) -> dict[str, Any]:
    """The :data:`GOAL_VIEW_COLUMNS` of a trial (NaN errors: not measured, not beyond the tolerance)."""
    beyond = err_mm > cfg.servo.convergence_translation_mm or err_deg > cfg.servo.convergence_rotation_deg
    return dict(zip(GOAL_VIEW_COLUMNS, (err_mm, err_deg, bool(beyond)), strict=True))


def goal_view_pose_error(sc: Scenario, s_goal: Array) -> tuple[float, float]:
    r"""How far the camera that the *measured* desired image defines is from the goal pose: (mm, deg).

    The servo converges to the measured desired image ``s_goal``; with pixel noise (or a blob centroid's bias)
    that image is seen exactly from a camera ``g\hat{M}_c = {}^gM_o\,({}^c\hat{M}_o)^{-1}`` that is not the
    goal camera, ``cMo-hat`` the pose of the true model estimated from ``s_goal`` with the true intrinsics
    (:func:`vsplan.teach.view_pose`: IPPE and Levenberg-Marquardt). Its distance ``|g t c-hat|``
    and angle ``|theta(g R c-hat)|`` are what the desired image alone uses of the convergence tolerance: a run
    whose image converges exactly still ends that far from the goal pose, so under noise the convergence rule
    checks the pose against this camera (:class:`vsplan.servo.loop.ServoSettings` ``wMc_view``) and the rows
    keep the error to the true goal. NaN where the pose cannot be estimated.
    """
    gMc = view_pose(sc.model_points, s_goal, sc.intrinsics.K, sc.gMo)
    if gMc is None:
        return math.nan, math.nan
    t, angle = pose_error(np.eye(4), gMc)
    return 1e3 * t, math.degrees(angle)


def _set_outcome(row: dict[str, Any], outcome: str, message: str) -> None:
    row["outcome"] = outcome
    row["category"] = outcome_category(outcome)
    row["message"] = message[:MESSAGE_CHARS]


def run_method(
    method: str, cfg: SweepConfig, sc: Scenario, backend: Backend, s_init: Array, s_goal: Array
) -> tuple[dict[str, Any], ServoResult | None]:
    """Plan (if needed) and servo one method on the trial's scenario; the row and the servo result."""
    row = _empty_row(cfg, sc, method)
    plan = None
    if get_method(method).planned:
        t0 = time.perf_counter()
        try:
            kn = with_occluders(knowledge(sc, cfg), sc, trial_occluders(cfg, sc))
            joints = backend.joint_limits()
            if joints is not None:
                kn = replace(kn, joints=joints)
            plan = plan_method(method, kn, s_init, s_goal, cfg.plan)
        except (InvalidInputError, ValueError) as exc:  # bad views, degenerate geometry, point behind the camera
            row["plan_time_s"] = time.perf_counter() - t0
            row["plan_status"] = type(exc).__name__
            row["planning_failure"] = failure_class(exc)
            _set_outcome(row, f"planning_failed:{row['planning_failure']}", str(exc))
            return row, None
        row["plan_time_s"] = time.perf_counter() - t0
        row["plan_status"] = str(plan.status)
        row["plan_steps"] = plan.steps
        row["plan_min_margin_px"] = float(np.min(plan.margin_px))
        if not plan.converged:
            row["planning_failure"] = plan.failure_class
            _set_outcome(row, f"planning_failed:{row['planning_failure']}", plan.message)
            return row, None
    t0 = time.perf_counter()
    try:
        result, gain = backend.servo(method, plan, s_init, s_goal)
    except Exception as exc:  # recorded, so that one odd trial does not stop a long sweep
        row["wall_time_s"] = time.perf_counter() - t0
        _set_outcome(row, f"error:{type(exc).__name__}", str(exc))
        return row, None
    row["gain"] = gain
    row["wall_time_s"] = time.perf_counter() - t0
    m = result.metrics
    for key in METRIC_COLUMNS:
        if key != "wall_time_s":
            row[key] = getattr(m, key)
    _set_outcome(row, result.outcome.value, result.message)
    return row, result


def run_trial(cfg: SweepConfig, trial: int, log_dir: str | Path | None = None) -> list[dict[str, Any]]:
    """Run every method of ``cfg`` on trial ``trial``'s scenario.

    Parameters
    ----------
    cfg : SweepConfig
    trial : int
    log_dir : str or Path, optional
        Write ``log_dir/trial-XXXXXX.mcap`` (``/servo/state`` per frame and ``/servo/outcome`` per method).

    Returns
    -------
    list of dict
        One row per method, in ``cfg.methods`` order: the scenario parameters, ``outcome`` (``converged``,
        ``feature_lost``, ``diverged``, ``joint_limit``, ``timeout``, ``planning_failed:<class>``,
        ``unreachable``, ``detection_failed``, ``error:<exception>``, ``invalid_scenario``), ``category``
        (:data:`OUTCOME_CATEGORIES`), ``message``, the plan columns and :data:`METRIC_COLUMNS`.
    """
    sc = draw_scenario(cfg, trial)
    rows: list[dict[str, Any]] = []
    results: list[tuple[str, ServoResult | None, dict[str, Any]]] = []
    if sc.invalid:  # a scenario-file row that fails the acceptance: no method runs, nothing is redrawn
        for method in cfg.methods:
            row = _empty_row(cfg, sc, method)
            _set_outcome(row, INVALID_SCENARIO, sc.invalid)
            rows.append(row)
        return rows
    try:
        backend = make_backend(cfg, sc)
    except UnreachableScenarioError as exc:
        for method in cfg.methods:
            row = _empty_row(cfg, sc, method)
            _set_outcome(row, "unreachable", str(exc))
            rows.append(row)
        return rows
    try:
        try:
            s_init, s_goal = backend.views()
        except ViewError as exc:
            for method in cfg.methods:
                row = _empty_row(cfg, sc, method)
                _set_outcome(row, "detection_failed", str(exc))
                rows.append(row)
            return rows
        goal_view = _goal_view_columns(cfg, *goal_view_pose_error(sc, s_goal))
        goal_view["centroid_noise_px"] = backend.centroid_noise_px()
        for method in cfg.methods:
            row, result = run_method(method, cfg, sc, backend, s_init, s_goal)
            row.update(goal_view)
            rows.append(row)
            results.append((method, result, row))
    finally:
        backend.close()
    if log_dir is not None:
        from vsplan.sweep.logs import write_trial_log

        write_trial_log(Path(log_dir) / f"trial-{trial:06d}.mcap", cfg, sc, results)
    return rows


def warm_up() -> float:
    """A worker's one-time start-up before its first trial: the imports of a trial and the compiled kernels of
    the planner, the tracking law and the projection plant loaded (:func:`vsplan.planning.fast.warmup`,
    :func:`vsplan.control._kernels.warmup`, :func:`vsplan.servo._kernels.warmup`). Seconds it took (about 1-2 s
    in a fresh process)."""
    t0 = time.perf_counter()
    from vsplan.control import _kernels
    from vsplan.planning import fast
    from vsplan.servo import _kernels as _plant_kernels

    fast.warmup()
    _kernels.warmup()
    _plant_kernels.warmup()
    return time.perf_counter() - t0


def run_trials(cfg: SweepConfig, trials: list[int], log_dir: str | None = None) -> list[dict[str, Any]]:
    """Run several trials in one process (the unit of work of a Dask task); rows of all of them."""
    rows: list[dict[str, Any]] = []
    for trial in trials:
        rows.extend(run_trial(cfg, trial, log_dir))
    return rows
