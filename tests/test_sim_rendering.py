"""Rendering conventions: projection matrix (off-centre principal point), frames, perspective bias.

Tolerances (measured, binary TinyRenderer rasterisation, intensity-weighted centroids):

- fronto-parallel disks (no perspective bias), radius ~10 px: centroid - pinhole projection of the centre
  <= 0.15 px per mark, and |mean| <= 0.04 px over 12 marks (a half-pixel convention error would give 0.5);
- tilted disks, 2x supersampling: centroid - exact centre of the projected ellipse <= 0.1 px, while the
  ellipse centre is 0.49-1.22 px away from the projected disk centre (the perspective bias). The
  looser check against the plain centre projection is therefore |bias| + 0.1 px.
"""

from __future__ import annotations

import numpy as np
import pytest

from vsplan.camera import Intrinsics, project_points
from vsplan.errors import InvalidInputError
from vsplan.geometry import inv_pose, make_pose, transform_points
from vsplan.sim.rendering import Renderer, opengl_projection_matrix, optical_to_opengl, supersampled_intrinsics
from vsplan.sim.scene import look_at
from vsplan.sim.target import PlanarTarget
from vsplan.sim.world import SimWorld
from vsplan.vision.blobs import detect_blobs
from vsplan.vision.disk_projection import (
    perspective_bias,
    projected_disk_centroid,
    projected_disk_centroid_numeric,
)
from vsplan.vision.mark_tracking import match_to_reference

W, H = 320, 240
#: Object frame of a plate lying face up on the table (z_o points down, marks seen from above).
W_M_O = make_pose(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, 0.0])


@pytest.fixture(scope="module")
def grid_world():
    """Table + a plate with 12 disks (radius 1 cm) on a 4 x 3 grid."""
    gx, gy = np.meshgrid(np.linspace(-0.09, 0.09, 4), np.linspace(-0.06, 0.06, 3))
    # irregular sub-millimetre jitter so the 12 disks sample 12 different sub-pixel phases
    jitter = 1e-3 * np.array(
        [
            [0.13, -0.71],
            [0.52, 0.33],
            [-0.38, 0.91],
            [0.77, -0.24],
            [-0.61, 0.08],
            [0.29, -0.47],
            [-0.86, 0.64],
            [0.41, 0.19],
            [-0.17, -0.93],
            [0.95, 0.57],
            [-0.49, -0.36],
            [0.06, 0.82],
        ]
    )
    oP = np.column_stack([gx.ravel() + jitter[:, 0], gy.ravel() + jitter[:, 1], np.zeros(12)])
    with SimWorld() as world:
        world.add_table(top_z=-0.01)
        # 256-sided disks: this fixture tests the projection, so the disks' rasterization should add as little
        # phase-dependent centroid error as possible (measured 0.145 px worst case at 256 sides, 0.18 at 64).
        target = PlanarTarget(world, oP, 0.01, W_M_O, segments=256)
        yield world, target


def _measure(world, target, intr, wMc, supersample=1):
    img = Renderer(world.client, intr, supersample=supersample).render(wMc)
    blobs = detect_blobs(img)
    cMo = inv_pose(wMc) @ target.wMo
    centre_px, Z = project_points(transform_points(cMo, target.oP), intr.K)
    idx, dist = match_to_reference(blobs, centre_px, max_distance=5.0)
    assert np.all(idx >= 0), f"not every disk detected: {dist}"
    assert not any(blobs[i].touches_border for i in idx)
    return img, np.array([blobs[i].centroid for i in idx]), centre_px, cMo


@pytest.mark.parametrize(
    ("u0", "v0"),
    [(W / 2, H / 2), (0.4 * W + 0.3, 0.6 * H - 0.2), (0.6 * W - 0.45, 0.45 * H + 0.35)],
    ids=["centred", "off-centre-1", "off-centre-2"],
)
def test_fronto_parallel_centroids_match_pinhole_projection(grid_world, u0, v0):
    world, target = grid_world
    intr = Intrinsics(400.0, 410.0, u0, v0, W, H)
    wMc = make_pose(np.diag([1.0, -1.0, -1.0]), [0.004, -0.003, 0.4])
    _, meas, centre_px, _ = _measure(world, target, intr, wMc)
    err = meas - centre_px
    assert np.abs(err).max() <= 0.15, err
    assert np.all(np.abs(err.mean(axis=0)) <= 0.04), err.mean(axis=0)


def test_principal_point_shift_moves_image_by_the_same_amount(grid_world):
    """Same pose, u0/v0 moved by (+17.25, -9.5) px: every centroid moves by that much."""
    world, target = grid_world
    wMc = make_pose(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, 0.4])
    a = _measure(world, target, Intrinsics(400, 400, 160, 120, W, H), wMc)[1]
    b = _measure(world, target, Intrinsics(400, 400, 177.25, 110.5, W, H), wMc)[1]
    assert np.allclose(b - a, [17.25, -9.5], atol=0.15)


def test_perspective_bias_of_tilted_disks():
    """A tilted disk's centroid is the projected ellipse's centre, not the projection of its centre."""
    intr = Intrinsics(400.0, 400.0, 150.3, 131.7, W, H)
    oP = np.array([[-0.05, -0.05, 0.0], [0.05, -0.05, 0.0], [0.05, 0.05, 0.0], [-0.05, 0.05, 0.0]])
    radius = 0.02
    wMc = look_at([0.22, -0.1, 0.22], [0.0, 0.0, 0.0], up=(0.0, 1.0, 0.0))
    with SimWorld() as world:
        world.add_table(top_z=-0.01)
        target = PlanarTarget(world, oP, radius, W_M_O)
        _, meas, centre_px, cMo = _measure(world, target, intr, wMc, supersample=2)
    ellipse = np.array([projected_disk_centroid(cMo, c, radius, intr.K) for c in oP])
    dense = np.array([projected_disk_centroid_numeric(cMo, c, radius, intr.K, n=8192) for c in oP])
    assert np.abs(ellipse - dense).max() < 1e-4  # two independent computations of the expected centroid
    bias = perspective_bias(cMo, oP, radius, intr.K)
    assert np.allclose(bias, ellipse - centre_px)
    bias_norm = np.linalg.norm(bias, axis=1)
    assert bias_norm.min() > 0.45  # the bias is real at this pose (0.49-1.22 px) ...
    err_ellipse = np.linalg.norm(meas - ellipse, axis=1)
    err_centre = np.linalg.norm(meas - centre_px, axis=1)
    assert err_ellipse.max() <= 0.1, err_ellipse  # ... the tight model
    assert np.all(err_centre <= bias_norm + 0.1), (err_centre, bias_norm)  # ... the loose one
    assert np.all(err_centre > 0.4)  # and the plain centre projection is measurably off


def test_supersampled_intrinsics_map_block_centres():
    intr = Intrinsics(400.0, 420.0, 150.3, 131.7, W, H)
    hi = supersampled_intrinsics(intr, 3)
    # a point projecting to low-res (u, v) projects to the centre of its 3x3 block in the high-res image
    P = np.array([[0.03, -0.02, 0.5]])
    lo_px, _ = project_points(P, intr.K)
    hi_px, _ = project_points(P, hi.K)
    assert np.allclose(hi_px, 3 * lo_px + 1.0)
    assert hi.image_size == (3 * W, 3 * H)


def test_optical_to_opengl_frame():
    wMc = look_at([0.1, 0.2, 0.5], [0.0, 0.0, 0.0], up=(0.0, 1.0, 0.0))
    wMgl = optical_to_opengl(wMc)
    assert np.allclose(wMgl[:3, 3], wMc[:3, 3])
    assert np.allclose(wMgl[:3, 2], -wMc[:3, 2])  # OpenGL looks down -z
    assert np.allclose(wMgl[:3, 1], -wMc[:3, 1])  # OpenGL y up = optical -y
    assert np.allclose(wMgl[:3, 0], wMc[:3, 0])


def test_projection_matrix_reproduces_pinhole_in_ndc():
    """Independent of the renderer: P maps optical points to the pixel model of vsplan.camera."""
    intr = Intrinsics(400.0, 410.0, 130.3, 140.6, W, H)
    P = opengl_projection_matrix(intr, 0.02, 50.0)
    pts = np.array([[0.03, -0.02, 0.5], [-0.1, 0.05, 1.3]])
    expected, _ = project_points(pts, intr.K)
    gl = np.column_stack([pts[:, 0], -pts[:, 1], -pts[:, 2], np.ones(2)])
    clip = gl @ P.T
    ndc = clip[:, :3] / clip[:, 3:4]
    # TinyRenderer samples column i at window x = i and row r at window y = H - 1 - r (measured)
    u = (ndc[:, 0] + 1.0) * W / 2.0
    v = H - 1.0 - (ndc[:, 1] + 1.0) * H / 2.0
    assert np.allclose(np.column_stack([u, v]), expected)
    assert np.all(np.abs(ndc[:, 2]) < 1.0)


def test_render_is_deterministic(grid_world):
    world, target = grid_world
    intr = Intrinsics(400.0, 400.0, 160.0, 120.0, W, H)
    wMc = look_at([0.1, -0.15, 0.35], [0.0, 0.0, 0.0])
    r = Renderer(world.client, intr)
    a, b = r.render(wMc), r.render(wMc)
    assert a.dtype == np.uint8 and a.shape == (H, W, 3)
    assert a.tobytes() == b.tobytes()
    # a fresh world with the same content renders the same bytes
    with SimWorld() as other:
        other.add_table(top_z=-0.01)
        PlanarTarget(other, target.oP, target.disk_radius, target.wMo, segments=target.segments)
        c = Renderer(other.client, intr).render(wMc)
    assert a.tobytes() == c.tobytes()


def test_bad_clipping_planes_and_supersample():
    intr = Intrinsics(400.0, 400.0, 160.0, 120.0, W, H)
    with pytest.raises(InvalidInputError):
        opengl_projection_matrix(intr, 0.5, 0.1)
    with pytest.raises(InvalidInputError):
        opengl_projection_matrix(intr, 0.0, 1.0)
    with SimWorld() as world, pytest.raises(InvalidInputError):
        Renderer(world.client, intr, supersample=0)
