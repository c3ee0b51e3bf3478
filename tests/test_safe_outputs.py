"""Stages never overwrite a run's outputs without --force, write every output under a temporary name and
rename it when complete, and leave no temporary file behind.

Run directory: configs/ci/planned_known.toml through the four stages (CLI ``vsplan run``).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from _reliability import ci_config, snapshot
from typer.testing import CliRunner

from vsplan.cli import app
from vsplan.stages.analyze import ANALYZE_OUTPUTS

runner = CliRunner()
CFG = str(ci_config("planned_known"))
OUTPUTS = ["calibrate.mcap", "plan.mcap", "servo.mcap", *(f"analyze/{n}" for n in ANALYZE_OUTPUTS)]


def _invoke(*args: str):
    return runner.invoke(app, [*args, "--quiet"])


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("safe") / "run"
    r = _invoke("run", "--config", CFG, "--out", str(out))
    assert r.exit_code == 0, r.output
    return out


def test_run_writes_every_output_and_no_temporary_file(run_dir):
    files = snapshot(run_dir)
    assert sorted(files) == sorted(OUTPUTS)
    assert not list(run_dir.rglob("*.partial"))


@pytest.mark.parametrize(
    ("stage", "existing"),
    [("calibrate", "calibrate.mcap"), ("plan", "plan.mcap"), ("servo", "servo.mcap"),
     ("analyze", "analyze/figure.png")],
)  # fmt: skip
def test_every_stage_refuses_to_overwrite_without_force(run_dir, stage, existing):
    before = snapshot(run_dir)
    args = ["analyze", "--out", str(run_dir)] if stage == "analyze" else [stage, "--config", CFG, "--out", str(run_dir)]
    r = _invoke(*args)
    assert r.exit_code == 2, r.output
    assert f"{run_dir / existing}: already exists (use --force to overwrite it)" in r.output
    assert snapshot(run_dir) == before


@pytest.mark.parametrize("name", [n for n in ANALYZE_OUTPUTS if n != "analyze.mcap"])
def test_analyze_refuses_when_any_of_its_outputs_exists(run_dir, tmp_path, name):
    """E.g. an analysis interrupted after its figure: analyze.mcap is missing, the figure must survive."""
    work = tmp_path / "run"
    shutil.copytree(run_dir, work)
    for other in ANALYZE_OUTPUTS:
        if other != name:
            (work / "analyze" / other).unlink()
    before = snapshot(work)
    r = _invoke("analyze", "--out", str(work))
    assert r.exit_code == 2, r.output
    assert f"{work / 'analyze' / name}: already exists" in r.output
    assert snapshot(work) == before


def test_force_replaces_each_output_by_a_rename(run_dir, tmp_path):
    """With --force every output is a new file (new inode: written aside, then renamed over the old one),
    never rewritten in place; no ``.partial`` is left."""
    work = tmp_path / "run"
    shutil.copytree(run_dir, work)
    inodes = {n: (work / n).stat().st_ino for n in OUTPUTS}
    r = _invoke("run", "--config", CFG, "--out", str(work), "--force")
    assert r.exit_code == 0, r.output
    for n in OUTPUTS:
        assert (work / n).stat().st_ino != inodes[n], f"{n} was rewritten in place"
    assert not list(work.rglob("*.partial"))


def test_truncated_or_wrong_stage_servo_log_is_refused_by_analyze(run_dir, tmp_path):
    work = tmp_path / "run"
    shutil.copytree(run_dir, work)
    shutil.rmtree(work / "analyze")
    servo = work / "servo.mcap"
    data = servo.read_bytes()
    servo.write_bytes(data[: len(data) - 100])
    before = snapshot(work)
    r = _invoke("analyze", "--out", str(work))
    assert r.exit_code == 2 and f"{servo}: truncated or unfinished MCAP file" in r.output, r.output
    assert snapshot(work) == before
    shutil.copy(work / "plan.mcap", servo)
    before = snapshot(work)
    r = _invoke("analyze", "--out", str(work))
    assert r.exit_code == 2 and f"{servo}: wrong stage: this is a 'plan' log" in r.output, r.output
    assert snapshot(work) == before and not (work / "analyze").exists()
