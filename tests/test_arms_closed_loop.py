"""The arms in closed loop (CI size): each configs/robots/*_fig*.toml case at 320x240 through every stage.

Same cases as the shipped configs (the paper's displacement, flange-mounted camera with a rotated hand-eye
transform, dynamic actuation), at half the image size and half the focal length (the same field of view), with
``calibrate.source = "ground_truth"`` (the estimation is exercised by tests/test_pipeline_cli.py; here the arm is). Each
run takes ~10-15 s of simulated time. Measured at this size: converged, smallest joint margin 0.90 rad (xArm6) and
0.58 rad (Panda) over the run; along the plan 0.90 and 0.27 rad (:data:`MEASURED_MARGIN_RAD`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vsplan.config import load_config
from vsplan.logging import read_mcap
from vsplan.robot_models import chain_for
from vsplan.stages.analyze import run_analyze
from vsplan.stages.calibrate import run_calibrate
from vsplan.stages.plan import run_plan
from vsplan.stages.servo import run_servo_stage

CONFIGS = Path(__file__).resolve().parents[1] / "configs" / "robots"
SMALL = {
    "camera.width": 320,
    "camera.height": 240,
    "camera.fx": 400.0,
    "camera.fy": 400.0,
    "calibrate.source": "ground_truth",
    "logging.image_every": 0,
}
#: Smallest joint-limit margin (rad) measured over the run and along the plan, per case (analyze's metrics). The
#: test asks for half of each: room for other paths of the same case, not for one that grazes a limit.
MEASURED_MARGIN_RAD = {"xarm6_fig5": (0.896, 0.898), "panda_fig7": (0.581, 0.271)}


@pytest.mark.parametrize("case", ["xarm6_fig5", "panda_fig7"])
def test_arm_converges_in_closed_loop_with_dynamics_inside_its_joint_limits(case, tmp_path):
    cfg = load_config(CONFIGS / f"{case}.toml", SMALL)
    assert cfg.actuation == "dynamic"
    run_calibrate(cfg, tmp_path)
    run_plan(cfg, tmp_path)
    run_servo_stage(cfg, tmp_path)
    m = run_analyze(tmp_path)
    assert m["outcome"] == "converged", m["outcome_message"]
    assert m["robot"] == cfg.scene.robot
    run_margin, plan_margin = MEASURED_MARGIN_RAD[case]
    assert m["min_joint_limit_margin_rad"] > 0.5 * run_margin
    assert m["planned_min_joint_limit_margin_rad"] > 0.5 * plan_margin
    # every logged joint configuration is inside the limits
    chain = chain_for(cfg.scene.robot)
    qs = read_mcap(tmp_path / "servo.mcap", topics=["/servo/state"]).arrays("/servo/state", "joint_positions")
    q = np.array([x for x in qs if len(x)])  # the last frame (convergence test, no motion) has none
    assert len(q) > 100 and q.shape[1] == chain.n_dof and np.all(q > chain.lower) and np.all(q < chain.upper)


@pytest.mark.parametrize(
    ("case", "outcome"), [("xarm6_no_joint_limits", "joint_limit"), ("xarm6_joint_limits", "converged")]
)
def test_the_joint_limit_pair_at_ci_size(case, outcome, tmp_path):
    """Without the joint-limit potential the paper's plan drives the xArm6's elbow (joint 3) into its upper limit
    and the servo stops there; with it the plan keeps every joint >= 0.3 rad inside and the run converges
    (measured at 640x480: joint_limit at 6.0 s / converged at 12.8 s with 0.40 rad of margin)."""
    cfg = load_config(CONFIGS / f"{case}.toml", SMALL)
    run_calibrate(cfg, tmp_path)
    run_plan(cfg, tmp_path)
    run_servo_stage(cfg, tmp_path)
    m = run_analyze(tmp_path)
    assert m["outcome"] == outcome, m["outcome_message"]
    if outcome == "joint_limit":
        assert "joint3" in m["outcome_message"] and m["planned_min_joint_limit_margin_rad"] < 0
    else:
        assert m["min_joint_limit_margin_rad"] > 0.3 and m["planned_min_joint_limit_margin_rad"] > 0.3
