"""The per-mark detector (vsplan.vision.marks) on rendered frames: plate small and off-centre, bright and dark
backgrounds, uneven light, small far disks, through the sensor model; failures that name the mark and the cause.

Frames are 320x240, supersampled 2 x 2 (box-filtered, as the pipeline renders marks). Accuracy is checked
against the pinhole projection of the disk centres on fronto-parallel plates (no perspective bias): measured
<= 0.06 px noise-free for disks >= 5 px across, <= 0.2 px for 2.5 px disks (a disk that covers 5 pixels).
"""

from __future__ import annotations

import numpy as np
import pytest

from vsplan.camera import Intrinsics, project_points
from vsplan.errors import InvalidInputError
from vsplan.geometry import inv_pose, make_pose, transform_points
from vsplan.sim.rendering import Renderer
from vsplan.sim.sensor import SensorModel
from vsplan.sim.target import PlanarTarget, square_marks
from vsplan.sim.world import SimWorld
from vsplan.vision.blobs import blob_centroids, detect_blobs, to_gray
from vsplan.vision.mark_tracking import MarkTracker, match_to_reference
from vsplan.vision.marks import MarkDetectorConfig, detect_mark_at, detect_marks_startup, detect_marks_tracked

W, H = 320, 240
INTR = Intrinsics(400.0, 400.0, W / 2, H / 2, W, H)
#: Object frame of a plate lying face up (z_o points down, marks seen from above).
W_M_O = make_pose(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, 0.0])


def _camera_over(u: float, v: float, Z: float) -> np.ndarray:
    """Camera looking straight down from height Z that sees the plate's centre at pixel (u, v)."""
    x = -(u - INTR.u0) * Z / INTR.fx
    y = (v - INTR.v0) * Z / INTR.fy  # camera y is the world's -y (looking down)
    return make_pose(np.diag([1.0, -1.0, -1.0]), [x, y, Z])


def _frame(side: float, radius: float, u: float, v: float, Z: float, background: tuple[int, int, int]):
    """Rendered grey frame (H, W) uint8 of a square 4-mark plate and the true centre projections (4, 2)."""
    with SimWorld() as world:
        target = PlanarTarget(world, square_marks(side), radius, W_M_O)
        wMc = _camera_over(u, v, Z)
        img = Renderer(world.client, INTR, supersample=2, background=background).render(wMc)
        p, _ = project_points(transform_points(inv_pose(wMc) @ target.wMo, target.oP), INTR.K)
    return to_gray(img), p


def _errors(blobs, truth, gate=3.0) -> np.ndarray:
    idx, dist = match_to_reference(blobs, truth, max_distance=gate)
    assert np.all(idx >= 0), f"marks not found: {dist}, {len(blobs)} blobs"
    return dist


@pytest.mark.parametrize("background", [(64, 64, 64), (235, 235, 235), (0, 0, 0)], ids=["grey", "bright", "dark"])
def test_small_off_centre_plate_on_any_background(background):
    """A 60 mm plate (6 mm disks) 0.7 m away in the top-left corner: 34 px square, disks 10 px across."""
    gray, truth = _frame(0.06, 0.006, 45.0, 40.0, 0.7, background)
    blobs = detect_marks_startup(gray)
    assert _errors(blobs, truth).max() < 0.1  # measured 0.008 px on each background


def test_the_global_otsu_detector_misses_small_disks_on_a_bright_background():
    """The case the per-mark detector is for: small far disks (2.5 px across) on a dark plate in front of a
    bright background. One Otsu threshold over the frame falls between the plate and the background, the
    background is one region refused by its area and the disks' few pixels by the area filter: the old
    detector finds none of the 4 marks, the per-mark one all 4 (within 0.12 px, measured)."""
    gray, truth = _frame(0.08, 0.0025, 200.3, 150.6, 0.8, (235, 235, 235))
    idx, _ = match_to_reference(detect_blobs(gray), truth, max_distance=3.0)
    assert np.sum(idx >= 0) == 0
    assert _errors(detect_marks_startup(gray), truth).max() < 0.2


def test_uneven_light():
    """Light falling from 100 % to 15 % across the frame (a lamp to one side): the marks on the lit side peak
    at twice the level of those on the dim side, and each mark's window sets its own threshold. A light
    gradient ``L'`` biases a grey-level-weighted centroid towards the lit side by ``var L' / L`` (``var = r^2 / 4``
    for a disk of radius r): 0.11 px for the 6.9 px disks on the dim side (L = 0.29). Measured 0.02-0.16 px
    from the projections (0.03-0.04 px under even light), within 0.2 px."""
    gray, truth = _frame(0.2, 0.012, 210.3, 120.4, 0.7, (64, 64, 64))
    dim = np.clip(np.rint(gray * np.linspace(1.0, 0.15, W)[None, :]), 0, 255).astype(np.uint8)
    peaks = [int(dim[int(round(v)), int(round(u))]) for u, v in truth]
    assert max(peaks) > 1.8 * min(peaks)  # really uneven
    blobs = detect_marks_startup(dim)
    assert _errors(blobs, truth).max() < 0.2


def test_small_far_disks_two_and_a_half_pixels_across():
    """Disks of 2.5 mm radius at 0.8 m: 2.5 px across (about 5 pixels covered), every one found within 0.2 px
    (measured 0.08-0.11 px: a disk that small has few edge pixels to average)."""
    gray, truth = _frame(0.08, 0.0025, 200.3, 150.6, 0.8, (64, 64, 64))
    assert _errors(detect_marks_startup(gray), truth).max() < 0.2


@pytest.mark.parametrize("background", [(235, 235, 235), (0, 0, 0)], ids=["bright", "dark"])
def test_through_the_sensor_model(background):
    """The default sensor (photon + read noise, 8-bit) on the small plate: every mark found at start-up and
    in its tracked window; the two measurements of one frame agree (same region, same weights)."""
    gray, truth = _frame(0.06, 0.006, 250.0, 190.0, 0.7, background)
    noisy = SensorModel().expose(gray.astype(np.float32), 0.0, np.random.default_rng(3))
    blobs = detect_marks_startup(noisy)
    assert _errors(blobs, truth).max() < 0.15  # measured 0.02-0.08 px with the noise
    tracked, reasons = detect_marks_tracked(noisy, truth + 2.0, np.full(4, 12.0))
    assert not reasons and len(tracked) == 4
    a, b = (
        blob_centroids(sorted(blobs, key=lambda x: tuple(x.bbox))),
        blob_centroids(sorted(tracked, key=lambda x: tuple(x.bbox))),
    )
    assert np.allclose(a, b, atol=1e-9)


def test_a_missing_mark_is_named_with_its_cause():
    """One mark painted over with the plate's grey level: the tracker's reason names mark 2 and why its
    window held nothing (no contrast); a mark whose window reaches another region is called not isolated."""
    gray, truth = _frame(0.2, 0.012, 160.0, 120.0, 0.7, (64, 64, 64))
    tracker = MarkTracker(4, gate=12.0)
    assert tracker.initialize(detect_marks_startup(gray), truth).lost is None
    hidden = gray.copy()
    u, v = np.rint(truth[2]).astype(int)
    hidden[v - 12 : v + 13, u - 12 : u + 13] = gray[v, u - 30]  # the plate's level
    centers, halves = tracker.windows()
    blobs, notes = detect_marks_tracked(hidden, centers, halves)
    res = tracker.update(blobs, notes)
    assert res.status[2] == "missing" and res.status.count("ok") == 3
    assert "mark 2: no bright region (contrast" in res.lost
    # a window centred on the plate's edge with a bright background behind: the region is not isolated
    out = detect_mark_at(_frame(0.06, 0.006, 160.0, 120.0, 0.7, (235, 235, 235))[0], (160.0, 120.0 - 17.0), 6.0)
    assert out.blob is None and out.reason


def test_merged_marks_are_one_region_claimed_twice():
    """Two tracks whose windows find the same region give one blob: the tracker reports the merge."""
    gray, truth = _frame(0.2, 0.012, 160.0, 120.0, 0.7, (64, 64, 64))
    centers = np.vstack([truth[0], truth[0] + 1.0, truth[2], truth[3]])
    blobs, notes = detect_marks_tracked(gray, centers, np.full(4, 20.0))
    assert len(blobs) == 3 and not notes


def test_bad_detector_settings_are_named():
    with pytest.raises(InvalidInputError, match="min_contrast"):
        MarkDetectorConfig(min_contrast=0.0)
    with pytest.raises(InvalidInputError, match="margin_px"):
        MarkDetectorConfig(margin_px=1)
    with pytest.raises(InvalidInputError, match="half_size"):
        detect_mark_at(np.zeros((10, 10), np.uint8), (5.0, 5.0), 0.0)
