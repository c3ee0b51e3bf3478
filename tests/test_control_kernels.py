"""The compiled per-frame kernels of the tracking law (vsplan.control._kernels) equal their readable references:
bit for bit where the reference is elementwise arithmetic on floats (the 4-point homography, Eq. 4's L); to
rounding where it calls BLAS / LAPACK. A product alone (the twist at the plan's depths) agrees to 1e-13
relative (measured 3.5e-16); where a solve enters (the normal equations of a measured-depth L-hat, the
observer's innovation covariance) the two roundings differ by up to cond * eps (cond(L)^2 for the normal
equations: ~1e5 for four marks of a 0.1 m square at 0.5 m), so 1e-10 relative is asserted there (measured:
twist 8.3e-12 with the model depths, 3.9e-13 with the observer; observer step median 2.8e-14, worst 5.0e-12
of 2000 random steps)."""

from __future__ import annotations

import numpy as np
import pytest

from vsplan.camera import interaction_matrix
from vsplan.control import TrajectoryTrackingIBVS, pinv_full_rank
from vsplan.control import _kernels as kern
from vsplan.control.base import pinv_damped
from vsplan.control.depth_observer import PlaneDepthObserver
from vsplan.control.model_depths import ModelPlaneDepths
from vsplan.control.trajectory_tracking import feedback_damping
from vsplan.errors import DegenerateGeometryError
from vsplan.homography import homography_4_points

RTOL = 1e-13
#: Where a solve enters (module docstring).
RTOL_SOLVE = 1e-10

K = np.array([[800.0, 0.0, 320.0], [0.0, 780.0, 240.0], [0.0, 0.0, 1.0]])
K_HAT = np.array([[880.0, 0.0, 352.0], [0.0, 858.0, 264.0], [0.0, 0.0, 1.0]])


def close(a, b, rtol=RTOL) -> bool:
    """``|a - b| <= rtol max|b|`` (relative to the array's scale: entries near zero carry the others' rounding)."""
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape or not np.array_equal(np.isnan(a), np.isnan(b)):
        return False
    a, b = a[~np.isnan(b)], b[~np.isnan(b)]
    return bool(np.all(np.abs(a - b) <= rtol * max(np.abs(b).max(initial=0.0), 1e-300)))


def _square(rng, side=0.1):
    """Four coplanar model points (m), a random square in a random plane, and a camera pose looking at them."""
    ab = side * np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]]) + rng.normal(scale=0.01, size=(4, 2))
    return np.column_stack((ab, np.zeros(4)))


def _project(P, R, t, K_):
    X = P @ R.T + t
    return (X[:, :2] / X[:, 2:]) @ K_[:2, :2].T + K_[:2, 2], X[:, 2]


def _rot(rng, scale=0.3):
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(rng.normal(scale=scale, size=3)).as_matrix()


def test_homography_and_interaction_matrix_equal_the_reference_bit_for_bit():
    rng = np.random.default_rng(1)
    H = np.empty((3, 3))
    for _ in range(2000):
        ps, pc = rng.normal(size=(4, 2)), rng.normal(size=(4, 2))
        assert kern.homography_4_points(ps, pc, H)
        assert np.array_equal(H, homography_4_points(ps, pc))
        x, Z = rng.normal(scale=0.3, size=(4, 2)), rng.uniform(0.2, 2.0, size=4)
        L = np.empty((8, 6))
        kern.interaction_matrix(x, Z, L)
        assert np.array_equal(L, interaction_matrix(x, Z))
    ps[2] = 0.5 * (ps[0] + ps[1])  # three collinear points: the reference raises, the kernel says False
    with pytest.raises(DegenerateGeometryError):
        homography_4_points(ps, pc)
    assert not kern.homography_4_points(ps, pc, H)


def test_pinv_normal_equals_pinv_full_rank():
    """The two solutions of the normal equations differ by rounding amplified by ``cond(L^T L) = cond(L)^2``
    (measured: at most 0.7 cond(L)^2 eps relative over these 1500 matrices, i.e. 2e-11 for four points, 1.5e-10
    for three; the reference's own accuracy, pinv_full_rank's docstring), and the kernel is as close to the SVD
    pseudo-inverse as the reference is."""
    rng = np.random.default_rng(2)
    eps = np.finfo(float).eps
    for n in (3, 4, 6):
        for _ in range(500):
            L = interaction_matrix(rng.normal(scale=0.3, size=(n, 2)), rng.uniform(0.2, 2.0, size=n))
            P = np.empty((6, 2 * n))
            assert kern.pinv_normal(L, P, np.zeros(6))
            ref, svd = pinv_full_rank(L), np.linalg.pinv(L)
            c2 = np.linalg.cond(L) ** 2
            assert close(P, ref, rtol=c2 * eps)
            assert np.abs(P - svd).max() <= 2.0 * np.abs(ref - svd).max() + c2 * eps * np.abs(svd).max()
    assert not kern.pinv_normal(np.zeros((8, 6)), np.empty((6, 8)), np.zeros(6))  # singular normal matrix


def test_damped_pinv_normal_equals_pinv_damped():
    """The damped normal equations (the tracking law's feedback under noise): the kernel and
    :func:`~vsplan.control.base.pinv_damped` agree to rounding (measured <= 1e-13 relative: the damping only
    improves the normal matrix's condition), and a zero damping is the undamped inverse bit for bit."""
    rng = np.random.default_rng(12)
    for _ in range(300):
        L = interaction_matrix(rng.normal(scale=0.1, size=(4, 2)), rng.uniform(0.2, 2.0, size=4))
        d = feedback_damping(rng.uniform(0.05, 0.5), 800.0, 0.04, 1.5, 2e-3, np.radians(0.2))
        P = np.empty((6, 8))
        assert kern.pinv_normal(L, P, d)
        assert close(P, pinv_damped(L, d), rtol=1e-9)
        assert np.array_equal(pinv_damped(L, np.zeros(6)), pinv_full_rank(L))


def test_model_depths_equal_the_reference():
    rng = np.random.default_rng(3)
    Z = np.empty(4)
    for _ in range(1000):
        P = _square(rng)
        s, _ = _project(P, _rot(rng), np.array([0.0, 0.0, 0.4]) + rng.normal(scale=0.05, size=3), K)
        ref = ModelPlaneDepths(P, K_HAT)
        assert kern.model_depths(np.ascontiguousarray(ref.ab), s, ref.K_hat_inv, Z)
        assert close(Z, ref.depths(s), 1e-14)
    s[2] = 0.5 * (s[0] + s[1])
    assert ref.depths(s) is None and not kern.model_depths(np.ascontiguousarray(ref.ab), s, ref.K_hat_inv, Z)


def test_observer_update_equals_the_matrix_form():
    rng = np.random.default_rng(4)
    x0 = rng.normal(scale=0.2, size=(4, 2))
    obs = PlaneDepthObserver(x0, np.full(4, 0.5), 0.04, 800.0)
    for _ in range(2000):
        n = int(rng.integers(2, 7))
        x_prev = rng.normal(scale=0.3, size=(n, 2))
        x = x_prev + rng.normal(scale=0.01, size=(n, 2))
        T = rng.normal(scale=0.3, size=6)
        w, A = rng.normal(size=3), rng.normal(size=(3, 3))
        P = A @ A.T * rng.uniform(0.01, 1.0)
        wk, Pk = w.copy(), P.copy()
        assert kern.observer_update(wk, Pk, x_prev.ravel(), x.ravel(), T, obs.dt, obs.q, obs.r)
        obs.w, obs.P = w.copy(), P.copy()
        obs._update_general(x_prev, x, T)
        assert close(wk, obs.w, RTOL_SOLVE) and close(Pk, obs.P, RTOL_SOLVE)
        obs.w, obs.P = w.copy(), P.copy()  # update() takes the kernel
        obs.update(x_prev, x, T)
        assert np.array_equal(wk, obs.w) and np.array_equal(Pk, obs.P)
    x[0] = np.nan  # a mark not measured: nothing changed, update() takes the matrix form
    wk, Pk = w.copy(), P.copy()
    assert not kern.observer_update(wk, Pk, x_prev.ravel(), x.ravel(), T, obs.dt, obs.q, obs.r)
    assert np.array_equal(wk, w) and np.array_equal(Pk, P)


def _plan(rng, steps=40):
    """A random known-target plan: the model, the planned images (px) and depths along a smooth camera path."""
    P = _square(rng)
    R0, R1 = _rot(rng), np.eye(3)
    t0, t1 = np.array([0.05, -0.03, 0.5]), np.array([0.0, 0.0, 0.4])
    s, Z = [], []
    for u in np.linspace(0.0, 1.0, steps):
        from scipy.spatial.transform import Rotation, Slerp

        R = Slerp([0, 1], Rotation.from_matrix([R0, R1]))(u).as_matrix()
        sk, Zk = _project(P, R, (1 - u) * t0 + u * t1, K)
        s.append(sk)
        Z.append(Zk)
    return P, np.array(s), np.array(Z)


@pytest.mark.parametrize("damped", [False, True])
@pytest.mark.parametrize("depth", ["plan", "model", "observer"])
def test_compiled_twist_equals_the_reference_path(depth, damped):
    """twist() through tracking_step (the default) and through the numpy reference (``_step = None``) on the same
    random measurements (2 px noise), along the tracking phase and into the final phase: the same phase, twist,
    error, integral and feed-forward (module docstring's tolerances, relative to each vector's size); a frame
    with a mark not measured takes the reference path in both."""
    rng = np.random.default_rng({"plan": 5, "model": 6, "observer": 7}[depth])
    P, s_star, Z_star = _plan(rng)
    kwargs = {"model": {"model_points": P}, "observer": {"depth_observer": True}}.get(depth, {})
    if damped:  # the feedback's inverse damped as under 0.5 px of noise (feedback_damping)
        kwargs["damping"] = feedback_damping(0.5, 800.0, 0.04, 0.5, 2e-3, np.radians(0.2))
    fast = TrajectoryTrackingIBVS(s_star, Z_star, K_HAT, 0.04, lam=3.0, lam_final=0.5, **kwargs)
    ref = TrajectoryTrackingIBVS(s_star, Z_star, K_HAT, 0.04, lam=3.0, lam_final=0.5, **kwargs)
    ref._step = None
    assert fast._step is not None
    rtol = RTOL if depth == "plan" else RTOL_SOLVE
    for ctl in (fast, ref):
        ctl.reset()
    for k in range(fast.K_end + 15):
        s = s_star[min(k, len(s_star) - 1)] + rng.normal(scale=2.0, size=(4, 2))
        if k == 20:
            s[1] = np.nan
        Tf, info_f = fast.twist(s.copy(), k)
        Tr, info_r = ref.twist(s.copy(), k)
        assert info_f["phase"] == info_r["phase"]
        assert np.array_equal(info_f["marks_used"], info_r["marks_used"])
        if k == 20:
            assert not info_f["marks_used"][1]
        assert close(Tf, Tr, rtol), (k, Tf, Tr)
        for key in ("error", "integral", "feedforward"):
            assert close(info_f[key], info_r[key], rtol) or (not np.any(info_r[key]) and not np.any(info_f[key])), key
        assert close(fast._xi, ref._xi, rtol) or not np.any(ref._xi)


@pytest.mark.parametrize("depth", ["plan", "model", "observer"])
def test_packed_frame_equals_tracking_step_bit_for_bit(depth):
    """tracking_frame (the packed arguments the tracking law passes) gives tracking_step's outputs exactly, the
    integral's next value times the carry; observed_tracking_frame gives NormalizedCamera's x, then
    observer_update followed by tracking_frame, exactly (it is that sequence in one call), and leaves everything
    unchanged where a coordinate is not finite."""
    rng = np.random.default_rng({"plan": 11, "model": 12, "observer": 13}[depth])
    P, s_star, Z_star = _plan(rng)
    kwargs = {"model": {"model_points": P}, "observer": {"depth_observer": True}}.get(depth, {})
    ctl = TrajectoryTrackingIBVS(s_star, Z_star, K_HAT, 0.04, lam=3.0, lam_final=0.5, **kwargs)
    mode = ctl._depth_mode
    obs = ctl.observer
    cst = ctl._cst
    for k in range(1, ctl.K_end):
        s = s_star[k] + rng.normal(scale=2.0, size=(4, 2))
        blk = ctl._packed_rows[k][0]
        flat_ref, Pk, ff, _s_ref, _u, _L, _carry = ctl._rows[k]
        xi, carry = rng.normal(size=6), float(rng.uniform(0.5, 1.5))
        w = obs.w.copy() if obs is not None else np.zeros(3)
        out_ref, L_ref = np.empty(26), np.empty((8, 6))
        ab = np.ascontiguousarray(ctl.model_depths.ab) if ctl.model_depths is not None else np.zeros((4, 2))
        K_inv = ctl.model_depths.K_hat_inv if ctl.model_depths is not None else np.eye(3)
        if obs is not None:  # the observer's update first, then the frame at its plane
            x_prev = ctl._norm(s_star[k - 1] + rng.normal(scale=2.0, size=(4, 2)))
            T_prev = rng.normal(scale=0.05, size=6)
            P_obs = obs.P.copy()
            x = np.empty((4, 2))
            out = np.empty(26)
            L = np.empty((8, 6))
            wf, Pf = w.copy(), P_obs.copy()
            used = kern.observed_tracking_frame(s, blk, cst, xi, wf, Pf, x_prev, T_prev, x, L, out, 3.0, 4.5, carry,
                                                True, mode, True)  # fmt: skip
            assert np.array_equal(x, ctl._norm(s))
            assert kern.observer_update(w, P_obs, x_prev.ravel(), x.ravel(), T_prev, obs.dt, obs.q, obs.r)
            assert np.array_equal(wf, w) and np.array_equal(Pf, P_obs)
        else:
            out, L = np.empty(26), np.empty((8, 6))
            used = kern.tracking_frame(s, blk, cst, xi, w, L, out, 3.0, 4.5, carry, True, mode)
        used_ref = kern.tracking_step(s, ctl._norm._pp, ctl._norm._inv_f, flat_ref, Pk, ff, xi, 3.0, 4.5, 0.04, True,
                                      mode, ctl.x_ref[k], ab, K_inv, w, L_ref, out_ref, ctl.damping)  # fmt: skip
        assert used == used_ref >= 0
        out_ref[12:18] = out_ref[12:18] * carry
        assert np.array_equal(out, out_ref)
    if obs is not None:
        s[2] = np.nan
        wf, Pf, xi = obs.w.copy(), obs.P.copy(), np.zeros(6)
        code = kern.observed_tracking_frame(s, blk, cst, xi, wf, Pf, x_prev, T_prev, np.empty((4, 2)), L, out, 3.0,
                                            4.5, 1.0, True, mode, True)  # fmt: skip
        assert code == kern.NOT_OBSERVED
        assert np.array_equal(wf, obs.w) and np.array_equal(Pf, obs.P)


def test_servo25d_four_point_frame_equals_the_reference_bit_for_bit():
    """Servo25D's compiled four-point frame (homography_normalized, scale_and_sign, choose_candidate around numpy's
    singular value and OpenCV's decomposition) gives the reference's H and chosen motion exactly
    (vsplan.homography.homography_4_points, normalize_euclidean, choose_motion), on random views of a plane, and
    falls back to the reference's errors on degenerate ones."""
    import cv2

    from vsplan.control import Servo25D
    from vsplan.errors import PointBehindCameraError
    from vsplan.homography import choose_motion, normalize_euclidean

    rng = np.random.default_rng(21)
    s_goal = np.array([[260.0, 180.0], [380.0, 185.0], [375.0, 300.0], [255.0, 295.0]])
    ctl = Servo25D(s_goal, K_HAT, 0.5)
    counts = {1: 0, 2: 0, 4: 0}
    for trial in range(3000):
        R = _rot(rng, scale=0.4)
        t = np.array([0.0, 0.0, 0.5]) + rng.normal(scale=0.1, size=3)
        P = _square(rng, side=float(rng.uniform(0.05, 0.2)))
        s, _ = _project(P, R, t, K)
        if trial % 300 == 0:
            s[2] = 0.5 * (s[0] + s[1])  # collinear: the reference raises
        n_prior = rng.normal(size=3)
        n_prior /= np.linalg.norm(n_prior)

        def four_point_motion(s, n_prior=n_prior):
            H = ctl._homography(s)
            return H, ctl._decomposition(s, H, n_prior)

        try:
            G = homography_4_points(ctl.m_star, ctl._norm(s))
            H_ref = normalize_euclidean(G, ctl._m_star_h)
            ref = choose_motion(H_ref, ctl._m_star_h, n_prior)
        except (DegenerateGeometryError, PointBehindCameraError) as exc:
            with pytest.raises(type(exc), match=str(exc).split("(")[0]):
                four_point_motion(s)
            continue
        H, motion = four_point_motion(s)
        assert np.array_equal(H, H_ref)
        counts[cv2.decomposeHomographyMat(H, np.eye(3))[0]] += 1
        if ref is None:
            assert motion is None
        else:
            for key in ("cRg", "ctg_over_d", "n_star"):
                assert np.array_equal(getattr(motion, key), getattr(ref, key)), key
    assert counts[4] > 1000, counts


def test_servo25d_fitted_motion_equals_the_reference_to_rounding():
    """Servo25D's compiled motion fit (motion_with_known_normal, then three Gauss-Newton steps with LAPACK's least
    squares) gives the reference's (vsplan.homography.motion_with_known_normal, servo25d.fit_motion_to_points) on
    random noisy views of a plane, the normal held near one of the decomposition's; a non-finite view declines."""
    from vsplan.control import Servo25D
    from vsplan.control.servo25d import admissible_motions, fit_motion_to_points
    from vsplan.homography import motion_with_known_normal

    rng = np.random.default_rng(22)
    s_goal = np.array([[260.0, 180.0], [380.0, 185.0], [375.0, 300.0], [255.0, 295.0]])
    ctl = Servo25D(s_goal, K_HAT, 0.5)
    worst, fitted = 0.0, 0
    for _ in range(2000):
        R = _rot(rng, scale=0.4)
        t = np.array([0.0, 0.0, 0.5]) + rng.normal(scale=0.1, size=3)
        s, _ = _project(_square(rng, side=float(rng.uniform(0.05, 0.2))), R, t, K)
        s = s + rng.normal(scale=0.5, size=s.shape)  # no rigid view of the plane: the fit has a residual
        try:
            H = ctl._homography(s)
        except DegenerateGeometryError:
            continue
        motions = admissible_motions(H, ctl._m_star_h)
        if not motions:
            continue
        # the servo's regime: n*-hat near a normal of the decomposition (its weighted mean of those, within degrees)
        ctl.n_hat = motions[0].n_star + rng.normal(scale=0.03, size=3)
        ref = fit_motion_to_points(motion_with_known_normal(H, ctl.n_hat), ctl._m_star_h, ctl._norm(s))
        got = ctl._fitted_motion(s, H)
        if not np.all(np.isfinite(ref.cRg)):
            continue
        fitted += 1
        for key in ("cRg", "ctg_over_d", "n_star"):
            a, b = getattr(got, key), getattr(ref, key)
            worst = max(worst, float(np.abs(a - b).max() / max(np.abs(b).max(), 1.0)))
    # measured worst 3.5e-12 over 1996 views (Householder QR vs LAPACK's gelsd; cond(J) up to ~1e3 here). With a
    # normal 0.2 rad off at random the three steps from a poor start amplify rounding: 7.7e-9 at cond(J) = 80
    assert worst <= RTOL_SOLVE, worst
    assert fitted > 1000, fitted
    s_bad = s_goal.copy()
    s_bad[0, 0] = np.nan
    R, t, n = np.empty((3, 3)), np.empty(3), np.empty(3)
    assert not kern.motion_with_known_normal(np.full((3, 3), np.nan), ctl.n_hat, R, t, n)
    assert not kern.fit_motion_to_points(np.eye(3), np.zeros(3), np.array([0.0, 0.0, 1.0]),
                                         ctl._m_star_h, ctl._norm(s_bad), 3)  # fmt: skip
    J = np.random.default_rng(3).normal(size=(8, 6))
    J[:, 4] = 0.0  # rank 5: numpy's lstsq returns a minimum-norm solution there, the kernel declines
    assert not kern._least_squares_qr(J, np.ones(8), np.empty(6))
