"""The tracker's merge rule on rendered, box-filtered (2 x 2) disks seen nearly edge-on.

The rule protects against a mark's blob fusing with another bright region (its centroid is then pulled
away): the blob's size jumps by that region's area. The size compared is the blob's sub-pixel coverage,
not its thresholded pixel count, which on a thin disk jumps by a row of pixels when an edge crosses the
threshold (``broad_targets_rendered`` trial 19 at supersample 2: 12 -> 20 px between two frames, declared
merged, while the coverage stayed 21.3-23.1 px).

Measured on this file's sequence (4 disks of radius 12 mm, 0.5 m, 84 -> 81 deg from the plate normal, i.e.
minor axes 2.0 -> 3.0 px, the sweeps' acceptance keeps >= 2 px): frame-to-frame coverage ratio 0.83-1.16,
thresholded-count ratio 0.83-1.40. Asserted: no mark lost, coverage ratio <= 1.3 (the rule fires at 1.6).
A copy of mark 2's blob pasted against it at frame 10 (bounding boxes overlapping by one column) grows its
coverage 1.80x (1.46-2.05x for the four marks at frames 10 and 20, where the copy and the disk overlap
more or less): declared merged.
"""

from __future__ import annotations

import numpy as np
import pytest

from vsplan.camera import Intrinsics, project_points
from vsplan.geometry import inv_pose, make_pose, transform_points
from vsplan.sim.mark_regions import disk_pixel_boxes
from vsplan.sim.rendering import Renderer
from vsplan.sim.scene import look_at
from vsplan.sim.target import PlanarTarget, square_marks
from vsplan.sim.world import SimWorld
from vsplan.vision.blobs import detect_blobs
from vsplan.vision.mark_tracking import MarkTracker

W, H = 160, 120
INTR = Intrinsics(400.0, 400.0, 79.5, 59.5, W, H)
W_M_O = make_pose(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, 0.0])
O_P = square_marks(0.08)
RADIUS = 0.012


def _pose(k: int, n: int) -> np.ndarray:
    """Frame ``k`` of ``n``: 0.5 m from the plate, 84 -> 81 deg from its normal, slowly orbiting."""
    t = np.radians(84.0 - 3.0 * k / (n - 1))
    az = 0.3 + 0.002 * k
    return look_at(0.5 * np.array([np.sin(t) * np.cos(az), np.sin(t) * np.sin(az), np.cos(t)]), [0.0, 0.0, 0.0],
                   up=(0.0, 0.0, 1.0))  # fmt: skip


@pytest.fixture(scope="module")
def frames():
    """The 30 rendered frames (2 x 2 box filter on the disks) and the marks' projections in the first."""
    with SimWorld() as world:
        world.add_table(top_z=-0.01)
        PlanarTarget(world, O_P, RADIUS, W_M_O)
        r = Renderer(world.client, INTR, supersample=2)
        imgs = []
        for k in range(30):
            cMo = inv_pose(_pose(k, 30)) @ W_M_O
            imgs.append(r.render(_pose(k, 30), disk_pixel_boxes(cMo, O_P, RADIUS, INTR.K, (W, H))))
    ref, _ = project_points(transform_points(inv_pose(_pose(0, 30)) @ W_M_O, O_P), INTR.K)
    return imgs, ref


def test_thin_disks_turning_towards_the_camera_are_not_declared_merged(frames):
    imgs, ref = frames
    tr = MarkTracker(4)
    res = tr.initialize(detect_blobs(imgs[0]), ref)
    assert res.lost is None
    sizes = [tr._area.copy()]
    for img in imgs[1:]:
        res = tr.update(detect_blobs(img))
        assert res.lost is None, res.lost
        sizes.append(tr._area.copy())
    ratio = np.array(sizes[1:]) / np.array(sizes[:-1])
    assert ratio.max() <= 1.3, ratio.max()


def test_a_mark_fused_with_another_bright_blob_is_declared_merged(frames):
    imgs, ref = frames
    tr = MarkTracker(4)
    tr.initialize(detect_blobs(imgs[0]), ref)
    for img in imgs[1:10]:
        assert tr.update(detect_blobs(img)).lost is None
    img = imgs[10].copy()
    blob = min(detect_blobs(img), key=lambda b: np.linalg.norm(b.centroid - tr.positions[2]))
    x, y, w, h = blob.bbox
    # a bright region of the mark's shape touching it on the right (e.g. a reflection): one blob
    img[y : y + h, x + w - 1 : x + 2 * w - 1] = np.maximum(
        img[y : y + h, x + w - 1 : x + 2 * w - 1], img[y : y + h, x : x + w]
    )
    res = tr.update(detect_blobs(img))
    assert res.status[2] == "merged" and "mark 2 merged with another blob" in res.lost
    assert res.status[:2] == ["ok", "ok"] and res.status[3] == "ok"
