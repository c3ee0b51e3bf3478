"""Bad input to a closed-loop experiment: a named error before the loop starts (320x240)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from pydantic import ValidationError

from vsplan import methods
from vsplan.config import PlannerConfig, ServoConfig
from vsplan.errors import (
    InvalidInputError,
    InvalidTargetError,
    NotRigidError,
    PointBehindCameraError,
    PointOutsideImageError,
    TargetNotVisibleError,
)
from vsplan.experiment import plan_from_views, run_experiment
from vsplan.sim.bullet_plant import NoiseSettings
from vsplan.sim.robots import UnreachablePoseError
from vsplan.sim.scene import build_paper_scene
from vsplan.sim.views import capture_views, check_views, measure_views
from vsplan.vision.marks import MarkDetectorConfig

SMALL = {"translation": (0.01, -0.01, -0.02), "thetau_deg": (0.0, 0.0, 5.0)}


@pytest.fixture(scope="module")
def scene():
    with build_paper_scene(320, 240, robot="gantry", **SMALL) as s:
        yield s


@pytest.fixture(scope="module")
def views(scene):
    return capture_views(scene, keep_images=True)


def _untouched(scene) -> bool:
    """The loop did not start: the robot was not moved from where the scene left it."""
    return np.array_equal(scene.robot.joint_positions(), scene.q_goal)


def test_captured_views(scene, views):
    assert views.n_marks == 4 and views.image_init.shape == (240, 320, 3)
    assert np.all(np.isfinite(views.s_init)) and np.all(np.isfinite(views.s_goal))
    np.testing.assert_array_equal(scene.robot.joint_positions(), scene.q_init)  # left at the initial pose
    # measured, not projected: centroids of rendered disks, within the quantisation of the projection
    with build_paper_scene(320, 240, robot="gantry", **SMALL) as other:
        plant = other.make_plant()
        plant.robot.set_joint_positions(other.q_init)
        exact, _ = plant.projected_marks()
    assert 0.0 < np.abs(views.s_init - exact).max() < 0.3


def test_target_outside_the_initial_image():
    # the initial camera shifted 25 cm sideways at 40 cm: the target is at u ~ 410 px in a 320 px image
    with build_paper_scene(320, 240, translation=(0.25, 0.0, 0.0), thetau_deg=(0.0, 0.0, 0.0)) as s:
        with pytest.raises(PointOutsideImageError, match=r"initial image: target mark \d .* not inside the 320x240"):
            check_views(s)
        K = s.intrinsics.K
        with pytest.raises(PointOutsideImageError, match="initial image"):
            run_experiment(s, "ibvs_desired", None, K, 0.4, s.eMc)
        with pytest.raises(PointOutsideImageError, match="initial image"):
            capture_views(s)
        assert _untouched(s)


def test_a_disk_cut_by_the_image_border_is_refused():
    # centres inside, one disk over the border: 0.4 * (160 - 8) / 400 = 0.152 m -> centre 8 px from the edge
    with build_paper_scene(320, 240, translation=(0.077, 0.0, 0.0), thetau_deg=(0.0, 0.0, 0.0)) as s:
        with pytest.raises(PointOutsideImageError, match=r"disk radius 12\.0 px"):
            check_views(s)


def test_target_behind_the_initial_camera():
    # the initial camera turned upside down (180 deg about x): the target is 0.4 m behind it
    with build_paper_scene(320, 240, translation=(0.0, 0.0, 0.0), thetau_deg=(180.0, 0.0, 0.0)) as s:
        with pytest.raises(PointBehindCameraError, match=r"initial camera: target mark \d is behind the camera"):
            run_experiment(s, "pbvs", None, s.intrinsics.K, 0.4, s.eMc)
        assert _untouched(s)


def test_desired_pose_outside_the_workspace():
    # the gantry's z joint tops out well below 2.5 m above the table
    with pytest.raises(UnreachablePoseError, match="desired camera pose is outside the gantry's workspace"):
        build_paper_scene(320, 240, goal_distance=2.5, translation=(0.0, 0.0, 0.0), thetau_deg=(0.0, 0.0, 0.0))
    with pytest.raises(UnreachablePoseError, match="initial camera pose is outside"):
        build_paper_scene(320, 240, translation=(3.0, 0.0, 0.0), robot_base=np.eye(4))


def test_hand_eye_not_rigid(scene):
    bad = scene.eMc.copy()
    bad[:3, :3] *= 1.05
    with pytest.raises(NotRigidError, match="eMc_hat"):
        run_experiment(scene, "ibvs_desired", None, scene.intrinsics.K, 0.4, bad)
    sheared = scene.eMc.copy()
    sheared[0, 1] += 0.01
    with pytest.raises(NotRigidError, match="eMc"):
        build_paper_scene(320, 240, eMc=sheared, **SMALL)


def test_fewer_than_four_marks():
    three = np.array([[-0.07, -0.07], [0.07, -0.07], [0.0, 0.07]])
    with pytest.raises(InvalidTargetError, match="at least 4 marks, got 3"):
        build_paper_scene(320, 240, marks=three, **SMALL)


def test_views_and_plan_that_do_not_fit(scene, views):
    K = scene.intrinsics.K
    three = type(views)(views.s_goal[:3], views.s_init[:3], None, None)
    with pytest.raises(InvalidInputError, match=r"views must hold \(4, 2\) points"):
        run_experiment(scene, "ibvs_desired", None, K, 0.4, scene.eMc, views=three)
    plan = plan_from_views(scene, views, "planned_planar", K, 0.4)
    moved = type(views)(views.s_goal + 8.0, views.s_init, None, None)
    with pytest.raises(InvalidInputError, match="plan ends 8.0 px from the measured desired image"):
        run_experiment(scene, "planned_planar", plan, K, 0.4, scene.eMc, views=moved)
    with pytest.raises(InvalidInputError, match="'planned_planar' needs a plan"):
        run_experiment(scene, "planned_planar", None, K, 0.4, scene.eMc, views=views)
    with pytest.raises(InvalidInputError, match="regulator without a plan"):
        run_experiment(scene, "pbvs", plan, K, 0.4, scene.eMc, views=views)
    with pytest.raises(InvalidInputError, match="unknown method 'ibvs'"):
        run_experiment(scene, "ibvs", None, K, 0.4, scene.eMc, views=views)
    stalled = plan_from_views(scene, views, "planned_planar", K, 0.4, PlannerConfig(max_iterations=3))
    with pytest.raises(InvalidInputError, match="did not converge"):
        run_experiment(scene, "planned_planar", stalled, K, 0.4, scene.eMc, views=views)
    with pytest.raises(InvalidInputError, match=r"plan is for a \(640, 480\) image"):
        run_experiment(scene, "planned_planar", replace(plan, image_size=(640, 480)), K, 0.4, scene.eMc, views=views)


def test_bad_estimates_and_settings(scene, views):
    K = scene.intrinsics.K
    with pytest.raises(InvalidInputError, match="d_star_hat"):
        run_experiment(scene, "vs25d", None, K, -0.4, scene.eMc, views=views)
    with pytest.raises(InvalidInputError, match="K_hat: principal point"):
        run_experiment(scene, "vs25d", None, scene.intrinsics.scaled(2.5).K, 0.4, scene.eMc, views=views)
    with pytest.raises(InvalidInputError, match="focal lengths"):
        run_experiment(scene, "vs25d", None, np.diag([-400.0, 400.0, 1.0]), 0.4, scene.eMc, views=views)
    with pytest.raises(ValidationError, match="final_gain"):
        ServoConfig(final_gain=0.0)
    with pytest.raises(ValidationError, match="max_speed_px_s or servo.plan_dt_s"):
        ServoConfig(max_speed_px_s=100.0, plan_dt_s=0.04)
    with pytest.raises(ValidationError, match="ibvs_depth"):
        ServoConfig(ibvs_depth="guess")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="rng"):
        run_experiment(scene, "vs25d", None, K, 0.4, scene.eMc, views=views, noise=NoiseSettings(feature_std_px=0.5))


def test_marks_not_detected_in_a_captured_image(scene):
    plant = scene.make_plant(detector=MarkDetectorConfig(min_area=100000))  # no mark is that large
    with pytest.raises(TargetNotVisibleError, match="desired image: not every mark is measured"):
        measure_views(plant, scene)


def test_the_pipelines_plans_keep_the_rendered_disks_off_the_border(scene, views):
    """``plan_from_views`` (and the plan stage) tell the planner the rendered disks' radius, as the sweep's
    rendered backend does (``Knowledge.mark_radius_m``, :func:`vsplan.planning.core.border_clearance`): the plan
    differs from the point-feature plan of the same views."""
    K = scene.intrinsics.K
    plan = plan_from_views(scene, views, "planned_known", K, 0.4)
    assert plan.options["mark_radius_m"] == scene.target.disk_radius == 0.012
    kn = methods.Knowledge(K, 0.4, scene.oP, scene.intrinsics.image_size)  # mark_radius_m = 0: points
    points = methods.plan("planned_known", kn, views.s_init, views.s_goal, PlannerConfig())
    assert points.options["mark_radius_m"] == 0.0
    assert plan.converged and points.converged
    assert plan.steps != points.steps or not np.array_equal(plan.features, points.features)
