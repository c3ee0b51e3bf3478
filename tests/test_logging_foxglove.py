"""Foxglove-typed messages of vsplan.logging: built with the SDK's types, checked against its definitions."""

from __future__ import annotations

import math

import foxglove.messages as fm
import numpy as np
import pytest

from vsplan.errors import SchemaError
from vsplan.logging import foxglove as fox


def _official(msg) -> dict:
    """Validate against the SDK's shipped definition and decode (see fox.check_official)."""
    name, encoding, data = fox.schema_of(msg)
    return fox.check_official(name, encoding, data, msg.encode())


def _rot(axis, angle: float) -> np.ndarray:
    axis = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def _quat_to_matrix(q: dict) -> np.ndarray:
    x, y, z, w = q["x"], q["y"], q["z"], q["w"]
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])  # fmt: skip


def test_schema_names_and_encodings_are_the_sdks() -> None:
    for const, cls in [
        (fox.COMPRESSED_IMAGE, fm.CompressedImage),
        (fox.CAMERA_CALIBRATION, fm.CameraCalibration),
        (fox.IMAGE_ANNOTATIONS, fm.ImageAnnotations),
        (fox.FRAME_TRANSFORMS, fm.FrameTransforms),
        (fox.POSES_IN_FRAME, fm.PosesInFrame),
        (fox.SCENE_UPDATE, fm.SceneUpdate),
        (fox.JOINT_STATES, fm.JointStates),
    ]:
        assert const == cls.get_schema().name and const.startswith("foxglove.")
        assert fox.official_schema(const) == ("protobuf", bytes(cls.get_schema().data))
    with pytest.raises(SchemaError, match="not a message type"):
        fox.official_schema("foxglove.NoSuchType")


def test_check_official_rejects_other_schemas_unknown_fields_and_garbage() -> None:
    msg = fox.image_annotations_msg(0.0, {"measured": np.array([[1.0, 2.0]])})
    name, enc, data = fox.schema_of(msg)
    other = fox.schema_of(fox.frame_transforms_msg(0.0, []))
    with pytest.raises(SchemaError, match="not the foxglove-sdk"):
        fox.check_official(name, enc, other[2], msg.encode())
    with pytest.raises(SchemaError, match="not the foxglove-sdk"):
        fox.check_official(name, "jsonschema", data, msg.encode())
    with pytest.raises(SchemaError, match="not in the official schema"):
        fox.check_official(name, enc, data, msg.encode() + b"\xa0\x06\x01")  # field 100, varint 1
    with pytest.raises(SchemaError):
        fox.check_official(name, enc, data, b"\x0a\xff")  # truncated length-delimited field


def test_compressed_image_round_trip_and_rgb_order() -> None:
    rng = np.random.default_rng(1)
    rgb = np.zeros((48, 64, 3), np.uint8)
    rgb[:, :32] = (255, 0, 0)  # left half red, right half blue: checks the RGB/BGR handling
    rgb[:, 32:] = (0, 0, 255)
    msg = _official(fox.compressed_image_msg(1.25, "camera", rgb))
    assert msg["format"] == "jpeg" and msg["frame_id"] == "camera"
    assert msg["timestamp"] == {"sec": 1, "nsec": 250_000_000}
    back = fox.decode_compressed_image(msg)
    assert back.shape == (48, 64, 3) and back.dtype == np.uint8
    assert back[24, 8, 0] > 200 and back[24, 8, 2] < 60  # still red on the left
    assert back[24, 56, 2] > 200 and back[24, 56, 0] < 60  # still blue on the right
    gray = _official(fox.compressed_image_msg(0.0, "camera", rng.integers(0, 255, (10, 12), dtype=np.uint8)))
    assert fox.decode_compressed_image(gray).shape == (10, 12, 3)
    png = _official(fox.compressed_image_msg(0.0, "camera", rgb, fmt="png"))
    assert np.array_equal(fox.decode_compressed_image(png), rgb)  # lossless
    with pytest.raises(SchemaError, match="uint8"):
        fox.compressed_image_msg(0.0, "camera", rgb.astype(float))
    with pytest.raises(SchemaError, match="shape"):
        fox.compressed_image_msg(0.0, "camera", np.zeros((4, 4, 2), np.uint8))


def test_camera_calibration_message() -> None:
    K = np.array([[800.0, 0, 320], [0, 810, 240], [0, 0, 1]])
    msg = _official(fox.camera_calibration_msg(2.0, "camera", K, 640, 480))
    assert msg["K"] == [800.0, 0, 320, 0, 810, 240, 0, 0, 1]
    assert msg["R"] == np.eye(3).reshape(-1).tolist()
    assert msg["P"] == [800.0, 0, 320, 0, 0, 810, 240, 0, 0, 0, 1, 0]
    assert (msg["width"], msg["height"], msg["distortion_model"], msg["D"]) == (640, 480, "plumb_bob", [0.0] * 5)
    with pytest.raises(SchemaError):
        fox.camera_calibration_msg(0.0, "camera", np.eye(2), 640, 480)


def test_rotation_to_quaternion_matches_matrix() -> None:
    rng = np.random.default_rng(2)
    rotations = [np.eye(3), _rot([1, 0, 0], math.pi), _rot([0, 1, 0], math.pi), _rot([0, 0, 1], math.pi)]
    rotations += [_rot(rng.normal(size=3), rng.uniform(-math.pi, math.pi)) for _ in range(50)]
    for R in rotations:
        x, y, z, w = fox.rotation_to_quaternion(R)
        assert w >= 0
        assert math.isclose(x * x + y * y + z * z + w * w, 1.0, rel_tol=1e-12)
        assert np.allclose(_quat_to_matrix({"x": x, "y": y, "z": z, "w": w}), R, atol=1e-9)


def test_frame_transforms_and_poses() -> None:
    T = np.eye(4)
    T[:3, :3] = _rot([0, 0, 1], math.pi / 2)
    T[:3, 3] = [0.1, -0.2, 0.5]
    msg = _official(fox.frame_transforms_msg(0.5, [("world", "camera", T), ("world", "target", np.eye(4))]))
    tf = msg["transforms"][0]
    assert (tf["parent_frame_id"], tf["child_frame_id"]) == ("world", "camera")
    assert tf["translation"] == pytest.approx({"x": 0.1, "y": -0.2, "z": 0.5})
    s = math.sqrt(0.5)
    assert tf["rotation"] == pytest.approx({"x": 0.0, "y": 0.0, "z": s, "w": s})
    assert tf["timestamp"] == {"sec": 0, "nsec": 500_000_000}
    poses = _official(fox.poses_in_frame_msg(1.0, "world", [T, np.eye(4)]))
    assert len(poses["poses"]) == 2 and poses["frame_id"] == "world"
    assert poses["poses"][1]["orientation"] == {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}
    bad = T.copy()
    bad[:3, :3] *= 2.0
    with pytest.raises(SchemaError, match="rotation"):
        fox.frame_transforms_msg(0.0, [("a", "b", bad)])
    with pytest.raises(SchemaError, match="4x4"):
        fox.poses_in_frame_msg(0.0, "world", [np.eye(3)])
    nan = T.copy()
    nan[0, 3] = np.nan
    with pytest.raises(SchemaError, match="NaN"):
        fox.poses_in_frame_msg(0.0, "world", [nan])


def test_image_annotations_groups_colors_texts_and_nan_points() -> None:
    measured = np.array([[10.0, 20.0], [np.nan, np.nan], [30.0, 40.0]])
    planned = np.array([[11.0, 21.0], [31.0, 41.0]])
    desired = np.array([[50.0, 60.0]])
    msg = _official(fox.image_annotations_msg(
        3.0, {"measured": measured, "planned": planned, "desired": desired}, lines={"planned": planned},
    ))  # fmt: skip
    assert len(msg["circles"]) == 2 + 2 + 1  # the NaN row is skipped
    groups = msg["points"][:3]
    assert [len(g["points"]) for g in groups] == [2, 2, 1]
    assert all(g["type"] == fm.PointsAnnotationType.Points.value for g in groups)
    assert msg["points"][3]["type"] == fm.PointsAnnotationType.LineStrip.value
    colors = [(g["outline_color"]["r"], g["outline_color"]["g"], g["outline_color"]["b"]) for g in groups]
    assert len(set(colors)) == 3  # measured, planned, desired are distinguishable
    assert groups[0]["points"][1] == {"x": 30.0, "y": 40.0}
    # the field Foxglove reads is `texts` (the hand-written copy wrote `labels`, which Foxglove ignores)
    assert [t["text"] for t in msg["texts"]] == ["m0", "m2", "p0", "p1", "d0"]
    custom = _official(fox.image_annotations_msg(0.0, {"measured": desired}, colors={"measured": (0.0, 0.0, 1.0)}))
    assert custom["circles"][0]["outline_color"] == {"r": 0.0, "g": 0.0, "b": 1.0, "a": 1.0}
    empty = _official(fox.image_annotations_msg(0.0, {"measured": np.zeros((0, 2))}))
    assert empty["circles"] == [] and empty["texts"] == []
    with pytest.raises(SchemaError):
        fox.image_annotations_msg(0.0, {"measured": np.zeros((3, 3))})


def test_joint_states() -> None:
    msg = _official(fox.joint_states_msg(0.2, ["j1", "j2"], [0.1, -0.2], [1.0, np.nan]))
    assert [(j["name"], j["position"]) for j in msg["joints"]] == [("j1", 0.1), ("j2", -0.2)]
    assert msg["joints"][0]["velocity"] == 1.0 and msg["joints"][1]["velocity"] is None  # NaN: not set
    with pytest.raises(SchemaError, match="2 names for 3 positions"):
        fox.joint_states_msg(0.0, ["a", "b"], [0.0, 0.0, 0.0])
