"""Reproduce the paper's figures: run every ``configs/paper/*.toml`` case and write ``figures/``.

Usage (what ``make reproduce-figures`` runs)::

    python experiments/reproduce_figures.py [--configs configs/paper] [--runs runs/paper] [--figures figures]
                                            [--jobs 2]

For each case it runs ``vsplan run`` (calibrate, plan, servo, analyze) in its own process, two at a time on
this 2-core machine, then writes ``figures/<case>.png`` (the four panels), ``figures/fig4c_planned.png``,
``figures/summary.md`` (one row per case, and the distance between the planned trajectories of Figures 6
and 7) and ``figures/summary.json``. Every number in them comes from the runs' logs.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

from vsplan.logging import read_mcap


def run_case(config: Path, run_dir: Path) -> tuple[str, int, float, str]:
    """``vsplan run`` of one config in a subprocess; returns (name, exit code, wall s, stderr tail)."""
    t0 = time.perf_counter()
    env = dict(os.environ, OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    proc = subprocess.run(
        [sys.executable, "-m", "vsplan", "run", "--config", str(config), "--out", str(run_dir), "--force", "--quiet"],
        capture_output=True,
        text=True,
        env=env,
        check=False,
    )
    return config.stem, proc.returncode, time.perf_counter() - t0, (proc.stderr or "")[-2000:]


def planned_features(run_dir: Path) -> np.ndarray:
    """Planned s*_k of a run, shape (steps, N, 2) px, from its plan.mcap."""
    return read_mcap(run_dir / "plan.mcap", topics=["/plan/features"]).array("/plan/features", "s_star")


def distance_at_equal_path_parameter(a: np.ndarray, b: np.ndarray, samples: int = 1001) -> float:
    """Max distance (px) between two image trajectories resampled at equal normalized image arc length."""

    def resample(f: np.ndarray) -> np.ndarray:
        flat = f.reshape(len(f), -1)
        d = np.linalg.norm(np.diff(flat, axis=0), axis=1)
        c = np.concatenate(([0.0], np.cumsum(d)))
        lam = c / c[-1]
        u = np.linspace(0, 1, samples)
        return np.stack([np.interp(u, lam, flat[:, i]) for i in range(flat.shape[1])], axis=1).reshape(samples, -1, 2)

    return float(np.linalg.norm(resample(a) - resample(b), axis=2).max())


def fmt(x, nd=2) -> str:
    """Table cell."""
    if x is None:
        return "-"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, float):
        return f"{x:.{nd}f}"
    return str(x)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--configs", type=Path, default=Path("configs/paper"))
    ap.add_argument("--runs", type=Path, default=Path("runs/paper"))
    ap.add_argument("--figures", type=Path, default=Path("figures"))
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args(argv)
    configs = sorted(args.configs.glob("*.toml"))
    if not configs:
        print(f"no configs in {args.configs}", file=sys.stderr)
        return 2
    args.figures.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        results = list(pool.map(lambda c: run_case(c, args.runs / c.stem), configs))
    total = time.perf_counter() - t0
    failed = [(n, rc, e) for n, rc, _, e in results if rc != 0]
    for name, rc, tail in failed:
        print(f"case {name} failed with exit code {rc}:\n{tail}", file=sys.stderr)
    rows = []
    for name, rc, wall, _ in results:
        if rc != 0:
            continue
        run_dir = args.runs / name
        m = json.loads((run_dir / "analyze" / "metrics.json").read_text())
        m["case"] = name
        m["case_wall_time_s"] = wall
        rows.append(m)
        shutil.copyfile(run_dir / "analyze" / "figure.png", args.figures / f"{name}.png")
        if (run_dir / "analyze" / "joints.png").exists():  # the arm cases: joints against their limits
            shutil.copyfile(run_dir / "analyze" / "joints.png", args.figures / f"{name}_joints.png")
        if name.startswith("fig4c") and (run_dir / "analyze" / "planned_trajectories.png").exists():
            shutil.copyfile(run_dir / "analyze" / "planned_trajectories.png", args.figures / "fig4c_planned.png")
    extra = {}
    fig6, fig7 = args.runs / "fig6_planar", args.runs / "fig7_planar_20pct_error"
    if (fig6 / "plan.mcap").exists() and (fig7 / "plan.mcap").exists():
        a, b = planned_features(fig6), planned_features(fig7)
        extra["fig6_fig7_planned_max_distance_px"] = distance_at_equal_path_parameter(a, b)
        path_len = float(np.linalg.norm(np.diff(a, axis=0), axis=2).sum(axis=0).max())
        extra["fig6_planned_longest_point_path_px"] = path_len
    lines = [
        "# vsplan: the paper's cases (Mezouar & Chaumette 2000, sec. 5)",
        "",
        "Produced by `make reproduce-figures` (experiments/reproduce_figures.py) from the runs' MCAP logs.",
        "Centroid noise: the rendered camera's sensor model ([sensor], on by default) at rest at the initial "
        "pose, the largest per-mark std (px).",
        f"Total wall time: {total:.0f} s for {len(configs)} cases ({args.jobs} in parallel).",
        "",
        "| case | method | outcome | final error (px) | final error (mm) | final error (deg) | max tracking "
        "error (px) | min image margin (px) | planned min margin (px) | iterations | centroid noise (px) |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for m in rows:
        lines.append(
            f"| {m['case']} | {m['method']} | {m['outcome']} | {fmt(m['final_feature_error_px'])} | "
            f"{fmt(m['final_translation_error_mm'])} | {fmt(m['final_rotation_error_deg'], 3)} | "
            f"{fmt(m['max_tracking_error_px'])} | {fmt(m['min_image_margin_px'], 1)} | "
            f"{fmt(m['planned_min_image_margin_px'], 1)} | {m['iterations']} | "
            f"{fmt(m.get('centroid_noise_max_px'), 4)} |"
        )
    arms = [m for m in rows if m.get("robot") not in (None, "gantry")]
    if arms:
        lines += [
            "",
            "Arm cases (`*_joints.png`: joints against their limits along the plan and the servo):",
            "",
            "| case | robot | actuation | outcome | max tracking error (px) | min joint margin planned / executed "
            "(rad) | velocity-saturated frames |",
            "|---|---|---|---|---|---|---|",
        ]
        for m in arms:
            lines.append(
                f"| {m['case']} | {m['robot']} | {m.get('actuation', '')} | {m['outcome']} | "
                f"{fmt(m['max_tracking_error_px'])} | {fmt(m.get('planned_min_joint_limit_margin_rad'), 3)} / "
                f"{fmt(m.get('min_joint_limit_margin_rad'), 3)} | {m.get('velocity_saturated_frames', '')} |"
            )
    if "fig6_fig7_planned_max_distance_px" in extra:
        lines += [
            "",
            "Planned trajectories of Figure 6 (calibrated) and Figure 7 (+20% on fx, fy, u0, v0 and d*), compared "
            "at equal normalized image arc length: max distance "
            f"{extra['fig6_fig7_planned_max_distance_px']:.1f} px (the longest planned point path is "
            f"{extra['fig6_planned_longest_point_path_px']:.0f} px).",
        ]
    if failed:
        lines += ["", "Cases that did not run: " + ", ".join(n for n, _, _ in failed)]
    (args.figures / "summary.md").write_text("\n".join(lines) + "\n")
    (args.figures / "summary.json").write_text(
        json.dumps({"cases": rows, **extra, "total_wall_time_s": total}, indent=2, default=str) + "\n"
    )
    print("\n".join(lines))
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
