"""The vsplan record schemas the stages write (declared once, used by writers and the analysis).

The plan's (``/plan/result``, ``/plan/features``, ``/plan/state``) are declared with the mapping to
:class:`~vsplan.planning.PlanResult` in :mod:`vsplan.stages.plan_record`.
"""

from __future__ import annotations

from vsplan.logging import CALIBRATION, SERVO_OUTCOME, SERVO_STATE, define_record_schema
from vsplan.stages.plan_record import PLAN_RESULT  # noqa: F401  (the plan's schemas are declared with its record)

ANALYSIS_METRICS = "vsplan.Metrics"

define_record_schema(
    CALIBRATION,
    {
        "source": "string",
        "K_true": "number[3][3]",
        "K_estimated": "number[3][3]",
        "K_used": "number[3][3]",
        "rms_reprojection_px": "number",
        "intrinsics_estimation_error": "number[4]",
        "injected_intrinsics_error": "number",
        "n_views": "integer",
        "n_detected": "integer",
        "eMc_true": "number[4][4]",
        "eMc_estimated": "number[4][4]",
        "eMc_used": "number[4][4]",
        "hand_eye_error_mm": "number",
        "hand_eye_error_deg": "number",
        "d_star_true_m": "number",
        "d_star_hat_m": "number",
        "injected_d_star_error": "number",
        "intrinsics_model": "string",
        "injected_hand_eye_translation_mm": "number",
        "injected_hand_eye_rotation_deg": "number",
    },
    "Calibration result: true, estimated and used intrinsics (px), hand-eye (m; used = estimated with the "
    "injected error), d* (m). "
    "intrinsics_estimation_error = estimate/truth - 1 for fx, fy, u0, v0.",
)

define_record_schema(
    SERVO_STATE,
    {
        "k": "integer",
        "s": "number[][2]",
        "s_star": (
            "number[][2]",
            "nulls where no reference is tracked: classical baselines, and the frame where "
            "the loop stops (commanded = false)",
        ),
        "error_px": "number",
        "tracking_error_px": ("number", "null where s_star is null"),
        "twist": ("number[6]", "nulls on the frame where the loop stops (commanded = false): no command is computed"),
        "joint_positions": ("number[]", "after this frame's command; where the loop stops, the final joint state"),
        "joint_velocities": ("number[]", "nulls on the frame where the loop stops (commanded = false)"),
        "wMc": "number[4][4]",
        "translation_error_mm": "number",
        "rotation_error_deg": "number",
        "margin_px": "number",
        "projected_margin_px": "number",
        "distance_m": "number",
        "lost": "boolean",
        "velocity_saturated": (
            "boolean",
            "the joint velocities of this period were scaled down (whole vector, "
            "direction kept) to the URDF's velocity limits",
        ),
        "lambda": ("number", "null for controllers without a gain schedule and where the loop stops"),
        "commanded": ("boolean", "false on the frame where the loop stops (outcome reached): no command is computed"),
        "phase": ("string", "the tracking law's phase ('' for the regulators); 'stopped' where the loop stops"),
        "marks_used": (
            "boolean[]",
            "per mark, whether the controller used it (partial occlusion); none where the loop stops",
        ),
    },
    "Closed loop per frame: measured s and reference s* (px), camera twist (m/s, rad/s), joints, true pose. "
    "margin_px: measured points; projected_margin_px: true projections of the mark centres (negative outside).",
)

define_record_schema(
    SERVO_OUTCOME,
    {
        "method": "string",
        "outcome": "string",
        "converged": "boolean",
        "message": "string",
        "frame": "integer",
        "final_error_px": ("number", "null when no frame measured every mark"),
        "final_translation_error_mm": "number",
        "final_rotation_error_deg": "number",
        "max_tracking_error_px": ("number", "null where no reference is tracked (classical baselines)"),
        "min_margin_px": "number",
        "max_distance_m": "number",
        "initial_distance_m": "number",
        "max_joint_velocity": "number",
        "iterations": "integer",
        "sim_time_s": "number",
        "wall_time_s": "number",
        "rate_hz": "number",
    },
    "How the closed loop ended, and its summary metrics.",
)

define_record_schema(
    ANALYSIS_METRICS,
    {"metrics_json": "string"},
    "The metrics.json written by analyze, as a JSON string.",
)
