"""Rendered-mode backend of the sweeps: a scenario in PyBullet, run by :func:`vsplan.servo.runner.run_experiment`.

The world follows :mod:`vsplan.sim.scene`: z up, the goal camera looks straight down from
``distance_m`` above the world origin (``wMg = [W_R_GOAL | (0, 0, distance)]``), the target is
``wMo = wMg gMo`` (the scenario's tilted, offset plate with its disks), the initial camera
``wMi = wMg gMi``. The robot (``rendered.robot``; the gantry by default, its base centred between the two
camera positions as in :func:`vsplan.sim.scene.build_paper_scene`) carries the camera with
:data:`vsplan.sim.scene.DEFAULT_EMC`; both poses are solved by inverse kinematics once per trial
(:class:`~vsplan.sweep.trial.UnreachableScenarioError` when one is out of reach). This is a
:class:`~vsplan.sim.scene.PaperScene`, so the pipeline's runner does the rest: the views are captured with
:func:`~vsplan.servo.runner.capture_views` (rendered images, blob detection), and every method is one
:func:`~vsplan.servo.runner.run_experiment` (true ``K`` and ``eMc`` render, ``K_hat``, ``d*-hat`` and
``eMc-hat = eMc cMc-hat`` control), with :class:`~vsplan.servo.runner.ExperimentSettings` built from the
sweep's ``servo`` table (its defaults where the table leaves a value unset).

This is the only sweep module that imports PyBullet.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from vsplan.camera import InvalidInputError
from vsplan.geometry import inv_pose, make_pose
from vsplan.planning import PlanResult
from vsplan.servo.loop import ServoResult
from vsplan.servo.plant import Array
from vsplan.servo.runner import CapturedViews, ExperimentSettings, capture_views, run_experiment
from vsplan.sim.plant import NoiseSettings
from vsplan.sim.robots import UnreachablePoseError, load_robot
from vsplan.sim.scene import DEFAULT_EMC, W_R_GOAL, XARM6_BASE_OFFSET, PaperScene
from vsplan.sim.target import PlanarTarget
from vsplan.sim.world import SimWorld
from vsplan.sweep.config import PLANNED_METHODS, SweepConfig
from vsplan.sweep.scenarios import STREAM_NOISE, STREAM_VIEWS, Scenario, trial_generator
from vsplan.sweep.trial import UnreachableScenarioError, ViewError


def build_scene(cfg: SweepConfig, sc: Scenario) -> PaperScene:
    """The scenario as a :class:`~vsplan.sim.scene.PaperScene` (robot left at the goal joints).

    Raises
    ------
    UnreachableScenarioError
        The robot cannot reach the goal or the initial camera pose.
    """
    wMc_goal = make_pose(W_R_GOAL, [0.0, 0.0, float(sc.gMo[2, 3])])
    wMo = wMc_goal @ sc.gMo
    wMc_init = wMc_goal @ sc.gMi
    eMc = DEFAULT_EMC.copy()
    world = SimWorld()
    try:
        target = PlanarTarget(world, sc.model_points, 1e-3 * cfg.target.disk_radius_mm, wMo)
        if cfg.rendered.robot == "xarm6":
            base_t = wMo[:3, 3] * np.array([1.0, 1.0, 0.0]) + np.asarray(XARM6_BASE_OFFSET)
        else:
            mid = 0.5 * (wMc_goal[:3, 3] + wMc_init[:3, 3])
            base_t = np.array([mid[0], mid[1], 0.0])
        robot = load_robot(world, cfg.rendered.robot, base_pose=make_pose(np.eye(3), base_t), visible=False)
        eMc_inv = inv_pose(eMc)
        try:
            q_goal = robot.solve_ik(wMc_goal @ eMc_inv)
            q_init = robot.solve_ik(wMc_init @ eMc_inv, q0=q_goal)
        except UnreachablePoseError as exc:
            raise UnreachableScenarioError(str(exc)) from None
        robot.set_joint_positions(q_goal)
    except BaseException:
        world.close()
        raise
    return PaperScene(world, robot, target, sc.intrinsics, eMc, wMc_goal, wMc_init, q_goal, q_init, None)


class RenderedBackend:
    """PyBullet world of one trial (see the module docstring); close it to disconnect."""

    def __init__(self, cfg: SweepConfig, sc: Scenario) -> None:
        self.cfg = cfg
        self.sc = sc
        self.scene = build_scene(cfg, sc)
        self.eMc_hat = self.scene.eMc @ sc.cMc_hat
        self.noise = NoiseSettings(feature_std_px=sc.noise_px)
        sv = cfg.servo
        base = ExperimentSettings()
        self.settings = ExperimentSettings(
            dt=sv.dt_s, substeps=sv.substeps, lam_final=sv.final_gain or base.lam_final,
            feedforward=sv.feedforward or base.feedforward, max_speed_px_s=sv.max_speed_px_s, plan_dt=sv.plan_dt_s,
            ibvs_depth=sv.ibvs_depth, max_time_s=sv.max_time_s, tol_px=sv.tol_px,
            tol_translation_m=1e-3 * sv.tol_translation_mm, tol_rotation_rad=math.radians(sv.tol_rotation_deg),
            max_distance_m=sv.max_distance_m,
        )  # fmt: skip
        self._views: CapturedViews | None = None

    def _rng(self, stream: int) -> np.random.Generator | None:
        return trial_generator(self.cfg.seed, self.sc.trial, stream) if self.noise.enabled else None

    def views(self) -> tuple[Array, Array]:
        """The desired and initial images rendered and measured (:func:`~vsplan.servo.runner.capture_views`).

        Raises
        ------
        ViewError
            A mark is not detected (or not inside the image) in one of them.
        """
        try:
            self._views = capture_views(self.scene, self.noise, self._rng(STREAM_VIEWS), self.settings,
                                        keep_images=False)  # fmt: skip
        except InvalidInputError as exc:
            raise ViewError(str(exc)) from None
        return self._views.s_init, self._views.s_goal

    def servo(self, method: str, plan: PlanResult | None, s_init: Array, s_goal: Array) -> tuple[ServoResult, float]:
        """One :func:`~vsplan.servo.runner.run_experiment` (robot back at the initial joints, fresh plant)."""
        assert self._views is not None, "views() first"
        runner_method = "tracking" if method in PLANNED_METHODS else method
        sv = self.cfg.servo
        lam = sv.tracking_gain if method in PLANNED_METHODS else sv.gain
        st = dataclasses.replace(self.settings, lam=lam)
        result = run_experiment(
            self.scene, runner_method, plan, self.sc.K_hat, self.sc.d_star_hat, self.eMc_hat, st,
            views=self._views, noise=self.noise, rng=self._rng(STREAM_NOISE),
        )  # fmt: skip
        return result, st.gain(runner_method)

    def close(self) -> None:
        """Disconnect the PyBullet client."""
        self.scene.close()
