"""The planar method resolves the two-fold ambiguity of the homography decomposition online (issue 10).

The cause of the planar method's tracking failures on tilted targets (``configs/sweeps/broad_targets.toml``,
exact calibration): the decomposition of the initial-desired homography (Eq. 7) leaves two candidates in
front of both cameras, the prior (the goal optical axis) picks the wrong one on tilted targets, and the
planned images of that wrong plane are reachable by no camera. :class:`PlaneNormalCheck` tests the
candidates on the tracking's own images and replans with the consistent one.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vsplan.control import TrajectoryTrackingIBVS
from vsplan.control.plane_normal import (
    FLOW_RATIO,
    KAPPA_MIN,
    PlaneNormalCheck,
    normal_candidates,
    normal_residual,
)
from vsplan.errors import InvalidInputError
from vsplan.geometry import rotvec_to_matrix
from vsplan.homography import homography_from_motion
from vsplan.methods import ControllerInputs, make_controller
from vsplan.methods import plan as plan_method
from vsplan.servo.loop import ServoSettings, run_servo
from vsplan.sweep.backends import knowledge, make_backend
from vsplan.sweep.scenarios import draw_scenario
from vsplan.sweep.sweep_config import load_sweep_config

CONFIG = Path(__file__).resolve().parents[1] / "configs" / "sweeps" / "broad_targets.toml"
K = np.array([[800.0, 0.0, 320.0], [0.0, 800.0, 240.0], [0.0, 0.0, 1.0]])


def _unit(v):
    v = np.asarray(v, dtype=float)
    return v / np.linalg.norm(v)


# ------------------------------------------------------------------------------------- normal residual
def test_normal_residual_vanishes_for_the_true_normal_only():
    """kappa(H, n) = 0 for the plane of H = R^T - R^T t n^T (Eq. 7), > 0 for another normal; scale-free."""
    gRc = rotvec_to_matrix([0.3, -0.5, 0.9])
    n = _unit([0.4, -0.3, 1.0])
    H = homography_from_motion(gRc, np.array([0.4, -0.2, 0.3]), n)
    assert normal_residual(H, n) < 1e-12  # measured 2e-16
    assert normal_residual(-3.7 * H, n) < 1e-12  # the scale and the sign of H do not matter
    assert normal_residual(H, _unit([0.0, 0.0, 1.0])) > 0.05  # measured 0.23
    assert normal_residual(np.eye(3), n) < 1e-12  # a pure rotation fits every normal


def test_normal_candidates_contain_the_true_normal():
    """The visible decompositions of a tilted plane's homography: two, one of them the true normal."""
    n = _unit([0.6, 0.2, 1.0])  # a plane tilted 32 deg, 0.5 m from the goal camera
    a = _unit(np.cross(n, [1.0, 0.0, 0.0]))
    b = np.cross(n, a)
    gP = 0.5 * n / n[2] + 0.05 * np.array([a + b, a - b, -a - b, -a + b])  # 4 corners on the plane
    p_goal = (gP / gP[:, 2:]) @ K.T
    gRi, gti = rotvec_to_matrix([0.2, 0.4, -0.3]), np.array([0.1, -0.15, -0.05])
    iP = (gP - gti) @ gRi  # iP = gRi^T (gP - gti)
    p_init = (iP / iP[:, 2:]) @ K.T
    cands = normal_candidates(p_init[:, :2], p_goal[:, :2], K)
    assert cands.shape == (2, 3)
    assert np.max(np.abs(cands @ n)) == pytest.approx(1.0, abs=1e-9)  # measured 1 - 2e-15


def test_check_refuses_bad_input(broad_runs):
    cfg, runs = broad_runs
    plan = runs[0][3]
    with pytest.raises(InvalidInputError, match="kappa_min"):
        PlaneNormalCheck(plan, lambda p: None, lambda s, n: None, K, ratio=0.5)  # type: ignore[arg-type,return-value]


# ------------------------------------------------------------------------------ the broad tilted scenes
def _truth_index(plan, sc) -> tuple[bool, float]:
    """Whether the plan took the true normal, and the tilt (deg)."""
    n_true = sc.gMo[:3, 2]
    return abs(float(plan.n_star @ n_true)) > 1.0 - 1e-6, sc.tilt_deg


def _run(backend, ctl, s_goal, cfg):
    return run_servo(backend.plant(), ctl, ServoSettings.from_config(cfg.servo, s_goal, np.eye(4)))


@pytest.fixture(scope="module")
def broad_runs():
    """Trials 0-29 of broad_targets (exact calibration): the plan, and which normal it took."""
    cfg = load_sweep_config(CONFIG, {"methods": ["planned_planar"], "trials": 30})
    out = []
    for trial in range(30):
        sc = draw_scenario(cfg, trial)
        backend = make_backend(cfg, sc)
        s_init, s_goal = backend.views()
        plan = plan_method("planned_planar", knowledge(sc), s_init, s_goal, cfg.plan)
        assert plan.converged, plan.message
        right, tilt = _truth_index(plan, sc)
        out.append((trial, sc, backend, plan, s_goal, right, tilt))
    return cfg, out


def test_wrong_normal_plans_fail_without_the_check_and_converge_with_it(broad_runs):
    """On the scenes where the prior picked the wrong normal, the plain tracker loses the target (the cause);
    the registry's planned_planar switches within the first frames and converges tracking to < 1 px."""
    cfg, runs = broad_runs
    wrong = [r for r in runs if not r[5]]
    # Measured: 6 of the first 30 scenes (trials 2, 19, 20, 21, 26, 28; tilts 22-77 deg).
    assert len(wrong) >= 5
    for trial, sc, backend, plan, s_goal, _, tilt in wrong:
        plain = TrajectoryTrackingIBVS.from_plan(
            plan, sc.K_hat, cfg.servo.dt, d_star_hat=sc.d_star_hat, lam=cfg.servo.tracking_gain,
            lam_final=cfg.servo.final_gain, feedforward=cfg.servo.feedforward, integral_gain=cfg.servo.integral,
            **cfg.servo.reference_timing(640),
        )  # fmt: skip
        before = _run(backend, plain, s_goal, cfg)
        # Measured: max tracking error 94-288 px, 5 of 6 feature_lost (trial 28 converges after 116 px).
        assert before.metrics.max_tracking_error_px > 50.0, (trial, tilt)
        ctl, _ = make_controller("planned_planar", ControllerInputs(knowledge(sc), s_goal, plan, cfg.servo))
        assert isinstance(ctl, PlaneNormalCheck)
        after = _run(backend, ctl, s_goal, cfg)
        assert after.outcome.value == "converged", (trial, after.message)
        assert ctl.switches == 1
        assert len(after.events) == 1 and after.events[0]["frame"] <= 10  # measured frames 3-6
        assert after.metrics.max_tracking_error_px < 1.0, trial  # measured 0.1-0.3 px


def test_right_normal_plans_are_confirmed_and_left_alone(broad_runs):
    """Where the prior picked the right normal, the check confirms it early and never replans: the run is
    the plain tracker's, twist for twist."""
    cfg, runs = broad_runs
    right = [r for r in runs if r[5]][:4]
    for trial, sc, backend, plan, s_goal, _, _ in right:
        ctl, _ = make_controller("planned_planar", ControllerInputs(knowledge(sc), s_goal, plan, cfg.servo))
        res = _run(backend, ctl, s_goal, cfg)
        assert res.outcome.value == "converged", (trial, res.message)
        assert ctl.decision == "confirmed" and not res.events
        plain = _run(backend, ctl.first, s_goal, cfg)
        np.testing.assert_array_equal(res.record["twist"], plain.record["twist"])


def test_check_waits_for_a_discriminating_view(broad_runs):
    """At the initial image both candidates fit (kappa ~ 0): no decision from the views the planner had."""
    _, runs = broad_runs
    trial, sc, backend, plan, s_goal, *_ = runs[2]
    s_init = plan.features[0]
    assert len(normal_candidates(s_init, s_goal, sc.K_hat)) == 2
    check = PlaneNormalCheck(plan, lambda p: TrajectoryTrackingIBVS.from_plan(p, sc.K_hat, 0.04, d_star_hat=sc.d_star_hat),
                             lambda s, n: plan, sc.K_hat)  # fmt: skip
    assert len(check.candidates) == 1
    kp, ko = check.kappas(s_init)
    assert max(kp, *ko) < 0.1 * KAPPA_MIN  # measured 1e-12


@pytest.mark.parametrize("tracking_depth, frames", [("plan", 1), ("observer", 1), ("plan", 25), ("observer", 25)])
def test_pixel_noise_does_not_switch_right_plans(tracking_depth, frames):
    """With 0.1 px of Gaussian pixel noise the check never rejects a right normal and rejects every wrong one
    within 10 frames, and every one of those runs converges.

    The controller is given the taught image's measured noise, as the sweep gives it, so the planes' Bayes factor
    (:class:`~vsplan.control.plane_normal.PlaneEvidence`) decides. Measured on trials 0-29 with both views the
    mean of 25 frames (5 wrong, 25 right): the wrong plans (trials 2, 20, 21, 26, 28) switched at frames 3-4 and
    converged at 0.38-1.34 px max tracking error (plan depths in ``L-hat``); every right plan was confirmed,
    none switched.
    """
    cfg = load_sweep_config(CONFIG, {"methods": ["planned_planar"], "trials": 30, "faults.pixel_noise_px": 0.1,
                                     "servo.tracking_depth": tracking_depth,
                                     "servo.teach_frames": frames, "servo.initial_frames": frames})  # fmt: skip
    wrong, right_switched = [], 0
    for trial in range(30):
        sc = draw_scenario(cfg, trial)
        backend = make_backend(cfg, sc)
        s_init, s_goal = backend.views()
        plan = plan_method("planned_planar", knowledge(sc), s_init, s_goal, cfg.plan)
        inputs = ControllerInputs(knowledge(sc), s_goal, plan, cfg.servo, noise_px=backend._taught_noise())
        ctl, _ = make_controller("planned_planar", inputs)  # the noise the sweep gives it
        n_true = sc.gMo[:3, 2]
        right = abs(float(plan.n_star @ n_true)) >= np.max(np.abs(ctl.candidates @ n_true))
        res = _run(backend, ctl, s_goal, cfg)
        if right:
            right_switched += ctl.switches > 0
        else:
            wrong.append((trial, ctl.switches, res.outcome.value, [e["frame"] for e in res.events],
                          res.metrics.max_tracking_error_px))  # fmt: skip
    assert right_switched == 0
    assert len(wrong) >= 4
    for trial, switches, outcome, frames, track in wrong:
        assert switches == 1 and frames[0] <= 10, (trial, frames)
        assert outcome == "converged", (trial, outcome)
        assert track < 5.0, (trial, track)  # measured <= 2.9 px


def test_views_measured_at_rest_give_the_plan_a_candidate_near_the_true_normal():
    """The check can only pick among the decomposition's candidates (Eq. 7): with 0.1 px of noise and both views
    the mean of 25 frames at rest, one candidate lies within 5 deg of the true normal on every one of trials
    0-29 (measured max 2.6 deg, median 0.2 deg). With the initial image one noisy frame (and the desired one
    taught) it was 45.6 deg on trial 20 (both candidates 46 and 87 deg off) and > 5 deg on trials 2 and 26:
    the image motion then rejected a plane the test calls right, the shape test a right one on trial 2."""
    from vsplan.control.plane_normal import candidate_planes

    cfg = load_sweep_config(CONFIG, {"methods": ["planned_planar"], "trials": 30, "faults.pixel_noise_px": 0.1})
    assert cfg.servo.teach_frames == cfg.servo.initial_frames == 25  # the defaults
    nearest = []
    for trial in range(30):
        sc = draw_scenario(cfg, trial)
        s_init, s_goal = make_backend(cfg, sc).views()
        normals = candidate_planes(s_init, s_goal, sc.K_hat)[0]
        nearest.append(np.degrees(np.arccos(np.clip(np.max(np.abs(normals @ sc.gMo[:3, 2])), -1.0, 1.0))))
    assert max(nearest) < 5.0, np.round(nearest, 1)


def test_the_carry_gate_keeps_the_noisy_wrong_normal_scene(monkeypatch):
    """Trial 2 (wrong normal) with 0.1 px of pixel noise: with the integral carried along with the feed-forward but
    ungated (``CARRY_MIN_FRACTION = 0``: the factor of two small feed-forwards near rest, 2-3 per frame, grows the
    wrong plane's error the integral learned) the marks leave the image before the check switches (measured
    260 px of tracking error, no switch); with the gate (0.25) the check switches and the run converges
    (measured 1.3 px)."""
    import vsplan.control.trajectory_tracking as tracking

    # single-frame views (servo.teach_frames = initial_frames = 1): the noise draws that make trial 2 a wrong-normal
    # scene
    cfg = load_sweep_config(CONFIG, {"methods": ["planned_planar"], "trials": 30, "faults.pixel_noise_px": 0.1,
                                     "servo.tracking_depth": "plan", "servo.teach_frames": 1,
                                     "servo.initial_frames": 1})  # fmt: skip
    assert cfg.servo.integral_follows_feedforward is None and cfg.servo.plan_dt_s is None  # time law: carried
    out = {}
    for beta in (0.0, tracking.CARRY_MIN_FRACTION):
        monkeypatch.setattr(tracking, "CARRY_MIN_FRACTION", beta)
        sc = draw_scenario(cfg, 2)
        backend = make_backend(cfg, sc)
        s_init, s_goal = backend.views()
        plan = plan_method("planned_planar", knowledge(sc), s_init, s_goal, cfg.plan)
        ctl, _ = make_controller("planned_planar", ControllerInputs(knowledge(sc), s_goal, plan, cfg.servo))
        assert ctl.ctl.integral_follows_feedforward
        assert abs(float(plan.n_star @ sc.gMo[:3, 2])) < np.max(np.abs(ctl.candidates @ sc.gMo[:3, 2]))  # wrong
        res = _run(backend, ctl, s_goal, cfg)
        out[beta] = (res.outcome.value, ctl.switches, res.metrics.max_tracking_error_px)
    assert out[0.0][0] == "feature_lost" and out[0.0][1] == 0, out
    assert out[0.25][0] == "converged" and out[0.25][1] == 1 and out[0.25][2] < 5.0, out


# ----------------------------------------------------------------- rendered images: the image motion decides
RENDERED = CONFIG.parent / "broad_targets_rendered.toml"


def _rendered_run(config: Path, trial: int):
    from vsplan.sweep.trial import run_method

    # point-sampled images (~0.1 px of rasterization error on the centroids): the noisier sensor these scenes
    # were measured with (with the default box-filtered marks, 0.03 px, the prior takes the right normal on trial 7)
    cfg = load_sweep_config(config, {"methods": ["planned_planar"], "rendered.supersample": 1})
    sc = draw_scenario(cfg, trial)
    backend = make_backend(cfg, sc)
    try:
        s_init, s_goal = backend.views()
        row, res = run_method("planned_planar", cfg, sc, backend, s_init, s_goal)
    finally:
        backend.close()
    return row, res


@pytest.mark.parametrize(
    ("config", "frame_max"), [(RENDERED, 10), (CONFIG.parent / "broad_targets_rendered_xarm6.toml", 12)]
)
def test_image_motion_rejects_a_wrong_plane_the_image_shape_cannot(config, frame_max):
    """broad_targets_rendered trial 7 (121 mm target tilted 53 deg, 320x240 blobs, ~0.1 px of rasterization
    error): the prior took the wrong normal, and with its depth ratios in ``L-hat`` the loop matrix has an
    eigenvalue of real part -0.3 to -0.9 from the first frame. The image-shape sums stay alike (0.61 vs 0.66 at
    frame 8: 4-point homographies of blob centroids), so the shape test switched only at frame 57 on the gantry
    (tracking error 5.6 px meanwhile) and never on the xArm6 and the Panda, which lost every mark at frames 11-12
    (past the arms' 15 px tracker gate). The image-motion residual rejects the plane at frame 8 (gantry) / 10
    (xArm6): measured ratios 4.6 and 6.4 against :data:`FLOW_RATIO` = 3, then convergence at 0.67 / 1.11 px max
    tracking error."""
    row, res = _rendered_run(config, 7)
    assert row["outcome"] == "converged", row["message"]
    assert len(res.events) >= 1
    first = res.events[0]
    assert first["cause"].startswith("plane normal rejected: image-motion residual"), first["cause"]
    assert first["frame"] <= frame_max  # measured 8 / 10
    assert first["flow_plan"] > FLOW_RATIO * first["flow_other"]
    assert res.metrics.max_tracking_error_px < 2.0  # measured 0.67 / 1.11 px


def test_frames_no_plane_explains_are_no_evidence():
    """broad_targets_rendered trial 20: the wrong plan's loop is unstable and its twists saturate the gantry from
    frame 6, so neither plane explains the image motion (residuals 0.008-1.4 against a floor of 0.004): those
    frames count for neither plane. Counted, they favoured the wrong plane 5.5 : 1 by frame 9 and stopped the
    check (the run then lost a mark at frame 55); not counted, the shape test rejects the plane (at frame 21 with
    the integral carried along with the feed-forward, the default; 12 with the plain integral) and the run
    converges."""
    row, res = _rendered_run(RENDERED, 20)
    assert row["outcome"] == "converged", row["message"]
    assert len(res.events) == 1
    assert res.events[0]["cause"].startswith("plane normal rejected: summed kappa")
    assert res.events[0]["frame"] <= 25  # measured 21 (plain integral: 12)
    assert res.events[0]["flow_plan"] < FLOW_RATIO * res.events[0]["flow_other"]


def test_a_pure_rotation_has_no_candidate_plane():
    """A rotation about the optical axis (``configs/sweeps/optical_axis_180.toml``): the homography is a rotation,
    no normal is observable, and the check has nothing to decide (0 candidates; trials 163, 291 and 470 of that
    sweep raised a ValueError building the empty depth array)."""
    from vsplan.control.plane_normal import candidate_planes

    s_goal = np.array([[220.0, 140.0], [420.0, 140.0], [420.0, 340.0], [220.0, 340.0]])
    c, s_ = np.cos(np.pi), np.sin(np.pi)
    s_init = (s_goal - [320.0, 240.0]) @ np.array([[c, -s_], [s_, c]]).T + [320.0, 240.0]
    normals, depths = candidate_planes(s_init, s_goal, K)
    assert normals.shape[1] == 3 and depths.shape == (len(normals), 4)
    cfg = load_sweep_config(CONFIG.parent / "optical_axis_180.toml", {"methods": ["planned_planar"]})
    from vsplan.sweep.trial import run_trial

    for trial in (163, 291):
        row = run_trial(cfg, trial)[0]
        assert row["outcome"] == "converged", (trial, row["message"])


# ------------------------------------------------------------------------- the planes' evidence under noise
def test_plane_evidence_favours_the_true_plane_along_the_motion(broad_runs):
    """:class:`PlaneEvidence` on a wrong-normal plan (trial 2, exact views): images of the true marks with
    0.1 px of Gaussian noise along 10 frames of a constant twist. Before any motion both planes predict the
    image alike (log Bayes factor ~0); after the motion the true plane's factor against the plan's passes
    :data:`LLR_MIN` (measured 3e-8 at frame 0, 2272 at frame 10), and it is the plan's own plane that loses."""
    from vsplan.control.plane_normal import LLR_MIN, PlaneEvidence
    from vsplan.geometry import integrate_twist, inv_pose

    _, runs = broad_runs
    trial, sc, backend, plan, s_goal, right, _ = runs[2]
    assert not right
    ev = PlaneEvidence(plan, sc.K_hat, 0.1, (25, 25))
    true_h = int(np.argmax(np.abs(ev.normals @ sc.gMo[:3, 2])))
    assert true_h == 1  # the plan's own plane (index 0) is the wrong one
    gP = sc.model_points @ sc.gMo[:3, :3].T + sc.gMo[:3, 3]
    iM = inv_pose(sc.gMi)
    iP = gP @ iM[:3, :3].T + iM[:3, 3]  # the marks in the initial camera
    rng = np.random.default_rng(0)
    T, dt, rMc = np.array([0.05, -0.03, 0.02, 0.1, -0.05, 0.08]), 0.04, np.eye(4)
    for k in range(11):
        if k:
            ev.move(T, dt)
            rMc = integrate_twist(rMc, T, dt)
        cM = inv_pose(rMc)
        cP = iP @ cM[:3, :3].T + cM[:3, 3]
        s = (cP[:, :2] / cP[:, 2:]) @ sc.K_hat[:2, :2].T + sc.K_hat[:2, 2] + rng.normal(0.0, 0.1, (len(cP), 2))
        ev.add(s)
        if k == 0:
            assert abs(ev.log_ratios(0)[true_h]) < 1.0
    assert ev.log_ratios(0)[true_h] > LLR_MIN
    assert ev.log_ratios(true_h)[0] < -LLR_MIN


def test_plane_evidence_jacobian_matches_finite_differences(broad_runs):
    """The linearization :class:`PlaneEvidence` accumulates, ``A = J^T J`` with ``J`` the predicted image's
    derivative w.r.t. the two views (analytic projection times the lifted marks' derivative), equals the one of
    ``J`` by central differences of the whole prediction (normals held, 1e-4 px steps) at a moved camera:
    measured relative error 8e-7 and 1.1e-6 for the two planes (the class's own 1e-3 px differences of the lifting), bounded at 1e-4."""
    from vsplan.control.plane_normal import PlaneEvidence, _lifted_marks
    from vsplan.geometry import inv_pose

    _, runs = broad_runs
    _, sc, _, plan, _, _, _ = runs[2]
    ev = PlaneEvidence(plan, sc.K_hat, 0.1, (25, 25))
    ev.move(np.array([0.05, -0.03, 0.02, 0.1, -0.05, 0.08]), 0.2)
    ev.add(ev.predicted(0))
    s0, sg = np.asarray(plan.features[0], dtype=float), np.asarray(plan.features[-1], dtype=float)
    theta, n = np.concatenate((s0.ravel(), sg.ravel())), s0.size
    cMr = inv_pose(ev._rMc)

    def prediction(t: np.ndarray) -> np.ndarray:  # (M, 2N)
        X = _lifted_marks(t[:n].reshape(s0.shape), t[n:].reshape(sg.shape), sc.K_hat, float(plan.d_star), ev.normals)[0]
        P = X @ cMr[:3, :3].T + cMr[:3, 3]
        return ((P[..., :2] / P[..., 2:]) @ sc.K_hat[:2, :2].T + sc.K_hat[:2, 2]).reshape(len(X), -1)

    step = 1e-4
    J = np.stack([(prediction(theta + step * e) - prediction(theta - step * e)) / (2 * step)
                  for e in np.eye(theta.size)], axis=-1)  # fmt: skip
    for h in range(len(ev.normals)):
        A_fd = J[h].T @ J[h]
        assert np.abs(ev._A[h] - A_fd).max() <= 1e-4 * np.abs(A_fd).max()
