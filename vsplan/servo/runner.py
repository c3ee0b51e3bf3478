"""One closed-loop experiment on the PyBullet eye-in-hand plant: :func:`run_experiment`.

This is the glue the pipeline's servo stage and the sweeps call. Unlike :mod:`vsplan.servo.loop` it
imports the simulator (:mod:`vsplan.sim`, hence PyBullet); it imports no MCAP.

What a real eye-in-hand system knows and what it does not:

* the simulator renders with the *true* intrinsics ``K`` and mounts the camera with the *true* hand-eye
  transform ``eMc`` (:class:`~vsplan.sim.scene.PaperScene`);
* the controller normalizes pixels with the *estimated* intrinsics ``K_hat``, builds ``L-hat`` with the
  *estimated* ``d*-hat`` (planar target, Eq. 8-9) and the robot converts the camera screw into the
  flange screw with the *estimated* hand-eye ``eMc_hat`` (``BulletPlant(eMc_control=eMc_hat)``);
* the planner is fed with features *measured* in rendered images (:func:`capture_views`: robot at
  ``q_goal`` -> desired image, robot at ``q_init`` -> initial image), not with exact projections.

Per experiment::

    check inputs and views (named errors, before anything moves)
      -> plant = scene.make_plant(eMc_control=eMc_hat, ...)
      -> views (given, or captured now with the same plant and generator)
      -> robot at q_init, tracker started on the measured initial features
      -> controller (method) -> run_servo(plant, controller, ServoSettings) -> ServoResult

The same scene, inputs, settings and generator state give the same record (the renderer, the
detection and the kinematic robot are deterministic; noise comes only from ``rng``).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from vsplan.camera import InvalidInputError, PointBehindCameraError, project_points, validate_K
from vsplan.control import PBVS, ClassicalIBVS, Controller, Servo25D, TrajectoryTrackingIBVS
from vsplan.geometry import check_rigid, inv_pose, transform_points
from vsplan.planning import PlanResult, plan_known_target, plan_planar_target
from vsplan.planning.inputs import PointOutsideImageError
from vsplan.servo.loop import ServoResult, ServoSettings, run_servo
from vsplan.servo.plant import Plant
from vsplan.sim.plant import BulletPlant, NoiseSettings
from vsplan.sim.scene import PaperScene

Array = NDArray[np.float64]

#: The closed-loop methods. ``"tracking"`` is the paper's planned method (sec. 4, Eq. 14-16) on a
#: :class:`PlanResult` (on a plan made with ``repulsion=False`` it is the planned method without
#: repulsion); the others are the regulators of :mod:`vsplan.control`.
METHODS = ("tracking", "ibvs_current", "ibvs_desired", "ibvs_mean", "pbvs", "vs25d")
Method = Literal["tracking", "ibvs_current", "ibvs_desired", "ibvs_mean", "pbvs", "vs25d"]

#: ``lam`` when :attr:`ExperimentSettings.lam` is None: the tracking gain, or the regulators' gain.
DEFAULT_TRACKING_GAIN = 8.0
DEFAULT_REGULATOR_GAIN = 0.5
#: Reference speed when neither ``plan_dt`` nor ``max_speed_px_s`` is given: this many image widths per
#: second for the fastest planned point (160 px/s at 640x480, 80 px/s at 320x240: the same camera motion).
DEFAULT_SPEED_WIDTHS_PER_S = 0.25
#: A plan whose last sample is farther than this (px) from the measured desired image is refused.
PLAN_GOAL_TOLERANCE_PX = 5.0


class TargetNotVisibleError(InvalidInputError):
    """A captured initial or desired image does not show every mark (the tracker's reason is given)."""


@dataclass(frozen=True)
class ExperimentSettings:
    r"""Gains, timing, measurement and termination of :func:`run_experiment`.

    The defaults are the ones measured to make the planned method converge robustly on the paper's case
    at 640x480 on the gantry, with exact parameters and with +20 % error on ``fx, fy, u0, v0`` and
    ``d*`` (``tests/test_servo_sim_paper.py``):

    * **Reference timing** -- ``max_speed_px_s`` (default ``0.25 * width`` px/s, i.e. 160 px/s at
      640x480): the plan is re-parameterized by the image arc length of its fastest point and traversed
      at that constant speed (:class:`~vsplan.control.TrajectoryTrackingIBVS`), so the duration does not
      depend on the planner's step length. With ``plan_dt = dt`` instead (the paper's one sample per
      period) it does: with ``step = 0.01`` the marks move up to 15 px per frame at 640x480 (beyond a
      15 px tracking gate) and unevenly; with ``step = 0.002`` the paper's path (1700-2200 samples) takes
      68-88 s. At 160 px/s the reference moves 6.4 px per frame and the paper's path takes 10-14 s.
    * **Feed-forward** -- ``"forward"``: ``L-hat^+ (s*_{k+1} - s*_k) / dt``, the motion of the reference
      over the period the twist is applied. The paper's backward difference lags one frame. Measured on
      the paper's case at 640x480 (known target, exact parameters, these defaults): max tracking error
      0.35 px forward, 6.4 px backward, 20.5 px without feed-forward.
    * **Tracking gain** -- ``lam = 8`` (1/s), ``lam dt = 0.32`` per frame. With a 20 % calibration error
      the feed-forward is wrong by about 20 % and the planned image trajectories are not exactly
      realizable by the true camera (the plan's homographies ``K_hat H K_hat^-1`` are not Euclidean in the
      true camera; best-fit residual up to 4.6 px on the paper's case), so the tracking error is about
      ``0.2 v / lam`` plus that residual. Measured on the paper's case at 640x480 (planar plan with
      +20 % on ``K`` and ``d*``, alpha 45 px, 160 px/s): max tracking error 19.7 px at ``lam = 4``,
      11.8 px at ``lam = 8``, 9.1 px at ``lam = 12``. 8 keeps the marks 38 px from the border while
      staying far from the discrete loop's stability limit (``lam dt`` well below 1 with a 20 % model
      error). With exact parameters the max tracking error is 0.35-0.4 px.
    * **Final gain** -- ``lam_final = 1.5`` (1/s) on the constant final reference (sec. 5, "a small
      gain"): the error left at the end of the path (0.2-0.4 px exact, 5.4 px with 20 % errors) is
      brought under 0.5 px in 1.8 s instead of 5.6 s with 0.5.
    * **Regulator gain** -- the baselines (IBVS, PBVS, 2.5D) use ``lam = 0.5`` unless given: on the
      paper's case ``lam = 1`` saturates the wrist (2 rad/s) and PBVS's first frame moves a mark
      30.3 px (the gate is 30 px at 640x480), i.e. the tracker, not the method, would fail; with 0.5 the
      baselines fail because a mark leaves the image.

    Attributes
    ----------
    dt : float
        Control period (s), 1/25 s.
    substeps : int
        Kinematic integration sub-steps per period of :class:`~vsplan.sim.plant.BulletPlant`.
    lam : float or None
        Gain (1/s): the tracking gain for ``"tracking"``, the regulator gain otherwise. None: the
        method's default (:data:`DEFAULT_TRACKING_GAIN` or :data:`DEFAULT_REGULATOR_GAIN`).
    lam_final : float
        Gain on the constant final reference after the path has ended (1/s, ``"tracking"`` only).
    feedforward : {"forward", "backward", "none"}
        Feed-forward term of the tracking law (see :class:`~vsplan.control.TrajectoryTrackingIBVS`).
    max_speed_px_s : float or None
        Image speed of the fastest reference point (px/s). None (and no ``plan_dt``): ``0.25 * width``.
    plan_dt : float or None
        Seconds per plan sample instead (exclusive with ``max_speed_px_s``; ``dt`` = the paper's).
    ibvs_depth : {"desired", "true"}
        Depths of the current points in ``L(s, Z)`` for ``"ibvs_current"`` / ``"ibvs_mean"``:
        ``"desired"`` the desired depths ``Z*-hat`` (what point IBVS without depth measurement uses),
        ``"true"`` the simulator's ground-truth depths (a perfect depth sensor).
    max_time_s : float
        Simulated-time budget (s): ``timeout`` after it.
    tol_px : float
        Convergence: every feature within ``tol_px`` of the goal image (px) ...
    tol_translation_m, tol_rotation_rad : float
        ... and the true camera pose within these of the goal pose (m, rad). The fixed point of every
        image-based law is ``s = s*``, which the true camera shows only at the goal pose whatever
        ``K_hat``, so a calibration error changes the approach, not the end point. The defaults
        (2 mm, 0.2 deg) are looser than the pose error measured when the planned method reaches 0.5 px
        on the paper's case at 640x480 (0.2-0.6 mm, 0.02-0.08 deg, with or without 20 % error), so there
        the pixel criterion decides; at 320x240 (half the focal length: a 0.5 px residual allows
        ~1.3 mm / 0.2 deg along the weakly observable ``t_x``/``w_y`` combination) the regulators keep
        going until the pose criterion holds too.
    max_distance_m : float
        Divergence: camera-target distance beyond this (m).
    damping : float
        Damped-least-squares ``lambda`` of the robot's Jacobian inverse.
    gate_px : float or None
        Tracking gate (px per frame). None: ``15 * width / 320`` (the same angle at every image size).
    keep_images : bool
        Keep every rendered frame in ``ServoResult.images``.
    frame_images : bool
        Attach the rendered frame to every observation, i.e. pass it to ``on_frame`` (for logging),
        without keeping them all in the result. Implied by ``keep_images``.
    """

    dt: float = 1.0 / 25.0
    substeps: int = 4
    lam: float | None = None
    lam_final: float = 1.5
    feedforward: Literal["forward", "backward", "none"] = "forward"
    max_speed_px_s: float | None = None
    plan_dt: float | None = None
    ibvs_depth: Literal["desired", "true"] = "desired"
    max_time_s: float = 60.0
    tol_px: float = 0.5
    tol_translation_m: float = 2e-3
    tol_rotation_rad: float = float(np.deg2rad(0.2))
    max_distance_m: float = 5.0
    damping: float = 1e-3
    gate_px: float | None = None
    keep_images: bool = False
    frame_images: bool = False

    def __post_init__(self) -> None:
        positive = ["dt", "lam_final", "max_time_s", "tol_px", "tol_translation_m", "tol_rotation_rad",
                    "max_distance_m"]  # fmt: skip
        positive += [n for n in ("lam", "max_speed_px_s", "plan_dt", "gate_px") if getattr(self, n) is not None]
        for name in positive:
            v = float(getattr(self, name))
            if not (math.isfinite(v) and v > 0):
                raise InvalidInputError(f"settings.{name} must be finite and > 0, got {v}")
        if int(self.substeps) < 1:
            raise InvalidInputError(f"settings.substeps must be >= 1, got {self.substeps}")
        if not (math.isfinite(self.damping) and self.damping >= 0):
            raise InvalidInputError(f"settings.damping must be >= 0, got {self.damping}")
        if self.max_speed_px_s is not None and self.plan_dt is not None:
            raise InvalidInputError("settings: give max_speed_px_s or plan_dt, not both")
        if self.feedforward not in ("forward", "backward", "none"):
            raise InvalidInputError(f"settings.feedforward must be forward, backward or none, got {self.feedforward!r}")
        if self.ibvs_depth not in ("desired", "true"):
            raise InvalidInputError(f"settings.ibvs_depth must be 'desired' or 'true', got {self.ibvs_depth!r}")

    def gain(self, method: str) -> float:
        """The gain ``lam`` used for ``method`` (1/s)."""
        if self.lam is not None:
            return float(self.lam)
        return DEFAULT_TRACKING_GAIN if method == "tracking" else DEFAULT_REGULATOR_GAIN

    def gate(self, width: int) -> float:
        """Tracking gate (px) for an image ``width`` px wide."""
        return float(self.gate_px) if self.gate_px is not None else 15.0 * width / 320.0


@dataclass(frozen=True)
class CapturedViews:
    """The desired and initial images as measured in the simulator.

    Attributes
    ----------
    s_goal, s_init : ndarray, shape (N, 2)
        Measured mark centroids (px), target model order, with the robot at ``q_goal`` / ``q_init``.
    image_goal, image_init : ndarray, shape (H, W, 3), uint8
        The images they were measured in (with the plant's noise, if any).
    """

    s_goal: Array
    s_init: Array
    image_goal: NDArray[np.uint8] | None
    image_init: NDArray[np.uint8] | None

    @property
    def n_marks(self) -> int:
        """Number of marks ``N``."""
        return int(self.s_goal.shape[0])


# ------------------------------------------------------------------------------------------- checks
def check_views(scene: PaperScene) -> None:
    """Refuse a scene whose initial or desired camera does not see every mark (before rendering).

    With the true intrinsics and poses: every mark centre must be in front of the camera and inside the
    image with at least its disk radius (approximated by ``f r / Z``, px) of margin.

    Raises
    ------
    PointBehindCameraError
        A mark is behind (or in the plane of) the initial or desired camera.
    PointOutsideImageError
        A mark (its disk) is not entirely inside the initial or desired image.
    """
    K = scene.intrinsics.K
    w, h = scene.intrinsics.image_size
    f = max(scene.intrinsics.fx, scene.intrinsics.fy)
    for which, wMc in (("initial", scene.wMc_init), ("desired", scene.wMc_goal)):
        cP = transform_points(inv_pose(wMc) @ scene.wMo, scene.oP)
        Z = cP[:, 2]
        if np.any(Z <= 0):
            j = int(np.argmin(Z))
            raise PointBehindCameraError(
                f"{which} camera: target mark {j} is behind the camera (Z = {Z[j]:.3f} m); "
                f"the target must be in front of both the initial and the desired camera"
            )
        p, _ = project_points(cP, K)
        r = f * scene.target.disk_radius / Z
        margin = np.minimum.reduce([p[:, 0], w - p[:, 0], p[:, 1], h - p[:, 1]]) - r
        if np.any(margin <= 0):
            j = int(np.argmin(margin))
            raise PointOutsideImageError(
                f"{which} image: target mark {j} at ({p[j, 0]:.1f}, {p[j, 1]:.1f}) px (disk radius {r[j]:.1f} px) "
                f"is not inside the {w}x{h} image"
            )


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


# ------------------------------------------------------------------------------------------ capture
def make_plant(
    scene: PaperScene,
    eMc_hat: ArrayLike | None = None,
    settings: ExperimentSettings | None = None,
    noise: NoiseSettings | None = None,
    rng: np.random.Generator | None = None,
) -> BulletPlant:
    """The :class:`BulletPlant` of an experiment: true ``K`` and ``eMc`` render, ``eMc_hat`` controls.

    Parameters
    ----------
    scene : PaperScene
    eMc_hat : array_like, shape (4, 4), optional
        Hand-eye estimate used for the camera -> flange screw conversion (default: the true ``eMc``).
    settings : ExperimentSettings, optional
        ``dt``, ``substeps``, ``damping``, ``gate_px``, ``keep_images``.
    noise : NoiseSettings, optional
    rng : numpy.random.Generator, optional
        Required when ``noise`` is enabled.
    """
    st = settings if settings is not None else ExperimentSettings()
    return scene.make_plant(
        dt=st.dt, substeps=st.substeps, noise=noise, rng=rng, gate=st.gate(scene.intrinsics.width),
        damping=st.damping, keep_images=st.keep_images or st.frame_images, eMc_control=eMc_hat,
    )  # fmt: skip


def _capture(plant: BulletPlant, scene: PaperScene, keep_images: bool = True) -> CapturedViews:
    out = {}
    keep = plant.keep_images
    plant.keep_images = keep_images
    try:
        for which, q in (("desired", scene.q_goal), ("initial", scene.q_init)):
            scene.robot.set_joint_positions(q)
            plant.reset_tracking()
            obs = plant.observe()
            if obs.lost is not None:
                raise TargetNotVisibleError(f"{which} image: not every mark is measured: {obs.lost}")
            out[which] = obs
    finally:
        plant.keep_images = keep
    return CapturedViews(
        s_goal=np.array(out["desired"].features, dtype=float),
        s_init=np.array(out["initial"].features, dtype=float),
        image_goal=out["desired"].image if keep_images else None,
        image_init=out["initial"].image if keep_images else None,
    )


def capture_views(
    scene: PaperScene,
    noise: NoiseSettings | None = None,
    rng: np.random.Generator | None = None,
    settings: ExperimentSettings | None = None,
    keep_images: bool = True,
) -> CapturedViews:
    """Measure the desired image (robot at ``q_goal``) and the initial image (robot at ``q_init``).

    The correspondence is started against the pinhole projection of the model at the true pose (the
    simulator standing in for an operator clicking the marks); the centroids themselves are measured in
    the rendered images. The robot is left at ``q_init``.

    Parameters
    ----------
    scene : PaperScene
    noise : NoiseSettings, optional
        Image / centroid noise of the capture.
    rng : numpy.random.Generator, optional
        Required with ``noise``.
    settings : ExperimentSettings, optional
        Plant settings (``gate_px``, ``dt``, ...).
    keep_images : bool
        Return the two images too.

    Returns
    -------
    CapturedViews

    Raises
    ------
    PointBehindCameraError, PointOutsideImageError
        See :func:`check_views`.
    TargetNotVisibleError
        A mark is not detected in one of the rendered images (touching the border, merged, ...).
    """
    check_views(scene)
    plant = make_plant(scene, settings=settings, noise=noise, rng=rng)
    return _capture(plant, scene, keep_images)


def plan_from_views(
    scene: PaperScene,
    views: CapturedViews,
    target: Literal["known", "planar"],
    K_hat: ArrayLike,
    d_star_hat: float,
    **options: object,
) -> PlanResult:
    """Plan on measured views with the estimates (sec. 2 or sec. 3).

    Parameters
    ----------
    scene : PaperScene
        For the image size and, for ``"known"``, the target model ``oP`` (m).
    views : CapturedViews
    target : {"known", "planar"}
        :func:`~vsplan.planning.plan_known_target` (model + ``K_hat``) or
        :func:`~vsplan.planning.plan_planar_target` (``K_hat``, ``d_star_hat``).
    K_hat : array_like, shape (3, 3)
    d_star_hat : float
        m (planar only; it scales the planned translations).
    **options
        :class:`~vsplan.planning.PlannerOptions` fields (``alpha``, ``repulsion``, ...).
    """
    size = scene.intrinsics.image_size
    if target == "known":
        return plan_known_target(scene.oP, views.s_init, views.s_goal, K_hat, size, **options)  # type: ignore[arg-type]
    if target == "planar":
        return plan_planar_target(views.s_init, views.s_goal, K_hat, size, d_star_hat, **options)  # type: ignore[arg-type]
    raise InvalidInputError(f"target must be 'known' or 'planar', got {target!r}")


# ------------------------------------------------------------------------------------- controllers
def goal_depths(s_goal: Array, K_hat: Array, d_star_hat: float, n_star: ArrayLike = (0.0, 0.0, 1.0)) -> Array:
    """Desired depths ``Z*-hat_j = d*-hat / (n*^T m*_j)`` (m), shape (N,), for the regulators' ``L(s*, Z*)``.

    ``m*_j`` are the desired points normalized with ``K_hat`` (homogeneous), ``n*`` the plane normal in
    the goal frame (default its optical axis: the fronto-parallel paper case, where ``Z*-hat = d*-hat``).
    Every method then knows the same about depth as the planar planned method: ``d*-hat``.
    """
    n = np.asarray(n_star, dtype=float).reshape(3)
    m = np.column_stack(((s_goal - K_hat[:2, 2]) / np.diag(K_hat)[:2], np.ones(len(s_goal))))
    den = m @ n
    if np.any(den <= 0):
        raise PointBehindCameraError("goal_depths: a desired point is not in front of the plane's normal")
    return float(d_star_hat) / den


def make_controller(
    method: str,
    scene: PaperScene,
    plant: BulletPlant,
    views: CapturedViews,
    plan: PlanResult | None,
    K_hat: Array,
    d_star_hat: float,
    settings: ExperimentSettings,
) -> tuple[Controller, Array]:
    """The controller of ``method`` and the goal image its convergence is judged on, shape (N, 2) px.

    ``"tracking"`` ends on ``plan.features[-1]`` (the desired image given to the planner); the
    regulators regulate to ``views.s_goal``.
    """
    lam = settings.gain(method)
    if method == "tracking":
        assert plan is not None
        timing: dict[str, float] = {}
        if settings.plan_dt is not None:
            timing["plan_dt"] = settings.plan_dt
        else:
            speed = settings.max_speed_px_s
            timing["max_speed_px_s"] = (
                float(speed) if speed is not None else DEFAULT_SPEED_WIDTHS_PER_S * scene.intrinsics.width
            )
        ctl: Controller = TrajectoryTrackingIBVS.from_plan(
            plan, K_hat, settings.dt, d_star_hat=d_star_hat, lam=lam, lam_final=settings.lam_final,
            feedforward=settings.feedforward, **timing,
        )  # fmt: skip
        return ctl, np.array(plan.features[-1], dtype=float)
    s_goal = views.s_goal
    if method in ("ibvs_current", "ibvs_desired", "ibvs_mean"):
        depth = None
        if method != "ibvs_desired" and settings.ibvs_depth == "true":

            def depth() -> Array:
                return plant.projected_marks()[1]

        ctl = ClassicalIBVS(
            s_goal, goal_depths(s_goal, K_hat, d_star_hat), K_hat, lam=lam,
            interaction=method.removeprefix("ibvs_"), current_depth=depth,
        )  # fmt: skip
    elif method == "pbvs":
        ctl = PBVS(scene.oP, s_goal, K_hat, lam=lam)
    elif method == "vs25d":
        ctl = Servo25D(s_goal, K_hat, d_star_hat, lam=lam)
    else:  # pragma: no cover - checked by run_experiment
        raise InvalidInputError(f"unknown method {method!r}")
    return ctl, s_goal


# ------------------------------------------------------------------------------------------ the run
def run_experiment(
    scene: PaperScene,
    method: Method | str,
    plan: PlanResult | None,
    K_hat: ArrayLike,
    d_star_hat: float,
    eMc_hat: ArrayLike,
    settings: ExperimentSettings | None = None,
    *,
    views: CapturedViews | None = None,
    noise: NoiseSettings | None = None,
    rng: np.random.Generator | None = None,
    on_frame: Callable[[dict[str, Any], dict[str, Any], Any], None] | None = None,
    wrap_plant: Callable[[Plant], Plant] | None = None,
) -> ServoResult:
    """Build and run one closed-loop experiment on the PyBullet plant.

    Parameters
    ----------
    scene : PaperScene
        World, robot, target, true intrinsics and hand-eye, ``q_init`` / ``q_goal``
        (:func:`~vsplan.sim.scene.build_paper_scene`). The robot is moved; the scene stays usable.
    method : {"tracking", "ibvs_current", "ibvs_desired", "ibvs_mean", "pbvs", "vs25d"}
        ``"tracking"``: the paper's tracking of ``plan`` (Eq. 14-16); the planned method without
        repulsion is ``"tracking"`` on a plan made with ``repulsion=False``. ``"ibvs_*"``: classical IBVS
        with ``L-hat`` at the current / desired features or their mean (depths: ``settings.ibvs_depth``,
        desired depths :func:`goal_depths`); ``"pbvs"``: PnP with the target model and ``K_hat``;
        ``"vs25d"``: 2 1/2 D visual servoing (homography, ``d*-hat``).
    plan : PlanResult or None
        Required for ``"tracking"`` (converged, same image size and number of marks); must be None for
        the regulators.
    K_hat : array_like, shape (3, 3)
        Estimated intrinsics (px): normalization, ``L-hat``, PnP, homography.
    d_star_hat : float
        Estimated distance of the target plane to the desired camera (m): ``L(s*_k, rho_k d*-hat)`` of
        a planar plan (Eq. 8-9), the regulators' desired depths, 2.5D's ``Z*-hat``.
    eMc_hat : array_like, shape (4, 4)
        Estimated hand-eye transform: converts the controller's camera screw into the flange screw.
    settings : ExperimentSettings, optional
        Gains, timing, tolerances (defaults documented there).
    views : CapturedViews, optional
        The measured desired and initial images, e.g. the ones the plan was made from. Default: captured
        now (:func:`capture_views` semantics) with this experiment's plant and ``rng``.
    noise : NoiseSettings, optional
        Measurement noise of the plant during the loop (and the capture, if ``views`` is None).
    rng : numpy.random.Generator, optional
        Required with ``noise``; the only source of randomness.
    on_frame : callable, optional
        Forwarded to :func:`~vsplan.servo.loop.run_servo`: called after every frame with
        ``(frame, info, image)`` (``image`` is None unless ``settings.frame_images`` or ``keep_images``).
    wrap_plant : callable, optional
        ``Plant -> Plant`` applied to the plant the loop runs on, after the views are captured and the
        tracker started (e.g. fault injection, :class:`vsplan.servo.faults.FaultyPlant`). The capture and
        the controller (its depth callback) use the unwrapped plant.

    Returns
    -------
    ServoResult
        ``metrics`` carries the final pixel error, the final pose error (``final_translation_error_mm``,
        ``final_rotation_error_deg`` w.r.t. ``scene.wMc_goal``), ``max_tracking_error_px`` (tracking) and
        the camera-target distances (retreat = ``max_distance_m - initial_distance_m``).

    Raises
    ------
    InvalidInputError
        Unknown method; missing / unconverged / mismatched plan, or a plan given to a regulator;
        invalid ``K_hat`` or ``d_star_hat``; views of the wrong shape. (Fewer than 4 marks is refused when
        the scene is built: :class:`~vsplan.sim.target.InvalidTargetError`.)
    NotRigidError
        ``eMc_hat`` is not a rigid transform.
    PointBehindCameraError, PointOutsideImageError
        A mark is behind the initial / desired camera or outside its image (:func:`check_views`).
    TargetNotVisibleError
        A mark is not detected in the captured initial or desired image.
    """
    st = settings if settings is not None else ExperimentSettings()
    if method not in METHODS:
        raise InvalidInputError(f"unknown method {method!r}; expected one of {METHODS}")
    K_hat, d_hat, eMc_hat = _check_estimates(scene, K_hat, d_star_hat, eMc_hat)
    n = scene.target.n_marks  # >= 4: PlanarTarget refuses fewer (InvalidTargetError at scene building)
    if method == "tracking":
        if plan is None:
            raise InvalidInputError("method 'tracking' needs a plan (PlanResult); got None")
        if not plan.converged:
            raise InvalidInputError(f"the plan did not converge (status {plan.status}): {plan.message}")
        if tuple(plan.image_size) != scene.intrinsics.image_size:
            raise InvalidInputError(
                f"the plan is for a {plan.image_size} image, the scene's camera is {scene.intrinsics.image_size}"
            )
        if plan.features.shape[1] != n:
            raise InvalidInputError(f"the plan has {plan.features.shape[1]} points, the target {n} marks")
    elif plan is not None:
        raise InvalidInputError(f"method {method!r} is a regulator without a plan: pass plan=None")
    if views is not None and (views.s_goal.shape != (n, 2) or views.s_init.shape != (n, 2)):
        raise InvalidInputError(f"views must hold ({n}, 2) points, got {views.s_goal.shape} / {views.s_init.shape}")
    check_views(scene)

    plant = make_plant(scene, eMc_hat, st, noise, rng)
    if views is None:
        views = _capture(plant, scene, keep_images=False)
    if method == "tracking":
        assert plan is not None
        gap = float(np.abs(plan.features[-1] - views.s_goal).max())
        if gap > PLAN_GOAL_TOLERANCE_PX:
            raise InvalidInputError(
                f"the plan ends {gap:.1f} px from the measured desired image (> {PLAN_GOAL_TOLERANCE_PX:g} px): "
                f"it was made for another scene or desired pose"
            )
    controller, s_goal = make_controller(method, scene, plant, views, plan, K_hat, d_hat, st)

    scene.robot.set_joint_positions(scene.q_init)
    plant.reset_tracking(reference=views.s_init)
    servo = ServoSettings(
        s_goal=s_goal, wMc_goal=scene.wMc_goal, max_time_s=st.max_time_s, tol_px=st.tol_px,
        tol_translation_m=st.tol_translation_m, tol_rotation_rad=st.tol_rotation_rad,
        max_distance_m=st.max_distance_m, keep_images=st.keep_images,
    )  # fmt: skip
    loop_plant: Plant = plant if wrap_plant is None else wrap_plant(plant)
    return run_servo(loop_plant, controller, servo, on_frame=on_frame)


__all__ = [
    "DEFAULT_REGULATOR_GAIN",
    "DEFAULT_SPEED_WIDTHS_PER_S",
    "DEFAULT_TRACKING_GAIN",
    "METHODS",
    "Method",
    "PLAN_GOAL_TOLERANCE_PX",
    "CapturedViews",
    "ExperimentSettings",
    "TargetNotVisibleError",
    "capture_views",
    "check_views",
    "goal_depths",
    "make_controller",
    "make_plant",
    "plan_from_views",
    "run_experiment",
]
