"""The simulated scene for Foxglove's 3D panel: robot, target, camera frustum and camera paths.

Built with the Foxglove SDK's ``SceneUpdate`` / ``SceneEntity`` primitives (:mod:`foxglove.messages`):

* ``robot``: the robot's links, from the URDF loaded in PyBullet and PyBullet's link states (``getLinkState``:
  the URDF link frames in the world), drawn as a line strip base -> link origins -> flange with a sphere at
  every joint (the gantry's URDF has no visual geometry, so the links are drawn from their frames);
* ``target``: the plate (a cube) and its marks (flat cylinders), in the ``target`` frame;
* ``camera_frustum``: the image pyramid of the intrinsics, 0.1 m deep, locked to the ``camera`` frame;
* ``planned_path`` (blue) and ``followed_path`` (green): camera positions in the world.

Frames follow the stages' ``FrameTransforms``: ``world`` -> ``target``, ``world`` -> ``flange`` -> ``camera``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import foxglove.messages as fm
import numpy as np

from vsplan.logging.foxglove import color, pose, timestamp

Array = np.ndarray

FRUSTUM_DEPTH_M = 0.1


def _p3(v) -> fm.Point3:
    return fm.Point3(x=float(v[0]), y=float(v[1]), z=float(v[2]))


def _identity() -> fm.Pose:
    return pose(np.eye(4))


def link_origins(client: Any, body: int, base_pose: Array) -> Array:
    """World positions of the base and of every URDF link frame of ``body``, shape (1 + links, 3) (m)."""
    pts = [np.asarray(base_pose, dtype=float)[:3, 3]]
    for i in range(client.getNumJoints(body)):
        pts.append(np.asarray(client.getLinkState(body, i, computeForwardKinematics=True)[4], dtype=float))
    return np.array(pts)


def robot_entity(t: float, points: Array, name: str = "robot") -> fm.SceneEntity:
    """The robot as links (line strip through the link origins, m) and joints (spheres), world frame."""
    stamp = timestamp(t)
    grey, orange = color((0.75, 0.75, 0.78, 1.0)), color("orange")
    return fm.SceneEntity(
        timestamp=stamp, frame_id="world", id="robot", metadata=[fm.KeyValuePair(key="robot", value=name)],
        lines=[fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineStrip, pose=_identity(), thickness=0.012,
                                points=[_p3(p) for p in points], color=grey)],
        spheres=[fm.SpherePrimitive(pose=pose(_translation(p)), size=fm.Vector3(x=0.025, y=0.025, z=0.025),
                                    color=orange) for p in points],
    )  # fmt: skip


def _translation(p) -> Array:
    M = np.eye(4)
    M[:3, 3] = p
    return M


def target_entity(t: float, target: Any) -> fm.SceneEntity:
    """The target plate (dark cube behind the marks) and its marks (white disks) in the ``target`` frame.

    ``target`` is the simulator's :class:`~vsplan.sim.target.PlanarTarget` (marks ``oP``, disk radius, plate
    size, gap and thickness, the side the marks face), or a :class:`~vsplan.sim.fiducial_target.FiducialTarget`
    (:func:`marker_entity`).
    """
    if not hasattr(target, "disk_radius"):
        return marker_entity(t, target)
    oP = np.asarray(target.oP, dtype=float)
    w, h = (float(v) for v in target.plate_size)
    sign = -1.0 if target.visible_side == "-z" else 1.0
    behind = -sign * (target.plate_gap + 0.5 * target.plate_thickness)
    centre = np.append(0.5 * (oP[:, :2].min(axis=0) + oP[:, :2].max(axis=0)), behind)
    r = float(target.disk_radius)
    return fm.SceneEntity(
        timestamp=timestamp(t), frame_id="target", id="target", frame_locked=True,
        cubes=[fm.CubePrimitive(pose=pose(_translation(centre)), size=fm.Vector3(x=w, y=h, z=target.plate_thickness),
                                color=color((0.1, 0.1, 0.1, 1.0)))],
        cylinders=[fm.CylinderPrimitive(pose=pose(_translation(p)), size=fm.Vector3(x=2 * r, y=2 * r, z=0.001),
                                        bottom_scale=1.0, top_scale=1.0, color=color("white")) for p in oP],
    )  # fmt: skip


def marker_entity(t: float, target: Any) -> fm.SceneEntity:
    """A fiducial target in the ``target`` frame: the white plate and the marker's black square (bits not drawn).

    ``target``: a :class:`~vsplan.sim.fiducial_target.FiducialTarget` (corners ``oP``, ``plate_size``).
    """
    oP = np.asarray(target.oP, dtype=float)
    side = float(np.linalg.norm(oP[1] - oP[0]))
    w, h = (float(v) for v in target.plate_size)
    sign = -1.0 if target.visible_side == "-z" else 1.0
    thin = 0.001
    return fm.SceneEntity(
        timestamp=timestamp(t), frame_id="target", id="target", frame_locked=True,
        cubes=[fm.CubePrimitive(pose=pose(_translation([0.0, 0.0, -sign * thin])), size=fm.Vector3(x=w, y=h, z=thin),
                                color=color("white")),
               fm.CubePrimitive(pose=pose(_translation([0.0, 0.0, 0.0])), size=fm.Vector3(x=side, y=side, z=thin),
                                color=color((0.0, 0.0, 0.0, 1.0)))],
    )  # fmt: skip


def frustum_entity(t: float, K: Array, image_size: Sequence[int], depth: float = FRUSTUM_DEPTH_M) -> fm.SceneEntity:
    """The camera's image pyramid (optical frame: z forward, x right, y down), ``depth`` m deep."""
    K = np.asarray(K, dtype=float)
    w, h = image_size
    Kinv = np.linalg.inv(K)
    corners = [depth * (Kinv @ np.array([u, v, 1.0])) for u, v in ((0, 0), (w, 0), (w, h), (0, h))]
    segs: list[Array] = []
    for i, c in enumerate(corners):
        segs += [np.zeros(3), c, c, corners[(i + 1) % 4]]
    return fm.SceneEntity(
        timestamp=timestamp(t), frame_id="camera", id="camera_frustum", frame_locked=True,
        lines=[fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineList, pose=_identity(), thickness=2.0,
                                scale_invariant=True, points=[_p3(p) for p in segs], color=color("yellow"))],
    )  # fmt: skip


def path_entity(t: float, entity_id: str, positions: Array, col: str) -> fm.SceneEntity:
    """A camera path: a line strip through ``positions`` (N, 3) in the world (m)."""
    return fm.SceneEntity(
        timestamp=timestamp(t), frame_id="world", id=entity_id,
        lines=[fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineStrip, pose=_identity(), thickness=3.0,
                                scale_invariant=True, points=[_p3(p) for p in np.asarray(positions)],
                                color=color(col))],
    )  # fmt: skip


def scene_update(entities: Sequence[fm.SceneEntity]) -> fm.SceneUpdate:
    """A ``foxglove.SceneUpdate`` adding or replacing ``entities`` (by id)."""
    return fm.SceneUpdate(entities=list(entities))


def static_scene(t: float, scene: Any, K: Array, planned_wMc: Array | None) -> fm.SceneUpdate:
    """Target, camera frustum and (if any) the planned camera path (``planned_wMc``: (S, 4, 4) world poses)."""
    entities = [target_entity(t, scene.target), frustum_entity(t, K, scene.intrinsics.image_size)]
    if planned_wMc is not None and len(planned_wMc):
        entities.append(path_entity(t, "planned_path", np.asarray(planned_wMc)[:, :3, 3], "blue"))
    return scene_update(entities)
