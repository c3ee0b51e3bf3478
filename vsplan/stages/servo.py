"""Stage ``servo``: the closed loop on the PyBullet eye-in-hand robot, every frame logged as it happens.

Reads: the config, ``calibrate.mcap`` (K-hat, eMc-hat, d*-hat) and ``plan.mcap`` (the measured initial and
desired features and the planned path). Writes: ``servo.mcap`` with, per control frame at simulated time
``k dt``: ``/servo/state`` (``vsplan.ServoState``), ``/camera/features`` (measured, planned, desired points),
``/camera/image`` (every ``logging.image_every`` frames), ``/tf`` (world -> flange -> camera, world -> target);
``/camera/calibration`` at ``t = 0`` and ``/servo/outcome`` at the end. Messages are streamed, and chunks
closed at least every ``logging.flush_interval_s`` of simulated time, so a killed run keeps its log.

Faults (``[faults]``): ``pixel_noise_px`` is the plant's centroid noise; dropped frames, latency and the
occlusion of a mark are injected by :class:`vsplan.servo.faults.FaultyPlant` around the plant (the
occlusion is physical: a dark disk over the mark in the rendered scene,
:class:`vsplan.sim.target.MarkOccluder`). The noise and the drops draw from two generators spawned from
the stage's seed. When a fault is on, a ``vsplan.faults`` metadata record lists the settings, the
dropped and the occluded frames.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from vsplan.camera import image_margin, project_points
from vsplan.config import ExperimentConfig, config_to_dict
from vsplan.experiment import run_experiment
from vsplan.geometry import inv_pose, transform_points
from vsplan.logging import (
    CAMERA_CALIBRATION,
    COMPRESSED_IMAGE,
    FRAME_TRANSFORMS,
    IMAGE_ANNOTATIONS,
    SERVO_OUTCOME,
    SERVO_STATE,
    McapLogWriter,
    camera_calibration_msg,
    compressed_image_msg,
    frame_transforms_msg,
    image_annotations_msg,
    record_msg,
)
from vsplan.methods import experiment_method
from vsplan.plant import Plant
from vsplan.servo.faults import FaultSettings, FaultyPlant
from vsplan.servo.loop import ServoResult
from vsplan.sim.plant import NoiseSettings
from vsplan.sim.views import CapturedViews, check_views
from vsplan.stages.calibrate import load_calibration
from vsplan.stages.common import StageInputError, prepare_output, scene_errors, scene_from_config, stage_seed
from vsplan.stages.plan import load_plan


def fault_settings(cfg: ExperimentConfig) -> FaultSettings:
    """The :class:`FaultSettings` of the ``[faults]`` section (pixel noise is the plant's, not here)."""
    return FaultSettings.from_config(cfg.faults)


def run_servo_stage(
    cfg: ExperimentConfig,
    run_dir: Path,
    *,
    force: bool = False,
    progress: Callable[[int, int | None], None] | None = None,
) -> ServoResult:
    """Run the servo stage and write ``servo.mcap``; returns the :class:`ServoResult`."""
    calib = load_calibration(run_dir)
    planin = load_plan(run_dir)
    if cfg.plan.method != planin.method:
        raise StageInputError(
            f"{run_dir / 'plan.mcap'}: was planned with method {planin.method!r} but the config says "
            f"plan.method = {cfg.plan.method!r}; re-run `vsplan plan`"
        )
    out = prepare_output(run_dir, "servo", force)
    seed = stage_seed(cfg, "servo")
    rng = np.random.default_rng(seed)
    faults = fault_settings(cfg)
    fault_rng = np.random.default_rng(seed.spawn(1)[0])
    noise = NoiseSettings(feature_std_px=cfg.faults.pixel_noise_px) if cfg.faults.pixel_noise_px > 0 else None
    every = cfg.logging.image_every
    dt = cfg.servo.dt
    total = int(math.ceil(cfg.servo.max_time_s / dt)) if cfg.servo.max_time_s is not None else None
    scene = scene_from_config(cfg)
    try:
        with scene_errors(cfg):  # refuse a target not seen by both cameras before the log is opened
            check_views(scene)
    except BaseException:
        scene.close()
        raise
    wrapped: list[FaultyPlant] = []

    def wrap_plant(plant: Plant) -> Plant:
        from vsplan.sim.target import MarkOccluder

        occluder = MarkOccluder(scene.target) if faults.occludes else None
        wrapped.append(FaultyPlant(plant, faults, rng=fault_rng, occluder=occluder))
        return wrapped[-1]

    try:
        K_true = scene.intrinsics.K
        size = scene.intrinsics.image_size
        wMo, oP, eMc_true = scene.wMo, scene.oP, scene.eMc
        views = CapturedViews(s_goal=planin.s_goal, s_init=planin.s_init, image_goal=None, image_init=None)
        t_wall = time.perf_counter()
        with McapLogWriter(
            out, stage="servo", config=config_to_dict(cfg), seed=cfg.seed, overwrite=force,
            flush_interval_s=cfg.logging.flush_interval_s,
        ) as log:
            log.write("/camera/calibration", CAMERA_CALIBRATION, 0.0,
                      camera_calibration_msg(0.0, "camera", calib.K_used, *size))

            def on_frame(frame: dict[str, Any], info: dict[str, Any], image: Any) -> None:
                k = int(frame["k"])
                t = float(frame["t"])
                wMc = frame["wMc"]
                cP = transform_points(inv_pose(wMc) @ wMo, oP)
                p_true, Z = project_points(cP, K_true)
                proj_margin = float(np.where(Z > 0, image_margin(p_true, size), -np.inf).min())
                q = frame["joint_positions"]
                qd = frame["joint_velocities"]
                rec = {
                    "k": k, "s": frame["s"], "s_star": frame["s_star"], "error_px": frame["error_px"],
                    "tracking_error_px": frame["tracking_error_px"], "twist": frame["twist"],
                    "joint_positions": [] if q is None else q, "joint_velocities": [] if qd is None else qd,
                    "wMc": wMc, "translation_error_mm": 1e3 * frame["translation_error_m"],
                    "rotation_error_deg": math.degrees(frame["rotation_error_rad"]),
                    "margin_px": frame["margin_px"], "projected_margin_px": proj_margin,
                    "distance_m": frame["distance_m"], "lost": bool(frame["lost"]),
                    "lambda": float(info.get("lambda", math.nan)), "phase": str(info.get("phase", "")),
                }  # fmt: skip
                log.write("/servo/state", SERVO_STATE, t, record_msg(SERVO_STATE, t, rec))
                log.write("/camera/features", IMAGE_ANNOTATIONS, t, image_annotations_msg(
                    t, {"measured": frame["s"], "planned": frame["s_star"], "desired": planin.s_goal}))
                log.write("/tf", FRAME_TRANSFORMS, t, frame_transforms_msg(t, [
                    ("world", "flange", wMc @ inv_pose(eMc_true)), ("flange", "camera", eMc_true),
                    ("world", "target", wMo),
                ]))
                if every and image is not None and k % every == 0:
                    log.write("/camera/image", COMPRESSED_IMAGE, t,
                              compressed_image_msg(t, "camera", image, quality=cfg.logging.jpeg_quality))
                if progress is not None:
                    progress(k + 1, total)

            with scene_errors(cfg):
                result = run_experiment(
                    scene, experiment_method(cfg.plan.method, cfg.servo.method), planin.plan, calib.K_used,
                    calib.d_star_hat, calib.eMc_used, cfg.servo, views=views, noise=noise,
                    rng=rng if noise is not None else None, on_frame=on_frame,
                    wrap_plant=wrap_plant if faults.enabled else None, frame_images=every > 0,
                )
            if wrapped:
                flog = wrapped[0].log
                log.add_metadata("vsplan.faults", {
                    "drop_fraction": repr(faults.drop_fraction), "latency_frames": str(faults.latency_frames),
                    "occlusion": faults.describe_occlusion() if faults.occludes else "",
                    "dropped_frames": json.dumps(flog.dropped), "occluded_frames": json.dumps(flog.occluded),
                    "frames": str(flog.frames),
                })  # fmt: skip
            wall = time.perf_counter() - t_wall
            m = result.metrics
            t_end = result.frame * dt
            log.write("/servo/outcome", SERVO_OUTCOME, t_end, record_msg(SERVO_OUTCOME, t_end, {
                "method": cfg.servo.method, "outcome": str(result.outcome), "converged": result.converged,
                "message": result.message, "frame": result.frame, "final_error_px": m.final_error_px,
                "final_translation_error_mm": m.final_translation_error_mm,
                "final_rotation_error_deg": m.final_rotation_error_deg,
                "max_tracking_error_px": m.max_tracking_error_px, "min_margin_px": m.min_margin_px,
                "max_distance_m": m.max_distance_m, "initial_distance_m": m.initial_distance_m,
                "max_joint_velocity": m.max_joint_velocity, "iterations": m.iterations, "sim_time_s": m.sim_time_s,
                "wall_time_s": wall, "rate_hz": cfg.servo.rate_hz,
            }))  # fmt: skip
    finally:
        scene.close()
    return result
