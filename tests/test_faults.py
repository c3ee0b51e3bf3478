"""Fault injection (vsplan.servo.faults, config [faults]): dropped frames, latency, occlusion, pixel noise.

The wrapper is checked frame by frame on the rendering-free ProjectionPlant; the pipeline wiring and the
physical occlusion on the PyBullet plant with configs/ci/planned_known.toml (320x240, servo stage only).
"""

from __future__ import annotations

import json
import math
import shutil

import numpy as np
import pytest
from _reliability import ci_config, run_stages

from vsplan.camera import Intrinsics
from vsplan.cases import make_case, square_target
from vsplan.control import ClassicalIBVS
from vsplan.errors import InvalidInputError
from vsplan.geometry import inv_pose, make_pose, pose_from_thetau, transform_points
from vsplan.logging import read_mcap
from vsplan.servo.faults import FaultSettings, FaultyPlant
from vsplan.servo.loop import Outcome, ServoSettings, run_servo
from vsplan.servo.projection import ProjectionPlant

INTR = Intrinsics(400.0, 400.0, 160.0, 120.0, 320, 240)
GMO = make_pose(np.eye(3), [0.0, 0.0, 0.4])
GMI = (
    GMO
    @ pose_from_thetau([0, 0, 0], np.deg2rad([5.0, -4.0, 12.0]))
    @ inv_pose(GMO)
    @ make_pose(np.eye(3), [0.02, -0.01, -0.03])
)
CASE = make_case(INTR, square_target(0.15), GMO, GMI)
Z_GOAL = transform_points(CASE.gMo, CASE.model_points)[:, 2]
TWIST = np.array([0.01, -0.005, 0.002, 0.01, 0.0, 0.02])


def _plant(**kw) -> ProjectionPlant:
    return ProjectionPlant.from_case(CASE, dt=0.04, **kw)


def _drive(plant, frames: int) -> list:
    """Observe, then move at a constant screw, ``frames`` times; the observations."""
    out = []
    for _ in range(frames):
        out.append(plant.observe())
        plant.apply_camera_twist(TWIST)
    return out


def _servo(plant, max_time_s: float = 20.0):
    ctl = ClassicalIBVS(CASE.s_goal, Z_GOAL, INTR.K, lam=1.0)
    # 1 mm / 0.1 deg (tighter than the 2 mm / 0.2 deg default): the runs are exact projections
    settings = ServoSettings(CASE.s_goal, np.eye(4), max_time_s=max_time_s, tol_translation_m=1e-3,
                             tol_rotation_rad=np.deg2rad(0.1))  # fmt: skip
    return run_servo(plant, ctl, settings)


def test_latency_delivers_the_measurement_of_l_frames_ago():
    truth = [o.features for o in _drive(_plant(), 12)]
    for lat in (1, 3):
        got = [o.features for o in _drive(FaultyPlant(_plant(), FaultSettings(latency_frames=lat)), 12)]
        for k in range(12):
            np.testing.assert_array_equal(got[k], truth[max(0, k - lat)])


def test_dropped_frames_repeat_the_previous_delivery_at_the_expected_rate():
    p = 0.3
    plant = FaultyPlant(_plant(), FaultSettings(drop_fraction=p), rng=np.random.default_rng(5))
    truth = [o.features for o in _drive(_plant(), 400)]
    got = [o.features for o in _drive(plant, 400)]
    dropped = set(plant.log.dropped)
    assert 0 not in dropped
    delivered = truth[0]
    for k in range(400):
        if k in dropped:
            np.testing.assert_array_equal(got[k], got[k - 1])  # stale: the controller gets nothing new
        else:
            delivered = truth[k]
        np.testing.assert_array_equal(got[k], delivered)
    # binomial(399, 0.3): mean 120, sd 9.2 -> 5 sd
    assert abs(len(dropped) - p * 399) < 5 * math.sqrt(399 * p * (1 - p)), len(dropped)
    again = FaultyPlant(_plant(), FaultSettings(drop_fraction=p), rng=np.random.default_rng(5))
    _drive(again, 400)
    assert again.log.dropped == plant.log.dropped  # the seed decides


def test_occlusion_without_occluder_blanks_the_mark_and_names_the_fault():
    st = FaultSettings(occlude_mark=2, occlude_start_frame=3, occlude_frames=4)
    obs = _drive(FaultyPlant(_plant(), st), 9)
    for k, o in enumerate(obs):
        if 3 <= k <= 6:
            assert np.all(np.isnan(o.features[2])) and np.all(np.isfinite(o.features[[0, 1, 3]]))
            assert o.lost == "mark 2 not measured (mark 2 occluded at frames 3..6 (fault injection))"
        else:
            assert o.lost is None and np.all(np.isfinite(o.features))


def test_an_occluded_run_ends_feature_lost_at_the_occlusion():
    st = FaultSettings(occlude_mark=1, occlude_start_frame=10, occlude_frames=5)
    r = _servo(FaultyPlant(_plant(), st))
    assert r.outcome is Outcome.FEATURE_LOST and r.frame == 10
    assert "mark 1 occluded at frames 10..14 (fault injection)" in r.message


@pytest.mark.parametrize(
    ("settings", "frame"),
    # measured convergence frames (clean run: 123); +/-3 frames, ~2.5 % of the run
    [
        (FaultSettings(drop_fraction=0.3), 122),
        (FaultSettings(latency_frames=1), 118),
        (FaultSettings(latency_frames=4), 102),
    ],
    ids=["drop30", "latency1", "latency4"],
)
def test_faulty_runs_converge_only_at_the_true_goal(settings, frame):
    """Motion and ground truth pass through unchanged: 'converged' means the camera really is at the goal."""
    rng = np.random.default_rng(0)
    r = _servo(FaultyPlant(_plant(), settings, rng=rng))
    clean = _servo(_plant())
    assert clean.converged and abs(clean.frame - 123) <= 3, (clean.outcome, clean.frame)
    assert r.converged, r.message
    assert abs(r.frame - frame) <= 3, r.frame
    assert r.metrics.final_translation_error_mm <= 1.0 and r.metrics.final_rotation_error_deg <= 0.1
    n = min(len(r.record["s"]), len(clean.record["s"]))
    assert not np.array_equal(r.record["s"][:n], clean.record["s"][:n])  # the fault did change the run


def test_fault_settings_are_validated():
    with pytest.raises(InvalidInputError, match="drop_fraction"):
        FaultSettings(drop_fraction=1.0)
    with pytest.raises(InvalidInputError, match="latency_frames"):
        FaultSettings(latency_frames=-1)
    with pytest.raises(InvalidInputError, match="rng"):
        FaultyPlant(_plant(), FaultSettings(drop_fraction=0.1))


# ------------------------------------------------------------------------------ PyBullet, the pipeline
def test_mark_occluder_hides_the_mark_in_the_rendered_image():
    from vsplan.sim.scene import build_paper_scene
    from vsplan.sim.target import MarkOccluder
    from vsplan.vision.blobs import detect_blobs

    with build_paper_scene(320, 240, 400.0, 400.0, translation=(0.04, 0.03, 0.05),
                           thetau_deg=(-6.0, 8.0, 15.0)) as scene:  # fmt: skip
        plant = scene.make_plant()
        occ = MarkOccluder(scene.target)
        s_goal, _ = plant.projected_marks()

        def centres():
            return np.array(sorted(b.centroid.tolist() for b in detect_blobs(plant.render())))

        before = centres()
        occ.occlude(2)
        hidden = centres()
        occ.reveal(2)
        after = centres()
    assert len(before) == 4 and len(hidden) == 3 and np.array_equal(before, after)
    nearest = np.linalg.norm(hidden[:, None] - s_goal[None, 2], axis=2).min()
    assert nearest > 50.0  # the missing blob is mark 2's


@pytest.fixture(scope="module")
def planned(tmp_path_factory):
    return run_stages(ci_config("planned_known"), tmp_path_factory.mktemp("faults") / "base",
                      stages=("calibrate", "plan"))  # fmt: skip


def _servo_stage(planned, tmp_path, max_time_s: float = 10.0, seed: int | None = None, extra=None, **faults):
    out = tmp_path / "run"
    out.mkdir(parents=True)
    for name in ("calibrate.mcap", "plan.mcap"):
        shutil.copy(planned / name, out / name)
    over = {f"faults.{k}": v for k, v in faults.items()} | {"servo.max_time_s": max_time_s}
    if seed is not None:
        over["seed"] = seed
    over |= extra or {}
    run_stages(ci_config("planned_known"), out, stages=("servo",), overrides=over)
    log = read_mcap(out / "servo.mcap")
    return log, log.array("/servo/state", "s"), log.messages("/servo/outcome")[-1][1]


def test_stage_occlusion_is_physical_and_ends_feature_lost_naming_it(planned, tmp_path):
    # servo.max_occlusion_s = 0: no servoing on the remaining marks (tests/test_occlusion_replanning.py has it)
    log, s, outcome = _servo_stage(planned, tmp_path, occlude_mark=2, occlude_start_frame=5, occlude_frames=10,
                                   extra={"servo.max_occlusion_s": 0.0})  # fmt: skip
    assert outcome["outcome"] == "feature_lost" and outcome["frame"] == 5
    assert outcome["message"].startswith("mark 2 not detected (occluded")  # the tracker's finding, from the image
    assert "mark 2 occluded at frames 5..14 (fault injection)" in outcome["message"]
    assert np.all(np.isnan(s[5, 2])) and np.all(np.isfinite(s[5, [0, 1, 3]]))
    meta = log.metadata["vsplan.faults"]
    assert json.loads(meta["occluded_frames"]) == [5] and meta["occlusion"].startswith("mark 2")


def test_stage_drops_reuse_the_previous_features(planned, tmp_path):
    log, s, outcome = _servo_stage(planned, tmp_path, drop_fraction=0.3)
    dropped = json.loads(log.metadata["vsplan.faults"]["dropped_frames"])
    assert dropped and 0 not in dropped
    for k in range(1, len(s)):
        same = np.array_equal(s[k], s[k - 1])
        assert same == (k in dropped), k
    assert outcome["outcome"] == "converged"  # 30 % of stale frames slow the small displacement down only
    assert outcome["final_translation_error_mm"] <= 2.0


def test_stage_latency_delays_the_features_by_one_frame(planned, tmp_path):
    log, s, outcome = _servo_stage(planned, tmp_path, latency_frames=1)
    _, s_clean, clean = _servo_stage(planned, tmp_path / "clean")
    np.testing.assert_array_equal(s[1], s[0])  # frame 1 is given frame 0's image
    np.testing.assert_array_equal(s[0], s_clean[0])
    # the controller acts on an image one period old: it lags the reference more (both converge on the frame
    # the short reference ends; measured max tracking error larger with the delay)
    assert outcome["outcome"] == "converged" and outcome["frame"] >= clean["frame"]
    assert outcome["max_tracking_error_px"] > clean["max_tracking_error_px"]


def test_stage_pixel_noise_is_seeded_and_named_outcome(planned, tmp_path):
    """2 px of centroid noise: the same seed gives the same run, another seed another one. One frame cannot
    meet the 0.5 px image tolerance, but the windowed rule (servo.loop, docs/DESIGN.md "Convergence under
    noise") judges the error averaged over the window against max(0.5 px, 3 sigma_e): the run converges
    before its time limit, and says so with the noise it was judged at."""
    _, s, outcome = _servo_stage(planned, tmp_path, max_time_s=3.0, pixel_noise_px=2.0)
    _, s_again, again = _servo_stage(planned, tmp_path / "again", max_time_s=3.0, pixel_noise_px=2.0)
    _, s_other, _ = _servo_stage(planned, tmp_path / "other", max_time_s=3.0, pixel_noise_px=2.0, seed=1)
    _, s_clean, _ = _servo_stage(planned, tmp_path / "clean")
    np.testing.assert_array_equal(s_again, s)  # seeded: a rerun is identical to the bit
    assert {k: v for k, v in again.items() if k != "wall_time_s"} == {
        k: v for k, v in outcome.items() if k != "wall_time_s"
    }
    assert not np.array_equal(s_other[0], s[0])  # ... and the noise does come from the seed
    d = (s[0] - s_clean[0]).ravel()
    assert 0.5 < np.std(d) < 5.0  # 2 px noise on the first measurement (8 values, measured std 2.1 px)
    assert outcome["outcome"] == "converged", outcome
    assert outcome["frame"] < 75  # before the 3 s limit at 25 Hz
    assert "px noise" in outcome["message"], outcome["message"]
