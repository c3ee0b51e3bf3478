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
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vsplan.config import ExperimentConfig, config_to_dict
from vsplan.geometry import make_pose, rotvec_to_matrix
from vsplan.logging import (
    CAMERA_CALIBRATION,
    COMPRESSED_IMAGE,
    FRAME_TRANSFORMS,
    IMAGE_ANNOTATIONS,
    PLAN_FEATURES,
    PLAN_STATE,
    POSES_IN_FRAME,
    McapLogWriter,
    camera_calibration_msg,
    compressed_image_msg,
    frame_transforms_msg,
    image_annotations_msg,
    poses_in_frame_msg,
    read_mcap,
    record_msg,
)
from vsplan.methods import Knowledge, experiment_method
from vsplan.methods import plan as plan_method
from vsplan.planning import PlanResult, PlanStatus
from vsplan.planning.joint_limits import ArmPlanningModel, planned_joints
from vsplan.sim.views import capture_views
from vsplan.stages.calibrate import load_calibration
from vsplan.stages.common import StageInputError, build_scene, input_log, prepare_output, scene_errors
from vsplan.stages.records import PLAN_RESULT

Array = np.ndarray


@dataclass
class PlanInputs:
    """What the servo stage needs from ``plan.mcap``.

    Attributes
    ----------
    method : str
        ``known_target``, ``planar_target`` or ``none``.
    s_init, s_goal : ndarray, shape (N, 2)
        Measured initial and desired features (px).
    model_points : ndarray, shape (N, 3)
        Target model (m), used by the known-target planner and PBVS.
    plan : PlanResult or None
        The planned path (``None`` for ``method = "none"``).
    plan_dt : float
        Seconds of reference per plan step.
    """

    method: str
    s_init: Array
    s_goal: Array
    model_points: Array
    plan: PlanResult | None
    plan_dt: float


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
    scene = build_scene(cfg)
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
        knowledge = Knowledge(calib.K_used, calib.d_star_hat, oP, (w, h))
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
        summary = {
            "method": pc.method,
            "status": "none" if plan is None else str(plan.status),
            "converged": plan is not None and plan.converged,
            "message": "no planning (classical baseline)" if plan is None else plan.message,
            "steps": 0 if plan is None else plan.steps,
            "s_init": s_init,
            "s_goal": s_goal,
            "model_points": oP,
            "K_used": calib.K_used,
            "image_size": [w, h],
            "d_star_hat_m": calib.d_star_hat,
            "n_star": np.full(3, np.nan) if plan is None or plan.n_star is None else plan.n_star,
            "endpoint_residual_px": [np.nan, np.nan] if plan is None else list(plan.endpoint_residual_px),
            "alpha_px": pc.alpha(w),
            "repulsion": pc.repulsion,
            "plan_dt_s": dt,
            "planning_time_s": planning_time,
            "min_margin_px": np.nan if plan is None else float(plan.margin_px.min()),
            "robot": cfg.scene.robot,
            "min_joint_limit_margin_rad": (
                np.nan if q_plan is None else float(np.min(np.minimum(q_plan - chain.lower, chain.upper - q_plan)))
            ),
        }
        log.write("/plan/result", PLAN_RESULT, 0.0, record_msg(PLAN_RESULT, 0.0, summary))
        if plan is not None:
            _write_path(log, plan, wMc_goal, s_init, s_goal, dt, q_plan)
    return PlanInputs(pc.method, s_init, s_goal, oP, plan, dt)


def _write_path(
    log: McapLogWriter, plan: PlanResult, wMc_goal: Array, s_init: Array, s_goal: Array, dt: float, q_plan: Array
):
    """Per-step planner messages and the planned camera path (world frame, for Foxglove's 3D panel)."""
    n = plan.features.shape[1]
    lam = plan.path_parameter
    nan = np.full(n, np.nan)
    for k in range(plan.steps):
        t = k * dt
        log.write("/plan/features", PLAN_FEATURES, t, record_msg(PLAN_FEATURES, t, {
            "k": k, "path_parameter": float(lam[k]), "s_star": plan.features[k],
            "z_star_m": plan.depths[k] if plan.depths is not None else nan,
            "rho": plan.rho[k] if plan.rho is not None else nan,
        }))
        log.write("/plan/state", PLAN_STATE, t, record_msg(PLAN_STATE, t, {
            "k": k, "upsilon": plan.upsilon[k], "force_attractive": plan.force_attractive[k],
            "force_repulsive": plan.force_repulsive[k], "margin_px": float(plan.margin_px[k]),
            "step_length": float(plan.step_length[k]), "joint_positions": q_plan[k],
        }))
        log.write("/camera/features", IMAGE_ANNOTATIONS, t, image_annotations_msg(
            t, {"planned": plan.features[k], "measured": s_init, "desired": s_goal}))
    log.write("/plan/path", POSES_IN_FRAME, 0.0, poses_in_frame_msg(0.0, "world", [wMc_goal @ M for M in plan.gMk]))


def load_plan(run_dir: Path) -> PlanInputs:
    """Rebuild :class:`PlanInputs` (and the :class:`PlanResult`) from ``run_dir/plan.mcap``."""
    path = input_log(run_dir, "plan")
    log = read_mcap(path, topics=["/plan/result", "/plan/features", "/plan/state"])
    res = log.topics.get("/plan/result", [])
    if not res:
        raise StageInputError(f"{path}: no /plan/result message")
    r = res[-1][1]
    s_init = np.asarray(r["s_init"], dtype=float).reshape(-1, 2)
    s_goal = np.asarray(r["s_goal"], dtype=float).reshape(-1, 2)
    oP = np.asarray(r["model_points"], dtype=float).reshape(-1, 3)
    if r["method"] == "none":
        return PlanInputs("none", s_init, s_goal, oP, None, float(r["plan_dt_s"]))
    feats = log.topics.get("/plan/features", [])
    states = log.topics.get("/plan/state", [])
    if len(feats) != r["steps"] or len(states) != r["steps"]:
        raise StageInputError(
            f"{path}: /plan/features has {len(feats)} and /plan/state {len(states)} messages, expected {r['steps']}"
        )
    def col(topic: str, key: str) -> np.ndarray:
        return log.array(topic, key).astype(float)  # shaped by the record spec; null -> NaN

    upsilon = col("/plan/state", "upsilon")
    d_star = float(r["d_star_hat_m"])
    scale = d_star if r["method"] == "planar_target" else 1.0
    gMk = np.array([make_pose(rotvec_to_matrix(u[3:]), scale * u[:3]) for u in upsilon])
    K = np.asarray(r["K_used"], dtype=float).reshape(3, 3)
    plan = PlanResult(
        method=r["method"],
        status=PlanStatus(r["status"]),
        upsilon=upsilon,
        features=col("/plan/features", "s_star"),
        force_attractive=col("/plan/state", "force_attractive"),
        force_repulsive=col("/plan/state", "force_repulsive"),
        margin_px=col("/plan/state", "margin_px"),
        step_length=col("/plan/state", "step_length"),
        K=K,
        image_size=tuple(r["image_size"]),
        gMk=gMk,
        depths=col("/plan/features", "z_star_m") if r["method"] == "known_target" else None,
        rho=col("/plan/features", "rho") if r["method"] == "planar_target" else None,
        d_star=d_star if r["method"] == "planar_target" else None,
        n_star=np.asarray(r["n_star"], dtype=float) if r["method"] == "planar_target" else None,
        endpoint_residual_px=tuple(r["endpoint_residual_px"]),
        message=r["message"],
    )
    return PlanInputs(r["method"], s_init, s_goal, oP, plan, float(r["plan_dt_s"]))
