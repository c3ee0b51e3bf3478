"""The method registry: one entry per method, used by the sweep; a user's method through an entry point."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from vsplan import methods
from vsplan.cases import paper_case
from vsplan.config import PlannerConfig, ServoConfig
from vsplan.control import ClassicalIBVS, TrajectoryTrackingIBVS
from vsplan.errors import InvalidInputError

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "tests" / "data" / "entry_point_method"


def _knowledge():
    case = paper_case()
    K = case.intrinsics.K
    return case, methods.Knowledge(K, case.d_star, case.model_points, case.intrinsics.image_size)


def test_builtins_in_report_order_and_their_gains():
    assert [m.name for m in methods.BUILTIN_METHODS] == [
        "planned_known", "planned_planar", "ibvs_current", "ibvs_desired", "ibvs_mean", "pbvs", "vs25d"]  # fmt: skip
    sv = ServoConfig()
    assert methods.get_method("planned_known").gain_value(sv) == sv.tracking_gain == 12.0
    assert methods.get_method("pbvs").gain_value(sv) == sv.gain == 0.5
    assert set(methods.planned_methods()) >= {"planned_known", "planned_planar"}
    with pytest.raises(InvalidInputError, match="unknown method 'ibvs'"):
        methods.get_method("ibvs")


def test_plan_and_controller_from_the_registry():
    case, kn = _knowledge()
    plan = methods.plan("planned_known", kn, case.s_init, case.s_goal, PlannerConfig())
    assert plan.converged and np.abs(plan.features[-1] - case.s_goal).max() < 1.0
    ctl, gain = methods.make_controller("planned_known", methods.ControllerInputs(kn, case.s_goal, plan, ServoConfig()))
    assert isinstance(ctl, TrajectoryTrackingIBVS) and gain == 12.0
    ibvs, _ = methods.make_controller("ibvs_mean", methods.ControllerInputs(kn, case.s_goal, None, ServoConfig()))
    assert isinstance(ibvs, ClassicalIBVS)
    with pytest.raises(InvalidInputError, match="needs a plan"):
        methods.make_controller("planned_planar", methods.ControllerInputs(kn, case.s_goal, None, ServoConfig()))
    with pytest.raises(InvalidInputError, match="does not plan"):
        methods.plan("pbvs", kn, case.s_init, case.s_goal, PlannerConfig())
    with pytest.raises(InvalidInputError, match="true depths"):
        methods.make_controller("ibvs_current", methods.ControllerInputs(kn, case.s_goal, None,
                                                                         ServoConfig(ibvs_depth="true_depth")))  # fmt: skip


def test_goal_depths_are_d_star_hat_for_the_prior_normal():
    case, kn = _knowledge()
    Z = methods.goal_depths(case.s_goal, kn.K_hat, 0.37)
    assert np.array_equal(Z, np.full(4, 0.37))  # n* = optical axis: n*^T m*_j = 1 exactly


def test_an_entry_point_method_runs_in_vsplan_sweep(tmp_path):
    """A tiny installed package (a dist-info with an entry_points.txt on sys.path) adds ``example_ibvs``."""
    cfg = tmp_path / "sweep.toml"
    cfg.write_text(
        'name = "entry_point"\ntrials = 2\nmethods = ["example_ibvs", "ibvs_desired"]\n'
        "[displacement]\nthetau_deg = [4.0, -5.0, 10.0]\nt_mm = [10.0, -10.0, 20.0]\n"
    )
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(EXAMPLE), os.environ.get("PYTHONPATH", "")])}
    out = tmp_path / "out"
    proc = subprocess.run(
        [sys.executable, "-m", "vsplan", "sweep", "--config", str(cfg), "--out", str(out), "--workers", "1", "--quiet"],
        env=env, capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    df = pd.read_parquet(out / "trials.parquet")
    ours = df[df["method"] == "example_ibvs"]
    assert len(ours) == 2 and set(ours["outcome"]) == {"converged"}, ours[["outcome", "message"]]
    # its own controller ran: IBVS-desired at 1.5x the config's gain (the row's `gain`, 0.5/s, is the config's).
    # The regulator's error decays as exp(-lambda t), so it needs 1/1.5 of IBVS-desired's frames to reach the
    # same tolerance: measured 185 / 279 = 0.663 on both trials; 5 % tells 1.5x from 1.4x (0.714) and 1.6x (0.625)
    assert set(ours["gain"]) == {ServoConfig().gain}
    ref = df[df["method"] == "ibvs_desired"].set_index("trial")
    ratio = ours.set_index("trial")["iterations"] / ref["iterations"]
    assert np.allclose(ratio, 1 / 1.5, rtol=0.05), ratio.tolist()

    # without the package the name is refused, naming the field
    proc = subprocess.run([sys.executable, "-m", "vsplan", "sweep", "--config", str(cfg), "--out", str(tmp_path / "x")],
                          capture_output=True, text=True, timeout=120)  # fmt: skip
    assert proc.returncode == 2 and "methods.0" in proc.stdout + proc.stderr
