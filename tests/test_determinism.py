"""Same config and seed -> the same decoded messages and metrics, stage by stage (not the same bytes: the
MCAP header and the vsplan.run record carry library versions and the work tree's state).

Ignored: wall-clock fields (``planning_time_s``, ``wall_time_s``) and machine metadata (``git_dirty``,
versions). Everything else -- every topic, every message, every field, log times, schemas, the resolved
config and seed, the fault record -- must be equal exactly (JSON decoding makes NaN ``null``, so ``==`` is
exact).
"""

from __future__ import annotations

import json

import pytest
from _reliability import ci_config, decoded, first_difference, run_stages

CASE = "planned_planar_20pct"  # calibration estimated, +20 % errors injected, planar plan, 41 servo frames


@pytest.fixture(scope="module")
def twin_runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("determinism")
    over = {"faults.pixel_noise_px": 0.3, "faults.drop_fraction": 0.1}  # the seeded generators are exercised too
    return [run_stages(ci_config(CASE), base / name, overrides=over) for name in ("a", "b")]


@pytest.mark.parametrize("stage", ["calibrate", "plan", "servo", "analyze/analyze"])
def test_every_decoded_message_is_identical(twin_runs, stage):
    a, b = (decoded(d / f"{stage}.mcap") for d in twin_runs)
    assert a["topics"], stage
    if stage == "servo":
        assert "vsplan.faults" in a["metadata"] and json.loads(a["metadata"]["vsplan.faults"]["dropped_frames"])
    diff = first_difference(a, b)
    assert diff is None, f"{stage}.mcap differs between two identical runs at {diff}"


def test_metrics_are_identical(twin_runs):
    a, b = (json.loads((d / "analyze" / "metrics.json").read_text()) for d in twin_runs)
    for m in (a, b):
        m.pop("wall_time_s")
    assert a == b


def test_another_seed_changes_the_calibration(twin_runs, tmp_path):
    """The comparison is not vacuous: seed 1 draws other calibration views, hence another K estimate."""
    other = run_stages(ci_config(CASE), tmp_path / "seed1", stages=("calibrate",), overrides={"seed": 1})
    a = decoded(twin_runs[0] / "calibrate.mcap")
    b = decoded(other / "calibrate.mcap")
    diff = first_difference(a["topics"]["/calibrate/result"], b["topics"]["/calibrate/result"])
    assert diff is not None
    assert "K_estimated" in diff, diff
