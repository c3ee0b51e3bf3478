"""Schemas and message builders of vsplan.logging (no file I/O)."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from vsplan.logging import schemas as sch

try:
    import jsonschema
except ImportError:  # pragma: no cover - the small validator below is used instead
    jsonschema = None

_TYPES = {
    "object": dict,
    "array": list,
    "string": str,
    "integer": int,
    "number": (int, float),
    "boolean": bool,
    "null": type(None),
}


def _mini_validate(value: object, schema: dict, path: str = "$") -> None:
    """The JSON-schema subset used by vsplan, for machines without the jsonschema package."""
    if "oneOf" in schema:
        matches = [s for s in schema["oneOf"] if "const" in s and s["const"] == value]
        assert len(matches) == 1, f"{path}: {value!r} matches {len(matches)} of oneOf"
        return
    types = schema.get("type")
    if types is not None:
        types = types if isinstance(types, list) else [types]
        ok = any(
            isinstance(value, _TYPES[t]) and not (t in ("integer", "number") and isinstance(value, bool)) for t in types
        )
        assert ok, f"{path}: {value!r} is not {types}"
    if "minimum" in schema:
        assert value >= schema["minimum"], path
    if "maximum" in schema:
        assert value <= schema["maximum"], path
    if isinstance(value, dict):
        props = schema.get("properties", {})
        for key in schema.get("required", []):
            assert key in value, f"{path}: missing {key}"
        if schema.get("additionalProperties") is False:
            assert set(value) <= set(props), f"{path}: extra keys {set(value) - set(props)}"
        for key, sub in props.items():
            if key in value:
                _mini_validate(value[key], sub, f"{path}.{key}")
    if isinstance(value, list):
        assert len(value) >= schema.get("minItems", 0), path
        assert len(value) <= schema.get("maxItems", len(value)), path
        for i, v in enumerate(value):
            _mini_validate(v, schema.get("items", {}), f"{path}[{i}]")


def validate_message(schema_name: str, msg: dict) -> None:
    """Validate ``msg`` (after the JSON round trip the writer does) against its registered schema."""
    schema = sch.get_schema(schema_name)
    value = json.loads(sch.encode_message(msg, nan_to_null=sch.is_record_schema(schema_name)))
    if jsonschema is not None:
        jsonschema.Draft202012Validator.check_schema(schema)
        jsonschema.validate(value, schema)
    _mini_validate(value, schema)


_validate = validate_message


def test_validators_reject_bad_messages() -> None:
    msg = sch.camera_calibration_msg(0.0, "cam", np.eye(3), 4, 3)
    for bad in ({**msg, "K": [1.0] * 8}, {k: v for k, v in msg.items() if k != "frame_id"}, {**msg, "width": "4"}):
        with pytest.raises(AssertionError):
            _mini_validate(json.loads(json.dumps(bad)), sch.get_schema(sch.CAMERA_CALIBRATION))
        if jsonschema is not None:
            with pytest.raises(jsonschema.ValidationError):
                jsonschema.validate(json.loads(json.dumps(bad)), sch.get_schema(sch.CAMERA_CALIBRATION))


def _rot(axis: np.ndarray, angle: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def _quat_to_matrix(q: dict) -> np.ndarray:
    x, y, z, w = q["x"], q["y"], q["z"], q["w"]
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def test_time_conversion_rounds_and_carries() -> None:
    assert sch.time_msg(0.0) == {"sec": 0, "nsec": 0}
    assert sch.time_msg(1.5) == {"sec": 1, "nsec": 500_000_000}
    assert sch.time_msg(0.04 * 3) == {"sec": 0, "nsec": 120_000_000}
    assert sch.time_msg(2.9999999999) == {"sec": 3, "nsec": 0}  # rounds to the ns, carries into sec
    assert sch.time_ns(12.345678901) == 12_345_678_901
    assert sch.time_from_msg(sch.time_msg(7.25)) == pytest.approx(7.25)
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(sch.SchemaError):
            sch.time_ns(bad)


def test_foxglove_schema_names_and_layouts() -> None:
    expected = {
        "foxglove.CompressedImage": {"timestamp", "frame_id", "data", "format"},
        "foxglove.CameraCalibration": {
            "timestamp",
            "frame_id",
            "width",
            "height",
            "distortion_model",
            "D",
            "K",
            "R",
            "P",
        },
        "foxglove.ImageAnnotations": {"circles", "points", "labels"},
        "foxglove.FrameTransforms": {"transforms"},
        "foxglove.PosesInFrame": {"timestamp", "frame_id", "poses"},
    }
    for name, fields in expected.items():
        schema = sch.get_schema(name)
        assert schema["title"] == name
        assert set(schema["properties"]) == fields
    img = sch.get_schema(sch.COMPRESSED_IMAGE)["properties"]
    assert img["data"] == {"type": "string", "contentEncoding": "base64", "description": "Compressed image data"}
    assert set(img["timestamp"]["properties"]) == {"sec", "nsec"}
    cal = sch.get_schema(sch.CAMERA_CALIBRATION)["properties"]
    assert (cal["K"]["minItems"], cal["R"]["minItems"], cal["P"]["minItems"]) == (9, 9, 12)
    tf = sch.get_schema(sch.FRAME_TRANSFORMS)["properties"]["transforms"]["items"]["properties"]
    assert set(tf) == {"timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"}
    assert set(tf["rotation"]["properties"]) == set("xyzw")
    pose = sch.get_schema(sch.POSES_IN_FRAME)["properties"]["poses"]["items"]["properties"]
    assert set(pose) == {"position", "orientation"}
    ann = sch.get_schema(sch.IMAGE_ANNOTATIONS)["properties"]
    assert set(ann["points"]["items"]["properties"]) == {
        "timestamp",
        "type",
        "points",
        "outline_color",
        "outline_colors",
        "fill_color",
        "thickness",
    }
    assert set(ann["circles"]["items"]["properties"]) == {
        "timestamp",
        "position",
        "diameter",
        "thickness",
        "fill_color",
        "outline_color",
    }


def test_compressed_image_is_valid_jpeg_of_right_shape() -> None:
    rng = np.random.default_rng(1)
    rgb = np.zeros((48, 64, 3), np.uint8)
    rgb[:, :32] = (255, 0, 0)  # left half red, right half blue: checks the RGB/BGR handling
    rgb[:, 32:] = (0, 0, 255)
    msg = sch.compressed_image_msg(1.25, "camera", rgb)
    assert msg["format"] == "jpeg" and msg["frame_id"] == "camera"
    assert msg["timestamp"] == {"sec": 1, "nsec": 250_000_000}
    _validate(sch.COMPRESSED_IMAGE, msg)
    back = sch.decode_compressed_image(msg)
    assert back.shape == (48, 64, 3) and back.dtype == np.uint8
    assert back[24, 8, 0] > 200 and back[24, 8, 2] < 60  # still red on the left
    assert back[24, 56, 2] > 200 and back[24, 56, 0] < 60  # still blue on the right
    gray = sch.compressed_image_msg(0.0, "camera", rng.integers(0, 255, (10, 12), dtype=np.uint8))
    assert sch.decode_compressed_image(gray).shape == (10, 12, 3)
    png = sch.compressed_image_msg(0.0, "camera", rgb, fmt="png")
    assert np.array_equal(sch.decode_compressed_image(png), rgb)  # lossless
    with pytest.raises(sch.SchemaError, match="uint8"):
        sch.compressed_image_msg(0.0, "camera", rgb.astype(float))
    with pytest.raises(sch.SchemaError, match="shape"):
        sch.compressed_image_msg(0.0, "camera", np.zeros((4, 4, 2), np.uint8))


def test_camera_calibration_message() -> None:
    K = np.array([[800.0, 0, 320], [0, 810, 240], [0, 0, 1]])
    msg = sch.camera_calibration_msg(2.0, "camera", K, 640, 480)
    _validate(sch.CAMERA_CALIBRATION, msg)
    assert msg["K"] == [800.0, 0, 320, 0, 810, 240, 0, 0, 1]
    assert msg["R"] == np.eye(3).reshape(-1).tolist()
    assert msg["P"] == [800.0, 0, 320, 0, 0, 810, 240, 0, 0, 0, 1, 0]
    assert (msg["width"], msg["height"], msg["distortion_model"], msg["D"]) == (640, 480, "plumb_bob", [0.0] * 5)
    with pytest.raises(sch.SchemaError):
        sch.camera_calibration_msg(0.0, "camera", np.eye(2), 640, 480)


def test_rotation_to_quaternion_matches_matrix() -> None:
    rng = np.random.default_rng(2)
    rotations = [np.eye(3), _rot([1, 0, 0], math.pi), _rot([0, 1, 0], math.pi), _rot([0, 0, 1], math.pi)]
    rotations += [_rot(rng.normal(size=3), rng.uniform(-math.pi, math.pi)) for _ in range(50)]
    for R in rotations:
        x, y, z, w = sch.rotation_to_quaternion(R)
        assert w >= 0
        assert math.isclose(x * x + y * y + z * z + w * w, 1.0, rel_tol=1e-12)
        assert np.allclose(_quat_to_matrix({"x": x, "y": y, "z": z, "w": w}), R, atol=1e-9)


def test_frame_transforms_and_poses() -> None:
    T = np.eye(4)
    T[:3, :3] = _rot([0, 0, 1], math.pi / 2)
    T[:3, 3] = [0.1, -0.2, 0.5]
    msg = sch.frame_transforms_msg(0.5, [("world", "camera", T), ("world", "target", np.eye(4))])
    _validate(sch.FRAME_TRANSFORMS, msg)
    tf = msg["transforms"][0]
    assert (tf["parent_frame_id"], tf["child_frame_id"]) == ("world", "camera")
    assert tf["translation"] == pytest.approx({"x": 0.1, "y": -0.2, "z": 0.5})
    s = math.sqrt(0.5)
    assert tf["rotation"] == pytest.approx({"x": 0.0, "y": 0.0, "z": s, "w": s})
    assert tf["timestamp"] == {"sec": 0, "nsec": 500_000_000}
    poses = sch.poses_in_frame_msg(1.0, "world", [T, np.eye(4)])
    _validate(sch.POSES_IN_FRAME, poses)
    assert len(poses["poses"]) == 2 and poses["frame_id"] == "world"
    assert poses["poses"][1]["orientation"] == {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
    bad = T.copy()
    bad[:3, :3] *= 2.0
    with pytest.raises(sch.SchemaError, match="rotation"):
        sch.frame_transforms_msg(0.0, [("a", "b", bad)])
    with pytest.raises(sch.SchemaError, match="4x4"):
        sch.poses_in_frame_msg(0.0, "world", [np.eye(3)])
    nan = T.copy()
    nan[0, 3] = np.nan
    with pytest.raises(sch.SchemaError, match="NaN"):
        sch.poses_in_frame_msg(0.0, "world", [nan])


def test_image_annotations_groups_colors_and_nan_points() -> None:
    measured = np.array([[10.0, 20.0], [np.nan, np.nan], [30.0, 40.0]])
    planned = np.array([[11.0, 21.0], [31.0, 41.0]])
    desired = np.array([[50.0, 60.0]])
    msg = sch.image_annotations_msg(
        3.0,
        {"measured": measured, "planned": planned, "desired": desired},
        lines={"planned": planned},
        labels=True,
    )
    _validate(sch.IMAGE_ANNOTATIONS, msg)
    assert len(msg["circles"]) == 2 + 2 + 1  # the NaN row is skipped
    groups = msg["points"][:3]
    assert [len(g["points"]) for g in groups] == [2, 2, 1]
    assert all(g["type"] == sch.POINTS_ANNOTATION_POINTS for g in groups)
    assert msg["points"][3]["type"] == sch.POINTS_ANNOTATION_LINE_STRIP
    colors = [(g["outline_color"]["r"], g["outline_color"]["g"], g["outline_color"]["b"]) for g in groups]
    assert len(set(colors)) == 3  # measured, planned, desired are distinguishable
    assert groups[0]["points"][1] == {"x": 30.0, "y": 40.0}
    assert len(msg["labels"]) == 5
    custom = sch.image_annotations_msg(0.0, {"measured": desired}, colors={"measured": (0.0, 0.0, 1.0)})
    assert custom["circles"][0]["outline_color"] == {"r": 0.0, "g": 0.0, "b": 1.0, "a": 1.0}
    empty = sch.image_annotations_msg(0.0, {"measured": np.zeros((0, 2))})
    _validate(sch.IMAGE_ANNOTATIONS, empty)
    with pytest.raises(sch.SchemaError):
        sch.image_annotations_msg(0.0, {"measured": np.zeros((3, 3))})


def test_record_schema_builder_and_checks() -> None:
    name = "vsplan.TestSchemasRecord"
    schema = sch.define_record_schema(
        name,
        {
            "s": "number",
            "q": "number[6]",
            "pts": "number[][2]",
            "M": "number[2][3]",
            "label": "string",
            "k": "integer",
            "ok": "boolean",
        },
    )
    assert schema["title"] == name and schema["additionalProperties"] is False
    assert schema["properties"]["pts"][sch.SPEC_KEYWORD] == "number[][2]"
    assert schema["properties"]["M"]["minItems"] == 6
    assert sch.define_record_schema(name, sch.record_fields(name)) == schema  # same definition: no-op
    with pytest.raises(sch.SchemaError, match="already defined"):
        sch.define_record_schema(name, {"s": "integer"})
    values = {
        "s": np.float64(np.nan),
        "q": np.arange(6.0),
        "pts": np.array([[1.0, 2.0], [3.0, 4.0], [5.0, np.inf]]),
        "M": np.arange(6.0).reshape(2, 3),
        "label": "a",
        "k": np.int64(3),
        "ok": np.True_,
    }
    msg = sch.record_msg(name, 0.2, values)
    assert msg["timestamp"] == {"sec": 0, "nsec": 200_000_000}
    assert msg["s"] is None and msg["k"] == 3 and msg["ok"] is True
    assert msg["pts"] == [1.0, 2.0, 3.0, 4.0, 5.0, None]  # row-major, inf -> null
    assert msg["M"] == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]
    clean = sch.record_msg(name, 0.2, {**values, "s": 1.0, "pts": np.zeros((2, 2))})
    _validate(name, clean)
    assert sch.record_msg(name, 0.2, {**values, "pts": msg["pts"]}) == msg  # already flat: accepted
    with pytest.raises(sch.SchemaError, match="length 6"):
        sch.record_msg(name, 0.0, {**values, "q": [1.0, 2.0]})
    with pytest.raises(sch.SchemaError, match="does not fit"):
        sch.record_msg(name, 0.0, {**values, "pts": [1.0, 2.0, 3.0]})
    with pytest.raises(sch.SchemaError, match="length 2 at dim 1"):
        sch.record_msg(name, 0.0, {**values, "pts": np.zeros((3, 3))})
    with pytest.raises(sch.SchemaError, match="missing"):
        sch.record_msg(name, 0.0, {"s": 1.0})
    with pytest.raises(sch.SchemaError, match="unexpected"):
        sch.record_msg(name, 0.0, {**values, "extra": 1})
    with pytest.raises(sch.SchemaError, match="integer"):
        sch.record_msg(name, 0.0, {**values, "k": 1.5})
    for bad in ("float", "number[x]", "number[2", "", "number[3][]", "number[0]"):
        with pytest.raises(sch.SchemaError):
            sch.parse_field_spec(bad)
    assert sch.parse_field_spec("number[][3]") == sch.FieldSpec("number", (None, 3))
    with pytest.raises(sch.SchemaError, match="reserved"):
        sch.define_record_schema("vsplan.TestReserved", {"timestamp": "number"})


_FOXGLOVE_TYPES = {"boolean", "string", "number", "integer", "object", "array"}


def _foxglove_parsable(schema: dict, path: str) -> None:
    """The constraints of Foxglove's JSON-schema parser (mcap-support parseJsonSchema): objects with
    properties; each field a numeric-const oneOf or a single type string; base64 the only
    contentEncoding; array items of a scalar type or objects, never arrays or null."""
    assert schema.get("type") == "object" and isinstance(schema.get("properties"), dict), path
    for name, field in schema["properties"].items():
        where = f"{path}.{name}"
        if "oneOf" in field:
            assert all(isinstance(alt.get("const"), int) for alt in field["oneOf"]), where
            continue
        assert isinstance(field.get("type"), str) and field["type"] in _FOXGLOVE_TYPES, where
        if field["type"] == "string":
            assert field.get("contentEncoding") in (None, "base64"), where
        elif field["type"] == "object":
            _foxglove_parsable(field, where)
        elif field["type"] == "array":
            item = field["items"]
            assert isinstance(item.get("type"), str) and item["type"] in _FOXGLOVE_TYPES - {"array"}, where
            if item["type"] == "object":
                _foxglove_parsable(item, where + "[]")
            assert item.get("contentEncoding") is None, where


def test_every_schema_is_parsable_by_foxglove() -> None:
    sch.define_record_schema(
        "vsplan.TestFoxgloveRecord", {"a": "number", "b": "number[][2]", "c": "integer[3][3]", "d": "string[]"}
    )
    for name in sch.schema_names():
        _foxglove_parsable(sch.get_schema(name), name)
    with pytest.raises(AssertionError):  # the checker does reject what Foxglove rejects
        _foxglove_parsable({"type": "object", "properties": {"x": {"type": ["number", "null"]}}}, "bad")
    with pytest.raises(AssertionError):
        _foxglove_parsable(
            {"type": "object", "properties": {"x": {"type": "array", "items": {"type": "array"}}}}, "bad"
        )


def test_record_fields_from_example() -> None:
    fields = sch.record_fields_from_example(
        {"e": np.zeros(6), "n": 3, "name": "x", "M": np.eye(3), "flag": True, "ids": np.arange(4)}
    )
    assert fields == {
        "e": "number[6]",
        "n": "integer",
        "name": "string",
        "M": "number[3][3]",
        "flag": "boolean",
        "ids": "integer[4]",
    }


def test_to_jsonable_strict_about_nan_unless_asked() -> None:
    assert sch.to_jsonable({"a": np.array([1.0, np.nan])}, nan_to_null=True) == {"a": [1.0, None]}
    with pytest.raises(sch.SchemaError, match="non-finite"):
        sch.to_jsonable({"a": np.array([1.0, np.inf])})
    with pytest.raises(sch.SchemaError):
        sch.to_jsonable({1: 2})
    assert sch.encode_message({"a": (1, 2), "b": np.float32(0.5)}) == b'{"a":[1,2],"b":0.5}'


def test_unknown_schema_error_lists_known_names() -> None:
    with pytest.raises(sch.SchemaError, match="foxglove.CompressedImage"):
        sch.get_schema("vsplan.DoesNotExist")


def test_logging_imports_no_pybullet_nor_planning_or_control() -> None:
    code = (
        "import sys, vsplan.logging, vsplan.logging.doctor, vsplan.logging.reader;"
        "bad = [m for m in sys.modules if m == 'pybullet' or m.startswith(('vsplan.planning', 'vsplan.control',"
        " 'vsplan.sim', 'vsplan.servo'))];"
        "print(bad); sys.exit(1 if bad else 0)"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stdout + res.stderr
