"""Sweep trials: one row per method, deterministic, planning failures as outcomes; the hand-eye error plant;
per-trial MCAP logs."""

import math

import numpy as np
import pytest

from vsplan.cases import paper_case
from vsplan.geometry import integrate_twist, make_pose, rotvec_to_matrix
from vsplan.logging import read_mcap
from vsplan.servo.projection import ProjectionPlant
from vsplan.sweep.backends import HandEyeErrorPlant
from vsplan.sweep.sweep_config import sweep_config_from_dict
from vsplan.sweep.trial import NONDETERMINISTIC_COLUMNS, run_trial

PAPER_RANDOM = {"target": {"side_mm": {"range": [150, 200]}, "tilt_deg": {"range": [0, 15]},
                           "offset_mm": {"range": [0, 20]}}}  # fmt: skip


def test_hand_eye_error_plant_moves_the_believed_camera_frame_at_the_commanded_screw():
    case = paper_case()
    E = make_pose(rotvec_to_matrix(np.deg2rad([3.0, -2.0, 5.0])), [0.004, -0.003, 0.002])  # cMc_hat
    plant = HandEyeErrorPlant(ProjectionPlant.from_case(case, dt=0.04), E)
    T = np.array([0.05, -0.02, 0.03, 0.2, -0.1, 0.3])
    wMc0 = plant.camera_pose()
    plant.apply_camera_twist(T)
    # The frame the controller believes is the camera, c-hat = c E, moves exactly at T (in c-hat) ...
    np.testing.assert_allclose(plant.camera_pose() @ E, integrate_twist(wMc0 @ E, T, 0.04), atol=1e-12)
    # ... so the true camera does not.
    assert np.abs(plant.camera_pose() - integrate_twist(wMc0, T, 0.04)).max() > 5e-5
    same = HandEyeErrorPlant(ProjectionPlant.from_case(case, dt=0.04), np.eye(4))
    same.apply_camera_twist(T)
    np.testing.assert_allclose(same.camera_pose(), integrate_twist(wMc0, T, 0.04), atol=1e-12)


def test_paper_case_trial_rows_and_outcomes():
    cfg = sweep_config_from_dict({})
    rows = run_trial(cfg, 0)
    assert [r["method"] for r in rows] == list(cfg.methods)
    assert len({frozenset(r) for r in rows}) == 1  # same columns in every row
    by = {r["method"]: r for r in rows}
    for m in ("planned_known", "planned_planar"):  # sec. 5: the planned method keeps the target in view
        assert by[m]["outcome"] == "converged", by[m]["message"]
        assert by[m]["plan_status"] == "converged" and by[m]["plan_steps"] > 100
        assert by[m]["final_error_px"] <= cfg.servo.convergence_px and by[m]["min_margin_px"] > 10
        assert by[m]["final_translation_error_mm"] <= cfg.servo.convergence_translation_mm
    for m in ("ibvs_desired", "pbvs"):  # sec. 5: "classical image-based and position-based visual servoing fail"
        assert by[m]["outcome"] == "feature_lost" and by[m]["category"] == "feature_lost"
        assert "left the image" in by[m]["message"] or "behind" in by[m]["message"]
    for r in rows:
        assert r["trial"] == 0 and r["rotation_deg"] == pytest.approx(168.75, abs=0.01)
        assert r["iterations"] >= 0 and r["sim_time_s"] == pytest.approx(r["iterations"] * cfg.servo.dt)
        assert r["initial_distance_m"] == pytest.approx(np.linalg.norm(paper_case().gMi[:3, 3] - [0, 0, 0.4]))


def test_trial_is_deterministic_with_noise_and_calibration_errors():
    cfg = sweep_config_from_dict({"seed": 4, **PAPER_RANDOM, "faults": {"pixel_noise_px": 0.2},
                                  "calibrate": {"intrinsics_error": 0.2, "d_star_error": 0.2,
                                                  "hand_eye_rotation_deg": 1.0},
                                  "methods": ["planned_planar", "ibvs_current", "vs25d"],
                                  "servo": {"convergence_px": 1.0, "convergence_translation_mm": 3.0, "convergence_rotation_deg": 0.3}})  # fmt: skip
    a, b = run_trial(cfg, 3), run_trial(cfg, 3)

    def strip(rows):
        return [{k: v for k, v in r.items() if k not in NONDETERMINISTIC_COLUMNS} for r in rows]

    assert strip(a) == strip(b)
    assert {r["outcome"] for r in a} <= {"converged", "timeout", "feature_lost", "diverged"}
    c = run_trial(sweep_config_from_dict({**cfg.model_dump(mode="json"), "seed": 5}), 3)
    assert strip(c) != strip(a)


def test_paper_case_with_20_percent_calibration_errors():
    # Fig. 7: +20 % on the intrinsics and on d*; the planned methods still converge, the baselines do not.
    cfg = sweep_config_from_dict({"calibrate": {"intrinsics_error": 0.2, "d_star_error": 0.2},
                                  "methods": ["planned_known", "planned_planar", "ibvs_desired", "pbvs"]})  # fmt: skip
    rows = {r["method"]: r for r in run_trial(cfg, 0)}
    assert rows["planned_known"]["intrinsics_error"] == 0.2 and rows["planned_known"]["d_star_error"] == 0.2
    for m in ("planned_known", "planned_planar"):
        assert rows[m]["outcome"] == "converged", rows[m]["message"]
    assert rows["ibvs_desired"]["outcome"] == rows["pbvs"]["outcome"] == "feature_lost"


def test_planning_failure_is_an_outcome():
    cfg = sweep_config_from_dict({"methods": ["planned_known", "ibvs_desired"], "plan": {"max_iterations": 5}})
    known, ibvs = run_trial(cfg, 0)
    assert known["outcome"] == "planning_failed:iteration_cap" and known["category"] == "planning_failed"
    assert known["plan_status"] == "iteration_cap" and known["iterations"] == -1
    assert math.isnan(known["final_error_px"]) and math.isnan(known["wall_time_s"])
    assert ibvs["outcome"] == "feature_lost"


def test_trial_log_has_state_and_outcome_per_method(tmp_path):
    cfg = sweep_config_from_dict({"methods": ["planned_known", "pbvs"], "plan": {"max_iterations": 5},
                                  "servo": {"max_time_s": 2.0}})  # fmt: skip
    rows = run_trial(cfg, 0, log_dir=tmp_path)
    log = read_mcap(tmp_path / "trial-000000.mcap")
    assert log.stage == "sweep_trial"
    outcomes = [m for _, m in log.messages("/servo/outcome")]
    assert [o["method"] for o in outcomes] == ["planned_known", "pbvs"]
    assert [o["outcome"] for o in outcomes] == [r["outcome"] for r in rows]
    states = [m for _, m in log.messages("/servo/state")]
    assert {s["method"] for s in states} == {"pbvs"}  # the failed plan never servoed
    assert len(states) == rows[1]["iterations"] + 1 == outcomes[1]["frames"]
    case = paper_case()
    assert states[0]["error_px"] == pytest.approx(np.linalg.norm(case.s_init - case.s_goal, axis=1).max(), abs=1e-9)
    assert states[-1]["k"] == rows[1]["iterations"]


def test_sweep_faults_are_the_experiments_and_are_injected():
    """[faults] of a sweep: the experiment's keys; a latency makes the run differ, deterministically."""
    base = {"methods": ["ibvs_desired"], "displacement": {"thetau_deg": [4.0, -5.0, 10.0], "t_mm": [10.0, -10.0, 20.0]}}
    clean = run_trial(sweep_config_from_dict(base), 0)[0]
    late_cfg = sweep_config_from_dict({**base, "faults": {"latency_frames": 3, "drop_fraction": 0.2}})
    late, again = run_trial(late_cfg, 0)[0], run_trial(late_cfg, 0)[0]
    assert clean["outcome"] == late["outcome"] == "converged"
    assert late["iterations"] != clean["iterations"]  # measured: the stale measurements change the run
    assert {k: v for k, v in late.items() if k not in NONDETERMINISTIC_COLUMNS} == {
        k: v for k, v in again.items() if k not in NONDETERMINISTIC_COLUMNS}  # fmt: skip
    hidden = run_trial(sweep_config_from_dict({**base, "faults": {"occlude_mark": 2, "occlude_start_frame": 5,
                                                                  "occlude_frames": 3}}), 0)[0]  # fmt: skip
    assert hidden["outcome"] == "feature_lost" and "occluded at frames 5..7" in hidden["message"]
    assert hidden["iterations"] == 5


def test_goal_view_pose_error_and_the_rule_against_the_pose_the_desired_image_implies():
    """broad_targets with 0.1 px of pixel noise. Taught from one frame, trial 5's desired image is seen exactly from
    a camera 2.43 mm / 0.302 deg from the goal (beyond the 2 mm / 0.2 deg tolerance): the convergence rule checks
    the pose against that camera, so the run converges (it timed out when judged against the true goal), and its
    row keeps the error to the true goal (measured 2.31 mm). Taught from the default 25 frames the desired image's
    own error is 0.28 mm / 0.029 deg. Without noise the error is round-off."""
    from pathlib import Path

    import pandas as pd

    from vsplan.sweep.report import goal_view_timeouts
    from vsplan.sweep.sweep_config import load_sweep_config

    config = Path(__file__).resolve().parents[1] / "configs" / "sweeps" / "broad_targets.toml"
    one = load_sweep_config(
        config, {"methods": ["planned_planar"], "faults.pixel_noise_px": 0.1, "servo.teach_frames": 1}
    )
    r5, r0 = run_trial(one, 5)[0], run_trial(one, 0)[0]
    assert r5["goal_view_beyond_tolerance"] and r5["outcome"] == "converged"
    assert r5["goal_view_pose_error_mm"] == pytest.approx(2.43, abs=0.01)  # measured 2.433 mm
    assert r5["goal_view_pose_error_deg"] == pytest.approx(0.302, abs=0.001)  # measured 0.3021 deg
    # to the true goal the pose cannot be reached (measured 2.31 mm / 0.29 deg, beyond 2 mm / 0.2 deg): the row says so
    assert r5["final_translation_error_mm"] > one.servo.convergence_translation_mm
    assert r5["final_rotation_error_deg"] > one.servo.convergence_rotation_deg
    assert not r0["goal_view_beyond_tolerance"] and r0["outcome"] == "converged"
    assert r0["goal_view_pose_error_mm"] < 1.0 and r0["goal_view_pose_error_deg"] < 0.1  # measured 0.55 / 0.066
    taught = run_trial(load_sweep_config(config, {"methods": ["planned_planar"], "faults.pixel_noise_px": 0.1}), 5)[0]
    assert taught["goal_view_pose_error_mm"] < 0.5 and taught["goal_view_pose_error_deg"] < 0.05  # 0.28 / 0.029
    exact = run_trial(load_sweep_config(config, {"methods": ["planned_planar"]}), 5)[0]
    assert exact["goal_view_pose_error_mm"] < 1e-6 and not exact["goal_view_beyond_tolerance"]
    assert goal_view_timeouts(pd.DataFrame([r5, r0])) is None  # no timeout left to explain
    assert goal_view_timeouts(pd.DataFrame([r0])) is None
