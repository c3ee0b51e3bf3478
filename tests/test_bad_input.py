"""Bad input through the CLI: every case exits 2 with a one-line message naming the field or the file, and
nothing written before is lost (the run directory is unchanged byte for byte, no file added).

The run directory holds calibrate.mcap and plan.mcap of configs/ci/planned_known.toml; the bad configs are
that config with one change, run with ``--force`` (so only validation stands between them and the files).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from _reliability import ci_config, run_stages, snapshot
from typer.testing import CliRunner

from vsplan.cli import app

runner = CliRunner()
BASE = ci_config("planned_known").read_text()
HAND_EYE_NOT_RIGID = "\n[scene.hand_eye]\nmatrix = [[1.1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.05], [0, 0, 0, 1]]\n"


def _edit(old: str, new: str):
    def f(text: str) -> str:
        assert old in text, old
        return text.replace(old, new, 1)

    return f


def _append(extra: str):
    return lambda text: text + extra


def _marks(marks: str):
    return _edit("[scene]\n", f"[scene]\nmarks_m = {marks}\n")


# id -> (stage, edit of the config text, substrings the message must hold)
CASES = {
    "unknown_key": ("calibrate", _edit('method = "tracking"', 'method = "tracking"\nbogus_gain = 1.0'),
                    ["bad.toml", "servo.bogus_gain: unknown key"]),
    "wrong_type": ("calibrate", _edit("width = 320", 'width = "wide"'), ["bad.toml", "camera.width"]),
    "nan": ("plan", _edit("fx = 400.0", "fx = nan"), ["bad.toml", "camera.fx: must be a finite number"]),
    "negative_focal": ("calibrate", _edit("fx = 400.0", "fx = -400.0"), ["bad.toml", "camera.fx", "greater than 0"]),
    "zero_focal": ("servo", _edit("fy = 400.0", "fy = 0.0"), ["bad.toml", "camera.fy", "greater than 0"]),
    "zero_image_size": ("calibrate", _edit("height = 240", "height = 0"), ["bad.toml", "camera.height"]),
    "three_marks": ("calibrate", _marks("[[0.0, 0.0], [0.1, 0.0], [0.0, 0.1]]"),
                    ["bad.toml", "scene.marks_m", "at least 4 marks"]),
    "collinear_marks": ("calibrate", _marks("[[-0.075, 0.0], [-0.025, 0.0], [0.025, 0.0], [0.075, 0.0]]"),
                        ["bad.toml", "scene.marks_m", "collinear"]),
    "target_behind_camera": ("plan", lambda t: t.replace("[40.0, 30.0, 50.0]", "[0.0, 0.0, 0.0]").replace(
        "[-6.0, 8.0, 15.0]", "[180.0, 0.0, 0.0]"), ["bad.toml", "scene.displacement_thetau_deg", "behind the camera"]),
    "target_outside_initial_image": ("plan", lambda t: t.replace("[40.0, 30.0, 50.0]", "[150.0, 0.0, 0.0]").replace(
        "[-6.0, 8.0, 15.0]", "[0.0, 0.0, 0.0]"), ["bad.toml", "scene.displacement_t_mm", "initial image",
                                                  "not inside the 320x240 image"]),
    "unreachable_pose": ("calibrate", _edit("[40.0, 30.0, 50.0]", "[0.0, 0.0, -500.0]"),
                         ["bad.toml", "scene.displacement_t_mm", "outside the gantry's workspace"]),
    "non_rigid_hand_eye": ("servo", _append(HAND_EYE_NOT_RIGID), ["bad.toml", "scene.hand_eye.matrix", "not a rotation"]),
    "occlude_missing_mark": ("servo", _append("\n[faults]\nocclude_mark = 7\nocclude_frames = 3\n"),
                             ["bad.toml", "faults.occlude_mark = 7", "4 marks"]),
}  # fmt: skip


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    return run_stages(ci_config("planned_known"), tmp_path_factory.mktemp("bad_input") / "run",
                      stages=("calibrate", "plan"))  # fmt: skip


def _invoke(*args: str):
    return runner.invoke(app, [*args, "--quiet"])


def _assert_refused(r, needles: list[str]) -> str:
    msg = r.output.strip()
    assert r.exit_code == 2, (r.exit_code, r.output)
    assert "\n" not in msg, f"not one line: {msg!r}"
    assert msg.startswith("error: "), msg
    for needle in needles:
        assert needle in msg, f"{needle!r} not in {msg!r}"
    return msg


@pytest.mark.parametrize("case", list(CASES))
def test_bad_config_exits_2_naming_the_field_and_keeps_the_run(run_dir, tmp_path, case):
    stage, edit, needles = CASES[case]
    bad = tmp_path / "bad.toml"
    bad.write_text(edit(BASE))
    before = snapshot(run_dir)
    r = _invoke(stage, "--config", str(bad), "--out", str(run_dir), "--force")
    _assert_refused(r, needles)
    assert snapshot(run_dir) == before


def test_bad_override_exits_2(run_dir):
    before = snapshot(run_dir)
    cfg = str(ci_config("planned_known"))
    _assert_refused(_invoke("plan", "--config", cfg, "--out", str(run_dir), "--force", "--set", "servo.gain"),
                    ["--set 'servo.gain': expected KEY=VALUE"])  # fmt: skip
    _assert_refused(_invoke("plan", "--config", cfg, "--out", str(run_dir), "--force", "--set", "camera.fx=nan"),
                    ["camera.fx: must be a finite number"])  # fmt: skip
    assert snapshot(run_dir) == before


def test_missing_files_exit_2_naming_them(tmp_path):
    r = _invoke("calibrate", "--config", str(tmp_path / "nope.toml"), "--out", str(tmp_path / "o"))
    _assert_refused(r, ["nope.toml: config file not found"])
    empty = tmp_path / "empty"
    empty.mkdir()
    _assert_refused(_invoke("plan", "--config", str(ci_config("planned_known")), "--out", str(empty)),
                    [str(empty / "calibrate.mcap"), "missing input"])  # fmt: skip
    _assert_refused(_invoke("analyze", "--out", str(empty)), ["plan.mcap: missing input"])
    assert list(empty.iterdir()) == []
    _assert_refused(runner.invoke(app, ["doctor", str(tmp_path / "none.mcap")]), ["none.mcap: no such file"])
    _assert_refused(runner.invoke(app, ["inspect", str(tmp_path / "none.mcap")]), ["none.mcap", "does not exist"])


def test_truncated_input_log_exits_2_naming_it(run_dir, tmp_path):
    work = tmp_path / "run"
    shutil.copytree(run_dir, work)
    cal = work / "calibrate.mcap"
    cal.write_bytes(cal.read_bytes()[: cal.stat().st_size // 2])
    before = snapshot(work)
    r = _invoke("plan", "--config", str(ci_config("planned_known")), "--out", str(work), "--force")
    _assert_refused(r, [str(cal), "truncated or unfinished MCAP file", "vsplan doctor"])
    assert snapshot(work) == before


def test_log_of_the_wrong_stage_exits_2_naming_it(run_dir, tmp_path):
    work = tmp_path / "run"
    shutil.copytree(run_dir, work)
    shutil.copy(work / "calibrate.mcap", work / "plan.mcap")
    before = snapshot(work)
    r = _invoke("servo", "--config", str(ci_config("planned_known")), "--out", str(work))
    _assert_refused(r, [str(work / "plan.mcap"), "wrong stage: this is a 'calibrate' log, expected a 'plan' log"])
    assert snapshot(work) == before


def test_corrupt_input_log_exits_2_naming_it(run_dir, tmp_path):
    """Bytes flipped inside a chunk (the file still ends with its footer): the chunk CRC catches it."""
    from vsplan.logging import doctor

    work = tmp_path / "run"
    shutil.copytree(run_dir, work)
    plan = work / "plan.mcap"
    data = bytearray(plan.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 8] = bytes(b ^ 0xFF for b in data[mid : mid + 8])
    plan.write_bytes(bytes(data))
    assert not doctor(plan).healthy
    before = snapshot(work)
    r = _invoke("servo", "--config", str(ci_config("planned_known")), "--out", str(work))
    _assert_refused(r, [str(plan), "corrupt MCAP file"])
    assert snapshot(work) == before
