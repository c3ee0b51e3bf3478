"""Trajectory-tracking IBVS (sec. 4, Eq. 14-16): the law, the feed-forward, the time parameterisation."""

import numpy as np
import pytest

from vsplan.camera import Intrinsics, InvalidInputError, interaction_matrix, pixel_to_normalized
from vsplan.control import TrajectoryTrackingIBVS
from vsplan.geometry import inv_pose, make_pose, pose_from_thetau
from vsplan.planning import PlanResult, PlanStatus
from vsplan.scenarios import make_case, square_target
from vsplan.servo.loop import Outcome, ServoSettings, run_servo
from vsplan.servo.projection import ProjectionPlant, straight_line_reference

INTR = Intrinsics(800.0, 800.0, 320.0, 240.0, 640, 480)
K = INTR.K
GMO = make_pose(np.eye(3), [0.0, 0.0, 0.4])
DT = 0.04
# A medium displacement (64 deg, 15 cm) that a straight line in Upsilon keeps in view.
GMI = GMO @ pose_from_thetau([0, 0, 0], np.deg2rad([15.0, 10.0, 60.0])) @ inv_pose(GMO)
GMI = GMI @ make_pose(np.eye(3), [0.05, 0.03, -0.15])
CASE = make_case(INTR, square_target(0.15), GMO, GMI)


def reference(steps=101, profile="smooth"):
    return straight_line_reference(CASE.model_points, GMO, K, GMI, np.eye(4), steps, profile=profile)[:2]


def track(ctl, max_time_s=30.0):
    plant = ProjectionPlant.from_case(CASE, dt=DT)
    return run_servo(plant, ctl, ServoSettings(CASE.s_goal, np.eye(4), max_time_s=max_time_s))


def tracking_phase_error(r, ctl):
    k_end = min(ctl.K_end, r.frame)
    return float(np.nanmax(r.record["tracking_error_px"][: k_end + 1]))  # NaN on the final frame: no twist


def test_tracks_a_smooth_reference_and_converges():
    s, Z = reference()
    ctl = TrajectoryTrackingIBVS(s, Z, K, DT, lam=1.0, lam_final=0.5)
    r = track(ctl)
    assert r.outcome is Outcome.CONVERGED, r.message
    assert r.frame >= ctl.K_end == 100
    err = tracking_phase_error(r, ctl)
    print(f"\nsmooth reference, paper's feed-forward: max tracking error {err:.2f} px, converged at {r.frame}")
    assert err < 4.0
    phases = [i.get("phase") for i in r.info[:-1]]
    assert phases[: ctl.K_end + 1] == ["track"] * (ctl.K_end + 1)
    assert set(phases[ctl.K_end + 1 :]) <= {"final"}
    assert all(i["lambda"] == 0.5 for i in r.info[ctl.K_end + 1 : -1])
    np.testing.assert_allclose(r.record["s_star"][: ctl.K_end + 1], s)


def test_feedforward_reduces_the_tracking_error():
    s, Z = reference()
    errs = {}
    for ff in ("none", "backward", "forward"):
        ctl = TrajectoryTrackingIBVS(s, Z, K, DT, lam=1.0, feedforward=ff)
        r = track(ctl)
        assert r.converged, (ff, r.message)
        errs[ff] = tracking_phase_error(r, ctl)
    print(f"\nmax tracking error (px): {errs}")
    assert errs["none"] > 10 * errs["backward"]
    assert errs["none"] > 50 * errs["forward"]
    assert errs["forward"] < 1.5


def test_twist_is_the_discretized_eq_16():
    s, Z = reference(steps=21, profile="linear")
    lam, lam_f = 0.9, 0.3
    ctl = TrajectoryTrackingIBVS(s, Z, K, DT, lam=lam, lam_final=lam_f)
    rng = np.random.default_rng(5)
    meas = CASE.s_init + rng.normal(0, 3.0, (4, 2))
    x = pixel_to_normalized(meas, K).reshape(-1)
    for k in (0, 1, 7, 20, 35):
        T, info = ctl.twist(meas, k)
        kk = min(k, 20)
        xs = pixel_to_normalized(s[kk], K).reshape(-1)
        P = np.linalg.pinv(interaction_matrix(pixel_to_normalized(s[kk], K), Z[kk]))
        if k <= 20:
            xp = pixel_to_normalized(s[max(k - 1, 0)], K).reshape(-1)
            expect = -lam * P @ (x - xs) + P @ (xs - xp) / DT
        else:
            expect = -lam_f * P @ (x - xs)
        np.testing.assert_allclose(T, expect, rtol=1e-8, atol=1e-10)
        assert info["phase"] == ("track" if k <= 20 else "final")
        np.testing.assert_allclose(info["s_star"], s[kk])


def test_arc_length_parameterisation_bounds_the_reference_speed():
    s, Z = reference(steps=40, profile="linear")
    v = 60.0
    ctl = TrajectoryTrackingIBVS(s, Z, K, DT, max_speed_px_s=v)
    speed = np.linalg.norm(np.diff(ctl.s_ref, axis=0), axis=2).max(axis=1) / DT
    assert speed.max() <= v * (1 + 1e-9)
    # constant speed, except the last partial frame; frames that straddle a plan sample cut the corner
    assert speed[:-1].min() > 0.99 * v
    assert np.mean(np.abs(speed[:-1] - v) < 1e-6 * v) > 0.5
    np.testing.assert_allclose(ctl.s_ref[0], s[0])
    np.testing.assert_allclose(ctl.s_ref[-1], s[-1])
    arc = np.linalg.norm(np.diff(s, axis=0), axis=2).max(axis=1).sum()
    assert ctl.K_end == int(np.ceil(arc / (v * DT)))
    r = track(ctl)
    assert r.converged, r.message


def test_plan_dt_slows_the_reference_down():
    s, Z = reference(steps=11, profile="linear")
    ctl = TrajectoryTrackingIBVS(s, Z, K, DT, plan_dt=2 * DT)
    assert ctl.K_end == 20
    np.testing.assert_allclose(ctl.s_ref[::2], s)
    np.testing.assert_allclose(ctl.s_ref[1::2], 0.5 * (s[:-1] + s[1:]))
    np.testing.assert_allclose(ctl.Z_ref[1::2], 0.5 * (Z[:-1] + Z[1:]))
    with pytest.raises(InvalidInputError):
        TrajectoryTrackingIBVS(s, Z, K, DT, plan_dt=DT, max_speed_px_s=10.0)


def _plan_like(status):
    s, Z = reference(steps=11)
    n = s.shape[0]
    return PlanResult(
        method="known_target",
        status=status,
        upsilon=np.zeros((n, 6)),
        features=s,
        force_attractive=np.zeros((n, 6)),
        force_repulsive=np.zeros((n, 6)),
        margin_px=np.full(n, 50.0),
        step_length=np.zeros(n),
        K=K,
        image_size=(640, 480),
        gMk=np.repeat(np.eye(4)[None], n, axis=0),
        depths=Z,
    )


def test_from_plan_refuses_an_unconverged_plan():
    TrajectoryTrackingIBVS.from_plan(_plan_like(PlanStatus.CONVERGED), K, DT)
    with pytest.raises(InvalidInputError, match="did not converge"):
        TrajectoryTrackingIBVS.from_plan(_plan_like(PlanStatus.LOCAL_MINIMUM), K, DT)
    TrajectoryTrackingIBVS.from_plan(_plan_like(PlanStatus.LOCAL_MINIMUM), K, DT, allow_unconverged=True)


def test_input_validation():
    s, Z = reference(steps=5)
    with pytest.raises(InvalidInputError):
        TrajectoryTrackingIBVS(s, Z[:, :3], K, DT)
    with pytest.raises(InvalidInputError):
        TrajectoryTrackingIBVS(s, -Z, K, DT)
    with pytest.raises(InvalidInputError):
        TrajectoryTrackingIBVS(s[:, :2], Z[:, :2], K, DT)
    with pytest.raises(InvalidInputError):
        TrajectoryTrackingIBVS(s, Z, K, DT, feedforward="sideways")
    with pytest.raises(InvalidInputError):
        TrajectoryTrackingIBVS(s, Z, K, 0.0)
