"""Geometry: theta-u Jacobians by finite differences (docs/DESIGN.md, "Hazards measured"), SE(3) helpers."""

import numpy as np
import pytest

from vsplan.errors import NotRigidError
from vsplan.geometry import (
    Lw,
    Lw_inverse,
    check_rigid,
    integrate_twist,
    inv_pose,
    make_pose,
    matrix_to_rotvec,
    rotvec_to_matrix,
    sinc,
    skew,
    twist_transform,
)


def random_rotvec(rng, max_angle=3.0):
    axis = rng.normal(size=3)
    return axis / np.linalg.norm(axis) * rng.uniform(0.05, max_angle)


def printed_Lw_inverse(thetau):
    """L_w^-1 exactly as printed in the paper (sec. 2)."""
    theta = np.linalg.norm(thetau)
    ux = skew(thetau / theta)
    return np.eye(3) + theta / 2 * sinc(theta / 2) ** 2 * ux + (1 - sinc(theta)) * ux @ ux


@pytest.mark.parametrize("seed", range(60))
def test_Lw_inverse_maps_dthetau_to_camera_frame_omega(seed):
    """d(u theta)/dt = Lw(u theta) w with w in the moving (camera) frame: central differences, rel. 1e-7."""
    rng = np.random.default_rng(seed)
    tu = random_rotvec(rng)
    w = rng.normal(size=3)
    R = rotvec_to_matrix(tu)
    h = 1e-6
    d_fd = (matrix_to_rotvec(R @ rotvec_to_matrix(h * w)) - matrix_to_rotvec(R @ rotvec_to_matrix(-h * w))) / (2 * h)
    np.testing.assert_allclose(Lw(tu) @ w, d_fd, rtol=1e-7, atol=1e-7)
    np.testing.assert_allclose(Lw_inverse(tu) @ d_fd, w, rtol=1e-7, atol=1e-7)
    np.testing.assert_allclose(Lw(tu) @ Lw_inverse(tu), np.eye(3), atol=1e-12)


def test_printed_Lw_inverse_is_the_goal_frame_velocity():
    """The printed sign maps d(u theta)/dt to the angular velocity in the goal frame, not the camera's."""
    rng = np.random.default_rng(1)
    tu = random_rotvec(rng, 2.5)
    R = rotvec_to_matrix(tu)
    w_goal = rng.normal(size=3)
    h = 1e-6
    # Rotating by w_goal expressed in the goal (left) frame.
    d_fd = (
        matrix_to_rotvec(rotvec_to_matrix(h * w_goal) @ R) - matrix_to_rotvec(rotvec_to_matrix(-h * w_goal) @ R)
    ) / (2 * h)
    np.testing.assert_allclose(printed_Lw_inverse(tu) @ d_fd, w_goal, rtol=1e-7, atol=1e-7)
    # ...and it is NOT the camera-frame one used with L:
    assert np.linalg.norm(printed_Lw_inverse(tu) - Lw_inverse(tu)) > 0.1


def test_integrate_twist_matches_small_steps():
    rng = np.random.default_rng(3)
    M0 = make_pose(rotvec_to_matrix(random_rotvec(rng)), rng.normal(size=3))
    T = rng.normal(size=6)
    exact = integrate_twist(M0, T, 0.7)
    M = M0.copy()
    n = 20000
    for _ in range(n):
        dM = make_pose(rotvec_to_matrix(T[3:] * 0.7 / n), T[:3] * 0.7 / n)
        M = M @ dM
    np.testing.assert_allclose(M, exact, atol=1e-4)


def test_twist_transform_moves_screws_between_rigid_frames():
    rng = np.random.default_rng(4)
    eMc = make_pose(rotvec_to_matrix(random_rotvec(rng)), rng.normal(size=3) * 0.1)
    wMe = make_pose(rotvec_to_matrix(random_rotvec(rng)), rng.normal(size=3))
    Tc = rng.normal(size=6)
    dt = 1e-6
    wMc1 = integrate_twist(wMe @ eMc, Tc, dt)
    Te = twist_transform(eMc) @ Tc
    wMe1 = integrate_twist(wMe, Te, dt)
    np.testing.assert_allclose(wMe1 @ eMc, wMc1, atol=1e-12)


def test_inv_pose_and_check_rigid():
    rng = np.random.default_rng(5)
    M = make_pose(rotvec_to_matrix(random_rotvec(rng)), rng.normal(size=3))
    np.testing.assert_allclose(inv_pose(M) @ M, np.eye(4), atol=1e-12)
    check_rigid(M, "M")
    bad = M.copy()
    bad[:3, :3] *= 1.1
    with pytest.raises(NotRigidError, match="eMc"):
        check_rigid(bad, "eMc")
    with pytest.raises(NotRigidError, match="4x4"):
        check_rigid(np.eye(3), "eMc")
    reflect = np.diag([1.0, 1.0, -1.0, 1.0])
    with pytest.raises(NotRigidError, match="det"):
        check_rigid(reflect, "eMc")


def test_fast_rotvec_is_scipys():
    """fast_matrix_to_rotvec (the controllers' per-frame conversion) is Rotation.from_matrix().as_rotvec() on
    rotation matrices: bit for bit on 3000 random ones (measured), including angles near 0 and near pi."""
    from vsplan.geometry import fast_matrix_to_rotvec

    rng = np.random.default_rng(11)
    for i in range(3000):
        tu = random_rotvec(rng, np.pi)
        if i % 3 == 1:
            tu *= 1e-7 / np.linalg.norm(tu)
        elif i % 3 == 2:
            tu *= (np.pi - 1e-6) / np.linalg.norm(tu)
        R = rotvec_to_matrix(tu)
        np.testing.assert_array_equal(fast_matrix_to_rotvec(R), matrix_to_rotvec(R))
