"""Pose of a known planar target from one image (the known-target planner's, sec. 2): points in front of the camera."""

from pathlib import Path

import cv2
import numpy as np

from vsplan.geometry import inv_pose, make_pose, rotvec_to_matrix
from vsplan.planning.known import estimate_pose
from vsplan.sweep.backends import make_backend
from vsplan.sweep.scenarios import STREAM_VIEWS, draw_scenario, trial_generator
from vsplan.sweep.sweep_config import load_sweep_config

SWEEPS = Path(__file__).resolve().parents[1] / "configs" / "sweeps"
K = np.array([[800.0, 0.0, 320.0], [0.0, 800.0, 240.0], [0.0, 0.0, 1.0]])


def _image(oP, cMo, K):
    cP = oP @ cMo[:3, :3].T + cMo[:3, 3]
    return cP[:, :2] / cP[:, 2:] @ K[:2, :2].T + K[:2, 2]


def _refined_solvers(oP, s, K):
    """The poses IPPE + LM give without the twin (the camera z of every point), for the premise."""
    _, rvecs, tvecs, _ = cv2.solvePnPGeneric(oP, s, K, None, flags=cv2.SOLVEPNP_IPPE)
    out = []
    for r, t in zip(rvecs, tvecs, strict=True):
        r, t = cv2.solvePnPRefineLM(oP, s, K, None, r.copy(), t.copy())
        out.append(oP @ cv2.Rodrigues(r)[0][2] + float(t[2, 0]))
    return out


def test_exact_images_give_the_pose_whichever_side_faces_the_camera():
    """The exact image of a plate whose plane misses the model origin, seen from its front or its back: the
    pose found is that pose."""
    n = np.array([0.3, -0.2, 0.93]) / np.linalg.norm([0.3, -0.2, 0.93])
    a = np.cross(n, [1.0, 0.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(n, a)
    oP = 0.2 * n + 0.04 * np.array([a + b, a - b, -a - b, -a + b])
    for rotvec in ([0.4, -1.2, 0.3], [2.9, 0.2, -0.1], [0.1, 3.0, 0.5]):
        cMo = make_pose(rotvec_to_matrix(rotvec), [0.02, -0.01, 0.5])
        M = estimate_pose(oP, _image(oP, cMo, K), K)
        assert np.all(oP @ M[2, :3] + M[2, 3] > 0)
        np.testing.assert_allclose(M, cMo, atol=1e-9)  # measured 1e-15


def _one_frame_initial_view(cfg, sc):
    """The trial's initial image as one noisy frame, drawn where the view stream has it after the desired image's
    ``servo.teach_frames`` frames (the views before the initial one was averaged too)."""
    rng = trial_generator(cfg.seed, sc.trial, STREAM_VIEWS)
    backend = make_backend(cfg, sc)
    goal = backend._raw_plant(np.eye(4), rng)
    for _ in range(cfg.servo.teach_frames):
        goal.observe()
    return backend._raw_plant(sc.gMi, rng).observe().features


def test_a_noisy_edge_on_view_gives_an_in_front_pose_near_the_truth():
    """broad_targets_noise trials 217, 505, 714, the initial image one noisy frame: the initial camera sees the
    56-67 mm plate 0.2-0.5 deg from edge-on at 0.7-0.9 m, and the 0.34-0.50 px of noise flips the
    quadrilateral's orientation: both IPPE solutions, refined, put every point behind the camera (the planner
    refused these scenes with ``point_behind_camera``). The pose found is in front, fits the image to about the
    noise (measured max reprojection error 0.16-0.39 px) and lies within 1 deg / 8 mm of the true one (measured
    0.64-0.97 deg, 3.8-7.4 mm)."""
    cfg = load_sweep_config(SWEEPS / "broad_targets_noise.toml", {"methods": ["planned_known"]})
    for trial in (217, 505, 714):
        sc = draw_scenario(cfg, trial)
        s_init = _one_frame_initial_view(cfg, sc)
        oP = sc.model_points
        assert all(np.all(Z < 0) for Z in _refined_solvers(oP, s_init, sc.K_hat)), trial  # the premise
        M = estimate_pose(oP, s_init, sc.K_hat)
        assert np.all(oP @ M[2, :3] + M[2, 3] > 0), trial
        assert np.abs(_image(oP, M, sc.K_hat) - s_init).max() < 2.0 * sc.noise_px, trial
        iMo = inv_pose(sc.gMi) @ sc.gMo
        dR = np.degrees(np.linalg.norm(cv2.Rodrigues(M[:3, :3] @ iMo[:3, :3].T)[0]))
        assert dR < 1.0 and np.linalg.norm(M[:3, 3] - iMo[:3, 3]) < 8e-3, (trial, dR)


def test_the_known_target_method_converges_on_the_noisy_edge_on_views():
    """The same scenes through the whole trial (views the mean of 25 frames at rest; plan, track, converge), exact
    and +20 % calibration: measured converged on all six."""
    from vsplan.sweep.trial import run_trial

    for study in ("broad_targets_noise.toml", "broad_targets_noise_20pct.toml"):
        cfg = load_sweep_config(SWEEPS / study, {"methods": ["planned_known"]})
        for trial in (217, 505, 714):
            row = run_trial(cfg, trial)[0]
            assert row["outcome"] == "converged", (study, trial, row["message"])
