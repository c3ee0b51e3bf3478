"""The disk target: refused definitions, clean rendering, visible side."""

from __future__ import annotations

import numpy as np
import pytest

from vsplan.camera import Intrinsics
from vsplan.errors import InvalidInputError, InvalidTargetError
from vsplan.geometry import make_pose
from vsplan.sim.rendering import Renderer
from vsplan.sim.target import PlanarTarget, square_marks, validate_marks
from vsplan.sim.world import SimWorld
from vsplan.vision.blobs import detect_blobs

INTR = Intrinsics(400.0, 400.0, 160.0, 120.0, 320, 240)
FACE_UP = make_pose(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, 0.0])  # z_o down: seen from above
LOOK_DOWN = make_pose(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, 0.4])
LOOK_UP = make_pose(np.diag([1.0, 1.0, 1.0]), [0.0, 0.0, -0.4])


def test_invalid_targets_are_refused():
    assert issubclass(InvalidTargetError, InvalidInputError)
    with pytest.raises(InvalidTargetError, match="at least 4 marks"):
        validate_marks(square_marks(0.15)[:3], 0.01)
    collinear = np.column_stack([np.linspace(-0.1, 0.1, 5), 0.5 * np.linspace(-0.1, 0.1, 5), np.zeros(5)])
    with pytest.raises(InvalidTargetError, match="collinear"):
        validate_marks(collinear, 0.01)
    with pytest.raises(InvalidTargetError, match="overlap"):
        validate_marks(square_marks(0.03), 0.02)
    off_plane = square_marks(0.15)
    off_plane[2, 2] = 0.01
    with pytest.raises(InvalidTargetError, match="z = 0"):
        validate_marks(off_plane, 0.01)
    with pytest.raises(InvalidTargetError):
        validate_marks(square_marks(0.15), -0.01)
    with SimWorld() as world:
        with pytest.raises(InvalidTargetError):
            PlanarTarget(world, square_marks(0.15)[:3], 0.01, FACE_UP)
        with pytest.raises(InvalidTargetError):
            PlanarTarget(world, collinear, 0.01, FACE_UP)
    # (x, y) only is accepted and completed with z = 0
    assert validate_marks(square_marks(0.15)[:, :2], 0.01).shape == (4, 3)


def test_rendering_is_clean():
    """Three grey levels only (table, plate, disks): no z-fighting speckle, disks uniformly white."""
    with SimWorld() as world:
        world.add_table(top_z=-0.005)
        PlanarTarget(world, square_marks(0.15), 0.012, FACE_UP)
        img = Renderer(world.client, INTR).render(LOOK_DOWN)
    levels, counts = np.unique(img.reshape(-1, 3), axis=0, return_counts=True)
    assert len(levels) == 3, levels
    assert np.all(levels[:, 0] == levels[:, 1]) and np.all(levels[:, 1] == levels[:, 2])
    plate, table, disk = sorted(levels[:, 0])
    assert disk == 255 and plate < 40 < table < 100
    # disk pixels: 4 disks of radius 12 px
    assert counts[levels[:, 0] == 255][0] == pytest.approx(4 * np.pi * 12.0**2, rel=0.03)


@pytest.mark.parametrize("side", ["-z", "+z"])
def test_visible_side(side):
    """Marks face the chosen half-space of the object frame and are culled from the other side."""
    with SimWorld() as world:
        PlanarTarget(world, square_marks(0.15), 0.012, np.eye(4), visible_side=side)
        r = Renderer(world.client, INTR)
        from_plus = detect_blobs(r.render(LOOK_DOWN))  # camera on the +z side of the object frame
        from_minus = detect_blobs(r.render(LOOK_UP))
    seen, unseen = (from_minus, from_plus) if side == "-z" else (from_plus, from_minus)
    assert len(seen) == 4
    assert len(unseen) == 0
