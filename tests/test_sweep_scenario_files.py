"""Scenario files (``[scenarios] file = "PATH"``): explicit scenes replace the random draw.

A drawn sweep's trials written as a scenario file (CSV or Parquet) and replayed give the same rows; a row that
fails the acceptance is ``invalid_scenario`` (not redrawn); a bad file is a named error.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from vsplan.config import ConfigError
from vsplan.errors import ScenarioFileError
from vsplan.sweep.scenarios import (
    INITIAL_COLUMNS,
    SIDE_COLUMN,
    TARGET_COLUMNS,
    camera_plane_side,
    draw_scenario,
    read_scenario_file,
    trial_count,
    write_scenario_file,
)
from vsplan.sweep.sweep_config import load_sweep_config, sweep_config_from_dict
from vsplan.sweep.trial import NONDETERMINISTIC_COLUMNS, run_trial

#: Broad scenes with calibration errors and pixel noise, so the replay must also reproduce those streams.
DRAWN = {
    "name": "replay",
    "seed": 31,
    "trials": 5,
    "methods": ["planned_known", "planned_planar", "ibvs_mean", "vs25d"],
    "displacement": {"rotation_deg": {"range": [20, 120]}, "translation_mm": {"range": [0, 300]}},
    "target": {"side_mm": {"range": [80, 250]}, "tilt_deg": {"range": [0, 60]}, "yaw_deg": {"range": [-180, 180]},
               "offset_mm": {"range": [0, 60]}, "distance_m": {"range": [0.3, 0.7]}},
    "calibrate": {"intrinsics_error": {"range": [0, 0.2]}, "d_star_error": {"range": [-0.2, 0.2]}},
    "faults": {"pixel_noise_px": {"range": [0, 0.3]}},
}  # fmt: skip

#: Columns that describe how a drawn scene was found (draws, rejections), not the scene.
DRAW_COLUMNS = ("draws", "rejected_marks", "rejected_desired_view", "rejected_initial_view", "rejected_behind_plane")


#: Scene parameters a replay recomputes from gMo / gMi (the poses themselves are identical).
DERIVED = ("rotation_deg", "axis_x", "axis_y", "axis_z", "translation_mm", "direction_x", "direction_y",
           "direction_z", "side_mm", "tilt_deg", "yaw_deg", "offset_mm", "distance_m")  # fmt: skip


def _rows(cfg, n):
    df = pd.DataFrame([row for i in range(n) for row in run_trial(cfg, i)])
    return df.drop(columns=[*NONDETERMINISTIC_COLUMNS, *DRAW_COLUMNS])


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_drawn_trials_replayed_from_a_scenario_file_give_the_same_rows(tmp_path, suffix):
    cfg = sweep_config_from_dict(DRAWN)
    path = write_scenario_file([draw_scenario(cfg, i) for i in range(cfg.trials)], tmp_path / f"scenes{suffix}")
    replay = sweep_config_from_dict({**DRAWN, "scenarios": {"file": str(path)}})
    assert trial_count(replay) == 5
    drawn, replayed = _rows(cfg, 5), _rows(replay, 5)
    assert set(drawn["outcome"]) >= {"converged"}  # the comparison covers real runs
    # The file holds the rotation vectors gMo and gMi were built from, to 17 digits: the same matrices, hence
    # bit-identical plans and servo runs. Only the scene's descriptive parameters are recomputed from the poses
    # (tilt and yaw by decomposing gRo, the axis by normalizing), which moves them by ~1e-14.
    pd.testing.assert_frame_equal(replayed.drop(columns=list(DERIVED)), drawn.drop(columns=list(DERIVED)))
    pd.testing.assert_frame_equal(replayed[list(DERIVED)], drawn[list(DERIVED)], check_exact=False, rtol=0, atol=1e-9)


def _scene_row(**kw):
    row = dict.fromkeys(TARGET_COLUMNS, 0.0) | {"target_t_z": 0.4, SIDE_COLUMN: 0.15}
    return row | kw


def test_rows_failing_the_acceptance_are_invalid_scenarios_not_redrawn(tmp_path):
    rows = pd.DataFrame([
        _scene_row(),  # the paper's target, the paper's displacement: valid
        _scene_row(target_rotvec_x=math.pi),  # the marks face away from the goal camera
        _scene_row(target_t_x=1.0),  # the target is out of the desired image
    ])  # fmt: skip
    path = tmp_path / "scenes.csv"
    rows.to_csv(path, index=False)
    cfg = sweep_config_from_dict({"methods": ["planned_known", "ibvs_desired"], "scenarios": {"file": str(path)}})
    assert trial_count(cfg) == 3
    ok, behind, outside = (run_trial(cfg, i) for i in range(3))
    assert [r["outcome"] for r in ok] == ["converged", "feature_lost"]  # README: the paper's case
    for rows_, reason in ((behind, "behind_plane"), (outside, "desired_view")):
        assert [r["outcome"] for r in rows_] == ["invalid_scenario", "invalid_scenario"]
        assert all(f"row {rows_[0]['trial']}: {reason}" in r["message"] for r in rows_), rows_[0]["message"]
        assert all(r["draws"] == 1 for r in rows_)
    sc = draw_scenario(cfg, 1)
    assert camera_plane_side(sc.gMo, np.eye(4)) == pytest.approx(-0.4)


def test_initial_pose_columns_replace_the_displacement_section(tmp_path):
    gMi_rotvec, gMi_t = [0.1, -0.2, 0.3], [0.02, -0.03, -0.05]
    row = _scene_row(**dict(zip(INITIAL_COLUMNS, [*gMi_rotvec, *gMi_t], strict=True)))
    pd.DataFrame([row]).to_parquet(tmp_path / "s.parquet", index=False)
    cfg = sweep_config_from_dict({"scenarios": {"file": str(tmp_path / "s.parquet")}})
    sc = draw_scenario(cfg, 0)
    np.testing.assert_allclose(sc.gMi[:3, 3], gMi_t)
    assert sc.rotation_deg == pytest.approx(np.rad2deg(np.linalg.norm(gMi_rotvec)))
    assert sc.tilt_deg == pytest.approx(0.0) and sc.side_mm == pytest.approx(150.0)
    # without them, [displacement] (default: the paper's) gives gMi
    pd.DataFrame([_scene_row()]).to_csv(tmp_path / "p.csv", index=False)
    paper = draw_scenario(sweep_config_from_dict({"scenarios": {"file": str(tmp_path / "p.csv")}}), 0)
    np.testing.assert_allclose(paper.gMi, draw_scenario(sweep_config_from_dict({}), 0).gMi, atol=1e-15)


def test_tilt_and_yaw_of_a_file_row_are_those_of_the_drawn_parameterization():
    cfg = sweep_config_from_dict(DRAWN)
    for i in range(4):
        sc = draw_scenario(cfg, i)
        from vsplan.sweep.scenarios import _tilt_yaw_deg

        tilt, yaw = _tilt_yaw_deg(sc.gMo[:3, :3])
        assert tilt == pytest.approx(sc.tilt_deg, abs=1e-9)
        assert (yaw - sc.yaw_deg + 180.0) % 360.0 - 180.0 == pytest.approx(0.0, abs=1e-7)


@pytest.mark.parametrize(
    ("content", "match"),
    [
        ("target_rotvec_x,target_rotvec_y\n0,0\n", r"missing column\(s\) \['target_rotvec_z'"),
        (
            ",".join([*TARGET_COLUMNS, SIDE_COLUMN]) + "\n0,0,0,0,0,0.4,0.15\n0,0,0,0,0,nan,0.15\n",
            "column target_t_z, row 1: not a finite number",
        ),
        (
            ",".join([*TARGET_COLUMNS, SIDE_COLUMN]) + "\n0,0,0,0,0,0.4,-0.1\n",
            "column side_m, row 0: the side must be > 0",
        ),
        (
            ",".join([*TARGET_COLUMNS, SIDE_COLUMN, "initial_t_x"]) + "\n0,0,0,0,0,0.4,0.15,0\n",
            "all initial-pose columns or none",
        ),
        (",".join([*TARGET_COLUMNS, SIDE_COLUMN]) + "\n", "no rows"),
    ],
    ids=["missing_column", "nan", "side", "partial_initial", "empty"],
)
def test_bad_scenario_files_are_named_errors(tmp_path, content, match):
    path = tmp_path / "bad.csv"
    path.write_text(content)
    with pytest.raises(ScenarioFileError, match=match) as info:
        read_scenario_file(path)
    assert str(path) in str(info.value) and isinstance(info.value, ConfigError)


def test_scenario_file_config_errors(tmp_path):
    with pytest.raises(ScenarioFileError, match="cannot read"):
        read_scenario_file(tmp_path / "absent.csv")
    (tmp_path / "s.txt").write_text("x")
    with pytest.raises(ScenarioFileError, match=".csv or .parquet"):
        read_scenario_file(tmp_path / "s.txt")
    pd.DataFrame([_scene_row(), _scene_row()]).to_csv(tmp_path / "two.csv", index=False)
    cfg = sweep_config_from_dict({"trials": 3, "scenarios": {"file": str(tmp_path / "two.csv")}})
    with pytest.raises(ScenarioFileError, match="trials = 3 but the file has 2 rows"):
        trial_count(cfg)
    # a relative path is relative to the sweep config's directory
    (tmp_path / "sweep.toml").write_text('[scenarios]\nfile = "two.csv"\n')
    assert trial_count(load_sweep_config(tmp_path / "sweep.toml")) == 2


def test_report_counts_invalid_rows_apart_and_names_every_failure(tmp_path):
    from vsplan.sweep.report import failure_classes, summary_table, write_report

    rows = pd.DataFrame([_scene_row(), _scene_row(target_rotvec_x=math.pi), _scene_row(target_t_x=1.0)])
    rows.to_csv(tmp_path / "scenes.csv", index=False)
    cfg = sweep_config_from_dict({"methods": ["planned_known", "ibvs_desired"],
                                  "scenarios": {"file": str(tmp_path / "scenes.csv")}})  # fmt: skip
    out = tmp_path / "sweep"
    out.mkdir()
    df = pd.DataFrame([r for i in range(3) for r in run_trial(cfg, i)])
    df.to_parquet(out / "trials.parquet", index=False)
    table = summary_table(df).set_index("method")
    assert list(table["trials"]) == [1, 1]  # the two invalid rows are no method's trials
    assert table.loc["planned_known", "converged"] == 1 and table.loc["ibvs_desired", "converged"] == 0
    fc = failure_classes(df)
    assert fc[["method", "outcome", "trials"]].values.tolist() == [["ibvs_desired", "feature_lost", 1]]
    assert "left the image" in fc["message"].iloc[0]
    text = write_report(out).read_text()
    assert "2 fail the acceptance" in text and "row 1: behind_plane" in text and "row 2: desired_view" in text
    assert "| ibvs_desired | feature_lost | 1 |" in text


def test_cli_refuses_a_bad_scenario_file_with_exit_code_2(tmp_path):
    from typer.testing import CliRunner

    from vsplan.cli import app

    (tmp_path / "bad.csv").write_text("side_m\n0.1\n")
    (tmp_path / "s.toml").write_text('[scenarios]\nfile = "bad.csv"\n')
    res = CliRunner().invoke(app, ["sweep", "--config", str(tmp_path / "s.toml"), "--out", str(tmp_path / "o"), "-q"])
    assert res.exit_code == 2, res.output
    assert "bad.csv" in res.output and "missing column" in res.output


def test_planning_failures_are_rows_of_their_class_and_counted_in_the_report(tmp_path):
    """An iteration cap of 10 steps on the paper's case: both planned methods end ``iteration_cap``
    (:func:`vsplan.planning.failure_class`), and the summary counts them by class."""
    from vsplan.planning import FAILURE_CLASSES
    from vsplan.sweep.report import planning_failure_counts, write_report

    cfg = sweep_config_from_dict({"trials": 1, "methods": ["planned_known", "planned_planar", "pbvs"],
                                  "plan": {"max_iterations": 10}})  # fmt: skip
    rows = run_trial(cfg, 0)
    assert [r["outcome"] for r in rows[:2]] == ["planning_failed:iteration_cap"] * 2
    assert [r["planning_failure"] for r in rows] == ["iteration_cap", "iteration_cap", ""]
    df = pd.DataFrame(rows)
    counts = planning_failure_counts(df)
    assert list(counts.index) == list(FAILURE_CLASSES) and list(counts.columns) == ["planned_known", "planned_planar"]
    assert counts.loc["iteration_cap"].tolist() == [1, 1] and counts.drop(index="iteration_cap").to_numpy().sum() == 0
    out = tmp_path / "sweep"
    out.mkdir()
    df.to_parquet(out / "trials.parquet", index=False)
    text = write_report(out).read_text()
    assert "| iteration_cap | 1 | 1 |" in text and "| behind_plane | 0 | 0 |" in text
