"""Homography estimation and the decomposition choice rule (sec. 3.1, Eq. 5-8)."""

import numpy as np
import pytest

from vsplan.camera import Intrinsics, image_margin, pixel_to_normalized, project_points
from vsplan.errors import DegenerateGeometryError, PointBehindCameraError
from vsplan.geometry import inv_pose, make_pose, rotvec_to_matrix, transform_points
from vsplan.homography import (
    candidate_depths,
    check_not_collinear,
    decompose_homography,
    estimate_homography,
    euclidean_homography,
    planar_motion_from_images,
    rho,
)

INTR = Intrinsics(800, 780, 330, 235, 640, 480)
K = INTR.K


def random_planar_scene(rng, max_tilt_deg=40.0):
    """A positioning scene: goal camera facing a plane (tilt <= max_tilt_deg), N in 4..8 marks in both images."""
    while True:
        tilt_axis = np.array([*rng.normal(size=2), 0.0])
        tilt_axis /= np.linalg.norm(tilt_axis)
        gRo = rotvec_to_matrix(tilt_axis * np.deg2rad(rng.uniform(0, max_tilt_deg)))
        d = rng.uniform(0.3, 1.5)
        gMo = make_pose(gRo, [0, 0, d])
        n = int(rng.integers(4, 9))
        oP = np.column_stack((rng.uniform(-0.25, 0.25, (n, 2)) * d, np.zeros(n)))
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        gRc = rotvec_to_matrix(axis * np.deg2rad(rng.uniform(0, 60)))
        gtc = rng.normal(scale=0.3 * d, size=3)
        gMc = make_pose(gRc, gtc)
        gP = transform_points(gMo, oP)
        cP = transform_points(inv_pose(gMc), gP)
        if np.any(gP[:, 2] <= 0) or np.any(cP[:, 2] <= 0.05):
            continue
        p_star = project_points(gP, K)[0]
        p = project_points(cP, K)[0]
        if image_margin(p_star, INTR.image_size).min() < 5 or image_margin(p, INTR.image_size).min() < 5:
            continue
        try:
            check_not_collinear(p_star, "p_star")
        except DegenerateGeometryError:
            continue
        n_star = gRo[:, 2]
        plane_d = float(n_star @ gMo[:3, 3])
        return p_star, p, gMc, n_star, plane_d


@pytest.mark.parametrize(("max_tilt_deg", "prior_error_deg"), [(0.0, 0.0), (40.0, 5.0)])
def test_decomposition_choice_recovers_the_truth_on_random_scenes(max_tilt_deg, prior_error_deg):
    """The choice rule on 150 random scenes each: (a) desired view facing the plane (the paper's and vsplan's
    set-up) with the default prior, the optical axis; (b) planes tilted up to 40 deg with a prior normal off by
    up to 5 deg. (Measured: with a 10 deg prior error about 2% of such scenes pick the twin solution -- the rule
    needs a prior within a few degrees when both candidates face the camera.)"""
    rng = np.random.default_rng(2024)
    failures = []
    n_scenes = 150
    for i in range(n_scenes):
        p_star, p, gMc, n_star, d = random_planar_scene(rng, max_tilt_deg)
        axis = np.cross(n_star, rng.normal(size=3))
        axis /= np.linalg.norm(axis)
        prior = rotvec_to_matrix(axis * np.deg2rad(rng.uniform(0, prior_error_deg))) @ n_star
        motion, G, H = planar_motion_from_images(p_star, p, K, prior)
        err_R = np.abs(motion.gRc - gMc[:3, :3]).max()
        err_t = np.abs(motion.gtc_over_d - gMc[:3, 3] / d).max()
        err_n = np.abs(motion.n_star - n_star).max()
        if max(err_R, err_t, err_n) > 1e-6:
            failures.append((i, err_R, err_t, err_n))
    assert not failures, f"{len(failures)}/{n_scenes} scenes: wrong decomposition chosen: {failures[:5]}"


def test_euclidean_homography_is_R_plus_t_n():
    rng = np.random.default_rng(5)
    p_star, p, gMc, n_star, d = random_planar_scene(rng)
    G = estimate_homography(p_star, p)
    H = euclidean_homography(G, K, pixel_to_normalized(p_star, K))
    cMg = inv_pose(gMc)
    H_true = cMg[:3, :3] + np.outer(cMg[:3, 3] / d, n_star)  # Eq. (7)
    np.testing.assert_allclose(H, H_true, atol=1e-8)
    assert len(decompose_homography(H)) in (2, 4)


def test_rho_eq8_matches_depth_over_d_star():
    rng = np.random.default_rng(6)
    p_star, p, gMc, n_star, d = random_planar_scene(rng)
    motion, _, _ = planar_motion_from_images(p_star, p, K)
    m = pixel_to_normalized(p, K)
    r = rho(motion.gRc, motion.gtc_over_d, motion.n_star, m)
    _, zc = candidate_depths(motion, pixel_to_normalized(p_star, K))
    np.testing.assert_allclose(r, zc, rtol=1e-9)
    # Against the ground truth depths.
    m_star = np.column_stack((pixel_to_normalized(p_star, K), np.ones(len(p))))
    gP = m_star * (d / (m_star @ n_star))[:, None]
    Z = transform_points(inv_pose(gMc), gP)[:, 2]
    np.testing.assert_allclose(r, Z / d, rtol=1e-7)


def test_points_behind_a_camera_have_no_valid_decomposition():
    rng = np.random.default_rng(9)
    p_star, p, gMc, n_star, d = random_planar_scene(rng)
    motion, _, H = planar_motion_from_images(p_star, p, K)
    from vsplan.homography import choose_decomposition

    m_star = pixel_to_normalized(p_star, K)
    with pytest.raises(PointBehindCameraError):
        choose_decomposition(decompose_homography(H), -m_star * 50)  # points that no candidate sees in front


def test_pure_rotation_homography_falls_back_to_the_prior_normal():
    """At the goal position (t = 0) the normal is unobservable: no NaN, the rotation is still exact."""
    rng = np.random.default_rng(12)
    p_star, _, _, n_star, d = random_planar_scene(rng, 0.0)
    gRc = rotvec_to_matrix([0.1, -0.2, 0.3])
    gP = np.column_stack((pixel_to_normalized(p_star, K), np.ones(len(p_star)))) * d
    p = project_points(gP @ gRc, K)[0]  # cP = gRc^T gP
    motion, _, _ = planar_motion_from_images(p_star, p, K)
    np.testing.assert_allclose(motion.gRc, gRc, atol=1e-9)
    np.testing.assert_allclose(motion.gtc_over_d, 0.0, atol=1e-9)
    assert np.all(np.isfinite(motion.n_star))


def test_four_point_homography_and_array_choice_equal_the_general_path():
    """The 2.5D controller's per-frame path (homography_4_points, normalize_euclidean, choose_motion) gives the
    Euclidean homography and the decomposition of planar_motion_from_images (least squares + Gauss-Newton,
    decompose_homography, choose_decomposition) on 200 random four-mark scenes. Measured: |H| and the chosen
    (R, t/d*, n*) differ by <= 1.5e-10 (the same candidate every time); bounds 1e-9, ~6x that."""
    from vsplan.homography import choose_motion, homography_4_points, normalize_euclidean

    rng = np.random.default_rng(7)
    done = 0
    while done < 200:
        p_star, p, gMc, n_star, d = random_planar_scene(rng)
        if len(p_star) != 4:
            continue
        done += 1
        motion, _, H = planar_motion_from_images(p_star, p, K)
        m_star, m = pixel_to_normalized(p_star, K), pixel_to_normalized(p, K)
        mh = np.column_stack((m_star, np.ones(4)))
        H4 = normalize_euclidean(homography_4_points(m_star, m), mh)
        np.testing.assert_allclose(H4, H, atol=1e-9)
        fast = choose_motion(H4, mh, np.array([0.0, 0.0, 1.0]))
        np.testing.assert_allclose(fast.cRg, motion.cRg, atol=1e-9)
        np.testing.assert_allclose(fast.ctg_over_d, motion.ctg_over_d, atol=1e-9)
        np.testing.assert_allclose(fast.n_star, motion.n_star, atol=1e-9)
        # the transfer error of the four-point homography is zero up to rounding (measured <= 1.0e-13)
        q = mh @ homography_4_points(m_star, m).T
        assert np.abs(q[:, :2] / q[:, 2:] - m).max() < 1e-11


def test_four_point_homography_rejects_collinear_points():
    from vsplan.homography import homography_4_points

    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    collinear = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [0.0, 1.0]])
    with pytest.raises(DegenerateGeometryError, match="collinear"):
        homography_4_points(square, collinear)
    with pytest.raises(DegenerateGeometryError, match="collinear"):
        homography_4_points(collinear, square)
