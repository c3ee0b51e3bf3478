"""BulletPlant on the paper scene: reachable poses, the 4 marks in both images, actuation, lost marks.

Centroid tolerances on the paper's poses (binary TinyRenderer rasterisation, no supersampling):
measured - exact ellipse centroid <= 0.15 px (disk radius 6-12 px at 320x240, quantisation);
measured - centre projection <= 0.3 px (the perspective bias at the initial pose is 0.03-0.07 px at
320x240, 0.07-0.14 px at 640x480, plus the quantisation).
"""

from __future__ import annotations

import numpy as np
import pytest

from vsplan.camera import image_margin
from vsplan.errors import NotRigidError
from vsplan.geometry import integrate_twist, inv_pose, make_pose, pose_error, pose_from_thetau
from vsplan.plant import ActuationResult, Observation
from vsplan.sim.bullet_plant import BulletPlant, NoiseSettings
from vsplan.sim.robots import UnreachablePoseError
from vsplan.sim.scene import build_paper_scene
from vsplan.vision.disk_projection import perspective_bias, projected_disk_centroid

#: docs/paper_case.md: centre projections at the initial pose, 640x480, fx = fy = 800.
PAPER_INITIAL_PX = np.array([[371.6, 420.8], [224.7, 404.8], [280.3, 308.5], [410.8, 315.7]])


@pytest.fixture(scope="module")
def scene():
    with build_paper_scene(320, 240, robot="gantry") as s:
        yield s


@pytest.fixture
def plant(scene):
    p = scene.make_plant()
    p.move_camera_to(scene.wMc_goal, q0=scene.q_goal)
    return p


def _expected(plant, scene):
    cMo = inv_pose(plant.camera_pose()) @ scene.wMo
    ellipse = np.array([projected_disk_centroid(cMo, c, scene.target.disk_radius, plant.K) for c in scene.oP])
    centre, _ = plant.projected_marks()
    return ellipse, centre, cMo


def test_paper_scene_geometry(scene):
    assert np.allclose(scene.gMo, make_pose(np.eye(3), [0.0, 0.0, 0.4]))
    gMi = pose_from_thetau([-0.3, -0.55, -0.12], np.deg2rad([28.0, 78.0, 147.0]))
    assert np.allclose(scene.gMi, gMi)
    assert scene.robot.within_limits(scene.q_goal) and scene.robot.within_limits(scene.q_init)
    # the gantry's wrist is far from its singularity (q5 = +-90 deg) at both poses
    for q in (scene.q_goal, scene.q_init):
        assert abs(np.cos(q[4])) > 0.9
        assert np.linalg.svd(scene.robot.jacobian(q, frame="flange"), compute_uv=False).min() > 0.3


@pytest.mark.parametrize("which", ["goal", "init"])
def test_four_marks_visible_and_centroids_match_projection(scene, plant, which):
    wMc = scene.wMc_goal if which == "goal" else scene.wMc_init
    obs = plant.capture_at(wMc, q0=scene.q_goal if which == "goal" else scene.q_init)
    assert isinstance(obs, Observation) and obs.lost is None
    assert obs.image.shape == (240, 320, 3)
    assert pose_error(plant.camera_pose(), wMc)[0] < 1e-4
    ellipse, centre, cMo = _expected(plant, scene)
    assert np.abs(obs.features - ellipse).max() <= 0.15
    assert np.abs(obs.features - centre).max() <= 0.3
    assert np.all(image_margin(obs.features, plant.image_size) > 20)
    bias = np.linalg.norm(perspective_bias(cMo, scene.oP, scene.target.disk_radius, plant.K), axis=1)
    if which == "goal":
        assert bias.max() < 1e-9  # fronto-parallel: no bias
    else:
        assert 0.02 < bias.min() and bias.max() < 0.1


def test_paper_initial_image_at_640x480_matches_the_documented_points():
    with build_paper_scene(640, 480, robot="gantry") as s:
        p = s.make_plant(keep_images=False)
        obs = p.capture_at(s.wMc_init, q0=s.q_init)
        assert obs.lost is None and obs.image is None
        ellipse, centre, cMo = _expected(p, s)
        assert np.abs(obs.features - PAPER_INITIAL_PX).max() < 0.35  # doc rounds to 0.1 px; bias ~0.1
        assert np.abs(obs.features - ellipse).max() <= 0.15
        bias = np.linalg.norm(perspective_bias(cMo, s.oP, s.target.disk_radius, p.K), axis=1)
        assert 0.05 < bias.min() and bias.max() < 0.2


def test_xarm6_scene_reaches_both_poses_and_sees_the_marks():
    with build_paper_scene(320, 240, robot="xarm6") as s:
        p = s.make_plant(keep_images=False)
        for wMc, q0 in ((s.wMc_goal, s.q_goal), (s.wMc_init, s.q_init)):
            obs = p.capture_at(wMc, q0=q0)
            assert obs.lost is None
            assert pose_error(p.camera_pose(), wMc)[0] < 1e-4


def test_camera_twist_moves_camera_like_integrate_twist(scene, plant):
    wMc0 = plant.camera_pose()
    T = np.array([0.02, -0.01, 0.03, 0.1, -0.05, 0.2])
    res = plant.apply_camera_twist(T)
    assert isinstance(res, ActuationResult)
    assert res.joint_limit is None and not res.saturated
    assert res.joint_positions.shape == (6,) and res.joint_velocities.shape == (6,)
    dt_, dr_ = pose_error(plant.camera_pose(), integrate_twist(wMc0, T, plant.dt))
    moved = pose_error(plant.camera_pose(), wMc0)
    assert moved[0] > 1e-3 and moved[1] > 5e-3  # it did move (1.5 mm, 9 mrad) ...
    assert dt_ < 2e-5 and dr_ < 2e-4  # ... along the commanded screw


def test_saturation_is_reported_and_direction_kept(scene, plant):
    wMc0 = plant.camera_pose()
    T = np.array([0.0, 0.0, 3.0, 0.0, 0.0, 0.0])  # 3 m/s along the optical axis (down)
    res = plant.apply_camera_twist(T)
    assert res.saturated
    assert np.all(np.abs(res.joint_velocities) <= scene.robot.max_velocity + 1e-9)
    d = inv_pose(wMc0) @ plant.camera_pose()
    assert d[2, 3] == pytest.approx(0.5 * plant.dt, rel=1e-3)  # z joint at its 0.5 m/s limit
    assert np.abs(d[:2, 3]).max() < 1e-6


def test_joint_limit_is_reported(scene, plant):
    T = np.array([0.0, 0.0, -0.5, 0.0, 0.0, 0.0])  # straight up
    hit = None
    for _ in range(60):
        hit = plant.apply_camera_twist(T).joint_limit
        if hit:
            break
    assert hit == "joint 'z' at upper limit 0.4 m"


def test_lost_when_a_mark_leaves_the_image(scene, plant):
    """Slide + roll the camera from the goal until a disk reaches the border: lost, with that mark."""
    obs = plant.observe()
    assert obs.lost is None
    T = np.array([0.06, 0.0, 0.0, 0.0, 0.0, 0.15])
    frame = 0
    prev = obs
    while obs.lost is None and frame < 80:
        prev = obs
        plant.apply_camera_twist(T)
        obs = plant.observe()
        frame += 1
    assert obs.lost is not None, "no mark left the image"
    assert prev.lost is None and np.all(np.isfinite(prev.features))
    # the mark named is the one whose disk (radius ~12 px) reaches the border in the ground truth
    centre, _ = plant.projected_marks()
    margins = image_margin(centre, plant.image_size)
    i = int(np.argmin(margins))
    assert margins[i] < 13.0 and np.sort(margins)[1] > 13.0
    assert f"mark {i} touches the image border" in obs.lost
    assert f"[frame {frame}]" in obs.lost
    assert np.all(np.isnan(obs.features[i]))


def test_observation_is_deterministic(scene, plant):
    plant.move_camera_to(scene.wMc_init, q0=scene.q_init)
    a = plant.observe()
    plant.reset_tracking()
    b = plant.observe()
    assert a.image.tobytes() == b.image.tobytes()
    assert np.array_equal(a.features, b.features)
    with build_paper_scene(320, 240, robot="gantry") as other:
        p2 = other.make_plant()
        c = p2.capture_at(other.wMc_init, q0=other.q_init)
    assert a.image.tobytes() == c.image.tobytes() and np.array_equal(a.features, c.features)


def test_noise_is_seeded(scene, plant):
    noise = NoiseSettings(image_std=4.0, feature_std_px=0.2)
    feats = []
    for _ in range(2):
        p = scene.make_plant(noise=noise, rng=np.random.default_rng(7))
        feats.append(p.capture_at(scene.wMc_goal, q0=scene.q_goal).features)
    assert np.array_equal(feats[0], feats[1])
    ellipse, _, _ = _expected(plant, scene)
    assert 0.0 < np.abs(feats[0] - ellipse).max() < 1.5


def test_bad_plant_inputs(scene):
    bad = scene.eMc.copy()
    bad[:3, :3] *= 1.1
    with pytest.raises(NotRigidError, match="eMc"):
        BulletPlant(scene.world, scene.robot, scene.target, scene.intrinsics, bad)
    with pytest.raises(ValueError, match="rng"):
        scene.make_plant(noise=NoiseSettings(feature_std_px=1.0))
    p = scene.make_plant()
    with pytest.raises(ValueError, match="6 finite"):
        p.apply_camera_twist([0.0, 1.0])
    with pytest.raises(UnreachablePoseError, match="wMe="):
        p.move_camera_to(make_pose(np.diag([1.0, -1.0, -1.0]), [3.0, 0.0, 0.4]))
    with pytest.raises(UnreachablePoseError):
        build_paper_scene(320, 240, translation=(2.0, 0.0, 0.0))
