"""Stage ``analyze``: the MCAP logs -> pandas DataFrames -> metrics and paper-style figures.

Reads: ``plan.mcap`` and ``servo.mcap`` (and ``calibrate.mcap`` if present) of a run directory -- nothing
else, so the metrics are reproducible from the logs alone. Writes: ``analyze/metrics.json``,
``analyze/metrics.csv``, ``analyze/figure.png`` (the four panels of the paper's Figures 5-7, titled with the
config's ``name``), ``analyze/initial_desired_images.png`` (Figure 4(a)/(b)), ``analyze/planned_trajectories.png``
(Figure 4c), ``analyze/joints.png`` (the joints against their limits) and ``analyze/analyze.mcap`` (the metrics as a
record, at the end of the servo stage's span).
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from vsplan.errors import OutputExistsError, StageInputError
from vsplan.logging import McapLogWriter, read_mcap, record_msg, topic_frame
from vsplan.stages import topics as tp
from vsplan.stages.common import input_log, prepare_output, stage_path
from vsplan.stages.figures import four_panel_figure, images_figure, sensor_note, trajectories_figure
from vsplan.stages.records import ANALYSIS_METRICS
from vsplan.stages.timeline import TIMELINE_METADATA, stage_span, stage_start_s, timeline_metadata

METRIC_KEYS = (
    "method", "outcome", "converged", "final_feature_error_px", "final_translation_error_mm",
    "final_rotation_error_deg", "max_tracking_error_px", "min_image_margin_px", "planned_min_image_margin_px",
    "iterations", "simulated_time_s", "wall_time_s",
)  # fmt: skip


#: Every file analyze writes in ``run_dir/analyze`` (``analyze.mcap`` last: it marks a finished analysis).
ANALYZE_OUTPUTS = (
    "figure.png",
    "planned_trajectories.png",
    "initial_desired_images.png",
    "joints.png",
    "metrics.json",
    "metrics.csv",
    "analyze.mcap",
)


def method_name(plan_method: str, repulsion: bool, servo_method: str) -> str:
    """The run's method label: ``planned_known_target``, ``planned_planar_target_no_repulsion``, ``pbvs``..."""
    if plan_method == "none":
        return servo_method
    return f"planned_{plan_method}" + ("" if repulsion else "_no_repulsion")


def _finite_or_none(x: float) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def compute_metrics(run_dir: Path) -> tuple[dict, dict]:
    """Metrics of a run from its logs alone.

    Returns
    -------
    metrics : dict
        :data:`METRIC_KEYS` and more (see the README); NaN-free (``None`` where not applicable).
    series : dict
        Arrays for the figures: ``planned`` (steps, N, 2) or None, ``s`` (F, N, 2), ``t`` (F,), ``twist`` (F, 6),
        ``error`` (F, 2N), ``s_init``, ``s_goal`` (N, 2), ``image_size``.
    """
    plan_log = read_mcap(input_log(run_dir, "plan"))
    servo_log = read_mcap(input_log(run_dir, "servo"))
    res = plan_log.messages("/plan/result")[-1][1]
    s_init = np.asarray(res["s_init"], dtype=float).reshape(-1, 2)
    s_goal = np.asarray(res["s_goal"], dtype=float).reshape(-1, 2)
    size = tuple(int(x) for x in res["image_size"])
    planned = plan_log.array("/plan/features", "s_star") if res["method"] != "none" else None
    plan_state = topic_frame(plan_log, "/plan/state") if res["method"] != "none" else pd.DataFrame()

    state = topic_frame(servo_log, "/servo/state")
    outcome = servo_log.messages("/servo/outcome")[-1][1]
    s = servo_log.array("/servo/state", "s")
    s_star = servo_log.array("/servo/state", "s_star")
    twist = servo_log.array("/servo/state", "twist")
    t = state["t"].to_numpy() - stage_span(input_log(run_dir, "servo"))[0]  # servo time, 0 at its first frame
    observed = ~state["lost"].to_numpy(dtype=bool)
    err_goal = np.linalg.norm(s - s_goal[None], axis=2).max(axis=1)  # NaN on frames with a lost mark
    with np.errstate(invalid="ignore"):
        track = np.linalg.norm(s - s_star, axis=2).max(axis=1)
    last = int(np.flatnonzero(observed)[-1]) if observed.any() else None
    servo_method = json.loads(servo_log.metadata["vsplan.run"]["config"])["servo"]["method"]
    iterations = int(np.sum(np.all(np.isfinite(twist), axis=1)))
    metrics = {
        "method": method_name(res["method"], bool(res["repulsion"]), servo_method),
        "outcome": outcome["outcome"],
        "converged": bool(outcome["outcome"] == "converged"),
        "final_feature_error_px": _finite_or_none(err_goal[last]) if last is not None else None,
        "final_translation_error_mm": _finite_or_none(state["translation_error_mm"].iloc[-1]),
        "final_rotation_error_deg": _finite_or_none(state["rotation_error_deg"].iloc[-1]),
        "max_tracking_error_px": _finite_or_none(np.nanmax(track)) if np.isfinite(track).any() else None,
        "min_image_margin_px": _finite_or_none(state["projected_margin_px"].min()),
        "planned_min_image_margin_px": (
            _finite_or_none(plan_state["margin_px"].min()) if len(plan_state) else None
        ),
        "iterations": iterations,
        "simulated_time_s": float(iterations / float(outcome["rate_hz"])) if outcome["rate_hz"] else None,
        "wall_time_s": _finite_or_none(outcome["wall_time_s"]),
        "outcome_message": outcome["message"],
        "outcome_frame": int(outcome["frame"]),
        "plan_method": res["method"],
        "plan_status": res["status"],
        "plan_steps": int(res["steps"]),
        "max_distance_m": _finite_or_none(state["distance_m"].max()),
        "initial_distance_m": _finite_or_none(state["distance_m"].iloc[0]),
        "max_joint_velocity": max(
            (float(np.nanmax(np.abs(v))) for v in servo_log.arrays("/servo/state", "joint_velocities")
             if np.isfinite(v).any()),
            default=None,
        ),
        "joint_limit_reached": outcome["outcome"] == "joint_limit",
        **_joint_margins(servo_log, res),
        "velocity_saturated_frames": int(state["velocity_saturated"].sum()) if "velocity_saturated" in state else 0,
    }  # fmt: skip
    occ_metrics, silhouettes = _occlusion_metrics(plan_log, servo_log, res, state)
    metrics.update(occ_metrics)
    metrics["camera_retreat_m"] = (
        None if metrics["max_distance_m"] is None else metrics["max_distance_m"] - metrics["initial_distance_m"]
    )
    calib_path = stage_path(run_dir, "calibrate")
    if calib_path.exists():
        calib_log = read_mcap(input_log(run_dir, "calibrate"), topics=[tp.CALIBRATION_RESULT])
        cal = calib_log.messages(tp.CALIBRATION_RESULT)[-1][1]
        metrics["injected_intrinsics_error"] = cal["injected_intrinsics_error"]
        metrics["injected_d_star_error"] = cal["injected_d_star_error"]
        metrics["calibration_rms_px"] = cal["rms_reprojection_px"]
    metrics.update(_sensor_metrics(servo_log))
    ref = s_star if np.isfinite(s_star).any() else np.broadcast_to(s_goal, s.shape)
    series = {
        "planned": planned, "s": s, "t": t, "twist": twist, "error": (s - ref).reshape(len(s), -1),
        "s_init": s_init, "s_goal": s_goal, "image_size": size,
        "error_label": "s - s* (px)" if np.isfinite(s_star).any() else "s - s_goal (px)",
        "case": json.loads(servo_log.metadata["vsplan.run"]["config"]).get("name") or run_dir.name,
        "images": _initial_desired_images(plan_log),
        "silhouettes": silhouettes,
    }  # fmt: skip
    return metrics, series


def _sensor_metrics(servo_log) -> dict:
    """The rendered camera's centroid noise at rest (servo.mcap's ``vsplan.sensor`` record): per mark
    ``(std u, std v)`` px, the largest, and the frames it was measured over; None without a sensor model."""
    sensor = servo_log.metadata.get("vsplan.sensor", {})
    measured = "centroid_noise_px" in sensor
    return {
        "centroid_noise_px": json.loads(sensor["centroid_noise_px"]) if measured else None,
        "centroid_noise_max_px": _finite_or_none(float(sensor["centroid_noise_max_px"])) if measured else None,
        "noise_frames": int(sensor["noise_frames"]) if measured else None,
    }


def _initial_desired_images(plan_log) -> tuple[np.ndarray, np.ndarray] | None:
    """The initial and desired images logged by the plan stage (RGB), or None if the log has none."""
    from vsplan.logging import decode_compressed_image

    if tp.PLAN_INITIAL_IMAGE not in plan_log.topics or tp.PLAN_DESIRED_IMAGE not in plan_log.topics:
        return None
    return (
        decode_compressed_image(plan_log.messages(tp.PLAN_INITIAL_IMAGE)[0][1]),
        decode_compressed_image(plan_log.messages(tp.PLAN_DESIRED_IMAGE)[0][1]),
    )


def _occlusion_metrics(plan_log, servo_log, res: dict, state: pd.DataFrame) -> tuple[dict, list]:
    """With scene occluders: the smallest signed distance (px) of a true mark centre to an occluder's
    silhouette over the run, the first frame where a mark centre is behind one (None if never), and the
    silhouettes at 8 frames evenly spread over the run (for the image-plane figures)."""
    from vsplan.config import ExperimentConfig
    from vsplan.planning.occlusion import OcclusionPotential, occlusion_margins

    cfg = ExperimentConfig.model_validate(json.loads(servo_log.metadata["vsplan.run"]["config"]))
    if not cfg.scene.occluders:
        return {}, []
    tf = next(x for x in plan_log.messages(tp.PLAN["tf"])[0][1]["transforms"] if x["child_frame_id"] == "target")
    q, t = tf["rotation"], tf["translation"]
    wMo = np.eye(4)
    wMo[:3, :3] = Rotation.from_quat([q["x"], q["y"], q["z"], q["w"]]).as_matrix()
    wMo[:3, 3] = [t["x"], t["y"], t["z"]]
    oP = np.asarray(res["model_points"], dtype=float).reshape(-1, 3)
    wX = [o.vertices() @ wMo[:3, :3].T + wMo[:3, 3] for o in cfg.scene.occluders]
    wMc = servo_log.array("/servo/state", "wMc").reshape(-1, 4, 4)
    ok = np.all(np.isfinite(wMc.reshape(len(wMc), -1)), axis=1)
    K = cfg.camera.intrinsics().K
    d = occlusion_margins(wMc[ok], K, oP @ wMo[:3, :3].T + wMo[:3, 3], wX)
    hidden = np.flatnonzero(d <= 0)
    pot = OcclusionPotential(wX, K)
    silhouettes = []
    for M in wMc[ok][np.linspace(0, int(ok.sum()) - 1, 8).astype(int)] if ok.any() else []:
        ups = np.concatenate((M[:3, 3], Rotation.from_matrix(M[:3, :3]).as_rotvec()))
        silhouettes += [poly for poly in pot.silhouettes(ups) if poly is not None]
    return {
        "min_occluder_margin_px": _finite_or_none(d.min()) if len(d) else None,
        "first_occluded_frame": int(state["k"].to_numpy()[ok][hidden[0]]) if len(hidden) else None,
    }, silhouettes


def _joint_margins(servo_log, plan_res: dict) -> dict:
    """``robot`` and the smallest distance of any joint to its limit, executed and planned (rad; m for the
    gantry's prismatic joints)."""
    from vsplan.robot_models import chain_for

    robot = json.loads(servo_log.metadata["vsplan.run"]["config"])["scene"]["robot"]
    chain = chain_for(robot)
    worst = [
        float(np.min(np.minimum(q - chain.lower, chain.upper - q)))
        for q in servo_log.arrays("/servo/state", "joint_positions") if len(q) == chain.n_dof and np.isfinite(q).all()
    ]  # fmt: skip
    planned = plan_res.get("min_joint_limit_margin_rad")
    from vsplan.config import config_from_dict

    actuation = config_from_dict(json.loads(servo_log.metadata["vsplan.run"]["config"])).actuation
    return {
        "robot": robot,
        "actuation": actuation,
        "min_joint_limit_margin_rad": min(worst) if worst else None,
        "planned_min_joint_limit_margin_rad": _finite_or_none(planned) if planned is not None else None,
    }


def _joints_figure(run_dir: Path, path: Path, title: str, series: dict) -> None:
    """Image trajectories next to the joints against their limits (:mod:`vsplan.stages.joint_figure`)."""
    from vsplan.robot_models import chain_for
    from vsplan.stages.joint_figure import joints_figure

    servo_log = read_mcap(input_log(run_dir, "servo"), topics=["/servo/state"])
    chain = chain_for(json.loads(servo_log.metadata["vsplan.run"]["config"])["scene"]["robot"])
    n = chain.n_dof
    rows = servo_log.arrays("/servo/state", "joint_positions")
    q = np.array([x if len(x) == n else np.full(n, np.nan) for x in rows])
    q_planned = None
    if series["planned"] is not None:
        plan_log = read_mcap(input_log(run_dir, "plan"), topics=["/plan/state"])
        qp = [x for x in plan_log.arrays("/plan/state", "joint_positions") if len(x) == n]
        q_planned = np.array(qp) if qp else None
    joints_figure(
        path,
        title,
        series["image_size"],
        series["planned"],
        series["s"],
        series["s_init"],
        series["s_goal"],
        series["t"],
        q,
        q_planned,
        chain.lower,
        chain.upper,
        chain.joint_names,
    )


def run_analyze(run_dir: Path, *, force: bool = False, title: str | None = None) -> dict:
    """Run the analysis stage: metrics.json/.csv, figures and analyze.mcap in ``run_dir/analyze``.

    Every output is written under a temporary name and renamed when complete.

    Raises
    ------
    OutputExistsError
        One of :data:`ANALYZE_OUTPUTS` exists and ``force`` is false (nothing is written).
    StageInputError
        A missing, unfinished, damaged or wrong-stage input log, or a log lacking an expected field.
    """
    run_dir = Path(run_dir)
    adir = stage_path(run_dir, "analyze").parent
    if not force:
        for name in ANALYZE_OUTPUTS:
            if (adir / name).exists():
                raise OutputExistsError(f"{adir / name}: already exists (use --force to overwrite it)")
    out = prepare_output(run_dir, "analyze", force)
    try:
        metrics, series = compute_metrics(run_dir)
    except KeyError as err:
        raise StageInputError(f"{run_dir}: a log lacks the expected field {err}") from None
    adir.mkdir(parents=True, exist_ok=True)
    case = series["case"]
    label = title or f"{case}: {metrics['method']} -> {metrics['outcome']}"
    four_panel_figure(
        adir / "figure.png",
        label,
        series["image_size"],
        series["planned"],
        series["s"],
        series["t"],
        series["twist"],
        series["error"],
        series["s_init"],
        series["s_goal"],
        series["error_label"],
        silhouettes=series["silhouettes"],
        note=sensor_note(metrics["centroid_noise_px"], metrics["noise_frames"]),
    )
    if series["planned"] is not None:
        trajectories_figure(
            adir / "planned_trajectories.png",
            f"{case}: planned image trajectories",
            series["image_size"],
            series["planned"],
            series["s_init"],
            series["s_goal"],
        )
    elif (adir / "planned_trajectories.png").exists():  # forced: a stale figure of an earlier, planned run
        (adir / "planned_trajectories.png").unlink()
    if series["images"] is not None:  # Figure 4(a)/(b)
        images_figure(
            adir / "initial_desired_images.png",
            f"{case}: initial and desired images",
            *series["images"],
            series["s_init"],
            series["s_goal"],
        )
    _joints_figure(run_dir, adir / "joints.png", label, series)
    _atomic_write(adir / "metrics.json", json.dumps(metrics, indent=2, sort_keys=False) + "\n")
    _atomic_write(adir / "metrics.csv", pd.DataFrame([metrics]).to_csv(index=False))
    t_end = stage_start_s(run_dir, "analyze")  # an instant at the end of the servo stage
    with McapLogWriter(out, stage="analyze", overwrite=force) as log:
        log.write(
            tp.ANALYZE_METRICS,
            ANALYSIS_METRICS,
            t_end,
            record_msg(ANALYSIS_METRICS, t_end, {"metrics_json": json.dumps(metrics)}),
        )
        log.add_metadata(TIMELINE_METADATA, timeline_metadata(t_end, t_end))
    return metrics


def _atomic_write(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".partial")
    tmp.write_text(text)
    os.replace(tmp, path)
