"""The smooth barrier, the goal rule and the image-space step policy on the paper's case and its variants.

Chatter is the ratio of a planned point's step-by-step image arc length to its arc length resampled every 50
steps (a zig-zag at the edge of Eq. (3)'s set C makes the first much longer than the second). Issue 10 asks
<= 1.05 on the paper case; Eq. (3) as printed measured 2.85 (known) / 3.02 (planar) with the former step in
Upsilon units, and 3.07 / 3.19 with the pixel step policy.
"""

import numpy as np
import pytest

from vsplan.camera import image_margin
from vsplan.cases import paper_case
from vsplan.planning import PlanStatus, plan_known_target, plan_planar_target

CASE = paper_case()
K = CASE.intrinsics.K
SIZE = CASE.intrinsics.image_size


def plan(kind, case=CASE, d_star=None, **opts):
    if kind == "known":
        return plan_known_target(case.model_points, case.s_init, case.s_goal, K, SIZE, **opts)
    return plan_planar_target(case.s_init, case.s_goal, K, SIZE, d_star or case.d_star, **opts)


def chatter(features, every=50):
    """Largest ratio over the points of the step-by-step arc length to the arc resampled every ``every`` steps."""
    fine = np.linalg.norm(np.diff(features, axis=0), axis=2).sum(axis=0)
    idx = list(range(0, len(features), every))
    if idx[-1] != len(features) - 1:
        idx.append(len(features) - 1)
    coarse = np.linalg.norm(np.diff(features[idx], axis=0), axis=2).sum(axis=0)
    return float((fine / coarse).max())


@pytest.mark.parametrize("kind", ["known", "planar"])
def test_smooth_barrier_does_not_chatter_on_the_paper_case(kind):
    """Library defaults (smooth barrier, 1 px steps): chatter measured 1.020 (known) / 1.008 (planar)."""
    r = plan(kind)
    assert r.status == PlanStatus.CONVERGED, r.message
    ratio = chatter(r.features)
    print(f"{kind}: chatter {ratio:.3f}, {r.steps} steps")
    assert ratio <= 1.05
    assert r.margin_px.min() > 0


@pytest.mark.parametrize("kind", ["known", "planar"])
def test_paper_barrier_stays_selectable_and_chatters(kind):
    """``barrier="paper"`` is Eq. (3) as printed: it converges, and zig-zags (measured 3.07 / 3.19)."""
    r = plan(kind, barrier="paper")
    assert r.status == PlanStatus.CONVERGED, r.message
    assert r.options["barrier"] == "paper"
    assert chatter(r.features) > 2.5


@pytest.mark.parametrize("kind", ["known", "planar"])
@pytest.mark.parametrize("step_px", [1.0, 4.0])
def test_step_moves_the_fastest_point_by_step_px(kind, step_px):
    """Every step moves the fastest planned point by at most ``step_px`` (first order; measured 1.006-1.033x),
    and most steps by about that much (the policy is a pixel step, not an Upsilon length)."""
    r = plan(kind, step_px=step_px)
    assert r.converged, r.message
    disp = np.linalg.norm(np.diff(r.features, axis=0), axis=2).max(axis=1)
    assert disp.max() <= 1.05 * step_px
    assert np.median(disp) >= 0.95 * step_px


@pytest.mark.parametrize(
    ("side", "distance"), [(0.05, 0.2), (0.05, 0.4), (0.1, 0.2), (0.1, 0.4), (0.15, 0.4), (0.22, 0.4)]
)
def test_known_and_planar_take_comparable_numbers_of_steps(side, distance):
    """Same scene, any d*, target size and distance: planar and known step counts within 2x.

    Measured (known / planar): 945/989, 701/698, 1090/1151, 761/751, 839/832, 1737/2338 steps. The planar
    plan's images do not depend on its d* (sec. 3.2), so neither does its number of steps.
    """
    case = paper_case(side=side, distance=distance)
    a = plan("known", case)
    assert a.converged, a.message
    for f in (0.5, 1.0, 2.0):
        b = plan("planar", case, d_star=f * case.d_star)
        assert b.converged, b.message
        assert 0.5 <= b.steps / a.steps <= 2.0, (f, a.steps, b.steps)
        assert b.steps < b.options["max_iterations"]


def test_goal_close_to_the_border_is_reached():
    """Desired marks 20 px from the border with alpha = 50 px: the goal was inside the barrier (every plan
    stalled as ``local_minimum``); with the goal rule it is the minimum of V and both planners converge."""
    case = paper_case(side=0.22)
    assert image_margin(case.s_goal, SIZE).min() == pytest.approx(20.0, abs=0.5)
    for kind in ("known", "planar"):
        r = plan(kind, case)
        assert r.status == PlanStatus.CONVERGED, r.message
        assert r.margin_px.min() > 0
        np.testing.assert_allclose(r.features[-1], case.s_goal, atol=1e-9)


@pytest.mark.parametrize(("side", "alpha"), [(0.2, 80.0), (0.15, 100.0)])
def test_large_alpha_no_longer_hides_the_goal(side, alpha):
    """The former local-minimum cases (goal within alpha of the border) converge, for both barriers."""
    case = paper_case(side=side)
    for barrier in ("smooth", "paper"):
        r = plan("known", case, alpha=alpha, barrier=barrier)
        assert r.status == PlanStatus.CONVERGED, (barrier, r.message)
        assert r.margin_px.min() > 0


def test_iteration_budget_is_derived_from_the_problem():
    """No fixed cap: the budget grows with the image motion (4x a lower bound of the fastest point's path)."""
    small = paper_case(translation_m=(0.02, 0.01, 0.0), thetau_deg=(0.0, 0.0, 10.0))
    r_small, r_paper = plan("known", small), plan("known")
    assert r_small.converged and r_paper.converged
    assert r_small.options["max_iterations"] < r_paper.options["max_iterations"]
    assert r_paper.steps < 0.2 * r_paper.options["max_iterations"]  # measured 839 of 6509
    assert plan("known", max_iterations=123).options["max_iterations"] == 123
