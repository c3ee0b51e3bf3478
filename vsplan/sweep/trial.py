"""One sweep trial: one scenario x every method of the sweep, one results row per method.

For each method: plan first if it is a planned method (with the *estimated* intrinsics ``K_hat`` and
``d*-hat``; a planning failure is the outcome ``planning_failed:<status>``), then one closed-loop run
(:func:`vsplan.servo.loop.run_servo`) from the initial pose on a fresh plant:

* ``mode = "projection"`` (:class:`ProjectionBackend`): :class:`~vsplan.servo.projection.ProjectionPlant`
  (its leaner subclass :class:`~vsplan.sweep.fastplant.FastProjectionPlant`, same results), a free-flying
  camera with exact projections (+ seeded pixel noise); marks are lost when they leave the image; a
  hand-eye error through :class:`HandEyeErrorPlant`; controllers from :func:`make_controller`.
* ``mode = "rendered"`` (:class:`vsplan.sweep.rendered.RenderedBackend`): the PyBullet eye-in-hand robot,
  rendered images, blob detection and tracking, each run by :func:`vsplan.servo.runner.run_experiment`.

The planners and controllers see *measured* initial and desired images (with the trial's pixel noise),
never the exact projections. Every method of a trial gets the same scenario and the same noise stream.
Everything in a row is deterministic in the sweep's seed and the trial index, except the wall times
(``plan_time_s``, ``wall_time_s``).

This module imports neither PyBullet nor MCAP (the rendered backend and the logs import them on use).
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike

from vsplan.camera import InvalidInputError
from vsplan.control import PBVS, ClassicalIBVS, Servo25D, TrajectoryTrackingIBVS
from vsplan.control.base import Controller
from vsplan.geometry import twist_transform
from vsplan.planning import PlanResult, plan_known_target, plan_planar_target
from vsplan.servo.loop import ServoResult, ServoSettings, run_servo
from vsplan.servo.plant import ActuationResult, Array, Observation, Plant
from vsplan.sweep.config import PLANNED_METHODS, SweepConfig
from vsplan.sweep.fastplant import FastProjectionPlant
from vsplan.sweep.scenarios import STREAM_NOISE, STREAM_VIEWS, Scenario, draw_scenario, trial_generator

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
PLAN_COLUMNS = ("plan_status", "plan_steps", "plan_time_s", "plan_min_margin_px")

#: Servo settings of the projection mode when ``servo.*`` leaves them unset (the rendered mode uses
#: :class:`vsplan.servo.runner.ExperimentSettings`' defaults, measured on the gantry): the paper's
#: discretization (one plan sample per period, backward feed-forward, Eq. 16), tracking gain 3/s (at 30 %
#: intrinsics error the paper's displacement loses a mark with 1/s, converges with 3/s; the value
#: ``tests/test_control_paper_case.py`` uses for Fig. 7), final gain 0.5/s, regulators 1/s.
PROJECTION_DEFAULTS: dict[str, Any] = {"gain": 1.0, "tracking_gain": 3.0, "final_gain": 0.5, "feedforward": "backward"}
#: Columns that differ between two runs of the same trial (timings).
NONDETERMINISTIC_COLUMNS = ("wall_time_s", "plan_time_s")
MESSAGE_CHARS = 240


def outcome_category(outcome: str) -> str:
    """The report group of an outcome string (one of :data:`OUTCOME_CATEGORIES`)."""
    if outcome.startswith("planning_failed"):
        return "planning_failed"
    return outcome if outcome in OUTCOME_CATEGORIES else "other"


class HandEyeErrorPlant:
    """A plant whose robot maps camera screws to the flange with a wrong hand-eye transform ``eMc-hat``.

    The controller commands the screw ``T`` of the frame it believes is the camera (``c-hat``, at ``eMc-hat``
    on the flange); the robot moves that frame at ``T``, so the true camera moves at
    ``cVc-hat T = twist_transform(eMc^-1 eMc-hat) T``. Everything else is the wrapped plant's.

    Parameters
    ----------
    plant : Plant
    cMc_hat : array_like, shape (4, 4)
        ``eMc^-1 eMc-hat``, the pose of the believed camera frame in the true one.
    """

    def __init__(self, plant: Plant, cMc_hat: ArrayLike) -> None:
        self.inner = plant
        self.K = plant.K
        self.image_size = plant.image_size
        self.dt = plant.dt
        self._V = twist_transform(cMc_hat)

    def observe(self) -> Observation:
        """The wrapped plant's measurement."""
        return self.inner.observe()

    def apply_camera_twist(self, T: Array) -> ActuationResult:
        """Move the true camera at ``cVc-hat T`` for one period."""
        return self.inner.apply_camera_twist(self._V @ np.asarray(T, dtype=float))

    def camera_pose(self) -> Array:
        """True ``wMc``."""
        return self.inner.camera_pose()

    def target_pose(self) -> Array:
        """True ``wMo``."""
        return self.inner.target_pose()


class ViewError(RuntimeError):
    """The initial or desired image could not be measured (a mark not detected): no method can start."""


class UnreachableScenarioError(RuntimeError):
    """The rendered robot cannot put the camera at the goal or the initial pose."""


class Backend(Protocol):
    """What a trial needs from a simulator: the measured views, and one closed-loop run per method."""

    def views(self) -> tuple[Array, Array]:
        """Measured ``(s_init, s_goal)`` (px)."""
        ...

    def servo(self, method: str, plan: PlanResult | None, s_init: Array, s_goal: Array) -> tuple[ServoResult, float]:
        """Run ``method`` from the initial pose (a fresh plant, the trial's noise stream); result and gain used."""
        ...

    def close(self) -> None: ...


def goal_depths(s_goal: Array, d_star_hat: float) -> Array:
    """Desired depths the regulators are given, shape (N,) (m): ``Z*-hat_j = d*-hat / (n^T m*_j)``.

    With the planar planner's prior normal ``n = (0, 0, 1)`` (the goal optical axis) ``n^T m*_j = 1`` for
    every normalized desired point ``m*_j = (x, y, 1)``, so every mark gets ``d*-hat``: the rule of
    :func:`vsplan.servo.runner.goal_depths`, in both modes. The regulators then know what the planar planned
    method knows about depth.
    """
    return np.full(len(s_goal), float(d_star_hat))


class ProjectionBackend:
    """Free-flying camera: the world is the goal camera frame (goal pose = identity).

    Servo defaults (when ``servo.*`` is not given): :data:`PROJECTION_DEFAULTS`.
    """

    def __init__(self, cfg: SweepConfig, sc: Scenario) -> None:
        self.cfg = cfg
        self.sc = sc

    def _raw_plant(self, wMc0: Array, rng: np.random.Generator | None) -> FastProjectionPlant:
        sc = self.sc
        return FastProjectionPlant(
            sc.model_points, sc.gMo, sc.intrinsics, wMc0, dt=self.cfg.servo.dt_s,
            noise_px=sc.noise_px, rng=rng if sc.noise_px > 0 else None,
        )  # fmt: skip

    def views(self) -> tuple[Array, Array]:
        """One noisy measurement of each image, from the trial's view stream."""
        rng = trial_generator(self.cfg.seed, self.sc.trial, STREAM_VIEWS)
        s_goal = self._raw_plant(np.eye(4), rng).observe().features
        s_init = self._raw_plant(self.sc.gMi, rng).observe().features
        return s_init, s_goal

    def plant(self) -> Plant:
        """A :class:`~vsplan.sweep.fastplant.FastProjectionPlant` (a ProjectionPlant) at ``gMi``.

        Wrapped in :class:`HandEyeErrorPlant` when the scenario has a hand-eye error.
        """
        raw = self._raw_plant(self.sc.gMi, trial_generator(self.cfg.seed, self.sc.trial, STREAM_NOISE))
        if np.allclose(self.sc.cMc_hat, np.eye(4), atol=0.0, rtol=0.0):
            return raw
        return HandEyeErrorPlant(raw, self.sc.cMc_hat)

    def servo(self, method: str, plan: PlanResult | None, s_init: Array, s_goal: Array) -> tuple[ServoResult, float]:
        """:func:`~vsplan.servo.loop.run_servo` of :func:`make_controller` on :meth:`plant`."""
        sv = self.cfg.servo
        plant = self.plant()
        ctl, gain = make_controller(method, self.cfg, self.sc, s_goal, plant, plan)
        settings = ServoSettings(
            s_goal, np.eye(4), max_time_s=sv.max_time_s, tol_px=sv.tol_px,
            tol_translation_m=1e-3 * sv.tol_translation_mm, tol_rotation_rad=math.radians(sv.tol_rotation_deg),
            max_distance_m=sv.max_distance_m,
        )  # fmt: skip
        return run_servo(plant, ctl, settings), gain

    def close(self) -> None:
        """Nothing to release."""


def make_backend(cfg: SweepConfig, sc: Scenario) -> Backend:
    """The backend of ``cfg.mode`` for scenario ``sc``."""
    if cfg.mode == "projection":
        return ProjectionBackend(cfg, sc)
    from vsplan.sweep.rendered import RenderedBackend

    return RenderedBackend(cfg, sc)


def plan_for(method: str, cfg: SweepConfig, sc: Scenario, s_init: Array, s_goal: Array) -> PlanResult:
    """Run the planner of a planned method with the estimated intrinsics (and ``d*-hat`` for the planar one)."""
    p = cfg.planner
    opts = {"alpha": cfg.alpha_px, "step": p.step, "max_iterations": p.max_iterations,
            "stall_window": p.stall_window, "repulsion": p.repulsion}  # fmt: skip
    size = sc.intrinsics.image_size
    if method == "planned_known":
        return plan_known_target(sc.model_points, s_init, s_goal, sc.K_hat, size, **opts)
    if method == "planned_planar":
        return plan_planar_target(s_init, s_goal, sc.K_hat, size, sc.d_star_hat, **opts)
    raise ValueError(f"{method!r} is not a planned method")


def make_controller(
    method: str, cfg: SweepConfig, sc: Scenario, s_goal: Array, plant: Plant, plan: PlanResult | None = None
) -> tuple[Controller, float]:
    """Projection mode: the controller of ``method`` and its gain, told what a real system would know.

    ``K_hat``, ``d*-hat`` and the target model (PBVS, known-target plan); the regulators' desired depths
    are :func:`goal_depths`; ``ibvs_current`` / ``ibvs_mean`` use the true current depths with
    ``servo.ibvs_depth = "true"``, else the desired ones. Gains: ``servo.*`` or :data:`PROJECTION_DEFAULTS`.
    """
    sv = cfg.servo
    d = PROJECTION_DEFAULTS
    K_hat = sc.K_hat
    if method in PLANNED_METHODS:
        assert plan is not None
        lam = sv.tracking_gain or d["tracking_gain"]
        timing = {"max_speed_px_s": sv.max_speed_px_s} if sv.max_speed_px_s else {"plan_dt": sv.plan_dt_s}
        ctl = TrajectoryTrackingIBVS.from_plan(
            plan, K_hat, sv.dt_s, d_star_hat=sc.d_star_hat, lam=lam, lam_final=sv.final_gain or d["final_gain"],
            feedforward=sv.feedforward or d["feedforward"], **timing,
        )  # fmt: skip
        return ctl, lam
    lam = sv.gain or d["gain"]
    if method in ("ibvs_current", "ibvs_desired", "ibvs_mean"):
        depth = None
        if method != "ibvs_desired" and sv.ibvs_depth == "true":
            raw = plant.inner if isinstance(plant, HandEyeErrorPlant) else plant

            def depth() -> Array:
                return raw.true_depths()

        Z_hat = goal_depths(s_goal, sc.d_star_hat)
        return ClassicalIBVS(s_goal, Z_hat, K_hat, lam=lam, interaction=method.removeprefix("ibvs_"),
                             current_depth=depth), lam  # fmt: skip
    if method == "pbvs":
        return PBVS(sc.model_points, s_goal, K_hat, lam=lam), lam
    if method == "vs25d":
        return Servo25D(s_goal, K_hat, d_star_hat=sc.d_star_hat, lam=lam), lam
    raise ValueError(f"unknown method {method!r}")


def _empty_row(cfg: SweepConfig, sc: Scenario, method: str) -> dict[str, Any]:
    row: dict[str, Any] = {"method": method, "mode": cfg.mode, "seed": cfg.seed}
    row.update(sc.params())
    row.update({"outcome": "", "category": "", "message": ""})
    row.update({"plan_status": "", "plan_steps": -1, "plan_time_s": math.nan, "plan_min_margin_px": math.nan})
    row.update({k: math.nan for k in METRIC_COLUMNS})
    row["iterations"] = -1
    row["gain"] = math.nan
    return row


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
    if method in PLANNED_METHODS:
        t0 = time.perf_counter()
        try:
            plan = plan_for(method, cfg, sc, s_init, s_goal)
        except (InvalidInputError, ValueError) as exc:  # bad views, degenerate geometry, point behind the camera
            row["plan_time_s"] = time.perf_counter() - t0
            row["plan_status"] = type(exc).__name__
            _set_outcome(row, f"planning_failed:{type(exc).__name__}", str(exc))
            return row, None
        row["plan_time_s"] = time.perf_counter() - t0
        row["plan_status"] = str(plan.status)
        row["plan_steps"] = plan.steps
        row["plan_min_margin_px"] = float(np.min(plan.margin_px))
        if not plan.converged:
            _set_outcome(row, f"planning_failed:{plan.status}", plan.message)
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
        ``feature_lost``, ``diverged``, ``joint_limit``, ``timeout``, ``planning_failed:<status>``,
        ``unreachable``, ``detection_failed``, ``error:<exception>``), ``category``
        (:data:`OUTCOME_CATEGORIES`), ``message``, the plan columns and :data:`METRIC_COLUMNS`.
    """
    sc = draw_scenario(cfg, trial)
    rows: list[dict[str, Any]] = []
    results: list[tuple[str, ServoResult | None, dict[str, Any]]] = []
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
        for method in cfg.methods:
            row, result = run_method(method, cfg, sc, backend, s_init, s_goal)
            rows.append(row)
            results.append((method, result, row))
    finally:
        backend.close()
    if log_dir is not None:
        from vsplan.sweep.logs import write_trial_log

        write_trial_log(Path(log_dir) / f"trial-{trial:06d}.mcap", cfg, sc, results)
    return rows


def run_trials(cfg: SweepConfig, trials: list[int], log_dir: str | None = None) -> list[dict[str, Any]]:
    """Run several trials in one process (the unit of work of a Dask task); rows of all of them."""
    rows: list[dict[str, Any]] = []
    for trial in trials:
        rows.extend(run_trial(cfg, trial, log_dir))
    return rows
