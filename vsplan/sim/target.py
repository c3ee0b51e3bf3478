"""The visual target: a dark planar plate carrying N >= 4 white disks (visual shapes only).

Object frame convention: the disks' front faces lie in the plane ``z_o = 0`` (the model points ``oP``
are their centres, ``z = 0``); the plate lies just *behind* them. By default the target is seen from
the ``z_o < 0`` half-space (``visible_side="-z"``): the object z axis points away from the viewer, as
in ``gMo = [I | (0, 0, 0.4)]`` for a camera facing it (docs/paper_case.md). A plate lying face-up on a
table then has ``z_o`` pointing down.

TinyRenderer culls back faces and shades with vertex normals, so each disk is a flat triangle fan
wound towards the visible side with normals pointing there (PyBullet's own cylinder renders with
smooth-shading artefacts and a larger outline, measured), and the plate's front face sits
``plate_gap`` behind the disks to avoid z-fighting.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import pybullet
from numpy.typing import ArrayLike

from vsplan._types import Array
from vsplan.cases import square_target
from vsplan.errors import InvalidTargetError
from vsplan.geometry import check_rigid, transform_points
from vsplan.sim.mark_regions import disk_pixel_boxes
from vsplan.sim.pbutil import pose_to_pos_quat
from vsplan.sim.world import SimWorld


def validate_marks(oP: ArrayLike, disk_radius: float) -> Array:
    """Check the mark centres of a planar target and return them as an (N, 3) float array.

    Parameters
    ----------
    oP : array_like, shape (N, 3) or (N, 2)
        Disk centres in the object frame (m); ``z`` must be 0 (added if only x, y are given).
    disk_radius : float
        Disk radius (m), > 0.

    Raises
    ------
    InvalidTargetError
        If N < 4, a centre is not finite or has ``z != 0``, the marks are collinear (the homography
        and the pose would be undetermined), or two disks overlap.
    """
    P = np.asarray(oP, dtype=float)
    if P.ndim != 2 or P.shape[1] not in (2, 3):
        raise InvalidTargetError(f"marks must be an (N, 3) array of disk centres, got shape {P.shape}")
    if P.shape[1] == 2:
        P = np.column_stack([P, np.zeros(len(P))])
    n = len(P)
    if n < 4:
        raise InvalidTargetError(f"a planar target needs at least 4 marks, got {n}")
    if not np.all(np.isfinite(P)):
        raise InvalidTargetError("mark centres contain NaN or inf")
    if np.any(np.abs(P[:, 2]) > 1e-12):
        raise InvalidTargetError(f"mark centres must lie in the plane z = 0 of the object frame, got z = {P[:, 2]}")
    if not (np.isfinite(disk_radius) and disk_radius > 0):
        raise InvalidTargetError(f"disk_radius must be > 0 m, got {disk_radius}")
    centred = P[:, :2] - P[:, :2].mean(axis=0)
    s = np.linalg.svd(centred, compute_uv=False)
    if s[1] <= 1e-6 * max(s[0], 1e-12) or s[1] < 1e-9:
        raise InvalidTargetError(f"the {n} marks are collinear (singular values {s.tolist()})")
    d = np.linalg.norm(P[:, None, :2] - P[None, :, :2], axis=2)
    np.fill_diagonal(d, np.inf)
    if d.min() <= 2.0 * disk_radius:
        i, j = np.unravel_index(np.argmin(d), d.shape)
        raise InvalidTargetError(
            f"disks {i} and {j} overlap: centres {d.min():.4g} m apart, radius {disk_radius:.4g} m"
        )
    return P


def square_marks(side: float) -> Array:
    """Four disk centres at the corners of a square of ``side`` metres, shape (4, 3).

    Order: ``(-s/2, -s/2), (s/2, -s/2), (s/2, s/2), (-s/2, s/2)``, ``z = 0``
    (:func:`vsplan.cases.square_target`).
    """
    return square_target(float(side))


def disk_mesh(
    centres: Array, radius: float, segments: int, sign: float
) -> tuple[list[list[float]], list[int], list[list[float]]]:
    """Triangle fans of flat disks in the plane z = 0, facing ``sign * z`` (CCW seen from there).

    Returns vertices (m), triangle indices and per-vertex normals, in PyBullet's list format.
    """
    ang = 2.0 * np.pi * np.arange(segments) / segments
    ring = np.column_stack([np.cos(ang), np.sin(ang), np.zeros(segments)]) * radius
    verts: list[list[float]] = []
    idx: list[int] = []
    for c in centres:
        base = len(verts)
        verts.append([float(c[0]), float(c[1]), 0.0])
        verts.extend((ring + c).tolist())
        for k in range(segments):
            a, b = base + 1 + k, base + 1 + (k + 1) % segments
            idx.extend([base, a, b] if sign > 0 else [base, b, a])
    normals = [[0.0, 0.0, float(sign)]] * len(verts)
    return verts, idx, normals


@dataclass
class PlanarTarget:
    """A plate with white disks placed in a :class:`SimWorld` (visual shapes, no collision).

    Parameters
    ----------
    world : SimWorld
    oP : array_like, shape (N, 3)
        Disk centres in the object frame (m), ``z = 0``, N >= 4, not collinear.
    disk_radius : float
        m.
    wMo : array_like, shape (4, 4)
        Pose of the object frame in the world (m).
    plate_size : tuple of float, optional
        Plate (width, height) along the object x, y axes (m); default: the marks' bounding box plus
        two disk radii on each side (TinyRenderer's cost grows with the area drawn: the plate is most of it).
    visible_side : {"-z", "+z"}
        Half-space of the object frame the marks face (see the module docstring).
    plate_rgba, disk_rgba : tuple of float
        Colours (dark plate, white disks by default).
    plate_gap, plate_thickness : float
        Distance from the disk plane to the plate's front face, and plate thickness (m).
    segments : int
        Polygon sides per disk (the inscribed polygon's area is ``1 - (2 pi / segments)^2 / 6`` of the
        disk's: 0.16 % for 64, the default; its centroid is the disk's by symmetry). 64 instead of 256 sides
        saves ~6 ms per 640x480 frame.

    Attributes
    ----------
    oP : ndarray, shape (N, 3)
    wMo : ndarray, shape (4, 4)
    body_ids : list of int
        PyBullet bodies (plate, disks).
    """

    world: SimWorld
    oP: Array
    disk_radius: float
    wMo: Array
    plate_size: tuple[float, float] | None = None
    visible_side: Literal["-z", "+z"] = "-z"
    plate_rgba: tuple[float, float, float, float] = (0.1, 0.1, 0.1, 1.0)
    disk_rgba: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    plate_gap: float = 0.001
    plate_thickness: float = 0.003
    segments: int = 64
    body_ids: list[int] = field(default_factory=list, init=False)

    def __post_init__(self) -> None:
        self.oP = validate_marks(self.oP, self.disk_radius)
        self.disk_radius = float(self.disk_radius)
        self.wMo = check_rigid(self.wMo, "wMo").copy()
        if self.visible_side not in ("-z", "+z"):
            raise InvalidTargetError(f"visible_side must be '-z' or '+z', got {self.visible_side!r}")
        if self.segments < 16:
            raise InvalidTargetError(f"segments must be >= 16, got {self.segments}")
        if self.plate_size is None:
            lo = self.oP[:, :2].min(axis=0) - 2.0 * self.disk_radius
            hi = self.oP[:, :2].max(axis=0) + 2.0 * self.disk_radius
            self.plate_size = (float(hi[0] - lo[0]), float(hi[1] - lo[1]))
            plate_centre = 0.5 * (lo + hi)
        else:
            plate_centre = self.oP[:, :2].mean(axis=0)
        w, h = self.plate_size
        if not (w > 0 and h > 0):
            raise InvalidTargetError(f"plate_size must be positive, got {self.plate_size}")
        sign = -1.0 if self.visible_side == "-z" else 1.0
        c = self.world.client
        pos, quat = pose_to_pos_quat(self.wMo)
        # Plate: a box whose front face is plate_gap behind the disk plane (behind = -sign * z).
        zc = -sign * (self.plate_gap + 0.5 * self.plate_thickness)
        plate_vis = c.createVisualShape(
            pybullet.GEOM_BOX,
            halfExtents=[0.5 * w, 0.5 * h, 0.5 * self.plate_thickness],
            rgbaColor=list(self.plate_rgba),
            visualFramePosition=[float(plate_centre[0]), float(plate_centre[1]), zc],
        )
        verts, idx, normals = disk_mesh(self.oP, self.disk_radius, self.segments, sign)
        disk_vis = c.createVisualShape(
            pybullet.GEOM_MESH, vertices=verts, indices=idx, normals=normals, rgbaColor=list(self.disk_rgba)
        )
        for vis in (plate_vis, disk_vis):
            self.body_ids.append(
                int(c.createMultiBody(baseMass=0.0, baseVisualShapeIndex=vis, basePosition=pos, baseOrientation=quat))
            )

    @property
    def n_marks(self) -> int:
        """Number of disks N."""
        return len(self.oP)

    #: What :attr:`clearance_m` is, in messages.
    clearance_name = "disk radius"

    @property
    def min_supersample(self) -> int:
        """The smallest anti-aliasing factor its features are measured with: 1 (the plant's setting decides)."""
        return 1

    @property
    def clearance_m(self) -> float:
        """Room each feature needs around its centre (m): the disk's radius."""
        return self.disk_radius

    def pixel_boxes(self, cMo: ArrayLike, K: ArrayLike, image_size: tuple[int, int]) -> list[tuple[int, int, int, int]]:
        """The disks' pixel boxes at ``cMo`` (:func:`vsplan.sim.mark_regions.disk_pixel_boxes`), supersampled by
        :class:`~vsplan.sim.rendering.Renderer`."""
        return disk_pixel_boxes(cMo, self.oP, self.disk_radius, K, image_size)

    @property
    def normal_o(self) -> Array:
        """Unit normal of the marks' front faces in the object frame, shape (3,)."""
        return np.array([0.0, 0.0, -1.0 if self.visible_side == "-z" else 1.0])

    def world_points(self) -> Array:
        """Disk centres in the world frame, ``wP = wMo oP``, shape (N, 3) (m)."""
        return transform_points(self.wMo, self.oP)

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


class MarkOccluder:
    """Dark disks put in front of marks of a :class:`PlanarTarget`: a physical occlusion in the rendered scene.

    Implements :class:`vsplan.servo.faults.Occluder`. Each occluded mark gets its own visual body: a disk
    of ``scale`` times the mark's radius, in the plate's colour, ``standoff`` metres in front of the mark
    (towards the visible side), so the blob detector no longer sees the mark.

    Parameters
    ----------
    target : PlanarTarget
    scale : float
        Occluder radius / mark radius (> 1: covers the anti-aliased rim too).
    standoff : float
        Distance in front of the mark plane (m).
    rgba : tuple of float, optional
        Colour; default the plate's.
    """

    def __init__(
        self,
        target: PlanarTarget,
        scale: float = 1.6,
        standoff: float = 0.002,
        rgba: tuple[float, float, float, float] | None = None,
    ) -> None:
        if not (np.isfinite(scale) and scale > 0 and np.isfinite(standoff) and standoff > 0):
            raise InvalidTargetError(f"occluder scale and standoff must be > 0, got {scale}, {standoff}")
        self.target = target
        self.scale = float(scale)
        self.standoff = float(standoff)
        self.rgba = tuple(target.plate_rgba) if rgba is None else tuple(rgba)
        self.bodies: dict[int, int] = {}

    def occlude(self, mark: int) -> None:
        """Hide mark ``mark`` (model order); no-op if already hidden."""
        j = int(mark)
        if not 0 <= j < self.target.n_marks:
            raise InvalidTargetError(f"occlude: mark {mark} does not exist (the target has {self.target.n_marks})")
        if j in self.bodies:
            return
        sign = -1.0 if self.target.visible_side == "-z" else 1.0
        verts, idx, normals = disk_mesh(self.target.oP[j : j + 1], self.scale * self.target.disk_radius, 64, sign)
        c = self.target.world.client
        vis = c.createVisualShape(
            pybullet.GEOM_MESH, vertices=verts, indices=idx, normals=normals, rgbaColor=list(self.rgba),
            visualFramePosition=[0.0, 0.0, sign * self.standoff],
        )  # fmt: skip
        pos, quat = pose_to_pos_quat(self.target.wMo)
        self.bodies[j] = int(
            c.createMultiBody(baseMass=0.0, baseVisualShapeIndex=vis, basePosition=pos, baseOrientation=quat)
        )

    def reveal(self, mark: int) -> None:
        """Show mark ``mark`` again; no-op if it is not hidden."""
        body = self.bodies.pop(int(mark), None)
        if body is not None:
            self.target.world.client.removeBody(body)

    def clear(self) -> None:
        """Reveal every mark."""
        for j in list(self.bodies):
            self.reveal(j)
