"""The paper's case (sec. 5, docs/paper_case.md) closed-loop on the PyBullet gantry at 640x480.

The planner is fed with the features measured in the rendered desired and initial images; the loop
renders, detects and tracks the marks at 25 Hz; the controller uses the estimates ``K_hat``, ``d*-hat``
and ``eMc_hat`` while the simulator renders with the true ones (:func:`vsplan.servo.runner.run_experiment`).

Planner: the default options except ``alpha = 45`` px. The planner works on points, the marks are disks of
11-24 px radius at 640x480: with the default 30 px the planned centres come within 27 px of the border,
3-16 px from a disk touching it, and with a 20 % calibration error (tracking error ~10 px) a disk
touches the border near the end of the path. 45 px keeps 42 px (measured: no local minimum).

Gains / timing: the :class:`~vsplan.servo.runner.ExperimentSettings` defaults (tracking ``lam = 8``,
``lam_final = 1.5``, forward feed-forward, reference at 160 px/s; the reasons are in its docstring).
Convergence: every feature within 0.5 px of the measured desired image and the camera within
1 mm / 0.1 deg of the goal (exact parameters) or 2 mm / 0.2 deg (20 % error). The fixed point of the
image-based law is ``s = s*``, which the true camera only shows at the goal pose whatever ``K_hat``: the
calibration error changes how the loop gets there (tracking error ~10 px instead of < 1 px), not where it
ends; measured at 0.5 px: 0.2-0.5 mm / 0.02-0.05 deg in the error case, so 2 mm / 0.2 deg is a margin of
4x, not a tolerance that hides an offset.

Run with ``pytest -s`` to see the numbers.
"""

from __future__ import annotations

import numpy as np
import pytest

from vsplan.servo.loop import Outcome, ServoResult
from vsplan.servo.runner import ExperimentSettings, capture_views, plan_from_views, run_experiment
from vsplan.sim.scene import build_paper_scene

pytestmark = pytest.mark.slow

ALPHA = 45.0
FAILED = {Outcome.FEATURE_LOST, Outcome.DIVERGED}
EXACT = ExperimentSettings(tol_translation_m=1e-3, tol_rotation_rad=float(np.deg2rad(0.1)))
WITH_ERRORS = ExperimentSettings(tol_translation_m=2e-3, tol_rotation_rad=float(np.deg2rad(0.2)))


@pytest.fixture(scope="module")
def paper():
    with build_paper_scene(640, 480, robot="gantry") as scene:
        yield scene, capture_views(scene, keep_images=False)


def describe(name: str, r: ServoResult) -> str:
    m = r.metrics
    text = (
        f"{name}: {r.outcome.value} after {m.sim_time_s:.2f} s ({r.frame} frames): {r.message}\n"
        f"    final {m.final_error_px:.3f} px, {m.final_translation_error_mm:.3f} mm, "
        f"{m.final_rotation_error_deg:.4f} deg; max tracking error {m.max_tracking_error_px:.2f} px; "
        f"min margin {m.min_margin_px:.1f} px; retreat {m.max_distance_m - m.initial_distance_m:.3f} m "
        f"(from {m.initial_distance_m:.3f} m); max joint velocity {m.max_joint_velocity:.2f}"
    )
    print("\n" + text)
    return text


def check_planned_run(r: ServoResult, settings: ExperimentSettings, max_tracking_px: float) -> None:
    m = r.metrics
    assert r.outcome is Outcome.CONVERGED, r.message
    assert not r.record["lost"].any()
    assert m.final_error_px <= 0.5
    assert m.final_translation_error_mm <= settings.tol_translation_m * 1e3
    assert m.final_rotation_error_deg <= np.degrees(settings.tol_rotation_rad)
    assert np.isfinite(m.max_tracking_error_px) and m.max_tracking_error_px <= max_tracking_px
    assert m.min_margin_px > 25.0  # a disk (radius <= 24 px) never came near the border
    assert r.record["joint_positions"].shape[1] == 6


def test_measured_views_are_the_documented_images(paper):
    scene, views = paper
    # docs/paper_case.md: initial points (rounded to 0.1 px, perspective bias ~0.1 px) and desired square
    np.testing.assert_allclose(
        views.s_init, [[371.6, 420.8], [224.7, 404.8], [280.3, 308.5], [410.8, 315.7]], atol=0.35
    )
    np.testing.assert_allclose(views.s_goal, [[170, 90], [470, 90], [470, 390], [170, 390]], atol=0.2)


def test_planned_method_known_target(paper):
    scene, views = paper
    K = scene.intrinsics.K
    plan = plan_from_views(scene, views, "known", K, 0.4, alpha=ALPHA)
    assert plan.converged, plan.message
    r = run_experiment(scene, "tracking", plan, K, 0.4, scene.eMc, EXACT, views=views)
    describe("planned (known target, exact parameters)", r)
    check_planned_run(r, EXACT, max_tracking_px=1.5)


def test_planned_method_planar_target_exact(paper):
    scene, views = paper
    K, d_star = scene.intrinsics.K, 0.4
    plan = plan_from_views(scene, views, "planar", K, d_star, alpha=ALPHA)
    assert plan.converged, plan.message
    r = run_experiment(scene, "tracking", plan, K, d_star, scene.eMc, EXACT, views=views)
    describe("planned (planar target, exact parameters)", r)
    check_planned_run(r, EXACT, max_tracking_px=1.5)


def test_planned_method_planar_target_with_20_percent_errors(paper):
    """Fig. 7: +20 % on fx, fy, u0, v0 and on d*, used by the planner *and* the servo."""
    scene, views = paper
    K_hat = scene.intrinsics.scaled(1.2).K
    d_hat = 1.2 * 0.4
    plan = plan_from_views(scene, views, "planar", K_hat, d_hat, alpha=ALPHA)
    assert plan.converged, plan.message
    r = run_experiment(scene, "tracking", plan, K_hat, d_hat, scene.eMc, WITH_ERRORS, views=views)
    describe("planned (planar target, +20 % on K and d*)", r)
    # the planned images K_hat H K_hat^-1 p* are not exactly realizable by the true camera (best-fit
    # residual up to 4.6 px) and the feed-forward is 20 % off: ~12 px measured
    check_planned_run(r, WITH_ERRORS, max_tracking_px=20.0)
    assert r.metrics.max_tracking_error_px > 2.0  # the errors are really there


@pytest.mark.parametrize("method", ["ibvs_desired", "pbvs"])
def test_ibvs_with_desired_L_and_pbvs_fail(paper, method):
    """Sec. 5: "in this case classical image-based and position-based visual servoing fail"."""
    scene, views = paper
    K = scene.intrinsics.K
    r = run_experiment(scene, method, None, K, 0.4, scene.eMc, ExperimentSettings(max_time_s=30.0), views=views)
    describe(method, r)
    assert r.outcome in FAILED, r.message
    if r.outcome is Outcome.FEATURE_LOST:
        assert "left the image" in r.message  # a mark really left the image, not a tracking glitch


def test_ibvs_current_for_the_record(paper):
    """IBVS with ``L`` at the current features: what it does is printed and pinned.

    Measured: with the desired depths (what point IBVS without depth measurement has) a mark leaves the
    image after ~0.6 s; with the true depths the camera retreats (the classical behaviour) until the
    gantry's ``y`` joint stops at its limit after ~0.5 m of retreat. If a change makes it converge, the
    retreat must show and the robot must have stayed within its joint limits.
    """
    scene, views = paper
    K = scene.intrinsics.K
    for depth in ("desired", "true"):
        st = ExperimentSettings(ibvs_depth=depth, max_time_s=30.0)
        r = run_experiment(scene, "ibvs_current", None, K, 0.4, scene.eMc, st, views=views)
        describe(f"ibvs_current (depths: {depth})", r)
        m = r.metrics
        retreat = m.max_distance_m - m.initial_distance_m
        q = r.record["joint_positions"]
        q = q[np.all(np.isfinite(q), axis=1)]
        inside = bool(np.all(q > scene.robot.lower) and np.all(q < scene.robot.upper))
        print(f"    retreat {retreat:.3f} m; joints strictly inside their limits throughout: {inside}")
        assert r.outcome is not Outcome.TIMEOUT, r.message
        if r.converged:
            assert retreat > 0.1 and inside
        elif depth == "desired":
            assert r.outcome is Outcome.FEATURE_LOST
        else:
            assert r.outcome in {Outcome.JOINT_LIMIT, Outcome.FEATURE_LOST}
            assert retreat > 0.1


def test_planned_method_without_repulsion_loses_the_target(paper):
    """Fig. 5c: without the repulsive potential the planned features leave the image, and so do the marks."""
    scene, views = paper
    K = scene.intrinsics.K
    plan = plan_from_views(scene, views, "known", K, 0.4, repulsion=False)
    assert plan.margin_px.min() < 0
    r = run_experiment(scene, "tracking", plan, K, 0.4, scene.eMc, EXACT, views=views)
    describe("planned without repulsion", r)
    assert r.outcome is Outcome.FEATURE_LOST and "left the image" in r.message
