"""The sweep's random occluders (``[occluders]``, vsplan.sweep.occluders), projection mode."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vsplan.errors import ConfigError
from vsplan.geometry import inv_pose, matrix_to_rotvec, transform_points
from vsplan.planning.occlusion import OcclusionPotential
from vsplan.sweep.occluders import OccludingPlant, draw_occluders
from vsplan.sweep.scenarios import draw_scenario
from vsplan.sweep.sweep_config import load_sweep_config, sweep_config_from_dict
from vsplan.sweep.trial import run_trial

SWEEPS = Path(__file__).resolve().parents[1] / "configs" / "sweeps"


def small(avoidance: bool = True, **over):
    cfg = load_sweep_config(SWEEPS / "occluders.toml")
    data = cfg.model_dump(mode="json")
    data["methods"] = ["planned_known"]
    data["plan"]["occlusion_avoidance"] = avoidance
    data.update(over)
    return sweep_config_from_dict(data)


def test_occluders_are_drawn_on_a_line_of_sight_and_clear_of_both_views():
    cfg = small()
    for trial in range(5):
        sc = draw_scenario(cfg, trial)
        occ = draw_occluders(cfg, sc)
        assert len(occ) == 1 and occ[0].shape == (4, 3)
        again = draw_occluders(cfg, draw_scenario(cfg, trial))
        assert np.array_equal(occ[0], again[0])  # deterministic in seed and trial
        # the plate's side is 40 mm, and it lies between the marks and the initial camera path (0 < z < Z_mark)
        side = np.linalg.norm(occ[0][1] - occ[0][0])
        assert side == pytest.approx(0.040, rel=1e-9)
        gP = transform_points(sc.gMo, sc.model_points)
        assert 0 < occ[0][:, 2].max() < gP[:, 2].max()
        pot = OcclusionPotential(list(occ), sc.intrinsics.K, margin_px=40.0, clearance_px=24.0)
        assert pot.min_distance(np.zeros(6), sc.s_goal, gP[:, 2]) > 64.0
        ups_i = np.concatenate((sc.gMi[:3, 3], matrix_to_rotvec(sc.gMi[:3, :3])))
        iZ = transform_points(inv_pose(sc.gMi), gP)[:, 2]
        assert pot.min_distance(ups_i, sc.s_init, iZ) > 64.0


def test_a_mark_behind_an_occluder_is_lost_in_the_projection_plant():
    from vsplan.servo.projection import ProjectionPlant

    cfg = small()
    sc = draw_scenario(cfg, 0)
    gP = transform_points(sc.gMo, sc.model_points)
    plate = gP[2] * 0.5 + np.array([[-0.01, -0.01, 0], [0.01, -0.01, 0], [0.01, 0.01, 0], [-0.01, 0.01, 0]])
    raw = ProjectionPlant(sc.model_points, sc.gMo, sc.intrinsics, np.eye(4), dt=0.04)
    obs = OccludingPlant(raw, (plate,), sc.intrinsics.K).observe()
    assert obs.lost is not None and obs.lost.startswith("mark 2 hidden by occluder 0")
    assert OccludingPlant(raw, (plate + [0.2, 0.2, 0.0],), sc.intrinsics.K).observe().lost is None


def test_occluders_only_in_projection_mode():
    data = small().model_dump(mode="json")
    data["mode"] = "rendered"
    with pytest.raises(ConfigError, match="projection mode only"):
        sweep_config_from_dict(data)
    data["mode"] = "projection"
    data["occluders"]["depth_fraction"] = {"range": [0.0, 0.5]}
    with pytest.raises(ConfigError, match="depth_fraction"):
        sweep_config_from_dict(data)


def test_trial_rows_count_the_occluders_and_the_planner_avoids_them():
    """Trial 1: the plate lies on mark 2's line of sight from the straight camera path. Without the occlusion
    potential the planned run loses that mark behind the plate (measured: 2.3 px behind its silhouette); with
    it the same scene converges."""
    rows = run_trial(small(), 1)
    assert [r["n_occluders"] for r in rows] == [1]
    assert rows[0]["outcome"] == "converged", rows[0]["message"]
    assert rows[0]["plan_status"] == "converged"
    off = run_trial(small(avoidance=False), 1)
    assert off[0]["outcome"] == "feature_lost", off[0]["message"]
    assert off[0]["message"].startswith("mark 2 hidden by occluder 0"), off[0]["message"]


def test_a_plate_near_the_camera_plane_is_sampled_finely_and_its_mark_kept():
    """Trial 99, planar target: the plate comes within 16 mm of the camera plane (0.04 d*) and its silhouette
    sweeps ~40-300 px per plan sample while the marks move 2.5 px. Without the subdivision the planned run lost
    mark 2 behind it (measured: 29.3 px behind the silhouette, frame 2161, though every plan sample kept >= 44 px;
    tracking error 2.4 px there). The plan near the silhouette now holds every vertex to the search's vertex
    resolution (5 px: max(step_px 2.5, occlusion_margin_px 10 / 2)) and every inserted sample off the plate;
    the run converges (measured: 12651 plan samples instead of 2966)."""
    from vsplan.methods import get_method
    from vsplan.planning.occlusion import OcclusionPotential
    from vsplan.planning.planar import PlanarTargetModel
    from vsplan.planning.strategy import _vertex_images
    from vsplan.sweep.backends import knowledge
    from vsplan.sweep.occluders import trial_occluders, with_occluders

    cfg = small(methods=["planned_planar"])
    sc = draw_scenario(cfg, 99)
    kn = with_occluders(knowledge(sc, cfg), sc, trial_occluders(cfg, sc))
    plan = get_method("planned_planar").plan(kn, sc.s_init, sc.s_goal, cfg.plan)
    assert plan.converged, plan.message
    pot = OcclusionPotential([np.asarray(x) / kn.d_star_hat for x in kn.occluders_goal], kn.K_hat, margin_px=40.0,
                             clearance_px=24.0)  # fmt: skip
    model = PlanarTargetModel(sc.s_goal, plan.n_star, kn.K_hat, kn.d_star_hat)
    gaps = np.array([pot.min_distance(u, *model.features(u)[:2]) for u in plan.upsilon])
    q = _vertex_images(pot, plan.upsilon, np.array([model.features(u)[2] for u in plan.upsilon]))
    dv = np.nanmax(np.sqrt(np.sum((q[1:] - q[:-1]) ** 2, axis=2)), axis=1)
    near = np.minimum(gaps[:-1], gaps[1:]) - dv < 64.0
    # Equal parts in Upsilon move a vertex by equal parts to first order only: measured max 5.16 px.
    assert near.sum() > 1000 and dv[near].max() <= 1.1 * 5.0
    assert gaps.min() > 24.0
    rows = run_trial(cfg, 99)
    assert rows[0]["outcome"] == "converged", rows[0]["message"]


def test_an_online_replan_plans_around_the_same_occluders():
    """``servo.replan_px``: a replan (methods._tracking's replan_from) keeps the scene's occluders and the
    planner's occlusion settings. Trial 9, known target: the field alone stalls against the plate and the plan
    goes around it (the global planner); replanned from the initial image it is that plan again, while a plan
    that ignores the plate runs a mark behind it."""
    from vsplan.config import ServoConfig
    from vsplan.methods import ControllerInputs, get_method, make_controller
    from vsplan.planning import plan_known_target
    from vsplan.planning.occlusion import occlusion_margins
    from vsplan.sweep.backends import knowledge
    from vsplan.sweep.occluders import trial_occluders, with_occluders

    cfg = small()
    sc = draw_scenario(cfg, 9)
    kn = with_occluders(knowledge(sc, cfg), sc, trial_occluders(cfg, sc))
    plan = get_method("planned_known").plan(kn, sc.s_init, sc.s_goal, cfg.plan)
    assert plan.converged and "global planner" in plan.message, plan.message
    ctl, _ = make_controller("planned_known", ControllerInputs(kn, sc.s_goal, plan, ServoConfig(replan_px=5.0),
                                                               planner=cfg.plan))  # fmt: skip
    again = ctl.planner(np.array(sc.s_init, dtype=float))
    assert again.converged and again.message == plan.message
    np.testing.assert_array_equal(again.upsilon, plan.upsilon)
    gP = transform_points(sc.gMo, sc.model_points)
    blind = plan_known_target(sc.model_points, sc.s_init, sc.s_goal, kn.K_hat, kn.image_size,
                              **cfg.plan.options(kn.image_size[0]))  # fmt: skip
    gX = [transform_points(sc.gMo, X) for X in kn.occluders]
    assert occlusion_margins(blind.gMk, kn.K_hat, gP, gX).min() < 0
    assert occlusion_margins(again.gMk, kn.K_hat, gP, gX).min() > 24.0
