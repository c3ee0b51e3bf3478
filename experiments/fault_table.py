"""Measure the injected faults ([faults] of the config) on the paper's case and print a Markdown table.

Calibrate and plan once (configs/paper/fig5_known_target.toml by default: known target, 640x480), then run
the servo and analyze stages once per fault setting, each in its own run directory under ``--runs``.

    .venv/bin/python experiments/fault_table.py [--config CFG] [--runs runs/faults] [--force]
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

from vsplan.config import load_config
from vsplan.stages.analyze import run_analyze
from vsplan.stages.calibrate import run_calibrate
from vsplan.stages.plan import run_plan
from vsplan.stages.servo import run_servo_stage

#: (fault, setting shown, config overrides)
SETTINGS: list[tuple[str, str, dict[str, object]]] = [
    ("none", "-", {}),
    ("pixel noise", "0.5 px", {"faults.pixel_noise_px": 0.5}),
    ("pixel noise", "2 px", {"faults.pixel_noise_px": 2.0}),
    ("dropped frames", "10 %", {"faults.drop_fraction": 0.1}),
    ("dropped frames", "30 %", {"faults.drop_fraction": 0.3}),
    ("latency", "1 frame", {"faults.latency_frames": 1}),
    ("occlusion", "mark 2, frames 50-59", {"faults.occlude_mark": 2, "faults.occlude_start_frame": 50,
                                          "faults.occlude_frames": 10, "servo.max_occlusion_s": 1.0}),
    ("occlusion", "marks 1, 2, frames 50-59", {"faults.occlude_mark": [1, 2], "faults.occlude_start_frame": 50,
                                              "faults.occlude_frames": 10, "servo.max_occlusion_s": 1.0}),
    ("push", "0.2 m/s x, 20 deg/s y for 0.2 s at 2 s", {
        "faults.push_time_s": 2.0, "faults.push_duration_s": 0.2, "faults.push_twist": [0.2, 0, 0, 0, 20.0, 0],
        "servo.replan_px": 20.0}),
    ("push, no replanning", "same", {
        "faults.push_time_s": 2.0, "faults.push_duration_s": 0.2, "faults.push_twist": [0.2, 0, 0, 0, 20.0, 0]}),
    ("target move", "40 mm x, 10 deg z, from 2 s over 0.5 s", {
        "faults.target_move_time_s": 2.0, "faults.target_move_t_mm": [40.0, 0, 0],
        "faults.target_move_rotvec_deg": [0, 0, 10.0], "servo.replan_px": 10.0}),
    ("target move, no replanning", "same", {
        "faults.target_move_time_s": 2.0, "faults.target_move_t_mm": [40.0, 0, 0],
        "faults.target_move_rotvec_deg": [0, 0, 10.0]}),
]  # fmt: skip


def _fmt(x: object, digits: int = 2) -> str:
    return "-" if x is None else f"{x:.{digits}f}" if isinstance(x, float) else str(x)


def main(argv: list[str] | None = None) -> int:
    """Run every setting and print the table."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, default=Path("configs/paper/fig5_known_target.toml"))
    ap.add_argument("--runs", type=Path, default=Path("runs/faults"))
    ap.add_argument("--force", action="store_true", help="overwrite earlier runs")
    args = ap.parse_args(argv)

    base = args.runs / "base"
    cfg = load_config(args.config)
    run_calibrate(cfg, base, force=args.force)
    run_plan(cfg, base, force=args.force)
    w, h = cfg.camera.width, cfg.camera.height
    rows = []
    for i, (fault, setting, over) in enumerate(SETTINGS):
        out = args.runs / f"{i}_{fault.replace(' ', '_')}"
        out.mkdir(parents=True, exist_ok=True)
        for name in ("calibrate.mcap", "plan.mcap"):
            shutil.copy(base / name, out / name)
        t0 = time.perf_counter()
        res = run_servo_stage(load_config(args.config, over), out, force=args.force)
        m = run_analyze(out, force=args.force)
        m["replans"] = len(res.events)
        rows.append((fault, setting, m, time.perf_counter() - t0))
    print(f"Faults on {args.config} ({w}x{h}), seed {cfg.seed}:\n")
    print("| fault | setting | outcome | frames | final error (px) | final pose error (mm / deg) "
          "| max tracking error (px) | replans |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    for fault, setting, m, _ in rows:
        pose = f"{_fmt(m['final_translation_error_mm'])} / {_fmt(m['final_rotation_error_deg'], 3)}"
        print(f"| {fault} | {setting} | {m['outcome']} | {m['outcome_frame']} | "
              f"{_fmt(m['final_feature_error_px'])} | {pose} | {_fmt(m['max_tracking_error_px'])} | "
              f"{m['replans']} |")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
