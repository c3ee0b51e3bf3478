"""The field-of-view barrier keeps the disk marks' image radius off the border (issue 10, rendered sweeps).

The limits of Eq. (3) are the image edges moved inwards by the clearance ``c = max_j f R / Z_j`` over the
marks' depths in the initial and the desired pose (:func:`vsplan.planning.potentials.mark_clearance_px`,
:func:`vsplan.planning.core.border_clearance`). Scenes: ``configs/sweeps/broad_targets_rendered.toml``'s
trials 6, 11 and 16, whose planned mark *centres* stayed 12.5-20.8 px from the border, less than the disks'
image radius (15.1-23.9 px): the release's rendered runs lost a mark on the border there.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from vsplan.errors import PointOutsideImageError
from vsplan.methods import plan as plan_method
from vsplan.planning import plan_known_target, plan_planar_target
from vsplan.planning.potentials import ImageLimits, mark_clearance_px
from vsplan.sweep.backends import knowledge
from vsplan.sweep.scenarios import draw_scenario
from vsplan.sweep.sweep_config import load_sweep_config

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "sweeps" / "broad_targets_rendered.toml"
METHODS = ("planned_known", "planned_planar")


@pytest.fixture(scope="module")
def cfg():
    return load_sweep_config(CONFIG)


def rim_margin(plan, K, radius_m, d_star_hat):
    """Smallest distance (px) of a planned disk's rim to the border: centre margin minus ``f R / Z`` (true Z of
    the plan), over every step and mark."""
    p = plan.features
    w, h = plan.image_size
    m = np.minimum(np.minimum(p[..., 0], w - p[..., 0]), np.minimum(p[..., 1], h - p[..., 1]))
    return float(np.min(m - K[0, 0] * radius_m / plan.reference_depths(d_star_hat)))


def test_clearance_is_the_largest_disk_image_radius():
    K = np.array([[400.0, 0, 160], [0, 410.0, 120], [0, 0, 1]])
    assert mark_clearance_px(K, 0.012, [0.5, 0.3, 0.8]) == pytest.approx(410.0 * 0.012 / 0.3, rel=1e-15)
    assert mark_clearance_px(K, 0.0, [0.5]) == 0.0
    with pytest.raises(ValueError, match="radius"):
        mark_clearance_px(K, -0.001, [0.5])
    with pytest.raises(ValueError, match="depths"):
        mark_clearance_px(K, 0.01, [0.5, -0.1])


def test_limits_move_inwards_by_the_clearance():
    K = np.array([[400.0, 0, 150], [0, 400.0, 110], [0, 0, 1]])
    a = ImageLimits.from_intrinsics(K, (320, 240), 25.0)
    b = ImageLimits.from_intrinsics(K, (320, 240), 25.0, 12.5)
    assert (b.u_m - a.u_m, a.u_M - b.u_M, b.v_m - a.v_m, a.v_M - b.v_M) == (12.5, 12.5, 12.5, 12.5)
    # margin() is to the moved limits; plus the clearance it is the distance to the image border
    assert b.margin(np.array([0.0]), np.array([-100.0]))[0] + b.clearance == pytest.approx(10.0)
    with pytest.raises(ValueError, match="clearance"):
        ImageLimits.from_intrinsics(K, (320, 240), 25.0, 110.0)  # leaves v0 = 110 px outside the limits
    with pytest.raises(ValueError, match="clearance"):
        ImageLimits.from_intrinsics(K, (320, 240), 25.0, -1.0)


@pytest.mark.parametrize("trial", [6, 11, 16])
def test_planned_disks_stay_inside_the_image(cfg, trial):
    """Every planned disk's rim stays inside the image (measured 6.2-14.1 px on these trials with the clearance;
    on these exact projections the point barrier left the rims -1.9 to 1.8 px from the border: trial 6 fails
    the check without the clearance)."""
    sc = draw_scenario(cfg, trial)
    kn = knowledge(sc, cfg)
    R = 1e-3 * cfg.target.disk_radius_mm
    assert kn.mark_radius_m == R
    point_rims = []
    for method in METHODS:
        plan = plan_method(method, kn, sc.s_init, sc.s_goal, cfg.plan)
        assert plan.converged, plan.message
        assert plan.options["mark_radius_m"] == R  # kept for the tracker's replans (it plans with plan.options)
        assert rim_margin(plan, sc.K_hat, R, kn.d_star_hat) > 0.0
        point = plan_method(method, knowledge(sc), sc.s_init, sc.s_goal, cfg.plan)  # point features: the release
        point_rims.append(rim_margin(point, sc.K_hat, R, kn.d_star_hat))
    if trial == 6:  # both planners crossed it there without the clearance (-1.85 / -1.93 px measured)
        assert max(point_rims) < 0.0


@pytest.mark.parametrize("method", METHODS)
def test_compiled_and_reference_agree_with_a_clearance(cfg, method):
    sc = draw_scenario(cfg, 6)
    kn = knowledge(sc, cfg)
    args = dict(mark_radius_m=kn.mark_radius_m)
    if method == "planned_known":
        run = lambda impl: plan_known_target(kn.model_points, sc.s_init, sc.s_goal, kn.K_hat, kn.image_size,  # noqa: E731
                                             implementation=impl, **args)  # fmt: skip
    else:
        run = lambda impl: plan_planar_target(sc.s_init, sc.s_goal, kn.K_hat, kn.image_size, kn.d_star_hat,  # noqa: E731
                                              implementation=impl, **args)  # fmt: skip
    fast, ref = run("fast"), run("reference")
    assert fast.steps == ref.steps
    # same path to rounding (the kernel transcribes the reference; 0.0 px measured on this scene)
    assert np.abs(fast.features - ref.features).max() < 1e-6
    assert np.abs(fast.margin_px - ref.margin_px).max() < 1e-6


def test_zero_radius_is_the_point_barrier(cfg):
    """Point features (projection mode) plan exactly as before: ``mark_radius_m = 0`` changes nothing."""
    sc = draw_scenario(cfg, 11)
    kn = knowledge(sc)
    a = plan_known_target(kn.model_points, sc.s_init, sc.s_goal, kn.K_hat, kn.image_size)
    b = plan_known_target(kn.model_points, sc.s_init, sc.s_goal, kn.K_hat, kn.image_size, mark_radius_m=0.0)
    assert a.steps == b.steps and np.array_equal(a.features, b.features)


def _goal_rim(sc, kn, R):
    """Smallest desired centre margin minus the clearance ``f R / min Z*`` (px)."""
    w, h = kn.image_size
    s = sc.s_goal
    m = np.minimum(np.minimum(s[:, 0], w - s[:, 0]), np.minimum(s[:, 1], h - s[:, 1]))
    return float(m.min() - kn.K_hat[0, 0] * R / sc.true_goal_depths.min())


@pytest.mark.parametrize("method", METHODS)
def test_goal_close_to_the_border_stays_reachable(cfg, method):
    """With the clearance the goal rule limits the influence distance by the desired *rim* margin: marks whose
    disks end 2 px from the border still converge (the barrier vanishes at the goal); a disk not inside the
    image is refused with a named error."""
    sc = draw_scenario(cfg, 6)
    kn = knowledge(sc, cfg)
    Zg = sc.true_goal_depths.min()  # the desired view is the closer one here (0.28 m against 0.77 m)
    px_per_m = kn.K_hat[0, 0] / Zg
    R = kn.mark_radius_m + (_goal_rim(sc, kn, kn.mark_radius_m) - 2.0) / px_per_m  # desired rims 2 px inside
    assert _goal_rim(sc, kn, R) == pytest.approx(2.0, abs=1e-9)
    close = plan_method(method, replace(kn, mark_radius_m=R), sc.s_init, sc.s_goal, cfg.plan)
    assert close.converged, close.message
    assert rim_margin(close, kn.K_hat, R, kn.d_star_hat) > 0.0
    big = R + 3.0 / px_per_m  # the desired rim 1 px outside the image
    with pytest.raises(PointOutsideImageError, match="s_goal: mark .* disk"):
        plan_method(method, replace(kn, mark_radius_m=big), sc.s_init, sc.s_goal, cfg.plan)
