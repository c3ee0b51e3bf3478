"""The logs of a real run, as Foxglove reads them: every Foxglove-typed message against the official definition.

One ``vsplan run --config configs/small/planned_planar.toml`` (conftest's ``small_planar_run``) is shared.
"""

from __future__ import annotations

import re
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest
from mcap.reader import make_reader

from vsplan.logging import foxglove as fox

ROOT = Path(__file__).resolve().parents[1]
SMALL_PLANAR = ROOT / "configs" / "small" / "planned_planar.toml"  # conftest's small_planar_run
STAGES = ("calibrate", "plan", "servo")


@pytest.fixture
def run_dir(small_planar_run: Path) -> Path:
    return small_planar_run


def _logs(run_dir: Path) -> list[Path]:
    return [run_dir / f"{s}.mcap" for s in STAGES] + [run_dir / "analyze" / "analyze.mcap"]


def test_every_foxglove_message_of_a_run_validates_against_the_official_definition(run_dir: Path) -> None:
    checked: Counter[str] = Counter()
    total_foxglove = 0
    for path in _logs(run_dir):
        with open(path, "rb") as fh:
            for schema, channel, message in make_reader(fh).iter_messages():
                assert schema is not None, f"{path}: {channel.topic} has no schema"
                if not schema.name.startswith("foxglove."):
                    assert (schema.encoding, channel.message_encoding) == ("jsonschema", "json"), channel.topic
                    assert schema.name.startswith("vsplan."), channel.topic
                    continue
                total_foxglove += 1
                assert channel.message_encoding == "protobuf", channel.topic
                decoded = fox.check_official(schema.name, schema.encoding, schema.data, message.data)
                checked[schema.name] += 1
                if schema.name == fox.IMAGE_ANNOTATIONS:
                    assert len(decoded["texts"]) == len(decoded["circles"]) > 0  # every point is labelled
    assert sum(checked.values()) == total_foxglove > 0  # 100 % of the Foxglove-typed messages
    for name in (
        fox.COMPRESSED_IMAGE,
        fox.CAMERA_CALIBRATION,
        fox.IMAGE_ANNOTATIONS,
        fox.FRAME_TRANSFORMS,
        fox.POSES_IN_FRAME,
    ):
        assert checked[name] > 0, f"no {name} message in the run"


def test_export_parquet_writes_one_table_per_topic(run_dir: Path, tmp_path: Path) -> None:
    import pandas as pd

    from vsplan.logging import read_mcap, topic_frame

    dest = tmp_path / "pq"
    res = subprocess.run(
        [sys.executable, "-m", "vsplan", "export", str(run_dir), "--to", "parquet", "--out", str(dest)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
    )
    assert res.returncode == 0, res.stderr
    written = [Path(line) for line in res.stdout.splitlines()]
    expected = []
    for path in _logs(run_dir):
        log = read_mcap(path)
        expected += [dest / log.stage / (t.strip("/").replace("/", "_") + ".parquet") for t in sorted(log.topics)]
    assert written == expected and all(p.exists() for p in written)
    servo = read_mcap(run_dir / "servo.mcap")
    table = pd.read_parquet(dest / "servo" / "servo_state.parquet")
    pd.testing.assert_frame_equal(table, topic_frame(servo, "/servo/state"), check_dtype=False)
    again = subprocess.run(
        [sys.executable, "-m", "vsplan", "export", str(run_dir), "-o", str(dest)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
    )
    assert again.returncode == 2 and "--force" in again.stderr and again.stdout == ""  # nothing replaced
    bad = subprocess.run(
        [sys.executable, "-m", "vsplan", "export", str(run_dir), "--to", "csv", "-o", str(dest)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
    )
    assert bad.returncode == 2 and "--to 'csv'" in bad.stderr


def _log_times(path: Path) -> dict[str, list[int]]:
    out: dict[str, list[int]] = {}
    with open(path, "rb") as fh:
        for _, channel, message in make_reader(fh).iter_messages():
            out.setdefault(channel.topic, []).append(message.log_time)
    return out


def test_one_topic_per_stage_and_one_timeline(run_dir: Path) -> None:
    """No topic name appears in two stage logs; the stage logs follow each other on one time axis."""
    from vsplan.logging import read_metadata
    from vsplan.stages.timeline import TIMELINE_METADATA

    times = {path: _log_times(path) for path in _logs(run_dir)}
    seen: dict[str, Path] = {}
    for path, topics in times.items():
        stage = path.stem
        for topic in topics:
            assert topic not in seen, f"{topic} in {seen.get(topic)} and {path}"
            assert topic.startswith(f"/{stage}/"), f"{path.name}: {topic} does not carry its stage"
            seen[topic] = path
    spans = []
    for path, topics in times.items():
        lo = min(min(v) for v in topics.values())
        hi = max(max(v) for v in topics.values())
        rec = read_metadata(path)[TIMELINE_METADATA]
        start, end = round(float(rec["start_s"]) * 1e9), round(float(rec["end_s"]) * 1e9)
        assert start <= lo <= hi <= end, f"{path.name}: messages {lo}..{hi} ns outside its span {start}..{end}"
        spans.append((path.stem, lo, hi, start, end))
    assert spans[0][3] == 0  # the run's time axis starts with the calibration
    for (a, _, a_hi, _, a_end), (b, b_lo, _, b_start, _) in zip(spans, spans[1:], strict=False):
        assert a_hi < b_lo, f"{a} and {b} overlap in log time"  # (measured: calibrate 0..14 s, plan 15..22.4 s, ...)
        assert b_start == a_end, f"{b} does not start where {a} ended"


#: "null(s) <when>": a note that says when the field is null (not "never null")
_NULL_EXPLAINED = re.compile(r"(?<!never )(?<!not )\bnulls? (where|when|for|on|unless|until|while|if)\b")


def _stopped(m: dict) -> bool:
    return m["commanded"] is False


PLAN_METHOD = "planar_target"  # configs/small/planned_planar.toml (asserted below)

#: Where each field's note says it is null, as a test of the message: ``(topic, field) -> predicate``. The
#: small planar run (tracking law, planar planner) has nulls in these fields only.
_NULL_WHERE = {
    ("/servo/state", "s_star"): _stopped,  # "the frame where the loop stops (commanded = false)"
    ("/servo/state", "tracking_error_px"): lambda m: any(v is None for v in m["s_star"]),  # "where s_star is null"
    ("/servo/state", "twist"): _stopped,
    ("/servo/state", "joint_velocities"): _stopped,
    ("/servo/state", "lambda"): _stopped,  # the tracking law has a gain schedule: null only where the loop stops
    ("/plan/features", "z_star_m"): lambda m: PLAN_METHOD != "known_target",  # "unless ... 'known_target'"
}


def test_no_null_that_the_schema_does_not_explain(run_dir: Path) -> None:
    """Every null in a vsplan record sits in a field whose schema note says when it is null, and where it says."""
    import json

    from vsplan.config import load_config

    assert load_config(SMALL_PLANAR).plan.method == PLAN_METHOD
    nulls: Counter[tuple[str, str]] = Counter()
    for path in _logs(run_dir):
        with open(path, "rb") as fh:
            for schema, channel, message in make_reader(fh).iter_messages():
                if schema.encoding != "jsonschema":
                    continue
                props = json.loads(schema.data)["properties"]
                msg = json.loads(message.data)
                for field, value in msg.items():
                    if not (value is None or (isinstance(value, list) and any(v is None for v in value))):
                        continue
                    key = (channel.topic, field)
                    note = props[field]["description"].partition("; ")[2]  # after the spec and "(null stands for NaN)"
                    assert _NULL_EXPLAINED.search(note), f"{key}: null, but the note does not say when: {note!r}"
                    assert key in _NULL_WHERE and _NULL_WHERE[key](msg), f"{key}: null where its note does not say"
                    nulls[key] += 1
    # measured: one stopping frame (s_star, tracking_error_px, twist, joint_velocities, lambda); z_star_m on every
    # one of the plan's 59 feature messages
    assert set(nulls) == set(_NULL_WHERE) and all(nulls[k] == 1 for k in _NULL_WHERE if k[0] == "/servo/state")
    last = read_mcap_last_state(run_dir)
    assert last["commanded"] is False and last["phase"] == "stopped" and len(last["joint_positions"]) == 6
    assert all(v is not None for v in last["joint_positions"])


def read_mcap_last_state(run_dir: Path) -> dict:
    from vsplan.logging import read_mcap

    return read_mcap(run_dir / "servo.mcap").messages("/servo/state")[-1][1]


def test_the_3d_scene_has_the_robot_target_frustum_and_paths(run_dir: Path) -> None:
    from vsplan.logging import read_mcap

    log = read_mcap(run_dir / "servo.mcap")
    scene = log.messages("/servo/scene")
    first = {e["id"]: e for e in scene[0][1]["entities"]}
    assert {"target", "camera_frustum", "planned_path"} <= set(first)
    assert len(first["target"]["cylinders"]) == 4 and len(first["target"]["cubes"]) == 1  # plate and 4 marks
    assert len(first["camera_frustum"]["lines"][0]["points"]) == 16  # 4 edges from the centre + 4 of the image
    plan_len = len(read_mcap(run_dir / "plan.mcap").messages("/plan/features"))
    assert len(first["planned_path"]["lines"][0]["points"]) == plan_len
    robots = [e for _, m in scene[1:] for e in m["entities"] if e["id"] == "robot"]
    states = log.messages("/servo/state")
    assert len(robots) == len(states)  # the robot's links on every frame
    assert len(robots[0]["lines"][0]["points"]) >= 7  # base + the gantry's links
    followed = [e for _, m in scene for e in m["entities"] if e["id"].startswith("followed_path/")]
    assert len(followed) == len(states) - 1  # one segment per frame after the first
    joints = log.messages("/servo/joint_states")
    assert len(joints) == len(states) and len(joints[0][1]["joints"]) == 6
    assert [j["position"] for j in joints[-1][1]["joints"]] == pytest.approx(states[-1][1]["joint_positions"])
