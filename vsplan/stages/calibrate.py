"""Stage ``calibrate``: intrinsics and hand-eye from rendered chessboard views, then the injected errors.

Reads: the config. Writes: ``calibrate.mcap`` with ``/calibrate/camera/image`` (every calibration view, one
second apart from t = 0: the start of the run's timeline), ``/calibrate/tf`` (world -> flange -> camera,
world -> board, per view), ``/calibrate/camera/calibration`` (the intrinsics the later stages use) and
``/calibrate/result`` (``vsplan.Calibration``: true, estimated, used values) at the end of the stage.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vsplan._types import Array
from vsplan.config import ExperimentConfig, config_to_dict
from vsplan.errors import CalibrationError, StageInputError
from vsplan.estimates import estimated_intrinsics, hand_eye_error, intrinsics_factors, random_unit_vector
from vsplan.geometry import inv_pose, make_pose, pose_error
from vsplan.logging import (
    CALIBRATION,
    CAMERA_CALIBRATION,
    COMPRESSED_IMAGE,
    FRAME_TRANSFORMS,
    McapLogWriter,
    camera_calibration_msg,
    compressed_image_msg,
    frame_transforms_msg,
    read_mcap,
    record_msg,
)
from vsplan.stages import records  # noqa: F401  (declares the record schemas)
from vsplan.stages import topics as tp
from vsplan.stages.common import input_log, prepare_output, scene_from_config, stage_seed
from vsplan.stages.timeline import CALIBRATION_VIEW_PERIOD_S, TIMELINE_METADATA, stage_start_s, timeline_metadata
from vsplan.vision.calibration import (
    calibrate_hand_eye,
    calibrate_intrinsics,
    chessboard_points,
    detect_chessboard,
    intrinsics_error,
)


@dataclass(frozen=True)
class Calibration:
    """What ``plan`` and ``servo`` use, read back from ``calibrate.mcap``.

    Attributes
    ----------
    K_used : ndarray, shape (3, 3)
        Estimated intrinsics with the injected error (px).
    eMc_used : ndarray, shape (4, 4)
        Estimated hand-eye transform (m).
    d_star_hat : float
        Estimate of d* (m), with the injected error.
    K_true : ndarray, shape (3, 3)
    """

    K_used: Array
    eMc_used: Array
    d_star_hat: float
    K_true: Array


def inject_errors(cfg: ExperimentConfig, K_est: Array, eMc_est: Array) -> tuple[Array, Array]:
    """``(K_used, eMc_used)``: the estimates with the ``[calibrate]`` errors (:mod:`vsplan.estimates`).

    The random parts (the signs of ``intrinsics_model = "independent"``, the hand-eye error's direction and
    axis) are drawn from their own generator, spawned from the calibrate stage's seed: the capture's stream is
    unchanged, and with no error the estimates are returned as they are.
    """
    cc = cfg.calibrate
    rng = np.random.default_rng(stage_seed(cfg, "calibrate").spawn(1)[0])
    K_used = estimated_intrinsics(K_est, intrinsics_factors(cc.intrinsics_error, cc.intrinsics_model, rng))
    direction, axis = random_unit_vector(rng), random_unit_vector(rng)
    if cc.hand_eye_translation_mm == 0 and cc.hand_eye_rotation_deg == 0:
        return K_used, eMc_est
    return K_used, eMc_est @ hand_eye_error(cc.hand_eye_translation_mm, cc.hand_eye_rotation_deg, direction, axis)


def _log_views(
    log: McapLogWriter, views: list, t0: float, eMc_true: Array, board_pose: Array | None, quality: int
) -> None:
    """The calibration views' images and frames (world, flange, camera, board), one per view period."""
    for i, (wMe, _wMc, _corners, image) in enumerate(views):
        t = t0 + i * CALIBRATION_VIEW_PERIOD_S
        log.write(tp.CALIBRATE["image"], COMPRESSED_IMAGE, t, compressed_image_msg(t, "camera", image, quality=quality))
        frames = [("world", "flange", wMe), ("flange", "camera", eMc_true), ("world", "board", board_pose)]
        log.write(tp.CALIBRATE["tf"], FRAME_TRANSFORMS, t, frame_transforms_msg(t, frames))


def run_calibrate(
    cfg: ExperimentConfig,
    run_dir: Path,
    *,
    force: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> dict:
    """Run the calibration stage and write ``calibrate.mcap``.

    Returns
    -------
    dict
        The ``vsplan.Calibration`` record's values.
    """
    out = prepare_output(run_dir, "calibrate", force)
    t0 = stage_start_s(run_dir, "calibrate")
    rng = np.random.default_rng(stage_seed(cfg, "calibrate"))
    cc = cfg.calibrate
    scene = scene_from_config(cfg)
    try:
        K_true = scene.intrinsics.K
        eMc_true = scene.eMc
        views: list[tuple[Array, Array, Array | None, Array]] = []  # (wMe, wMc, corners, image)
        board_pose = None
        with McapLogWriter(
            out,
            stage="calibrate",
            config=config_to_dict(cfg),
            seed=cfg.seed,
            overwrite=force,
            flush_interval_s=cfg.logging.flush_interval_s,
        ) as log:
            if cc.source == "estimate":
                views, board_pose = _capture_views(scene, cfg, rng, progress)
                obj = chessboard_points(cc.pattern_cols, cc.pattern_rows, cc.square_m)
                detected = [v for v in views if v[2] is not None]
                try:
                    est = calibrate_intrinsics(obj, [v[2] for v in detected], scene.intrinsics.image_size)
                    eMc_est = calibrate_hand_eye([v[0] for v in detected], est.cMb)
                except CalibrationError as err:
                    raise StageInputError(f"calibrate: {err}") from None
                K_est, rms = est.K, est.rms_px
                _log_views(log, views, t0, eMc_true, board_pose, cfg.logging.jpeg_quality)
            else:
                K_est, eMc_est, rms = K_true.copy(), eMc_true.copy(), 0.0
            K_used, eMc_used = inject_errors(cfg, K_est, eMc_est)
            d_true = float(cfg.scene.goal_distance_m)
            d_hat = d_true * (1.0 + cc.d_star_error)
            he_t, he_r = pose_error(eMc_est, eMc_true)
            w, h = scene.intrinsics.image_size
            result = {
                "source": cc.source,
                "K_true": K_true,
                "K_estimated": K_est,
                "K_used": K_used,
                "rms_reprojection_px": rms,
                "intrinsics_estimation_error": list(intrinsics_error(K_est, K_true).values()),
                "injected_intrinsics_error": cc.intrinsics_error,
                "n_views": len(views),
                "n_detected": sum(v[2] is not None for v in views),
                "eMc_true": eMc_true,
                "eMc_estimated": eMc_est,
                "eMc_used": eMc_used,
                "hand_eye_error_mm": he_t * 1e3,
                "hand_eye_error_deg": float(np.degrees(he_r)),
                "d_star_true_m": d_true,
                "d_star_hat_m": d_hat,
                "injected_d_star_error": cc.d_star_error,
                "intrinsics_model": cc.intrinsics_model,
                "injected_hand_eye_translation_mm": cc.hand_eye_translation_mm,
                "injected_hand_eye_rotation_deg": cc.hand_eye_rotation_deg,
            }
            t_end = t0 + max(len(views) - 1, 0) * CALIBRATION_VIEW_PERIOD_S  # the result comes with the last view
            log.write(
                tp.CALIBRATE["calibration"],
                CAMERA_CALIBRATION,
                t_end,
                camera_calibration_msg(t_end, "camera", K_used, w, h),
            )
            log.write(tp.CALIBRATION_RESULT, CALIBRATION, t_end, record_msg(CALIBRATION, t_end, result))
            log.add_metadata(TIMELINE_METADATA, timeline_metadata(t0, t_end + CALIBRATION_VIEW_PERIOD_S))
    finally:
        scene.close()
    return result


def _capture_views(scene, cfg: ExperimentConfig, rng: np.random.Generator, progress) -> tuple[list, Array]:
    """Render the chessboard from ``calibrate.n_poses`` reachable robot poses (target hidden)."""
    from vsplan.sim.chessboard import Chessboard, calibration_views
    from vsplan.sim.robots import UnreachablePoseError

    cc = cfg.calibrate
    # The board lies face up where the target is; the target is removed for the calibration.
    wMo = scene.wMo
    scene.target.remove()
    board_centre = np.array([(cc.pattern_cols - 1) * cc.square_m / 2, (cc.pattern_rows - 1) * cc.square_m / 2, 0.0])
    wMb = make_pose(wMo[:3, :3], wMo[:3, 3] - wMo[:3, :3] @ board_centre)
    board = Chessboard(scene.world, cc.pattern_cols, cc.pattern_rows, cc.square_m, wMb)
    plant = scene.make_plant()
    eMc_inv = inv_pose(scene.eMc)
    views = []
    attempts = 0
    q_prev = scene.q_goal
    if progress is not None:
        progress(0, cc.n_poses)
    while len(views) < cc.n_poses:
        attempts += 1
        if attempts > 20 * cc.n_poses:
            raise StageInputError(
                f"calibrate: only {len(views)} of {cc.n_poses} calibration views are reachable by the robot"
            )
        wMc = calibration_views(board, 1, rng)[0]
        try:
            q = scene.robot.solve_ik(wMc @ eMc_inv, q0=q_prev)
        except UnreachablePoseError:
            continue
        scene.robot.set_joint_positions(q)
        q_prev = q
        wMe = scene.robot.flange_pose()
        image = plant.render(wMe @ scene.eMc)
        corners = detect_chessboard(image, cc.pattern_cols, cc.pattern_rows)
        views.append((wMe, wMe @ scene.eMc, corners, image))
        if progress is not None:
            progress(len(views), cc.n_poses)
    board.remove()
    return views, wMb


def load_calibration(run_dir: Path) -> Calibration:
    """The calibration the later stages use, from ``run_dir/calibrate.mcap`` (checked)."""
    path = input_log(run_dir, "calibrate")
    log = read_mcap(path, topics=[tp.CALIBRATION_RESULT])
    msgs = log.topics.get(tp.CALIBRATION_RESULT, [])
    if not msgs:
        raise StageInputError(f"{path}: no {tp.CALIBRATION_RESULT} message")
    rec = msgs[-1][1]
    return Calibration(
        K_used=np.asarray(rec["K_used"], dtype=float).reshape(3, 3),
        eMc_used=np.asarray(rec["eMc_used"], dtype=float).reshape(4, 4),
        d_star_hat=float(rec["d_star_hat_m"]),
        K_true=np.asarray(rec["K_true"], dtype=float).reshape(3, 3),
    )
