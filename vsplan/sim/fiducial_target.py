"""A fiducial target: a white plate printed with one square marker (:mod:`vsplan.vision.fiducials`).

The plate is a flat quad (a visual mesh with texture coordinates) textured with the marker image of
:func:`~vsplan.vision.fiducials.marker_image` (the true bits of any ``cv2.aruco`` dictionary, quiet zone
included) through ``loadTexture`` / ``changeVisualShape``. Its model points ``oP`` are the four corners of the
marker's black border (:func:`~vsplan.vision.fiducials.marker_corners`), in the plane ``z_o = 0``, the
object-frame conventions of :mod:`vsplan.sim.target` (seen from ``z_o < 0`` by default).

TinyRenderer samples a texture at the nearest texel, ``floor(u W)``: the module edges lie on texel
boundaries (``px_per_module`` texels per module), so the corners are where the model puts them at any
texture size.
"""

from __future__ import annotations

import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import cv2
import numpy as np
import pybullet
from numpy.typing import ArrayLike

from vsplan._types import Array
from vsplan.errors import InvalidTargetError
from vsplan.geometry import check_rigid, transform_points
from vsplan.sim.pbutil import pose_to_pos_quat
from vsplan.sim.world import SimWorld
from vsplan.vision.fiducials import MarkerSpec, marker_corners, marker_image

#: Pixels pulled in around the plate's image when its box is supersampled (rounding and the quad's outline).
BOX_MARGIN_PX = 2

#: Samples per pixel side the marker's box is rendered with at least (:class:`~vsplan.sim.bullet_plant.BulletPlant`):
#: a straight edge box-filtered from 2 x 2 samples has coverages in steps of 1/2 along it, and its fitted
#: corners moved with the sub-pixel position (0.093 px standard deviation along a slow camera motion, 113 px
#: marker at 320x240; 0.013 px at 4 x 4, measured; :func:`~vsplan.vision.fiducials.refine_corners_on_edges`).
MIN_SUPERSAMPLE = 4


@dataclass
class FiducialTarget:
    """A plate carrying one fiducial marker, placed in a :class:`SimWorld` (visual shape, no collision).

    Parameters
    ----------
    world : SimWorld
    side : float
        Side of the marker, black border to black border (m).
    wMo : array_like, shape (4, 4)
        Pose of the object frame in the world (m).
    spec : MarkerSpec
        Dictionary, id and quiet zone.
    visible_side : {"-z", "+z"}
        Half-space of the object frame the printed face looks at.
    px_per_module : int
        Texels per module of the texture.

    Attributes
    ----------
    oP : ndarray, shape (4, 3)
        The marker's corners in the object frame (m): the target's features.
    plate_size : tuple of float
        Plate (width, height) (m): the marker plus its quiet zone on each side.
    plate_gap, plate_thickness : float
        0: the printed plate is a flat quad in the plane of its corners (the attributes of
        :class:`~vsplan.sim.target.PlanarTarget`'s plate behind its disks).
    body_ids : list of int
        PyBullet bodies (the plate).
    """

    world: SimWorld
    side: float
    wMo: Array
    spec: MarkerSpec = field(default_factory=MarkerSpec)
    visible_side: Literal["-z", "+z"] = "-z"
    px_per_module: int = 32
    plate_gap: float = field(default=0.0, init=False)
    plate_thickness: float = field(default=0.0, init=False)
    oP: Array = field(init=False)
    plate_size: tuple[float, float] = field(init=False)
    body_ids: list[int] = field(default_factory=list, init=False)

    def __post_init__(self) -> None:
        if not (np.isfinite(self.side) and self.side > 0):
            raise InvalidTargetError(f"marker side must be > 0 m, got {self.side}")
        if self.visible_side not in ("-z", "+z"):
            raise InvalidTargetError(f"visible_side must be '-z' or '+z', got {self.visible_side!r}")
        self.side = float(self.side)
        self.wMo = check_rigid(self.wMo, "wMo").copy()
        self.oP = marker_corners(self.side)
        image = marker_image(self.spec, self.px_per_module)
        # the plate's half side from the texture's own pixels (the quiet zone is rounded to whole texels)
        half = 0.5 * self.side * image.shape[0] / (self.spec.modules * self.px_per_module)
        self.plate_size = (2.0 * half, 2.0 * half)
        c = self.world.client
        sign = -1.0 if self.visible_side == "-z" else 1.0
        verts, uvs, idx = _grid_mesh(image.shape[0], self.spec.modules, self.px_per_module, 2.0 * half, sign)
        vis = c.createVisualShape(pybullet.GEOM_MESH, vertices=verts, indices=idx, uvs=uvs,
                                  normals=[[0.0, 0.0, sign]] * len(verts), rgbaColor=[1.0, 1.0, 1.0, 1.0])  # fmt: skip
        pos, quat = pose_to_pos_quat(self.wMo)
        body = int(c.createMultiBody(baseMass=0.0, baseVisualShapeIndex=vis, basePosition=pos, baseOrientation=quat))
        self.body_ids.append(body)
        with tempfile.TemporaryDirectory() as tmp:  # loadTexture reads a file; the texture is kept in memory
            path = Path(tmp) / "marker.png"
            cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_GRAY2BGR))
            tex = c.loadTexture(str(path))
        c.changeVisualShape(body, -1, textureUniqueId=tex)

    @property
    def n_marks(self) -> int:
        """Number of features: the marker's 4 corners."""
        return 4

    #: What :attr:`clearance_m` is, in messages.
    clearance_name = "quiet zone"

    @property
    def min_supersample(self) -> int:
        """The smallest anti-aliasing factor its features are measured with: :data:`MIN_SUPERSAMPLE`."""
        return MIN_SUPERSAMPLE

    @property
    def clearance_m(self) -> float:
        """Room each feature needs around it (m): the quiet zone, which the detector reads around the border."""
        return self.spec.quiet_zone_m(self.side)

    @property
    def normal_o(self) -> Array:
        """Unit normal of the printed face in the object frame, shape (3,)."""
        return np.array([0.0, 0.0, -1.0 if self.visible_side == "-z" else 1.0])

    def world_points(self) -> Array:
        """The corners in the world frame, ``wP = wMo oP``, shape (4, 3) (m)."""
        return transform_points(self.wMo, self.oP)

    def pixel_boxes(self, cMo: ArrayLike, K: ArrayLike, image_size: tuple[int, int]) -> list[tuple[int, int, int, int]]:
        """The plate's pixel box (half-open, clipped) at ``cMo`` (:class:`~vsplan.sim.rendering.Renderer`'s
        supersampled regions): the bounding box of its four projected corners plus :data:`BOX_MARGIN_PX`; none
        when a corner is behind the camera or the box misses the image."""
        w, h = (0.5 * s for s in self.plate_size)
        plate = np.array([[-w, -h, 0.0], [w, -h, 0.0], [w, h, 0.0], [-w, h, 0.0]])
        cP = transform_points(np.asarray(cMo, dtype=float), plate)
        if np.any(cP[:, 2] <= 0):
            return []
        p = (cP @ np.asarray(K, dtype=float).T)[:, :2] / cP[:, 2:3]
        W, H = int(image_size[0]), int(image_size[1])
        x0 = max(int(np.floor(p[:, 0].min())) - BOX_MARGIN_PX, 0)
        y0 = max(int(np.floor(p[:, 1].min())) - BOX_MARGIN_PX, 0)
        x1 = min(int(np.ceil(p[:, 0].max())) + BOX_MARGIN_PX + 1, W)
        y1 = min(int(np.ceil(p[:, 1].max())) + BOX_MARGIN_PX + 1, H)
        return [(x0, y0, x1, y1)] if x0 < x1 and y0 < y1 else []

    def set_pose(self, wMo: ArrayLike) -> None:
        """Move the target to ``wMo`` (4, 4)."""
        self.wMo = check_rigid(wMo, "wMo").copy()
        pos, quat = pose_to_pos_quat(self.wMo)
        for b in self.body_ids:
            self.world.client.resetBasePositionAndOrientation(b, pos, quat)

    def remove(self) -> None:
        """Remove the target's bodies from the world."""
        for b in self.body_ids:
            self.world.client.removeBody(b)
        self.body_ids.clear()


def _grid_mesh(
    texels: int, modules: int, px_per_module: int, size: float, sign: float
) -> tuple[list[list[float]], list[list[float]], list[int]]:
    """The plate as a grid of quads whose vertices lie on every module boundary (and the plate's edges).

    TinyRenderer's texture coordinates inside a triangle are not exact under perspective (a corner of the
    black border inside one large quad was rendered up to 3 px off at oblique views, measured): with a
    vertex on each corner of each module, the marker's corners are vertices, projected exactly.

    Returns vertices (m, centred, ``z = 0``), texture coordinates (column along ``+x_o``, row along ``+y_o``;
    TinyRenderer reads texel row ``r`` at ``v = 1 - r / texels``) and triangle indices facing ``sign * z``.
    """
    q = 0.5 * (texels - modules * px_per_module)
    lines = np.array([0.0] + [q + k * px_per_module for k in range(modules + 1)] + [float(texels)]) / texels
    n = len(lines)
    verts = [[(x - 0.5) * size, (y - 0.5) * size, 0.0] for y in lines for x in lines]
    uvs = [[x, 1.0 - y] for y in lines for x in lines]
    idx: list[int] = []
    for r in range(n - 1):
        for k in range(n - 1):
            a, b, c, d = r * n + k, r * n + k + 1, (r + 1) * n + k + 1, (r + 1) * n + k
            idx.extend([a, b, c, a, c, d] if sign > 0 else [a, c, b, a, d, c])
    return verts, uvs, idx


__all__ = ["FiducialTarget"]
