"""JSON schemas for vsplan's MCAP channels and builders for their messages.

Every vsplan channel is JSON-encoded (message encoding ``"json"``) and described by a JSON Schema
(schema encoding ``"jsonschema"``). Two families of schemas live in one registry keyed by name:

* Foxglove well-known schemas (``foxglove.CompressedImage``, ``foxglove.CameraCalibration``,
  ``foxglove.ImageAnnotations``, ``foxglove.FrameTransforms``, ``foxglove.PosesInFrame``) with the
  field names and layouts Foxglove expects, so its Image, 3D and Raw Messages panels understand them.
  ``bytes`` fields are base64 strings, times are ``{"sec", "nsec"}`` objects.
* vsplan's own flat records (``vsplan.PlanState``, ...), declared by the stages with
  :func:`define_record_schema` from a compact field specification (see :func:`parse_field_spec`).

Times are *simulated* time in seconds. :func:`time_msg` turns them into Foxglove times and
:func:`time_ns` into the integer nanoseconds used for MCAP ``log_time`` / ``publish_time``.

This module imports neither PyBullet nor anything of planning or control; OpenCV is imported lazily
by the image helpers only.
"""

from __future__ import annotations

import base64
import copy
import json
import math
import re
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

SCHEMA_ENCODING = "jsonschema"
"""MCAP schema encoding of every vsplan schema."""

MESSAGE_ENCODING = "json"
"""MCAP message encoding of every vsplan channel."""

COMPRESSED_IMAGE = "foxglove.CompressedImage"
CAMERA_CALIBRATION = "foxglove.CameraCalibration"
IMAGE_ANNOTATIONS = "foxglove.ImageAnnotations"
FRAME_TRANSFORMS = "foxglove.FrameTransforms"
POSES_IN_FRAME = "foxglove.PosesInFrame"

PLAN_FEATURES = "vsplan.PlanFeatures"
PLAN_STATE = "vsplan.PlanState"
SERVO_STATE = "vsplan.ServoState"
SERVO_OUTCOME = "vsplan.ServoOutcome"
CALIBRATION = "vsplan.Calibration"

POINTS_ANNOTATION_POINTS = 1
POINTS_ANNOTATION_LINE_LOOP = 2
POINTS_ANNOTATION_LINE_STRIP = 3
POINTS_ANNOTATION_LINE_LIST = 4

ColorLike = str | Sequence[float]


class SchemaError(ValueError):
    """A schema that is unknown, conflicting or malformed, or a message that does not fit its schema."""


# --------------------------------------------------------------------------------------------------
# time


def time_ns(t_sim_s: float) -> int:
    """Simulated time in seconds -> integer nanoseconds (rounded to the nearest ns).

    Parameters
    ----------
    t_sim_s : float
        Simulated time (s), finite and >= 0.

    Returns
    -------
    int
        Nanoseconds, suitable for MCAP ``log_time`` and ``publish_time``.
    """
    t = float(t_sim_s)
    if not math.isfinite(t) or t < 0.0:
        raise SchemaError(f"simulated time must be finite and >= 0 s, got {t_sim_s!r}")
    return round(t * 1e9)


def time_msg(t_sim_s: float) -> dict[str, int]:
    """Simulated time in seconds -> Foxglove time ``{"sec": int, "nsec": int}``, ``0 <= nsec < 1e9``."""
    sec, nsec = divmod(time_ns(t_sim_s), 1_000_000_000)
    return {"sec": sec, "nsec": nsec}


def time_from_msg(stamp: Mapping[str, int]) -> float:
    """Foxglove time ``{"sec", "nsec"}`` -> seconds (float)."""
    return int(stamp["sec"]) + int(stamp["nsec"]) * 1e-9


# --------------------------------------------------------------------------------------------------
# Foxglove well-known schemas (field layout as in Foxglove's published JSON schemas)


def _obj(title: str | None, description: str, properties: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    if title is not None:
        out["title"] = title
    out["description"] = description
    out["type"] = "object"
    out["properties"] = properties
    out["required"] = list(properties)
    return out


def _time_schema(description: str) -> dict[str, Any]:
    return {
        "type": "object",
        "title": "time",
        "description": description,
        "properties": {
            "sec": {"type": "integer", "minimum": 0},
            "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
        },
        "required": ["sec", "nsec"],
    }


def _num(description: str) -> dict[str, Any]:
    return {"type": "number", "description": description}


def _str(description: str) -> dict[str, Any]:
    return {"type": "string", "description": description}


def _color_schema(description: str) -> dict[str, Any]:
    return _obj(
        "foxglove.Color",
        description,
        {
            c: _num(f"{name} value between 0 and 1")
            for c, name in zip("rgba", ("Red", "Green", "Blue", "Alpha"), strict=True)
        },
    )


def _point2_schema(description: str) -> dict[str, Any]:
    return _obj(
        "foxglove.Point2",
        description,
        {"x": _num("x coordinate position"), "y": _num("y coordinate position")},
    )


def _vector3_schema(description: str) -> dict[str, Any]:
    return _obj("foxglove.Vector3", description, {k: _num(f"{k} coordinate length") for k in "xyz"})


def _quaternion_schema(description: str) -> dict[str, Any]:
    return _obj("foxglove.Quaternion", description, {k: _num(f"{k} value") for k in "xyzw"})


def _number_array(description: str, n: int | None = None) -> dict[str, Any]:
    out: dict[str, Any] = {"type": "array", "items": {"type": "number"}, "description": description}
    if n is not None:
        out["minItems"] = n
        out["maxItems"] = n
    return out


def _compressed_image_schema() -> dict[str, Any]:
    return _obj(
        COMPRESSED_IMAGE,
        "A compressed image",
        {
            "timestamp": _time_schema("Timestamp of image"),
            "frame_id": _str(
                "Frame of reference for the image. The origin of the frame is the optical center of the "
                "camera. +x points to the right in the image, +y points down, and +z points into the plane "
                "of the image."
            ),
            "data": {"type": "string", "contentEncoding": "base64", "description": "Compressed image data"},
            "format": _str("Image format: jpeg, png or webp"),
        },
    )


def _camera_calibration_schema() -> dict[str, Any]:
    return _obj(
        CAMERA_CALIBRATION,
        "Camera calibration parameters",
        {
            "timestamp": _time_schema("Timestamp of calibration data"),
            "frame_id": _str("Frame of reference for the camera (optical frame: x right, y down, z forward)"),
            "width": {"type": "integer", "minimum": 0, "description": "Image width"},
            "height": {"type": "integer", "minimum": 0, "description": "Image height"},
            "distortion_model": _str("Name of distortion model: plumb_bob or rational_polynomial"),
            "D": _number_array("Distortion parameters"),
            "K": _number_array("Intrinsic camera matrix (3x3 row-major matrix)", 9),
            "R": _number_array("Rectification matrix (stereo cameras only, 3x3 row-major matrix)", 9),
            "P": _number_array("Projection/camera matrix (3x4 row-major matrix)", 12),
        },
    )


def _image_annotations_schema() -> dict[str, Any]:
    circle = _obj(
        "foxglove.CircleAnnotation",
        "A circle annotation on a 2D image",
        {
            "timestamp": _time_schema("Timestamp of circle"),
            "position": _point2_schema("Center of the circle in 2D image coordinates (pixels)"),
            "diameter": _num("Circle diameter in pixels"),
            "thickness": _num("Line thickness in pixels"),
            "fill_color": _color_schema("Fill color"),
            "outline_color": _color_schema("Outline color"),
        },
    )
    points = _obj(
        "foxglove.PointsAnnotation",
        "An array of points on a 2D image",
        {
            "timestamp": _time_schema("Timestamp of annotation"),
            "type": {
                "title": "foxglove.PointsAnnotationType",
                "description": "Type of points annotation to draw",
                "oneOf": [
                    {"title": "UNKNOWN", "const": 0},
                    {"title": "POINTS", "const": POINTS_ANNOTATION_POINTS},
                    {"title": "LINE_LOOP", "const": POINTS_ANNOTATION_LINE_LOOP},
                    {"title": "LINE_STRIP", "const": POINTS_ANNOTATION_LINE_STRIP},
                    {"title": "LINE_LIST", "const": POINTS_ANNOTATION_LINE_LIST},
                ],
            },
            "points": {
                "type": "array",
                "items": _point2_schema("A point representing a position in 2D space"),
                "description": "Points in 2D image coordinates (pixels)",
            },
            "outline_color": _color_schema("Outline color"),
            "outline_colors": {
                "type": "array",
                "items": _color_schema("A color in RGBA format"),
                "description": "Per-point colors, if `type` is `POINTS`, or per-segment stroke colors, if "
                "`type` is `LINE_LIST`.",
            },
            "fill_color": _color_schema("Fill color"),
            "thickness": _num("Stroke thickness in pixels"),
        },
    )
    label = _obj(
        "foxglove.TextAnnotation",
        "A text label on a 2D image",
        {
            "timestamp": _time_schema("Timestamp of annotation"),
            "position": _point2_schema("Bottom-left origin of the text label in 2D image coordinates (pixels)"),
            "text": _str("Text to display"),
            "font_size": _num("Font size in pixels"),
            "text_color": _color_schema("Text color"),
            "background_color": _color_schema("Background fill color"),
        },
    )
    return _obj(
        IMAGE_ANNOTATIONS,
        "Array of annotations for a 2D image",
        {
            "circles": {"type": "array", "items": circle, "description": "Circle annotations"},
            "points": {"type": "array", "items": points, "description": "Points annotations"},
            "labels": {"type": "array", "items": label, "description": "Text annotations"},
        },
    )


def _frame_transforms_schema() -> dict[str, Any]:
    transform = _obj(
        "foxglove.FrameTransform",
        "A transform between two reference frames in 3D space",
        {
            "timestamp": _time_schema("Timestamp of transform"),
            "parent_frame_id": _str("Name of the parent frame"),
            "child_frame_id": _str("Name of the child frame"),
            "translation": _vector3_schema("Translation component of the transform"),
            "rotation": _quaternion_schema("Rotation component of the transform"),
        },
    )
    return _obj(
        FRAME_TRANSFORMS,
        "An array of FrameTransform messages",
        {"transforms": {"type": "array", "items": transform, "description": "Array of transforms"}},
    )


def _pose_schema(description: str) -> dict[str, Any]:
    return _obj(
        "foxglove.Pose",
        description,
        {
            "position": _vector3_schema("Point denoting position in 3D space"),
            "orientation": _quaternion_schema("Quaternion denoting orientation in 3D space"),
        },
    )


def _poses_in_frame_schema() -> dict[str, Any]:
    return _obj(
        POSES_IN_FRAME,
        "An array of timestamped poses for an object or reference frame in 3D space",
        {
            "timestamp": _time_schema("Timestamp of pose"),
            "frame_id": _str("Frame of reference for pose position and orientation"),
            "poses": {
                "type": "array",
                "items": _pose_schema("A position and orientation for an object or reference frame in 3D space"),
                "description": "Poses in 3D space",
            },
        },
    )


FOXGLOVE_SCHEMA_NAMES: tuple[str, ...] = (
    COMPRESSED_IMAGE,
    CAMERA_CALIBRATION,
    IMAGE_ANNOTATIONS,
    FRAME_TRANSFORMS,
    POSES_IN_FRAME,
)

_REGISTRY: dict[str, dict[str, Any]] = {
    COMPRESSED_IMAGE: _compressed_image_schema(),
    CAMERA_CALIBRATION: _camera_calibration_schema(),
    IMAGE_ANNOTATIONS: _image_annotations_schema(),
    FRAME_TRANSFORMS: _frame_transforms_schema(),
    POSES_IN_FRAME: _poses_in_frame_schema(),
}

# name -> parsed field specs, for schemas made by define_record_schema
_RECORDS: dict[str, dict[str, FieldSpec]] = {}


# --------------------------------------------------------------------------------------------------
# registry


def schema_names() -> list[str]:
    """Names of all registered schemas (Foxglove ones first, then in registration order)."""
    return list(_REGISTRY)


def get_schema(name: str) -> dict[str, Any]:
    """A deep copy of the registered JSON schema ``name``.

    Raises
    ------
    SchemaError
        If no schema of that name is registered.
    """
    try:
        return copy.deepcopy(_REGISTRY[name])
    except KeyError:
        raise SchemaError(
            f"unknown schema {name!r}; registered: {', '.join(_REGISTRY)} "
            "(declare vsplan records with define_record_schema)"
        ) from None


def schema_bytes(name: str) -> bytes:
    """The registered schema ``name`` serialized as UTF-8 JSON (the MCAP Schema record's data)."""
    return json.dumps(_REGISTRY[name] if name in _REGISTRY else get_schema(name), sort_keys=True).encode()


def register_schema(name: str, schema: Mapping[str, Any]) -> None:
    """Register an arbitrary JSON schema under ``name``.

    Registering the same name again with an identical schema is a no-op; with a different schema
    it is an error (two stages must not disagree on what a name means).

    Parameters
    ----------
    name : str
        Schema name as written to the MCAP Schema record, e.g. ``"vsplan.PlanState"``.
    schema : mapping
        A JSON schema of ``"type": "object"``.
    """
    if not isinstance(name, str) or not name:
        raise SchemaError(f"schema name must be a non-empty string, got {name!r}")
    schema = copy.deepcopy(dict(schema))
    if schema.get("type") != "object":
        raise SchemaError(f"schema {name!r}: top-level type must be 'object', got {schema.get('type')!r}")
    try:
        json.dumps(schema)
    except (TypeError, ValueError) as exc:
        raise SchemaError(f"schema {name!r} is not JSON-serializable: {exc}") from exc
    old = _REGISTRY.get(name)
    if old is not None:
        if old != schema:
            raise SchemaError(f"schema {name!r} is already registered with a different definition")
        return
    _REGISTRY[name] = schema


def is_record_schema(name: str) -> bool:
    """True if ``name`` was declared with :func:`define_record_schema`."""
    return name in _RECORDS


# --------------------------------------------------------------------------------------------------
# flat vsplan records

_SPEC_RE = re.compile(r"^(number|integer|string|boolean)((?:\[\d*\])*)$")
_DIM_RE = re.compile(r"\[(\d*)\]")

SPEC_KEYWORD = "x-vsplan-spec"
"""Schema keyword (ignored by Foxglove and JSON-schema validators) holding a record field's spec."""


@dataclass(frozen=True)
class FieldSpec:
    """A parsed field specification of a flat record.

    Attributes
    ----------
    base : str
        ``"number"``, ``"integer"``, ``"string"`` or ``"boolean"``.
    shape : tuple of (int or None)
        Array dimensions, outermost first; ``None`` (only allowed first) is a free length;
        ``()`` is a scalar.
    """

    base: str
    shape: tuple[int | None, ...]

    def __str__(self) -> str:
        return self.base + "".join(f"[{'' if d is None else d}]" for d in self.shape)

    @property
    def inner_size(self) -> int:
        """Number of values per entry of the first dimension (1 for scalars and 1-D arrays)."""
        n = 1
        for d in self.shape[1:]:
            n *= int(d)  # type: ignore[arg-type]  # only the first dim may be None
        return n

    @property
    def size(self) -> int | None:
        """Total number of values, None if the first dimension is free."""
        if not self.shape:
            return 1
        return None if self.shape[0] is None else self.shape[0] * self.inner_size


def parse_field_spec(spec: str) -> FieldSpec:
    """Parse a field specification string.

    The grammar is ``BASE DIMS`` with ``BASE`` one of ``number`` (float; NaN/inf are stored as JSON
    ``null``), ``integer``, ``string``, ``boolean`` and ``DIMS`` zero or more ``[N]`` (fixed length),
    outermost first; the first dimension may be ``[]`` (any length). Examples: ``"number"``,
    ``"integer"``, ``"number[6]"`` (a 6-vector), ``"number[3][3]"`` (a 3x3 matrix),
    ``"number[][2]"`` (N image points), ``"string[]"``.

    Arrays of two or more dimensions are stored flattened in row-major (C) order, because
    Foxglove's JSON-schema support has no arrays of arrays; the spec is kept in the schema
    (keyword ``x-vsplan-spec``) so that :meth:`vsplan.logging.reader.McapLog.array` can restore
    the shape.

    Parameters
    ----------
    spec : str

    Returns
    -------
    FieldSpec
    """
    if not isinstance(spec, str):
        raise SchemaError(f"field spec must be a string, got {spec!r}")
    m = _SPEC_RE.match(spec.replace(" ", ""))
    if m is None:
        raise SchemaError(f"bad field spec {spec!r}: expected number|integer|string|boolean followed by [N] or [] dims")
    dims = tuple(int(d) if d else None for d in _DIM_RE.findall(m.group(2)))
    if any(d is None for d in dims[1:]):
        raise SchemaError(f"bad field spec {spec!r}: only the first dimension may be free ([])")
    if any(d == 0 for d in dims):
        raise SchemaError(f"bad field spec {spec!r}: dimensions must be > 0")
    return FieldSpec(m.group(1), dims)


def _field_json_schema(spec: FieldSpec) -> dict[str, Any]:
    """JSON schema of one record field, in the subset Foxglove understands (no null, no nested arrays)."""
    if not spec.shape:
        out: dict[str, Any] = {"type": spec.base}
        desc = f"{spec}" + (" (null stands for NaN)" if spec.base == "number" else "")
    else:
        out = {"type": "array", "items": {"type": spec.base}}
        if spec.size is not None:
            out["minItems"] = out["maxItems"] = spec.size
        desc = f"{spec}" + (", flattened in row-major order" if len(spec.shape) > 1 else "")
        desc += " (null stands for NaN)" if spec.base == "number" else ""
    out["description"] = desc
    out[SPEC_KEYWORD] = str(spec)
    return out


def define_record_schema(name: str, fields: Mapping[str, str], description: str = "") -> dict[str, Any]:
    """Declare (and register) the schema of a flat vsplan record.

    Every record also has a ``timestamp`` field (Foxglove time of the simulated time), filled in by
    :meth:`vsplan.logging.writer.McapLogWriter.write` when the message lacks it. All fields are
    required and no other field is allowed. Number fields hold ``null`` where the value was NaN
    or infinite (JSON has no NaN; the schema still says ``"number"``, the only form Foxglove
    accepts).

    Parameters
    ----------
    name : str
        Schema name, conventionally ``"vsplan.<Name>"`` (e.g. :data:`PLAN_STATE`).
    fields : mapping of str to str
        Field name -> field specification (see :func:`parse_field_spec`), in display order.
    description : str, optional
        Free text stored in the schema.

    Returns
    -------
    dict
        The JSON schema (a copy).

    Raises
    ------
    SchemaError
        Bad field names or specs, or ``name`` already registered with other fields.
    """
    if not fields:
        raise SchemaError(f"record schema {name!r} needs at least one field")
    parsed: dict[str, FieldSpec] = {}
    for fname, spec in fields.items():
        if not isinstance(fname, str) or not re.match(r"^[A-Za-z_][A-Za-z0-9_]*$", fname):
            raise SchemaError(f"record schema {name!r}: bad field name {fname!r} (use identifiers)")
        if fname == "timestamp":
            raise SchemaError(f"record schema {name!r}: 'timestamp' is reserved (it is always present)")
        parsed[fname] = parse_field_spec(spec)
    properties: dict[str, Any] = {"timestamp": _time_schema("Simulated time of the record")}
    for fname, fspec in parsed.items():
        properties[fname] = _field_json_schema(fspec)
    schema = {
        "title": name,
        "description": description or f"vsplan flat record {name}",
        "type": "object",
        "properties": properties,
        "required": list(properties),
        "additionalProperties": False,
    }
    old = _RECORDS.get(name)
    if old is not None and old != parsed:
        raise SchemaError(
            f"record schema {name!r} is already defined with fields "
            f"{ {k: str(v) for k, v in old.items()} }, not { {k: str(v) for k, v in parsed.items()} }"
        )
    register_schema(name, schema)
    _RECORDS[name] = parsed
    return copy.deepcopy(schema)


def record_fields(name: str) -> dict[str, str]:
    """The field specifications of record schema ``name`` (without ``timestamp``)."""
    if name not in _RECORDS:
        raise SchemaError(f"{name!r} is not a record schema declared with define_record_schema")
    return {k: str(v) for k, v in _RECORDS[name].items()}


def field_specs_of_schema(schema: Mapping[str, Any]) -> dict[str, FieldSpec]:
    """Field specs stored in a record schema's JSON (e.g. read back from a file), by field name."""
    out: dict[str, FieldSpec] = {}
    for fname, prop in schema.get("properties", {}).items():
        if isinstance(prop, Mapping) and isinstance(prop.get(SPEC_KEYWORD), str):
            out[fname] = parse_field_spec(prop[SPEC_KEYWORD])
    return out


def record_fields_from_example(example: Mapping[str, Any]) -> dict[str, str]:
    """Infer field specifications from an example record (fixed lengths taken from the example).

    Parameters
    ----------
    example : mapping
        Field name -> Python/numpy scalar, string, or (nested) array.

    Returns
    -------
    dict of str to str
        Suitable for :func:`define_record_schema`. Change the first dim to ``[]`` where the
        length varies.
    """
    out: dict[str, str] = {}
    for key, value in example.items():
        if key == "timestamp":
            continue
        if isinstance(value, str):
            out[key] = "string"
            continue
        arr = np.asarray(value)
        if arr.dtype.kind == "b":
            base = "boolean"
        elif arr.dtype.kind in "iu":
            base = "integer"
        elif arr.dtype.kind == "f":
            base = "number"
        elif arr.dtype.kind == "U":
            base = "string"
        else:
            raise SchemaError(f"field {key!r}: cannot infer a spec from {type(value).__name__} {value!r}")
        out[key] = base + "".join(f"[{d}]" for d in arr.shape)
    return out


def _check_scalar(path: str, spec: FieldSpec, value: Any) -> None:
    if spec.base == "number":
        ok = value is None or (isinstance(value, int | float) and not isinstance(value, bool))
    elif spec.base == "integer":
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif spec.base == "string":
        ok = isinstance(value, str)
    else:
        ok = isinstance(value, bool)
    if not ok:
        raise SchemaError(f"{path}: expected {spec.base} for spec {spec}, got {value!r}")


def _flatten_nested(path: str, spec: FieldSpec, value: Any, depth: int, out: list[Any]) -> None:
    if depth == len(spec.shape):
        _check_scalar(path, spec, value)
        out.append(value)
        return
    if not isinstance(value, list):
        raise SchemaError(f"{path}: expected an array at dim {depth} for spec {spec}, got {type(value).__name__}")
    want = spec.shape[depth]
    if want is not None and len(value) != want:
        raise SchemaError(f"{path}: expected length {want} at dim {depth} for spec {spec}, got {len(value)}")
    for i, v in enumerate(value):
        _flatten_nested(f"{path}[{i}]", spec, v, depth + 1, out)


def normalize_field(path: str, spec: FieldSpec, value: Any) -> Any:
    """Check one JSON-ready field value against ``spec``; return its stored form.

    Scalars are returned as they are; arrays as flat lists (row-major). A multi-dimensional field
    may be given nested (``[[u, v], ...]``) or already flat (length a multiple of the inner size).

    Raises
    ------
    SchemaError
        Wrong type or shape; the message names ``path``.
    """
    if not spec.shape:
        _check_scalar(path, spec, value)
        return value
    if not isinstance(value, list):
        raise SchemaError(f"{path}: expected an array for spec {spec}, got {type(value).__name__}")
    if len(spec.shape) > 1 and all(not isinstance(v, list) for v in value):
        size, inner = spec.size, spec.inner_size
        if (size is not None and len(value) != size) or (size is None and len(value) % inner):
            raise SchemaError(f"{path}: flat array of length {len(value)} does not fit spec {spec}")
        for i, v in enumerate(value):
            _check_scalar(f"{path}[{i}]", spec, v)
        return list(value)
    out: list[Any] = []
    _flatten_nested(path, spec, value, 0, out)
    return out


def normalize_record(name: str, message: Mapping[str, Any]) -> dict[str, Any]:
    """Check a JSON-ready record (after :func:`to_jsonable`) against record schema ``name`` and
    return its stored form (multi-dimensional arrays flattened row-major).

    Raises
    ------
    SchemaError
        Missing or unexpected fields, wrong types or array lengths; the message names the field.
    """
    fields = _RECORDS.get(name)
    if fields is None:
        raise SchemaError(f"{name!r} is not a record schema declared with define_record_schema")
    keys = set(message)
    missing = [k for k in ("timestamp", *fields) if k not in keys]
    extra = sorted(keys - set(fields) - {"timestamp"})
    if missing or extra:
        raise SchemaError(f"record {name}: missing fields {missing}, unexpected fields {extra}")
    out: dict[str, Any] = {"timestamp": message["timestamp"]}
    for fname, spec in fields.items():
        out[fname] = normalize_field(f"{name}.{fname}", spec, message[fname])
    return out


def record_msg(name: str, t_sim_s: float, values: Mapping[str, Any]) -> dict[str, Any]:
    """Build a checked record of schema ``name`` in its stored (JSON-ready, flattened) form.

    Parameters
    ----------
    name : str
        A schema declared with :func:`define_record_schema`.
    t_sim_s : float
        Simulated time (s) -> ``timestamp``.
    values : mapping
        Field values; numpy arrays and scalars are converted, NaN/inf become ``null``.

    Returns
    -------
    dict
    """
    msg = {"timestamp": time_msg(t_sim_s), **to_jsonable(dict(values), nan_to_null=True)}
    return normalize_record(name, msg)


def check_required_keys(name: str, message: Mapping[str, Any]) -> None:
    """Cheap top-level check: every ``required`` key of schema ``name`` is present (and no extra key
    where the schema forbids additional properties)."""
    schema = _REGISTRY.get(name)
    if schema is None:
        get_schema(name)  # raises the informative SchemaError
        return
    missing = [k for k in schema.get("required", ()) if k not in message]
    if missing:
        raise SchemaError(f"message for {name} lacks required fields {missing}")
    if schema.get("additionalProperties") is False:
        extra = sorted(set(message) - set(schema.get("properties", {})))
        if extra:
            raise SchemaError(f"message for {name} has unexpected fields {extra}")


# --------------------------------------------------------------------------------------------------
# JSON conversion


def _clean_floats(obj: Any, nan_to_null: bool) -> Any:
    if isinstance(obj, float):
        if math.isfinite(obj):
            return obj
        if nan_to_null:
            return None
        raise SchemaError(f"non-finite number {obj!r} in a message whose schema does not allow null")
    if isinstance(obj, list):
        return [_clean_floats(v, nan_to_null) for v in obj]
    return obj


def to_jsonable(obj: Any, nan_to_null: bool = False) -> Any:
    """Recursively convert numpy arrays/scalars and tuples to JSON-ready Python objects.

    Parameters
    ----------
    obj : Any
        Dicts (string keys), lists, tuples, numpy arrays and scalars, Python scalars, None.
    nan_to_null : bool, optional
        Map NaN and +-inf to ``None`` (JSON ``null``). If False (the default), a non-finite float
        raises :class:`SchemaError` (JSON has no NaN, and Foxglove's schemas do not allow null).

    Returns
    -------
    Any
    """
    if isinstance(obj, dict):
        out = {}
        for k, v in obj.items():
            if not isinstance(k, str):
                raise SchemaError(f"message keys must be strings, got {k!r}")
            out[k] = to_jsonable(v, nan_to_null)
        return out
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind == "f":
            if np.all(np.isfinite(obj)):
                return obj.tolist()
            return _clean_floats(obj.tolist(), nan_to_null)
        if obj.dtype.kind in "biuU":
            return obj.tolist()
        return [to_jsonable(v, nan_to_null) for v in obj.tolist()]
    if isinstance(obj, list | tuple):
        return [to_jsonable(v, nan_to_null) for v in obj]
    if isinstance(obj, np.generic):
        return to_jsonable(obj.item(), nan_to_null)
    if isinstance(obj, float):
        return _clean_floats(obj, nan_to_null)
    if obj is None or isinstance(obj, bool | int | str):
        return obj
    raise SchemaError(f"cannot encode {type(obj).__name__} {obj!r} as JSON")


def encode_message(message: Mapping[str, Any], nan_to_null: bool = False) -> bytes:
    """Encode a message as compact UTF-8 JSON (strict: no NaN); see :func:`to_jsonable`."""
    return json.dumps(to_jsonable(dict(message), nan_to_null), separators=(",", ":"), allow_nan=False).encode()


# --------------------------------------------------------------------------------------------------
# geometry helpers (kept local so that logging depends on nothing else in vsplan)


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
    """Rotation matrix -> unit quaternion ``(x, y, z, w)`` with ``w >= 0`` (Shepperd's method).

    Parameters
    ----------
    R : array_like, shape (3, 3)
        A rotation matrix.

    Returns
    -------
    tuple of float
        ``(x, y, z, w)``.
    """
    m = np.asarray(R, dtype=float)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        w, x, y, z = 0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        w, x, y, z = (m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        w, x, y, z = (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s
    else:
        s = 2.0 * math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        w, x, y, z = (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s
    n = math.sqrt(w * w + x * x + y * y + z * z)
    sign = -1.0 if w < 0.0 else 1.0
    return (sign * x / n, sign * y / n, sign * z / n, sign * w / n)


def _pose_fields(T: NDArray[np.float64]) -> tuple[dict[str, float], dict[str, float]]:
    x, y, z, w = rotation_to_quaternion(T[:3, :3])
    t = T[:3, 3]
    return {"x": float(t[0]), "y": float(t[1]), "z": float(t[2])}, {"x": x, "y": y, "z": z, "w": w}


# --------------------------------------------------------------------------------------------------
# Foxglove message builders


def compressed_image_msg(
    t_sim_s: float, frame_id: str, image: ArrayLike, *, fmt: str = "jpeg", quality: int = 90
) -> dict[str, Any]:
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
        Compression format.
    quality : int, optional
        JPEG quality 0..100.

    Returns
    -------
    dict
        ``{"timestamp", "frame_id", "data" (base64 str), "format"}``.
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
    return {
        "timestamp": time_msg(t_sim_s),
        "frame_id": str(frame_id),
        "data": base64.b64encode(buf.tobytes()).decode("ascii"),
        "format": fmt,
    }


def decode_compressed_image(message: Mapping[str, Any]) -> NDArray[np.uint8]:
    """Decode a ``foxglove.CompressedImage`` message back to an RGB uint8 array, shape (H, W, 3)."""
    import cv2

    raw = np.frombuffer(base64.b64decode(message["data"]), dtype=np.uint8)
    img = cv2.imdecode(raw, cv2.IMREAD_COLOR)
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
) -> dict[str, Any]:
    """A ``foxglove.CameraCalibration`` for a monocular pinhole camera.

    Parameters
    ----------
    t_sim_s : float
        Simulated time (s).
    frame_id : str
        Camera optical frame.
    K : array_like, shape (3, 3)
        Intrinsic matrix.
    width, height : int
        Image size in pixels.
    D : array_like, optional
        Distortion coefficients; default five zeros (no distortion, ``plumb_bob``).
    distortion_model : str, optional
    R : array_like, shape (3, 3), optional
        Rectification matrix; default identity.
    P : array_like, shape (3, 4), optional
        Projection matrix; default ``[K | 0]``.

    Returns
    -------
    dict
    """
    Km = np.asarray(K, dtype=float)
    if Km.shape != (3, 3) or not np.all(np.isfinite(Km)):
        raise SchemaError(f"K must be a finite 3x3 matrix, got shape {Km.shape}")
    Rm = np.eye(3) if R is None else np.asarray(R, dtype=float)
    Pm = np.hstack([Km, np.zeros((3, 1))]) if P is None else np.asarray(P, dtype=float)
    Dv = np.zeros(5) if D is None else np.asarray(D, dtype=float).reshape(-1)
    if Rm.shape != (3, 3) or Pm.shape != (3, 4):
        raise SchemaError(f"R must be 3x3 and P 3x4, got {Rm.shape} and {Pm.shape}")
    if int(width) <= 0 or int(height) <= 0:
        raise SchemaError(f"image size must be positive, got {width}x{height}")
    return {
        "timestamp": time_msg(t_sim_s),
        "frame_id": str(frame_id),
        "width": int(width),
        "height": int(height),
        "distortion_model": str(distortion_model),
        "D": to_jsonable(Dv),
        "K": to_jsonable(Km.reshape(-1)),
        "R": to_jsonable(Rm.reshape(-1)),
        "P": to_jsonable(Pm.reshape(-1)),
    }


def frame_transforms_msg(t_sim_s: float, transforms: Iterable[tuple[str, str, ArrayLike]]) -> dict[str, Any]:
    """A ``foxglove.FrameTransforms`` from ``(parent_frame_id, child_frame_id, T_parent_child)`` triples.

    Parameters
    ----------
    t_sim_s : float
        Simulated time (s).
    transforms : iterable of (str, str, array_like)
        ``T_parent_child`` is the 4x4 pose of the child frame expressed in the parent frame.

    Returns
    -------
    dict
    """
    stamp = time_msg(t_sim_s)
    out = []
    for parent, child, T in transforms:
        translation, rotation = _pose_fields(_as_pose(T, f"transform {parent}->{child}"))
        out.append(
            {
                "timestamp": dict(stamp),
                "parent_frame_id": str(parent),
                "child_frame_id": str(child),
                "translation": translation,
                "rotation": rotation,
            }
        )
    return {"transforms": out}


def poses_in_frame_msg(t_sim_s: float, frame_id: str, poses: Iterable[ArrayLike]) -> dict[str, Any]:
    """A ``foxglove.PosesInFrame`` (e.g. a planned camera trajectory) from 4x4 poses in ``frame_id``."""
    out = []
    for i, T in enumerate(poses):
        position, orientation = _pose_fields(_as_pose(T, f"pose {i}"))
        out.append({"position": position, "orientation": orientation})
    return {"timestamp": time_msg(t_sim_s), "frame_id": str(frame_id), "poses": out}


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
}

DEFAULT_GROUP_COLORS: dict[str, str] = {"measured": "green", "planned": "blue", "desired": "red"}
"""Colors of the annotation groups vsplan draws; other groups cycle through :data:`_PALETTE`."""

_PALETTE = ("yellow", "cyan", "magenta", "orange", "white")


def color_msg(color: ColorLike) -> dict[str, float]:
    """A ``foxglove.Color`` from a name (``"red"``, ...) or an RGB(A) tuple of floats in [0, 1]."""
    if isinstance(color, str):
        try:
            r, g, b, a = _NAMED_COLORS[color]
        except KeyError:
            raise SchemaError(f"unknown color name {color!r}; known: {', '.join(_NAMED_COLORS)}") from None
    else:
        c = [float(v) for v in color]
        if len(c) == 3:
            c.append(1.0)
        if len(c) != 4 or not all(0.0 <= v <= 1.0 for v in c):
            raise SchemaError(f"color must be RGB or RGBA floats in [0, 1], got {color!r}")
        r, g, b, a = c
    return {"r": r, "g": g, "b": b, "a": a}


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
    labels: bool = False,
    font_size: float = 12.0,
) -> dict[str, Any]:
    """A ``foxglove.ImageAnnotations`` drawing named groups of image points.

    Each group (e.g. ``"measured"``, ``"planned"``, ``"desired"``) becomes one ``POINTS``
    points-annotation (dots) plus one circle (ring) per point, in the group's color. Rows with NaN
    (lost features) are skipped.

    Parameters
    ----------
    t_sim_s : float
        Simulated time (s).
    points : mapping of str to array_like, shape (N, 2)
        Group name -> pixel coordinates ``(u, v)``.
    colors : mapping of str to color, optional
        Overrides of :data:`DEFAULT_GROUP_COLORS`.
    diameter : float, optional
        Circle diameter in pixels.
    thickness : float, optional
        Circle line and dot thickness in pixels.
    lines : mapping of str to array_like, shape (M, 2), optional
        Polylines drawn as ``LINE_STRIP`` (e.g. the planned image trajectory of a feature); the
        color is looked up by name as for ``points``.
    labels : bool, optional
        Also write each point's index next to it as a text label.
    font_size : float, optional
        Label font size in pixels.

    Returns
    -------
    dict
        ``{"circles": [...], "points": [...], "labels": [...]}``.
    """
    stamp = time_msg(t_sim_s)
    overrides = dict(colors or {})
    circles: list[dict[str, Any]] = []
    pts_out: list[dict[str, Any]] = []
    texts: list[dict[str, Any]] = []
    palette_i = 0

    def group_color(name: str) -> dict[str, float]:
        nonlocal palette_i
        if name in overrides:
            return color_msg(overrides[name])
        if name in DEFAULT_GROUP_COLORS:
            return color_msg(DEFAULT_GROUP_COLORS[name])
        overrides[name] = _PALETTE[palette_i % len(_PALETTE)]
        palette_i += 1
        return color_msg(overrides[name])

    transparent = {"r": 0.0, "g": 0.0, "b": 0.0, "a": 0.0}
    for name, pts in points.items():
        arr = _points_2d(pts, f"annotation group {name!r}")
        color = group_color(name)
        keep = [(i, float(u), float(v)) for i, (u, v) in enumerate(arr) if math.isfinite(u) and math.isfinite(v)]
        for i, u, v in keep:
            circles.append(
                {
                    "timestamp": dict(stamp),
                    "position": {"x": u, "y": v},
                    "diameter": float(diameter),
                    "thickness": float(thickness),
                    "fill_color": dict(transparent),
                    "outline_color": dict(color),
                }
            )
            if labels:
                texts.append(
                    {
                        "timestamp": dict(stamp),
                        "position": {"x": u + 0.6 * diameter, "y": v - 0.6 * diameter},
                        "text": f"{name[:1]}{i}",
                        "font_size": float(font_size),
                        "text_color": dict(color),
                        "background_color": dict(transparent),
                    }
                )
        pts_out.append(
            {
                "timestamp": dict(stamp),
                "type": POINTS_ANNOTATION_POINTS,
                "points": [{"x": u, "y": v} for _, u, v in keep],
                "outline_color": dict(color),
                "outline_colors": [dict(color) for _ in keep],
                "fill_color": dict(color),
                "thickness": float(thickness) * 2.0,
            }
        )
    for name, pts in (lines or {}).items():
        arr = _points_2d(pts, f"annotation line {name!r}")
        color = group_color(name)
        finite = [(float(u), float(v)) for u, v in arr if math.isfinite(u) and math.isfinite(v)]
        pts_out.append(
            {
                "timestamp": dict(stamp),
                "type": POINTS_ANNOTATION_LINE_STRIP,
                "points": [{"x": u, "y": v} for u, v in finite],
                "outline_color": dict(color),
                "outline_colors": [],
                "fill_color": dict(transparent),
                "thickness": float(thickness),
            }
        )
    return {"circles": circles, "points": pts_out, "labels": texts}
