"""The convergence rule under pixel noise (ServoSettings, run_servo) and teach by showing (vsplan.teach).

The rule under noise: the feature error s - s* and the pose error to the pose the taught image implies, averaged
over ``window_frames`` frames; image threshold max(tol_px, 3 sigma_e), sigma_e = sigma sqrt(1/W + 1/N); the pose
within the tolerance or indistinguishable from the view pose under the noise (chi-square band).
"""

import math

import numpy as np
import pytest

from vsplan.camera import Intrinsics
from vsplan.cases import square_target
from vsplan.config import ConfigError, ServoConfig
from vsplan.control import ClassicalIBVS
from vsplan.errors import InvalidInputError
from vsplan.geometry import inv_pose, make_pose, rotvec_to_matrix, transform_points
from vsplan.servo.loop import NOISE_BAND_SIGMAS, Outcome, ServoSettings, run_servo
from vsplan.servo.projection import ProjectionPlant, project_model
from vsplan.teach import teach_view, view_information, view_pose

INTR = Intrinsics(800.0, 800.0, 320.0, 240.0, 640, 480)
DT = 0.04
W = ServoConfig().convergence_window_frames
N_TEACH = ServoConfig().teach_frames
#: The final gain of the planned methods (1.5/s), the largest gain a run has at rest.
LAM = ServoConfig().final_gain

#: (side m, distance m): the paper-sized target, and a small far one (57 px across) whose pose the image does not
#: determine to 2 mm under 0.5 px of noise (measured at rest: 19-44 mm median error to the true goal).
TARGETS = {"paper_sized": (0.15, 0.4), "small_far": (0.05, 0.7)}


def _rest_run(side, dist, sigma, seed, *, rule="noise", s_ref_offset_px=0.0, max_time_s=20.0):
    """A run that starts at the goal: the desired image taught there (N frames), IBVS at the final gain."""
    gMo = make_pose(np.eye(3), [0.0, 0.0, dist])
    oP = square_target(side)
    plant = ProjectionPlant(oP, gMo, INTR, np.eye(4), dt=DT, noise_px=sigma, rng=np.random.default_rng(seed))
    taught = teach_view(lambda: plant.observe().features, N_TEACH)
    # held off: start where the exact image is the taught one shifted by s_ref_offset_px along u (u = f X / Z + u0)
    plant.set_camera_pose(make_pose(np.eye(3), [-s_ref_offset_px * dist / INTR.fx, 0.0, 0.0]))
    s_ref = taught.s_goal + np.array([s_ref_offset_px, 0.0])  # what the controller regulates to
    ctl = ClassicalIBVS(s_ref, transform_points(gMo, oP)[:, 2], INTR.K, lam=LAM)
    if rule == "one_frame":
        st = ServoSettings(taught.s_goal, np.eye(4), max_time_s=max_time_s)
    else:
        gMv = view_pose(oP, taught.s_goal, INTR.K, gMo)
        st = ServoSettings(
            taught.s_goal,
            np.eye(4),
            max_time_s=max_time_s,
            noise_px=sigma,
            teach_frames=taught.frames,
            wMc_view=gMv,
            view_information=view_information(oP, INTR.K, inv_pose(gMv) @ gMo),
        )
    return run_servo(plant, ctl, st), st


@pytest.mark.parametrize("target", TARGETS)
@pytest.mark.parametrize("sigma", [0.1, 0.5])
def test_a_noisy_run_at_rest_converges_within_a_bounded_time(target, sigma):
    """Started at the goal with noise, every seed converges, and soon: measured, frame 24 (the first frame with a
    full window of 25) on every seed of both targets at 0.1 and 0.5 px; W + 10 frames allow a few frames where a
    mark's windowed error is beyond 3 sigma_e (1.1 % per mark and frame)."""
    side, dist = TARGETS[target]
    for seed in range(8):
        r, _ = _rest_run(side, dist, sigma, seed)
        assert r.outcome is Outcome.CONVERGED, (seed, r.message)
        assert r.frame <= W + 10, (seed, r.frame)


def test_the_one_frame_rule_fails_at_rest_on_a_small_far_target_under_noise():
    """Why the rule is windowed and checks the pose the taught image implies: the one-frame rule against the true
    goal mostly times out at rest (measured: 5 of 6 seeds in 10 s, 20 of 20 in 20 s with other seeds, 0.5 px, the
    camera 19-44 mm from the goal along the directions the image barely sees); the windowed rule: 8 of 8 above."""
    side, dist = TARGETS["small_far"]
    outcomes = [_rest_run(side, dist, 0.5, seed, rule="one_frame", max_time_s=10.0)[0].outcome for seed in range(6)]
    assert outcomes.count(Outcome.TIMEOUT) >= 4, outcomes


@pytest.mark.parametrize("sigma", [0.1, 0.5])
def test_a_run_held_off_the_goal_does_not_converge(sigma):
    """Started where the image is the taught one shifted by T + 5 sigma_e px (T the threshold), IBVS regulating to
    that shifted image keeps it there: the run never counts as converged under the same noise (its windowed error is
    5 sigma_e beyond T: 3e-7 per frame)."""
    side, dist = TARGETS["paper_sized"]
    st0 = ServoSettings(np.zeros((4, 2)), np.eye(4), noise_px=sigma, teach_frames=N_TEACH)
    offset = st0.image_tolerance_px() + 5.0 * st0.window_sigma_px()
    for seed in range(3):
        r, st = _rest_run(side, dist, sigma, seed, s_ref_offset_px=offset, max_time_s=10.0)
        assert r.outcome is Outcome.TIMEOUT, (seed, r.message)
        # the camera did settle there: the last second's mean error is the offset (within 4 sigma_e)
        e = np.mean(r.record["s"][-W:] - st.s_goal, axis=0)
        assert np.abs(np.linalg.norm(e, axis=1) - offset).max() < 4.0 * st.window_sigma_px() + 0.05


def test_the_threshold_is_the_absolute_one_without_noise_and_grows_with_noise():
    st = ServoSettings(np.zeros((4, 2)), np.eye(4))
    assert st.image_tolerance_px() == st.tol_px == 0.5
    # 0.5 px: sigma_e = 0.5 sqrt(2 / 25) = 0.141 px, 3 sigma_e = 0.42 px < 0.5 px: the absolute threshold holds
    assert ServoSettings(np.zeros((4, 2)), np.eye(4), noise_px=0.5, teach_frames=25).image_tolerance_px() == 0.5
    big = ServoSettings(np.zeros((4, 2)), np.eye(4), noise_px=2.0, teach_frames=25)
    assert big.image_tolerance_px() == pytest.approx(NOISE_BAND_SIGMAS * 2.0 * math.sqrt(2 / 25))


def test_teach_view_averages_noisy_frames_and_keeps_an_exact_image():
    gMo = make_pose(np.eye(3), [0.0, 0.0, 0.4])
    oP = square_target(0.15)
    exact, _ = project_model(np.eye(4), gMo, oP, INTR.K)
    plant = ProjectionPlant(oP, gMo, INTR, np.eye(4), dt=DT)
    t = teach_view(lambda: plant.observe().features, 25)
    assert t.frames == 2 and t.noise_px == 0.0 and np.array_equal(t.s_goal, plant.observe().features)
    errs, sig = [], []
    for seed in range(40):
        noisy = ProjectionPlant(oP, gMo, INTR, np.eye(4), dt=DT, noise_px=0.5, rng=np.random.default_rng(seed))
        t = teach_view(lambda p=noisy: p.observe().features, 25)
        errs.append(t.s_goal - exact)
        sig.append(t.noise_px)
    # the mean's per-coordinate error is sigma / sqrt(25) = 0.1 px (measured over 320 coordinates: 0.099)
    assert np.std(errs) == pytest.approx(0.1, rel=0.15)
    # the pooled estimate (192 degrees of freedom: 5 % relative spread) finds the declared 0.5 px
    assert np.mean(sig) == pytest.approx(0.5, rel=0.03) and np.min(sig) > 0.4 and np.max(sig) < 0.6


def test_view_information_predicts_the_image_motion_of_a_small_pose_error():
    """``e^T J^T J e`` against the exact projections of a camera moved by a small pose error (independent of the
    finite differences inside): agreement to 1e-3 relative at e ~ 1e-4 (second-order terms)."""
    gMo = make_pose(rotvec_to_matrix([0.3, -0.2, 0.1]), [0.02, -0.01, 0.5])
    oP = square_target(0.1)
    info = view_information(oP, INTR.K, gMo)
    s0, _ = project_model(np.eye(4), gMo, oP, INTR.K)
    rng = np.random.default_rng(3)
    for _ in range(5):
        e = 1e-4 * rng.normal(size=6)
        s1, _ = project_model(make_pose(rotvec_to_matrix(e[3:]), e[:3]), gMo, oP, INTR.K)
        assert float(e @ info @ e) == pytest.approx(float(((s1 - s0) ** 2).sum()), rel=1e-3)


def test_bad_noise_settings_are_named():
    with pytest.raises(InvalidInputError, match="noise_px"):
        ServoSettings(np.zeros((4, 2)), np.eye(4), noise_px=-0.1)
    with pytest.raises(InvalidInputError, match="teach_frames"):
        ServoSettings(np.zeros((4, 2)), np.eye(4), teach_frames=0)
    with pytest.raises(InvalidInputError, match="view_information"):
        ServoSettings(np.zeros((4, 2)), np.eye(4), view_information=np.eye(3))
    with pytest.raises(InvalidInputError, match="teach_frames"):
        teach_view(lambda: np.zeros((4, 2)), 0)
    with pytest.raises(InvalidInputError, match="teach by showing"):
        teach_view(iter([np.zeros((4, 2)), np.full((4, 2), np.nan)]).__next__, 5)
    with pytest.raises(ConfigError, match="teach_frames"):
        from vsplan.config import validate_model

        validate_model(ServoConfig, {"teach_frames": 0}, "test")


def test_rendered_teach_by_showing_measures_the_centroid_noise_and_keeps_a_noise_free_image():
    """On the PyBullet gantry (320x240): noise-free, two identical frames are measured and the desired image is the
    one-frame capture exactly; with 0.3 px of centroid noise, 25 frames are averaged and the pooled estimate finds
    the noise (measured 0.28 px on a broad_targets trial; 192 degrees of freedom: ~5 % spread)."""
    from vsplan.sim.bullet_plant import NoiseSettings
    from vsplan.sim.scene import build_paper_scene
    from vsplan.sim.views import capture_views

    with build_paper_scene(
        320, 240, robot="gantry", translation=[0.01, -0.01, 0.02], thetau_deg=[2.0, -2.0, 5.0]
    ) as sc:
        once = capture_views(sc, keep_images=False)
        taught = capture_views(sc, keep_images=False, teach_frames=25)
        assert taught.teach_frames == 2 and taught.goal_noise_px == 0.0
        np.testing.assert_array_equal(taught.s_goal, once.s_goal)
        noisy = capture_views(sc, NoiseSettings(feature_std_px=0.3), np.random.default_rng(0), keep_images=False,
                              teach_frames=25)  # fmt: skip
        assert noisy.teach_frames == 25 and noisy.goal_noise_px == pytest.approx(0.3, rel=0.15)
        # the mean is within 4 standard deviations of the mean (0.3 / 5 = 0.06 px) of the noise-free image
        assert np.abs(noisy.s_goal - once.s_goal).max() < 4 * 0.06
