"""One closed-loop experiment on the PyBullet eye-in-hand plant: :func:`run_experiment`.

This is the glue the pipeline's servo stage and the rendered sweep backend call; it sits above the servo
loop and the simulator, beside the method registry (:mod:`vsplan.methods`), and imports no MCAP.

What a real eye-in-hand system knows and what it does not:

* the simulator renders with the *true* intrinsics ``K`` and mounts the camera with the *true* hand-eye
  transform ``eMc`` (:class:`~vsplan.sim.scene.PaperScene`);
* the controller (built by :func:`vsplan.methods.make_controller`) normalizes pixels with the *estimated*
  intrinsics ``K_hat``, builds ``L-hat`` with the *estimated* ``d*-hat`` (planar target, Eq. 8-9) and the
  robot converts the camera screw into the flange screw with the *estimated* hand-eye ``eMc_hat``
  (``BulletPlant(eMc_control=eMc_hat)``);
* the planner is fed with features *measured* in rendered images (:func:`vsplan.sim.views.capture_views`:
  robot at ``q_goal`` -> desired image, robot at ``q_init`` -> initial image), not with exact projections.

Per experiment::

    check inputs and views (named errors, before anything moves)
      -> plant = make_plant(scene, eMc_hat, servo, ...)
      -> views (given, or captured now with the same plant and generator)
      -> robot at q_init, tracker started on the measured initial features
      -> controller (vsplan.methods) -> run_servo(plant, controller, ServoSettings) -> ServoResult

The same scene, inputs, settings and generator state give the same record (the renderer, the
detection and the kinematic robot are deterministic; noise comes only from ``rng``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from vsplan._types import Array
from vsplan.camera import validate_K
from vsplan.config import PlannerConfig, ServoConfig
from vsplan.errors import InvalidInputError
from vsplan.geometry import check_rigid
from vsplan.methods import ControllerInputs, Knowledge, get_method, make_controller
from vsplan.methods import plan as plan_method
from vsplan.planning import PlanResult
from vsplan.plant import Plant
from vsplan.servo.loop import ServoResult, ServoSettings, run_servo
from vsplan.sim.bullet_plant import NoiseSettings
from vsplan.sim.rendering import DEFAULT_SUPERSAMPLE
from vsplan.sim.roi_render import DEFAULT_ROI
from vsplan.sim.scene import PaperScene
from vsplan.sim.sensor import SensorModel
from vsplan.sim.views import CapturedViews, check_views, make_plant, measure_views
from vsplan.teach import view_information, view_pose

#: A plan whose last sample is farther than this (px) from the measured desired image is refused.
PLAN_GOAL_TOLERANCE_PX = 5.0


def _check_estimates(
    scene: PaperScene, K_hat: ArrayLike, d_star_hat: float, eMc_hat: ArrayLike
) -> tuple[Array, float, Array]:
    K_hat = validate_K(K_hat).copy()
    w, h = scene.intrinsics.image_size
    if not (0 < K_hat[0, 2] < w and 0 < K_hat[1, 2] < h):
        raise InvalidInputError(f"K_hat: principal point ({K_hat[0, 2]}, {K_hat[1, 2]}) is outside the {w}x{h} image")
    d = float(d_star_hat)
    if not (math.isfinite(d) and d > 0):
        raise InvalidInputError(f"d_star_hat must be a finite distance > 0 m, got {d_star_hat}")
    eMc_hat = check_rigid(eMc_hat, "eMc_hat").copy()
    return K_hat, d, eMc_hat


def plan_from_views(
    scene: PaperScene,
    views: CapturedViews,
    method: str,
    K_hat: ArrayLike,
    d_star_hat: float,
    planner: PlannerConfig | None = None,
) -> PlanResult:
    """Plan the planned method ``method`` (:func:`vsplan.methods.plan`) on measured views with the estimates.

    Parameters
    ----------
    scene : PaperScene
        For the image size and the target model ``oP`` (m).
    views : CapturedViews
    method : str
        ``"planned_known"`` (model + ``K_hat``), ``"planned_planar"`` (``K_hat``, ``d_star_hat``) or a
        registered planned method.
    K_hat : array_like, shape (3, 3)
    d_star_hat : float
        m (it scales the planar plan's translations).
    planner : PlannerConfig, optional
        Planner settings (defaults: :class:`~vsplan.config.PlannerConfig`'s).
    """
    kn = Knowledge(
        np.asarray(K_hat, dtype=float),
        float(d_star_hat),
        scene.oP,
        scene.intrinsics.image_size,
        mark_radius_m=scene.target.clearance_m,
    )  # the rendered disks (marker's quiet zone) stay inside
    return plan_method(method, kn, views.s_init, views.s_goal, planner if planner is not None else PlannerConfig())


def measured_noise(views: CapturedViews, noise: NoiseSettings | None) -> float:
    """The features' pixel noise (px, per coordinate) of a run: the larger of the centroid noise measured at the
    goal while the desired image was taught (``views.goal_noise_px``, over ``views.teach_frames > 1`` frames)
    and the declared ``noise.feature_std_px`` of the loop (which the teaching may not have seen, e.g. views
    measured by an earlier stage without it), else 0."""
    taught = views.goal_noise_px if views.teach_frames > 1 else 0.0
    declared = float(noise.feature_std_px) if noise is not None and noise.enabled else 0.0
    return float(max(taught, declared))


def noise_rule(scene: PaperScene, views: CapturedViews, s_goal: Array, noise: NoiseSettings | None) -> dict[str, Any]:
    r"""The convergence rule's noise inputs (:class:`~vsplan.servo.loop.ServoSettings`) of a rendered run.

    The noise is the centroid noise measured at the goal while the desired image was taught
    (``views.goal_noise_px``, over ``views.teach_frames`` frames), else the declared ``noise.feature_std_px``;
    with noise the pose criterion is checked against the pose ``s_goal`` implies
    (:func:`vsplan.teach.view_pose` with the true ``K``, model and target pose) and its ``J^T J``. The pose
    a noise-free measurement at the goal implies (``views.s_goal_ideal``) is not the goal either: a rendered
    disk's centroid is not its centre's pinhole image. That offset is shared by every measurement near the goal
    and is not the noise's, so it is removed:

    .. math:: {}^w M_v = {}^w M_g \, {}^g\hat M_{taught} \, ({}^g\hat M_{ideal})^{-1}

    Noise-free: nothing (the one-frame rule on ``scene.wMc_goal``).
    """
    sigma = measured_noise(views, noise)
    if sigma <= 0:
        return {}
    gMo = np.linalg.inv(scene.wMc_goal) @ scene.wMo
    K = scene.intrinsics.K
    gMv = view_pose(scene.oP, s_goal, K, gMo)
    gM0 = None if views.s_goal_ideal is None else view_pose(scene.oP, views.s_goal_ideal, K, gMo)
    if gMv is not None and gM0 is not None:
        gMv = gMv @ np.linalg.inv(gM0)  # the detector's own offset at the goal is not the noise's
    if gMv is None:
        return {"noise_px": sigma, "teach_frames": views.teach_frames}
    return {"noise_px": sigma, "teach_frames": views.teach_frames, "wMc_view": scene.wMc_goal @ gMv,
            "view_information": view_information(scene.oP, K, np.linalg.inv(gMv) @ gMo)}  # fmt: skip


def _check_plan(scene: PaperScene, method: str, planned: bool, plan: PlanResult | None) -> None:
    """A planned method needs a converged plan for this camera and target; a regulator takes none."""
    n = scene.target.n_marks
    if not planned:
        if plan is not None:
            raise InvalidInputError(f"method {method!r} is a regulator without a plan: pass plan=None")
        return
    if plan is None:
        raise InvalidInputError(f"method {method!r} needs a plan (PlanResult); got None")
    if not plan.converged:
        raise InvalidInputError(f"the plan did not converge (status {plan.status}): {plan.message}")
    if tuple(plan.image_size) != scene.intrinsics.image_size:
        raise InvalidInputError(
            f"the plan is for a {plan.image_size} image, the scene's camera is {scene.intrinsics.image_size}"
        )
    if plan.features.shape[1] != n:
        raise InvalidInputError(f"the plan has {plan.features.shape[1]} points, the target {n} marks")


def _check_plan_goal(plan: PlanResult | None, views: CapturedViews) -> None:
    """A plan must end at the measured desired image (within :data:`PLAN_GOAL_TOLERANCE_PX`)."""
    if plan is None:
        return
    gap = float(np.abs(plan.features[-1] - views.s_goal).max())
    if gap > PLAN_GOAL_TOLERANCE_PX:
        raise InvalidInputError(
            f"the plan ends {gap:.1f} px from the measured desired image (> {PLAN_GOAL_TOLERANCE_PX:g} px): "
            f"it was made for another scene or desired pose"
        )


# ------------------------------------------------------------------------------------------ the run
def run_experiment(
    scene: PaperScene,
    method: str,
    plan: PlanResult | None,
    K_hat: ArrayLike,
    d_star_hat: float,
    eMc_hat: ArrayLike,
    servo: ServoConfig | None = None,
    *,
    views: CapturedViews | None = None,
    noise: NoiseSettings | None = None,
    rng: np.random.Generator | None = None,
    on_frame: Callable[[dict[str, Any], dict[str, Any], Any], None] | None = None,
    wrap_plant: Callable[[Plant], Plant] | None = None,
    keep_images: bool = False,
    frame_images: bool = False,
    supersample: int = DEFAULT_SUPERSAMPLE,
    roi: bool = DEFAULT_ROI,
    sensor: SensorModel | None = None,
    sensor_rng: np.random.Generator | None = None,
) -> ServoResult:
    """Build and run one closed-loop experiment on the PyBullet plant.

    Parameters
    ----------
    scene : PaperScene
        World, robot, target, true intrinsics and hand-eye, ``q_init`` / ``q_goal``
        (:func:`~vsplan.sim.scene.build_paper_scene`). The robot is moved; the scene stays usable.
    method : str
        A method of the registry (:mod:`vsplan.methods`): ``"planned_known"`` / ``"planned_planar"``
        track ``plan`` (Eq. 14-16); ``"ibvs_*"``, ``"pbvs"``, ``"vs25d"`` are the regulators.
    plan : PlanResult or None
        A planned method's (converged, same image size and marks); None for the regulators.
    K_hat : array_like, shape (3, 3)
        Estimated intrinsics (px): normalization, ``L-hat``, PnP, homography.
    d_star_hat : float
        Estimated distance of the target plane to the desired camera (m): ``L(s*_k, rho_k d*-hat)`` of
        a planar plan (Eq. 8-9), the regulators' desired depths, 2.5D's ``Z*-hat``.
    eMc_hat : array_like, shape (4, 4)
        Estimated hand-eye transform: converts the controller's camera screw into the flange screw.
    servo : ServoConfig, optional
        Gains, timing, tolerances (defaults documented there).
    views : CapturedViews, optional
        The measured images (e.g. the plan's). Default: captured now with this plant and ``rng`` (``teach_frames``,
        ``initial_frames``).
    noise : NoiseSettings, optional
        Measurement noise of the plant during the loop (and the capture, if ``views`` is None).
    rng : numpy.random.Generator, optional
        Required with ``noise``; the only source of randomness.
    on_frame : callable, optional
        Forwarded to :func:`~vsplan.servo.loop.run_servo`: called after every frame with
        ``(frame, info, image)`` (``image`` is None unless ``frame_images`` or ``keep_images``).
    wrap_plant : callable, optional
        ``Plant -> Plant`` applied to the plant the loop runs on, after the views are captured and the
        tracker started (e.g. fault injection, :class:`vsplan.servo.faults.FaultyPlant`). The capture and
        the controller (its depth callback) use the unwrapped plant.
    keep_images, frame_images : bool
        Keep every rendered frame in ``ServoResult.images``; pass each to ``on_frame`` (for logging)
        without keeping them (implied by ``keep_images``).
    supersample, roi : int, bool
        Renderer anti-aliasing factor (1 = off); render only the windows around the tracked marks while no
        frame image is kept (:mod:`vsplan.sim.roi_render`, the same features as the full frame).
    sensor, sensor_rng : SensorModel and numpy.random.Generator, optional
        The camera's sensor model (:mod:`vsplan.sim.sensor`; None: the noise-free render) and its generator.

    Returns
    -------
    ServoResult
        ``metrics``: the final pixel and pose errors (w.r.t. ``scene.wMc_goal``), ``max_tracking_error_px``, the
        camera-target distances; converged by the rule of :func:`noise_rule`'s inputs.

    Raises
    ------
    InvalidInputError
        Unknown method; missing / unconverged / mismatched plan, or a plan given to a regulator;
        invalid ``K_hat`` or ``d_star_hat``; views of the wrong shape. (Fewer than 4 marks is refused when
        the scene is built: :class:`~vsplan.errors.InvalidTargetError`.)
    NotRigidError
        ``eMc_hat`` is not a rigid transform.
    PointBehindCameraError, PointOutsideImageError, TargetNotVisibleError
        A mark behind the initial / desired camera or outside its image (:func:`check_views`), or not detected.
    """
    sv = servo if servo is not None else ServoConfig()
    spec = get_method(method)
    K_hat, d_hat, eMc_hat = _check_estimates(scene, K_hat, d_star_hat, eMc_hat)
    n = scene.target.n_marks  # >= 4: PlanarTarget refuses fewer (InvalidTargetError at scene building)
    _check_plan(scene, method, spec.planned, plan)
    if views is not None and (views.s_goal.shape != (n, 2) or views.s_init.shape != (n, 2)):
        raise InvalidInputError(f"views must hold ({n}, 2) points, got {views.s_goal.shape} / {views.s_init.shape}")
    check_views(scene)

    plant = make_plant(scene, eMc_hat, sv, noise, rng, keep_images=keep_images or frame_images,
                       supersample=supersample, roi=roi, sensor=sensor, sensor_rng=sensor_rng)  # fmt: skip
    if views is None:
        views = measure_views(plant, scene, keep_images=False, teach_frames=sv.teach_frames,
                              initial_frames=sv.initial_frames)  # fmt: skip
    _check_plan_goal(plan, views)
    knowledge = Knowledge(K_hat, d_hat, scene.oP, scene.intrinsics.image_size)
    inputs = ControllerInputs(
        knowledge, views.s_goal, plan, sv, current_depth=plant.true_depths, noise_px=measured_noise(views, noise)
    )
    controller, _ = make_controller(method, inputs)
    # A planned method ends on the plan's last image (the desired image given to the planner); the
    # regulators regulate to the measured desired image.
    s_goal = np.array(plan.features[-1], dtype=float) if plan is not None else views.s_goal

    scene.robot.set_joint_positions(scene.q_init)
    plant.reset_tracking(reference=views.s_init)
    settings = ServoSettings.from_config(sv, s_goal, scene.wMc_goal, keep_images=keep_images,
                                         **noise_rule(scene, views, s_goal, noise))  # fmt: skip
    loop_plant: Plant = plant if wrap_plant is None else wrap_plant(plant)
    return run_servo(loop_plant, controller, settings, on_frame=on_frame)


__all__ = ["PLAN_GOAL_TOLERANCE_PX", "plan_from_views", "run_experiment"]
