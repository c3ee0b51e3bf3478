"""Stage ``plan``: capture the initial and desired images in the simulator, extract the features, plan.

Reads: the config and ``calibrate.mcap`` (the intrinsics, hand-eye and d* estimates the planner uses).
Writes: ``plan.mcap`` with ``/camera/image`` (initial image), ``/camera/desired_image``, ``/camera/calibration``,
``/plan/result`` (``vsplan.PlanResult``: measured features, status), and per path step ``k`` at simulated time
``k * plan_dt``: ``/plan/features`` (``s*_k``, depths), ``/plan/state`` (Upsilon, forces, margin),
``/camera/features`` (annotations: planned, initial, desired points), plus ``/plan/path`` (planned camera
poses, world frame) and ``/tf`` at ``t = 0``.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from vsplan.config import ExperimentConfig, config_to_dict
from vsplan.geometry import inv_pose
from vsplan.logging import (
    CAMERA_CALIBRATION,
    COMPRESSED_IMAGE,
    FRAME_TRANSFORMS,
    McapLogWriter,
    camera_calibration_msg,
    compressed_image_msg,
    frame_transforms_msg,
)
from vsplan.methods import Knowledge, experiment_method
from vsplan.methods import plan as plan_method
from vsplan.planning import PlanResult
from vsplan.planning.joint_limits import ArmPlanningModel, planned_joints
from vsplan.sim.occluder import occluder_vertices
from vsplan.sim.views import capture_views
from vsplan.stages.calibrate import load_calibration
from vsplan.stages.common import input_log, occluder_specs, prepare_output, scene_errors, scene_from_config
from vsplan.stages.plan_record import PlanInputs, read_plan, write_plan


def plan_dt_of(cfg: ExperimentConfig) -> float:
    """Time stamp spacing of the plan's per-step messages: ``servo.plan_dt_s`` or one control period.

    (With the default speed-based timing the servo re-times the path; the plan log is then indexed by step.)
    """
    return cfg.servo.plan_dt_s if cfg.servo.plan_dt_s is not None else 1.0 / cfg.servo.rate_hz


def run_plan(cfg: ExperimentConfig, run_dir: Path, *, force: bool = False) -> PlanInputs:
    """Run the plan stage and write ``plan.mcap``."""
    calib = load_calibration(run_dir)
    out = prepare_output(run_dir, "plan", force)
    pc = cfg.plan
    scene = scene_from_config(cfg)
    try:
        with scene_errors(cfg):  # named errors if a mark is behind a camera or outside an image
            views = capture_views(scene)
        oP = scene.oP
        w, h = scene.intrinsics.image_size
        wMc_goal, wMo = scene.wMc_goal, scene.wMo
        wMc_init = scene.wMc_init
        chain, q_init = scene.robot.chain, scene.q_init
    finally:
        scene.close()
    s_init, s_goal = views.s_init, views.s_goal
    t0 = time.perf_counter()
    plan: PlanResult | None = None
    if pc.method != "none":
        oX = [occluder_vertices(spec) for spec in occluder_specs(cfg)]
        gMo = inv_pose(wMc_goal) @ wMo  # the occluders' pose in the goal camera frame (planar planner)
        knowledge = Knowledge(calib.K_used, calib.d_star_hat, oP, (w, h), tuple(oX),
                              tuple(X @ gMo[:3, :3].T + gMo[:3, 3] for X in oX))  # fmt: skip
        plan = plan_method(experiment_method(pc.method, "tracking"), knowledge, s_init, s_goal, pc)
    planning_time = time.perf_counter() - t0
    dt = plan_dt_of(cfg)
    q_plan = None
    if plan is not None:
        scale = calib.d_star_hat if pc.method == "planar_target" else 1.0
        arm = ArmPlanningModel(chain, calib.eMc_used, q_init, plan.upsilon[0], translation_scale=scale)
        q_plan = planned_joints(arm, plan.upsilon)

    with McapLogWriter(
        out, stage="plan", config=config_to_dict(cfg), seed=cfg.seed, overwrite=force,
        flush_interval_s=cfg.logging.flush_interval_s,
    ) as log:
        q = cfg.logging.jpeg_quality
        init_msg = compressed_image_msg(0.0, "camera", views.image_init, quality=q)
        log.write("/camera/image", COMPRESSED_IMAGE, 0.0, init_msg)
        log.write(
            "/camera/desired_image", COMPRESSED_IMAGE, 0.0,
            compressed_image_msg(0.0, "camera_goal", views.image_goal, quality=q),
        )
        log.write("/camera/calibration", CAMERA_CALIBRATION, 0.0,
                  camera_calibration_msg(0.0, "camera", calib.K_used, w, h))
        log.write("/tf", FRAME_TRANSFORMS, 0.0, frame_transforms_msg(0.0, [
            ("world", "target", wMo), ("world", "camera_goal", wMc_goal), ("world", "camera_initial", wMc_init),
        ]))
        inputs = PlanInputs(pc.method, s_init, s_goal, oP, plan, dt)
        margin = np.nan if q_plan is None else float(np.min(np.minimum(q_plan - chain.lower, chain.upper - q_plan)))
        write_plan(log, inputs, K_used=calib.K_used, image_size=(w, h), d_star_hat=calib.d_star_hat,
                   alpha_px=pc.alpha(w), repulsion=pc.repulsion, planning_time_s=planning_time, wMc_goal=wMc_goal,
                   robot=cfg.scene.robot, q_plan=q_plan, min_joint_limit_margin_rad=margin)  # fmt: skip
    return inputs


def load_plan(run_dir: Path) -> PlanInputs:
    """Rebuild :class:`PlanInputs` (and the :class:`PlanResult`) from ``run_dir/plan.mcap``."""
    return read_plan(input_log(run_dir, "plan"))
