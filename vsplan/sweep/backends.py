"""The two simulators a sweep trial runs on: :class:`ProjectionBackend` and :class:`RenderedBackend`.

A trial (:mod:`vsplan.sweep.trial`) needs from its backend the measured views and one closed-loop run per
method; both backends build their controllers through the method registry
(:func:`vsplan.methods.make_controller`) from what the system knows (``K_hat``, ``d*-hat``, the target
model, the measured desired image, the plan) and the sweep's ``[servo]`` section
(:class:`vsplan.config.ServoConfig`, the experiment's):

Both apply the sweep's ``[faults]`` (the experiment's keys) through :class:`vsplan.servo.faults.FaultyPlant`.

* ``mode = "projection"`` (:class:`ProjectionBackend`): a free-flying camera with exact projections
  (+ seeded pixel noise), :class:`~vsplan.servo.projection.ProjectionPlant`; marks are lost when they
  leave the image; a hand-eye error through :class:`HandEyeErrorPlant`. The world is the goal camera frame.
* ``mode = "rendered"`` (:class:`RenderedBackend`): the scenario as a :class:`~vsplan.sim.scene.PaperScene`
  built by :func:`vsplan.sim.scene.build_scene` (z up, the goal camera looks straight down from
  ``distance_m`` above the world origin, the robot carries the camera with
  :data:`vsplan.sim.scene.DEFAULT_EMC`); the views are captured with
  :func:`vsplan.sim.views.capture_views` (rendered images, blob detection) and every method is one
  :func:`vsplan.experiment.run_experiment` (true ``K`` and ``eMc`` render, ``K_hat``, ``d*-hat`` and
  ``eMc-hat = eMc cMc-hat`` control). PyBullet is imported when a rendered backend is made.
"""

from __future__ import annotations

import math
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike

from vsplan._types import Array
from vsplan.errors import InvalidInputError, UnreachablePoseError, UnreachableScenarioError, ViewError
from vsplan.geometry import inv_pose, make_pose, twist_transform
from vsplan.methods import ControllerInputs, Knowledge, make_controller
from vsplan.planning import PlanResult
from vsplan.planning.joint_limits import JointLimitSettings
from vsplan.plant import ActuationResult, Observation, Plant
from vsplan.robot_models import ARM_HAND_EYE, ARMS
from vsplan.servo.faults import FaultSettings, FaultyPlant
from vsplan.servo.loop import ServoResult, ServoSettings, run_servo
from vsplan.servo.projection import ProjectionPlant
from vsplan.sweep.occluders import OccludingPlant, trial_occluders, with_occluders
from vsplan.sweep.scenarios import STREAM_FAULTS, STREAM_NOISE, STREAM_VIEWS, Scenario, clearance_m, trial_generator
from vsplan.sweep.sweep_config import SweepConfig
from vsplan.teach import TaughtView, measure_at_rest, teach_view, view_information, view_pose

#: The rendered camera's sensor noise (``[sensor]``) of trial ``i``: the captured views', each closed-loop run's
#: (every method of a trial the same draws) and the measurement of the centroid noise at rest; streams of
#: their own (after the planner's 6), so the geometry, calibration, pixel-noise, fault and planner draws stay those
#: of a sweep without a sensor.
STREAM_SENSOR_VIEWS = 7
STREAM_SENSOR = 8
STREAM_SENSOR_NOISE = 9


class Backend(Protocol):
    """What a trial needs from a simulator: the measured views, and one closed-loop run per method."""

    def views(self) -> tuple[Array, Array]:
        """Measured ``(s_init, s_goal)`` (px)."""
        ...

    def servo(self, method: str, plan: PlanResult | None, s_init: Array, s_goal: Array) -> tuple[ServoResult, float]:
        """Run ``method`` from the initial pose (a fresh plant, the trial's noise stream); result and gain used."""
        ...

    def joint_limits(self) -> JointLimitSettings | None:
        """The robot as the planner may know it (``plan.joint_limit_gain > 0``), or None."""
        ...

    def centroid_noise_px(self) -> float:
        """The largest per-mark centroid std at rest at the initial pose (px), NaN where not measured."""
        ...

    def close(self) -> None: ...


#: The global planner's random stream of a trial (after vsplan.sweep.scenarios' streams 0-4 and the occluders' 5).
STREAM_PLAN = 6


def mark_radius_m(cfg: SweepConfig | None, oP: Array | None = None) -> float:
    """Radius (m) of the marks the planners are told about: in rendered mode the disks' radius
    (``target.disk_radius_mm``) or a marker's quiet zone (:func:`vsplan.sweep.scenarios.clearance_m` of the
    model ``oP``); 0 (point features: exact projections) in projection mode or without a config."""
    if cfg is None or cfg.mode != "rendered":
        return 0.0
    return 1e-3 * cfg.target.disk_radius_mm if oP is None else clearance_m(cfg, oP)


def knowledge(sc: Scenario, cfg: SweepConfig | None = None) -> Knowledge:
    """What the trial's planners and controllers are told: ``K_hat``, ``d*-hat``, the target model, the
    marks' radius (:func:`mark_radius_m`), and the global planner's seed (the trial's stream
    :data:`STREAM_PLAN`, ``SeedSequence(seed, spawn_key=(trial, STREAM_PLAN))``)."""
    seed = None if cfg is None else np.random.SeedSequence(int(cfg.seed), spawn_key=(int(sc.trial), STREAM_PLAN))
    return Knowledge(sc.K_hat, sc.d_star_hat, sc.model_points, sc.intrinsics.image_size,
                     mark_radius_m=mark_radius_m(cfg, sc.model_points), plan_seed=seed)  # fmt: skip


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

    def true_depths(self) -> Array:
        """True depths of the marks (the wrapped plant's)."""
        return self.inner.true_depths()  # type: ignore[attr-defined]


class ProjectionBackend:
    """Free-flying camera: the world is the goal camera frame (goal pose = identity)."""

    def __init__(self, cfg: SweepConfig, sc: Scenario) -> None:
        self.cfg = cfg
        self.sc = sc
        self.taught: TaughtView | None = None  # the desired image's measurement (views())

    def _raw_plant(self, wMc0: Array, rng: np.random.Generator | None) -> ProjectionPlant:
        sc = self.sc
        return ProjectionPlant(
            sc.model_points, sc.gMo, sc.intrinsics, wMc0, dt=self.cfg.servo.dt,
            noise_px=sc.noise_px, rng=rng if sc.noise_px > 0 else None,
        )  # fmt: skip

    def views(self) -> tuple[Array, Array]:
        """The desired image taught at the goal (:func:`~vsplan.teach.teach_view`: the mean of
        ``servo.teach_frames`` noisy frames), then the initial image measured at rest at the initial pose
        (:func:`~vsplan.teach.measure_at_rest`: the mean of ``servo.initial_frames``), from the trial's view
        stream."""
        rng = trial_generator(self.cfg.seed, self.sc.trial, STREAM_VIEWS)
        goal = self._raw_plant(np.eye(4), rng)
        self.taught = teach_view(lambda: goal.observe().features, self.cfg.servo.teach_frames)
        initial = self._raw_plant(self.sc.gMi, rng)
        s_init = measure_at_rest(lambda: initial.observe().features, self.cfg.servo.initial_frames)
        return s_init, self.taught.s_goal

    def plant(self) -> Plant:
        """A :class:`~vsplan.servo.projection.ProjectionPlant` at ``gMi``.

        Wrapped in :class:`HandEyeErrorPlant` when the scenario has a hand-eye error.
        """
        raw = self._raw_plant(self.sc.gMi, trial_generator(self.cfg.seed, self.sc.trial, STREAM_NOISE))
        plant = (
            raw
            if np.allclose(self.sc.cMc_hat, np.eye(4), atol=0.0, rtol=0.0)
            else HandEyeErrorPlant(raw, self.sc.cMc_hat)
        )
        occluders = trial_occluders(self.cfg, self.sc)  # [occluders]: marks behind them are lost
        return OccludingPlant(plant, occluders, self.sc.intrinsics.K) if occluders else plant

    def servo(self, method: str, plan: PlanResult | None, s_init: Array, s_goal: Array) -> tuple[ServoResult, float]:
        """:func:`~vsplan.servo.loop.run_servo` of the method's controller on :meth:`plant`.

        Convergence is judged on the measured desired image ``s_goal`` for every method. The ``[faults]``
        (drops, latency, occlusion) wrap the plant in a :class:`~vsplan.servo.faults.FaultyPlant` drawing from
        the trial's fault stream; an occluded mark's feature is blanked (no renderer to hide it in).
        """
        sv = self.cfg.servo
        plant = self.plant()
        kn = with_occluders(knowledge(self.sc, self.cfg), self.sc, trial_occluders(self.cfg, self.sc))
        inputs = ControllerInputs(
            kn,
            s_goal,
            plan,
            sv,
            current_depth=plant.true_depths,  # type: ignore[attr-defined]
            noise_px=self._taught_noise(),
            planner=self.cfg.plan,
        )
        ctl, gain = make_controller(method, inputs)
        settings = ServoSettings.from_config(sv, s_goal, np.eye(4), **self._noise_rule(s_goal))
        faults = FaultSettings.from_config(self.cfg.faults)
        if faults.enabled:
            rng = trial_generator(self.cfg.seed, self.sc.trial, STREAM_FAULTS)
            plant = FaultyPlant(plant, faults, rng=rng)
        return run_servo(plant, ctl, settings), gain

    def _taught_noise(self) -> float:
        """The pixel noise the controller is given (px): the one measured while teaching the desired image
        (:attr:`vsplan.teach.TaughtView.noise_px`, over more than one frame), else the declared one."""
        if self.taught is not None and self.taught.frames > 1:
            return float(self.taught.noise_px)
        return float(self.sc.noise_px)

    def _noise_rule(self, s_goal: Array) -> dict[str, Any]:
        """The convergence rule's noise inputs (:class:`~vsplan.servo.loop.ServoSettings`): the declared noise
        ``faults.pixel_noise_px``, the frames the desired image was averaged over, and the pose it implies
        (:func:`~vsplan.teach.view_pose`); noise-free: none (the one-frame rule on the true goal)."""
        if self.sc.noise_px <= 0:
            return {}
        frames = self.taught.frames if self.taught is not None else 1
        sc = self.sc
        gMv = view_pose(sc.model_points, s_goal, sc.intrinsics.K, sc.gMo)
        info = None if gMv is None else view_information(sc.model_points, sc.intrinsics.K, inv_pose(gMv) @ sc.gMo)
        return {"noise_px": sc.noise_px, "teach_frames": frames, "wMc_view": gMv, "view_information": info}

    def joint_limits(self) -> None:
        """None: a free-flying camera has no joints (the config refuses ``plan.joint_limit_gain`` here)."""
        return None

    def centroid_noise_px(self) -> float:
        """NaN: no images (the pixel noise is ``noise_px``, drawn per trial)."""
        return math.nan

    def close(self) -> None:
        """Nothing to release."""


class RenderedBackend:
    """PyBullet world of one trial (see the module docstring); close it to disconnect.

    Raises
    ------
    UnreachableScenarioError
        The robot cannot reach the goal or the initial camera pose.
    """

    def __init__(self, cfg: SweepConfig, sc: Scenario) -> None:
        from vsplan.sim.bullet_plant import NoiseSettings
        from vsplan.sim.scene import W_R_GOAL, build_scene
        from vsplan.sim.sensor import SensorModel
        from vsplan.vision.fiducials import MarkerSpec

        self.cfg = cfg
        self.sc = sc
        wMc_goal = make_pose(W_R_GOAL, [0.0, 0.0, float(sc.gMo[2, 3])])
        arm = cfg.rendered.robot in ARMS  # the arms as in configs/robots: flange-mounted camera, dynamics
        try:
            self.scene = build_scene(
                sc.intrinsics, sc.model_points, 1e-3 * cfg.target.disk_radius_mm, wMc_goal @ sc.gMo, wMc_goal,
                wMc_goal @ sc.gMi, robot=cfg.rendered.robot, eMc=ARM_HAND_EYE if arm else None,
                actuation="dynamic" if arm else "kinematic", marker=MarkerSpec.from_config(cfg.target),
            )  # fmt: skip
        except UnreachablePoseError as exc:
            raise UnreachableScenarioError(str(exc)) from None
        self.eMc_hat = self.scene.eMc @ sc.cMc_hat
        self.noise = NoiseSettings(feature_std_px=sc.noise_px)
        self.sensor = SensorModel.from_config(cfg.sensor)
        self._views = None

    def _rng(self, stream: int) -> np.random.Generator | None:
        return trial_generator(self.cfg.seed, self.sc.trial, stream) if self.noise.enabled else None

    def _sensor_rng(self, stream: int) -> np.random.Generator | None:
        return trial_generator(self.cfg.seed, self.sc.trial, stream) if self.sensor is not None else None

    def centroid_noise_px(self) -> float:
        """The sensor model's centroid noise at rest at the initial pose (px; ``sensor.noise_frames`` frames,
        :func:`vsplan.sim.views.centroid_noise`): the largest per-mark, per-axis std; NaN without a sensor model
        or frames, or when a mark is not measured in every frame."""
        from vsplan.sim.views import centroid_noise

        n = self.cfg.sensor.noise_frames
        if self.sensor is None or n < 2:
            return math.nan
        std = centroid_noise(self.scene, self.sensor, self._sensor_rng(STREAM_SENSOR_NOISE), n,  # type: ignore[arg-type]
                             servo=self.cfg.servo, supersample=self.cfg.rendered.supersample)  # fmt: skip
        worst = float(np.max(std))
        return worst if math.isfinite(worst) else math.nan  # the one NaN object: rows compare equal

    def views(self) -> tuple[Array, Array]:
        """The desired and initial images rendered and measured (:func:`~vsplan.sim.views.capture_views`), the
        desired one taught as the mean of ``servo.teach_frames`` frames, the initial one the mean of
        ``servo.initial_frames``.

        Raises
        ------
        ViewError
            A mark is not detected (or not inside the image) in one of them.
        """
        from vsplan.sim.views import capture_views

        try:
            self._views = capture_views(
                self.scene,
                self.noise,
                self._rng(STREAM_VIEWS),
                self.cfg.servo,
                keep_images=False,
                supersample=self.cfg.rendered.supersample,
                teach_frames=self.cfg.servo.teach_frames,
                initial_frames=self.cfg.servo.initial_frames,
                sensor=self.sensor,
                sensor_rng=self._sensor_rng(STREAM_SENSOR_VIEWS),
            )
        except InvalidInputError as exc:
            raise ViewError(str(exc)) from None
        return self._views.s_init, self._views.s_goal

    def servo(self, method: str, plan: PlanResult | None, s_init: Array, s_goal: Array) -> tuple[ServoResult, float]:
        """One :func:`~vsplan.experiment.run_experiment` (robot back at the initial joints, fresh plant)."""
        from vsplan.experiment import run_experiment
        from vsplan.methods import get_method

        assert self._views is not None, "views() first"
        faults = FaultSettings.from_config(self.cfg.faults)
        wrapped: list[FaultyPlant] = []

        def wrap(plant: Plant) -> Plant:
            from vsplan.sim.target import MarkOccluder

            occluder = MarkOccluder(self.scene.target) if faults.occludes else None
            rng = trial_generator(self.cfg.seed, self.sc.trial, STREAM_FAULTS)
            wrapped.append(FaultyPlant(plant, faults, rng=rng, occluder=occluder))
            return wrapped[-1]

        try:
            result = run_experiment(
                self.scene, method, plan, self.sc.K_hat, self.sc.d_star_hat, self.eMc_hat, self.cfg.servo,
                views=self._views, noise=self.noise, rng=self._rng(STREAM_NOISE),
                supersample=self.cfg.rendered.supersample, roi=self.cfg.rendered.roi,
                wrap_plant=wrap if faults.enabled else None,
                sensor=self.sensor, sensor_rng=self._sensor_rng(STREAM_SENSOR),
            )  # fmt: skip
        finally:
            for w in wrapped:  # the next method starts with every mark visible
                w.release()
        return result, get_method(method).gain_value(self.cfg.servo)

    def joint_limits(self) -> JointLimitSettings | None:
        """With ``plan.joint_limit_gain > 0`` (an arm, :class:`~vsplan.sweep.sweep_config.SweepConfig` checks it): the
        robot's chain, its joints at the initial image and the hand-eye *estimate* ``eMc-hat``, as an
        experiment's plan stage gives them (T-RA 2002; :class:`~vsplan.planning.joint_limits.JointLimitSettings`);
        otherwise None (the paper's planner)."""
        pc = self.cfg.plan
        if pc.joint_limit_gain <= 0:
            return None
        return JointLimitSettings(self.scene.robot.chain, self.eMc_hat, self.scene.q_init,
                                  gain=pc.joint_limit_gain, zone_fraction=pc.joint_limit_zone)  # fmt: skip

    def close(self) -> None:
        """Disconnect the PyBullet client."""
        self.scene.close()


def make_backend(cfg: SweepConfig, sc: Scenario) -> Backend:
    """The backend of ``cfg.mode`` for scenario ``sc``."""
    if cfg.mode == "projection":
        return ProjectionBackend(cfg, sc)
    return RenderedBackend(cfg, sc)


__all__ = [
    "Backend",
    "HandEyeErrorPlant",
    "ProjectionBackend",
    "RenderedBackend",
    "knowledge",
    "make_backend",
    "mark_radius_m",
]
