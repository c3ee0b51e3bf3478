"""Export a run's MCAP logs as a ROS 2 bag: every topic as a standard ROS 2 message.

``vsplan export RUN --to ros2`` writes ``RUN/ros2/`` (a rosbag2 directory: ``metadata.yaml`` and
``ros2.mcap``, MCAP profile ``ros2``, schemas ``ros2msg``, messages CDR) with ``rosbags``' writer and its
ROS 2 Jazzy message definitions, so ``ros2 bag play RUN/ros2``, ``ros2 bag info``, ``rosbags`` and Foxglove
read it. Every topic of every stage log keeps its name and its message count; the message time stamps in
the bag are the logs' (simulated time), each message's ``header.stamp`` its own time stamp.

What each source schema becomes (:data:`ROS2_TYPES`, the one mapping):

* ``foxglove.CompressedImage`` -> ``sensor_msgs/msg/CompressedImage`` (the same JPEG/PNG bytes);
* ``foxglove.CameraCalibration`` -> ``sensor_msgs/msg/CameraInfo`` (``k``, ``d``, ``r``, ``p``, size);
* ``foxglove.PosesInFrame`` (the planned camera path) -> ``geometry_msgs/msg/PoseArray``;
* ``foxglove.FrameTransforms`` -> ``tf2_msgs/msg/TFMessage`` (topics ``/<stage>/tf``: remap to ``/tf`` to
  play them, ``ros2 bag play RUN/ros2 --remap /servo/tf:=/tf``);
* ``foxglove.JointStates`` -> ``sensor_msgs/msg/JointState``;
* ``foxglove.SceneUpdate`` -> ``visualization_msgs/msg/MarkerArray`` (one marker per primitive: cubes,
  spheres, cylinders, line strips and lists; namespace the entity id);
* ``foxglove.ImageAnnotations`` -> ``visualization_msgs/msg/ImageMarker`` (one ``POINTS`` marker: every
  point of the annotation's point groups, each point its group's color; circles and labels are not
  carried, no standard message holds several image primitives);
* a ``vsplan.*`` record (JSON) -> ``diagnostic_msgs/msg/DiagnosticArray``: one status named after the
  topic, ``hardware_id`` the record's schema, one ``KeyValue`` per field whose value is the field as JSON
  (lossless: ``json.loads`` gives the logged value back), level ``WARN`` for a record whose
  ``converged`` is false, else ``OK``.

A topic with a single message in the run (calibrations, the planned path, the scene, results, the outcome)
is offered with ``transient_local`` durability (depth 1), so ``ros2 bag play`` latches it for subscribers
that start later, as the live view does (:func:`offered_qos`); the others ``volatile``, depth 10.

``/servo/state`` is written once more as ``/servo/command`` (:data:`COMMAND_TOPIC`), the commanded camera
velocity screw as ``geometry_msgs/msg/TwistStamped`` in the ``camera`` frame (m/s, rad/s).
"""

from __future__ import annotations

import json
import math
import os
import shutil
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from vsplan.errors import LogError, LogExistsError
from vsplan.logging.reader import read_mcap

COMMAND_TOPIC = "/servo/command"
"""The servo's commanded twist, from ``/servo/state``'s ``twist`` (``geometry_msgs/msg/TwistStamped``)."""

COMMAND_SOURCE = "/servo/state"

ROS_DISTRO_STORE = "ROS2_JAZZY"
"""The ``rosbags`` type store whose message definitions are written (ROS 2 Jazzy, the current LTS)."""

BAG_VERSION = 8
"""rosbag2 ``metadata.yaml`` version (read by Iron, Jazzy and later)."""

LINE_WIDTH_M = 0.005
"""Marker width of the 3D scene's scale-invariant lines (their thickness is in pixels, a marker's in m)."""

_RECORD_TYPE = "diagnostic_msgs/msg/DiagnosticArray"


def _typestore() -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(getattr(Stores, ROS_DISTRO_STORE))


class _Builder:
    """ROS 2 message objects of one type store, from decoded vsplan / Foxglove messages (plain dicts)."""

    def __init__(self, typestore: Any) -> None:
        self.ts = typestore
        self.T = typestore.types
        self.marker_counts: dict[str, int] = {}  # SceneUpdate entity id -> markers it was last sent with

    def stamp(self, ts: Mapping[str, int] | None) -> Any:
        ts = ts or {"sec": 0, "nsec": 0}
        return self.T["builtin_interfaces/msg/Time"](sec=int(ts["sec"]), nanosec=int(ts["nsec"]))

    def header(self, ts: Mapping[str, int] | None, frame_id: str = "") -> Any:
        return self.T["std_msgs/msg/Header"](stamp=self.stamp(ts), frame_id=str(frame_id))

    def point(self, p: Mapping[str, float], z: float = 0.0) -> Any:
        return self.T["geometry_msgs/msg/Point"](x=float(p["x"]), y=float(p["y"]), z=float(p.get("z", z)))

    def quaternion(self, q: Mapping[str, float]) -> Any:
        return self.T["geometry_msgs/msg/Quaternion"](x=float(q["x"]), y=float(q["y"]), z=float(q["z"]),
                                                      w=float(q["w"]))  # fmt: skip

    def vector3(self, v: Mapping[str, float]) -> Any:
        return self.T["geometry_msgs/msg/Vector3"](x=float(v["x"]), y=float(v["y"]), z=float(v["z"]))

    def pose(self, p: Mapping[str, Any]) -> Any:
        return self.T["geometry_msgs/msg/Pose"](position=self.point(p["position"]),
                                                orientation=self.quaternion(p["orientation"]))  # fmt: skip

    def color(self, c: Mapping[str, float] | None) -> Any:
        c = c or {"r": 0.0, "g": 0.0, "b": 0.0, "a": 0.0}
        return self.T["std_msgs/msg/ColorRGBA"](r=float(c["r"]), g=float(c["g"]), b=float(c["b"]), a=float(c["a"]))

    @staticmethod
    def floats(values: Iterable[Any]) -> np.ndarray:
        return np.array([math.nan if v is None else float(v) for v in values], dtype=np.float64)


def compressed_image(b: _Builder, m: Mapping[str, Any]) -> Any:
    """``foxglove.CompressedImage`` -> ``sensor_msgs/msg/CompressedImage`` (same bytes and format)."""
    return b.T["sensor_msgs/msg/CompressedImage"](
        header=b.header(m["timestamp"], m["frame_id"]), format=str(m["format"]),
        data=np.frombuffer(bytes(m["data"]), dtype=np.uint8),
    )  # fmt: skip


def camera_info(b: _Builder, m: Mapping[str, Any]) -> Any:
    """``foxglove.CameraCalibration`` -> ``sensor_msgs/msg/CameraInfo`` (K, D, R, P row-major, px)."""
    roi = b.T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False)
    return b.T["sensor_msgs/msg/CameraInfo"](
        header=b.header(m["timestamp"], m["frame_id"]), height=int(m["height"]), width=int(m["width"]),
        distortion_model=str(m["distortion_model"]), d=b.floats(m["D"]), k=b.floats(m["K"]), r=b.floats(m["R"]),
        p=b.floats(m["P"]), binning_x=0, binning_y=0, roi=roi,
    )  # fmt: skip


def pose_array(b: _Builder, m: Mapping[str, Any]) -> Any:
    """``foxglove.PosesInFrame`` -> ``geometry_msgs/msg/PoseArray`` (m, unit quaternions)."""
    return b.T["geometry_msgs/msg/PoseArray"](header=b.header(m["timestamp"], m["frame_id"]),
                                              poses=[b.pose(p) for p in m["poses"]])  # fmt: skip


def tf_message(b: _Builder, m: Mapping[str, Any]) -> Any:
    """``foxglove.FrameTransforms`` -> ``tf2_msgs/msg/TFMessage`` (parent -> child, m)."""
    out = []
    for tr in m["transforms"]:
        t = b.T["geometry_msgs/msg/Transform"](translation=b.vector3(tr["translation"]),
                                               rotation=b.quaternion(tr["rotation"]))  # fmt: skip
        out.append(b.T["geometry_msgs/msg/TransformStamped"](
            header=b.header(tr["timestamp"], tr["parent_frame_id"]), child_frame_id=str(tr["child_frame_id"]),
            transform=t,
        ))  # fmt: skip
    return b.T["tf2_msgs/msg/TFMessage"](transforms=out)


def joint_state(b: _Builder, m: Mapping[str, Any]) -> Any:
    """``foxglove.JointStates`` -> ``sensor_msgs/msg/JointState``.

    Velocities are written when any joint has one (NaN for the others); efforts are empty.
    """
    joints = m["joints"]
    velocities = [j.get("velocity") for j in joints]
    has_velocity = any(v is not None for v in velocities)
    return b.T["sensor_msgs/msg/JointState"](
        header=b.header(m["timestamp"]), name=[str(j["name"]) for j in joints],
        position=b.floats(j["position"] for j in joints),
        velocity=b.floats(velocities) if has_velocity else np.zeros(0), effort=np.zeros(0),
    )  # fmt: skip


def _duration(b: _Builder, d: Mapping[str, int] | None) -> Any:
    d = d or {"sec": 0, "nsec": 0}
    return b.T["builtin_interfaces/msg/Duration"](sec=int(d["sec"]), nanosec=int(d["nsec"]))


_FOXGLOVE_LINE_LOOP, _FOXGLOVE_LINE_LIST = 1, 2  # foxglove.LinePrimitive.Type (0 is LINE_STRIP)


def _primitive_markers(b: _Builder, entity: Mapping[str, Any]) -> list[dict[str, Any]]:
    """Keyword arguments of one marker per cube, sphere, cylinder and line of a ``foxglove.SceneEntity``."""
    M = b.T["visualization_msgs/msg/Marker"]
    out: list[dict[str, Any]] = []
    for kind, mtype in (("cubes", M.CUBE), ("spheres", M.SPHERE), ("cylinders", M.CYLINDER)):
        for prim in entity[kind]:
            out.append({"type": mtype, "pose": b.pose(prim["pose"]), "scale": b.vector3(prim["size"]),
                        "color": b.color(prim["color"]), "points": []})  # fmt: skip
    for line in entity["lines"]:
        pts = [b.point(p) for p in line["points"]]
        if line["type"] == _FOXGLOVE_LINE_LOOP and pts:
            pts.append(pts[0])
        width = LINE_WIDTH_M if line["scale_invariant"] else float(line["thickness"])
        out.append({"type": M.LINE_LIST if line["type"] == _FOXGLOVE_LINE_LIST else M.LINE_STRIP,
                    "pose": b.pose(line["pose"]), "color": b.color(line["color"]), "points": pts,
                    "scale": b.T["geometry_msgs/msg/Vector3"](x=width, y=0.0, z=0.0)})  # fmt: skip
    unsupported = [k for k in ("arrows", "triangles", "texts", "models") if entity.get(k)]
    if unsupported:
        raise ValueError(f"scene entity {entity['id']!r}: no marker conversion for {', '.join(unsupported)}")
    return out


def marker_array(b: _Builder, m: Mapping[str, Any]) -> Any:
    """``foxglove.SceneUpdate`` -> ``visualization_msgs/msg/MarkerArray``.

    Each entity's primitives become markers of namespace ``entity.id`` numbered from 0 (an entity sent
    again replaces them, as in Foxglove); a deletion of all entities is a ``DELETEALL`` marker, of one entity
    ``DELETE`` markers for the ids it had.
    """
    M = b.T["visualization_msgs/msg/Marker"]
    counts = b.marker_counts
    empty_image = b.T["sensor_msgs/msg/CompressedImage"](header=b.header(None), format="",
                                                         data=np.zeros(0, dtype=np.uint8))  # fmt: skip
    mesh = b.T["visualization_msgs/msg/MeshFile"](filename="", data=np.zeros(0, dtype=np.uint8))

    def marker(header: Any, ns: str, i: int, action: int, **kw: Any) -> Any:
        base = {"type": M.CUBE, "pose": b.pose({"position": {"x": 0, "y": 0, "z": 0},
                                                "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}),
                "scale": b.vector3({"x": 0, "y": 0, "z": 0}), "color": b.color(None), "points": [],
                "lifetime": _duration(b, None), "frame_locked": False}  # fmt: skip
        base.update(kw)
        return M(header=header, ns=ns, id=i, action=action, colors=[], texture_resource="", texture=empty_image,
                 uv_coordinates=[], text="", mesh_resource="", mesh_file=mesh, mesh_use_embedded_materials=False,
                 **base)  # fmt: skip

    out = []
    for d in m["deletions"]:
        header = b.header(d["timestamp"])
        if d["type"] == 1:  # foxglove.SceneEntityDeletion.Type.ALL
            out.append(marker(header, "", 0, M.DELETEALL))
            counts.clear()
        else:
            out += [marker(header, str(d["id"]), i, M.DELETE) for i in range(counts.pop(str(d["id"]), 0))]
    for e in m["entities"]:
        header, ns = b.header(e["timestamp"], e["frame_id"]), str(e["id"])
        prims = _primitive_markers(b, e)
        out += [marker(header, ns, i, M.ADD, lifetime=_duration(b, e["lifetime"]), frame_locked=bool(e["frame_locked"]),
                       **p) for i, p in enumerate(prims)]  # fmt: skip
        counts[ns] = len(prims)
    return b.T["visualization_msgs/msg/MarkerArray"](markers=out)


_FOXGLOVE_POINTS = 1  # foxglove.PointsAnnotation.Type.POINTS


def image_marker(b: _Builder, m: Mapping[str, Any]) -> Any:
    """``foxglove.ImageAnnotations`` -> ``visualization_msgs/msg/ImageMarker`` (``POINTS``, px).

    Every point of the ``POINTS`` annotations, each colored as its group (``outline_colors``); the marker's
    scale is the largest point thickness. Line annotations, circles and texts are not carried.
    """
    IM = b.T["visualization_msgs/msg/ImageMarker"]
    groups = [p for p in m["points"] if p["type"] == _FOXGLOVE_POINTS]
    points = [b.point(q) for g in groups for q in g["points"]]
    colors = [b.color(g["outline_color"]) for g in groups for _ in g["points"]]
    scale = max((float(g["thickness"]) for g in groups), default=1.0)
    return IM(header=b.header(m["timestamp"]), ns="features", id=0, type=IM.POINTS, action=IM.ADD,
              position=b.point({"x": 0.0, "y": 0.0}), scale=scale, outline_color=b.color(None), filled=0,
              fill_color=b.color(None), lifetime=_duration(b, None), points=points, outline_colors=colors)  # fmt: skip


def diagnostic_array(b: _Builder, m: Mapping[str, Any], topic: str, schema: str) -> Any:
    """A ``vsplan.*`` record -> ``diagnostic_msgs/msg/DiagnosticArray`` (one status, each field as JSON)."""
    S = b.T["diagnostic_msgs/msg/DiagnosticStatus"]
    KV = b.T["diagnostic_msgs/msg/KeyValue"]
    values = [KV(key=str(k), value=json.dumps(v, allow_nan=True)) for k, v in m.items() if k != "timestamp"]
    level = S.WARN if m.get("converged") is False else S.OK
    status = S(level=level, name=topic, message=str(m.get("message", m.get("outcome", m.get("status", "")))),
               hardware_id=schema, values=values)  # fmt: skip
    return b.T[_RECORD_TYPE](header=b.header(m.get("timestamp")), status=[status])


def twist_stamped(b: _Builder, m: Mapping[str, Any]) -> Any:
    """``/servo/state``'s commanded screw ``twist = (v, w)`` -> ``geometry_msgs/msg/TwistStamped`` (camera frame).

    A frame without a command (NaN twist, logged as null) keeps NaN.
    """
    v = b.floats(m["twist"])
    xyz = ("x", "y", "z")
    twist = b.T["geometry_msgs/msg/Twist"](linear=b.vector3(dict(zip(xyz, v[:3], strict=True))),
                                           angular=b.vector3(dict(zip(xyz, v[3:], strict=True))))  # fmt: skip
    return b.T["geometry_msgs/msg/TwistStamped"](header=b.header(m["timestamp"], "camera"), twist=twist)


_Convert = Callable[[_Builder, Mapping[str, Any]], Any]

ROS2_TYPES: dict[str, tuple[str, _Convert]] = {
    "foxglove.CompressedImage": ("sensor_msgs/msg/CompressedImage", compressed_image),
    "foxglove.CameraCalibration": ("sensor_msgs/msg/CameraInfo", camera_info),
    "foxglove.PosesInFrame": ("geometry_msgs/msg/PoseArray", pose_array),
    "foxglove.FrameTransforms": ("tf2_msgs/msg/TFMessage", tf_message),
    "foxglove.JointStates": ("sensor_msgs/msg/JointState", joint_state),
    "foxglove.SceneUpdate": ("visualization_msgs/msg/MarkerArray", marker_array),
    "foxglove.ImageAnnotations": ("visualization_msgs/msg/ImageMarker", image_marker),
}
"""Source schema -> (ROS 2 message type, converter). Any ``vsplan.*`` record -> ``DiagnosticArray``."""


def ros2_type(schema: str) -> str:
    """The ROS 2 message type a topic of source ``schema`` is written as.

    Raises
    ------
    ValueError
        A schema that is neither a known Foxglove type nor a ``vsplan.*`` record.
    """
    if schema in ROS2_TYPES:
        return ROS2_TYPES[schema][0]
    if schema.startswith("vsplan."):
        return _RECORD_TYPE
    raise ValueError(f"no ROS 2 message for schema {schema!r}")


def convert(b: _Builder, topic: str, schema: str, message: Mapping[str, Any]) -> list[tuple[str, str, Any]]:
    """The ROS 2 messages of one source message: ``[(topic, ROS 2 type, message object), ...]``.

    One message on the same topic, plus the :data:`COMMAND_TOPIC` twist for a ``/servo/state`` record.
    """
    msgtype = ros2_type(schema)
    if msgtype == _RECORD_TYPE:
        out = [(topic, msgtype, diagnostic_array(b, message, topic, schema))]
        if topic == COMMAND_SOURCE and "twist" in message:
            out.append((COMMAND_TOPIC, "geometry_msgs/msg/TwistStamped", twist_stamped(b, message)))
        return out
    return [(topic, msgtype, ROS2_TYPES[schema][1](b, message))]


def offered_qos(latched: bool) -> Any:
    """The QoS profile a topic is offered with: reliable, keep-last; ``latched`` -> transient-local, depth 1,
    else volatile, depth 10 (ROS 2's default)."""
    from rosbags.interfaces import Qos, QosDurability, QosHistory, QosLiveliness, QosReliability, QosTime

    default = QosTime(sec=0, nsec=0)  # unspecified: the middleware's default (no deadline, infinite lifespan)
    durability = QosDurability.TRANSIENT_LOCAL if latched else QosDurability.VOLATILE
    return Qos(history=QosHistory.KEEP_LAST, depth=1 if latched else 10, reliability=QosReliability.RELIABLE,
               durability=durability, deadline=default, lifespan=default, liveliness=QosLiveliness.AUTOMATIC,
               liveliness_lease_duration=default, avoid_ros_namespace_conventions=False)  # fmt: skip


def _source_messages(logs: Iterable[Path]) -> list[tuple[int, int, Path, str, str, dict[str, Any]]]:
    """``(log time ns, order, file, topic, schema, message)`` of every stage log, in time then file order."""
    rows = []
    for path in logs:
        log = read_mcap(path)
        for topic, messages in log.topics.items():
            for t, msg in messages:
                rows.append((round(t * 1e9), len(rows), path, topic, log.schemas[topic], msg))
    rows.sort(key=lambda r: (r[0], r[1]))
    return rows


def _write_bag(bag: Path, rows: list[tuple[int, int, Path, str, str, dict[str, Any]]]) -> dict[str, int]:
    """Write ``rows`` as the rosbag2 directory ``bag`` (must not exist); return the count per topic."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    typestore = _typestore()
    b = _Builder(typestore)
    connections: dict[str, Any] = {}
    counts: dict[str, int] = {}
    per_topic: dict[str, int] = {}
    for row in rows:
        per_topic[row[3]] = per_topic.get(row[3], 0) + 1
    with Writer(bag, version=BAG_VERSION, storage_plugin=StoragePlugin.MCAP) as writer:
        for log_time, _, path, topic, schema, msg in rows:
            try:
                converted = convert(b, topic, schema, msg)
            except (KeyError, TypeError, ValueError) as exc:
                raise LogError(path, f"topic {topic!r} ({schema}): cannot convert to ROS 2: {exc}") from exc
            for ros_topic, msgtype, ros_msg in converted:
                conn = connections.get(ros_topic)
                if conn is None:
                    qos = offered_qos(per_topic.get(ros_topic, 0) == 1)
                    conn = connections[ros_topic] = writer.add_connection(ros_topic, msgtype, typestore=typestore,
                                                                          offered_qos_profiles=[qos])  # fmt: skip
                writer.write(conn, log_time, typestore.serialize_cdr(ros_msg, msgtype))
                counts[ros_topic] = counts.get(ros_topic, 0) + 1
    return counts


def export_ros2(logs: list[Path], dest: Path, force: bool = False) -> Path:
    """Write the stage ``logs`` as one rosbag2 directory ``dest`` (``dest/metadata.yaml``, ``dest/<name>.mcap``).

    The bag is written under ``<dest>.partial/`` and moved into place when complete, so an error leaves any
    existing ``dest`` as it was.

    Parameters
    ----------
    logs : list of Path
        Stage logs (MCAP), read with :func:`~vsplan.logging.reader.read_mcap`.
    dest : Path
        The bag directory.
    force : bool
        Replace an existing ``dest``.

    Returns
    -------
    Path
        ``dest``.

    Raises
    ------
    LogExistsError
        ``dest`` exists and ``force`` is false (nothing is written then).
    LogError
        An unreadable log, or a message that has no ROS 2 conversion.
    """
    if dest.exists() and not force:
        raise LogExistsError(dest)
    rows = _source_messages(logs)
    staging = dest.with_name(dest.name + ".partial")
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir(parents=True)
    try:
        _write_bag(staging / dest.name, rows)
        if dest.exists():
            shutil.rmtree(dest)
        os.replace(staging / dest.name, dest)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return dest
