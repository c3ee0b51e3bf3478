"""2.5D visual servoing: its interaction matrix by finite differences, the homography-based error, the law."""

import numpy as np
import pytest

from vsplan.camera import Intrinsics
from vsplan.cases import make_case, square_target
from vsplan.control import Servo25D, interaction_matrix_25d
from vsplan.geometry import (
    integrate_twist,
    inv_pose,
    make_pose,
    matrix_to_rotvec,
    pose_from_thetau,
    rotvec_to_matrix,
    transform_points,
)
from vsplan.servo.loop import ServoSettings, run_servo
from vsplan.servo.projection import ProjectionPlant, project_model

INTR = Intrinsics(800.0, 800.0, 320.0, 240.0, 640, 480)
K = INTR.K
# A tilted plane (25 deg about y, 10 deg about x), 0.45 m in front of the goal camera.
GMO = make_pose(rotvec_to_matrix(np.deg2rad([10.0, 25.0, 0.0])), [0.01, -0.02, 0.45])
GMI = GMO @ pose_from_thetau([0, 0, 0], np.deg2rad([6.0, -5.0, 20.0])) @ inv_pose(GMO)
GMI = GMI @ make_pose(np.eye(3), [0.03, -0.02, -0.05])
CASE = make_case(INTR, square_target(0.15), GMO, GMI)
N_STAR = GMO[:3, 2]  # plane normal in the goal frame
D_STAR = float(N_STAR @ GMO[:3, 3])


def exact_error(wMc, gX):
    """Ground-truth 2.5D error of the plane point gX (goal frame = world), and (x, y, Z)."""
    cX = transform_points(inv_pose(wMc), gX[None])[0]
    x, y, Z = cX[0] / cX[2], cX[1] / cX[2], cX[2]
    gx = gX[:2] / gX[2]
    tu = matrix_to_rotvec(wMc[:3, :3])  # c*Rc with the goal frame as world
    return np.array([x - gx[0], y - gx[1], np.log(Z / gX[2]), *tu]), (x, y, Z)


def centroid_point():
    """The plane point seen at the centroid of the desired image (the 'centroid' reference)."""
    m = np.append(((CASE.s_goal - K[:2, 2]) / [K[0, 0], K[1, 1]]).mean(axis=0), 1.0)
    return m * D_STAR / (N_STAR @ m)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_interaction_matrix_matches_finite_differences(seed):
    rng = np.random.default_rng(seed)
    wMc = pose_from_thetau(rng.uniform(-0.1, 0.1, 3), rng.uniform(-1.0, 1.0, 3))  # up to ~100 deg
    gX = np.array([0.05, -0.04, 0.5]) + rng.uniform(-0.05, 0.05, 3)
    T = rng.normal(size=6)
    h = 1e-6
    ep, _ = exact_error(integrate_twist(wMc, T, h), gX)
    em, _ = exact_error(integrate_twist(wMc, T, -h), gX)
    e, (x, y, Z) = exact_error(wMc, gX)
    L = interaction_matrix_25d(x, y, Z, e[3:])
    np.testing.assert_allclose(L @ T, (ep - em) / (2 * h), rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("reference", ["centroid", 0])
def test_homography_error_is_the_true_error(reference):
    ctl = Servo25D(CASE.s_goal, K, d_star_hat=D_STAR, reference=reference)
    gX = centroid_point() if reference == "centroid" else transform_points(GMO, CASE.model_points)[0]
    e, info = ctl.error(CASE.s_init)
    e_true, (x, y, Z) = exact_error(GMI, gX)
    np.testing.assert_allclose(e, e_true, atol=1e-9)
    np.testing.assert_allclose(info["n_star"], N_STAR, atol=1e-9)
    T, info = ctl.twist(CASE.s_init, 0)
    assert info["Z_hat"] == pytest.approx(Z, rel=1e-9)  # exact d* and K: exact depth


def test_law_gives_exponential_decrease_of_the_error():
    lam = 0.8
    ctl = Servo25D(CASE.s_goal, K, d_star_hat=D_STAR, lam=lam)
    e0, _ = ctl.error(CASE.s_init)
    T, _ = ctl.twist(CASE.s_init, 0)
    h = 1e-5
    s1, _ = project_model(integrate_twist(GMI, T, h), GMO, CASE.model_points, K)
    e1, _ = ctl.error(s1)
    np.testing.assert_allclose((e1 - e0) / h, -lam * e0, rtol=1e-4, atol=1e-9)


def test_degenerate_homography_near_the_goal_gives_a_finite_twist():
    ctl = Servo25D(CASE.s_goal, K, d_star_hat=D_STAR)
    ctl.twist(CASE.s_init, 0)  # learns n* from a well-conditioned view
    T, info = ctl.twist(CASE.s_goal, 1)
    assert np.all(np.isfinite(T)) and np.abs(T).max() < 1e-9
    # A pure rotation of 0.02 deg: H is (numerically) a rotation, whose decomposition has no normal; the fit with the
    # normal learnt gives the rotation.
    wMc = pose_from_thetau([0, 0, 0], np.deg2rad([0.0, 0.0, 0.02]))
    s, _ = project_model(wMc, GMO, CASE.model_points, K)
    T, info = ctl.twist(s, 2)
    np.testing.assert_allclose(info["thetau"], np.deg2rad([0.0, 0.0, 0.02]), atol=1e-9)
    np.testing.assert_allclose(T[3:], -ctl.lam * np.deg2rad([0.0, 0.0, 0.02]), atol=1e-9)


def test_converges_with_calibration_and_depth_errors():
    # Malis et al.'s point: robust to a 10 % error on K and 20 % on d*.
    plant = ProjectionPlant.from_case(CASE, dt=0.04)
    ctl = Servo25D(CASE.s_goal, INTR.scaled(1.1).K, d_star_hat=1.2 * D_STAR)
    r = run_servo(plant, ctl, ServoSettings(CASE.s_goal, np.eye(4), max_time_s=20.0))
    assert r.converged, r.message


def test_twist_is_minus_lambda_L_inverse_e():
    """The law written out in Servo25D.twist is T = -lambda L^-1 e with L of interaction_matrix_25d (a 6x6
    solve): on 100 views between the initial and the desired one, equal to 1e-14 relative (measured 4e-16)."""
    ctl = Servo25D(CASE.s_goal, K, d_star_hat=D_STAR, lam=0.7)
    rng = np.random.default_rng(5)
    for k in range(100):
        s = CASE.s_goal + (CASE.s_init - CASE.s_goal) * rng.uniform(0, 1) + rng.normal(0, 1, CASE.s_goal.shape)
        T, info = ctl.twist(s, k)
        L = interaction_matrix_25d(info["x"], info["y"], info["Z_hat"], info["error"][3:])
        T_solve = -0.7 * np.linalg.solve(L, info["error"])
        np.testing.assert_allclose(T, T_solve, rtol=0, atol=1e-14 * np.abs(T_solve).max())
