"""Scene occluders (vsplan.sim.occluder) really hide the marks in the rendered images."""

from __future__ import annotations

import numpy as np
import pytest

from vsplan.camera import Intrinsics, project_points
from vsplan.errors import InvalidInputError
from vsplan.geometry import inv_pose, make_pose, transform_points
from vsplan.sim.occluder import OccluderSpec, SceneOccluders, occluder_vertices
from vsplan.sim.rendering import Renderer
from vsplan.sim.target import PlanarTarget, square_marks
from vsplan.sim.world import SimWorld
from vsplan.vision.blobs import blob_centroids, detect_blobs

INTR = Intrinsics(400.0, 400.0, 160.0, 120.0, 320, 240)
FACE_UP = make_pose(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, 0.0])  # z_o down: seen from above
LOOK_DOWN = make_pose(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, 0.4])


def _detect(specs):
    with SimWorld() as world:
        target = PlanarTarget(world, square_marks(0.15), 0.012, FACE_UP)
        occ = SceneOccluders(world, specs, FACE_UP)
        img = Renderer(world.client, INTR).render(LOOK_DOWN)
        return target.world_points(), occ.vertices_world(), blob_centroids(detect_blobs(img))


@pytest.mark.parametrize("size", [(0.04, 0.04, 0.0), (0.04, 0.04, 0.03)], ids=["plate", "box"])
def test_a_mark_behind_an_occluder_is_not_detected(size):
    """A plate / box 15 cm in front of mark 0 (on its line of sight): 3 blobs, none near mark 0's image."""
    oP = square_marks(0.15)
    pos = oP[0] * (1 - 0.15 / 0.4) + np.array([0.0, 0.0, -0.15])  # on the ray camera -> mark 0
    wP, wX, found = _detect([OccluderSpec.from_position_rpy(size, pos)])
    s = project_points(transform_points(inv_pose(LOOK_DOWN), wP), INTR.K)[0]
    assert len(found) == 3
    d0 = np.min(np.linalg.norm(found - s[0], axis=1))
    assert d0 > 50  # the nearest blob is another mark (~150 px away at this scale)
    # the others are still measured where they project: measured 0.027 px each (as without the occluder: the
    # box-filtered disks' centroid error); 0.1 px is 3.7x that
    for j in (1, 2, 3):
        assert np.min(np.linalg.norm(found - s[j], axis=1)) < 0.1
    assert len(wX) == 1 and wX[0].shape == ((4, 3) if size[2] == 0 else (8, 3))


def test_occluder_off_the_lines_of_sight_hides_nothing():
    wP, _, found = _detect([OccluderSpec.from_position_rpy((0.03, 0.03, 0.0), (0.0, 0.0, -0.15))])
    assert len(found) == 4


def test_bad_occluders_are_refused():
    with pytest.raises(InvalidInputError, match="occluder size"):
        OccluderSpec.from_position_rpy((0.03, 0.0, 0.0), (0.0, 0.0, -0.1))
    with pytest.raises(InvalidInputError, match="occluder size"):
        OccluderSpec.from_position_rpy((0.03, -0.02, 0.01), (0.0, 0.0, -0.1))
    assert occluder_vertices(OccluderSpec.from_position_rpy((0.02, 0.04, 0.0), (0.0, 0.0, -0.1))).shape == (4, 3)
