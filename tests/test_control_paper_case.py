"""The paper's displacement (docs/paper_case.md) on ProjectionPlant: the baselines fail, the method works.

Sec. 5: "in this case classical image-based and position-based visual servoing fail". What each scheme
does is printed (``pytest -s``) and asserted, so a change in behaviour shows up here.
"""

import numpy as np
import pytest

from vsplan.control import PBVS, ClassicalIBVS, Servo25D, TrajectoryTrackingIBVS
from vsplan.geometry import transform_points
from vsplan.planning import plan_known_target, plan_planar_target
from vsplan.scenarios import paper_case
from vsplan.servo.loop import Outcome, ServoSettings, run_servo
from vsplan.servo.projection import ProjectionPlant

CASE = paper_case()
K = CASE.intrinsics.K
SIZE = CASE.intrinsics.image_size
Z_GOAL = transform_points(CASE.gMo, CASE.model_points)[:, 2]
DT = 0.04
#: Reference timing: the fastest planned point moves at 160 px/s (the runner's default at 640 px width), so the
#: timing does not depend on the planner's step length.
SPEED = 160.0
SETTINGS = ServoSettings(CASE.s_goal, np.eye(4), max_time_s=60.0)
FAILED = {Outcome.FEATURE_LOST, Outcome.DIVERGED}


def run(ctl_factory):
    plant = ProjectionPlant.from_case(CASE, dt=DT)
    return run_servo(plant, ctl_factory(plant), SETTINGS)


def describe(name, r):
    m = r.metrics
    print(
        f"\n{name}: {r.outcome.value} at frame {r.frame} (t = {r.frame * DT:.2f} s): {r.message}; "
        f"max camera-target distance {m.max_distance_m:.3f} m (start {m.initial_distance_m:.3f} m, "
        f"retreat {m.max_distance_m - m.initial_distance_m:.3f} m), min margin {m.min_margin_px:.1f} px"
    )


@pytest.mark.parametrize("name", ["ibvs-desired", "pbvs"])
def test_ibvs_with_desired_L_and_pbvs_fail(name):
    if name == "pbvs":
        r = run(lambda p: PBVS(CASE.model_points, CASE.s_goal, K))
    else:
        r = run(lambda p: ClassicalIBVS(CASE.s_goal, Z_GOAL, K, interaction="desired"))
    describe(name, r)
    assert not r.converged and r.outcome in FAILED
    if r.outcome is Outcome.FEATURE_LOST:
        assert "left the image" in r.message or "behind" in r.message


def test_ibvs_current_and_mean_for_the_record():
    """IBVS with L at the current features: with the desired depths it loses a mark within a few frames;
    with the true depths it converges after the classical camera retreat (about 2.8 m)."""
    r_star = run(lambda p: ClassicalIBVS(CASE.s_goal, Z_GOAL, K, interaction="current"))
    describe("ibvs-current (Z = Z*)", r_star)
    r_true = run(lambda p: ClassicalIBVS(CASE.s_goal, Z_GOAL, K, interaction="current", current_depth=p.true_depths))
    describe("ibvs-current (true Z)", r_true)
    r_mean = run(lambda p: ClassicalIBVS(CASE.s_goal, Z_GOAL, K, interaction="mean", current_depth=p.true_depths))
    describe("ibvs-mean (true Z)", r_mean)
    r_25d = run(lambda p: Servo25D(CASE.s_goal, K, d_star_hat=CASE.d_star))
    describe("2.5d (centroid reference)", r_25d)
    assert r_star.outcome in FAILED
    assert r_mean.outcome in FAILED
    retreat = r_true.metrics.max_distance_m - r_true.metrics.initial_distance_m
    assert r_true.outcome is not Outcome.CONVERGED or retreat > 1.0


def test_planned_method_known_target_keeps_the_target_in_view_and_converges():
    plan = plan_known_target(CASE.model_points, CASE.s_init, CASE.s_goal, K, SIZE)
    assert plan.converged, plan.message
    for ff in ("backward", "forward"):
        r = run(lambda p, ff=ff: TrajectoryTrackingIBVS.from_plan(plan, K, DT, feedforward=ff, max_speed_px_s=SPEED))
        describe(f"planned + tracking IBVS (feed-forward {ff})", r)
        print(f"   max tracking error {r.metrics.max_tracking_error_px:.2f} px")
        assert r.converged, r.message
        assert r.metrics.min_margin_px > 10.0
    # Forward difference: at 160 px/s the reference moves 6.4 px per frame; the error left is the curvature of
    # the path within a frame (the barrier's zig-zag, DESIGN.md), under a third of one frame's motion.
    assert r.metrics.max_tracking_error_px < 2.0


def test_planned_method_without_repulsion_loses_the_target():
    # Sec. 5 / Fig. 4c: without the repulsive potential the features leave the image.
    plan = plan_known_target(CASE.model_points, CASE.s_init, CASE.s_goal, K, SIZE, repulsion=False)
    assert plan.margin_px.min() < 0
    r = run(lambda p: TrajectoryTrackingIBVS.from_plan(plan, K, DT, max_speed_px_s=SPEED))
    describe("planned without repulsion", r)
    assert r.outcome is Outcome.FEATURE_LOST


def test_planned_method_planar_target_with_20_percent_errors():
    # Fig. 7: 20 % error on the intrinsics and on d*.
    K_hat = CASE.intrinsics.scaled(1.2).K
    d_hat = 1.2 * CASE.d_star
    plan = plan_planar_target(CASE.s_init, CASE.s_goal, K_hat, SIZE, d_hat)
    assert plan.converged, plan.message
    r = run(lambda p: TrajectoryTrackingIBVS.from_plan(plan, K_hat, DT, d_star_hat=d_hat, lam=3.0, max_speed_px_s=SPEED))
    describe("planar plan + tracking, 20 % errors", r)
    print(f"   max tracking error {r.metrics.max_tracking_error_px:.2f} px")
    assert r.converged, r.message
    assert r.metrics.min_margin_px > 5.0
