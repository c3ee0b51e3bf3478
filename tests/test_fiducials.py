"""Fiducial targets: the marker image and model, the detector and its named failures, the rendered plate."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from _photos import exact_marker, marker_to_image_homography, photo_like

from vsplan.camera import Intrinsics, project_points
from vsplan.cases import square_target
from vsplan.config import ARUCO_DICTIONARY_SIZES, TargetConfig, config_from_dict
from vsplan.errors import ConfigError, FiducialNotFoundError, InvalidInputError, TargetNotVisibleError
from vsplan.geometry import inv_pose, make_pose, transform_points
from vsplan.sim.fiducial_target import FiducialTarget
from vsplan.sim.rendering import Renderer
from vsplan.sim.scene import look_at, paper_camera_poses
from vsplan.sim.world import SimWorld
from vsplan.vision.fiducials import (
    MarkerDetector,
    MarkerSpec,
    _edge_offsets,
    aruco_dictionary,
    marker_corners,
    marker_image,
)

INTR = Intrinsics(800.0, 800.0, 320.0, 240.0, 640, 480)


def test_dictionary_table_is_cv2s():
    """The config's table of dictionaries (names and number of markers) is cv2.aruco's."""
    names = {n for n in dir(cv2.aruco) if n.startswith("DICT_")}
    for name, n in ARUCO_DICTIONARY_SIZES.items():
        assert name in names
        assert aruco_dictionary(name).bytesList.shape[0] == n
    # every cv2 dictionary is in the table (cv2 spells some twice: DICT_APRILTAG_16H5 and _16h5)
    assert {n.lower() for n in names} == {n.lower() for n in ARUCO_DICTIONARY_SIZES}
    with pytest.raises(InvalidInputError, match="unknown cv2.aruco dictionary"):
        aruco_dictionary("DICT_9X9_50")


def test_marker_image_and_model():
    spec = MarkerSpec("DICT_5X5_100", 7, quiet_zone_modules=2.0)
    img = marker_image(spec, 10)
    assert img.shape == ((7 + 4) * 10, (7 + 4) * 10)  # 5 bits + 2 border modules + 2 x 2 quiet modules
    assert np.all(img[:20] == 255) and np.all(img[:, :20] == 255)  # quiet zone white
    assert np.all(img[20:30, 20:90] == 0)  # the black border's first row of modules
    np.testing.assert_array_equal(marker_corners(0.15), square_target(0.15))
    with pytest.raises(InvalidInputError, match="marker_id 100"):
        MarkerSpec("DICT_5X5_100", 100)


@pytest.mark.parametrize("dictionary", ["DICT_4X4_50", "DICT_6X6_250", "DICT_APRILTAG_36h11"])
def test_detector_on_photo_like_image(dictionary):
    """Perspective, blur, noise, a textured background: the corners within 0.05 px of where the homography put
    them (measured: 0.015, 0.020, 0.020 px for the three dictionaries), in the model's order."""
    spec = MarkerSpec(dictionary, 3)
    corners = np.array([[210.3, 120.7], [451.2, 160.1], [420.6, 371.9], [180.4, 330.2]])
    img = photo_like(spec, marker_to_image_homography(spec, corners), (640, 480))
    found = MarkerDetector(spec).detect(img)
    assert np.abs(found - corners).max() < 0.05


def test_edge_profile_is_unbiased_for_any_half_length():
    """A box-filtered step within 0.3 px of the profile's centre (where the second fit samples it) read on
    profiles of any half-length ``h``, not only multiples of the 0.25 px sample step: the step within 0.01 px
    (measured <= 0.004 px; a profile stopping short of ``+h`` put it 0.1-0.25 px outward)."""
    for x0 in (19.7, 19.85, 20.0, 20.15, 20.3):
        row = np.clip(np.arange(40) + 0.5 - x0, 0.0, 1.0) * 255.0  # pixel c integrates [c - 0.5, c + 0.5]
        img = np.tile(np.rint(row).astype(np.uint8), (40, 1))
        for h in (1.6, 1.9, 2.2, 2.67, 3.0):
            s0 = _edge_offsets(img, np.array([[20.0, 20.0]]), np.array([1.0, 0.0]), h)
            assert abs(20.0 + s0[0] - x0) < 0.01, (x0, h)


def test_small_foreshortened_marker_corners_are_unbiased():
    """Markers 24-48 px across, foreshortened to 0.55-1 of that across the other pair of edges, at any in-plane
    angle, each pixel the mean of its area (the renderer's supersampled pixels, no blur or noise): every corner
    within 0.03 px of where it was put (measured 0.019 px; with the profile's half-length from the edge's own
    length and one fit, 0.17 px; with a profile short of its end as well, 0.33 px). A biased corner moves the
    pose the image implies by millimetres on a small far marker."""
    spec = MarkerSpec("DICT_4X4_50", 0)
    det = MarkerDetector(spec)
    rng = np.random.default_rng(1)
    for _ in range(12):
        side, squash, angle = rng.uniform(24.0, 48.0), rng.uniform(0.55, 1.0), rng.uniform(0.0, np.pi / 2)
        R = np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])
        square = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]]) * [side, side * squash]
        corners = square @ R.T + [80.0, 60.0] + rng.uniform(-1.0, 1.0, (4, 2))
        found = det.detect(exact_marker(spec, corners, (160, 120)))
        assert np.abs(found - corners).max() < 0.03


def test_detector_failures_name_their_cause():
    spec = MarkerSpec("DICT_4X4_50", 0)
    det = MarkerDetector(spec)
    with pytest.raises(FiducialNotFoundError, match="no marker of the dictionary"):
        det.detect(np.full((240, 320), 128, np.uint8))
    corners = np.array([[60.0, 50.0], [200.0, 60.0], [190.0, 190.0], [70.0, 180.0]])
    other = MarkerSpec("DICT_4X4_50", 5)
    with pytest.raises(FiducialNotFoundError, match=r"ids found: \[5\]"):
        det.detect(photo_like(other, marker_to_image_homography(other, corners), (320, 240)))
    one = photo_like(spec, marker_to_image_homography(spec, corners), (320, 240))
    with pytest.raises(FiducialNotFoundError, match="detected 2 times"):
        det.detect(np.hstack([one, one]))
    with pytest.raises(InvalidInputError, match="uint8"):
        det.detect(np.zeros((10, 10), float))
    assert issubclass(FiducialNotFoundError, TargetNotVisibleError)


def test_rendered_plate_corners_are_the_projected_model():
    """The textured plate in PyBullet: the detected corners are the projected model's, in model order (the
    texture's orientation), within 0.02 px at the paper's goal and initial views at the plant's 4 x 4 sampling
    (measured: 0.002 / 0.004 px); a mirrored texture would decode no id or permute the corners."""
    spec = MarkerSpec("DICT_4X4_50", 0)
    wMo, wMg, wMi = paper_camera_poses()
    with SimWorld() as world:
        target = FiducialTarget(world, 0.15, wMo, spec)
        renderer = Renderer(world.client, INTR, supersample=target.min_supersample)
        for wMc in (wMg, wMi):
            cMo = inv_pose(wMc) @ wMo
            img = renderer.render(wMc, target.pixel_boxes(cMo, INTR.K, INTR.image_size))
            p, _ = project_points(transform_points(cMo, target.oP), INTR.K)
            assert np.abs(MarkerDetector(spec).detect(img) - p).max() < 0.02


def test_corners_follow_the_camera_smoothly():
    """Along a slow camera motion (40 steps of 0.5 mm) the corners' error w.r.t. the projected model stays
    within 0.06 px of its mean (measured 0.045 px, standard deviation 0.013 px; cv2.cornerSubPix alone at 2 x 2
    sampling: 0.58 px, 0.16 px), and the mean within 0.01 px (measured 0.002 px): the loop can bring the image
    to the goal's and the pose with it."""
    spec = MarkerSpec("DICT_4X4_50", 0)
    K = Intrinsics(400.0, 400.0, 160.0, 120.0, 320, 240)
    wMo = make_pose(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, 0.0])
    errors = []
    with SimWorld() as world:
        target = FiducialTarget(world, 0.113, wMo, spec)
        renderer = Renderer(world.client, K, supersample=target.min_supersample)
        det = MarkerDetector(spec)
        for k in range(40):
            wMc = look_at([0.1 + 0.0005 * k, 0.05, 0.4], [0.0, 0.0, 0.0], up=[0.0, 1.0, 0.0])
            cMo = inv_pose(wMc) @ wMo
            p, _ = project_points(transform_points(cMo, target.oP), K.K)
            errors.append(det.detect(renderer.render(wMc, target.pixel_boxes(cMo, K.K, K.image_size))) - p)
    e = np.array(errors)
    assert np.abs(e - e.mean(axis=0)).max() < 0.06
    assert np.abs(e.mean(axis=0)).max() < 0.01


def test_target_config():
    assert TargetConfig().kind == "disks"
    with pytest.raises(ConfigError, match="target.dictionary"):
        config_from_dict({"target": {"kind": "aruco", "dictionary": "DICT_3X3_9"}})
    with pytest.raises(ConfigError, match="marker_id 50 is not in DICT_4X4_50"):
        config_from_dict({"target": {"kind": "aruco", "marker_id": 50}})
    with pytest.raises(ConfigError, match="scene.marks_m"):
        config_from_dict({"target": {"kind": "aruco"}, "scene": {"marks_m": [[0, 0], [1, 0], [1, 1], [0, 1]]}})
    with pytest.raises(ConfigError, match="occlude_mark"):
        config_from_dict({"target": {"kind": "aruco"}, "faults": {"occlude_mark": 1, "occlude_frames": 3}})
    spec = MarkerSpec.from_config(TargetConfig(kind="aruco", dictionary="DICT_APRILTAG_16h5", marker_id=29))
    assert spec is not None and spec.modules == 6 and MarkerSpec.from_config(TargetConfig()) is None


def test_sweep_marker_targets():
    """A rendered sweep's marker: refused extra marks and occlusion faults; accepted scenes keep every corner
    the margin plus the quiet zone's image inside both images, and every module >= min_disk_axis_px across."""
    from vsplan.camera import image_margin
    from vsplan.sweep.scenarios import clearance_m, draw_scenario, min_disk_axis_px
    from vsplan.sweep.sweep_config import load_sweep_config, sweep_config_from_dict

    base = {"mode": "rendered", "target": {"kind": "aruco"}}
    with pytest.raises(ConfigError, match="extra_marks"):
        sweep_config_from_dict({**base, "target": {"kind": "aruco", "extra_marks": 2}})
    with pytest.raises(ConfigError, match="occlude_mark"):
        sweep_config_from_dict({**base, "faults": {"occlude_mark": 0, "occlude_frames": 2}})
    cfg = load_sweep_config("configs/sweeps/broad_targets_rendered_aruco.toml")
    K = Intrinsics(400.0, 400.0, 160.0, 120.0, 320, 240).K
    for trial in range(20):
        sc = draw_scenario(cfg, trial)
        oP = sc.model_points
        np.testing.assert_allclose(oP, marker_corners(np.linalg.norm(oP[1] - oP[0])), atol=1e-12)
        q = clearance_m(cfg, oP)
        assert q == pytest.approx(np.linalg.norm(oP[1] - oP[0]) / 6.0)  # one module of a 4x4 marker
        for cMo in (sc.gMo, inv_pose(sc.gMi) @ sc.gMo):
            p, Z = project_points(transform_points(cMo, oP), K)
            assert np.all(image_margin(p, (320, 240)) >= cfg.margin_px + 400.0 * q / Z - 1e-9)
            assert min_disk_axis_px(cfg, oP, cMo) >= cfg.acceptance.min_disk_axis_px


def test_plant_measures_the_marker_in_model_order():
    """BulletPlant on a marker: the corners in model order within 0.02 px of the projected model at the goal
    (measured 0.002 px); with the marker out of view, every corner NaN and the cause with the frame index."""
    from vsplan.config import load_config
    from vsplan.sim.views import make_plant
    from vsplan.stages.common import scene_from_config

    scene = scene_from_config(load_config("configs/paper/fig6_planar_aruco.toml"))
    try:
        plant = make_plant(scene)
        assert plant.renderer.supersample == 4
        obs = plant.observe()
        assert obs.lost is None
        assert np.abs(obs.features - plant.projected_marks()[0]).max() < 0.02
        scene.target.set_pose(make_pose(np.eye(3), [5.0, 5.0, 0.0]))  # far outside the goal camera's view
        obs = plant.observe()
        assert np.all(np.isnan(obs.features))
        assert obs.lost is not None and "marker 0 of DICT_4X4_50 not detected" in obs.lost and "[frame 1]" in obs.lost
    finally:
        scene.close()
