"""Views with a disk seen edge-on are not valid scenes (issue 10: "both views valid").

``broad_targets_rendered``'s trials 2 and 20 (tilt 53-57 deg *from the goal camera*) were seen from the
initial camera 87-88 deg from the plate's normal: lines 0.3-0.6 px thick in which the global-Otsu detector
found no blob (every method ended ``detection_failed``) and whose centroids, where the per-mark detector finds
them, are not the disks' (below). The acceptance rejects such draws by the minor axis of each
disk's image (:func:`vsplan.sweep.scenarios.min_disk_axis_px`, ``acceptance.min_disk_axis_px``, reason
``edge_on``).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vsplan.camera import project_points
from vsplan.geometry import inv_pose, make_pose, rotvec_to_matrix, transform_points
from vsplan.sweep.scenarios import REJECTION_REASONS, draw_scenario, min_disk_axis_px
from vsplan.sweep.sweep_config import load_sweep_config
from vsplan.vision.disk_projection import disk_boundary, disk_image_semi_axes

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "sweeps" / "broad_targets_rendered.toml"


def test_semi_axes_match_the_projected_boundary():
    """First-order semi-axes against the second moments of the densely projected rim (an ellipse's semi-axes
    are ``sqrt(2 lambda)`` of its boundary's covariance); measured worst 0.03 % of the major axis here."""
    rng = np.random.default_rng(3)
    K = np.array([[400.0, 0, 160], [0, 410.0, 120], [0, 0, 1]])
    worst = 0.0
    for _ in range(20):
        cMo = make_pose(rotvec_to_matrix(rng.normal(scale=0.8, size=3)), [*rng.uniform(-0.08, 0.08, 2), 0.5])
        oP = np.array([[*rng.uniform(-0.05, 0.05, 2), 0.0]])
        if transform_points(cMo, oP)[0, 2] <= 0.1:
            continue
        ax = disk_image_semi_axes(cMo, oP, 0.012, K)[0]
        p, _ = project_points(transform_points(cMo, disk_boundary(oP[0], 0.012, 4096)), K)
        q = p - p.mean(axis=0)
        num = np.sqrt(2.0 * np.linalg.eigvalsh(q.T @ q / len(q)))[::-1]
        worst = max(worst, float(np.max(np.abs(ax - num) / num[0])))
    assert worst < 0.005


def test_edge_on_views_are_rejected():
    cfg = load_sweep_config(CONFIG)
    assert "edge_on" in REJECTION_REASONS
    without = load_sweep_config(CONFIG, {"acceptance": {"min_disk_axis_px": 0.0}})
    # the release's scenes: their initial views are edge-on, disks 0.607 / 0.307 px thick (measured; seeded draws,
    # first-order semi-axes: 5 % is far tighter than the 2 px acceptance threshold and than 1 px)
    for trial, thickness_px in ((2, 0.607), (20, 0.307)):
        old = draw_scenario(without, trial)
        assert min_disk_axis_px(without, old.model_points, inv_pose(old.gMi) @ old.gMo) == pytest.approx(
            thickness_px, rel=0.05)  # fmt: skip
        sc = draw_scenario(cfg, trial)
        assert sc.rejections["edge_on"] >= 1
        for cMo in (sc.gMo, inv_pose(sc.gMi) @ sc.gMo):
            assert min_disk_axis_px(cfg, sc.model_points, cMo) >= cfg.acceptance.min_disk_axis_px


@pytest.mark.parametrize("trial", [2, 20])
def test_an_edge_on_disk_is_not_measured_accurately(trial):
    """The rule's reason, rendered: the release's trial-2 and -20 initial views (disks 0.61 / 0.31 px thick).

    The per-mark detector (:mod:`vsplan.vision.marks`) finds the four thin lines (box-filtered 2 x 2 they keep
    some light; the old global Otsu found 1 of 4), but their centroids are not the disks' image centroids:
    the worst measured 1.46 / 0.50 px from the exact ellipse centres (valid views: <= 0.13 px), and one frame
    of the sensor model's noise moves them by 0.68 / 0.87 px, where a disk 2 px across moves by ~0.005 px."""
    pytest.importorskip("pybullet")
    from vsplan.sim.sensor import SensorModel
    from vsplan.sim.views import make_plant
    from vsplan.sweep.backends import RenderedBackend
    from vsplan.vision.disk_projection import projected_disk_centroid

    cfg = load_sweep_config(CONFIG, {"acceptance": {"min_disk_axis_px": 0.0}})
    sc = draw_scenario(cfg, trial)
    backend = RenderedBackend(cfg, sc)
    try:
        scene = backend.scene
        scene.robot.set_joint_positions(scene.q_init)
        feats = []
        for sensor in (None, SensorModel()):
            plant = make_plant(scene, sensor=sensor, sensor_rng=np.random.default_rng(0))
            plant.reset_tracking()
            obs = plant.observe()
            assert obs.lost is None
            feats.append(obs.features)
        cMo = inv_pose(plant.camera_pose()) @ scene.target.wMo
        exact = np.array(
            [projected_disk_centroid(cMo, P, scene.target.disk_radius, scene.intrinsics.K) for P in scene.oP]
        )
        err = np.linalg.norm(feats[0] - exact, axis=1)
        assert err.max() > 0.4, err
        assert np.abs(feats[1] - feats[0]).max() > 0.3
    finally:
        backend.close()
