"""Projection-sweep trials per second of this tree against a base revision (default 11f8a20), same run.

Each side runs the same trials of the same sweep config (each tree's own copy of ``--config``; the script says
whether the two copies differ) in a fresh process with one thread per BLAS (``OMP/OPENBLAS/MKL_NUM_THREADS=1``),
as one sweep worker does: :func:`vsplan.sweep.trial.warm_up` and trial ``--warm-trial`` first (not timed), then
:func:`vsplan.sweep.trial.run_trials` on ``--trials`` trials timed. The sides alternate over ``--rounds`` rounds
(base, head, base, head, ...), so a slow spell of the loaded machine hits both; the speed-up is the median of the
per-round ratios ``head / base``. The base is exported with ``git archive`` into a temporary directory (its numba
kernels compile there on the first round). Also printed: per method, the rows whose outcome differs between the
two sides (the same scenes should end the same way unless a change was meant to move them).

Run: ``.venv/bin/python experiments/benchmarks/sweep_ab.py [--base 11f8a20] [--trials 40] [--rounds 3] [--json]``
(``--json``: the table on stderr, one JSON object on stdout: ``sweep_ab_speedup``, ``head_trials_per_s``,
``base_trials_per_s``, ``outcome_differences``).
"""

from __future__ import annotations

import argparse
import io
import json
import os
import statistics
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

from _report import report

ROOT = Path(__file__).resolve().parents[2]

#: What a side's process runs: warm-up, one untimed trial, then the timed trials; prints one JSON line.
_CHILD = """
import json, sys, time
try:
    from vsplan.sweep.sweep_config import load_sweep_config
except ModuleNotFoundError:  # before the modules were renamed (11f8a20)
    from vsplan.sweep.config import load_sweep_config
from vsplan.sweep.trial import run_trials, warm_up
config, trials, warm = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
cfg = load_sweep_config(config, {"trials": max(trials, warm + 1) + 1})
warm_up()
run_trials(cfg, [warm])
todo = [t for t in range(trials + 1) if t != warm][:trials]
t0 = time.perf_counter()
rows = run_trials(cfg, todo)
wall = time.perf_counter() - t0
print(json.dumps({"wall_s": wall, "trials": len(todo),
                  "outcomes": {f"{r['trial']}:{r['method']}": r["outcome"] for r in rows}}))
"""


def export_revision(rev: str, dest: Path) -> Path:
    """``git archive rev`` of this repository unpacked into ``dest``; returns the tree's root."""
    data = subprocess.run(["git", "-C", str(ROOT), "archive", "--format=tar", rev], check=True,
                          capture_output=True).stdout  # fmt: skip
    with tarfile.open(fileobj=io.BytesIO(data)) as tar:
        tar.extractall(dest, filter="data")
    return dest


def run_side(tree: Path, config: str, trials: int, warm: int) -> dict:
    """One side's timed trials in a fresh process importing ``vsplan`` from ``tree``."""
    env = dict(os.environ, PYTHONPATH=str(tree), OMP_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1", MKL_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, "-c", _CHILD, config, str(trials), str(warm)], cwd=tree, env=env,
                          capture_output=True, text=True)  # fmt: skip
    if proc.returncode != 0:
        raise SystemExit(f"the side in {tree} failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", default="11f8a20", help="base revision (default 11f8a20)")
    ap.add_argument("--config", default="configs/sweeps/paper_random_targets.toml", help="path inside each tree")
    ap.add_argument("--trials", type=int, default=40, help="timed trials per side and round (default 40)")
    ap.add_argument("--warm-trial", type=int, default=0, help="the untimed trial run first (default 0)")
    ap.add_argument("--rounds", type=int, default=3, help="interleaved rounds (default 3)")
    ap.add_argument("--json", action="store_true", help="print one JSON object of the figures (table on stderr)")
    args = ap.parse_args()
    with report(args.json) as figures:
        run(args, figures)


def run(args: argparse.Namespace, figures: dict) -> None:
    """Measure and print; the named figures go into ``figures``."""
    with tempfile.TemporaryDirectory(prefix="sweep_ab_") as tmp:
        base = export_revision(args.base, Path(tmp))
        same = (base / args.config).read_bytes() == (ROOT / args.config).read_bytes()
        print(f"{args.config}: {args.trials} trials per side, {args.rounds} rounds, base {args.base} "
              f"({'the same config file' if same else 'the config file DIFFERS between the trees'})")  # fmt: skip
        rates: dict[str, list[float]] = {"base": [], "head": []}
        last: dict[str, dict] = {}
        for rnd in range(args.rounds):
            for side, tree in (("base", base), ("head", ROOT)):
                last[side] = run_side(tree, args.config, args.trials, args.warm_trial)
                rates[side].append(last[side]["trials"] / last[side]["wall_s"])
                print(f"  round {rnd + 1} {side}: {rates[side][-1]:.2f} trials/s ({last[side]['wall_s']:.1f} s)")
    ratios = [h / b for h, b in zip(rates["head"], rates["base"], strict=True)]
    diffs = sorted(k for k, v in last["head"]["outcomes"].items() if last["base"]["outcomes"].get(k) != v)
    figures.update({
        "sweep_ab_speedup": statistics.median(ratios),
        "head_trials_per_s": statistics.median(rates["head"]),
        "base_trials_per_s": statistics.median(rates["base"]),
        "outcome_differences": len(diffs),
        "config_identical": same,
    })  # fmt: skip
    print(f"trials/s, median over rounds: head {figures['head_trials_per_s']:.2f}, "
          f"base {figures['base_trials_per_s']:.2f}"
          f"; speed-up (median of per-round ratios) {figures['sweep_ab_speedup']:.2f}x   [target >= 1.5]")  # fmt: skip
    print(f"rows whose outcome differs: {len(diffs)}" + (f" ({', '.join(diffs[:10])})" if diffs else ""))


if __name__ == "__main__":
    main()
