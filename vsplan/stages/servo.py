"""Stage ``servo``: the closed loop on the PyBullet eye-in-hand robot, every frame logged as it happens.

Reads: the config, ``calibrate.mcap`` (K-hat, eMc-hat, d*-hat) and ``plan.mcap`` (the measured initial and
desired features and the planned path). Writes: ``servo.mcap``, starting at ``t0`` where ``plan.mcap`` ended
(:mod:`vsplan.stages.timeline`), with per control frame at ``t0 + k dt``: ``/servo/state``
(``vsplan.ServoState``), ``/servo/camera/features`` (measured, planned, desired points), ``/servo/camera/image``
(every ``logging.image_every`` frames), ``/servo/tf`` (world -> flange -> camera, world -> target),
``/servo/joint_states`` and ``/servo/scene`` (the robot's links, the followed path's new segment); at ``t0``
``/servo/camera/calibration`` and ``/servo/scene`` (target, camera frustum, planned path), and
``/servo/outcome`` at the end. Messages are streamed, and chunks closed at least every
``logging.flush_interval_s`` of simulated time, so a killed run keeps its log.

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
from vsplan.errors import StageInputError
from vsplan.experiment import run_experiment
from vsplan.geometry import inv_pose, transform_points
from vsplan.logging import (
    CAMERA_CALIBRATION,
    COMPRESSED_IMAGE,
    FRAME_TRANSFORMS,
    IMAGE_ANNOTATIONS,
    JOINT_STATES,
    SCENE_UPDATE,
    SERVO_OUTCOME,
    SERVO_STATE,
    McapLogWriter,
    camera_calibration_msg,
    compressed_image_msg,
    frame_transforms_msg,
    image_annotations_msg,
    joint_states_msg,
    record_msg,
)
from vsplan.methods import experiment_method
from vsplan.plant import Plant
from vsplan.servo.faults import FaultSettings, FaultyPlant
from vsplan.servo.loop import ServoResult
from vsplan.sim.bullet_plant import NoiseSettings
from vsplan.sim.sensor import SensorModel
from vsplan.sim.views import CapturedViews, centroid_noise, check_views
from vsplan.stages import scene3d
from vsplan.stages import topics as tp
from vsplan.stages.calibrate import load_calibration
from vsplan.stages.common import prepare_output, scene_errors, scene_from_config, stage_seed
from vsplan.stages.plan import load_plan
from vsplan.stages.plan_record import PlanInputs
from vsplan.stages.timeline import TIMELINE_METADATA, stage_start_s, timeline_metadata

#: Metadata record of servo.mcap with the sensor model's settings and the centroid noise it gives at rest.
SENSOR_METADATA = "vsplan.sensor"


def sensor_metadata(
    cfg: ExperimentConfig, scene: Any, sensor: SensorModel | None, rng: np.random.Generator
) -> dict[str, str] | None:
    """The :data:`SENSOR_METADATA` record: ``[sensor]``'s settings and the centroid noise measured at rest.

    The noise is measured at the initial pose over ``sensor.noise_frames`` frames
    (:func:`vsplan.sim.views.centroid_noise`, its own generator); ``centroid_noise_px`` is the per-mark
    ``(std u, std v)`` (px, JSON), ``centroid_noise_max_px`` the largest. None without a sensor model.
    """
    if sensor is None:
        return None
    rec = {"settings": json.dumps(cfg.sensor.model_dump(mode="json"))}
    if cfg.sensor.noise_frames >= 2:
        std = centroid_noise(scene, sensor, rng, cfg.sensor.noise_frames, servo=cfg.servo)
        rec["centroid_noise_px"] = json.dumps([[round(float(x), 5) for x in row] for row in std])
        rec["centroid_noise_max_px"] = repr(round(float(np.nanmax(std)), 5)) if np.isfinite(std).any() else "nan"
        rec["noise_frames"] = str(cfg.sensor.noise_frames)
    return rec


def fault_settings(cfg: ExperimentConfig) -> FaultSettings:
    """The :class:`FaultSettings` of the ``[faults]`` section (pixel noise is the plant's, not here)."""
    return FaultSettings.from_config(cfg.faults)


def _plan_views(planin: PlanInputs) -> CapturedViews:
    """The views the plan stage measured (``plan.mcap``): the initial and the taught desired image, the frames
    and noise it was taught over, and the noise-free goal view the pose criterion uses under noise."""
    return CapturedViews(s_goal=planin.s_goal, s_init=planin.s_init, image_goal=None, image_init=None,
                         goal_noise_px=planin.goal_noise_px, teach_frames=planin.teach_frames,
                         s_goal_ideal=planin.s_goal_noise_free)  # fmt: skip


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
    t0 = stage_start_s(run_dir, "servo")
    seed = stage_seed(cfg, "servo")
    rng = np.random.default_rng(seed)
    faults = fault_settings(cfg)
    fault_seq, sensor_seq, sensor_noise_seq = seed.spawn(3)  # the faults' child first, as before the sensor
    fault_rng = np.random.default_rng(fault_seq)
    sensor = SensorModel.from_config(cfg.sensor)
    noise = NoiseSettings(feature_std_px=cfg.faults.pixel_noise_px) if cfg.faults.pixel_noise_px > 0 else None
    every = cfg.logging.image_every
    total = int(math.ceil(cfg.servo.max_time_s / cfg.servo.dt)) if cfg.servo.max_time_s is not None else None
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
        views = _plan_views(planin)
        sensor_record = sensor_metadata(cfg, scene, sensor, np.random.default_rng(sensor_noise_seq))
        t_wall = time.perf_counter()
        with McapLogWriter(
            out,
            stage="servo",
            config=config_to_dict(cfg),
            seed=cfg.seed,
            overwrite=force,
            flush_interval_s=cfg.logging.flush_interval_s,
        ) as log:
            if sensor_record is not None:
                log.add_metadata(SENSOR_METADATA, sensor_record)
            _write_static(log, scene, calib.K_used, planin, t0)
            if progress is not None:
                progress(0, total)
            on_frame = _FrameLog(log, scene, cfg, planin.s_goal, t0, progress, total)
            with scene_errors(cfg):
                result = run_experiment(
                    scene,
                    experiment_method(cfg.plan.method, cfg.servo.method),
                    planin.plan,
                    calib.K_used,
                    calib.d_star_hat,
                    calib.eMc_used,
                    cfg.servo,
                    views=views,
                    noise=noise,
                    rng=rng if noise is not None else None,
                    on_frame=on_frame,
                    wrap_plant=wrap_plant if faults.enabled else None,
                    frame_images=every > 0,
                    roi=cfg.sim.roi,
                    sensor=sensor,
                    sensor_rng=np.random.default_rng(sensor_seq) if sensor is not None else None,
                )
            if wrapped:
                _write_fault_metadata(log, faults, wrapped[0])
            if result.events:
                log.add_metadata("vsplan.events", {"events": json.dumps(result.events, default=str),
                                                   "replans": str(len(result.events))})  # fmt: skip
            _write_outcome(log, cfg, result, t0, time.perf_counter() - t_wall)
    finally:
        scene.close()
    return result


def _write_static(log: McapLogWriter, scene: Any, K_used: Any, planin: Any, t0: float) -> None:
    """The records written once at the start: the intrinsics the controller uses and the static 3D scene
    (with the planned camera path in the world frame)."""
    size = scene.intrinsics.image_size
    log.write(tp.SERVO["calibration"], CAMERA_CALIBRATION, t0, camera_calibration_msg(t0, "camera", K_used, *size))
    planned_wMc = None if planin.plan is None else np.array([scene.wMc_goal @ M for M in planin.plan.gMk])
    log.write(tp.SERVO["scene"], SCENE_UPDATE, t0, scene3d.static_scene(t0, scene, scene.intrinsics.K, planned_wMc))


class _FrameLog:
    """``run_experiment``'s per-frame callback: one frame's state, annotations, transforms, joints, 3D scene
    and (every ``logging.image_every`` frames) image to the servo log, then the progress."""

    def __init__(
        self,
        log: McapLogWriter,
        scene: Any,
        cfg: ExperimentConfig,
        s_goal: Any,
        t0: float,
        progress: Callable[[int, int | None], None] | None,
        total: int | None,
    ) -> None:
        self.log, self.scene, self.cfg, self.s_goal, self.t0 = log, scene, cfg, s_goal, t0
        self.progress, self.total = progress, total
        self.last_position: list[Any] = []

    def __call__(self, frame: dict[str, Any], info: dict[str, Any], image: Any) -> None:
        log, scene = self.log, self.scene
        robot, client, eMc_true = scene.robot, scene.world.client, scene.eMc
        k = int(frame["k"])
        t = self.t0 + float(frame["t"])
        wMc = frame["wMc"]
        wMo = scene.target.wMo  # the target may move (fault target_move)
        # after this frame's command; on the frame where the loop stops (no command) the robot's state
        q = frame["joint_positions"] if frame["joint_positions"] is not None else robot.joint_positions()
        qd = frame["joint_velocities"]
        rec = self._state(frame, info, wMc, wMo, q, qd)
        log.write(tp.SERVO_STATE, SERVO_STATE, t, record_msg(SERVO_STATE, t, rec))
        log.write(
            tp.SERVO["features"],
            IMAGE_ANNOTATIONS,
            t,
            image_annotations_msg(t, {"measured": frame["s"], "planned": frame["s_star"], "desired": self.s_goal}),
        )
        log.write(
            tp.SERVO["tf"],
            FRAME_TRANSFORMS,
            t,
            frame_transforms_msg(
                t,
                [
                    ("world", "flange", wMc @ inv_pose(eMc_true)),
                    ("flange", "camera", eMc_true),
                    ("world", "target", wMo),
                ],
            ),
        )
        log.write(tp.SERVO_JOINTS, JOINT_STATES, t, joint_states_msg(t, robot.joint_names, q, qd))
        entities = [scene3d.robot_entity(t, scene3d.link_origins(client, robot.body, robot.base_pose), robot.name)]
        if self.last_position:  # the followed camera path grows by one segment per frame
            entities.append(scene3d.path_entity(t, f"followed_path/{k}", [self.last_position[0], wMc[:3, 3]], "green"))
        self.last_position[:] = [wMc[:3, 3].copy()]
        log.write(tp.SERVO["scene"], SCENE_UPDATE, t, scene3d.scene_update(entities))
        every = self.cfg.logging.image_every
        if every and image is not None and k % every == 0:
            log.write(
                tp.SERVO["image"],
                COMPRESSED_IMAGE,
                t,
                compressed_image_msg(t, "camera", image, quality=self.cfg.logging.jpeg_quality),
            )
        if self.progress is not None:
            self.progress(k + 1, self.total)

    def _state(self, frame: dict[str, Any], info: dict[str, Any], wMc: Any, wMo: Any, q: Any, qd: Any) -> dict:
        """The ``/servo/state`` record of one frame (the true marks' margin projected with the true camera)."""
        K_true, size = self.scene.intrinsics.K, self.scene.intrinsics.image_size
        cP = transform_points(inv_pose(wMc) @ wMo, self.scene.oP)
        p_true, Z = project_points(cP, K_true)
        proj_margin = float(np.where(Z > 0, image_margin(p_true, size), -np.inf).min())
        commanded = qd is not None
        return {
            "k": int(frame["k"]), "s": frame["s"], "s_star": frame["s_star"], "error_px": frame["error_px"],
            "tracking_error_px": frame["tracking_error_px"], "twist": frame["twist"],
            "joint_positions": q, "joint_velocities": np.full(len(q), np.nan) if qd is None else qd,
            "wMc": wMc, "translation_error_mm": 1e3 * frame["translation_error_m"],
            "rotation_error_deg": math.degrees(frame["rotation_error_rad"]),
            "margin_px": frame["margin_px"], "projected_margin_px": proj_margin,
            "distance_m": frame["distance_m"], "lost": bool(frame["lost"]),
            "velocity_saturated": bool(frame["velocity_saturated"]),
            "lambda": float(info.get("lambda", math.nan)), "commanded": commanded,
            "phase": str(info.get("phase", "")) if commanded else "stopped",
            "marks_used": [bool(x) for x in frame["marks_used"]],
        }  # fmt: skip


def _write_fault_metadata(log: McapLogWriter, faults: FaultSettings, plant: FaultyPlant) -> None:
    """The ``vsplan.faults`` metadata: the fault settings and the frames each fault hit."""
    flog = plant.log
    log.add_metadata("vsplan.faults", {
        "drop_fraction": repr(faults.drop_fraction), "latency_frames": str(faults.latency_frames),
        "occlusion": faults.describe_occlusion() if faults.occludes else "",
        "dropped_frames": json.dumps(flog.dropped), "occluded_frames": json.dumps(flog.occluded),
        "pushed_frames": json.dumps(flog.pushed), "target_moved_frame": json.dumps(flog.target_moved),
        "frames": str(flog.frames),
    })  # fmt: skip


def _write_outcome(log: McapLogWriter, cfg: ExperimentConfig, result: ServoResult, t0: float, wall: float) -> None:
    """The ``/servo/outcome`` record and the stage's timeline metadata (it ends one period after the last frame)."""
    m = result.metrics
    dt = cfg.servo.dt
    t_end = t0 + result.frame * dt
    log.write(tp.SERVO_OUTCOME, SERVO_OUTCOME, t_end, record_msg(SERVO_OUTCOME, t_end, {
        "method": cfg.servo.method, "outcome": str(result.outcome), "converged": result.converged,
        "message": result.message, "frame": result.frame, "final_error_px": m.final_error_px,
        "final_translation_error_mm": m.final_translation_error_mm,
        "final_rotation_error_deg": m.final_rotation_error_deg,
        "max_tracking_error_px": m.max_tracking_error_px, "min_margin_px": m.min_margin_px,
        "max_distance_m": m.max_distance_m, "initial_distance_m": m.initial_distance_m,
        "max_joint_velocity": m.max_joint_velocity, "iterations": m.iterations, "sim_time_s": m.sim_time_s,
        "wall_time_s": wall, "rate_hz": cfg.servo.rate_hz,
    }))  # fmt: skip
    log.add_metadata(TIMELINE_METADATA, timeline_metadata(t0, t_end + dt))
