"""The paper's displacement (docs/paper_case.md) on ProjectionPlant: the baselines fail, the method works.

Sec. 5: "in this case classical image-based and position-based visual servoing fail". What each scheme
does is printed (``pytest -s``) and asserted, so a change in behaviour shows up here.
"""

import numpy as np
import pytest

from vsplan.cases import paper_case
from vsplan.config import ServoConfig
from vsplan.control import PBVS, ClassicalIBVS, Servo25D, TrajectoryTrackingIBVS
from vsplan.geometry import transform_points
from vsplan.planning import plan_known_target, plan_planar_target
from vsplan.servo.loop import Outcome, ServoSettings, run_servo
from vsplan.servo.projection import ProjectionPlant

CASE = paper_case()
K = CASE.intrinsics.K
SIZE = CASE.intrinsics.image_size
Z_GOAL = transform_points(CASE.gMo, CASE.model_points)[:, 2]
DT = 0.04
#: Reference timing and gains: the defaults at 640 px width (ServoConfig): the smoothed plan timed at <= 160 px/s
#: and 320 px/s^2, camera <= 0.25 m/s, 43 deg/s; lambda = 12, lambda_I = 72.
LIMITS = ServoConfig().reference_timing(640)["limits"]
LAM, LAM_I = ServoConfig().tracking_gain, ServoConfig().integral
#: The regulators' gain (1/s) the frames below were measured with (the library's default is servo.gain's 0.5/s).
REG = 1.0
# 1 mm / 0.1 deg (the loop's default is 2 mm / 0.2 deg): exact projections; the frames below were measured so
SETTINGS = ServoSettings(CASE.s_goal, np.eye(4), max_time_s=60.0, tol_translation_m=1e-3,
                         tol_rotation_rad=float(np.deg2rad(0.1)))  # fmt: skip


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


@pytest.mark.parametrize(("name", "frame"), [("ibvs-desired", 15), ("pbvs", 5)])
def test_ibvs_with_desired_L_and_pbvs_fail(name, frame):
    """A mark leaves the image at frame 15 (IBVS, L at s*) / 5 (PBVS), measured; one frame of margin."""
    if name == "pbvs":
        r = run(lambda p: PBVS(CASE.model_points, CASE.s_goal, K, lam=REG))
    else:
        r = run(lambda p: ClassicalIBVS(CASE.s_goal, Z_GOAL, K, lam=REG, interaction="desired"))
    describe(name, r)
    assert r.outcome is Outcome.FEATURE_LOST and "left the image" in r.message, r.message
    assert abs(r.frame - frame) <= 1


def test_ibvs_current_with_desired_depths_loses_a_mark():
    """IBVS with L at the current features and the desired depths Z*: a mark leaves the image at frame 4
    (measured; the projection plant is exact and deterministic, one frame of margin for the threshold)."""
    r = run(lambda p: ClassicalIBVS(CASE.s_goal, Z_GOAL, K, lam=REG, interaction="current"))
    describe("ibvs-current (Z = Z*)", r)
    assert r.outcome is Outcome.FEATURE_LOST and "left the image" in r.message, r.message
    assert abs(r.frame - 4) <= 1


def test_ibvs_current_with_true_depths_converges_after_the_classical_retreat():
    """IBVS with L at the current features and the true depths, on a free-flying camera (no joint limits):
    it converges at frame 171 after retreating 2.82 m (0.81 -> 3.63 m from the target, measured), the
    classical camera retreat of a rotation about the optical axis. On the gantry the same law hits a joint limit
    (tests/test_servo_sim_paper.py)."""
    r = run(lambda p: ClassicalIBVS(CASE.s_goal, Z_GOAL, K, REG, interaction="current", current_depth=p.true_depths))
    describe("ibvs-current (true Z)", r)
    assert r.outcome is Outcome.CONVERGED, r.message
    retreat = r.metrics.max_distance_m - r.metrics.initial_distance_m
    assert retreat == pytest.approx(2.82, abs=0.1)  # 0.1 m: 3 frames of the retreat's peak speed
    assert abs(r.frame - 171) <= 5  # the convergence frame of an exponential decay, +/-3 %


def test_ibvs_mean_loses_a_mark():
    """IBVS with the mean interaction matrix (true depths): a mark leaves the image at frame 6 (measured)."""
    r = run(lambda p: ClassicalIBVS(CASE.s_goal, Z_GOAL, K, REG, interaction="mean", current_depth=p.true_depths))
    describe("ibvs-mean (true Z)", r)
    assert r.outcome is Outcome.FEATURE_LOST and "left the image" in r.message, r.message
    assert abs(r.frame - 6) <= 1


def test_vs25d_converges_in_view():
    """2.5D visual servoing (centroid reference, d*-hat = d*) converges here at frame 183 without retreat,
    its closest mark 25.3 px from the border (measured)."""
    r = run(lambda p: Servo25D(CASE.s_goal, K, d_star_hat=CASE.d_star, lam=REG))
    describe("2.5d (centroid reference)", r)
    assert r.outcome is Outcome.CONVERGED, r.message
    assert r.metrics.max_distance_m - r.metrics.initial_distance_m < 1e-3
    assert r.metrics.min_margin_px == pytest.approx(25.3, abs=2.0)  # 2 px: below a tenth of the margin
    assert abs(r.frame - 183) <= 5


def test_planned_method_known_target_keeps_the_target_in_view_and_converges():
    plan = plan_known_target(CASE.model_points, CASE.s_init, CASE.s_goal, K, SIZE)
    assert plan.converged, plan.message
    for ff in ("backward", "forward"):
        r = run(
            lambda p, ff=ff: TrajectoryTrackingIBVS.from_plan(
                plan, K, DT, feedforward=ff, lam=LAM, lam_final=1.5, integral_gain=LAM_I, limits=LIMITS
            )
        )
        describe(f"planned + tracking IBVS (feed-forward {ff})", r)
        print(f"   max tracking error {r.metrics.max_tracking_error_px:.2f} px")
        assert r.converged, r.message
        assert r.metrics.min_margin_px > 10.0
    # Forward difference, exact calibration: measured 0.14 px (the bound for the exact case: 1 px).
    assert r.metrics.max_tracking_error_px < 1.0


def test_planned_method_without_repulsion_loses_the_target():
    # Sec. 5 / Fig. 4c: without the repulsive potential the features leave the image.
    plan = plan_known_target(CASE.model_points, CASE.s_init, CASE.s_goal, K, SIZE, repulsion=False)
    assert plan.margin_px.min() < 0
    r = run(lambda p: TrajectoryTrackingIBVS.from_plan(plan, K, DT, lam=LAM, integral_gain=LAM_I, limits=LIMITS))
    describe("planned without repulsion", r)
    assert r.outcome is Outcome.FEATURE_LOST


def test_planned_method_planar_target_with_20_percent_errors():
    # Fig. 7: 20 % error on the intrinsics and on d*.
    K_hat = CASE.intrinsics.scaled(1.2).K
    d_hat = 1.2 * CASE.d_star
    plan = plan_planar_target(CASE.s_init, CASE.s_goal, K_hat, SIZE, d_hat)
    assert plan.converged, plan.message
    errs = {}
    for li in (0.0, LAM_I):
        r = run(
            lambda p, li=li: TrajectoryTrackingIBVS.from_plan(
                plan,
                K_hat,
                DT,
                d_star_hat=d_hat,
                lam=LAM,
                lam_final=1.5,
                feedforward="forward",
                integral_gain=li,
                limits=LIMITS,
            )
        )
        describe(f"planar plan + tracking, 20 % errors, lambda_I = {li}", r)
        print(f"   max tracking error {r.metrics.max_tracking_error_px:.2f} px")
        assert r.converged, r.message
        assert r.metrics.min_margin_px > 5.0
        errs[li] = r.metrics.max_tracking_error_px
    # Measured: 11.15 px proportional only, 5.31 px with the integral; the H1 floor of this plan (best-fit
    # true-camera residual of the planned images) is 4.58 px: the integral leaves 0.7 px above it.
    assert errs[LAM_I] < 5.75  # measured 5.60 px on the smooth-barrier plan (5.10 on Eq. (3) as printed)
    assert errs[0.0] > 1.8 * errs[LAM_I]
