"""Scene occluders: dark convex bodies (boxes, plates) between the camera and the target, rendered by PyBullet.

An occluder is a box of size ``(sx, sy, sz)`` (m) centred at a pose given in the **target frame** ``o``
(:mod:`vsplan.sim.target`: ``z_o`` points away from the viewer, so an occluder in front of the target has
``z < 0``); a plate is a box with ``sz = 0`` (rendered :data:`PLATE_THICKNESS` thick). Its bodies are visual
only (no collision), in the target plate's dark colour, so a mark behind it is not detected and the occluder
itself is no blob. Its vertices (:func:`occluder_vertices`) are what the planners' occlusion potential
(:mod:`vsplan.planning.occlusion`) keeps the marks' images away from.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pybullet
from numpy.typing import ArrayLike

from vsplan._types import Array
from vsplan.errors import InvalidInputError
from vsplan.geometry import check_rigid
from vsplan.planning.occlusion import box_vertices, occluder_pose
from vsplan.sim.pbutil import pose_to_pos_quat
from vsplan.sim.world import SimWorld

#: Rendered thickness of a plate (m); the planner uses its 4 corners (zero thickness).
PLATE_THICKNESS = 0.001
#: Colour of the occluders: the target plate's (vsplan.sim.target.PlanarTarget.plate_rgba).
OCCLUDER_RGBA = (0.1, 0.1, 0.1, 1.0)


@dataclass(frozen=True)
class OccluderSpec:
    """One occluder: ``size`` (3,) m (``sz = 0``: a plate) at pose ``oMb`` (4, 4) in the target frame."""

    size: tuple[float, float, float]
    oMb: Array

    def __post_init__(self) -> None:
        box_vertices(self.size, np.eye(4))  # validates the size
        check_rigid(self.oMb, "occluder pose")

    @classmethod
    def from_position_rpy(cls, size: ArrayLike, position: ArrayLike, rpy_deg: ArrayLike = (0.0, 0.0, 0.0)):
        """From a position (3,) m and roll-pitch-yaw (3,) deg (``R = Rz(yaw) Ry(pitch) Rx(roll)``)."""
        size_t = tuple(float(s) for s in np.asarray(size, dtype=float).reshape(3))
        return cls(size_t, occluder_pose(position, rpy_deg))  # type: ignore[arg-type]


def occluder_vertices(spec: OccluderSpec) -> Array:
    """Vertices in the target frame (m): (8, 3) for a box, (4, 3) for a plate."""
    return box_vertices(spec.size, spec.oMb)


class SceneOccluders:
    """The occluders' PyBullet bodies, placed relative to the target at ``wMo``.

    Parameters
    ----------
    world : SimWorld
        The one PyBullet client, passed explicitly.
    specs : list of OccluderSpec
    wMo : array_like, shape (4, 4)
        Target pose in the world (m).
    """

    def __init__(self, world: SimWorld, specs: list[OccluderSpec], wMo: ArrayLike) -> None:
        self.world = world
        self.specs = list(specs)
        self.wMo = check_rigid(wMo, "wMo")
        self.body_ids: list[int] = []
        c = world.client
        for i, spec in enumerate(self.specs):
            if not isinstance(spec, OccluderSpec):
                raise InvalidInputError(f"occluder {i}: expected an OccluderSpec, got {type(spec).__name__}")
            half = [0.5 * s for s in spec.size]
            if half[2] == 0.0:
                half[2] = 0.5 * PLATE_THICKNESS
            vis = c.createVisualShape(pybullet.GEOM_BOX, halfExtents=half, rgbaColor=list(OCCLUDER_RGBA))
            pos, quat = pose_to_pos_quat(self.wMo @ spec.oMb)
            self.body_ids.append(
                int(c.createMultiBody(baseMass=0.0, baseVisualShapeIndex=vis, basePosition=pos, baseOrientation=quat))
            )

    def vertices_world(self) -> list[Array]:
        """Each occluder's vertices in the world frame (m)."""
        R, t = self.wMo[:3, :3], self.wMo[:3, 3]
        return [occluder_vertices(s) @ R.T + t for s in self.specs]

    def remove(self) -> None:
        """Remove the bodies from the world."""
        for b in self.body_ids:
            self.world.client.removeBody(b)
        self.body_ids.clear()
