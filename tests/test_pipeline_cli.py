"""The staged pipeline through the CLI (typer.testing.CliRunner) on a small config: logs, metrics, errors."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from typer.testing import CliRunner

from vsplan.cli import app
from vsplan.logging import read_mcap

SMALL = """
name = "test_small"
seed = 3
[camera]
width = 320
height = 240
fx = 400.0
fy = 400.0
[scene]
displacement_t_mm = [40.0, 30.0, 50.0]
displacement_thetau_deg = [-6.0, 8.0, 15.0]
[plan]
method = "{plan}"
[servo]
method = "{servo}"
max_time_s = 20.0
[logging]
image_every = 10
"""

EXPECTED_TOPICS = {  # every topic carries its stage: the logs of a run never share one
    "calibrate": {
        "/calibrate/camera/image": "foxglove.CompressedImage",
        "/calibrate/camera/calibration": "foxglove.CameraCalibration",
        "/calibrate/tf": "foxglove.FrameTransforms",
        "/calibrate/result": "vsplan.Calibration",
    },
    "plan": {
        "/plan/camera/image": "foxglove.CompressedImage",
        "/plan/camera/desired_image": "foxglove.CompressedImage",
        "/plan/camera/calibration": "foxglove.CameraCalibration",
        "/plan/camera/features": "foxglove.ImageAnnotations",
        "/plan/tf": "foxglove.FrameTransforms",
        "/plan/scene": "foxglove.SceneUpdate",
        "/plan/path": "foxglove.PosesInFrame",
        "/plan/features": "vsplan.PlanFeatures",
        "/plan/state": "vsplan.PlanState",
        "/plan/result": "vsplan.PlanResult",
    },
    "servo": {
        "/servo/camera/image": "foxglove.CompressedImage",
        "/servo/camera/calibration": "foxglove.CameraCalibration",
        "/servo/camera/features": "foxglove.ImageAnnotations",
        "/servo/tf": "foxglove.FrameTransforms",
        "/servo/scene": "foxglove.SceneUpdate",
        "/servo/joint_states": "foxglove.JointStates",
        "/servo/state": "vsplan.ServoState",
        "/servo/outcome": "vsplan.ServoOutcome",
    },
}

runner = CliRunner()


def write_config(tmp: Path, plan: str = "known_target", servo: str = "tracking", extra: str = "") -> Path:
    p = tmp / f"{plan}_{servo}.toml"
    p.write_text(SMALL.format(plan=plan, servo=servo) + extra)
    return p


def invoke(*args: str):
    return runner.invoke(app, list(args))


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> tuple[Path, Path, dict]:
    tmp = tmp_path_factory.mktemp("pipeline")
    cfg = write_config(tmp)
    out = tmp / "run"
    for stage in ("calibrate", "plan"):
        r = invoke(stage, "--config", str(cfg), "--out", str(out), "--quiet")
        assert r.exit_code == 0, r.output
    from vsplan.config import load_config
    from vsplan.stages.servo import run_servo_stage

    result = run_servo_stage(load_config(cfg), out)
    in_memory = {
        "outcome": str(result.outcome),
        "final_error_px": result.metrics.final_error_px,
        "max_tracking_error_px": result.metrics.max_tracking_error_px,
        "iterations": result.metrics.iterations,
        "final_translation_error_mm": result.metrics.final_translation_error_mm,
    }
    del result
    r = invoke("analyze", "--out", str(out), "--quiet")
    assert r.exit_code == 0, r.output
    return cfg, out, in_memory


@pytest.mark.parametrize("stage", ["calibrate", "plan", "servo"])
def test_each_log_has_its_topics_and_schemas(run_dir, stage):
    _, out, _ = run_dir
    log = read_mcap(out / f"{stage}.mcap")
    assert log.stage == stage
    for topic, schema in EXPECTED_TOPICS[stage].items():
        assert topic in log.topics, f"{stage}.mcap lacks {topic}; has {sorted(log.topics)}"
        assert log.schemas[topic] == schema
        # Foxglove types: the SDK's protobuf schema and encoding; vsplan records: JSON schema and JSON
        assert log.encodings[topic] == (
            ("protobuf", "protobuf") if schema.startswith("foxglove.") else ("jsonschema", "json")
        )
    run = log.metadata["vsplan.run"]
    assert json.loads(run["config"])["name"] == "test_small"
    assert run["seed"] == "3" and "git_commit" in run and "vsplan_version" in run


def test_servo_log_is_per_frame_in_simulated_time(run_dir):
    _, out, mem = run_dir
    log = read_mcap(out / "servo.mcap")
    states = log.messages("/servo/state")
    assert len(states) == mem["iterations"] + 1  # one record per observed frame, the last has no twist
    ts = [t for t, _ in states]
    plan_end = float(read_mcap(out / "plan.mcap").metadata["vsplan.timeline"]["end_s"])
    # the servo starts when the plan ends (1e-9 s: the two clocks add 0.04 s steps in a different order)
    assert ts[0] == pytest.approx(plan_end, abs=1e-9)
    assert all(b - a == pytest.approx(0.04) for a, b in zip(ts, ts[1:], strict=False))
    assert len(log.messages("/servo/tf")) == len(log.messages("/servo/joint_states")) == len(states)
    assert 0 < len(log.messages("/servo/camera/image")) <= len(states) // 10 + 1


def test_analyze_reproduces_the_metrics_from_the_logs_alone(run_dir):
    _, out, mem = run_dir
    m = json.loads((out / "analyze" / "metrics.json").read_text())
    for key in (
        "method",
        "outcome",
        "converged",
        "final_feature_error_px",
        "final_translation_error_mm",
        "final_rotation_error_deg",
        "max_tracking_error_px",
        "min_image_margin_px",
        "planned_min_image_margin_px",
        "iterations",
        "simulated_time_s",
        "wall_time_s",
    ):
        assert key in m, key
    assert m["method"] == "planned_known_target"
    assert m["outcome"] == mem["outcome"] == "converged" and m["converged"] is True
    assert m["iterations"] == mem["iterations"]
    assert m["final_feature_error_px"] == pytest.approx(mem["final_error_px"], abs=1e-9)
    assert m["max_tracking_error_px"] == pytest.approx(mem["max_tracking_error_px"], abs=1e-9)
    assert m["final_translation_error_mm"] == pytest.approx(mem["final_translation_error_mm"], abs=1e-9)
    assert m["final_feature_error_px"] <= 0.5
    assert m["min_image_margin_px"] > 0 and m["planned_min_image_margin_px"] > 0
    assert math.isclose(m["simulated_time_s"], 0.04 * m["iterations"])
    csv = (out / "analyze" / "metrics.csv").read_text().splitlines()
    assert csv[0].startswith("method,outcome,converged") and len(csv) == 2
    for png in ("figure.png", "planned_trajectories.png"):
        assert (out / "analyze" / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert read_mcap(out / "analyze" / "analyze.mcap").stage == "analyze"


def test_rerun_without_force_refuses_and_keeps_the_file(run_dir):
    cfg, out, _ = run_dir
    before = (out / "plan.mcap").read_bytes()
    r = invoke("plan", "--config", str(cfg), "--out", str(out), "--quiet")
    assert r.exit_code == 2
    assert "plan.mcap: already exists" in r.output
    assert (out / "plan.mcap").read_bytes() == before


def test_inspect_lists_topics(run_dir):
    _, out, _ = run_dir
    r = invoke("inspect", str(out / "plan.mcap"))
    assert r.exit_code == 0, r.output
    assert "/plan/features" in r.output and "vsplan.PlanFeatures" in r.output and "stage=plan" in r.output


@pytest.mark.parametrize(
    "command", ["calibrate", "plan", "servo", "analyze", "run", "inspect", "doctor", "recover", "sweep"]
)
def test_help_of_every_command(command):
    r = invoke(command, "--help")
    assert r.exit_code == 0
    assert "Reads" in r.output and "Writes" in r.output


@pytest.mark.parametrize(
    ("extra", "match"),
    [("[servo]\nbogus_key = 1\n", "servo.bogus_key: unknown key"), ("seed = 'abc'\n", "seed: Input should be")],
)
def test_bad_config_exits_2_naming_the_field(tmp_path, extra, match):
    text = SMALL.format(plan="known_target", servo="tracking")
    if extra.startswith("[servo]"):
        text = text.replace('[servo]\nmethod = "tracking"', '[servo]\nmethod = "tracking"\nbogus_key = 1')
    else:
        text = text.replace("seed = 3", extra.strip())
    cfg = tmp_path / "bad.toml"
    cfg.write_text(text)
    r = invoke("calibrate", "--config", str(cfg), "--out", str(tmp_path / "o"), "--quiet")
    assert r.exit_code == 2
    assert "bad.toml" in r.output and match in r.output
    assert not (tmp_path / "o" / "calibrate.mcap").exists()


def test_missing_input_log_exits_2_naming_the_file(tmp_path):
    cfg = write_config(tmp_path)
    r = invoke("plan", "--config", str(cfg), "--out", str(tmp_path / "empty"), "--quiet")
    assert r.exit_code == 2
    assert "calibrate.mcap: missing input" in r.output
    r = invoke("analyze", "--out", str(tmp_path / "empty"), "--quiet")
    assert r.exit_code == 2 and "plan.mcap: missing input" in r.output


def test_missing_config_file_exits_2(tmp_path):
    r = invoke("calibrate", "--config", str(tmp_path / "nope.toml"), "--out", str(tmp_path / "o"))
    assert r.exit_code == 2 and "nope.toml: config file not found" in r.output


def test_foxglove_layout_refers_to_logged_topics(run_dir):
    """docs/foxglove_layout.json: valid JSON, every panel in the layout tree, every topic in the servo log."""
    _, out, _ = run_dir
    layout = json.loads((Path(__file__).parents[1] / "docs" / "foxglove_layout.json").read_text())
    panels = set(layout["configById"])

    def leaves(node):
        return {node} if isinstance(node, str) else leaves(node["first"]) | leaves(node["second"])

    assert leaves(layout["layout"]) == panels
    topics = set(read_mcap(out / "servo.mcap").topics) | set(read_mcap(out / "plan.mcap").topics)
    text = json.dumps(layout["configById"])
    import re

    used = set(re.findall(r'"(/[a-z_]+(?:/[a-z_]+)+)', text))
    assert used and used <= topics, used - topics
    cfg = layout["configById"]
    image = next(v for k, v in cfg.items() if k.startswith("Image!"))["imageMode"]
    assert image["imageTopic"] == "/servo/camera/image" and "/servo/camera/features" in image["annotations"]
    scene = next(v for k, v in cfg.items() if k.startswith("3D!"))["topics"]
    assert scene["/servo/scene"]["visible"] and scene["/servo/tf"]["visible"]  # robot, target, frustum, paths
    plots = [p["value"] for k, v in cfg.items() if k.startswith("Plot!") for p in v["paths"]]
    assert "/servo/state.error_px" in plots and "/servo/state.twist[0]" in plots
    assert any(p.startswith("/servo/joint_states.joints[") for p in plots)


def test_sweep_command_refuses_a_bad_config(tmp_path):
    cfg = tmp_path / "sweep.toml"
    cfg.write_text("trials = 4\nnot_a_key = 1\n")
    r = invoke("sweep", "--config", str(cfg), "--out", str(tmp_path / "sw"), "--quiet")
    assert r.exit_code == 2
    assert "sweep.toml" in r.output and "not_a_key: unknown key" in r.output
    assert not (tmp_path / "sw" / "trials.parquet").exists()
