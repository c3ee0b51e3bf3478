"""run_servo: outcome classification, the record, metrics, determinism."""

import numpy as np
import pytest

from vsplan.camera import Intrinsics
from vsplan.cases import make_case, paper_case, square_target
from vsplan.control import ClassicalIBVS, TrajectoryTrackingIBVS
from vsplan.geometry import inv_pose, make_pose, pose_from_thetau, transform_points
from vsplan.servo.loop import Outcome, ServoSettings, run_servo
from vsplan.servo.projection import ProjectionPlant

INTR = Intrinsics(800.0, 800.0, 320.0, 240.0, 640, 480)
GMO = make_pose(np.eye(3), [0.0, 0.0, 0.4])
DT = 0.04


def small_case(thetau_deg=(5.0, -4.0, 12.0), offset=(0.02, -0.01, -0.03)):
    """Camera rotated about the target centre by ``thetau`` then shifted by ``offset`` (goal = identity)."""
    gMi = GMO @ pose_from_thetau([0, 0, 0], np.deg2rad(thetau_deg)) @ inv_pose(GMO) @ make_pose(np.eye(3), offset)
    return make_case(INTR, square_target(0.15), GMO, gMi)


CASE = small_case()
Z_GOAL = transform_points(CASE.gMo, CASE.model_points)[:, 2]


def ibvs(lam=1.0, **kw):
    return ClassicalIBVS(CASE.s_goal, Z_GOAL, CASE.intrinsics.K, lam=lam, **kw)


def settings(**kw):
    return ServoSettings(CASE.s_goal, np.eye(4), **kw)


def test_converged_run_record_and_metrics_are_consistent():
    plant = ProjectionPlant.from_case(CASE, dt=DT)
    r = run_servo(plant, ibvs(), settings(max_time_s=20.0))
    assert r.outcome is Outcome.CONVERGED and r.converged, r.message
    rec = r.record
    F = r.frame + 1
    assert len(r.info) == F and r.compute_time_s.shape == (F,) and np.all(r.compute_time_s > 0)
    assert rec["s"].shape == (F, 4, 2) and rec["twist"].shape == (F, 6) and rec["wMc"].shape == (F, 4, 4)
    np.testing.assert_allclose(rec["t"], np.arange(F) * DT)
    np.testing.assert_array_equal(rec["k"], np.arange(F))
    np.testing.assert_allclose(rec["s"][0], CASE.s_init, atol=1e-9)
    np.testing.assert_allclose(rec["wMc"][0], CASE.gMi, atol=1e-12)
    np.testing.assert_allclose(rec["wMc"][-1], plant.camera_pose())
    # every frame but the last applied a twist; the last one was only observed
    assert np.all(np.isfinite(rec["twist"][:-1])) and np.all(np.isnan(rec["twist"][-1]))
    assert r.metrics.iterations == F - 1
    assert r.metrics.sim_time_s == pytest.approx((F - 1) * DT)
    # a regulator has no moving reference
    assert np.all(np.isnan(rec["s_star"])) and np.isnan(r.metrics.max_tracking_error_px)
    # convergence rule held on the last frame and not before
    m = r.metrics
    assert m.final_error_px <= 0.5 and m.final_translation_error_mm <= 1.0 and m.final_rotation_error_deg <= 0.1
    prev = (rec["error_px"][:-1] <= 0.5) & (rec["translation_error_m"][:-1] <= 1e-3)
    prev &= np.degrees(rec["rotation_error_rad"][:-1]) <= 0.1
    assert not prev.any()
    err = np.linalg.norm(rec["s"] - CASE.s_goal, axis=2).max(axis=1)
    np.testing.assert_allclose(rec["error_px"], err)
    assert m.min_margin_px == pytest.approx(rec["margin_px"].min()) and m.min_margin_px > 40
    assert m.initial_distance_m == pytest.approx(np.linalg.norm(CASE.gMi[:3, 3] - CASE.gMo[:3, 3]))
    assert np.isnan(m.max_joint_velocity)  # free-flying camera: no joints
    assert set(m.as_dict()) >= {"final_error_px", "iterations", "sim_time_s"}


def test_timeout():
    r = run_servo(ProjectionPlant.from_case(CASE, dt=DT), ibvs(lam=0.05), settings(max_time_s=1.0))
    assert r.outcome is Outcome.TIMEOUT and not r.converged
    assert r.frame == 25 and r.metrics.iterations == 25 and "no convergence after 1.00 s" in r.message


def test_feature_lost_on_the_first_frame_applies_nothing():
    plant = ProjectionPlant.from_case(CASE, dt=DT)
    plant.set_camera_pose(CASE.gMi @ pose_from_thetau([0, 0, 0], [0.0, 0.5, 0.0]))
    r = run_servo(plant, ibvs(), settings())
    assert r.outcome is Outcome.FEATURE_LOST and r.frame == 0 and r.metrics.iterations == 0
    assert "left the image" in r.message and r.record["lost"].tolist() == [True]
    assert np.isnan(r.metrics.final_error_px) and np.isnan(r.metrics.min_margin_px)


def test_feature_lost_later_reports_the_frame_and_the_plant_reason():
    pc = paper_case()
    Zg = transform_points(pc.gMo, pc.model_points)[:, 2]
    plant = ProjectionPlant.from_case(pc, dt=DT)
    r = run_servo(plant, ClassicalIBVS(pc.s_goal, Zg, pc.intrinsics.K), ServoSettings(pc.s_goal, np.eye(4)))
    assert r.outcome is Outcome.FEATURE_LOST
    assert r.frame > 0 and r.frame == len(r.info) - 1 and r.metrics.iterations == r.frame
    assert r.message == plant.observe().lost  # the plant's own reason, unchanged
    assert r.record["lost"][-1] and not r.record["lost"][:-1].any()
    assert r.record["margin_px"][-1] < 0 <= r.record["margin_px"][:-1].min()


def test_nan_twist_is_diverged_and_not_applied():
    plant = ProjectionPlant.from_case(CASE, dt=DT)
    ctl = ibvs(interaction="current", current_depth=lambda: np.full(4, np.nan))  # a failed depth estimate
    r = run_servo(plant, ctl, settings())
    assert r.outcome is Outcome.DIVERGED and r.frame == 0 and r.metrics.iterations == 0
    assert "non-finite twist at frame 0" in r.message and "depth" in r.message
    np.testing.assert_array_equal(plant.camera_pose(), CASE.gMi)


def test_distance_bound_is_diverged():
    # IBVS with L at the current features and true depths retreats on the paper's case (see the
    # control tests); a 1.5 m bound on the camera-target distance stops it.
    pc = paper_case()
    Zg = transform_points(pc.gMo, pc.model_points)[:, 2]
    plant = ProjectionPlant.from_case(pc, dt=DT)
    ctl = ClassicalIBVS(pc.s_goal, Zg, pc.intrinsics.K, interaction="current", current_depth=plant.true_depths)
    r = run_servo(plant, ctl, ServoSettings(pc.s_goal, np.eye(4), max_distance_m=1.5))
    assert r.outcome is Outcome.DIVERGED and "distance" in r.message
    assert r.record["distance_m"][-1] > 1.5 >= r.record["distance_m"][:-1].max()


def test_feature_error_bound_is_diverged():
    r = run_servo(ProjectionPlant.from_case(CASE, dt=DT), ibvs(), settings(max_error_px=10.0))
    assert r.outcome is Outcome.DIVERGED and r.frame == 0 and "feature error" in r.message


def test_joint_limit():
    t0 = CASE.gMi[:3, 3]
    limits = (t0 - 0.005, t0 + 0.005)  # a 1 cm box around the start
    plant = ProjectionPlant.from_case(CASE, dt=DT, position_limits=limits)
    r = run_servo(plant, ibvs(), settings())
    assert r.outcome is Outcome.JOINT_LIMIT and "limit" in r.message
    assert r.frame > 0 and np.all(np.isfinite(r.record["twist"][-1]))  # the twist that hit the limit


def test_never_converged_when_the_pose_is_not_at_the_goal():
    # Same images, but the goal pose is declared 5 mm away: the pixel criterion is met, the pose one
    # is not, so the run must time out.
    wrong_goal = make_pose(np.eye(3), [0.005, 0.0, 0.0])
    r = run_servo(
        ProjectionPlant.from_case(CASE, dt=DT), ibvs(), ServoSettings(CASE.s_goal, wrong_goal, max_time_s=12.0)
    )
    assert r.outcome is Outcome.TIMEOUT
    assert r.metrics.final_error_px < 0.05 and r.metrics.final_translation_error_mm == pytest.approx(5.0, abs=0.05)


def test_tracking_convergence_is_only_checked_after_the_reference_ended():
    # The camera starts at the goal and the reference stays there, but the path lasts 50 frames.
    plant = ProjectionPlant(CASE.model_points, CASE.gMo, CASE.intrinsics, np.eye(4), dt=DT)
    ref = np.repeat(CASE.s_goal[None], 11, axis=0)
    Z = np.repeat(Z_GOAL[None], 11, axis=0)
    ctl = TrajectoryTrackingIBVS(
        ref, Z, CASE.intrinsics.K, DT, plan_dt=5 * DT, lam=1.0, lam_final=0.5, integral_gain=0.0
    )  # the paper's law
    assert ctl.K_end == 50
    r = run_servo(plant, ctl, settings())
    assert r.outcome is Outcome.CONVERGED and r.frame == 50
    assert np.all(np.isfinite(r.record["s_star"][:-1]))


def test_deterministic_with_noise_and_seed():
    def run(seed):
        plant = ProjectionPlant.from_case(CASE, dt=DT, noise_px=0.3, rng=np.random.default_rng(seed))
        return run_servo(plant, ibvs(interaction="mean"), settings(max_time_s=4.0))

    a, b, c = run(11), run(11), run(12)
    assert a.outcome == b.outcome and a.frame == b.frame and a.message == b.message
    assert a.record.keys() == b.record.keys()
    for key in a.record:
        np.testing.assert_array_equal(a.record[key], b.record[key], err_msg=key)
    assert a.metrics == b.metrics
    for ia, ib in zip(a.info, b.info, strict=True):
        assert ia.keys() == ib.keys()
        for key in ia:
            np.testing.assert_array_equal(ia[key], ib[key])
    assert not np.array_equal(a.record["s"][1:5], c.record["s"][1:5])  # the seed matters


def test_compiled_feature_error_equals_the_list_form_bit_for_bit():
    """The loop's feature error, compiled (vsplan.servo._kernels.max_sq_dist), is _max_sq_dist's on the flat lists
    exactly, NaN and inf included."""
    from vsplan.servo._kernels import max_sq_dist
    from vsplan.servo.loop import _max_sq_dist

    rng = np.random.default_rng(3)
    for trial in range(3000):
        n = int(rng.integers(1, 9))
        p = rng.normal(scale=float(rng.choice([1e-3, 1.0, 300.0, 1e160])), size=(n, 2))
        q = rng.normal(scale=300.0, size=(n, 2))
        if trial % 7 == 0:
            p[int(rng.integers(n)), int(rng.integers(2))] = rng.choice([np.nan, np.inf, -np.inf])
        a, b = max_sq_dist(p, q), _max_sq_dist(p.ravel().tolist(), q.ravel().tolist())
        assert a == b or (np.isnan(a) and np.isnan(b)), (p, q, a, b)


def test_compiled_rotation_angles_equal_angle_of_bit_for_bit():
    """The record's rotation errors, compiled (vsplan.servo._kernels.rotation_angles), are _angle_of's exactly,
    near 0, near pi and for non-orthonormal and non-finite matrices."""
    from scipy.spatial.transform import Rotation

    from vsplan.servo._kernels import rotation_angles
    from vsplan.servo.loop import _angle_of

    rng = np.random.default_rng(8)
    R = Rotation.random(3000, random_state=rng).as_matrix()
    R[:500] = Rotation.from_rotvec(rng.normal(scale=1e-7, size=(500, 3))).as_matrix()
    u = rng.normal(size=(500, 3))
    R[500:1000] = Rotation.from_rotvec(u / np.linalg.norm(u, axis=1, keepdims=True) * (np.pi - 1e-9)).as_matrix()
    R[1000:1500] += rng.normal(scale=1e-3, size=(500, 3, 3))
    R[1500, 0, 0] = np.nan
    R[1501, 1, 2] = np.inf
    out = np.empty(len(R))
    rotation_angles(R, out)
    ref = np.array([_angle_of(D) for D in R.tolist()])
    assert np.array_equal(out, ref, equal_nan=True)
