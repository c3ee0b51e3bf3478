"""ProjectionPlant: exact projections, exact motion, seeded noise, loss rules, position limits."""

import numpy as np
import pytest

from vsplan.camera import image_margin, project_points
from vsplan.cases import paper_case
from vsplan.errors import InvalidInputError
from vsplan.geometry import integrate_twist, inv_pose, make_pose, pose_error, transform_points
from vsplan.plant import Plant
from vsplan.servo.projection import ProjectionPlant, project_model, straight_line_reference

CASE = paper_case()


def test_first_observation_is_the_case_initial_image():
    plant = ProjectionPlant.from_case(CASE)
    for name in ("K", "image_size", "dt", *(m for m in dir(Plant) if not m.startswith("_"))):
        assert hasattr(plant, name), name
    obs = plant.observe()
    assert obs.lost is None
    np.testing.assert_allclose(obs.features, CASE.s_init, atol=1e-9)
    # docs/paper_case.md numbers
    np.testing.assert_allclose(obs.features[0], [371.6, 420.8], atol=0.05)
    assert plant.image_size == (640, 480)
    np.testing.assert_allclose(plant.true_depths().min(), 0.72, atol=0.01)


def test_motion_is_the_exact_se3_exponential_and_projection_follows():
    plant = ProjectionPlant.from_case(CASE, dt=0.04)
    T = np.array([0.05, -0.02, 0.03, 0.2, -0.1, 0.3])
    for _ in range(3):
        plant.apply_camera_twist(T)
    expect = CASE.gMi
    for _ in range(3):
        expect = integrate_twist(expect, T, 0.04)
    et, er = pose_error(expect, plant.camera_pose())
    assert et < 1e-12 and er < 1e-12
    p, Z = project_points(transform_points(inv_pose(expect) @ CASE.gMo, CASE.model_points), CASE.intrinsics.K)
    np.testing.assert_allclose(plant.observe().features, p, atol=1e-9)
    np.testing.assert_allclose(plant.true_depths(), Z, atol=1e-12)
    np.testing.assert_allclose(project_model(expect, CASE.gMo, CASE.model_points, CASE.intrinsics.K)[0], p)


def test_noise_is_gaussian_seeded_and_reproducible():
    a = ProjectionPlant.from_case(CASE, noise_px=0.5, rng=np.random.default_rng(3))
    b = ProjectionPlant.from_case(CASE, noise_px=0.5, rng=np.random.default_rng(3))
    c = ProjectionPlant.from_case(CASE, noise_px=0.5, rng=np.random.default_rng(4))
    fa = np.array([a.observe().features for _ in range(500)])
    fb = np.array([b.observe().features for _ in range(500)])
    fc = np.array([c.observe().features for _ in range(500)])
    np.testing.assert_array_equal(fa, fb)
    assert not np.array_equal(fa, fc)
    dev = fa - CASE.s_init
    assert abs(dev.mean()) < 0.05
    assert 0.45 < dev.std() < 0.55
    with pytest.raises(InvalidInputError, match="rng"):
        ProjectionPlant.from_case(CASE, noise_px=0.5)


def test_mark_leaving_the_image_is_lost_with_its_index_and_margin():
    plant = ProjectionPlant.from_case(CASE)
    # Pure translation along +y of the camera moves the image points up (v decreases) ... but first, a
    # translation that pushes mark 0 (v = 420.8, margin 59 px) out of the bottom border.
    wMc = CASE.gMi @ make_pose(np.eye(3), [0.0, -0.1, 0.0])
    plant.set_camera_pose(wMc)
    p, _ = project_model(wMc, CASE.gMo, CASE.model_points, CASE.intrinsics.K)
    outside = np.flatnonzero((p[:, 1] > 480) | (p[:, 1] < 0) | (p[:, 0] < 0) | (p[:, 0] > 640))
    assert outside.size >= 1
    obs = plant.observe()
    assert obs.lost is not None
    for j in outside:
        assert f"mark {j} left the image" in obs.lost
    np.testing.assert_allclose(obs.features, p)  # exact projections are still reported


def test_blob_radius_margin_and_behind_camera():
    # Initial min margin is 59 px: lost with a 60 px blob radius, seen with 58 px.
    assert ProjectionPlant.from_case(CASE, blob_radius_px=58.0).observe().lost is None
    lost = ProjectionPlant.from_case(CASE, blob_radius_px=60.0).observe().lost
    assert lost is not None and "margin 59" in lost
    # Camera turned around: every mark behind it.
    plant = ProjectionPlant.from_case(CASE)
    plant.set_camera_pose(make_pose(np.diag([1.0, -1.0, -1.0]), [0, 0, 0]))
    obs = plant.observe()
    assert obs.lost is not None and obs.lost.count("behind the camera") == 4
    assert np.all(np.isnan(obs.features))


def test_position_limits_clamp_and_report():
    lo, hi = np.array([-1.0, -1.0, -1.0]), np.array([1.0, 1.0, 0.05])
    plant = ProjectionPlant(CASE.model_points, CASE.gMo, CASE.intrinsics, np.eye(4), position_limits=(lo, hi))
    res = plant.apply_camera_twist(np.array([0, 0, 1.0, 0, 0, 0]))  # 4 cm forward: inside
    assert res.joint_limit is None and res.joint_positions.size == 0
    res = plant.apply_camera_twist(np.array([0, 0, 1.0, 0, 0, 0]))  # 8 cm: beyond 5 cm
    assert res.joint_limit == "camera z at upper limit 0.050 m"
    assert plant.camera_pose()[2, 3] == pytest.approx(0.05)


def test_rejects_bad_twist_and_inputs():
    plant = ProjectionPlant.from_case(CASE)
    with pytest.raises(InvalidInputError):
        plant.apply_camera_twist(np.array([np.nan, 0, 0, 0, 0, 0]))
    with pytest.raises(InvalidInputError):
        plant.apply_camera_twist(np.zeros(5))
    with pytest.raises(InvalidInputError):
        ProjectionPlant(CASE.model_points, CASE.gMo, CASE.intrinsics.K, CASE.gMi)  # no image size
    with pytest.raises(InvalidInputError):
        ProjectionPlant.from_case(CASE, dt=0.0)


def test_straight_line_reference_ends_and_is_the_attractive_path():
    s, Z, M = straight_line_reference(CASE.model_points, CASE.gMo, CASE.intrinsics.K, CASE.gMi, np.eye(4), 11)
    assert s.shape == (11, 4, 2) and Z.shape == (11, 4) and M.shape == (11, 4, 4)
    np.testing.assert_allclose(s[0], CASE.s_init, atol=1e-9)
    np.testing.assert_allclose(s[-1], CASE.s_goal, atol=1e-9)
    np.testing.assert_allclose(Z[-1], 0.4, atol=1e-12)
    # camera positions on a straight segment in the goal frame
    t = M[:, :3, 3]
    np.testing.assert_allclose(t, np.linspace(t[0], t[-1], 11), atol=1e-12)
    sm, _, Ms = straight_line_reference(
        CASE.model_points, CASE.gMo, CASE.intrinsics.K, CASE.gMi, np.eye(4), 11, profile="smooth"
    )
    assert np.linalg.norm(Ms[1, :3, 3] - Ms[0, :3, 3]) < 0.1 * np.linalg.norm(M[1, :3, 3] - M[0, :3, 3])


def test_compiled_motion_and_projection_equal_the_float_and_array_references():
    """vsplan.servo._kernels: integrate_twist is vsplan.geometry.integrate_twist_rows bit for bit (random poses and
    screws, small and large rotations); project_marks gives the numpy expression's pixels (the plant's lost-mark
    path) bit for bit, and says False exactly where a mark is behind the camera or closer than r to the border."""
    from vsplan.geometry import integrate_twist_rows, rotvec_to_matrix
    from vsplan.servo import _kernels as kern

    rng = np.random.default_rng(11)
    K = CASE.intrinsics.K
    for i in range(2000):
        M = make_pose(rotvec_to_matrix(rng.normal(size=3)), rng.normal(size=3))
        T = rng.normal(scale=(1e-9 if i % 10 == 0 else 0.5), size=6)
        ref = np.array(integrate_twist_rows(M.tolist(), T.tolist(), 0.04))
        kern.integrate_twist(M, T, 0.04)
        assert np.array_equal(M, ref)
        wP = rng.normal(scale=0.1, size=(4, 3)) + M[:3, 3] + 0.6 * M[:3, 2]  # in front of the camera, mostly
        p = np.empty((4, 2))
        cP = (wP - M[:3, 3]) @ M[:3, :3]
        with np.errstate(divide="ignore", invalid="ignore"):
            q = cP[:, :2] / cP[:, 2:] * np.array([K[0, 0], K[1, 1]]) + K[:2, 2]
        inside = bool(np.all(cP[:, 2] > 0) and np.all(image_margin(q, (640, 480)) >= 5.0))
        assert kern.project_marks(np.ascontiguousarray(cP), K[0, 0], K[1, 1], K[0, 2], K[1, 2], 5.0, 640.0, 480.0,
                                  p) == inside  # fmt: skip
        if inside:
            assert np.array_equal(p, q)
    assert not kern.integrate_twist(M, np.array([0.0, np.nan, 0, 0, 0, 0]), 0.04)
