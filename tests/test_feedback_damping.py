"""The tracking law's feedback under pixel noise: ``L-hat^+`` damped where the noise hides a tolerance-sized pose
error (:func:`vsplan.control.trajectory_tracking.feedback_damping`)."""

from pathlib import Path

import numpy as np
import pytest

import vsplan.methods as methods
from vsplan.camera import interaction_matrix
from vsplan.control import TrajectoryTrackingIBVS
from vsplan.control.base import pinv_damped
from vsplan.control.model_depths import ModelPlaneDepths
from vsplan.control.trajectory_tracking import feedback_damping
from vsplan.sweep.scenarios import draw_scenario
from vsplan.sweep.sweep_config import load_sweep_config
from vsplan.sweep.trial import run_trial

SWEEPS = Path(__file__).resolve().parents[1] / "configs" / "sweeps"
NOISE_20 = SWEEPS / "broad_targets_noise_20pct.toml"


def _noise_gain(config: Path, trial: int, damped: bool) -> float:
    """``||A L L-hat^+||`` at the goal view: how much of one frame's pixel noise the loop moves the true image by
    (``A = K_hat^-1 K``; ``L`` the true interaction matrix, ``L-hat`` the law's at ``K_hat`` with the depths the
    known target measures there)."""
    cfg = load_sweep_config(config, {"methods": ["planned_known"]})
    sc = draw_scenario(cfg, trial)
    K, K_hat = sc.intrinsics.K, sc.K_hat
    cP = sc.model_points @ sc.gMo[:3, :3].T + sc.gMo[:3, 3]
    x = cP[:, :2] / cP[:, 2:]
    p = x @ K[:2, :2].T + K[:2, 2]
    x_hat = (p - K_hat[:2, 2]) / np.diag(K_hat)[:2]
    L_hat = interaction_matrix(x_hat, ModelPlaneDepths(sc.model_points, K_hat)._measure(p))
    d = feedback_damping(sc.noise_px, K_hat[0, 0], cfg.servo.dt, cfg.servo.final_gain, 2e-3, np.radians(0.2))
    A = np.kron(np.eye(4), (np.linalg.inv(K_hat) @ K)[:2, :2])
    return float(np.linalg.norm(A @ interaction_matrix(x, cP[:, 2]) @ pinv_damped(L_hat, d if damped else None), 2))


def test_the_loop_amplifies_noise_on_a_small_target_under_a_wrong_k_and_the_damping_bounds_it():
    """broad_targets_noise_20pct trial 149 (60 mm target 0.46 m away, +20 % on fx, fy, u0, v0, 0.34 px): the
    singular values of ``L-hat`` span 4.1 to 0.0062, and through the wrong ``K_hat`` one frame's noise moves the
    true image by 44 times itself (measured 44.0; exact ``K``, same scene: 1.0); damped, 4.0."""
    assert _noise_gain(NOISE_20, 149, damped=False) > 20.0
    assert _noise_gain(NOISE_20, 149, damped=True) < 6.0
    assert _noise_gain(SWEEPS / "broad_targets_noise.toml", 149, damped=False) < 1.5


def test_no_damping_without_noise():
    """Exact measurements: zero damping, and the law's feedback inverse is its ``L-hat^+`` itself (the noise-free
    records and the goldens unchanged)."""
    assert not np.any(feedback_damping(0.0, 800.0, 0.04, 1.5, 2e-3, np.radians(0.2)))
    s = np.array([[[300.0, 220.0], [340.0, 220.0], [340.0, 260.0], [300.0, 260.0]]] * 3)
    K = np.array([[800.0, 0.0, 320.0], [0.0, 800.0, 240.0], [0.0, 0.0, 1.0]])
    ctl = TrajectoryTrackingIBVS(s, np.full((3, 4), 0.5), K, 0.04, damping=np.zeros(6))
    assert ctl.P_fb is ctl.L_pinv


@pytest.mark.parametrize(("trial", "undamped"), [(149, "timeout"), (225, "feature_lost")])
def test_the_noisy_small_target_scenes_converge_with_the_damping(trial, undamped, monkeypatch):
    """broad_targets_noise_20pct: without the damping trial 149 timed out (the error held at 2-5 px by the
    amplified noise) and trial 225 (52 mm target, 0.41 px) was lost (tracking error 1 -> 7 px in one frame);
    damped both converge (measured max tracking error 3.7 / 13.1 px)."""
    cfg = load_sweep_config(NOISE_20, {"methods": ["planned_known"]})
    assert run_trial(cfg, trial)[0]["outcome"] == "converged"
    monkeypatch.setattr(methods, "feedback_damping", lambda *a: np.zeros(6))
    assert run_trial(cfg, trial)[0]["outcome"] == undamped
