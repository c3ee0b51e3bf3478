"""`vsplan export RUN --to ros2`: a rosbag2 directory of standard ROS 2 messages, read back independently.

The bag is written with ``rosbags``; it is read back with ``mcap-ros2-support`` (its own ``.msg`` parser and
CDR decoder, from the definitions stored in the file: an independent reader) and with ``rosbags``' own
``AnyReader`` (what ROS 2 users read bags with). Both must see every topic of the run with the source log's
message count, and the decoded values must be the logged ones.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import cv2
import foxglove.messages as fm
import numpy as np
import pytest

from vsplan.logging import McapLogWriter, read_mcap
from vsplan.logging.export import RUN_LOGS

mcap_ros2_decoder = pytest.importorskip("mcap_ros2.decoder")

ROOT = Path(__file__).resolve().parents[1]


def _vsplan(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "vsplan", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=300)  # fmt: skip


def _source(run: Path) -> dict[str, tuple[str, list[tuple[float, dict]]]]:
    """Topic -> (schema, [(t, message)]) of every stage log of the run."""
    out = {}
    for rel in RUN_LOGS:
        log = read_mcap(run / rel)
        for topic, msgs in log.topics.items():
            out[topic] = (log.schemas[topic], msgs)
    return out


def _read_mcap_ros2(bag: Path) -> tuple[str, dict[str, list[tuple[int, object]]], dict[str, tuple[str, str, str]]]:
    """Profile, topic -> [(log time ns, decoded)], topic -> (type, schema encoding, message encoding)."""
    from mcap.reader import make_reader

    got: dict[str, list[tuple[int, object]]] = defaultdict(list)
    kinds = {}
    with open(bag / f"{bag.name}.mcap", "rb") as fh:
        reader = make_reader(fh, decoder_factories=[mcap_ros2_decoder.DecoderFactory()])
        profile = reader.get_header().profile
        for schema, channel, message, decoded in reader.iter_decoded_messages():
            got[channel.topic].append((message.log_time, decoded))
            kinds[channel.topic] = (schema.name, schema.encoding, channel.message_encoding)
    return profile, dict(got), kinds


def _xyz(v) -> list[float]:
    return [v.x, v.y, v.z]


def test_ros2_bag_has_every_topic_and_count_and_the_logged_values(small_planar_run: Path, tmp_path: Path) -> None:
    bag = tmp_path / "bag"
    res = _vsplan("export", str(small_planar_run), "--to", "ros2", "--out", str(bag))
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == str(bag)
    source = _source(small_planar_run)
    assert len(source) == 23  # the run's channels: 4 calibrate, 10 plan, 8 servo, 1 analyze

    profile, got, kinds = _read_mcap_ros2(bag)
    assert profile == "ros2"
    assert set(got) == set(source) | {"/servo/command"}
    for topic, (_, msgs) in source.items():
        assert [t for t, _ in got[topic]] == [round(t * 1e9) for t, _ in msgs], topic  # same count and log times
        assert kinds[topic][1:] == ("ros2msg", "cdr"), topic
    assert len(got["/servo/command"]) == len(source["/servo/state"][1])
    expected_types = {"/servo/camera/image": "sensor_msgs/msg/CompressedImage",
                      "/servo/camera/calibration": "sensor_msgs/msg/CameraInfo",
                      "/plan/path": "geometry_msgs/msg/PoseArray", "/servo/command": "geometry_msgs/msg/TwistStamped",
                      "/servo/joint_states": "sensor_msgs/msg/JointState", "/servo/tf": "tf2_msgs/msg/TFMessage",
                      "/servo/scene": "visualization_msgs/msg/MarkerArray",
                      "/servo/camera/features": "visualization_msgs/msg/ImageMarker",
                      "/servo/outcome": "diagnostic_msgs/msg/DiagnosticArray"}  # fmt: skip
    assert {t: kinds[t][0] for t in expected_types} == expected_types

    # the planned camera path: every pose as logged (floats copied, so exactly)
    ((_, path),) = source["/plan/path"][1]
    ((_, ros_path),) = got["/plan/path"]
    assert ros_path.header.frame_id == path["frame_id"]
    assert [_xyz(p.position) + [p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w]
            for p in ros_path.poses] == [[p["position"][k] for k in "xyz"] + [p["orientation"][k] for k in "xyzw"]
                                         for p in path["poses"]]  # fmt: skip
    # the command: /servo/state's twist (v, w) in the camera frame, frame by frame (the final frame, which
    # commands nothing, logs null: NaN in the bag)
    states = [m for _, m in source["/servo/state"][1]]
    np.testing.assert_array_equal(
        [_xyz(m.twist.linear) + _xyz(m.twist.angular) for _, m in got["/servo/command"]],
        np.array([s["twist"] for s in states], dtype=float),
    )
    assert {m.header.frame_id for _, m in got["/servo/command"]} == {"camera"}
    # camera intrinsics and the image size they go with
    ((_, cal),) = source["/servo/camera/calibration"][1]
    ((_, info),) = got["/servo/camera/calibration"]
    assert list(info.k) == cal["K"] and list(info.p) == cal["P"] and (info.width, info.height) == (320, 240)
    (_, img), (_, ros_img) = source["/servo/camera/image"][1][0], got["/servo/camera/image"][0]
    assert bytes(ros_img.data) == img["data"] and ros_img.format == "jpeg"
    assert cv2.imdecode(np.frombuffer(bytes(ros_img.data), dtype=np.uint8), cv2.IMREAD_COLOR).shape == (240, 320, 3)
    # the outcome record: every field back through JSON
    ((_, outcome),) = source["/servo/outcome"][1]
    ((_, diag),) = got["/servo/outcome"]
    (status,) = diag.status
    assert status.name == "/servo/outcome" and status.hardware_id == "vsplan.ServoOutcome" and status.level == 0
    assert {kv.key: json.loads(kv.value) for kv in status.values} == {
        k: v for k, v in outcome.items() if k != "timestamp"
    }
    # joints and transforms
    joints = [m for _, m in source["/servo/joint_states"][1]]
    assert [list(m.position) for _, m in got["/servo/joint_states"]] == [[j["position"] for j in m["joints"]]
                                                                          for m in joints]  # fmt: skip
    (_, tf0), (_, ros_tf0) = source["/servo/tf"][1][0], got["/servo/tf"][0]
    assert [(t.header.frame_id, t.child_frame_id, _xyz(t.transform.translation)) for t in ros_tf0.transforms] == [
        (t["parent_frame_id"], t["child_frame_id"], [t["translation"][k] for k in "xyz"]) for t in tf0["transforms"]
    ]
    # the 3D scene: one marker per primitive of each entity (target: plate + 4 marks; frustum; planned path)
    ((_, scene),) = source["/plan/scene"][1]
    ((_, markers),) = got["/plan/scene"]
    n_prims = sum(len(e[k]) for e in scene["entities"] for k in ("cubes", "spheres", "cylinders", "lines"))
    assert len(markers.markers) == n_prims and {m.ns for m in markers.markers} == {e["id"] for e in scene["entities"]}

    # rosbags, the ROS 2 users' reader: the same topics and counts from metadata.yaml and from the messages
    from rosbags.highlevel import AnyReader

    with AnyReader([bag]) as reader:
        # one-shot topics are offered latched (transient local, depth 1), the streams volatile
        qos = {c.topic: c.ext.offered_qos_profiles[0] for c in reader.connections}
        one_shot = {t for t, (_, msgs) in source.items() if len(msgs) == 1}
        assert {"/plan/path", "/servo/outcome", "/servo/camera/calibration", "/plan/scene"} <= one_shot
        assert {t for t, q in qos.items() if q.durability.name == "TRANSIENT_LOCAL" and q.depth == 1} == one_shot
        assert {q.durability.name for t, q in qos.items() if t not in one_shot} == {"VOLATILE"}
        counts: dict[str, int] = defaultdict(int)
        for conn, _, raw in reader.messages():
            counts[conn.topic] += 1
            if conn.topic == "/servo/outcome":
                assert reader.deserialize(raw, conn.msgtype).status[0].message == outcome["message"]
        assert {c.topic: c.msgcount for c in reader.connections} == dict(counts)
    assert dict(counts) == {t: len(v) for t, v in got.items()}


def _write_log_with(path: Path, message, schema: str) -> None:
    with McapLogWriter(path, stage="servo") as log:
        log.write("/servo/x", schema, 0.0, message)


def test_ros2_export_bad_input_is_a_usage_error_and_overwrites_nothing(small_planar_run: Path, tmp_path: Path) -> None:
    missing = _vsplan("export", str(tmp_path / "nope"), "--to", "ros2")
    assert missing.returncode == 2 and "nope" in missing.stderr and len(missing.stderr.strip().splitlines()) == 1
    unknown = _vsplan("export", str(small_planar_run), "--to", "ros1", "--out", str(tmp_path / "b"))
    assert unknown.returncode == 2 and "--to 'ros1'" in unknown.stderr and "ros2" in unknown.stderr
    assert not (tmp_path / "b").exists()

    dest = tmp_path / "bag"
    dest.mkdir()
    (dest / "keep.txt").write_text("mine")
    exists = _vsplan("export", str(small_planar_run), "--to", "ros2", "--out", str(dest))
    assert exists.returncode == 2 and str(dest) in exists.stderr
    assert [p.name for p in dest.iterdir()] == ["keep.txt"]

    # a run whose log holds a message with no ROS 2 conversion (foxglove.Log): exit 2 naming the file and
    # topic, and even with --force the existing bag stays as it was
    run = tmp_path / "run"
    run.mkdir()
    _write_log_with(run / "servo.mcap", fm.Log(message="hello", name="x", file="f", line=1), "foxglove.Log")
    bad = _vsplan("export", str(run), "--to", "ros2", "--out", str(dest), "--force")
    assert bad.returncode == 2, bad.stderr
    assert "servo.mcap" in bad.stderr and "/servo/x" in bad.stderr and "foxglove.Log" in bad.stderr
    assert [p.name for p in dest.iterdir()] == ["keep.txt"] and not (tmp_path / "bag.partial").exists()
