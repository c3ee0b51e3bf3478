"""Paired pixel-noise study: the same scenes of a sweep run at fixed noise levels, method by method.

A sweep that draws the noise per trial (configs/sweeps/broad_targets_noise.toml) gives success per noise bin
on different scenes; this runs every trial of a sweep config at each of ``--levels`` (``faults.pixel_noise_px``
fixed), so a scene that converges without noise and fails with it is a failure *caused by the noise*. Printed
per method and level: the success rate (Wilson 95 %), its difference to the noise-free rate on the same scenes
(points), the outcome classes, and the scenes lost to the noise alone (converged at level 0, not at the level)
by outcome. One process, trials in order (the machine is shared: no workers).

Run: ``.venv/bin/python experiments/noise_paired.py configs/sweeps/broad_targets.toml --methods vs25d
--levels 0 0.1 0.3 [--trials 1000] [--json]`` (``--json``: the table on stderr, one JSON object on stdout).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections import Counter

from vsplan.sweep.report import wilson_interval
from vsplan.sweep.sweep_config import load_sweep_config
from vsplan.sweep.trial import run_trial


def run_levels(config: str, methods: list[str], levels: list[float], trials: int) -> dict[float, dict[int, dict]]:
    """``{level: {trial: {method: row}}}`` for every level (level 0 first, for the pairing)."""
    out: dict[float, dict[int, dict]] = {}
    for level in levels:
        cfg = load_sweep_config(config, {"methods": methods, "faults.pixel_noise_px": level, "trials": trials})
        out[level] = {t: {r["method"]: r for r in run_trial(cfg, t)} for t in range(trials)}
    return out


def summarize(rows: dict[float, dict[int, dict]], methods: list[str]) -> dict[str, dict[str, dict]]:
    """Per method and level: rate, interval, outcome classes, points vs level 0, noise-only losses by outcome."""
    levels = sorted(rows)
    base = levels[0]
    out: dict[str, dict[str, dict]] = {}
    for m in methods:
        out[m] = {}
        ok0 = {t for t, r in rows[base].items() if r[m]["outcome"] == "converged"}
        valid = [t for t, r in rows[base].items() if r[m]["outcome"] != "invalid_scenario"]
        for level in levels:
            rr = rows[level]
            ok = {t for t in valid if rr[t][m]["outcome"] == "converged"}
            lo, hi = wilson_interval(len(ok), len(valid))
            lost = Counter(rr[t][m]["category"] for t in ok0 - ok)
            out[m][f"{level:g}"] = {
                "trials": len(valid), "converged": len(ok), "rate": len(ok) / len(valid), "ci": [lo, hi],
                "points_vs_noise_free": 100.0 * (len(ok) - len(ok0)) / len(valid),
                "outcomes": dict(Counter(rr[t][m]["category"] for t in valid)),
                "lost_to_noise_alone": dict(lost), "gained": len(ok - ok0),
            }  # fmt: skip
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("config", help="sweep config (TOML)")
    parser.add_argument("--methods", nargs="+", required=True)
    parser.add_argument("--levels", nargs="+", type=float, default=[0.0, 0.1, 0.3], help="noise sigma (px)")
    parser.add_argument("--trials", type=int, default=None, help="default: the config's")
    parser.add_argument("--json", action="store_true", help="one JSON object on stdout (the table on stderr)")
    a = parser.parse_args()
    levels = sorted(set(a.levels) | {0.0})
    trials = a.trials if a.trials is not None else load_sweep_config(a.config).trials
    table = summarize(run_levels(a.config, a.methods, levels, trials), a.methods)
    text = sys.stderr if a.json else sys.stdout
    print(f"{a.config}: {trials} trials, the same scenes at each noise level", file=text)
    print("method | noise px | converged | rate [95% CI] | points vs 0 px | outcomes | lost to the noise alone",
          file=text)  # fmt: skip
    for m, per in table.items():
        for level, r in per.items():
            print(f"{m} | {level} | {r['converged']}/{r['trials']} | {100 * r['rate']:.1f}% "
                  f"[{100 * r['ci'][0]:.1f}, {100 * r['ci'][1]:.1f}] | {r['points_vs_noise_free']:+.1f} | "
                  f"{r['outcomes']} | {r['lost_to_noise_alone']}", file=text)  # fmt: skip
    if a.json:
        print(json.dumps({"config": a.config, "trials": trials, "methods": table}))


if __name__ == "__main__":
    main()
