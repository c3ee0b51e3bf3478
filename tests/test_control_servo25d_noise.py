"""2.5D visual servoing under pixel noise: the fit of motion and normal with a prior on the normal
(:func:`vsplan.control.normal_hypotheses.fit_plane_motion`), the normal estimated over time per decomposition branch
(:class:`vsplan.control.normal_hypotheses.NormalHypotheses`), and the law on broad_targets' scenes (projection
mode, the sweep's own backend and seeds)."""

from __future__ import annotations

import numpy as np
import pytest

from vsplan.control import Servo25D
from vsplan.control.normal_hypotheses import fit_plane_motion, tangent_basis
from vsplan.geometry import make_pose, rotvec_to_matrix
from vsplan.homography import PlanarMotion
from vsplan.servo.loop import Outcome, ServoSettings, run_servo
from vsplan.servo.projection import ProjectionPlant
from vsplan.sweep.backends import ProjectionBackend
from vsplan.sweep.scenarios import draw_scenario
from vsplan.sweep.sweep_config import load_sweep_config
from vsplan.sweep.trial import run_trial

BROAD = "configs/sweeps/broad_targets.toml"
SIGMA = 0.3 / 800.0  # 0.3 px in normalized coordinates (broad_targets: f = 800 px)


def _broad(trial: int, noise_px: float):
    cfg = load_sweep_config(BROAD, {"faults.pixel_noise_px": noise_px})
    return cfg, draw_scenario(cfg, trial)


def _views(sc, cMg):
    """Normalized current points of the scenario's marks seen from the camera ``g -> c`` (``cMg``), and the
    desired ones (homogeneous)."""
    gP = sc.model_points @ sc.gMo[:3, :3].T + sc.gMo[:3, 3]
    cP = gP @ cMg[:3, :3].T + cMg[:3, 3]
    m_star_h = gP / gP[:, 2:]
    return cP[:, :2] / cP[:, 2:], m_star_h


def test_fit_is_the_exact_motion_and_normal_for_exact_projections():
    """Exact projections: from a start 3 deg / 5 % of d* off and a normal 4 deg off, without a prior, the fit returns
    the true ``(cRg, ctg / d*)`` and normal (8 equations, 8 unknowns; measured 4e-14, asserted 1e-8); with the normal
    held at the truth by a prior (information 1e12), the true motion too (measured 7e-16)."""
    _, sc = _broad(4, 0.0)
    cMg = make_pose(rotvec_to_matrix([0.2, -0.1, 0.3]), [0.03, -0.02, 0.05])
    m, m_star_h = _views(sc, cMg)
    n = sc.gMo[:3, 2]
    d = float(n @ sc.gMo[:3, 3])
    n_off = rotvec_to_matrix(np.deg2rad([3.0, -2.5, 0.0])) @ n
    start = PlanarMotion(rotvec_to_matrix([0.05, 0.0, -0.03]) @ cMg[:3, :3], cMg[:3, 3] / d + 0.05, n_off)
    fit = fit_plane_motion(start, np.zeros((2, 2)), m_star_h, m, SIGMA, iterations=60)
    np.testing.assert_allclose(fit.motion.cRg, cMg[:3, :3], atol=1e-8)
    np.testing.assert_allclose(fit.motion.ctg_over_d, cMg[:3, 3] / d, atol=1e-8)
    np.testing.assert_allclose(fit.motion.n_star, n, atol=1e-8)
    assert fit.positive
    held = fit_plane_motion(PlanarMotion(start.cRg, start.ctg_over_d, n), np.eye(2) * 1e12, m_star_h, m, SIGMA)
    np.testing.assert_allclose(held.motion.cRg, cMg[:3, :3], atol=1e-8)
    np.testing.assert_allclose(held.motion.ctg_over_d, cMg[:3, 3] / d, atol=1e-8)


def _noisy_fit(noise: float = 1.0):
    """A fit of points with ``noise`` x 0.3 px of noise and a prior ``noise`` x 2 deg off the true normal; the
    problem's pieces."""
    _, sc = _broad(4, 0.0)
    cMg = make_pose(rotvec_to_matrix([0.3, 0.2, -0.4]), [0.12, 0.05, 0.15])
    m, m_star_h = _views(sc, cMg)
    m = m + noise * np.random.default_rng(5).normal(0.0, SIGMA, m.shape)
    n = sc.gMo[:3, 2]
    d = float(n @ sc.gMo[:3, 3])
    n0 = rotvec_to_matrix(np.deg2rad([2.0 * noise, 0.0, 0.0])) @ n
    prior = np.array([[40.0, 10.0], [10.0, 20.0]])
    fit = fit_plane_motion(PlanarMotion(cMg[:3, :3], cMg[:3, 3] / d, n0), prior, m_star_h, m, SIGMA, iterations=50)
    return fit, n0, prior, m_star_h, m


def _objective(R, t, n, n0, prior, m_star_h, m):
    """F of vsplan.control.normal_hypotheses: the residuals over sigma and the prior on the tangent offset."""
    B0 = tangent_basis(n0)
    delta = np.linalg.solve(B0.T @ B0, B0.T @ (n / (n @ n0) - n0))  # n = (n0 + B0 delta) / |.|
    p = m_star_h @ R.T + (m_star_h @ n)[:, None] * t
    return float(((p[:, :2] / p[:, 2:] - m) ** 2).sum()) / SIGMA**2 + float(delta @ prior @ delta)


def test_fit_is_a_minimum_of_its_objective():
    """Noisy points and a prior: the fit is a stationary point of F. Central differences of 1e-6 in the 8
    parameters give gradients <= 6.2e-6 (measured) where F's curvature is 3e4-3e7 per unit^2: the fit is within
    5e-12 of the stationary point in every parameter (asserted 1e-9: gradient / curvature, the curvature by second
    differences of 1e-3); every perturbation of 1e-4 raises F."""
    fit, n0, prior, m_star_h, m = _noisy_fit()
    R, t, n = fit.motion.cRg, fit.motion.ctg_over_d, fit.motion.n_star
    B = tangent_basis(n)
    c0 = _objective(R, t, n, n0, prior, m_star_h, m)
    assert c0 == pytest.approx(fit.cost, rel=1e-9)
    h = 1e-6
    for i in range(8):
        costs = []
        for sgn in (1.0, -1.0, 100.0, -100.0, 1000.0, -1000.0):
            dx = np.zeros(8)
            dx[i] = sgn * h
            nn = n + B @ dx[6:]
            costs.append(_objective(rotvec_to_matrix(dx[:3]) @ R, t + dx[3:6], nn / np.linalg.norm(nn), n0, prior,
                                    m_star_h, m))  # fmt: skip
        grad = (costs[0] - costs[1]) / (2 * h)
        curvature = (costs[4] - 2.0 * c0 + costs[5]) / (1000.0 * h) ** 2
        assert abs(grad) / curvature < 1e-9, (i, grad, curvature)
        assert min(costs[2:4]) >= c0
    assert c0 > 0  # the noisy points are not a rigid view of the plane


@pytest.mark.parametrize(("noise", "rtol"), [(0.0, 1e-4), (1.0, 0.1)])
def test_posterior_information_is_the_profile_curvature(noise, rtol):
    """The fit's information on the normal is half the Hessian of the profile objective ``min_pose F`` (the pose
    refitted with the normal held) at the fit, central second differences of 2e-4 in the tangent basis: exact data
    within 1e-4 of the largest eigenvalue (measured 1.8e-6); 0.3 px of noise within 10 % (measured 7.2 %: the
    Gauss-Newton information leaves out the residuals' second-order term, which grows with them: 0.6 % at 0.03 px)."""
    fit, n0, prior, m_star_h, m = _noisy_fit(noise)
    n = fit.motion.n_star
    B = tangent_basis(n)

    def profile(dx):
        nn = n + B @ dx
        nn /= np.linalg.norm(nn)
        held = fit_plane_motion(PlanarMotion(fit.motion.cRg, fit.motion.ctg_over_d, nn), np.eye(2) * 1e14, m_star_h,
                                m, SIGMA, iterations=50)  # fmt: skip
        return _objective(held.motion.cRg, held.motion.ctg_over_d, held.motion.n_star, n0, prior, m_star_h, m)

    h = 2e-4
    Hs = np.empty((2, 2))
    e = np.eye(2) * h
    for i in range(2):
        for j in range(2):
            pp, pm = profile(e[i] + e[j]), profile(e[i] - e[j])
            mp, mm = profile(e[j] - e[i]), profile(-e[i] - e[j])
            Hs[i, j] = (pp - pm - mp + mm) / (4 * h * h)
    np.testing.assert_allclose(0.5 * Hs, fit.info, rtol=0, atol=rtol * np.abs(np.linalg.eigvalsh(fit.info)).max())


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
    max 0.22 / 0.22 deg/s at gain 0.5/s; with the exact four-point homography's own decomposition 2.7 / 2.8 deg/s:
    its rotation follows the noise). Asserted 1 deg/s."""
    cfg, sc = _broad(trial, 0.1)
    _, s_goal = ProjectionBackend(cfg, sc).views()
    ctl = Servo25D(s_goal, sc.K_hat, sc.d_star_hat, lam=cfg.servo.gain, noise_px=0.1)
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


@pytest.mark.parametrize("trial", [82, 75])
def test_scenes_that_diverged_under_noise_converge(trial):
    """broad_targets trials 82 and 75 at 0.3 px (62 / 73 mm targets, tilt 45 / 65 deg, a 169 deg rotation): the law
    that chose the normal per frame diverged at frames 1 / 3 (main 28f2c9c: the fit of the motion with a normal
    46 / 98 deg off gave a negative depth ratio, a NaN twist); both converge without noise. With the normal
    estimated over time they converge at 0.3 px (measured at 13.7 / 14.2 s), as without noise."""
    cfg = load_sweep_config(BROAD, {"methods": ["vs25d"], "faults.pixel_noise_px": 0.3})
    (row,) = run_trial(cfg, trial)
    assert row["outcome"] == "converged", row["message"]
