"""Depths of a known planar target measured in the current image (vsplan.control.model_depths) and what they fix.

The measurement: exact depths with the true intrinsics, exact *ratios* with wrong ones (the third row of any
``K`` is ``(0, 0, 1)``), named errors. The closed loop: seeded +20 % calibration-error scenes of
broad_targets_20pct where the known-target plan's depths made ``L-hat^+ L`` lose positivity fail with
``servo.tracking_depth = "plan"`` and converge with the measured depths; along trial 10's run the loop matrix
keeps eigenvalues with positive real parts where the plan's depths gave a negative one. Under pixel noise: the
predicted spread of the measured depths matches a Monte Carlo one, and on noisy scenes of broad_targets_noise where
the image does not determine them the gate keeps the plan's depths (lost without it).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vsplan.camera import Intrinsics, interaction_matrix, project_points
from vsplan.cases import square_target
from vsplan.control import model_depths
from vsplan.control.base import pinv_full_rank
from vsplan.control.model_depths import DEPTH_STD_MAX, ModelPlaneDepths, is_planar, plane_coordinates
from vsplan.control.trajectory_tracking import TrajectoryTrackingIBVS
from vsplan.errors import InvalidInputError
from vsplan.geometry import make_pose, rotvec_to_matrix, transform_points
from vsplan.methods import ControllerInputs, make_controller
from vsplan.methods import plan as plan_method
from vsplan.servo.loop import ServoSettings, run_servo
from vsplan.sweep.backends import knowledge, make_backend
from vsplan.sweep.scenarios import draw_scenario
from vsplan.sweep.sweep_config import load_sweep_config
from vsplan.sweep.trial import run_method

CONFIG_20 = Path(__file__).resolve().parents[1] / "configs" / "sweeps" / "broad_targets_20pct.toml"
CONFIG_NOISE = Path(__file__).resolve().parents[1] / "configs" / "sweeps" / "broad_targets_noise.toml"
K = Intrinsics(800.0, 800.0, 320.0, 240.0, 640, 480).K
#: The sweeps' calibration-error model ("scale"): fx, fy, u0, v0 all x 1.2.
K_HAT = np.diag([1.2, 1.2, 1.0]) @ K


def _view(side=0.06, rotvec=(0.5, -0.3, 0.8), t=(0.02, -0.01, 0.35)):
    """A small tilted square target: model points, their camera-frame points and pixels."""
    oP = square_target(side)
    cMo = make_pose(rotvec_to_matrix(rotvec), t)
    cP = transform_points(cMo, oP)
    return oP, cP, project_points(cP, K)[0]


def test_exact_intrinsics_give_the_true_depths():
    oP, cP, s = _view()
    Z = ModelPlaneDepths(oP, K).depths(s)
    np.testing.assert_allclose(Z, cP[:, 2], rtol=1e-10)  # measured 1.1e-15


def test_wrong_intrinsics_change_only_the_common_scale():
    """+20 % on fx, fy, u0, v0: the ratios Z_i / Z_j are exact, the common scale off by the focal lengths' error."""
    oP, cP, s = _view()
    Z = ModelPlaneDepths(oP, K_HAT).depths(s)
    ratio = Z / cP[:, 2]
    np.testing.assert_allclose(ratio, ratio[0], rtol=1e-10)  # measured 3.8e-16
    assert 1.1 < ratio[0] < 1.3  # measured 1.181 (the focal lengths' 20 %, a principal-point term on top)


def test_more_than_four_coplanar_marks_use_the_least_squares_homography():
    oP4, _, _ = _view()
    oP = np.vstack((oP4, [[0.01, 0.02, 0.0], [-0.02, 0.005, 0.0]]))
    cMo = make_pose(rotvec_to_matrix((0.5, -0.3, 0.8)), (0.02, -0.01, 0.35))
    cP = transform_points(cMo, oP)
    s = project_points(cP, K)[0]
    Z = ModelPlaneDepths(oP, K_HAT).depths(s)
    np.testing.assert_allclose(Z / cP[:, 2], Z[0] / cP[0, 2], rtol=1e-8)  # measured 5.6e-16


def test_depths_equal_the_numpy_formula_bit_for_bit():
    """depths() computes lambda-hat = sqrt(|c_1| |c_2|) and the checks on floats: the same values as the array
    expressions (np.linalg.norm, np.sqrt, np.all) exactly (np.array_equal; measured: 0 of 500 random views differ)."""
    from vsplan.homography import homography_4_points

    rng = np.random.default_rng(11)
    for _ in range(500):
        oP, _, s = _view(rng.uniform(0.04, 0.2), rng.normal(scale=0.4, size=3), (*rng.normal(scale=0.03, size=2), 0.4))
        md = ModelPlaneDepths(oP, K_HAT)
        G = homography_4_points(md.ab, s)
        M = md.K_hat_inv @ G
        lam = float(np.sqrt(np.linalg.norm(M[:, 0]) * np.linalg.norm(M[:, 1])))
        mu = md.ab_h @ G[2]
        Z_ref = mu / lam if mu.sum() > 0 else -mu / lam
        assert np.all(Z_ref > 0) and np.array_equal(md.depths(s), Z_ref)


def test_unmeasured_marks_and_bad_models():
    oP, _, s = _view()
    md = ModelPlaneDepths(oP, K)
    s_nan = s.copy()
    s_nan[2] = np.nan
    assert md.depths(s_nan) is None  # four correspondences needed: the caller keeps the plan's depths
    with pytest.raises(InvalidInputError, match="coplanar"):
        plane_coordinates(oP + np.array([0.0, 0.0, 0.01]) * np.arange(4)[:, None])
    with pytest.raises(InvalidInputError, match="model_points"):
        ModelPlaneDepths(oP[:3], K)
    assert is_planar(oP) and not is_planar(np.eye(4, 3) + [[0, 0, 0.1], [0, 0, 0], [0, 0, 0], [0, 0, 0]])


def test_the_tracker_refuses_both_depth_sources():
    oP, _, s = _view()
    s_star = np.repeat(s[None], 3, axis=0)
    Z = np.full((3, 4), 0.35)
    with pytest.raises(InvalidInputError, match="not both"):
        TrajectoryTrackingIBVS(s_star, Z, K, 0.04, depth_observer=True, model_points=oP)
    with pytest.raises(InvalidInputError, match="marks"):
        TrajectoryTrackingIBVS(s_star, Z, K, 0.04, model_points=np.vstack((oP, [[0.01, 0.0, 0.0]])))


# ------------------------------------------------------------- the +20 % calibration-error broad scenes
#: planned_known failures of broad_targets_20pct's first 200 trials with the plan's depths (main 8babcb0,
#: /work/sweeps3): feature_lost after the tracking error grew to 521, 277, 243 px. Measured with the measured
#: depths: all converge (max tracking error 20.9, 5.8, 14.2 px).
FAILING = (10, 15, 189)


def _setup(trial, depth):
    cfg = load_sweep_config(CONFIG_20, {"methods": ["planned_known"]})
    cfg = cfg.model_copy(update={"servo": cfg.servo.model_copy(update={"tracking_depth": depth})})
    sc = draw_scenario(cfg, trial)
    return cfg, sc, make_backend(cfg, sc)


@pytest.mark.parametrize("trial", FAILING)
def test_calibration_error_scenes_fail_with_plan_depths_and_converge_with_measured_depths(trial):
    outcomes = {}
    for depth in ("plan", "observer"):
        cfg, sc, backend = _setup(trial, depth)
        s_init, s_goal = backend.views()
        row, _ = run_method("planned_known", cfg, sc, backend, s_init, s_goal)
        outcomes[depth] = row["outcome"]
    assert outcomes == {"plan": "feature_lost", "observer": "converged"}, outcomes


def _true_loop_matrix_factor(sc, K_hat, wMc):
    """The true image Jacobian of the marks in K_hat-normalized coordinates at the camera pose wMc, (2N, 6)."""
    cP = transform_points(np.linalg.inv(wMc) @ sc.gMo, sc.model_points)
    A = (np.linalg.inv(K_hat) @ sc.intrinsics.K)[:2, :2]
    L = interaction_matrix(cP[:, :2] / cP[:, 2:], cP[:, 2]).reshape(-1, 2, 6)
    return np.einsum("ij,njk->nik", A, L).reshape(-1, 6)


def test_measured_depths_keep_the_loop_matrix_positive_where_the_plan_depths_do_not():
    """Trial 10 with the plan's depths: min Re eig(L-hat^+ L) falls from 0.96 to -1.7 between frames 66 and 80
    (the tracking error grows from 2 to 521 px). Along the same run, L-hat with the depths measured in each
    image keeps min Re eig > 0.5 up to frame 80 (measured 0.555 at its lowest, frame 16)."""
    cfg, sc, backend = _setup(10, "plan")
    s_init, s_goal = backend.views()
    kn = knowledge(sc)
    plan = plan_method("planned_known", kn, s_init, s_goal, cfg.plan)
    ctl, _ = make_controller("planned_known", ControllerInputs(kn, s_goal, plan, cfg.servo))
    res = run_servo(backend.plant(), ctl, ServoSettings.from_config(cfg.servo, s_goal, np.eye(4)))
    assert res.outcome.value == "feature_lost"
    md = ModelPlaneDepths(sc.model_points, kn.K_hat)
    plan_min, measured_min = np.inf, np.inf
    for k in range(81):
        L = _true_loop_matrix_factor(sc, kn.K_hat, res.record["wMc"][k])
        plan_min = min(plan_min, np.linalg.eigvals(ctl.L_pinv[k] @ L).real.min())
        L_hat = interaction_matrix(ctl.x_ref[k], md.depths(res.record["s"][k]))
        measured_min = min(measured_min, np.linalg.eigvals(pinv_full_rank(L_hat) @ L).real.min())
    assert plan_min < -1.0  # measured -1.69
    assert measured_min > 0.5  # measured 0.555


# ------------------------------------------------------------- pixel noise: depths the image does not determine
@pytest.mark.parametrize(("side", "t", "sigma"), [(0.06, (0.02, -0.01, 0.35), 0.3), (0.06, (0.02, -0.01, 0.75), 0.3)])
def test_predicted_log_depth_spread_matches_monte_carlo(side, t, sigma):
    """``log_depth_std`` (finite differences of the closed form, first order) against the sample standard deviation
    of ``log Z_j`` over 4000 noisy images: within 15 % (measured 0.0111 / 0.0110 at 0.35 m, 0.0434 / 0.0419 at
    0.75 m, where the first order starts to bend; 4000 draws give the sample std ~1.1 % of statistical error)."""
    oP, _, s = _view(side=side, t=t)
    md = ModelPlaneDepths(oP, K, noise_px=sigma)
    predicted = md.log_depth_std(s)
    rng = np.random.default_rng(7)
    logs = []
    for _ in range(4000):
        Z = md._measure(s + rng.normal(0.0, sigma, s.shape))
        if Z is not None:
            logs.append(np.log(Z))
    sample = np.std(np.array(logs), axis=0).max()
    assert len(logs) == 4000
    assert abs(predicted / sample - 1) < 0.15, (predicted, sample)


def test_the_gate_drops_undetermined_depths_and_keeps_exact_ones():
    """60 mm target at 1 m, 0.3 px noise: predicted spread above DEPTH_STD_MAX (measured 0.074), depths None; at
    0.35 m and 0.03 px (measured 0.0011) and noise-free they are measured as without the gate."""
    oP, cP, s_far = _view(t=(0.02, -0.01, 1.0))
    far = ModelPlaneDepths(oP, K, noise_px=0.3)
    assert far.log_depth_std(s_far) > 2 * DEPTH_STD_MAX
    assert not far.determined(s_far) and far.depths(s_far) is None
    _, cP, s = _view()
    near = ModelPlaneDepths(oP, K, noise_px=0.03)
    assert near.determined(s)
    np.testing.assert_allclose(near.depths(s), cP[:, 2], rtol=1e-10)
    exact = ModelPlaneDepths(oP, K)
    assert exact.log_depth_std(s_far) == 0.0 and exact.determined(s_far)
    np.testing.assert_array_equal(exact.depths(s_far), exact._measure(s_far))
    with pytest.raises(InvalidInputError, match="noise_px"):
        ModelPlaneDepths(oP, K, noise_px=-1.0)


def test_compiled_spread_equals_the_numpy_formula():
    """Four marks take the compiled forward differences: the same value as the numpy ones (measured equal to
    ~1e-12 relative, the rounding of the differences' quotients); inf where a mark is not measured."""
    oP, _, s = _view(t=(0.02, -0.01, 0.75))
    md = ModelPlaneDepths(oP, K, noise_px=0.3)
    assert md.log_depth_std(s) == pytest.approx(md.log_depth_std(s, md._measure(s)), rel=1e-9)
    s_nan = s.copy()
    s_nan[2] = np.nan
    assert md.log_depth_std(s_nan) == np.inf and not md.determined(s_nan)


#: planned_known failures of broad_targets_noise (seed 1010, 0-0.5 px drawn per trial; both views the mean of 25
#: frames at rest, the feedback damped under noise) with every measured depth used: trial 75 (73 mm target tilted
#: 65 deg, 0.31 px) times out at 16.6 px, 573 mm from the goal; with the gate it converges. (Single-frame initial
#: views, undamped: trials 26 and 54 were lost at 38 / 59 px.) The first 120 trials have no other.
NOISY = (75,)


@pytest.mark.parametrize("trial", NOISY)
def test_noisy_scenes_fail_without_the_gate_and_converge_with_it(trial, monkeypatch):
    cfg = load_sweep_config(CONFIG_NOISE, {"methods": ["planned_known"]})
    sc = draw_scenario(cfg, trial)
    outcomes = {}
    for gate in ("off", "on"):
        if gate == "off":
            monkeypatch.setattr(model_depths, "DEPTH_STD_MAX", np.inf)
        else:
            monkeypatch.undo()
        backend = make_backend(cfg, sc)
        s_init, s_goal = backend.views()
        row, _ = run_method("planned_known", cfg, sc, backend, s_init, s_goal)
        outcomes[gate] = row["outcome"]
    assert outcomes["off"] != "converged" and outcomes["on"] == "converged", outcomes
