"""Issue 13 items 1-2: servoing through partial occlusion, and online replanning after a push or a target move.

Projection mode (ProjectionPlant, exact projections) for the closed-loop properties, the tracker's prediction
on synthetic blobs, and the pipeline at CI size (configs/ci/planned_known.toml, 320x240, PyBullet gantry, servo
stage only) for the physical occlusion, the push and the target move. Measured values are in the comments.
"""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from _reliability import ci_config, run_stages

from vsplan.camera import Intrinsics
from vsplan.cases import make_case, square_target
from vsplan.config import ServoConfig
from vsplan.control import TrajectoryTrackingIBVS
from vsplan.control.replanning import ReplanningTracker
from vsplan.geometry import inv_pose, make_pose, pose_error, pose_from_thetau
from vsplan.logging import read_mcap
from vsplan.planning import plan_known_target
from vsplan.servo.faults import FaultSettings, FaultyPlant
from vsplan.servo.loop import Outcome, ServoSettings, run_servo
from vsplan.servo.projection import ProjectionPlant
from vsplan.vision.blobs import Blob
from vsplan.vision.mark_tracking import MarkTracker, propagate_affine

INTR = Intrinsics(800.0, 800.0, 320.0, 240.0, 640, 480)
K = INTR.K
GMO = make_pose(np.eye(3), [0.0, 0.0, 0.4])
# 40 deg and 12 cm: a few seconds of reference, in view all the way
GMI = GMO @ pose_from_thetau([0, 0, 0], np.deg2rad([10.0, -8.0, 35.0])) @ inv_pose(GMO)
GMI = GMI @ make_pose(np.eye(3), [0.05, -0.04, -0.10])
CASE = make_case(INTR, square_target(0.15), GMO, GMI)
DT = 0.04
SV = ServoConfig()
PLAN = plan_known_target(CASE.model_points, CASE.s_init, CASE.s_goal, K, INTR.image_size)


def _tracker() -> TrajectoryTrackingIBVS:
    return TrajectoryTrackingIBVS.from_plan(PLAN, K, DT, lam=SV.tracking_gain, lam_final=SV.final_gain,
                                            feedforward="forward", integral_gain=SV.integral,
                                            **SV.reference_timing(640))  # fmt: skip


def _settings(**kw) -> ServoSettings:
    kw.setdefault("max_occlusion_s", 1.0)
    return ServoSettings(CASE.s_goal, np.eye(4), max_time_s=30.0, **kw)


def _run(faults: FaultSettings, ctl=None, **kw):
    plant = FaultyPlant(ProjectionPlant.from_case(CASE, dt=DT), faults)
    return run_servo(plant, ctl or _tracker(), _settings(**kw))


# ------------------------------------------------------------------------------------ partial occlusion
def test_one_hidden_mark_the_loop_servos_on_three_and_converges():
    assert PLAN.converged
    ctl = _tracker()
    r = _run(FaultSettings(occlude_mark=2, occlude_start_frame=20, occlude_frames=10), ctl)
    assert r.outcome is Outcome.CONVERGED, r.message
    used = r.record["marks_used"]
    assert used.shape == (r.frame + 1, 4)
    assert not used[20:30, 2].any() and used[20:30, [0, 1, 3]].all()  # mark 2 left out while hidden ...
    assert used[30, 2] and used[:20].all()  # ... and used again once measured
    assert r.record["lost"][20:30].all() and not r.record["lost"][30:].any()
    assert 20 < ctl.K_end  # the occlusion falls while the reference moves


def test_without_partial_servoing_the_first_hidden_frame_ends_the_run():
    r = _run(FaultSettings(occlude_mark=2, occlude_start_frame=20, occlude_frames=10), max_occlusion_s=0.0)
    assert r.outcome is Outcome.FEATURE_LOST and r.frame == 20
    assert "mark 2 not measured" in r.message


def test_two_hidden_marks_are_fewer_than_the_task_needs():
    r = _run(FaultSettings(occlude_mark=(1, 2), occlude_start_frame=20, occlude_frames=10))
    assert r.outcome is Outcome.FEATURE_LOST and r.frame == 20
    assert "(2 of 4 marks measured, 3 needed)" in r.message


def test_an_occlusion_longer_than_max_occlusion_s_ends_the_run():
    r = _run(FaultSettings(occlude_mark=2, occlude_start_frame=20, occlude_frames=40), max_occlusion_s=0.5)
    # 0.5 s = 12.5 frames: frames 20..31 (0.48 s) are servoed on three marks, frame 32 is the 13th (0.52 s)
    assert r.outcome is Outcome.FEATURE_LOST and r.frame == 32, r.message
    assert "max_occlusion_s = 0.5 s" in r.message


def test_three_collinear_marks_do_not_give_a_rank_6_interaction_matrix():
    s, Z = PLAN.features[:1].repeat(3, axis=0), PLAN.depths[:1].repeat(3, axis=0)
    s = s.copy()
    s[:, 1] = 0.5 * (s[:, 0] + s[:, 2])  # marks 0, 1, 2 on an image line ...
    Z = np.full_like(Z, 0.4)  # ... at one depth: collinear in space, L of the three is singular
    ctl = TrajectoryTrackingIBVS(s, Z, K, DT, lam=2.0, lam_final=0.5, integral_gain=0.0)
    meas = s[0].copy()
    meas[3] = np.nan
    T, info = ctl.twist(meas, 0)
    assert not np.any(np.isfinite(T)) and "rank-6" in info["lost"]
    meas = PLAN.features[0].copy()
    meas[3] = np.nan
    T, info = _tracker().twist(meas, 0)  # three corners of the square: full rank
    assert np.all(np.isfinite(T)) and list(info["marks_used"]) == [True, True, True, False]


def test_the_tracker_predicts_a_hidden_mark_and_reacquires_it():
    # marks moving by a similarity (rotation 2 deg + scale 1.01 + shift) per frame: affine, so exact
    A = 1.01 * np.array([[np.cos(0.035), -np.sin(0.035)], [np.sin(0.035), np.cos(0.035)]])
    b = np.array([3.0, -2.0])
    pos = np.array([[100.0, 100.0], [200.0, 100.0], [200.0, 200.0], [100.0, 200.0]])

    def blob(p):
        return Blob(centroid=np.array(p, dtype=float), area=300, bbox=(0, 0, 1, 1), touches_border=False)

    tr = MarkTracker(4, gate=15.0)
    tr.initialize([blob(p) for p in pos], pos)
    for k in range(12):
        pos = pos @ A.T + b
        seen = [0, 1, 3] if 2 <= k < 10 else [0, 1, 2, 3]
        res = tr.update([blob(pos[j]) for j in seen])
        if 2 <= k < 10:
            assert res.status[2] == "missing" and np.isnan(res.features[2, 0])
            np.testing.assert_allclose(res.predicted[2], pos[2], atol=1e-6)  # exact for an affine motion
        else:
            assert res.lost is None
    # the mark moved 8 frames x ~9 px while hidden, beyond the 15 px gate from its last position: re-acquired
    # only because its prediction followed it
    np.testing.assert_allclose(res.features[2], pos[2])
    np.testing.assert_allclose(propagate_affine(pos[:3], pos[:3] @ A.T + b, pos[3:]), pos[3:] @ A.T + b)


# --------------------------------------------------------------------------------------------- replanning
def _replanning(replan_px: float = 20.0) -> ReplanningTracker:
    def replan(s_now):
        return plan_known_target(CASE.model_points, s_now, PLAN.features[-1], K, INTR.image_size)

    def build(plan):
        return TrajectoryTrackingIBVS.from_plan(plan, K, DT, lam=SV.tracking_gain, lam_final=SV.final_gain,
                                                feedforward="forward", integral_gain=SV.integral,
                                                **SV.reference_timing(640))  # fmt: skip

    return ReplanningTracker(build(PLAN), replan, build, replan_px)


def test_a_push_triggers_a_replan_from_the_current_image_and_the_run_converges():
    push = FaultSettings(push_start_s=1.0, push_duration_s=0.2, push_twist=(0.3, 0.0, 0.0, 0.0, 0.5, 0.0))
    plant = FaultyPlant(ProjectionPlant.from_case(CASE, dt=DT), push)
    ctl = _replanning()
    r = run_servo(plant, ctl, _settings(settle_s=10.0))
    assert r.outcome is Outcome.CONVERGED, r.message
    assert plant.log.pushed == list(range(25, 30))
    # one replan (frame 26, 37.9 px > 20 px): the error grows again while the push lasts (64 px at frame 29), but
    # the next replan is allowed only MIN_REPLAN_INTERVAL_S later (frame 51), where the error is 0.47 px
    assert len(r.events) == 1, r.events
    ev = r.events[0]
    assert 25 <= ev["frame"] <= 30 and ev["cause"].startswith("tracking error")
    assert ev["plan_status"] == "converged" and ev["plan_steps"] > 1
    # after the replan the reference starts at the current image: the tracking error restarts at 0 (0.0 px
    # measured: the new reference's first point is the measured image; 1e-6 px leaves only rounding)
    te = r.record["tracking_error_px"]
    assert te[ev["frame"]] < 1e-6 and te[ev["frame"] - 1] < 1.0  # (0.026 px the frame before: the push's first)


#: The plate turned 75 deg about its normal and slid 40 mm in one control period (frame 25): far beyond what the
#: tracking law pulls back without a plan (test below)
FAST_MOVE = FaultSettings(target_move_s=1.0, target_move_duration_s=DT,
                          target_move=make_pose(pose_from_thetau([0, 0, 0], np.deg2rad([0.0, 0.0, 75.0]))[:3, :3],
                                                [0.04, 0.0, 0.0]))  # fmt: skip


def test_a_moved_target_moves_the_goal_and_a_replan_reaches_it():
    """The fast move needs a replan: the plain tracking law loses a mark, the replanned one reaches the moved goal."""
    plant = FaultyPlant(ProjectionPlant.from_case(CASE, dt=DT), FAST_MOVE)
    r = run_servo(plant, _replanning(), _settings(settle_s=10.0))
    assert r.outcome is Outcome.CONVERGED, r.message
    assert plant.log.target_moved == 25
    # one replan, the frame after the move (measured 26: tracking error 230-290 px > 20 px)
    assert len(r.events) == 1 and 25 <= r.events[0]["frame"] <= 27, r.events
    assert r.events[0]["cause"].startswith("tracking error") and r.events[0]["plan_status"] == "converged"
    # converged means at the *moved* goal: the camera is where the goal frame went with the target (0.005 mm
    # and 0.0004 deg measured; the tolerances are the servo's convergence test's)
    wMg = plant.target_pose() @ inv_pose(CASE.gMo)
    dt_m, dr = pose_error(wMg, r.record["wMc"][-1])
    assert dt_m < 2e-3 and dr < np.deg2rad(0.2)
    # ... and it was needed: the same move without replanning drives mark 0 out of the image at frame 27
    # (margin -104 px), the tracking law closing a 290 px error in one linearized step
    plain = FaultyPlant(ProjectionPlant.from_case(CASE, dt=DT), FAST_MOVE)
    r = run_servo(plain, _tracker(), _settings(settle_s=10.0))
    assert r.outcome is Outcome.FEATURE_LOST and 25 <= r.frame <= 35 and "left the image" in r.message, r.message


# ---------------------------------------------------------------------------- the pipeline, rendered, CI size
@pytest.fixture(scope="module")
def planned(tmp_path_factory):
    return run_stages(ci_config("planned_known"), tmp_path_factory.mktemp("occl") / "base",
                      stages=("calibrate", "plan"))  # fmt: skip


def _servo_stage(planned, tmp_path, **over):
    out = tmp_path / "run"
    out.mkdir(parents=True)
    for name in ("calibrate.mcap", "plan.mcap"):
        shutil.copy(planned / name, out / name)
    run_stages(ci_config("planned_known"), out, stages=("servo",), overrides=over)
    log = read_mcap(out / "servo.mcap")
    return log, log.messages("/servo/outcome")[-1][1]


def test_stage_servos_through_a_physical_occlusion_and_logs_the_marks_used(planned, tmp_path):
    log, outcome = _servo_stage(planned, tmp_path, **{"faults.occlude_mark": 2, "faults.occlude_start_frame": 5,
                                                      "faults.occlude_frames": 10, "servo.max_occlusion_s": 1.0})  # fmt: skip
    assert outcome["outcome"] == "converged", outcome["message"]
    s = log.array("/servo/state", "s")
    used = np.array([m[1]["marks_used"] for m in log.messages("/servo/state")][: outcome["frame"]])
    assert np.all(np.isnan(s[5:15, 2])) and np.all(np.isfinite(s[15:, 2]))  # hidden, then re-acquired
    assert not used[5:15, 2].any() and used[5:15, [0, 1, 3]].all() and used[15:, 2].all()
    assert json.loads(log.metadata["vsplan.faults"]["occluded_frames"]) == list(range(5, 15))


def test_stage_push_and_target_move_replan_and_converge(planned, tmp_path):
    push = {"faults.push_time_s": 0.4, "faults.push_duration_s": 0.2, "faults.push_twist": [0.15, 0.0, 0.0, 0.0, 15.0, 0.0],
            "servo.replan_px": 10.0}  # fmt: skip
    log, outcome = _servo_stage(planned, tmp_path / "push", **push)
    assert outcome["outcome"] == "converged", outcome["message"]
    events = json.loads(log.metadata["vsplan.events"]["events"])
    assert events and events[0]["cause"].startswith("tracking error") and events[0]["plan_status"] == "converged"
    # the plate slides 20 mm and turns 75 deg about its normal over 0.5 s (frames 10-22); the stale reference's
    # tracking error reaches 11.4 px at frame 11 and 31.6 px at frame 22 (without replanning): one replan
    move = {"faults.target_move_time_s": 0.4, "faults.target_move_t_mm": [20.0, 0.0, 0.0],
            "faults.target_move_rotvec_deg": [0.0, 0.0, 75.0], "servo.replan_px": 10.0}  # fmt: skip
    log, outcome = _servo_stage(planned, tmp_path / "move", **move)
    assert outcome["outcome"] == "converged", outcome["message"]
    assert json.loads(log.metadata["vsplan.faults"]["target_moved_frame"]) == 10
    events = json.loads(log.metadata.get("vsplan.events", {}).get("events", "[]"))  # no record: no replan
    assert len(events) >= 1 and 10 < events[0]["frame"] <= 22, events  # measured: 1, at frame 11
    assert events[0]["cause"].startswith("tracking error") and events[0]["plan_status"] == "converged"
    # the new reference starts at the measured image: the tracking error restarts at 0 (0.0 measured)
    assert log.array("/servo/state", "tracking_error_px")[events[0]["frame"]] < 1e-6
    # Rendered, this slide is also absorbed without replanning (converged, 0.38 px); the move that needs a replan
    # (a one-frame jump, test_a_moved_target_moves_the_goal_and_a_replan_reaches_it) moves the marks 20-37 px
    # in one frame, beyond the mark tracker's 15 px gate, with or without replanning.
