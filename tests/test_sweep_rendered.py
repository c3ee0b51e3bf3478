"""A rendered-mode sweep (PyBullet eye-in-hand robot, rendered 160x120 images, blob tracking) runs through
the same code path as the projection sweeps: run_sweep on an embedded LocalCluster, parquet rows, report."""

import numpy as np
import pandas as pd
import pytest

from vsplan.sweep.backends import make_backend
from vsplan.sweep.report import write_report
from vsplan.sweep.run import run_sweep
from vsplan.sweep.scenarios import draw_scenario
from vsplan.sweep.sweep_config import sweep_config_from_dict

TINY = {
    "name": "rendered_tiny",
    "seed": 1,
    "trials": 2,
    "mode": "rendered",
    "methods": ["planned_known", "ibvs_desired"],
    "camera": {"width": 160, "height": 120},
    "target": {"side_mm": {"range": [150, 200]}, "tilt_deg": {"range": [0, 10]}},
    # a 160x120 image resolves the pose to a few mm: loosen the pose tolerance accordingly
    "servo": {"convergence_translation_mm": 5.0, "convergence_rotation_deg": 0.5, "max_time_s": 25.0},
}


def test_rendered_views_match_the_projections():
    cfg = sweep_config_from_dict(TINY)
    sc = draw_scenario(cfg, 0)
    backend = make_backend(cfg, sc)
    try:
        s_init, s_goal = backend.views()
    finally:
        backend.close()
    # blob centroids of the rendered disks vs the pinhole projection of their centres
    assert np.abs(s_goal - sc.s_goal).max() < 0.5
    assert np.abs(s_init - sc.s_init).max() < 1.0


def test_rendered_sweep_runs_through_run_sweep(tmp_path):
    cfg = sweep_config_from_dict(TINY)
    run = run_sweep(cfg, tmp_path / "out", workers=1, quiet=True)
    assert (run.new_trials, run.workers) == (2, 1)
    df = pd.read_parquet(tmp_path / "out" / "trials.parquet")
    assert len(df) == 4 and set(df["mode"]) == {"rendered"}
    by = df.set_index(["trial", "method"])
    for t in (0, 1):
        known = by.loc[(t, "planned_known")]
        assert known["outcome"] == "converged", known["message"]
        assert known["final_translation_error_mm"] <= 5.0 and known["min_margin_px"] > 2.0
        assert known["sim_time_s"] == pytest.approx(known["iterations"] * cfg.servo.dt)
        ibvs = by.loc[(t, "ibvs_desired")]
        assert ibvs["outcome"] == "feature_lost" and "image border" in ibvs["message"]
    summary = write_report(tmp_path / "out").read_text()
    assert "mode: rendered" in summary and "| planned_known | 2 | 2 | 100.0% |" in summary


def test_joint_limit_gain_needs_an_arm():
    """``plan.joint_limit_gain`` is a planner key of the sweeps too, but only an arm has joints for it: a projection
    sweep or the gantry is refused, naming the field."""
    from vsplan.errors import ConfigError

    for extra in ({"mode": "projection"}, {"rendered": {"robot": "gantry"}}):
        with pytest.raises(ConfigError, match="plan.joint_limit_gain"):
            sweep_config_from_dict({**TINY, **extra, "plan": {"joint_limit_gain": 1.0}})
    cfg = sweep_config_from_dict({**TINY, "rendered": {"robot": "xarm6"}, "plan": {"joint_limit_gain": 1.0}})
    assert cfg.plan.joint_limit_gain == 1.0 and cfg.plan.joint_limit_zone == 0.1


def test_an_arm_sweep_plans_with_the_joint_limits():
    """broad_targets_rendered_panda trial 2 with ``plan.joint_limit_gain = 1``: the trial's planner is given the
    Panda's chain, its joints at the initial image and the hand-eye estimate (as an experiment's plan stage), and the
    plan keeps every joint away from its limits (measured minimum planned margin 0.24 rad, joint 2); without the
    gain the planner knows no robot and returns no joint path."""
    from dataclasses import replace
    from pathlib import Path

    from vsplan.methods import plan as plan_method
    from vsplan.sweep.backends import knowledge
    from vsplan.sweep.sweep_config import load_sweep_config

    config = Path(__file__).resolve().parents[1] / "configs" / "sweeps" / "broad_targets_rendered_panda.toml"
    out = {}
    for gain in (0.0, 1.0):
        # the noise-free render: with the sensor model's noise (views 0.007 px apart) the joint-limit planner
        # stalls at step 223 on this trial ("no step ... keeps the joints inside their limits"), a planning
        # fragility reported to the planner's owners, not what this test is about
        cfg = load_sweep_config(
            config, {"methods": ["planned_known"], "plan.joint_limit_gain": gain, "sensor.enabled": False}
        )
        sc = draw_scenario(cfg, 2)
        backend = make_backend(cfg, sc)
        try:
            s_init, s_goal = backend.views()
            joints = backend.joint_limits()
            kn = knowledge(sc, cfg) if joints is None else replace(knowledge(sc, cfg), joints=joints)
            plan = plan_method("planned_known", kn, s_init, s_goal, cfg.plan)
            chain = backend.scene.robot.chain
            if gain > 0:  # the robot as the backend built it, at its initial joints
                assert joints.chain is chain
                np.testing.assert_array_equal(joints.q_init, backend.scene.q_init)
            else:
                assert joints is None
            out[gain] = (plan, chain)
        finally:
            backend.close()
    assert out[0.0][0].converged and out[0.0][0].joint_positions is None
    plan, chain = out[1.0]
    assert plan.converged and plan.joint_positions is not None
    q = plan.joint_positions
    margin = np.minimum(q - chain.lower, chain.upper - q).min()
    assert 0.2 < margin < 0.3  # measured 0.241 rad


def test_an_arm_sweeps_planner_is_given_the_hand_eye_estimate():
    """With a hand-eye error (5 mm, 1 deg) the joint-limit settings of the arm sweep's planner carry ``eMc-hat`` =
    ``eMc cMc-hat`` (the trial's drawn estimate), not the robot's true ``eMc``."""
    from pathlib import Path

    from vsplan.geometry import pose_error
    from vsplan.sweep.sweep_config import load_sweep_config

    config = Path(__file__).resolve().parents[1] / "configs" / "sweeps" / "broad_targets_rendered_panda.toml"
    cfg = load_sweep_config(config, {"methods": ["planned_known"], "plan.joint_limit_gain": 1.0,
                                     "calibrate.hand_eye_translation_mm": 5.0,
                                     "calibrate.hand_eye_rotation_deg": 1.0})  # fmt: skip
    sc = draw_scenario(cfg, 2)
    backend = make_backend(cfg, sc)
    try:
        joints, eMc = backend.joint_limits(), backend.scene.eMc
    finally:
        backend.close()
    np.testing.assert_allclose(joints.eMc, eMc @ sc.cMc_hat, rtol=0, atol=1e-12)
    dt_m, dr = pose_error(eMc, joints.eMc)  # the drawn error, to rounding (measured 5.000 mm, 1.000 deg)
    assert dt_m == pytest.approx(5e-3, rel=1e-9) and dr == pytest.approx(np.deg2rad(1.0), rel=1e-9)
