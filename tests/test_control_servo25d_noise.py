"""2.5D visual servoing under pixel noise: the motion fitted with the plane normal held
(:func:`vsplan.control.servo25d.fit_motion_to_points`), the normal kept by its constancy
(:class:`vsplan.control.Servo25D`), and the law on broad_targets' scenes (projection mode, the sweep's own
backend and seeds)."""

from __future__ import annotations

import numpy as np
import pytest

from vsplan.control import Servo25D
from vsplan.control.servo25d import fit_motion_to_points
from vsplan.geometry import make_pose, rotvec_to_matrix
from vsplan.homography import PlanarMotion
from vsplan.servo.loop import Outcome, ServoSettings, run_servo
from vsplan.servo.projection import ProjectionPlant
from vsplan.sweep.backends import ProjectionBackend
from vsplan.sweep.scenarios import draw_scenario
from vsplan.sweep.sweep_config import load_sweep_config

BROAD = "configs/sweeps/broad_targets.toml"


def _broad(trial: int, noise_px: float):
    cfg = load_sweep_config(BROAD, {"faults.pixel_noise_px": noise_px})
    return cfg, draw_scenario(cfg, trial)


def _transfer_cost(R, t, n, m_star_h, m):
    p = m_star_h @ R.T + (m_star_h @ n)[:, None] * t
    return float(((p[:, :2] / p[:, 2:] - m) ** 2).sum())


def _views(sc, cMg):
    """Normalized current points of the scenario's marks seen from the camera ``g -> c`` (``cMg``), and the
    desired ones (homogeneous)."""
    gP = sc.model_points @ sc.gMo[:3, :3].T + sc.gMo[:3, 3]
    cP = gP @ cMg[:3, :3].T + cMg[:3, 3]
    m_star_h = gP / gP[:, 2:]
    return cP[:, :2] / cP[:, 2:], m_star_h


def test_fit_motion_is_the_exact_motion_for_exact_projections():
    """Exact projections of the plane with its true normal: from a start 3 deg / 5 % of d* off, the fit returns the
    true ``(cRg, ctg / d*)`` (measured 1e-15; asserted 1e-9)."""
    _, sc = _broad(4, 0.0)
    cMg = make_pose(rotvec_to_matrix([0.2, -0.1, 0.3]), [0.03, -0.02, 0.05])
    m, m_star_h = _views(sc, cMg)
    n = sc.gMo[:3, 2]
    d = float(n @ sc.gMo[:3, 3])
    start = PlanarMotion(rotvec_to_matrix([0.05, 0.0, -0.03]) @ cMg[:3, :3], cMg[:3, 3] / d + 0.05, n)
    fit = fit_motion_to_points(start, m_star_h, m, iterations=6)
    np.testing.assert_allclose(fit.cRg, cMg[:3, :3], atol=1e-9)
    np.testing.assert_allclose(fit.ctg_over_d, cMg[:3, 3] / d, atol=1e-9)


def test_fit_motion_is_a_least_squares_minimum_of_the_transfer_error():
    """Noisy current points (0.3 px): the fitted motion is a stationary point of the transfer error (central
    differences of the cost in the 6 parameters: each below 1e-6 of the cost's scale, measured ~1e-12) and every
    perturbation of 1e-4 raises the cost."""
    _, sc = _broad(4, 0.0)
    cMg = make_pose(rotvec_to_matrix([0.1, 0.05, -0.2]), [0.02, 0.01, -0.04])
    m, m_star_h = _views(sc, cMg)
    m = m + np.random.default_rng(5).normal(0.0, 0.3 / 800.0, m.shape)
    n = sc.gMo[:3, 2]
    d = float(n @ sc.gMo[:3, 3])
    fit = fit_motion_to_points(PlanarMotion(cMg[:3, :3], cMg[:3, 3] / d, n), m_star_h, m)
    c0 = _transfer_cost(fit.cRg, fit.ctg_over_d, n, m_star_h, m)
    h = 1e-6
    for i in range(6):
        costs = []
        for sgn in (1.0, -1.0, 100.0, -100.0):
            dw, dt = np.zeros(3), np.zeros(3)
            (dw if i < 3 else dt)[i % 3] = sgn * h
            costs.append(_transfer_cost(rotvec_to_matrix(dw) @ fit.cRg, fit.ctg_over_d + dt, n, m_star_h, m))
        grad = (costs[0] - costs[1]) / (2 * h)
        assert abs(grad) * 1e-4 < 1e-6 * max(c0, 1e-12) + 1e-18, (i, grad, c0)
        assert min(costs[2:]) >= c0
    assert c0 > 0  # the noisy points are not a rigid view of the plane


def test_a_noisy_desired_image_is_reached():
    """broad_targets trial 4 (side 67 mm, tilt 33 deg), the desired image measured once with 0.1 px of noise and a
    noise-free servo: the law converges (measured: 366 frames, 1.0 mm / 0.16 deg). The error of the exact
    four-point homography has no zero for a desired image that no rigid motion reproduces: without the fit
    (``H`` used as measured) the same run stalls 14.7 mm / 1.9 deg from the goal and times out."""
    cfg, sc = _broad(4, 0.1)
    _, s_goal = ProjectionBackend(cfg, sc).views()
    plant = ProjectionPlant(sc.model_points, sc.gMo, sc.intrinsics, sc.gMi, dt=cfg.servo.dt)
    ctl = Servo25D(s_goal, sc.K_hat, sc.d_star_hat, lam=cfg.servo.gain)
    r = run_servo(plant, ctl, ServoSettings.from_config(cfg.servo, s_goal, np.eye(4)))
    assert r.outcome is Outcome.CONVERGED, r.message
    assert r.metrics.final_translation_error_mm < 2.0


@pytest.mark.parametrize("trial", [75, 2])
def test_the_constant_normal_is_kept(trial):
    """Two decompositions of the initial homography put every point in front of both cameras and the one whose
    normal is closest to the optical axis is the wrong one (broad_targets trials 75 and 2, exact projections: it
    diverged at frames 8 and 29). The plane's normal is constant in the goal frame, the other moves with the
    camera: the law keeps the constant one (measured within 0.01 deg of the true normal) and converges."""
    cfg, sc = _broad(trial, 0.0)
    plant = ProjectionPlant(sc.model_points, sc.gMo, sc.intrinsics, sc.gMi, dt=cfg.servo.dt)
    ctl = Servo25D(sc.s_goal, sc.K_hat, sc.d_star_hat, lam=cfg.servo.gain)
    r = run_servo(plant, ctl, ServoSettings.from_config(cfg.servo, sc.s_goal, np.eye(4)))
    assert r.outcome is Outcome.CONVERGED, r.message
    assert np.degrees(np.arccos(min(1.0, float(ctl.n_hat @ sc.gMo[:3, 2])))) < 0.5


@pytest.mark.parametrize("trial", [4, 5])
def test_noise_at_the_goal_commands_little_rotation(trial):
    """At the goal of broad_targets trials 4 and 5 (sides 67 and 60 mm), the desired image measured once and 300
    frames measured with 0.1 px of noise: every twist is finite and the commanded rotation stays small (measured
    max 0.23 / 0.34 deg/s at gain 0.5/s; with the exact four-point homography's own decomposition 2.7 / 2.8 deg/s:
    its rotation follows the noise). Asserted 1 deg/s."""
    cfg, sc = _broad(trial, 0.1)
    _, s_goal = ProjectionBackend(cfg, sc).views()
    ctl = Servo25D(s_goal, sc.K_hat, sc.d_star_hat, lam=cfg.servo.gain)
    far = ProjectionPlant(sc.model_points, sc.gMo, sc.intrinsics, sc.gMi, dt=cfg.servo.dt)
    ctl.twist(far.observe().features, 0)  # the normal from the initial view, as in a run
    plant = ProjectionPlant(sc.model_points, sc.gMo, sc.intrinsics, np.eye(4), dt=cfg.servo.dt, noise_px=0.1,
                            rng=np.random.default_rng(0))  # fmt: skip
    w = []
    for k in range(1, 301):
        T, _ = ctl.twist(plant.observe().features, k)
        assert np.all(np.isfinite(T)), k
        w.append(np.linalg.norm(T[3:]))
    assert np.degrees(max(w)) < 1.0
