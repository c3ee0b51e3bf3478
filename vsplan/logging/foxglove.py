"""Foxglove-typed messages, built with the Foxglove SDK's own message types, and their decoding.

vsplan defines no Foxglove schema: the messages are ``foxglove.messages`` objects (the classes of the
``foxglove-sdk`` package), written with the schema the SDK ships for them (``Type.get_schema()``: schema
encoding ``protobuf``, a ``FileDescriptorSet``) and the SDK's own serialization (``message.encode()``,
message encoding ``protobuf``). Foxglove's Image, 3D, Plot and Raw Messages panels read them as they
read any Foxglove recording.

Reading back (:func:`decode`) uses the descriptor stored in the file with the ``protobuf`` runtime, and
turns a message into plain Python: nested dicts, lists, ``bytes`` for bytes fields, enums as integers,
and ``google.protobuf.Timestamp`` / ``Duration`` as ``{"sec": int, "nsec": int}``.

Times are *simulated* seconds; :func:`timestamp` converts them. This module imports neither PyBullet nor
anything of planning or control; OpenCV is imported lazily by the image helpers.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from functools import lru_cache
from typing import Any

import foxglove.messages as fm
import numpy as np
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.descriptor import FieldDescriptor
from google.protobuf.message import DecodeError
from numpy.typing import ArrayLike, NDArray

from vsplan.errors import SchemaError
from vsplan.logging.schemas import time_ns

SCHEMA_ENCODING = "protobuf"
"""MCAP schema encoding of the Foxglove-typed channels (the SDK's ``Schema.encoding``)."""

MESSAGE_ENCODING = "protobuf"
"""MCAP message encoding of the Foxglove-typed channels."""

COMPRESSED_IMAGE = fm.CompressedImage.get_schema().name
CAMERA_CALIBRATION = fm.CameraCalibration.get_schema().name
IMAGE_ANNOTATIONS = fm.ImageAnnotations.get_schema().name
FRAME_TRANSFORMS = fm.FrameTransforms.get_schema().name
POSES_IN_FRAME = fm.PosesInFrame.get_schema().name
SCENE_UPDATE = fm.SceneUpdate.get_schema().name
JOINT_STATES = fm.JointStates.get_schema().name

ColorLike = str | Sequence[float]


def is_foxglove_message(obj: Any) -> bool:
    """True for an object of a ``foxglove.messages`` type (it has ``encode`` and ``get_schema``)."""
    return (
        type(obj).__module__.startswith("foxglove")
        and callable(getattr(obj, "encode", None))
        and callable(getattr(type(obj), "get_schema", None))
    )


def schema_of(message: Any) -> tuple[str, str, bytes]:
    """``(name, encoding, data)`` of the SDK's schema for a ``foxglove.messages`` object."""
    s = type(message).get_schema()
    return s.name, s.encoding, bytes(s.data)


def official_schema(name: str) -> tuple[str, bytes]:
    """``(encoding, data)`` of the schema the installed SDK ships for ``foxglove.<Type>`` ``name``.

    Raises
    ------
    SchemaError
        ``name`` is not a Foxglove message type of the SDK.
    """
    prefix, _, type_name = name.partition(".")
    cls = getattr(fm, type_name, None) if prefix == "foxglove" else None
    if cls is None or not callable(getattr(cls, "get_schema", None)):
        raise SchemaError(f"{name!r} is not a message type of the installed foxglove-sdk")
    s = cls.get_schema()
    return s.encoding, bytes(s.data)


# --------------------------------------------------------------------------------------------------
# decoding


@lru_cache(maxsize=64)
def message_class(name: str, descriptor_set: bytes) -> type:
    """The protobuf message class of ``name`` described by a serialized ``FileDescriptorSet``.

    Raises
    ------
    SchemaError
        Unparsable descriptor set, or no message type ``name`` in it.
    """
    try:
        fds = descriptor_pb2.FileDescriptorSet.FromString(descriptor_set)
        pool = descriptor_pool.DescriptorPool()
        for f in fds.file:
            pool.Add(f)
        return message_factory.GetMessageClass(pool.FindMessageTypeByName(name))
    except (DecodeError, KeyError, TypeError) as exc:
        raise SchemaError(f"schema {name!r}: not a usable protobuf FileDescriptorSet ({exc})") from exc


_TIME_TYPES = ("google.protobuf.Timestamp", "google.protobuf.Duration")


def message_to_dict(msg: Any) -> dict[str, Any]:
    """A decoded protobuf message as plain Python, every field present (proto3 defaults included; ``None``
    for an unset sub-message or optional scalar)."""
    desc = msg.DESCRIPTOR
    if desc.full_name in _TIME_TYPES:
        return {"sec": int(msg.seconds), "nsec": int(msg.nanos)}
    out: dict[str, Any] = {}
    for f in desc.fields:
        value = getattr(msg, f.name)
        is_msg = f.type == FieldDescriptor.TYPE_MESSAGE
        if f.is_repeated:  # protobuf >= 6 (the `label` attribute is gone in 7)
            out[f.name] = [message_to_dict(v) for v in value] if is_msg else list(value)
        elif f.has_presence and not msg.HasField(f.name):
            out[f.name] = None  # an unset sub-message or optional scalar (e.g. JointState.velocity)
        else:
            out[f.name] = message_to_dict(value) if is_msg else value
    return out


def decode(name: str, descriptor_set: bytes, data: bytes) -> dict[str, Any]:
    """Decode one protobuf-encoded message with the schema stored beside it in the file.

    Raises
    ------
    SchemaError
        The data does not parse with that schema.
    """
    cls = message_class(name, bytes(descriptor_set))
    try:
        return message_to_dict(cls.FromString(bytes(data)))
    except DecodeError as exc:
        raise SchemaError(f"{name}: message does not decode: {exc}") from exc


def _unknown_fields(msg: Any, path: str) -> list[str]:
    """Paths of fields that the schema does not define (protobuf keeps them as unknown fields)."""
    from google.protobuf.unknown_fields import UnknownFieldSet

    out = [path] if len(UnknownFieldSet(msg)) else []
    for f in msg.DESCRIPTOR.fields:
        if f.type != FieldDescriptor.TYPE_MESSAGE:
            continue
        value = getattr(msg, f.name)
        if f.is_repeated:
            for i, v in enumerate(value):
                out += _unknown_fields(v, f"{path}.{f.name}[{i}]")
        elif msg.HasField(f.name):
            out += _unknown_fields(value, f"{path}.{f.name}")
    return out


def check_message(name: str, descriptor_set: bytes, data: bytes, what: str = "the stored schema") -> dict[str, Any]:
    """Strictly decode one protobuf message with ``descriptor_set``; return it decoded.

    The message must parse, hold no field the schema does not define (at any depth), and re-serialize to
    exactly the stored bytes (nothing lost or reinterpreted).

    Raises
    ------
    SchemaError
        Which check failed, and where.
    """
    cls = message_class(name, bytes(descriptor_set))
    try:
        msg = cls.FromString(bytes(data))
    except DecodeError as exc:
        raise SchemaError(f"{name}: message does not parse with {what}: {exc}") from exc
    unknown = _unknown_fields(msg, name)
    if unknown:
        raise SchemaError(f"{name}: fields not in {what} at {', '.join(unknown)}")
    if msg.SerializeToString(deterministic=True) != bytes(data):
        raise SchemaError(f"{name}: message does not re-encode to the same bytes with {what}")
    return message_to_dict(msg)


def check_official(name: str, schema_encoding: str, schema_data: bytes, data: bytes) -> dict[str, Any]:
    """Validate one Foxglove-typed message against Foxglove's official definition; return it decoded.

    The official definition is the one the installed ``foxglove-sdk`` ships (:func:`official_schema`). The
    schema stored with the message must *be* that definition (same encoding, same bytes), and the message
    must pass :func:`check_message` with it.

    Raises
    ------
    SchemaError
        Which check failed, and where.
    """
    encoding, official = official_schema(name)
    if (schema_encoding, bytes(schema_data)) != (encoding, official):
        raise SchemaError(f"{name}: the stored schema is not the foxglove-sdk's {encoding} definition")
    return check_message(name, official, data, "the official schema")


# --------------------------------------------------------------------------------------------------
# builders


def timestamp(t_sim_s: float) -> fm.Timestamp:
    """Simulated time (s) -> ``foxglove.messages.Timestamp`` (rounded to the ns)."""
    sec, nsec = divmod(time_ns(t_sim_s), 1_000_000_000)
    return fm.Timestamp(sec=sec, nsec=nsec)


def _as_pose(T: ArrayLike, what: str) -> NDArray[np.float64]:
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4):
        raise SchemaError(f"{what}: expected a 4x4 homogeneous matrix, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise SchemaError(f"{what}: pose contains NaN or inf")
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise SchemaError(f"{what}: last row must be [0 0 0 1], got {T[3].tolist()}")
    R = T[:3, :3]
    if not np.allclose(R.T @ R, np.eye(3), atol=1e-4) or np.linalg.det(R) <= 0:
        raise SchemaError(f"{what}: upper-left 3x3 block is not a rotation matrix")
    return T


def rotation_to_quaternion(R: ArrayLike) -> tuple[float, float, float, float]:
    """Rotation matrix, shape (3, 3) -> unit quaternion ``(x, y, z, w)`` with ``w >= 0`` (scipy)."""
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(np.asarray(R, dtype=float)).as_quat()
    sign = -1.0 if w < 0.0 else 1.0
    return (sign * float(x), sign * float(y), sign * float(z), sign * float(w))


def pose(T: ArrayLike, what: str = "pose") -> fm.Pose:
    """``foxglove.messages.Pose`` of a 4x4 homogeneous matrix (m)."""
    M = _as_pose(T, what)
    x, y, z, w = rotation_to_quaternion(M[:3, :3])
    t = M[:3, 3]
    return fm.Pose(
        position=fm.Vector3(x=float(t[0]), y=float(t[1]), z=float(t[2])),
        orientation=fm.Quaternion(x=x, y=y, z=z, w=w),
    )


def compressed_image_msg(
    t_sim_s: float, frame_id: str, image: ArrayLike, *, fmt: str = "jpeg", quality: int = 90
) -> fm.CompressedImage:
    """A ``foxglove.CompressedImage`` from an RGB (or grayscale) uint8 image.

    Parameters
    ----------
    t_sim_s : float
        Simulated time (s).
    frame_id : str
        Camera optical frame.
    image : array_like of uint8, shape (H, W, 3), (H, W, 4) or (H, W)
        RGB, RGBA (alpha dropped) or grayscale pixels.
    fmt : {"jpeg", "png"}, optional
    quality : int, optional
        JPEG quality 0..100.
    """
    import cv2  # lazy: only the image helpers need OpenCV

    img = np.asarray(image)
    if img.dtype != np.uint8:
        raise SchemaError(f"image must be uint8, got dtype {img.dtype}")
    if img.ndim == 3 and img.shape[2] == 4:
        img = img[:, :, :3]
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_RGB2BGR)
    elif img.ndim != 2:
        raise SchemaError(f"image must have shape (H, W), (H, W, 3) or (H, W, 4), got {img.shape}")
    if img.shape[0] == 0 or img.shape[1] == 0:
        raise SchemaError(f"image is empty, shape {img.shape}")
    if fmt == "jpeg":
        ok, buf = cv2.imencode(".jpg", img, [int(cv2.IMWRITE_JPEG_QUALITY), int(quality)])
    elif fmt == "png":
        ok, buf = cv2.imencode(".png", img)
    else:
        raise SchemaError(f"unsupported image format {fmt!r} (jpeg or png)")
    if not ok:
        raise SchemaError(f"cv2.imencode failed for an image of shape {img.shape}")
    return fm.CompressedImage(timestamp=timestamp(t_sim_s), frame_id=str(frame_id), data=buf.tobytes(), format=fmt)


def decode_compressed_image(message: Mapping[str, Any]) -> NDArray[np.uint8]:
    """A decoded ``foxglove.CompressedImage`` (dict, see :func:`decode`) -> RGB uint8, shape (H, W, 3)."""
    import cv2

    raw = np.frombuffer(bytes(message["data"]), dtype=np.uint8)
    img = cv2.imdecode(raw, cv2.IMREAD_COLOR) if raw.size else None
    if img is None:
        raise SchemaError(f"could not decode {message.get('format')!r} image data")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def camera_calibration_msg(
    t_sim_s: float,
    frame_id: str,
    K: ArrayLike,
    width: int,
    height: int,
    *,
    D: ArrayLike | None = None,
    distortion_model: str = "plumb_bob",
    R: ArrayLike | None = None,
    P: ArrayLike | None = None,
) -> fm.CameraCalibration:
    """A ``foxglove.CameraCalibration`` of a monocular pinhole camera.

    Parameters
    ----------
    K : array_like, shape (3, 3)
        Intrinsic matrix (px).
    width, height : int
        Image size (px).
    D : array_like, optional
        Distortion coefficients; default five zeros (``plumb_bob``, no distortion).
    R : array_like, shape (3, 3), optional
        Rectification; default identity.
    P : array_like, shape (3, 4), optional
        Projection; default ``[K | 0]``.
    """
    Km = np.asarray(K, dtype=float)
    if Km.shape != (3, 3) or not np.all(np.isfinite(Km)):
        raise SchemaError(f"K must be a finite 3x3 matrix, got shape {Km.shape}")
    Rm = np.eye(3) if R is None else np.asarray(R, dtype=float)
    Pm = np.hstack([Km, np.zeros((3, 1))]) if P is None else np.asarray(P, dtype=float)
    Dv = np.zeros(5) if D is None else np.asarray(D, dtype=float).reshape(-1)
    if Rm.shape != (3, 3) or Pm.shape != (3, 4):
        raise SchemaError(f"R must be 3x3 and P 3x4, got {Rm.shape} and {Pm.shape}")
    if not (np.all(np.isfinite(Rm)) and np.all(np.isfinite(Pm)) and np.all(np.isfinite(Dv))):
        raise SchemaError("camera calibration: D, R and P must be finite")
    if int(width) <= 0 or int(height) <= 0:
        raise SchemaError(f"image size must be positive, got {width}x{height}")
    return fm.CameraCalibration(
        timestamp=timestamp(t_sim_s), frame_id=str(frame_id), width=int(width), height=int(height),
        distortion_model=str(distortion_model), D=[float(v) for v in Dv], K=[float(v) for v in Km.reshape(-1)],
        R=[float(v) for v in Rm.reshape(-1)], P=[float(v) for v in Pm.reshape(-1)],
    )  # fmt: skip


def frame_transforms_msg(t_sim_s: float, transforms: Iterable[tuple[str, str, ArrayLike]]) -> fm.FrameTransforms:
    """A ``foxglove.FrameTransforms`` from ``(parent_frame_id, child_frame_id, T_parent_child)`` triples.

    ``T_parent_child`` (4x4, m) is the pose of the child frame expressed in the parent frame.
    """
    stamp = timestamp(t_sim_s)
    out = []
    for parent, child, T in transforms:
        M = _as_pose(T, f"transform {parent}->{child}")
        x, y, z, w = rotation_to_quaternion(M[:3, :3])
        out.append(fm.FrameTransform(
            timestamp=stamp, parent_frame_id=str(parent), child_frame_id=str(child),
            translation=fm.Vector3(x=float(M[0, 3]), y=float(M[1, 3]), z=float(M[2, 3])),
            rotation=fm.Quaternion(x=x, y=y, z=z, w=w),
        ))  # fmt: skip
    return fm.FrameTransforms(transforms=out)


def poses_in_frame_msg(t_sim_s: float, frame_id: str, poses: Iterable[ArrayLike]) -> fm.PosesInFrame:
    """A ``foxglove.PosesInFrame`` (e.g. a planned camera path) from 4x4 poses in ``frame_id``."""
    return fm.PosesInFrame(
        timestamp=timestamp(t_sim_s), frame_id=str(frame_id),
        poses=[pose(T, f"pose {i}") for i, T in enumerate(poses)],
    )  # fmt: skip


def joint_states_msg(
    t_sim_s: float, names: Sequence[str], positions: ArrayLike, velocities: ArrayLike | None = None
) -> fm.JointStates:
    """A ``foxglove.JointStates``: joint ``names`` with positions (rad or m) and velocities (rad/s or m/s)."""
    q = np.asarray(positions, dtype=float).reshape(-1)
    qd = None if velocities is None else np.asarray(velocities, dtype=float).reshape(-1)
    if len(names) != len(q) or (qd is not None and len(qd) != len(q)):
        raise SchemaError(
            f"joint states: {len(names)} names for {len(q)} positions"
            + ("" if qd is None else f" and {len(qd)} velocities")
        )
    joints = []
    for i, name in enumerate(names):
        v = None if qd is None or not math.isfinite(qd[i]) else float(qd[i])
        joints.append(fm.JointState(name=str(name), position=float(q[i]), velocity=v))
    return fm.JointStates(timestamp=timestamp(t_sim_s), joints=joints)


_NAMED_COLORS: dict[str, tuple[float, float, float, float]] = {
    "red": (1.0, 0.2, 0.2, 1.0),
    "green": (0.1, 0.9, 0.2, 1.0),
    "blue": (0.2, 0.5, 1.0, 1.0),
    "yellow": (1.0, 0.85, 0.1, 1.0),
    "cyan": (0.1, 0.9, 0.9, 1.0),
    "magenta": (0.9, 0.2, 0.9, 1.0),
    "orange": (1.0, 0.55, 0.1, 1.0),
    "white": (1.0, 1.0, 1.0, 1.0),
    "black": (0.0, 0.0, 0.0, 1.0),
    "gray": (0.6, 0.6, 0.6, 1.0),
}

DEFAULT_GROUP_COLORS: dict[str, str] = {"measured": "green", "planned": "blue", "desired": "red"}
"""Colors of the annotation groups vsplan draws; other groups cycle through :data:`_PALETTE`."""

_PALETTE = ("yellow", "cyan", "magenta", "orange", "white")


def color(value: ColorLike) -> fm.Color:
    """A ``foxglove.messages.Color`` from a name (``"red"``, ...) or RGB(A) floats in [0, 1]."""
    if isinstance(value, str):
        try:
            r, g, b, a = _NAMED_COLORS[value]
        except KeyError:
            raise SchemaError(f"unknown color name {value!r}; known: {', '.join(_NAMED_COLORS)}") from None
    else:
        c = [float(v) for v in value]
        if len(c) == 3:
            c.append(1.0)
        if len(c) != 4 or not all(0.0 <= v <= 1.0 for v in c):
            raise SchemaError(f"color must be RGB or RGBA floats in [0, 1], got {value!r}")
        r, g, b, a = c
    return fm.Color(r=r, g=g, b=b, a=a)


def _points_2d(pts: ArrayLike, what: str) -> NDArray[np.float64]:
    arr = np.asarray(pts, dtype=float)
    if arr.size == 0:
        return np.zeros((0, 2))
    arr = arr.reshape(-1, 2) if arr.ndim == 1 and arr.size % 2 == 0 else arr
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise SchemaError(f"{what}: expected pixel points of shape (N, 2), got {np.shape(pts)}")
    return arr


def image_annotations_msg(
    t_sim_s: float,
    points: Mapping[str, ArrayLike],
    *,
    colors: Mapping[str, ColorLike] | None = None,
    diameter: float = 10.0,
    thickness: float = 2.0,
    lines: Mapping[str, ArrayLike] | None = None,
    labels: bool = True,
    font_size: float = 12.0,
) -> fm.ImageAnnotations:
    """A ``foxglove.ImageAnnotations`` drawing named groups of image points.

    Each group (``"measured"``, ``"planned"``, ``"desired"``, ...) becomes one ``POINTS`` annotation (dots)
    and one circle per point in the group's color, and (``labels``) one text per point, its group's initial
    and index (``m0``, ``p0``, ``d0``, ...). Rows with NaN (lost features) are skipped.

    Parameters
    ----------
    t_sim_s : float
        Simulated time (s).
    points : mapping of str to array_like, shape (N, 2)
        Group name -> pixel coordinates ``(u, v)``.
    colors : mapping of str to color, optional
        Overrides of :data:`DEFAULT_GROUP_COLORS`.
    diameter, thickness : float, optional
        Circle diameter and line thickness (px).
    lines : mapping of str to array_like, shape (M, 2), optional
        Polylines drawn as ``LINE_STRIP`` (e.g. a feature's planned image trajectory).
    labels : bool, optional
        Write each point's label as a ``TextAnnotation``.
    font_size : float, optional
        Label font size (px).
    """
    stamp = timestamp(t_sim_s)
    overrides = dict(colors or {})
    circles: list[fm.CircleAnnotation] = []
    pts_out: list[fm.PointsAnnotation] = []
    texts: list[fm.TextAnnotation] = []
    palette_i = 0

    def group_color(name: str) -> fm.Color:
        nonlocal palette_i
        if name in overrides:
            return color(overrides[name])
        if name in DEFAULT_GROUP_COLORS:
            return color(DEFAULT_GROUP_COLORS[name])
        overrides[name] = _PALETTE[palette_i % len(_PALETTE)]
        palette_i += 1
        return color(overrides[name])

    transparent = fm.Color(r=0.0, g=0.0, b=0.0, a=0.0)
    for name, pts in points.items():
        arr = _points_2d(pts, f"annotation group {name!r}")
        col = group_color(name)
        keep = [(i, float(u), float(v)) for i, (u, v) in enumerate(arr) if math.isfinite(u) and math.isfinite(v)]
        for i, u, v in keep:
            circles.append(fm.CircleAnnotation(
                timestamp=stamp, position=fm.Point2(x=u, y=v), diameter=float(diameter),
                thickness=float(thickness), fill_color=transparent, outline_color=col,
            ))  # fmt: skip
            if labels:
                texts.append(fm.TextAnnotation(
                    timestamp=stamp, position=fm.Point2(x=u + 0.6 * diameter, y=v - 0.6 * diameter),
                    text=f"{name[:1]}{i}", font_size=float(font_size), text_color=col, background_color=transparent,
                ))  # fmt: skip
        pts_out.append(fm.PointsAnnotation(
            timestamp=stamp, type=fm.PointsAnnotationType.Points, points=[fm.Point2(x=u, y=v) for _, u, v in keep],
            outline_color=col, outline_colors=[col for _ in keep], fill_color=col, thickness=float(thickness) * 2.0,
        ))  # fmt: skip
    for name, pts in (lines or {}).items():
        arr = _points_2d(pts, f"annotation line {name!r}")
        col = group_color(name)
        finite = [(float(u), float(v)) for u, v in arr if math.isfinite(u) and math.isfinite(v)]
        pts_out.append(fm.PointsAnnotation(
            timestamp=stamp, type=fm.PointsAnnotationType.LineStrip, points=[fm.Point2(x=u, y=v) for u, v in finite],
            outline_color=col, fill_color=transparent, thickness=float(thickness),
        ))  # fmt: skip
    return fm.ImageAnnotations(timestamp=stamp, circles=circles, points=pts_out, texts=texts)
