"""Box-filtered rendering of the marks: the boxes, their equivalence with the full frame, the centroid error.

TinyRenderer samples one point per pixel; a real pixel integrates light over its area. The renderer's
``supersample = s`` averages ``s x s`` samples per pixel, over the whole frame or only over the boxes
around the disks (:func:`vsplan.sim.mark_regions.disk_pixel_boxes`), each rendered alone through the
off-axis projection of its crop.

Tolerances (measured on this file's scenes, 12 disks of radius 8 mm, 6.4-10.7 px in the image, 8 random
camera poses at 0.3-0.5 m and 0-55 deg from the plate normal, i.e. 96 random sub-pixel placements and
shapes; centroid error = intensity-weighted centroid minus the exact centre of the projected ellipse,
:func:`vsplan.vision.disk_projection.projected_disk_centroid`):

- one sample per pixel: RMS 0.094 px, max 0.232 px (0.081 / 0.164 over another 12 poses, seed 2);
- 2 x 2 samples on the boxes: RMS 0.028 px, max 0.055 px (0.030 / 0.065 over the other 12 poses);
  asserted RMS <= 0.04 px, max <= 0.08 px, and at least 2.5x below the point-sampled RMS (measured 3.3x;
  2.7x on the other set);
- the boxes' pixels equal those of the full supersampled frame bit for bit (0 differing pixels measured
  over both sets and on ``broad_targets_rendered`` trial 15's views), the rest those of the point-sampled frame.
"""

from __future__ import annotations

import numpy as np
import pytest

from vsplan.camera import Intrinsics
from vsplan.errors import InvalidInputError
from vsplan.geometry import inv_pose, make_pose, transform_points
from vsplan.sim.mark_regions import DEFAULT_MARGIN_PX, disk_pixel_boxes
from vsplan.sim.rendering import Renderer, crop_intrinsics
from vsplan.sim.scene import look_at
from vsplan.sim.target import PlanarTarget
from vsplan.sim.world import SimWorld
from vsplan.vision.blobs import detect_blobs
from vsplan.vision.disk_projection import disk_boundary, projected_disk_centroid
from vsplan.vision.mark_tracking import match_to_reference

W, H = 320, 240
INTR = Intrinsics(400.0, 400.0, 159.5, 119.5, W, H)
RADIUS = 0.008
#: Object frame of a plate lying face up on the table (z_o points down, marks seen from above).
W_M_O = make_pose(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, 0.0])
_GX, _GY = np.meshgrid(np.linspace(-0.075, 0.075, 4), np.linspace(-0.05, 0.05, 3))
O_P = np.column_stack([_GX.ravel(), _GY.ravel(), np.zeros(12)])


def _random_views(n: int, seed: int = 1) -> list[np.ndarray]:
    """``n`` camera poses ``wMc`` 0.3-0.5 m from the plate, 0-55 deg off its normal, every disk 12 px inside."""
    rng = np.random.default_rng(seed)
    views = []
    while len(views) < n:
        d, tilt, az = rng.uniform(0.3, 0.5), np.radians(rng.uniform(0.0, 55.0)), rng.uniform(0.0, 2 * np.pi)
        eye = d * np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)])
        aim = np.array([rng.uniform(-0.003, 0.003), rng.uniform(-0.003, 0.003), 0.0])
        wMc = look_at(eye, aim, up=(np.cos(az + 1.0), np.sin(az + 1.0), 0.0))
        c = _exact(wMc)
        if np.all(c >= 12.0) and np.all(c[:, 0] <= W - 12.0) and np.all(c[:, 1] <= H - 12.0):
            views.append(wMc)
    return views


def _exact(wMc: np.ndarray) -> np.ndarray:
    cMo = inv_pose(wMc) @ W_M_O
    return np.array([projected_disk_centroid(cMo, c, RADIUS, INTR.K) for c in O_P])


def _boxes(wMc: np.ndarray) -> list[tuple[int, int, int, int]]:
    return disk_pixel_boxes(inv_pose(wMc) @ W_M_O, O_P, RADIUS, INTR.K, (W, H))


@pytest.fixture(scope="module")
def world():
    with SimWorld() as w:
        w.add_table(top_z=-0.01)
        PlanarTarget(w, O_P, RADIUS, W_M_O)
        yield w


def _centroid_errors(img: np.ndarray, exact: np.ndarray) -> np.ndarray:
    blobs = detect_blobs(img)
    idx, dist = match_to_reference(blobs, exact, max_distance=3.0)
    assert np.all(idx >= 0), dist
    return np.linalg.norm(np.array([blobs[i].centroid for i in idx]) - exact, axis=1)


def test_supersampled_boxes_centroids_are_close_to_the_exact_ellipse_centre(world):
    point = Renderer(world.client, INTR)
    box = Renderer(world.client, INTR, supersample=2)
    e1, e2 = [], []
    for wMc in _random_views(8):
        exact = _exact(wMc)
        e1.append(_centroid_errors(point.render(wMc), exact))
        e2.append(_centroid_errors(box.render(wMc, _boxes(wMc)), exact))
    e1, e2 = np.concatenate(e1), np.concatenate(e2)
    rms1, rms2 = np.sqrt(np.mean(e1**2)), np.sqrt(np.mean(e2**2))
    assert rms2 <= 0.04 and e2.max() <= 0.08, (rms2, e2.max())
    assert rms1 >= 2.5 * rms2, (rms1, rms2)  # point sampling's error is real, and 2x2 removes most of it


def test_boxes_equal_the_full_supersampled_frame(world):
    point = Renderer(world.client, INTR)
    box = Renderer(world.client, INTR, supersample=2)
    for wMc in _random_views(2, seed=7):
        boxes = _boxes(wMc)
        assert len(boxes) == 12
        full = box.render(wMc)
        part = box.render(wMc, boxes)
        inside = np.zeros((H, W), bool)
        for x0, y0, x1, y1 in boxes:
            inside[y0:y1, x0:x1] = True
        assert np.array_equal(part[inside], full[inside])
        assert np.array_equal(part[~inside], point.render(wMc)[~inside])
        assert not np.array_equal(full[inside], point.render(wMc)[inside])  # the boxes are anti-aliased


def test_regions_ignored_without_supersampling_and_checked(world):
    point = Renderer(world.client, INTR)
    wMc = _random_views(1)[0]
    assert np.array_equal(point.render(wMc, _boxes(wMc)), point.render(wMc))
    with pytest.raises(InvalidInputError):
        Renderer(world.client, INTR, supersample=2).render(wMc, [(0, 0, W + 1, 10)])


def test_disk_pixel_boxes_hold_each_disk_with_its_margin():
    wMc = _random_views(1, seed=3)[0]
    cMo = inv_pose(wMc) @ W_M_O
    boxes = disk_pixel_boxes(cMo, O_P, RADIUS, INTR.K, (W, H))
    for (x0, y0, x1, y1), c in zip(boxes, O_P, strict=True):
        p = transform_points(cMo, disk_boundary(c, RADIUS, 4096))
        u, v = INTR.K[0, 0] * p[:, 0] / p[:, 2] + INTR.u0, INTR.K[1, 1] * p[:, 1] / p[:, 2] + INTR.v0
        assert x0 <= u.min() - DEFAULT_MARGIN_PX + 0.5 and u.max() + DEFAULT_MARGIN_PX - 0.5 <= x1 - 1
        assert y0 <= v.min() - DEFAULT_MARGIN_PX + 0.5 and v.max() + DEFAULT_MARGIN_PX - 0.5 <= y1 - 1
    # clipped to the image (a disk centred at u = -7.2 px), none for a disk out of it (u = -240 px) ...
    facing = make_pose(np.eye(3), [0.0, 0.0, 0.3])
    got = disk_pixel_boxes(facing, [[-0.125, 0.0, 0.0], [-0.3, 0.0, 0.0]], RADIUS, INTR.K, (W, H))
    assert len(got) == 1 and got[0][0] == 0 and 0 < got[0][2] < 20
    # ... or behind the camera
    behind = disk_pixel_boxes(make_pose(np.eye(3), [0.0, 0.0, -0.1]), O_P[:1], RADIUS, INTR.K, (W, H))
    assert behind == []


def test_crop_intrinsics_shift_the_principal_point():
    c = crop_intrinsics(INTR, 10, 20, 50, 45)
    assert (c.u0, c.v0, c.width, c.height) == (INTR.u0 - 10, INTR.v0 - 20, 40, 25)
    assert (c.fx, c.fy) == (INTR.fx, INTR.fy)


def test_the_sweeps_default_is_the_renderers():
    from vsplan.sim.rendering import DEFAULT_SUPERSAMPLE
    from vsplan.sweep.sweep_config import RenderedSpec

    assert RenderedSpec().supersample == DEFAULT_SUPERSAMPLE == 2


def _small_disk_errors(supersample: int) -> np.ndarray:
    """Centroid errors (F, 4, 2) px of four 6 mm disks (5.7 px radius at 0.42 m) along a 2 mm camera
    motion in 41 steps, each frame rendered with ``supersample`` on the disk boxes."""
    radius = 0.006
    oP = np.array([[-0.03, -0.03, 0.0], [0.03, -0.03, 0.0], [0.03, 0.03, 0.0], [-0.03, 0.03, 0.0]])
    out = []
    with SimWorld() as w:
        w.add_table(top_z=-0.01)
        PlanarTarget(w, oP, radius, W_M_O)
        renderer = Renderer(w.client, INTR, supersample=supersample)
        for dx in np.linspace(0.0, 0.002, 41):
            eye = np.array([0.01 + dx, 0.004 + 0.37 * dx, 0.42])  # the marks cross pixels along both axes
            wMc = look_at(eye, eye - [0.0, 0.0, 0.42], up=(0.0, 1.0, 0.0))
            cMo = inv_pose(wMc) @ W_M_O
            exact = np.array([projected_disk_centroid(cMo, c, radius, INTR.K) for c in oP])
            boxes = disk_pixel_boxes(cMo, oP, radius, INTR.K, (W, H))
            blobs = detect_blobs(renderer.render(wMc, boxes))
            idx, dist = match_to_reference(blobs, exact, max_distance=3.0)
            assert np.all(idx >= 0), dist
            out.append(np.array([blobs[i].centroid for i in idx]) - exact)
    return np.array(out)


def test_small_disks_fixed_pattern_error_falls_with_4x4_sampling():
    """Small disks (the rendered noise study's 6 mm at 0.42 m): the centroid error's spread along a slow
    motion, the part no averaging over frames removes. 2 x 2: 0.017-0.024 px (std per coordinate, measured);
    4 x 4: 0.005-0.007 px, asserted <= 0.012 px and at least 2x below 2 x 2's largest (measured 3.4x): the
    sensor's centroid noise at rest on such disks is 0.003-0.007 px."""
    e2 = _small_disk_errors(2).std(axis=0)
    e4 = _small_disk_errors(4).std(axis=0)
    assert e4.max() <= 0.012, e4
    assert e2.max() >= 2.0 * e4.max(), (e2.max(), e4.max())
