"""The global planner behind the potential field (vsplan.planning.global_search, vsplan.planning.strategy).

The scene: trial 9 of ``configs/sweeps/occluders.toml`` (the paper's displacement, a random square target, a
40 mm plate put on a mark's line of sight from a point of the straight camera path). The plate blocks the
straight path in Upsilon (a mark passes behind it, asserted below), and the field stalls against it with both
planners (measured: known ``occluded`` at step 2006, a mark 59.7 px from the plate; planar ``occluded`` at
step 870).
"""

from __future__ import annotations

from functools import cache
from pathlib import Path

import numpy as np
import pytest

from vsplan.errors import ConfigError
from vsplan.geometry import matrix_to_rotvec
from vsplan.planning import PlanStatus, plan_known_target, plan_planar_target
from vsplan.planning.core import PlannerOptions
from vsplan.planning.global_search import Constraints, SearchOptions
from vsplan.planning.known import KnownTargetModel
from vsplan.planning.occlusion import occlusion_potential
from vsplan.sweep.backends import knowledge
from vsplan.sweep.occluders import trial_occluders, with_occluders
from vsplan.sweep.scenarios import draw_scenario
from vsplan.sweep.sweep_config import load_sweep_config, sweep_config_from_dict

SWEEP = Path(__file__).resolve().parents[1] / "configs" / "sweeps" / "occluders.toml"
TRIAL = 9


@cache
def scene():
    cfg = load_sweep_config(SWEEP)
    sc = draw_scenario(cfg, TRIAL)
    kn = with_occluders(knowledge(sc, cfg), sc, trial_occluders(cfg, sc))
    return cfg, sc, kn


def plan_known(strategy: str, seed: int | None = 0, **search):
    cfg, sc, kn = scene()
    rng = None if seed is None else np.random.default_rng(seed)
    return plan_known_target(
        kn.model_points, sc.s_init, sc.s_goal, kn.K_hat, kn.image_size, occluders=list(kn.occluders),
        strategy=strategy, search=SearchOptions(**search) if search else None, rng=rng,
        **cfg.plan.occlusion_options(), **cfg.plan.options(kn.image_size[0]),
    )  # fmt: skip


def known_setup():
    """The known-target model, Upsilon_0, the occlusion potential and the field's options of the scene."""
    cfg, sc, kn = scene()
    gMo = sc.gMo
    gP = kn.model_points @ gMo[:3, :3].T + gMo[:3, 3]
    gX = [X @ gMo[:3, :3].T + gMo[:3, 3] for X in kn.occluders]
    ups0 = np.concatenate((sc.gMi[:3, 3], matrix_to_rotvec(sc.gMi[:3, :3])))
    pot = occlusion_potential(
        gX,
        kn.K_hat,
        kn.image_size[0],
        **{"margin_px": cfg.plan.occlusion_margin_px, "clearance_px": cfg.plan.occlusion_clearance_px},
    )
    opts = PlannerOptions(**cfg.plan.options(kn.image_size[0]))
    return KnownTargetModel(gP, kn.K_hat), ups0, pot, opts


def test_the_plate_blocks_the_straight_path_and_the_field_stalls():
    model, ups0, pot, _ = known_setup()
    gaps = []
    for lam in np.linspace(0.0, 1.0, 401):
        u = (1.0 - lam) * ups0
        p, depth, _ = model.features(u)
        gaps.append(pot.min_distance(u, p, depth))
    assert min(gaps) < 0  # a mark centre behind the plate on the straight line in Upsilon
    field = plan_known("field")
    assert field.status == PlanStatus.OCCLUDED, field.message


@pytest.mark.parametrize("planner", ["known", "planar"])
def test_the_global_planner_finds_a_path_where_the_field_stalls(planner):
    cfg, sc, kn = scene()
    if planner == "known":
        field, auto = plan_known("field"), plan_known("auto")
    else:
        common = dict(occluders=list(kn.occluders_goal), **cfg.plan.occlusion_options(),
                      **cfg.plan.options(kn.image_size[0]))  # fmt: skip
        field = plan_planar_target(sc.s_init, sc.s_goal, kn.K_hat, kn.image_size, kn.d_star_hat, strategy="field",
                                   **common)  # fmt: skip
        auto = plan_planar_target(sc.s_init, sc.s_goal, kn.K_hat, kn.image_size, kn.d_star_hat, strategy="auto",
                                  rng=np.random.default_rng(0), **common)  # fmt: skip
    assert field.status == PlanStatus.OCCLUDED, field.message
    assert auto.converged, auto.message
    assert "global planner: path found" in auto.message
    np.testing.assert_allclose(auto.features[-1], sc.s_goal, atol=1e-9)


def test_every_constraint_holds_densely_along_the_global_path():
    """Between consecutive samples of the plan (20 poses each, linear in Upsilon, checked with the numpy
    reference), every mark is in front, inside the image limits and outside the plate's silhouette."""
    model, ups0, pot, opts = known_setup()
    plan = plan_known("global")
    assert plan.converged, plan.message
    _, sc, kn = scene()
    cons = Constraints(model, ups0, kn.K_hat, kn.image_size, opts.for_image(kn.image_size[0]), SearchOptions(),
                       pot, None, fast=False)  # fmt: skip
    U = plan.upsilon
    worst_img, worst_occ = np.inf, np.inf
    for a, b in zip(U[:-1], U[1:], strict=True):
        for lam in np.linspace(0.0, 1.0, 20, endpoint=False):
            s = cons.evaluate((1 - lam) * a + lam * b, None)
            assert np.all(s.depth > 0)
            worst_img, worst_occ = min(worst_img, s.m_img), min(worst_occ, s.m_occ)
    # The search keeps 10 px at its checked poses, which are at most check_px = 2 px of image motion apart: at
    # least 8 px anywhere (the field's part keeps more). Measured: image margin 21.9 px to the barrier's
    # limits, plate gap 10.4 px beyond the 24 px clearance.
    req = SearchOptions().check_px
    assert worst_img > cons.image_req - req and worst_occ > cons.occ_req - req, (worst_img, worst_occ)
    assert cons.image_req == cons.occ_req == 10.0


def test_the_global_planner_is_deterministic_for_a_seed():
    a, b = plan_known("global", seed=5), plan_known("global", seed=5)
    assert a.converged and b.converged
    assert np.array_equal(a.upsilon, b.upsilon) and np.array_equal(a.features, b.features)
    c = plan_known("global", seed=6)
    assert c.converged
    assert c.upsilon.shape != a.upsilon.shape or not np.array_equal(c.upsilon, a.upsilon)  # the seed is used


def test_no_path_within_the_budget_is_no_path_found_never_a_success():
    r = plan_known("auto", max_nodes=2)
    assert r.status == PlanStatus.NO_PATH_FOUND and not r.converged
    assert r.failure_class == "no_path_found"
    assert "budget of 2 samples and tree nodes" in r.message and r.message.startswith("field: occluded")


def test_auto_returns_the_field_plan_unchanged_where_the_field_converges():
    from vsplan.cases import paper_case

    case = paper_case()
    args = (case.model_points, case.s_init, case.s_goal, case.intrinsics.K, case.intrinsics.image_size)
    field, auto = plan_known_target(*args, strategy="field"), plan_known_target(*args)
    assert field.converged
    assert np.array_equal(field.upsilon, auto.upsilon) and field.message == auto.message


def test_the_compiled_state_check_equals_the_reference():
    """``state_margins`` (numba) against the numpy reference at random poses around the straight path: the image
    margin to rounding; the plate gap where it is exact in the reference (below the potential's reach)."""
    model, ups0, pot, opts = known_setup()
    _, _, kn = scene()
    o = opts.for_image(kn.image_size[0])
    fast = Constraints(model, ups0, kn.K_hat, kn.image_size, o, SearchOptions(), pot, None)
    ref = Constraints(model, ups0, kn.K_hat, kn.image_size, o, SearchOptions(), pot, None, fast=False)
    rng = np.random.default_rng(3)
    reach = pot.margin_px
    compared = 0
    for _ in range(300):
        u = rng.random() * ups0 + rng.normal(scale=[0.05, 0.05, 0.05, 0.2, 0.2, 0.2])
        a, b = fast.evaluate(u, None), ref.evaluate(u, None)
        np.testing.assert_allclose(a.p, b.p, rtol=0, atol=1e-9)
        assert a.m_img == pytest.approx(b.m_img, abs=1e-9)
        if np.isfinite(b.m_occ) and b.m_occ < reach:
            assert a.m_occ == pytest.approx(b.m_occ, abs=1e-6)
            compared += 1
        else:
            assert a.m_occ >= min(b.m_occ, reach) - 1e-6
    assert compared > 30


def test_a_bad_strategy_is_a_named_error():
    data = load_sweep_config(SWEEP).model_dump(mode="json")
    data["plan"]["strategy"] = "random"
    with pytest.raises(ConfigError, match="plan.strategy"):
        sweep_config_from_dict(data)
    with pytest.raises(ValueError, match="strategy"):
        plan_known("sometimes")


def test_auto_searches_where_the_field_spends_its_budget():
    """Trial 735 of the occluders sweep: the field still descends along the plate's margin when its iteration
    budget runs out (measured: ``iteration_cap``, ||Upsilon|| 0.395 -> 0.334 over its last 200 steps); ``auto``
    then runs the search, which finds a path the field refines to the goal."""
    cfg = load_sweep_config(SWEEP)
    sc = draw_scenario(cfg, 735)
    kn = with_occluders(knowledge(sc, cfg), sc, trial_occluders(cfg, sc))

    def plan(strategy: str):
        return plan_known_target(
            kn.model_points, sc.s_init, sc.s_goal, kn.K_hat, kn.image_size, occluders=list(kn.occluders),
            strategy=strategy, rng=np.random.default_rng(0),
            **cfg.plan.occlusion_options(), **cfg.plan.options(kn.image_size[0]),
        )  # fmt: skip

    field = plan("field")
    assert field.status == PlanStatus.ITERATION_CAP, field.message
    auto = plan("auto")
    assert auto.converged and "global planner: path found" in auto.message, auto.message
