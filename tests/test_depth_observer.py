"""The online plane-depth observer of the tracking law (vsplan.control.depth_observer) and what it fixes.

Model and Jacobian checks (finite differences, the plane's motion), convergence from a wrong plane on exact
projections, named errors, and the seeded +20 % calibration-error scenes of broad_targets_20pct where the
plan's depths made the loop unstable: they fail with ``servo.tracking_depth = "plan"`` and converge with the
observer; the loop matrix ``L-hat^+ L`` at the goal regains eigenvalues with positive real parts.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vsplan.camera import interaction_matrix
from vsplan.control.base import pinv_full_rank
from vsplan.control.depth_observer import PlaneDepthObserver
from vsplan.control.trajectory_tracking import TrajectoryTrackingIBVS
from vsplan.errors import InvalidInputError
from vsplan.geometry import integrate_twist, rotvec_to_matrix
from vsplan.methods import ControllerInputs, make_controller
from vsplan.methods import plan as plan_method
from vsplan.servo.loop import ServoSettings, run_servo
from vsplan.sweep.backends import knowledge, make_backend
from vsplan.sweep.scenarios import draw_scenario
from vsplan.sweep.sweep_config import load_sweep_config
from vsplan.sweep.trial import run_method

CONFIG_20 = Path(__file__).resolve().parents[1] / "configs" / "sweeps" / "broad_targets_20pct.toml"
DT = 0.04


def _plane_points(n, d, half=0.1):
    """Four points of the plane n^T X = d (camera frame), a square of side 2 * half about the axis point."""
    n = np.asarray(n, dtype=float) / np.linalg.norm(n)
    a = np.cross(n, [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    c = np.array([0.0, 0.0, d / n[2]])
    return np.array([c + half * (sa * a + sb * b) for sa, sb in ((1, 1), (1, -1), (-1, -1), (-1, 1))])


def _observer(n=(0.0, 0.0, 1.0), d=0.5):
    X = _plane_points(n, d)
    return PlaneDepthObserver(X[:, :2] / X[:, 2:], X[:, 2], DT, 800.0), X


def test_initial_estimate_is_the_given_plane():
    """Started from the depths of four points of a plane, w = n / d and the depths are reproduced."""
    n = np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0])
    obs, X = _observer(n, 0.6)
    np.testing.assert_allclose(obs.w, n / 0.6, atol=1e-12)  # measured 1e-16
    np.testing.assert_allclose(obs.depths(X[:, :2] / X[:, 2:]), X[:, 2], rtol=1e-12)


def test_transition_jacobian_matches_finite_differences():
    obs, _ = _observer()
    w = np.array([0.3, -0.4, 2.1])
    T = np.array([0.05, -0.1, 0.2, 0.3, -0.2, 0.4])
    J = obs.transition_jacobian(w, T)
    h = 1e-6
    J_fd = np.column_stack([(obs.transition(w + h * e, T) - obs.transition(w - h * e, T)) / (2 * h) for e in np.eye(3)])
    np.testing.assert_allclose(
        J, J_fd, atol=1e-8
    )  # measured 1.3e-10 (quadratic model: central FD exact up to rounding)


def test_plane_model_follows_the_camera_motion():
    """dw/dt = -omega x w + w (w^T v): one Euler step agrees with the plane seen from the moved camera, O(dt^2)."""
    n, d = np.array([0.2, 0.1, 1.0]) / np.linalg.norm([0.2, 0.1, 1.0]), 0.5
    obs, _ = _observer(n, d)
    T = np.array([0.1, -0.05, 0.2, 0.2, -0.3, 0.5])
    M = integrate_twist(np.eye(4), T, DT)  # new camera pose in the old camera frame
    R, t = M[:3, :3], M[:3, 3]
    n_new = R.T @ n  # the plane n^T X = d in the new frame: (R^T n)^T X' = d - n^T t
    w_true = n_new / (d - n @ t)
    err = np.linalg.norm(obs.transition(n / d, T) - w_true) / np.linalg.norm(w_true)
    assert err < 2e-3  # measured 3.5e-4 (dt = 40 ms, |omega| = 0.62 rad/s)


def test_measurement_matrix_gives_the_translational_flow():
    """D w = L_v v / Z (Eq. 4) for the points of the plane w, and D is the derivative of that flow in w."""
    n, d = np.array([0.3, 0.0, 1.0]) / np.linalg.norm([0.3, 0.0, 1.0]), 0.7
    X = _plane_points(n, d)
    x = X[:, :2] / X[:, 2:]
    v = np.array([0.1, -0.2, 0.05])
    flow = interaction_matrix(x, X[:, 2]) @ np.concatenate((v, np.zeros(3)))
    D = PlaneDepthObserver.measurement_matrix(x, v)
    np.testing.assert_allclose(D @ (n / d), flow, atol=1e-12)  # measured 3e-17


def test_observer_converges_to_the_true_plane_from_a_wrong_one():
    """Exact projections of a 40 deg tilted plane, the observer started 20 % too far and 10 deg off in normal:
    after 2 s of a translating and rotating camera the depths are within 2 % of the truth."""
    n_true = rotvec_to_matrix([np.radians(40.0), 0.0, 0.0]) @ np.array([0.0, 0.0, 1.0])
    d_true = 0.5
    X0 = _plane_points(n_true, d_true)  # points in the initial camera frame (= world)
    n_wrong = rotvec_to_matrix([0.0, np.radians(10.0), 0.0]) @ n_true
    x0 = X0[:, :2] / X0[:, 2:]
    Z_wrong = 1.2 * d_true / (np.column_stack((x0, np.ones(4))) @ n_wrong)
    obs = PlaneDepthObserver(x0, Z_wrong, DT, 800.0)
    wMc = np.eye(4)
    x_prev = x0
    rel_before = np.max(np.abs(obs.depths(x0) / X0[:, 2] - 1.0))
    for k in range(50):
        T = np.array([0.05 * np.sin(0.3 * k), 0.04, 0.03 * np.cos(0.2 * k), 0.1, -0.2 * np.sin(0.1 * k), 0.15])
        wMc = integrate_twist(wMc, T, DT)
        Xc = (X0 - wMc[:3, 3]) @ wMc[:3, :3]
        x = Xc[:, :2] / Xc[:, 2:]
        obs.update(x_prev, x, T)
        x_prev = x
    rel_after = np.max(np.abs(obs.depths(x) / Xc[:, 2] - 1.0))
    assert rel_before > 0.2  # measured 0.25
    assert rel_after < 0.02, rel_after  # measured 6.1e-3


def test_update_with_a_missing_mark_is_the_matrix_form():
    """update() with a mark not measured (NaN) is _update_general (transition, transition_jacobian,
    measurement_matrix) bit for bit, leaving that mark out; with every mark measured it is the compiled
    counterpart (tests/test_control_kernels.py::test_observer_update_equals_the_matrix_form)."""
    rng = np.random.default_rng(7)
    obs, _ = _observer()
    for _ in range(200):
        n = int(rng.integers(3, 7))
        x_prev = rng.normal(scale=0.3, size=(n, 2))
        x = x_prev + rng.normal(scale=0.01, size=(n, 2))
        x[int(rng.integers(n))] = np.nan
        T = rng.normal(scale=0.3, size=6)
        w, A = rng.normal(size=3), rng.normal(size=(3, 3))
        P = A @ A.T * rng.uniform(0.01, 1.0)
        obs.w, obs.P = w.copy(), P.copy()
        obs.update(x_prev, x, T)
        fast = obs.w.copy(), obs.P.copy()
        obs.w, obs.P = w.copy(), P.copy()
        obs._update_general(x_prev, x, T)
        assert np.all(np.isfinite(fast[0])) and np.array_equal(fast[0], obs.w) and np.array_equal(fast[1], obs.P)


def test_observer_refuses_bad_input():
    with pytest.raises(InvalidInputError, match="Z0"):
        PlaneDepthObserver(np.zeros((4, 2)), np.array([1.0, 1.0, -1.0, 1.0]), DT, 800.0)
    with pytest.raises(InvalidInputError, match="dt"):
        PlaneDepthObserver(np.zeros((4, 2)), np.ones(4), 0.0, 800.0)
    with pytest.raises(InvalidInputError, match="x0"):
        PlaneDepthObserver(np.zeros((2, 2)), np.ones(2), DT, 800.0)


# ------------------------------------------------------------- the +20 % calibration-error broad scenes
#: Failures of planned_planar with the plan's depths in the first 200 scenes of broad_targets_20pct (measured,
#: servo.tracking_depth = "plan"): 8 diverges in the final phase, 15 is unstable from the first frame, 10
#: diverges during tracking, 31 times out (min real part of eig(L-hat^+ L) at the goal 0.26). Measured with
#: "plan": feature_lost after 355, 50, 171 px, timeout at 4.8 px; with the observer all converge (max
#: tracking error 6.1, 14.0, 7.1, 6.1 px). 31 is a timeout of the plain integral's final phase only: with the
#: integral carried along with the feed-forward (the default) it converges with either depths
#: (test_trial_31_times_out_only_with_the_plain_integral_and_the_plan_depths), so it is left out below.
FAILING = (8, 10, 15, 31)


def _loop_min_real_at_goal(sc, plan, Z_hat, s_goal):
    """min Re eig(L-hat^+ L) at the goal: L the true image Jacobian in K_hat coordinates."""
    kn = knowledge(sc)
    K, K_hat = sc.intrinsics.K, kn.K_hat
    xg = (np.linalg.inv(K) @ np.column_stack((s_goal, np.ones(len(s_goal)))).T).T
    xh = (np.linalg.inv(K_hat) @ np.column_stack((s_goal, np.ones(len(s_goal)))).T).T[:, :2]
    n = sc.gMo[:3, 2] * np.sign(sc.gMo[:3, 2] @ sc.gMo[:3, 3])
    Z = abs(float(sc.gMo[:3, 2] @ sc.gMo[:3, 3])) / (xg @ n)
    A = (np.linalg.inv(K_hat) @ K)[:2, :2]
    L = np.einsum("ij,njk->nik", A, interaction_matrix(xg[:, :2], Z).reshape(-1, 2, 6)).reshape(-1, 6)
    return float(np.linalg.eigvals(pinv_full_rank(interaction_matrix(xh, Z_hat)) @ L).real.min())


@pytest.mark.parametrize("trial", FAILING[:3])
def test_calibration_error_scenes_fail_with_plan_depths_and_converge_with_the_observer(trial):
    cfg = load_sweep_config(CONFIG_20, {"methods": ["planned_planar"]})
    sc = draw_scenario(cfg, trial)
    results = {}
    for depth in ("plan", "observer"):
        c = cfg.model_copy(update={"servo": cfg.servo.model_copy(update={"tracking_depth": depth})})
        backend = make_backend(c, sc)
        s_init, s_goal = backend.views()
        row, res = run_method("planned_planar", c, sc, backend, s_init, s_goal)
        results[depth] = (row["outcome"], res)
    assert results["plan"][0] in ("feature_lost", "timeout"), results["plan"][0]
    assert results["observer"][0] == "converged", results["observer"][0]


def test_trial_31_times_out_only_with_the_plain_integral_and_the_plan_depths():
    """Trial 31 with the plan's depths (min Re eig(L-hat^+ L) at the goal 0.26): the plain integral ends the
    reference 4.25 px from the goal and the final phase (gain 1.5/s on that slow loop) times out at 4.41 px; the
    integral carried along with the feed-forward ends it within the 0.5 px tolerance (measured 0.39 px) and the run
    converges as the reference ends. With the observer both converge (measured frames 168 / 140)."""
    cfg = load_sweep_config(CONFIG_20, {"methods": ["planned_planar"]})
    sc = draw_scenario(cfg, 31)
    out = {}
    for depth in ("plan", "observer"):
        for carry in (False, True):
            c = cfg.model_copy(update={"servo": cfg.servo.model_copy(
                update={"tracking_depth": depth, "integral_follows_feedforward": carry})})  # fmt: skip
            backend = make_backend(c, sc)
            s_init, s_goal = backend.views()
            row, _ = run_method("planned_planar", c, sc, backend, s_init, s_goal)
            out[depth, carry] = row["outcome"]
    assert out["plan", False] == "timeout"
    assert out["plan", True] == out["observer", False] == out["observer", True] == "converged"


def test_observer_restores_a_positive_loop_matrix_at_the_goal():
    """Trial 8: with the plan's desired depths (biased normal) min Re eig(L-hat^+ L) at the goal is negative
    (measured -0.151); with the observer's depths at the end of the converged run it is 0.822 (trial 31:
    0.259 -> 0.701)."""
    cfg = load_sweep_config(CONFIG_20, {"methods": ["planned_planar"]})
    sc = draw_scenario(cfg, 8)
    backend = make_backend(cfg, sc)
    s_init, s_goal = backend.views()
    kn = knowledge(sc)
    plan = plan_method("planned_planar", kn, s_init, s_goal, cfg.plan)
    Z_plan = plan.reference_depths(kn.d_star_hat)[-1]
    assert _loop_min_real_at_goal(sc, plan, Z_plan, s_goal) < 0.0  # measured -0.151
    ctl, _ = make_controller("planned_planar", ControllerInputs(kn, s_goal, plan, cfg.servo))
    res = run_servo(backend.plant(), ctl, ServoSettings.from_config(cfg.servo, s_goal, np.eye(4)))
    assert res.outcome.value == "converged"
    tracker = ctl
    while not isinstance(tracker, TrajectoryTrackingIBVS):
        tracker = tracker.ctl  # PlaneNormalCheck -> its current tracker
    x_goal = (np.linalg.inv(kn.K_hat) @ np.column_stack((s_goal, np.ones(len(s_goal)))).T).T[:, :2]
    Z_obs = tracker.observer.depths(x_goal)
    assert _loop_min_real_at_goal(sc, plan, Z_obs, s_goal) > 0.5  # measured 0.822


def test_process_noise_is_shaped_to_what_the_measurement_observes():
    """``process_noise``: along a direction the frame's measurement observes strongly ``Q`` is ``sigma^2``, along one
    it does not observe 0, and ``0 <= Q <= sigma^2 I`` (eigenvalues) in every case (measured: 0.9997 sigma^2 and 0
    on this rank-2 measurement)."""
    from vsplan.control.depth_observer import process_noise

    rng = np.random.default_rng(4)
    D = rng.normal(size=(8, 2)) @ np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # observes w_x, w_y only
    sigma, r = 0.05, 1e-6
    Q = process_noise(sigma, D, r)
    ev, V = np.linalg.eigh(Q)
    assert np.all(ev >= -1e-15) and np.all(ev <= sigma**2 * (1 + 1e-12))
    np.testing.assert_allclose(Q[2], 0.0, atol=1e-15)  # the unobserved w_z gets no process noise
    assert Q[0, 0] > 0.99 * sigma**2 and Q[1, 1] > 0.99 * sigma**2
    np.testing.assert_allclose(process_noise(0.0, D, r), 0.0)


def test_a_weakly_observed_direction_does_not_run_away():
    """broad_targets_20pct trial 178 (planned_planar, projection): with an isotropic process noise the estimate ran
    away in a weakly observed direction for four frames, 42.4 px of maximum tracking error; shaped to what each
    frame observes (``process_noise``) 6.7 px measured (the first 200 scenes: median 2.82 -> 2.78 px, 95th
    percentile 10.8 -> 7.9 px, every run converged). Asserted 20 px."""
    cfg = load_sweep_config(CONFIG_20, {"methods": ["planned_planar"]})
    sc = draw_scenario(cfg, 178)
    backend = make_backend(cfg, sc)
    s_init, s_goal = backend.views()
    row, _ = run_method("planned_planar", cfg, sc, backend, s_init, s_goal)
    assert row["outcome"] == "converged", row["message"]
    assert row["max_tracking_error_px"] < 20.0
