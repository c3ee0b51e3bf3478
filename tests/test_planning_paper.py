"""The paper's case (sec. 5, docs/paper_case.md): the barrier keeps the target in view; without it, not."""

import numpy as np
import pytest

from vsplan.camera import image_margin
from vsplan.cases import paper_case
from vsplan.planning import PlanStatus, plan_known_target, plan_planar_target

CASE = paper_case()
K = CASE.intrinsics.K
SIZE = CASE.intrinsics.image_size


def plan(kind, **opts):
    if kind == "known":
        return plan_known_target(CASE.model_points, CASE.s_init, CASE.s_goal, K, SIZE, **opts)
    return plan_planar_target(CASE.s_init, CASE.s_goal, K, SIZE, CASE.d_star, **opts)


@pytest.mark.parametrize("kind", ["known", "planar"])
@pytest.mark.parametrize("alpha", [20.0, 30.0, 50.0])
def test_with_barrier_every_point_stays_inside_and_plan_converges(kind, alpha):
    r = plan(kind, alpha=alpha, repulsion=True)
    assert r.converged and r.status == PlanStatus.CONVERGED, r.message
    margins = np.array([image_margin(f, SIZE).min() for f in r.features])
    assert margins.min() > 0, f"a planned point left the image (margin {margins.min():.2f} px)"
    np.testing.assert_allclose(r.margin_px, margins)
    np.testing.assert_allclose(r.features[0], CASE.s_init, atol=1e-9)
    np.testing.assert_allclose(r.features[-1], CASE.s_goal, atol=1e-9)
    np.testing.assert_allclose(r.upsilon[-1], 0.0)
    assert r.features.shape == (r.steps, 4, 2)
    # The barrier did work: it was active on part of the path.
    assert np.any(np.linalg.norm(r.force_repulsive, axis=1) > 0)
    if kind == "known":
        assert r.depths is not None and np.all(r.depths > 0)
        np.testing.assert_allclose(r.depths[-1], 0.4, atol=1e-9)
    else:
        assert r.rho is not None and np.all(r.rho > 0)
        np.testing.assert_allclose(r.rho[-1], 1.0, atol=1e-9)


@pytest.mark.parametrize("kind", ["known", "planar"])
def test_without_barrier_points_leave_the_image_figure_4c(kind):
    r = plan(kind, repulsion=False)
    margins = np.array([image_margin(f, SIZE).min() for f in r.features])
    assert margins.min() < -100, f"expected the features to leave the image largely, min margin {margins.min():.1f}"
    # The straight line in Upsilon still reaches the goal (the failure is only in the image).
    assert r.converged
    np.testing.assert_allclose(r.features[-1], CASE.s_goal, atol=1e-9)


@pytest.mark.parametrize("kind", ["known", "planar"])
def test_step_policy_never_crosses_the_border(kind):
    """Even with steps 20x the default (20 px), the border-safe policy keeps every planned point inside."""
    r = plan(kind, alpha=20.0, step_px=20.0)
    assert r.converged, r.message
    assert r.margin_px.min() > 0
    disp = np.linalg.norm(np.diff(r.features, axis=0), axis=2).max(axis=1)
    assert disp.max() <= 1.05 * 20.0  # first-order step; measured <= 1.033x at 1 px


def test_planar_trajectories_do_not_depend_on_d_star():
    """Sec. 3.2: J = M^T(d*) L^T(s, d*) is d*-free, so the image trajectories are too (1e-9 px)."""
    a = plan_planar_target(CASE.s_init, CASE.s_goal, K, SIZE, CASE.d_star, alpha=30.0)
    b = plan_planar_target(CASE.s_init, CASE.s_goal, K, SIZE, 1.2 * CASE.d_star, alpha=30.0)
    assert a.steps == b.steps
    assert np.abs(a.features - b.features).max() < 1e-9
    # d* only scales the planned camera translation.
    np.testing.assert_allclose(b.gMk[:, :3, 3], 1.2 * a.gMk[:, :3, 3], atol=1e-12)


def resample_at_path_parameter(r, lam):
    """Planned features at normalized arc length ``lam`` of the path in Upsilon, shape (len(lam), N, 2)."""
    f = r.features.reshape(r.steps, -1)
    cols = [np.interp(lam, r.path_parameter, f[:, i]) for i in range(f.shape[1])]
    return np.stack(cols, axis=1).reshape(len(lam), -1, 2)


@pytest.mark.parametrize(("error", "measured_px", "margin_px"), [(0.2, 57.5, 35.55), (-0.2, 72.7, 35.21)])
def test_planar_with_20_percent_intrinsics_error(error, measured_px, margin_px):
    """fx, fy, u0, v0 all off by +-20 % and d* by +20 % (the paper's Figure 7 case), alpha = 50 px (the
    configs' value, for which the README states the numbers).

    Hypothesis H1 (sec. 3.2) would make the planned image trajectories identical to the exact-intrinsics
    ones; it does not hold exactly (the mis-calibrated homography decomposes into a different Euclidean
    motion), so they are close, not identical. Measured at equal path parameter: at most 57.5 px (+20 %) /
    72.7 px (-20 %) apart, 8-10 % of the longest point path (721 px); bound: the measured value +/-15 %.
    The plan stays 35.55 / 35.21 px inside the image (README): the smooth barrier (C2 at alpha = 50 px) holds
    the points ~15 px inside its band; bound: the measured value +/- 1 px.
    """
    K_hat = K.copy()
    K_hat[:2] *= 1.0 + error
    K_hat[2] = [0, 0, 1]
    exact = plan_planar_target(CASE.s_init, CASE.s_goal, K, SIZE, CASE.d_star, alpha=50.0)
    wrong = plan_planar_target(CASE.s_init, CASE.s_goal, K_hat, SIZE, 1.2 * CASE.d_star, alpha=50.0)
    assert wrong.converged, wrong.message
    np.testing.assert_allclose(wrong.features[0], CASE.s_init, atol=1e-6)
    assert np.abs(wrong.features[-1] - CASE.s_goal).max() < 0.5
    assert wrong.margin_px.min() == pytest.approx(margin_px, abs=1.0)
    lam = np.linspace(0, 1, 1001)
    dist = np.linalg.norm(resample_at_path_parameter(wrong, lam) - resample_at_path_parameter(exact, lam), axis=2)
    path_len = np.linalg.norm(np.diff(exact.features, axis=0), axis=2).sum(axis=0).max()
    print(
        f"error {error:+.0%}: max distance {dist.max():.1f} px, mean {dist.mean():.1f} px, path {path_len:.0f} px, "
        f"min margin {wrong.margin_px.min():.2f} px"
    )
    assert dist.max() == pytest.approx(measured_px, rel=0.15)


def test_no_progress_is_reported_not_converged():
    """A stall detector asking more progress than the path makes ends the field's plan ``local_minimum`` (class
    ``no_progress``), never ``converged``. (The former natural cases -- the goal within alpha of the border --
    converge now: tests/test_planning_policy.py.) The field alone (``strategy="field"``): the default ``auto``
    hands such a stall to the global planner (tests/test_global_search.py)."""
    r = plan("known", alpha=200.0, stall_window=10, stall_fraction=0.99, strategy="field")
    assert r.status == PlanStatus.LOCAL_MINIMUM, r.message
    assert not r.converged and r.failure_class == "no_progress"
    assert np.linalg.norm(r.upsilon[-1]) > 1e-3
    assert r.margin_px.min() > 0


def test_iteration_cap_is_reported():
    r = plan("known", max_iterations=50)
    assert r.status == PlanStatus.ITERATION_CAP and not r.converged
    assert r.steps == 51
