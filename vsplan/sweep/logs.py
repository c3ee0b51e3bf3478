"""Optional per-trial MCAP logs of a sweep (``vsplan sweep --logs``).

One file per trial, ``DIR/logs/trial-XXXXXX.mcap``, written with :class:`vsplan.logging.McapLogWriter`:

* ``/servo/state`` (:data:`SWEEP_SERVO_STATE`): one record per frame and method (``method`` field; in
  Foxglove plot e.g. ``/servo/state{method=="pbvs"}.error_px``);
* ``/servo/outcome`` (:data:`SWEEP_SERVO_OUTCOME`): one record per method, at the method's last frame.

The ``vsplan.run`` metadata holds the sweep config, its seed and the trial index.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

from vsplan.logging import McapLogWriter, define_record_schema
from vsplan.servo.loop import ServoResult
from vsplan.sweep.scenarios import Scenario
from vsplan.sweep.sweep_config import SweepConfig

SWEEP_SERVO_STATE = "vsplan.SweepServoState"
SWEEP_SERVO_OUTCOME = "vsplan.SweepServoOutcome"

define_record_schema(
    SWEEP_SERVO_STATE,
    {
        "trial": "integer",
        "method": "string",
        "k": "integer",
        "s": "number[][2]",
        "s_star": "number[][2]",
        "error_px": "number",
        "tracking_error_px": "number",
        "twist": "number[6]",
        "translation_error_mm": "number",
        "rotation_error_deg": "number",
        "margin_px": "number",
        "distance_m": "number",
        "lost": "boolean",
    },
    "Sweep trial, one method's closed loop per frame: measured s and reference s* (px), twist (m/s, rad/s), "
    "pose error to the goal, smallest image margin (px), camera-target distance (m).",
)

define_record_schema(
    SWEEP_SERVO_OUTCOME,
    {
        "trial": "integer",
        "method": "string",
        "outcome": "string",
        "message": "string",
        "frames": "integer",
        "final_error_px": "number",
        "final_translation_error_mm": "number",
        "final_rotation_error_deg": "number",
        "max_tracking_error_px": "number",
        "min_margin_px": "number",
        "max_distance_m": "number",
        "sim_time_s": "number",
        "wall_time_s": "number",
    },
    "How one method's run of a sweep trial ended (planning_failed:<status> when it never started).",
)


def write_trial_log(
    path: Path, cfg: SweepConfig, sc: Scenario, results: list[tuple[str, ServoResult | None, dict[str, Any]]]
) -> Path:
    """Write one trial's log (overwriting a previous one of the same trial).

    Parameters
    ----------
    path : Path
    cfg : SweepConfig
    sc : Scenario
    results : list of (method, ServoResult or None, row)
        ``None`` where the method never servoed (planning failure, error).

    Returns
    -------
    Path
    """
    with McapLogWriter(path, stage="sweep_trial", config=cfg, seed=cfg.seed, overwrite=True) as log:
        log.add_metadata("vsplan.sweep_trial", {"trial": str(sc.trial), "name": cfg.name})
        for method, res, row in results:
            t_end = 0.0
            if res is not None:
                rec = res.record
                for i in range(len(rec["t"])):
                    t = float(rec["t"][i])
                    log.write("/servo/state", SWEEP_SERVO_STATE, t, {
                        "trial": sc.trial, "method": method, "k": int(rec["k"][i]), "s": rec["s"][i],
                        "s_star": rec["s_star"][i], "error_px": rec["error_px"][i],
                        "tracking_error_px": rec["tracking_error_px"][i], "twist": rec["twist"][i],
                        "translation_error_mm": 1e3 * rec["translation_error_m"][i],
                        "rotation_error_deg": math.degrees(rec["rotation_error_rad"][i]),
                        "margin_px": rec["margin_px"][i], "distance_m": rec["distance_m"][i],
                        "lost": bool(rec["lost"][i]),
                    })  # fmt: skip
                t_end = float(rec["t"][-1])
            log.write("/servo/outcome", SWEEP_SERVO_OUTCOME, t_end, {
                "trial": sc.trial, "method": method, "outcome": row["outcome"], "message": row["message"],
                "frames": 0 if res is None else len(res.record["t"]),
                **{k: float(row[k]) for k in ("final_error_px", "final_translation_error_mm",
                                              "final_rotation_error_deg", "max_tracking_error_px",
                                              "min_margin_px", "max_distance_m", "sim_time_s", "wall_time_s")},
            })  # fmt: skip
    return path
