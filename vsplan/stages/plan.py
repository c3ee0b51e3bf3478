"""Stage ``plan``: capture the initial and desired images in the simulator, extract the features, plan.

Reads: the config and ``calibrate.mcap`` (the intrinsics, hand-eye and d* estimates the planner uses).
Writes: ``plan.mcap``, starting at ``t0``, where ``calibrate.mcap`` ended (:mod:`vsplan.stages.timeline`), with
``/plan/camera/image`` (initial image), ``/plan/camera/desired_image``, ``/plan/camera/calibration``,
``/plan/tf`` and ``/plan/scene`` (target, planned camera path) at ``t0``, and the plan's record
(:mod:`vsplan.stages.plan_record`: ``/plan/result``, ``/plan/path``, per step ``k`` at ``t0 + k * plan_dt``
``/plan/features``, ``/plan/state``, ``/plan/camera/features``).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from vsplan._types import Array
from vsplan.config import ExperimentConfig, config_to_dict
from vsplan.geometry import inv_pose
from vsplan.logging import (
    CAMERA_CALIBRATION,
    COMPRESSED_IMAGE,
    FRAME_TRANSFORMS,
    SCENE_UPDATE,
    McapLogWriter,
    camera_calibration_msg,
    compressed_image_msg,
    frame_transforms_msg,
)
from vsplan.methods import Knowledge, experiment_method
from vsplan.methods import plan as plan_method
from vsplan.planning import PlanResult
from vsplan.planning.joint_limits import ArmPlanningModel, JointLimitSettings, planned_joints
from vsplan.sim.bullet_plant import NoiseSettings
from vsplan.sim.occluder import occluder_vertices
from vsplan.sim.sensor import SensorModel
from vsplan.sim.views import CapturedViews, capture_views
from vsplan.stages import scene3d
from vsplan.stages import topics as tp
from vsplan.stages.calibrate import load_calibration
from vsplan.stages.common import (
    input_log,
    occluder_specs,
    prepare_output,
    scene_errors,
    scene_from_config,
    stage_seed,
)
from vsplan.stages.plan_record import PlanInputs, read_plan, write_plan
from vsplan.stages.timeline import TIMELINE_METADATA, stage_start_s, timeline_metadata


def plan_dt_of(cfg: ExperimentConfig) -> float:
    """Time stamp spacing of the plan's per-step messages: ``servo.plan_dt_s`` or one control period.

    (With the default speed-based timing the servo re-times the path; the plan log is then indexed by step.)
    """
    return cfg.servo.plan_dt_s if cfg.servo.plan_dt_s is not None else 1.0 / cfg.servo.rate_hz


def _log_views(log: McapLogWriter, start: float, views, K_used: Array, size: tuple[int, int], frames: list,
               quality: int) -> None:  # fmt: skip
    """The plan's static records: the initial and desired images, the camera calibration and the frames."""
    log.write(tp.PLAN_INITIAL_IMAGE, COMPRESSED_IMAGE, start,
              compressed_image_msg(start, "camera", views.image_init, quality=quality))  # fmt: skip
    log.write(tp.PLAN_DESIRED_IMAGE, COMPRESSED_IMAGE, start,
              compressed_image_msg(start, "camera_goal", views.image_goal, quality=quality))  # fmt: skip
    log.write(tp.PLAN["calibration"], CAMERA_CALIBRATION, start, camera_calibration_msg(start, "camera", K_used, *size))
    log.write(tp.PLAN["tf"], FRAME_TRANSFORMS, start, frame_transforms_msg(start, frames))


def _capture(scene, cfg: ExperimentConfig) -> CapturedViews:
    """The desired and initial images measured through the run's camera (:func:`capture_views`): the sensor
    model and ``faults.pixel_noise_px`` as in the servo stage, the desired image taught over
    ``servo.teach_frames`` frames, the initial one the mean of ``servo.initial_frames``. Generators: the plan
    stage's seed (sensor) and its first child (pixel noise).
    """
    seed = stage_seed(cfg, "plan")
    sensor = SensorModel.from_config(cfg.sensor)
    px = cfg.faults.pixel_noise_px
    noise = NoiseSettings(feature_std_px=px) if px > 0 else None
    return capture_views(
        scene, noise, np.random.default_rng(seed.spawn(1)[0]) if noise is not None else None, cfg.servo,
        keep_images=True, teach_frames=cfg.servo.teach_frames, initial_frames=cfg.servo.initial_frames, sensor=sensor,
        sensor_rng=np.random.default_rng(seed) if sensor is not None else None,
    )  # fmt: skip


def run_plan(
    cfg: ExperimentConfig,
    run_dir: Path,
    *,
    force: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> PlanInputs:
    """Run the plan stage and write ``plan.mcap``; ``progress(k, steps)`` follows the writing of the path."""
    calib = load_calibration(run_dir)
    out = prepare_output(run_dir, "plan", force)
    start = stage_start_s(run_dir, "plan")
    pc = cfg.plan
    scene = scene_from_config(cfg)
    try:
        with scene_errors(cfg):  # named errors if a mark is behind a camera or outside an image
            views = _capture(scene, cfg)
        oP = scene.oP
        w, h = scene.intrinsics.image_size
        wMc_goal, wMo = scene.wMc_goal, scene.wMo
        wMc_init = scene.wMc_init
        chain, q_init = scene.robot.chain, scene.q_init
        target_entity = scene3d.target_entity(start, scene.target)  # plain data: usable once the scene is closed
        clearance_m = scene.target.clearance_m  # a disk's radius, a marker's quiet zone
    finally:
        scene.close()
    s_init, s_goal = views.s_init, views.s_goal
    # T-RA 2002: with a joint-limit gain the planner knows the robot (its joints at the initial image, the
    # hand-eye estimate) and keeps the joints inside their limits; without, the joints are only predicted below.
    joints = None
    if pc.joint_limit_gain > 0:
        joints = JointLimitSettings(chain, calib.eMc_used, q_init, gain=pc.joint_limit_gain,
                                    zone_fraction=pc.joint_limit_zone)  # fmt: skip
    t0 = time.perf_counter()
    plan: PlanResult | None = None
    if pc.method != "none":
        oX = [occluder_vertices(spec) for spec in occluder_specs(cfg)]
        gMo = inv_pose(wMc_goal) @ wMo  # the occluders' pose in the goal camera frame (planar planner)
        knowledge = Knowledge(calib.K_used, calib.d_star_hat, oP, (w, h), tuple(oX),
                              tuple(X @ gMo[:3, :3].T + gMo[:3, 3] for X in oX), joints=joints,
                              mark_radius_m=clearance_m)  # fmt: skip
        plan = plan_method(experiment_method(pc.method, "tracking"), knowledge, s_init, s_goal, pc)
    planning_time = time.perf_counter() - t0
    dt = plan_dt_of(cfg)
    q_plan = None
    if plan is not None and plan.joint_positions is not None:
        q_plan = plan.joint_positions
    elif plan is not None:
        scale = calib.d_star_hat if pc.method == "planar_target" else 1.0
        arm = ArmPlanningModel(chain, calib.eMc_used, q_init, plan.upsilon[0], translation_scale=scale)
        q_plan = planned_joints(arm, plan.upsilon)

    with McapLogWriter(
        out,
        stage="plan",
        config=config_to_dict(cfg),
        seed=cfg.seed,
        overwrite=force,
        flush_interval_s=cfg.logging.flush_interval_s,
    ) as log:
        frames = [("world", "target", wMo), ("world", "camera_goal", wMc_goal), ("world", "camera_initial", wMc_init)]
        _log_views(log, start, views, calib.K_used, (w, h), frames, cfg.logging.jpeg_quality)
        entities = [target_entity]
        if plan is not None:
            path = np.array([(wMc_goal @ M)[:3, 3] for M in plan.gMk])
            entities.append(scene3d.path_entity(start, "planned_path", path, "blue"))
        log.write(tp.PLAN["scene"], SCENE_UPDATE, start, scene3d.scene_update(entities))
        inputs = PlanInputs(pc.method, s_init, s_goal, oP, plan, dt, views.teach_frames, views.goal_noise_px,
                            views.s_goal_ideal)  # fmt: skip
        margin = np.nan if q_plan is None else float(np.min(np.minimum(q_plan - chain.lower, chain.upper - q_plan)))
        write_plan(log, inputs, K_used=calib.K_used, image_size=(w, h), d_star_hat=calib.d_star_hat,
                   alpha_px=pc.alpha(w), repulsion=pc.repulsion, planning_time_s=planning_time, wMc_goal=wMc_goal,
                   robot=cfg.scene.robot, q_plan=q_plan, min_joint_limit_margin_rad=margin, t0=start,
                   progress=progress)  # fmt: skip
        steps = 0 if plan is None else plan.steps
        log.add_metadata(TIMELINE_METADATA, timeline_metadata(start, start + max(steps, 1) * dt))
    return inputs


def load_plan(run_dir: Path) -> PlanInputs:
    """Rebuild :class:`PlanInputs` (and the :class:`PlanResult`) from ``run_dir/plan.mcap``."""
    return read_plan(input_log(run_dir, "plan"))
