"""The vsplan record schemas the stages write (declared once, used by writers and the analysis)."""

from __future__ import annotations

from vsplan.logging import CALIBRATION, PLAN_FEATURES, PLAN_STATE, SERVO_OUTCOME, SERVO_STATE, define_record_schema

PLAN_RESULT = "vsplan.PlanResult"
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
        "hand_eye_error_mm": "number",
        "hand_eye_error_deg": "number",
        "d_star_true_m": "number",
        "d_star_hat_m": "number",
        "injected_d_star_error": "number",
    },
    "Calibration result: true, estimated and used intrinsics (px), hand-eye (m), d* (m). "
    "intrinsics_estimation_error = estimate/truth - 1 for fx, fy, u0, v0.",
)

define_record_schema(
    PLAN_RESULT,
    {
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
        "n_star": "number[3]",
        "endpoint_residual_px": "number[2]",
        "alpha_px": "number",
        "repulsion": "boolean",
        "plan_dt_s": "number",
        "planning_time_s": "number",
        "min_margin_px": "number",
        "robot": "string",
        "min_joint_limit_margin_rad": "number",
    },
    "Planner input (measured initial/desired features, px) and result summary. method 'none' = no plan.",
)

define_record_schema(
    PLAN_FEATURES,
    {
        "k": "integer",
        "path_parameter": "number",
        "s_star": "number[][2]",
        "z_star_m": "number[]",
        "rho": "number[]",
    },
    "Planned image points s*_k (px) and depths: Z*_k (m, known target) or rho_k = Z/d* (planar).",
)

define_record_schema(
    PLAN_STATE,
    {
        "k": "integer",
        "upsilon": "number[6]",
        "force_attractive": "number[6]",
        "force_repulsive": "number[6]",
        "margin_px": "number",
        "step_length": "number",
        "joint_positions": "number[]",
    },
    "Planner state per step: Upsilon_k = [t, u theta], forces (Eq. 2, 3), smallest image margin (px), the robot's "
    "joints along the plan (rad or m; vsplan.planning.joint_limits.planned_joints).",
)

define_record_schema(
    SERVO_STATE,
    {
        "k": "integer",
        "s": "number[][2]",
        "s_star": "number[][2]",
        "error_px": "number",
        "tracking_error_px": "number",
        "twist": "number[6]",
        "joint_positions": "number[]",
        "joint_velocities": "number[]",
        "wMc": "number[4][4]",
        "translation_error_mm": "number",
        "rotation_error_deg": "number",
        "margin_px": "number",
        "projected_margin_px": "number",
        "distance_m": "number",
        "lost": "boolean",
        "lambda": "number",
        "phase": "string",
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
        "final_error_px": "number",
        "final_translation_error_mm": "number",
        "final_rotation_error_deg": "number",
        "max_tracking_error_px": "number",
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
