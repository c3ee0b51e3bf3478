"""The initial image the planners are given, measured at rest as the mean of frames (vsplan.teach.measure_at_rest).

The scenes are two of ``configs/sweeps/broad_targets_noise.toml`` (the sweep's fixed displacement; target poses
copied here so the test does not move with the sweep): trial 217, a 55.7 mm square whose initial view is 0.26 deg
from edge-on, and trial 34, a 100.9 mm square tilted 35 deg.
"""

import numpy as np
import pytest

from vsplan.camera import Intrinsics
from vsplan.cases import square_target
from vsplan.config import ConfigError, ServoConfig, validate_model
from vsplan.control.plane_normal import normal_candidates
from vsplan.errors import InvalidInputError
from vsplan.geometry import inv_pose, make_pose, rotvec_to_matrix
from vsplan.planning.known import estimate_pose
from vsplan.servo.projection import ProjectionPlant, project_model
from vsplan.teach import measure_at_rest

INTR = Intrinsics(800.0, 800.0, 320.0, 240.0, 640, 480)
F = ServoConfig().initial_frames
#: The sweep's displacement gMi: u theta (28, 78, 147) deg, t = -(300, 550, 120) mm.
G_M_I = make_pose(rotvec_to_matrix(np.radians([28.0, 78.0, 147.0])), [-0.3, -0.55, -0.12])
SCENES = {  # trial: (side m, gMo)
    217: (0.05567, make_pose(rotvec_to_matrix([0.73866, -0.13426, -0.21941]), [-0.07135, 0.027, 0.46047])),
    34: (0.10086, make_pose(rotvec_to_matrix([-0.65211, -0.67501, 2.94641]), [0.05506, 0.0091, 0.42565])),
}


def _initial(trial: int, sigma: float, seed: int, frames: int) -> np.ndarray:
    side, gMo = SCENES[trial]
    plant = ProjectionPlant(square_target(side), gMo, INTR, G_M_I, dt=0.04, noise_px=sigma,
                            rng=np.random.default_rng(seed) if sigma > 0 else None)  # fmt: skip
    return measure_at_rest(lambda: plant.observe().features, frames)


def test_the_initial_image_is_the_mean_of_the_frames_and_exact_without_noise():
    side, gMo = SCENES[34]
    exact, _ = project_model(G_M_I, gMo, square_target(side), INTR.K)
    assert F == 25
    np.testing.assert_array_equal(_initial(34, 0.0, 0, F), _initial(34, 0.0, 0, 1))  # the one frame, bit for bit
    np.testing.assert_allclose(_initial(34, 0.0, 0, F), exact, rtol=0, atol=1e-9)
    errs = np.array([_initial(34, 0.5, seed, F) - exact for seed in range(40)])
    # the mean's per-coordinate error is sigma / sqrt(25) = 0.1 px (measured over 320 coordinates: 0.100)
    assert np.std(errs) == pytest.approx(0.1, rel=0.15)


def test_an_averaged_nearly_edge_on_initial_image_gives_a_closer_pose_in_front_of_the_camera():
    """Trial 217's initial view, 0.26 deg from edge-on, at 0.5 px: one frame reverses the winding of the marks'
    image on half the seeds, and both IPPE poses of such a frame lie behind the camera; ``estimate_pose`` then
    takes their in-front twin, so no pose is behind it from one frame or from the mean (100 seeds). The mean of
    25 frames puts the pose closer to the truth: median translation error 1.36 mm against 5.52 mm from one frame
    (4.1x; sqrt(25) = 5 for an error linear in the noise), bounded at 0.4x."""
    side, gMo = SCENES[217]
    oP = square_target(side)
    iMo = inv_pose(G_M_I) @ gMo
    grazing = np.degrees(np.arccos(abs(iMo[:3, 2] @ iMo[:3, 3]) / np.linalg.norm(iMo[:3, 3])))
    assert 89.5 < grazing < 90.0

    def poses(frames: int) -> tuple[int, float]:
        behind, err = 0, []
        for seed in range(100):
            M = estimate_pose(oP, _initial(217, 0.5, seed, frames), INTR.K)
            behind += int(np.any((oP @ M[:3, :3].T + M[:3, 3])[:, 2] <= 0))
            err.append(np.linalg.norm((inv_pose(iMo) @ M)[:3, 3]))
        return behind, float(np.median(err))

    (behind_1, err_1), (behind_f, err_f) = poses(1), poses(F)
    assert behind_1 == 0 and behind_f == 0
    assert err_f < 0.4 * err_1


def test_an_averaged_initial_image_gives_the_planar_planner_the_plane_normal():
    """Trial 34 at 0.3 px: the decomposition's candidate closest to the true normal (Eq. 7) is off by a median
    13.6 deg from one frame and 2.6 deg from the mean of 25 (100 seeds; the error is linear in the noise: 5.2x)."""
    side, gMo = SCENES[34]
    s_goal, _ = project_model(np.eye(4), gMo, square_target(side), INTR.K)
    n_true = gMo[:3, 2] * np.sign(gMo[:3, 2] @ gMo[:3, 3])

    def median_error_deg(frames: int) -> float:
        errs = []
        for seed in range(100):
            ns = normal_candidates(_initial(34, 0.3, seed, frames), s_goal, INTR.K)
            errs.append(np.degrees(np.arccos(np.clip(np.max(ns @ n_true), -1.0, 1.0))))
        return float(np.median(errs))

    one, mean = median_error_deg(1), median_error_deg(F)
    assert mean < 5.0
    assert one > 3.0 * mean


def test_bad_initial_frames_are_named():
    with pytest.raises(InvalidInputError, match="initial_frames"):
        measure_at_rest(lambda: np.zeros((4, 2)), 0)
    with pytest.raises(InvalidInputError, match="initial image"):
        measure_at_rest(iter([np.zeros((4, 2)), np.full((4, 2), np.nan)]).__next__, 5)
    with pytest.raises(ConfigError, match="initial_frames"):
        validate_model(ServoConfig, {"initial_frames": 0}, "test")


def test_rendered_initial_image_is_averaged_and_exact_without_noise():
    """On the PyBullet gantry (320x240): noise-free the averaged capture is the one-frame capture bit for bit; with
    0.3 px of centroid noise the mean of 25 frames is within 4 of its standard deviations (0.06 px) of it."""
    from vsplan.sim.bullet_plant import NoiseSettings
    from vsplan.sim.scene import build_paper_scene
    from vsplan.sim.views import capture_views

    with build_paper_scene(
        320, 240, robot="gantry", translation=[0.01, -0.01, 0.02], thetau_deg=[2.0, -2.0, 5.0]
    ) as sc:
        once = capture_views(sc, keep_images=False)
        averaged = capture_views(sc, keep_images=False, initial_frames=25)
        np.testing.assert_array_equal(averaged.s_init, once.s_init)
        noisy = capture_views(sc, NoiseSettings(feature_std_px=0.3), np.random.default_rng(0), keep_images=False,
                              initial_frames=25)  # fmt: skip
        assert np.abs(noisy.s_init - once.s_init).max() < 4 * 0.06
        one = capture_views(sc, NoiseSettings(feature_std_px=0.3), np.random.default_rng(0), keep_images=False)
        assert np.abs(one.s_init - once.s_init).max() > 4 * 0.06  # one frame is not (0.3 px per coordinate)
