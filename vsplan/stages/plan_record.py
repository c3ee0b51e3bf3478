"""The plan's record in ``plan.mcap`` <-> :class:`~vsplan.planning.PlanResult`, in one place.

:data:`PLAN_RECORD` lists, once, where every field of a :class:`PlanResult` is stored: the per-step arrays
in ``/plan/features`` (``vsplan.PlanFeatures``) and ``/plan/state`` (``vsplan.PlanState``), one message per
path step ``k`` at ``t0 + k * plan_dt`` (``t0``: the stage's start on the run's timeline), and the scalars
in ``/plan/result`` (``vsplan.PlanResult``, with the planner's inputs: the measured initial and desired features, the
target model). :func:`write_plan` and :func:`read_plan` both walk that list, so the two cannot drift apart; the
schemas are declared here from it too. ``tests/test_plan_record.py`` round-trips a known-target and a
planar-target plan exactly.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vsplan._types import Array
from vsplan.errors import StageInputError
from vsplan.logging import (
    IMAGE_ANNOTATIONS,
    PLAN_FEATURES,
    PLAN_STATE,
    POSES_IN_FRAME,
    McapLogWriter,
    define_record_schema,
    image_annotations_msg,
    poses_in_frame_msg,
    read_mcap,
    record_msg,
)
from vsplan.planning import PlanResult, PlanStatus

PLAN_RESULT = "vsplan.PlanResult"


@dataclass(frozen=True)
class StepField:
    """One per-step array of a :class:`PlanResult`: ``plan.<attr>[k]`` is ``<topic>``'s ``<key>`` at step k.

    ``method`` set: only plans of that method have it (the others store NaN and read None).
    """

    topic: str
    key: str
    attr: str
    spec: str
    method: str | None = None


#: Where each per-step array of a PlanResult is stored (in each topic's display order).
PLAN_RECORD: tuple[StepField, ...] = (
    StepField("/plan/features", "s_star", "features", "number[][2]"),
    StepField("/plan/features", "z_star_m", "depths", "number[]", "known_target"),
    StepField("/plan/features", "rho", "rho", "number[]", "planar_target"),
    StepField("/plan/state", "upsilon", "upsilon", "number[6]"),
    StepField("/plan/state", "force_attractive", "force_attractive", "number[6]"),
    StepField("/plan/state", "force_repulsive", "force_repulsive", "number[6]"),
    StepField("/plan/state", "margin_px", "margin_px", "number"),
    StepField("/plan/state", "step_length", "step_length", "number"),
    StepField("/plan/state", "gMk", "gMk", "number[4][4]"),
)
#: Per-step values that are not PlanResult fields (written for the reader of the log, not read back): the
#: path parameter (derived) and the robot's joints along the plan (vsplan.planning.joint_limits.planned_joints).
DERIVED_STEP_FIELDS = {
    "/plan/features": {"path_parameter": "number"},
    "/plan/state": {"joint_positions": ("number[]", "empty when no arm model was planned along (q not computed)")},
}
TOPIC_SCHEMAS = {"/plan/features": PLAN_FEATURES, "/plan/state": PLAN_STATE}

#: The scalars of ``/plan/result``: the planner's inputs and summary (PlanResult fields and the stage's).
RESULT_FIELDS = {
    "method": "string",
    "status": "string",
    "converged": "boolean",
    "message": "string",
    "steps": "integer",
    "s_init": "number[][2]",
    "s_goal": "number[][2]",
    "model_points": "number[][3]",
    "K_used": "number[3][3]",
    "image_size": "integer[2]",
    "d_star_hat_m": "number",
    "n_star": ("number[3]", "null for the known-target planner and method 'none' (not computed)"),
    "endpoint_residual_px": ("number[2]", "null for method 'none' (no plan is computed)"),
    "alpha_px": "number",
    "repulsion": "boolean",
    "planner_options": "string",
    "plan_dt_s": "number",
    "planning_time_s": "number",
    "min_margin_px": ("number", "null for method 'none' (no plan is computed)"),
    "robot": "string",
    "min_joint_limit_margin_rad": ("number", "null for method 'none' (no plan is computed)"),
    "teach_frames": "integer",
    "goal_noise_px": "number",
    "s_goal_noise_free": (
        "number[][2]",
        "the simulator's noise-free measurement at the goal (evaluation only); empty without noise",
    ),
}


def _spec(f: StepField) -> str | tuple[str, str]:
    """A step field's spec, with the note saying when it is null (a field of one planner only)."""
    return f.spec if f.method is None else (f.spec, f"nulls unless the plan method is {f.method!r} (not computed)")


define_record_schema(
    PLAN_RESULT, RESULT_FIELDS,
    "Planner input (measured initial/desired features, px) and result summary. method 'none' = no plan. "
    "planner_options: the PlannerOptions used, as JSON.",
)  # fmt: skip
define_record_schema(
    PLAN_FEATURES,
    {"k": "integer", **DERIVED_STEP_FIELDS["/plan/features"],
     **{f.key: _spec(f) for f in PLAN_RECORD if f.topic == "/plan/features"}},
    "Planned image points s*_k (px) and depths: Z*_k (m, known target) or rho_k = Z/d* (planar).",
)  # fmt: skip
define_record_schema(
    PLAN_STATE,
    {"k": "integer", **{f.key: _spec(f) for f in PLAN_RECORD if f.topic == "/plan/state"},
     **DERIVED_STEP_FIELDS["/plan/state"]},
    "Planner state per step: Upsilon_k = [t, u theta], forces (Eq. 2, 3), smallest image margin (px), "
    "planned camera pose gMk in the goal frame (m), the robot's joints along the plan (rad or m; "
    "vsplan.planning.joint_limits.planned_joints).",
)  # fmt: skip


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
    teach_frames : int
        Frames averaged into ``s_goal`` (teach by showing, :func:`vsplan.teach.teach_view`).
    goal_noise_px : float
        Centroid noise (px, per coordinate) measured over those frames (0 for one frame or a noise-free camera).
    s_goal_noise_free : ndarray, shape (N, 2), optional
        The simulator's noise-free measurement at the goal (:func:`vsplan.sim.views.measure_views`): the
        detector's own offset, removed from the pose criterion under noise (evaluation only, not a planner
        input). None without noise.
    """

    method: str
    s_init: Array
    s_goal: Array
    model_points: Array
    plan: PlanResult | None
    plan_dt: float
    teach_frames: int = 1
    goal_noise_px: float = 0.0
    s_goal_noise_free: Array | None = None


def write_plan(
    log: McapLogWriter,
    inputs: PlanInputs,
    *,
    K_used: Array,
    image_size: tuple[int, int],
    d_star_hat: float,
    alpha_px: float,
    repulsion: bool,
    planning_time_s: float,
    wMc_goal: Array,
    robot: str = "",
    q_plan: Array | None = None,
    min_joint_limit_margin_rad: float = float("nan"),
    t0: float = 0.0,
    progress: Callable[[int, int], None] | None = None,
) -> None:
    """Write ``/plan/result`` and ``/plan/path`` (the planned camera poses in the world frame) at ``t0`` and,
    for a plan, every step ``k`` of :data:`PLAN_RECORD` and ``/plan/camera/features`` at ``t0 + k plan_dt``.

    ``progress(k, steps)`` is called as the steps are written (from ``0``).

    ``q_plan`` (steps, n_joints): the robot's joints along the plan, written per step as ``joint_positions``
    (empty when None); ``robot`` and ``min_joint_limit_margin_rad`` go to ``/plan/result``.
    """
    plan = inputs.plan
    summary = {
        "method": inputs.method,
        "status": "none" if plan is None else str(plan.status),
        "converged": plan is not None and plan.converged,
        "message": "no planning (classical baseline)" if plan is None else plan.message,
        "steps": 0 if plan is None else plan.steps,
        "s_init": inputs.s_init,
        "s_goal": inputs.s_goal,
        "model_points": inputs.model_points,
        "K_used": K_used,
        "image_size": list(image_size),
        "d_star_hat_m": d_star_hat,
        "n_star": np.full(3, np.nan) if plan is None or plan.n_star is None else plan.n_star,
        "endpoint_residual_px": [np.nan, np.nan] if plan is None else list(plan.endpoint_residual_px),
        "alpha_px": alpha_px,
        "repulsion": repulsion,
        "planner_options": "{}" if plan is None else json.dumps(plan.options, sort_keys=True),
        "plan_dt_s": inputs.plan_dt,
        "planning_time_s": planning_time_s,
        "min_margin_px": np.nan if plan is None else float(plan.margin_px.min()),
        "robot": robot,
        "min_joint_limit_margin_rad": min_joint_limit_margin_rad,
        "teach_frames": int(inputs.teach_frames),
        "goal_noise_px": float(inputs.goal_noise_px),
        "s_goal_noise_free": [] if inputs.s_goal_noise_free is None else inputs.s_goal_noise_free,
    }
    log.write("/plan/result", PLAN_RESULT, t0, record_msg(PLAN_RESULT, t0, summary))
    if plan is None:
        return
    log.write("/plan/path", POSES_IN_FRAME, t0, poses_in_frame_msg(t0, "world", [wMc_goal @ M for M in plan.gMk]))
    if progress is not None:
        progress(0, plan.steps)
    nan_n = np.full(plan.features.shape[1], np.nan)  # depths / rho of the other method
    arrays = {f.attr: getattr(plan, f.attr) for f in PLAN_RECORD}
    lam = plan.path_parameter
    for k in range(plan.steps):
        t = t0 + k * inputs.plan_dt
        for topic, schema in TOPIC_SCHEMAS.items():
            values: dict[str, Any] = {"k": k}
            if topic == "/plan/features":
                values["path_parameter"] = float(lam[k])
            for f in PLAN_RECORD:
                if f.topic == topic:
                    a = arrays[f.attr]
                    values[f.key] = nan_n if a is None else a[k]
            if topic == "/plan/state":
                values["joint_positions"] = [] if q_plan is None else q_plan[k]
            log.write(topic, schema, t, record_msg(schema, t, values))
        log.write("/plan/camera/features", IMAGE_ANNOTATIONS, t, image_annotations_msg(
            t, {"planned": plan.features[k], "measured": inputs.s_init, "desired": inputs.s_goal}))  # fmt: skip
        if progress is not None and ((k + 1) % 50 == 0 or k + 1 == plan.steps):
            progress(k + 1, plan.steps)


def read_plan(path: Path) -> PlanInputs:
    """Rebuild :class:`PlanInputs` (and its :class:`PlanResult`) from a ``plan.mcap`` written by :func:`write_plan`.

    Raises
    ------
    StageInputError
        No ``/plan/result``, or a number of per-step messages other than its ``steps``.
    """
    log = read_mcap(path, topics=["/plan/result", *TOPIC_SCHEMAS])
    res = log.topics.get("/plan/result", [])
    if not res:
        raise StageInputError(f"{path}: no /plan/result message")
    r = res[-1][1]
    s_init = np.asarray(r["s_init"], dtype=float).reshape(-1, 2)
    s_goal = np.asarray(r["s_goal"], dtype=float).reshape(-1, 2)
    oP = np.asarray(r["model_points"], dtype=float).reshape(-1, 3)
    method = r["method"]
    ideal = np.asarray(r.get("s_goal_noise_free", []), dtype=float).reshape(-1, 2)
    teach = {"teach_frames": int(r.get("teach_frames", 1)), "goal_noise_px": float(r.get("goal_noise_px", 0.0)),
             "s_goal_noise_free": ideal if ideal.size else None}  # fmt: skip
    if method == "none":
        return PlanInputs("none", s_init, s_goal, oP, None, float(r["plan_dt_s"]), **teach)
    for topic in TOPIC_SCHEMAS:
        count = len(log.topics.get(topic, []))
        if count != r["steps"]:
            raise StageInputError(f"{path}: {topic} has {count} messages, expected {r['steps']}")
    arrays = {
        f.attr: None if f.method not in (None, method) else log.array(f.topic, f.key).astype(float) for f in PLAN_RECORD
    }  # shaped by the record spec; null -> NaN
    planar = method == "planar_target"
    plan = PlanResult(
        method=method,
        status=PlanStatus(r["status"]),
        K=np.asarray(r["K_used"], dtype=float).reshape(3, 3),
        image_size=tuple(int(x) for x in r["image_size"]),  # type: ignore[arg-type]
        d_star=float(r["d_star_hat_m"]) if planar else None,
        n_star=np.asarray(r["n_star"], dtype=float) if planar else None,
        endpoint_residual_px=tuple(float(x) for x in r["endpoint_residual_px"]),  # type: ignore[arg-type]
        message=r["message"],
        options=json.loads(r["planner_options"]),
        **arrays,
    )
    return PlanInputs(method, s_init, s_goal, oP, plan, float(r["plan_dt_s"]), **teach)


__all__ = ["PLAN_RECORD", "PLAN_RESULT", "PlanInputs", "StepField", "read_plan", "write_plan"]
