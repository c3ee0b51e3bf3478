"""Classical IBVS (L desired/current/mean), PBVS and 2.5D converge on a small displacement."""

import numpy as np
import pytest

from vsplan.camera import Intrinsics, interaction_matrix, pixel_to_normalized
from vsplan.cases import make_case, square_target
from vsplan.control import PBVS, ClassicalIBVS, Controller, Servo25D, pinv_full_rank
from vsplan.errors import InvalidInputError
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
K = CASE.intrinsics.K
Z_GOAL = transform_points(CASE.gMo, CASE.model_points)[:, 2]


def test_the_small_case_is_small():
    t = np.linalg.norm(CASE.gMi[:3, 3])
    angle = np.degrees(np.linalg.norm(np.deg2rad([5.0, -4.0, 12.0])))
    assert 0.02 < t < 0.08 and angle < 20


def make(name, plant):
    if name.startswith("ibvs"):
        _, inter, *depth = name.split("-")
        cur = plant.true_depths if depth else None
        return ClassicalIBVS(CASE.s_goal, Z_GOAL, K, lam=1.0, interaction=inter, current_depth=cur)
    if name == "pbvs":
        return PBVS(CASE.model_points, CASE.s_goal, K, lam=1.0)
    if name == "2.5d":
        return Servo25D(CASE.s_goal, K, d_star_hat=CASE.d_star, lam=1.0)
    if name == "2.5d-point0":
        return Servo25D(CASE.s_goal, K, d_star_hat=CASE.d_star, lam=1.0, reference=0)
    raise AssertionError(name)


@pytest.mark.parametrize(
    "name",
    [
        "ibvs-desired",
        "ibvs-current",
        "ibvs-current-true",
        "ibvs-mean",
        "ibvs-mean-true",
        "pbvs",
        "2.5d",
        "2.5d-point0",
    ],
)
def test_regulators_converge_on_a_small_displacement(name):
    plant = ProjectionPlant.from_case(CASE, dt=DT)
    ctl = make(name, plant)
    assert isinstance(ctl, Controller)
    r = run_servo(plant, ctl, ServoSettings(CASE.s_goal, np.eye(4), max_time_s=15.0))
    assert r.outcome is Outcome.CONVERGED, f"{name}: {r.outcome} {r.message}"
    m = r.metrics
    assert m.final_error_px <= 0.5 and m.final_translation_error_mm <= 1.0 and m.final_rotation_error_deg <= 0.1
    # exponential decrease with lambda = 1/s: about 5-7 s to go from ~100 px to 0.5 px
    assert 3.0 < m.sim_time_s < 10.0, m.sim_time_s


def test_ibvs_twist_is_the_pseudo_inverse_law():
    s = CASE.s_init
    x, xs = pixel_to_normalized(s, K), pixel_to_normalized(CASE.s_goal, K)
    e = (x - xs).reshape(-1)
    Ls = interaction_matrix(xs, Z_GOAL)
    Lc = interaction_matrix(x, Z_GOAL)
    for inter, L in [("desired", Ls), ("current", Lc), ("mean", 0.5 * (Ls + Lc))]:
        T, info = ClassicalIBVS(CASE.s_goal, Z_GOAL, K, lam=0.7, interaction=inter).twist(s, 0)
        np.testing.assert_allclose(T, -0.7 * np.linalg.pinv(L) @ e, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(info["error"], e)


def test_pinv_from_normal_equations_matches_svd_pinv():
    rng = np.random.default_rng(0)
    L = interaction_matrix(rng.uniform(-0.4, 0.4, (4, 2)), rng.uniform(0.3, 1.5, 4))
    np.testing.assert_allclose(pinv_full_rank(L), np.linalg.pinv(L), rtol=1e-9, atol=1e-12)
    stack = np.stack([L, 2 * L])
    np.testing.assert_allclose(pinv_full_rank(stack)[1], np.linalg.pinv(2 * L), rtol=1e-9, atol=1e-12)


def test_pbvs_moves_the_camera_on_a_straight_line():
    plant = ProjectionPlant.from_case(CASE, dt=DT)
    r = run_servo(plant, PBVS(CASE.model_points, CASE.s_goal, K), ServoSettings(CASE.s_goal, np.eye(4)))
    assert r.converged
    t = r.record["wMc"][:, :3, 3]  # goal at the origin: points should lie on the segment [t0, 0]
    d = t[0] / np.linalg.norm(t[0])
    off_line = np.linalg.norm(t - np.outer(t @ d, d), axis=1)
    # Straight up to the discretization (the screw is constant in the rotating camera frame over dt):
    # 0.12 % of the distance with dt = 40 ms, against 8 % for IBVS (L desired) on the same displacement.
    assert off_line.max() < 2e-3 * np.linalg.norm(t[0]), off_line.max()
    plant = ProjectionPlant.from_case(CASE, dt=DT)
    ri = run_servo(plant, make("ibvs-desired", plant), ServoSettings(CASE.s_goal, np.eye(4)))
    ti = ri.record["wMc"][:, :3, 3]
    assert np.linalg.norm(ti - np.outer(ti @ d, d), axis=1).max() > 20 * off_line.max()
    # PnP on exact points and the right K recovers the true pose error
    e0 = r.info[0]["error"]
    np.testing.assert_allclose(e0[:3], CASE.gMi[:3, 3], atol=1e-8)


def test_pbvs_with_a_wrong_calibration_still_converges_in_the_image():
    # c*Mo is estimated from the desired image with the same wrong K_hat: the bias cancels at the goal.
    plant = ProjectionPlant.from_case(CASE, dt=DT)
    K_hat = INTR.scaled(1.1).K
    r = run_servo(plant, PBVS(CASE.model_points, CASE.s_goal, K_hat), ServoSettings(CASE.s_goal, np.eye(4)))
    assert r.converged, r.message


def test_input_validation():
    with pytest.raises(InvalidInputError):
        ClassicalIBVS(CASE.s_goal, -Z_GOAL, K)
    with pytest.raises(InvalidInputError):
        ClassicalIBVS(CASE.s_goal, Z_GOAL, K, interaction="sideways")
    with pytest.raises(InvalidInputError):
        ClassicalIBVS(CASE.s_goal[:2], Z_GOAL[:2], K)
    with pytest.raises(InvalidInputError):
        PBVS(CASE.model_points[:3], CASE.s_goal[:3], K)
    with pytest.raises(InvalidInputError):
        Servo25D(CASE.s_goal, K, d_star_hat=0.0)
