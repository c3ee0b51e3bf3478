"""Rendering only the windows around the marks: the boxes, the pixels, the features of a closed loop.

:mod:`vsplan.sim.roi_render` renders each window through the off-axis projection of its crop, then the
supersampled disk boxes inside it, the same crops as the full frame's. Measured (this file's scenes):

- inside the windows the pixels equal the full frame's bit for bit (0 differing pixels over 8 random views of
  12 disks at 320x240, and on the paper case's two views at 640x480); TinyRenderer shades an odd-width crop
  differently (the plate 27 instead of 30 grey levels, every odd-width crop of 60 that held it), so the windows
  are made an even number of pixels wide; even-width crops differed from the full frame in at most 2 edge
  pixels of 60, none at the disks (their boxes are the full frame's own crops);
- the paper case's closed loop at 320x240 gives the same measured features at every frame, bit for bit,
  with the windows as with the full frame;
- with one sample per pixel the window's crop rasterizes the disks' outlines differently (11 pixels, 0.013 px
  of centroid on the paper case's goal view at 640x480): the plant then renders the full frame.
"""

from __future__ import annotations

import numpy as np
import pytest

from vsplan.camera import Intrinsics
from vsplan.config import ServoConfig
from vsplan.errors import InvalidInputError
from vsplan.experiment import plan_from_views, run_experiment
from vsplan.geometry import inv_pose, make_pose
from vsplan.sim.mark_regions import disk_pixel_boxes
from vsplan.sim.rendering import Renderer
from vsplan.sim.roi_render import mark_windows, merge_boxes, render_windows, search_box
from vsplan.sim.scene import build_paper_scene, look_at
from vsplan.sim.target import PlanarTarget
from vsplan.sim.views import capture_views
from vsplan.sim.world import SimWorld

W, H = 320, 240
INTR = Intrinsics(400.0, 400.0, 159.5, 119.5, W, H)
RADIUS = 0.008
W_M_O = make_pose(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, 0.0])
_GX, _GY = np.meshgrid(np.linspace(-0.075, 0.075, 4), np.linspace(-0.05, 0.05, 3))
O_P = np.column_stack([_GX.ravel(), _GY.ravel(), np.zeros(12)])


def _covered(boxes, shape) -> np.ndarray:
    m = np.zeros(shape, dtype=bool)
    for x0, y0, x1, y1 in boxes:
        m[y0:y1, x0:x1] = True
    return m


def test_merge_boxes_gives_disjoint_even_boxes_holding_every_input():
    rng = np.random.default_rng(3)
    for _ in range(50):
        boxes = []
        for _ in range(int(rng.integers(1, 9))):
            x0, y0 = int(rng.integers(0, 300)), int(rng.integers(0, 220))
            boxes.append((x0, y0, min(x0 + int(rng.integers(1, 60)), W), min(y0 + int(rng.integers(1, 60)), H)))
        out = merge_boxes(boxes, W)
        assert np.all(_covered(out, (H, W)) >= _covered(boxes, (H, W)))
        assert sum((b[2] - b[0]) * (b[3] - b[1]) for b in out) == _covered(out, (H, W)).sum()  # disjoint
        assert all((b[2] - b[0]) % 2 == 0 and 0 <= b[0] < b[2] <= W for b in out)


def test_mark_windows_hold_the_disks_and_the_search_boxes_or_fall_back():
    disks = [(10, 10, 21, 21), (100, 100, 111, 111)]
    pred = np.array([[15.0, 15.0], [140.0, 100.0]])
    win = mark_windows(disks, pred, 24.5, (W, H))
    assert win is not None
    cov = _covered(win, (H, W))
    assert np.all(cov[_covered(disks, (H, W))])
    for p in pred:  # the detector's search box around each prediction
        assert np.all(cov[_covered([search_box(p, 24.5, (W, H))], (H, W))])
    padded = mark_windows(disks, None, None, (W, H), pad_px=3)
    assert padded is not None and np.all(_covered(padded, (H, W))[_covered([(7, 7, 24, 24)], (H, W))])
    assert mark_windows(disks, pred, 120.0, (W, H)) is None  # two 240 px boxes cover most of the frame
    assert mark_windows(disks, np.array([[np.nan, np.nan]]), 24.5, (W, H)) == merge_boxes(disks, W)
    with pytest.raises(InvalidInputError, match="max_fraction"):
        mark_windows(disks, pred, 24.5, (W, H), max_fraction=0.0)
    with pytest.raises(InvalidInputError, match="half_sizes"):
        mark_windows(disks, pred, -1.0, (W, H))


@pytest.fixture(scope="module")
def world():
    with SimWorld() as w:
        w.add_table(top_z=-0.01)
        PlanarTarget(w, O_P, RADIUS, W_M_O)
        yield w


def _views(n: int) -> list[np.ndarray]:
    rng = np.random.default_rng(5)
    out = []
    for _ in range(n):
        d, tilt, az = rng.uniform(0.3, 0.5), np.radians(rng.uniform(0.0, 50.0)), rng.uniform(0.0, 2 * np.pi)
        eye = d * np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)])
        out.append(look_at(eye, np.zeros(3), up=(np.cos(az + 1.0), np.sin(az + 1.0), 0.0)))
    return out


def test_window_pixels_are_the_full_frames_bit_for_bit(world):
    r = Renderer(world.client, INTR, supersample=2)
    rng = np.random.default_rng(7)
    for wMc in _views(8):
        regions = disk_pixel_boxes(inv_pose(wMc) @ W_M_O, O_P, RADIUS, INTR.K, (W, H))
        pred = np.array([[(b[0] + b[2]) / 2, (b[1] + b[3]) / 2] for b in regions]) + rng.normal(0, 3, (len(regions), 2))
        windows = mark_windows(regions, pred, 10.0, (W, H), max_fraction=1.0)
        assert windows is not None
        full, roi = r.render(wMc, regions), render_windows(r, wMc, windows, regions)
        inside = _covered(windows, (H, W))
        assert np.array_equal(roi[inside], full[inside])  # measured: 0 differing pixels
        assert np.all(roi[~inside] == r.background)


def test_the_plant_renders_windows_only_where_the_disks_are_the_full_frames_crops():
    with build_paper_scene(320, 240, robot="gantry") as scene:
        for supersample, marks_only, expected in ((2, True, True), (1, True, False), (2, False, False)):
            plant = scene.make_plant(keep_images=False, supersample=supersample, supersample_marks_only=marks_only)
            plant.move_camera_to(scene.wMc_goal, q0=scene.q_goal)
            wMc = plant.camera_pose()
            assert plant.detection_windows(wMc) is None  # start-up: the full frame
            assert plant.observe().lost is None
            assert (plant.detection_windows(wMc) is not None) == expected, (supersample, marks_only)
            plant.keep_images = True  # an image kept (logged): the full frame
            assert plant.detection_windows(wMc) is None


def test_render_windows_refuses_a_window_outside_the_image(world):
    r = Renderer(world.client, INTR)
    with pytest.raises(InvalidInputError, match="not inside"):
        render_windows(r, look_at([0, 0, 0.4], np.zeros(3)), [(300, 0, 330, 10)])
    with pytest.raises(InvalidInputError, match="background"):
        render_windows(Renderer(world.client, INTR, background=None), look_at([0, 0, 0.4], np.zeros(3)), [])


def test_the_paper_case_measures_the_same_features_with_windows_as_with_the_full_frame():
    """The paper's displacement at 320x240, tracked along the known-target plan for 4 s (100 frames, about half
    the run): the measured features of every frame are equal, bit for bit, whether the plant renders the windows or the full frame (and the windows
    were used: the tracked frames are rendered through them)."""
    with build_paper_scene(320, 240, robot="gantry") as scene:
        views = capture_views(scene, keep_images=False)
        K = scene.intrinsics.K
        plan = plan_from_views(scene, views, "planned_known", K, 0.4)
        runs, windowed = {}, []
        servo = ServoConfig(max_time_s=4.0)

        def count_windows(plant):
            find = plant.detection_windows
            plant.detection_windows = lambda wMc: windowed.append(find(wMc)) or windowed[-1]
            return plant

        for roi in (False, True):
            runs[roi] = run_experiment(scene, "planned_known", plan, K, 0.4, scene.eMc, servo, views=views, roi=roi,
                                       wrap_plant=count_windows)  # fmt: skip
        full, win = runs[False].record["s"], runs[True].record["s"]
        assert runs[False].outcome == runs[True].outcome and full.shape == win.shape and len(full) > 50
        n = len(full)
        assert all(w is None for w in windowed[:n]) and sum(w is not None for w in windowed[n:]) >= n - 1
        assert np.array_equal(full, win, equal_nan=True)
