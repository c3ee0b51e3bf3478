"""Closed loop on the PyBullet gantry at 320x240: a small displacement, the hand-eye estimate, determinism.

The small displacement: the camera turned by ``u theta = (4, -5, 10)`` deg (12 deg) about the target
centre, then shifted by (1, -1, -3) cm (the camera centre moves by about 6 cm). Every method of
:data:`vsplan.methods.BUILTIN_METHODS` must converge with the default
:class:`~vsplan.config.ServoConfig` (0.5 px, 2 mm, 0.2 deg), first with exact
parameters, then with +20 % on ``fx, fy, u0, v0`` and ``d*`` and a hand-eye estimate 5 mm / 2.4 deg off.
"""

from __future__ import annotations

import numpy as np
import pytest

from vsplan.config import ServoConfig
from vsplan.experiment import plan_from_views, run_experiment
from vsplan.geometry import integrate_twist, make_pose, pose_error, rotvec_to_matrix, twist_transform
from vsplan.methods import BUILTIN_METHODS
from vsplan.servo.loop import Outcome
from vsplan.sim.bullet_plant import NoiseSettings
from vsplan.sim.scene import build_paper_scene
from vsplan.sim.views import capture_views, make_plant

THETAU_DEG = np.array([4.0, -5.0, 10.0])
OFFSET_M = np.array([0.01, -0.01, -0.03])
#: Hand-eye estimate error: 5 mm, 2.4 deg.
EMC_ERROR = make_pose(rotvec_to_matrix(np.deg2rad([1.0, -1.0, 2.0])), [0.003, -0.003, 0.003])
#: Every method; the planned method on a known-target and on a planar-target plan.
CASES = [m.name for m in BUILTIN_METHODS]


def small_displacement() -> np.ndarray:
    """``t`` (m) such that ``gMi = [exp(u theta) | -t]`` is the rotation about the target centre + offset."""
    R = rotvec_to_matrix(np.deg2rad(THETAU_DEG))
    c = np.array([0.0, 0.0, 0.4])  # target centre in the goal camera frame
    return -((np.eye(3) - R) @ c + R @ OFFSET_M)


def small_scene():
    return build_paper_scene(320, 240, robot="gantry", translation=small_displacement(), thetau_deg=THETAU_DEG)


@pytest.fixture(scope="module")
def small():
    with small_scene() as scene:
        yield scene, capture_views(scene, keep_images=False)


def run_case(scene, views, case, K_hat, d_hat, eMc_hat, settings=None, **kw):
    plan = plan_from_views(scene, views, case, K_hat, d_hat) if case.startswith("planned") else None
    return run_experiment(scene, case, plan, K_hat, d_hat, eMc_hat, settings, views=views, **kw)


def describe(name, r):
    m = r.metrics
    print(
        f"\n{name}: {r.outcome.value} after {m.sim_time_s:.2f} s: {m.final_error_px:.3f} px, "
        f"{m.final_translation_error_mm:.3f} mm, {m.final_rotation_error_deg:.4f} deg, "
        f"max tracking error {m.max_tracking_error_px:.2f} px, min margin {m.min_margin_px:.1f} px"
    )


def test_displacement_is_small(small):
    scene, views = small
    dt, dr = pose_error(scene.wMc_init, scene.wMc_goal)
    assert 0.03 < dt < 0.08 and np.degrees(dr) < 20.0
    assert 10.0 < np.abs(views.s_init - views.s_goal).max() < 60.0


@pytest.mark.parametrize("case", CASES)
def test_every_method_converges_on_a_small_displacement(small, case):
    scene, views = small
    r = run_case(scene, views, case, scene.intrinsics.K, 0.4, scene.eMc)
    describe(f"{case} (exact)", r)
    assert r.outcome is Outcome.CONVERGED, r.message
    assert r.metrics.final_error_px <= 0.5 and not r.record["lost"].any()


@pytest.mark.parametrize("case", CASES)
def test_every_method_converges_with_calibration_and_hand_eye_errors(small, case):
    scene, views = small
    K_hat = scene.intrinsics.scaled(1.2).K
    r = run_case(scene, views, case, K_hat, 1.2 * 0.4, scene.eMc @ EMC_ERROR)
    describe(f"{case} (+20 % K, d*; eMc 5 mm / 2.4 deg off)", r)
    assert r.outcome is Outcome.CONVERGED, r.message
    assert r.metrics.final_error_px <= 0.5


def test_the_robot_moves_with_the_hand_eye_estimate(small):
    """BulletPlant renders with the true eMc but turns the camera screw into a flange screw with eMc_hat."""
    scene, _ = small
    T = np.array([0.02, -0.01, 0.03, 0.1, -0.05, 0.2])
    eMc_hat = scene.eMc @ make_pose(rotvec_to_matrix(np.deg2rad([0.0, 6.0, 8.0])), [0.02, 0.0, -0.01])
    wMc0 = scene.robot.flange_pose(scene.q_goal) @ scene.eMc
    ideal = integrate_twist(wMc0, T, 0.04)  # where the camera goes if the hand-eye is known exactly
    off = {}
    for name, eMc_control in (("true", None), ("hat", eMc_hat)):
        plant = make_plant(scene, eMc_control)
        scene.robot.set_joint_positions(scene.q_goal)
        wMe0 = scene.robot.flange_pose()
        plant.apply_camera_twist(T)
        np.testing.assert_allclose(plant.eMc, scene.eMc)  # the camera is still mounted with the true eMc
        # the flange moved along twist_transform(eMc_control) T; the camera, mounted with the true eMc, followed
        eT = twist_transform(scene.eMc if eMc_control is None else eMc_hat) @ T
        et, er = pose_error(plant.camera_pose(), integrate_twist(wMe0, eT, plant.dt) @ scene.eMc)
        assert et < 2e-5 and er < 2e-4
        off[name] = pose_error(plant.camera_pose(), ideal)
    print(f"\ncamera off the ideal motion after one period: {off}")
    assert off["true"][0] < 2e-5 and off["true"][1] < 2e-4
    assert off["hat"][0] > 1e-4 and off["hat"][1] > 5e-4  # measured 0.21 mm, 1.3 mrad in one period


def _noisy_run(seed: int):
    """The pipeline's order: capture -> plan -> servo, one generator per stage from one seed."""
    noise = NoiseSettings(image_std=2.0, feature_std_px=0.1)
    rng_views, rng_servo = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(2))
    with small_scene() as scene:
        K_hat = scene.intrinsics.scaled(1.2).K
        views = capture_views(scene, noise=noise, rng=rng_views, keep_images=False)
        plan = plan_from_views(scene, views, "planned_planar", K_hat, 0.48)
        # At 320x240 (f = 400 px) with 20 % intrinsics error, 0.1 px centroid noise and the 3 mm / 2.4 deg
        # hand-eye error, the pose does not settle: it ends 0.6-3.6 mm (median 2.1 mm) from the goal, mean of
        # the last 2 s of 10 s over seeds 10-15, at 0.1-0.4 px image error (0.35-3.0 mm, median 1.25 mm, with
        # point-sampled marks, supersample = 1; both measured). The pose tolerance of this run is 3 mm / 0.4 deg
        # (the default 2 mm / 0.2 deg is for 640x480).
        st = ServoConfig(max_time_s=10.0, convergence_translation_mm=3.0, convergence_rotation_deg=0.4)
        r = run_experiment(scene, "planned_planar", plan, K_hat, 0.48, scene.eMc @ EMC_ERROR, st, views=views,
                           noise=noise, rng=rng_servo)  # fmt: skip
    return views, plan, r


def test_same_config_and_seed_give_the_same_record():
    a_views, a_plan, a = _noisy_run(7)
    b_views, b_plan, b = _noisy_run(7)
    describe("noisy run, seed 7", a)
    # A real run to the goal image, not a trivial one: the noisy loop ends 0.37 px from it (seed 7, 10 s; the
    # pose 4.4 mm / 0.62 deg away, outside the 3 mm / 0.4 deg tolerance: timeout; with point-sampled marks
    # 2.8 mm / 0.39 deg, where it converged). What this test names is the determinism below.
    assert a.outcome in (Outcome.CONVERGED, Outcome.TIMEOUT) and a.metrics.final_error_px <= 0.5, a.message
    np.testing.assert_array_equal(a_views.s_init, b_views.s_init)
    np.testing.assert_array_equal(a_plan.features, b_plan.features)
    assert (a.outcome, a.message, a.frame) == (b.outcome, b.message, b.frame)
    assert a.record.keys() == b.record.keys()
    for key in a.record:
        np.testing.assert_array_equal(a.record[key], b.record[key], err_msg=key)
    assert a.metrics == b.metrics
    # ... and the noise is really in the record: another seed gives other measurements
    _, _, c = _noisy_run(8)
    n = min(a.frame, c.frame) + 1
    assert not np.array_equal(a.record["s"][:n], c.record["s"][:n])
    assert np.abs(a.record["s"][0] - c.record["s"][0]).max() < 1.0


def test_on_frame_sees_every_frame_and_its_image(small):
    scene, views = small
    K = scene.intrinsics.K
    seen = []
    r = run_case(scene, views, "planned_planar", K, 0.4, scene.eMc, frame_images=True,
                 on_frame=lambda frame, info, image: seen.append((frame["k"], info.get("phase"), image)))  # fmt: skip
    assert r.converged and r.images is None
    assert [k for k, _, _ in seen] == list(range(r.frame + 1))
    assert all(img is not None and img.shape == (240, 320, 3) for _, _, img in seen)
    assert seen[0][1] == "track"
