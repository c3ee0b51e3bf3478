"""Trajectory-tracking IBVS (sec. 4, Eq. 14-16): the law, the feed-forward, the time parameterisation."""

import re

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from vsplan.camera import Intrinsics, interaction_matrix, pixel_to_normalized
from vsplan.cases import make_case, paper_case, square_target
from vsplan.control import TrajectoryTrackingIBVS
from vsplan.control.timing import PathLimits, fastest_point_arc, smooth_path, smoothing_scale, time_path
from vsplan.errors import InvalidInputError
from vsplan.geometry import inv_pose, make_pose, pose_from_thetau
from vsplan.planning import PlanResult, PlanStatus, plan_planar_target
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
    ctl = TrajectoryTrackingIBVS(s, Z, K, DT, lam=1.0, lam_final=0.5, integral_gain=0.0)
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
        ctl = TrajectoryTrackingIBVS(s, Z, K, DT, lam=1.0, lam_final=0.5, feedforward=ff, integral_gain=0.0)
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
    ctl = TrajectoryTrackingIBVS(s, Z, K, DT, lam=lam, lam_final=lam_f, integral_gain=0.0)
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


def test_time_law_respects_the_pixel_speed_and_acceleration_limits():
    s, Z = reference(steps=40, profile="linear")
    v, a = 60.0, 120.0
    ctl = TrajectoryTrackingIBVS(s, Z, K, DT, limits=PathLimits(v, a), lam=1.0, lam_final=0.5, integral_gain=0.0)
    speed = np.linalg.norm(np.diff(ctl.s_ref, axis=0), axis=2).max(axis=1) / DT
    # every point's frame-averaged speed is bounded by v; the path parameter (the fastest point's arc length)
    # accelerates by at most a (1 % slack: the profile is integrated on a 0.25 px grid)
    assert speed.max() <= v * (1 + 1e-9)
    t = np.arange(ctl.K_end + 1) * DT
    sig = ctl.timed.sigma_at(t)
    assert np.abs(np.diff(sig, 2)).max() / DT**2 <= 1.01 * a
    assert speed[0] < 0.05 * v and speed[-1] < 0.1 * v  # from rest to rest
    np.testing.assert_allclose(ctl.s_ref[0], s[0])
    np.testing.assert_allclose(ctl.s_ref[-1], s[-1])
    # a straight line needs no smoothing, and the fastest rest-to-rest profile is a trapezoid: L / v + v / a
    assert ctl.timed.path.sigma_steps == 0.0
    arc = ctl.timed.sigma[-1]
    assert ctl.timed.duration_s == pytest.approx(arc / v + v / a, rel=2e-3)
    assert ctl.K_end == int(np.ceil(ctl.timed.duration_s / DT - 1e-9))
    r = track(ctl)
    assert r.converged, r.message


def test_time_law_respects_the_camera_speed_limits():
    s, Z, wMc = straight_line_reference(CASE.model_points, GMO, K, GMI, np.eye(4), 60, profile="linear")
    lim = PathLimits(1e4, None, max_speed_m_s=0.05, max_speed_rad_s=0.2)
    timed = time_path(smooth_path(s, Z, wMc), lim)
    t = timed.time_s
    dtr = np.linalg.norm(np.diff(wMc[:, :3, 3], axis=0), axis=1)
    R = Rotation.from_matrix(wMc[:, :3, :3])
    dth = (R[:-1].inv() * R[1:]).magnitude()
    # a straight line in Upsilon at a linear profile: both rates are constant, the tighter one binds
    # (1e-3 slack: the sample times are interpolated from the 0.25 px grid; measured 2.4e-4 over)
    assert (dtr / np.diff(t)).max() <= 0.05 * (1 + 1e-3)
    assert (dth / np.diff(t)).max() <= 0.2 * (1 + 1e-3)
    binding = max(dtr.sum() / 0.05, dth.sum() / 0.2)
    # (3e-3: the profile is integrated on the 0.25 px grid, where the bound steps between plan segments;
    # measured 1.3e-3)
    assert timed.duration_s == pytest.approx(binding, rel=3e-3)


def test_smoothing_removes_the_barrier_zigzag_of_the_paper_plan():
    """DESIGN.md: the paper barrier's path zig-zags (step-by-step arc ~2-3.6x the arc sampled every 50 steps)."""
    case = paper_case()
    # Eq. (3) as printed (the default smooth barrier has no zig-zag: its raw and smoothed arcs agree)
    plan = plan_planar_target(
        case.s_init, case.s_goal, case.intrinsics.K, case.intrinsics.image_size, case.d_star, barrier="paper"
    )
    sm = smooth_path(plan.features, plan.reference_depths(case.d_star), plan.gMk)
    raw = fastest_point_arc(plan.features)[-1]
    idx = np.unique(np.r_[np.arange(0, plan.steps, 50), plan.steps - 1])
    coarse = fastest_point_arc(plan.features[idx])[-1]
    smooth = fastest_point_arc(sm.features)[-1]
    print(
        f"\nsigma {sm.sigma_steps} steps: arc {raw:.0f} px raw, {smooth:.0f} px smoothed, {coarse:.0f} px every 50 steps;"
        f" max deviation {sm.max_deviation_px:.2f} px"
    )
    # measured: 1606 px raw, 803 px smoothed, 753 px every 50 steps (which also cuts the path's bends);
    # deviation 1.31 px, the zig-zag's own amplitude
    assert raw > 1.8 * smooth
    assert smooth < 1.1 * coarse
    assert sm.max_deviation_px < 2.5
    np.testing.assert_array_equal(sm.features[[0, -1]], plan.features[[0, -1]])
    assert smoothing_scale(sm.features) <= 1.0  # nothing left to smooth


def test_plan_dt_slows_the_reference_down():
    s, Z = reference(steps=11, profile="linear")
    ctl = TrajectoryTrackingIBVS(s, Z, K, DT, plan_dt=2 * DT, lam=1.0, lam_final=0.5, integral_gain=0.0)
    assert ctl.K_end == 20
    np.testing.assert_allclose(ctl.s_ref[::2], s)
    np.testing.assert_allclose(ctl.s_ref[1::2], 0.5 * (s[:-1] + s[1:]))
    np.testing.assert_allclose(ctl.Z_ref[1::2], 0.5 * (Z[:-1] + Z[1:]))
    with pytest.raises(InvalidInputError):
        TrajectoryTrackingIBVS(s, Z, K, DT, plan_dt=DT, max_speed_px_s=10.0)
    with pytest.raises(InvalidInputError):
        TrajectoryTrackingIBVS(s, Z, K, DT, limits=PathLimits(10.0), max_speed_px_s=10.0)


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


def test_integral_action_removes_the_lag_of_a_wrong_feed_forward():
    """Eq. (15) with integral action: with K_hat and d*-hat 20 % wrong the proportional law lags by
    ~Delta v / lambda; the integral absorbs the feed-forward error (reference smooth, so no H1 floor here)."""
    s, Z = reference(steps=101)
    K_hat = Intrinsics(960.0, 960.0, 384.0, 288.0, 640, 480).K
    lim = PathLimits(80.0, 160.0)
    errs = {}
    for li in (0.0, 72.0):
        ctl = TrajectoryTrackingIBVS(s, 1.2 * Z, K_hat, DT, lam=12.0, lam_final=1.5, feedforward="forward",
                                     limits=lim, integral_gain=li)  # fmt: skip
        r = track(ctl)
        assert r.converged, r.message
        errs[li] = tracking_phase_error(r, ctl)
    print(f"\nmax tracking error with 20 % errors: {errs[0.0]:.2f} px proportional, {errs[72.0]:.2f} px with integral")
    # measured: 3.38 px proportional, 0.98 px with integral
    assert errs[72.0] < 0.4 * errs[0.0]


def test_integral_is_reset_and_dropped_after_the_reference():
    s, Z = reference(steps=21, profile="linear")
    ctl = TrajectoryTrackingIBVS(
        s, Z, K, DT, lam=2.0, lam_final=0.5, integral_gain=1.0, limits=PathLimits(100.0, 200.0)
    )
    meas = ctl.s_ref[0] + 2.0
    T0, i0 = ctl.twist(meas, 0)
    T1, i1 = ctl.twist(meas, 0)  # same input: the integral has grown by dt * e
    np.testing.assert_allclose(i1["integral"], -1.0 * DT * (ctl.L_pinv[0] @ i0["error"]), rtol=1e-12)
    ctl.reset()
    T2, _ = ctl.twist(meas, 0)
    np.testing.assert_allclose(T2, T0, rtol=1e-12)
    _, info = ctl.twist(meas, ctl.K_end + 1)  # the final phase starts from a zero integral
    assert info["phase"] == "final" and not np.any(info["integral"])
    _, info = ctl.twist(meas, ctl.K_end + 2)
    np.testing.assert_allclose(
        info["integral"], -((0.5 / 2.0) ** 2) * DT * (ctl.L_pinv[-1] @ info["error"]), rtol=1e-12
    )


def _fit_pose(res, wMc, n_out, iterations=10):
    """Gauss-Newton on the camera pose (twists of integrate_twist, central differences): the pose zeroing
    (n_out = 6) or least-squares minimizing (n_out = 2N) the residual ``res(pose)``."""
    from vsplan.geometry import integrate_twist

    c = wMc.copy()
    for _ in range(iterations):
        J = np.column_stack([(res(integrate_twist(c, h, 1.0)) - res(integrate_twist(c, -h, 1.0))) / 2e-7
                             for h in 1e-7 * np.eye(6)])  # fmt: skip
        step = np.linalg.solve(J, -res(c)) if n_out == 6 else np.linalg.lstsq(J, -res(c), rcond=None)[0]
        c = integrate_twist(c, step, 1.0)
    return c


class _ScaledActuation:
    """A plant whose camera moves at ``gain`` times the commanded screw: the feed-forward's error is then exactly
    linear in the feed-forward, ``M = (gain - 1) I``."""

    def __init__(self, plant, gain):
        self.inner, self.gain = plant, gain
        self.K, self.image_size, self.dt = plant.K, plant.image_size, plant.dt

    def observe(self):
        return self.inner.observe()

    def apply_camera_twist(self, T):
        return self.inner.apply_camera_twist(self.gain * np.asarray(T))

    def camera_pose(self):
        return self.inner.camera_pose()

    def target_pose(self):
        return self.inner.target_pose()


def test_integral_carry_is_the_feed_forward_ratio():
    from vsplan.control.trajectory_tracking import integral_carry

    f = np.array([[0.0] * 6, [1.0, 0, 0, 0, 0, 2.0], [2.0, 0, 0, 0, 0, 4.0], [0, 3.0, 0, 0, 0, 0], [1.0] * 6])
    rho = integral_carry(f)
    # no feed-forward: 1; parallel: the magnitude ratio; orthogonal: 0; else the projection f_k . f_k+1 / |f_k|^2;
    # last frame: 1
    np.testing.assert_allclose(rho, [1.0, 2.0, 0.0, 1.0 / 3.0, 1.0])


def test_carry_only_shrinks_the_integral_near_rest():
    """The gate of ``integral_carry``: where ``|f_k|`` is below ``beta`` (0.25) of the peak the factor is clipped
    to [0, 1] (a ratio of small feed-forwards must not amplify what the integral holds), elsewhere it is the
    projection ratio; ``min_fraction = 0`` is the ungated carry, and a fraction outside [0, 1] is refused."""
    from vsplan.control.trajectory_tracking import CARRY_MIN_FRACTION, integral_carry

    assert CARRY_MIN_FRACTION == 0.25
    mag = np.array([0.01, 0.03, 0.1, 0.2, 0.5, 1.0, 1.0, 0.6, 0.1, -0.05])  # from rest, a reversal at the end
    f = mag[:, None] * np.array([1.0, 0, 0, 0, 0, 0.5])
    ratio = np.append(mag[1:] / mag[:-1], 1.0)
    np.testing.assert_allclose(integral_carry(f, min_fraction=0.0), ratio)
    gated = np.where(np.abs(mag) < 0.25, np.clip(ratio, 0.0, 1.0), ratio)
    gated[-1] = 1.0
    np.testing.assert_allclose(integral_carry(f), gated)
    assert integral_carry(f)[:4].tolist() == [1.0, 1.0, 1.0, 1.0]  # ratios 3, 3.3, 2, 2.5 near rest: not applied
    assert integral_carry(f)[8] == 0.0  # the reversal near rest: the integral is dropped, not flipped
    assert integral_carry(f)[4] == 2.0 and integral_carry(f)[7] == pytest.approx(1.0 / 6.0)  # above the gate
    with pytest.raises(InvalidInputError, match="min_fraction"):
        integral_carry(f, min_fraction=1.5)


def test_carried_integral_follows_a_changing_feed_forward_error():
    """``integral_follows_feedforward`` (vsplan.control.trajectory_tracking.integral_carry): with the camera moving at 0.8 of
    the command the feed-forward's error is ``-0.2 f``. While the time law decelerates at its 320 px/s^2 limit
    the plain integral lags the ramp of that error by ``0.2 a / (0.8 lambda_I)`` = 1.11 px (fastest point;
    measured 1.30 px, the error growing by 0.89 px: the PI loop's overshoot); the carried integral scales with the
    feed-forward and its error does not grow (0.00 px; 0.32 px there, left from the path's turn). Before it has
    learned the error (from rest) both lag alike; exact actuation is unaffected."""
    s, Z = reference(steps=101, profile="linear")
    lim = PathLimits(160.0, 320.0)
    res = {}
    for carry in (False, True):
        for gain in (1.0, 0.8):
            ctl = TrajectoryTrackingIBVS(s, Z, K, DT, lam=12.0, lam_final=1.5, feedforward="forward", limits=lim,
                                         integral_gain=72.0, integral_follows_feedforward=carry)  # fmt: skip
            plant = _ScaledActuation(ProjectionPlant.from_case(CASE, dt=DT), gain)
            r = run_servo(plant, ctl, ServoSettings(CASE.s_goal, np.eye(4), max_time_s=30.0))
            assert r.converged, r.message
            # the frames where the reference decelerates (the last, K_end, has no twist when the run converges there): to rest (speed falling, last quarter of the path)
            t = np.arange(ctl.K_end + 1) * DT
            v = np.interp(ctl.timed.sigma_at(t), ctl.timed.grid_sigma, ctl.timed.grid_speed)
            decel = np.flatnonzero((np.diff(v, prepend=v[0]) < -1e-9) & (t > 0.75 * t[-1]))
            trk = r.record["tracking_error_px"]
            last = [i["integral"] for i in r.info[: ctl.K_end + 1] if "integral" in i][-1]
            rise = float(np.nanmax(trk[decel]) - trk[decel[0]])  # growth of the error while decelerating
            res[carry, gain] = (float(np.nanmax(trk[decel])), float(np.nanmax(trk[: ctl.K_end + 1])),
                                float(np.linalg.norm(last)), rise)  # fmt: skip
    print(
        f"\ndecelerating, 0.8 actuation: plain {res[False, 0.8][0]:.2f} px, carried {res[True, 0.8][0]:.2f} px; "
        f"exact: {res[False, 1.0][1]:.3f} / {res[True, 1.0][1]:.3f} px"
    )
    predicted = 0.2 * 320.0 / (0.8 * 72.0)  # ramp of the feed-forward error over the integral gain (px)
    assert 0.9 * predicted < res[False, 0.8][0] < 1.4 * predicted  # measured 1.29 px against 1.11 px
    # while decelerating the plain integral's error grows (measured by 0.89 px), the carried one's does not (0.00)
    assert res[False, 0.8][3] > 0.6 and res[True, 0.8][3] < 0.05
    assert res[True, 0.8][0] < 0.3 * res[False, 0.8][0]  # measured 0.33 px (the error the path's turn leaves)
    assert res[True, 0.8][1] < res[False, 0.8][1]  # overall maximum: measured 0.90 < 1.30 px (the start)
    # the integral at the last tracking frame: it went to rest with the feed-forward (measured 9e-5 vs 0.029)
    assert res[True, 0.8][2] < 0.01 * res[False, 0.8][2]
    assert res[True, 1.0][1] < 0.1 and res[False, 1.0][1] < 0.1  # exact actuation: measured 0.05 / 0.08 px


def _fig7_decomposition(carry):
    """The Fig. 7 case as configured (projection mode): planar plan with the disks' 12 mm radius, the library's
    servo defaults (the depth observer in the feedback). At the frame of the maximum tracking error: the error,
    the frame, K_end, the H1 floor (least-squares best true image of the reference), the distance of the
    integral's equilibrium (the true image with ``L-hat_k^+ (s - s*) = 0``, ``L-hat_k`` the observer's) from
    the reference, and the lag (measured image to that equilibrium)."""
    from vsplan.camera import project_points
    from vsplan.config import PlannerConfig, ServoConfig
    from vsplan.control.base import pinv_full_rank
    from vsplan.geometry import transform_points

    case = paper_case()
    K_hat, d_hat = case.intrinsics.scaled(1.2).K, 1.2 * case.d_star
    plan = plan_planar_target(case.s_init, case.s_goal, K_hat, case.intrinsics.image_size, d_hat,
                              mark_radius_m=0.012, **PlannerConfig().options(640))  # fmt: skip
    sv = ServoConfig(integral_follows_feedforward=carry)
    ctl = TrajectoryTrackingIBVS.from_plan(plan, K_hat, DT, d_star_hat=d_hat, lam=sv.tracking_gain,
                                           lam_final=sv.final_gain, feedforward=sv.feedforward,
                                           integral_gain=sv.integral, depth_observer=True,
                                           integral_follows_feedforward=carry, **sv.reference_timing(640))  # fmt: skip
    pinv, twist = {}, ctl.twist

    def recording(s, k, measured_at=None):  # the observer's L-hat_k^+ of each frame, after its update
        out = twist(s, k, measured_at)
        kk = min(k, ctl.K_end)
        Z = ctl.observer.depths(ctl.x_ref[kk]) if k > 0 else ctl.Z_ref[kk]
        pinv[k] = pinv_full_rank(interaction_matrix(ctl.x_ref[kk], Z))
        return out

    ctl.twist = recording
    r = run_servo(ProjectionPlant.from_case(case, dt=DT), ctl, ServoSettings(case.s_goal, np.eye(4), max_time_s=60.0))
    assert r.converged, r.message
    trk = r.record["tracking_error_px"]
    k = int(np.nanargmax(trk))

    def image(wMc):
        return project_points(transform_points(inv_pose(wMc) @ case.gMo, case.model_points), case.intrinsics.K)[0]

    def worst(a, b):
        return float(np.sqrt(((a - b) ** 2).sum(axis=1)).max())

    ref = ctl.s_ref[k]
    fit = _fit_pose(lambda c: (image(c) - ref).ravel(), r.record["wMc"][k], 8)
    eq = _fit_pose(lambda c: pinv[k] @ ((image(c) - ref) / K_hat[0, 0]).ravel(), fit, 6)
    return (
        float(trk[k]),
        k,
        ctl.K_end,
        worst(image(fit), ref),
        worst(image(eq), ref),
        worst(r.record["s"][k], image(eq)),
    )


def test_fig7_maximum_tracking_error_is_the_h1_floor_plus_the_lag_the_carried_integral_leaves():
    """The Fig. 7 case (+20 % on K and d*, the library's defaults, projection mode): where the maximum tracking
    error comes from, with the plain integral and with the one carried along with the feed-forward
    (``integral_follows_feedforward``, the default: the issue's <= 5 px). Plain: 6.09 px at frame 121 of 151, the H1 floor there 4.34 px (no camera sees the planned image),
    the integral's equilibrium 4.68 px from the reference (the wrong ``L-hat``'s range: 0.3 px), the measured
    image 1.77 px from that equilibrium: lag, while the feed-forward (and its 20 % error) shrinks after the path's
    turn at frames 100-110. Carried: 4.94 px at frame 119, floor 4.47 px, equilibrium 4.74 px, lag 0.76 px (the
    three are distances of the worst mark, not additive)."""
    plain, carried = _fig7_decomposition(False), _fig7_decomposition(True)
    print(
        "\n(max px, frame, K_end, floor, equilibrium, lag): plain", np.round(plain, 2), "carried", np.round(carried, 2)
    )
    for _err, k, k_end, floor, at_eq, _lag in (plain, carried):
        assert 0.6 * k_end < k < k_end  # late in the path, while tracking (measured 121 / 119 of 151)
        assert 4.2 < floor < 4.6  # measured 4.34 / 4.47 px: the part no controller removes
        assert 0.0 < at_eq - floor < 0.4  # measured 0.34 / 0.27 px
    assert abs(plain[0] - 6.09) < 0.1 and 1.5 < plain[5] < 2.1  # measured 6.09 px, lag 1.77 px
    assert abs(carried[0] - 4.94) < 0.1 and carried[5] < 0.5 * plain[5]  # measured 4.94 px, lag 0.76 px
    assert carried[0] <= 5.0  # the target for the Fig. 7 case


def test_the_carry_follows_the_time_law_only():
    """``integral_follows_feedforward`` unset: carried with a time law (the smoothed path), plain with ``plan_dt``
    (the raw plan's feed-forward keeps the barrier's zig-zag). ``configs/sweeps/calibration_error.toml`` trial 44
    (the paper's discretization, 40 % on K and d*): its feed-forward alternates frame to frame (0.07 / 0.03 m/s),
    the forced carry follows it (``rho`` 0.14-2.19) and the run loses mark 3 at the border (margin -0.4 px, frame
    224); the default (plain there) converges."""
    from pathlib import Path

    from vsplan.sweep.sweep_config import load_sweep_config
    from vsplan.sweep.trial import run_trial

    s, Z = reference(steps=101, profile="linear")
    assert TrajectoryTrackingIBVS(s, Z, K, DT, limits=PathLimits(160.0, 320.0)).integral_follows_feedforward
    assert not TrajectoryTrackingIBVS(s, Z, K, DT).integral_follows_feedforward  # plan_dt = dt
    assert not TrajectoryTrackingIBVS(s, Z, K, DT, plan_dt=0.02).integral_follows_feedforward
    assert TrajectoryTrackingIBVS(s, Z, K, DT, integral_follows_feedforward=True).integral_follows_feedforward
    forced = TrajectoryTrackingIBVS(s, Z, K, DT, limits=PathLimits(160.0), integral_follows_feedforward=False)
    assert not forced.integral_follows_feedforward and np.all(forced.integral_carry == 1.0)

    config = Path(__file__).resolve().parents[1] / "configs" / "sweeps" / "calibration_error.toml"
    out = {}
    for carry in (None, True):
        cfg = load_sweep_config(config, {"methods": ["planned_planar"], "servo.integral_follows_feedforward": carry})
        out[carry] = run_trial(cfg, 44)[0]
    assert out[None]["outcome"] == "converged", out[None]["message"]
    assert out[True]["outcome"] == "feature_lost", out[True]["message"]
    assert re.match(r"mark 3 left the image \(margin -0\.\d px", out[True]["message"])  # by a fraction of a pixel
    assert 0.0 < out[True]["min_margin_px"] < 2.0  # the last frame before: measured 1.16 px


def test_the_carry_does_not_grow_an_integral_larger_than_a_feed_forward_error():
    """``rho_k > 1`` grows the integral only while ``lambda_I |xi| <= CARRY_MAX_INTEGRAL_RATIO |f_k|`` (0.5): with
    the measurement on the reference (no error), a small integral is carried by ``rho_k``, one as large as the
    feed-forward is kept as it is; the same on the compiled frame and on the reference path (a stale, time-stamped
    measurement)."""
    from vsplan.control.trajectory_tracking import CARRY_MAX_INTEGRAL_RATIO

    assert CARRY_MAX_INTEGRAL_RATIO == 0.5
    s, Z = reference(steps=101, profile="linear")
    for stamped in (False, True):
        for ratio, grows in ((0.1, True), (1.0, False)):
            ctl = TrajectoryTrackingIBVS(s, Z, K, DT, limits=PathLimits(160.0, 320.0), feedforward="forward")
            assert ctl.integral_follows_feedforward
            nf = np.linalg.norm(ctl.ff, axis=1)
            k = int(np.flatnonzero((ctl.integral_carry > 1.01) & (nf > 0.3 * nf.max()))[0])
            ctl.reset()
            f = ctl.ff[k]
            xi = ratio * np.linalg.norm(f) / ctl.integral_gain * f / np.linalg.norm(f)
            ctl._xi = xi.copy()
            ctl._x_prev = None
            if stamped:
                ctl.twist(ctl.s_ref[k], k, measured_at=k - 1)
            else:
                ctl.twist(ctl.s_ref[k], k)
            expected = xi * ctl.integral_carry[k] if grows else xi
            np.testing.assert_allclose(ctl._xi, expected, rtol=0, atol=1e-6 * np.linalg.norm(xi))
