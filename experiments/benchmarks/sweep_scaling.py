"""Scaling of ``vsplan sweep`` with the number of local Dask workers (projection mode).

Runs the same sweep (the same trials of the same config) with each worker count of ``--workers`` on an
embedded ``LocalCluster(n_workers=N, threads_per_worker=1, processes=True)`` (workers with
``OMP/OPENBLAS/MKL_NUM_THREADS=1``), each into a fresh temporary directory, and prints per count the
trial rate over the computing time (first task submitted to last result; the cluster start and the workers'
warm-up, :func:`vsplan.sweep.trial.warm_up`, are printed apart) and the speed-up over the first count.

Because the speed-up can only be as good as the cores the machine actually gives, it first measures that:
the same pure-Python loop in 1 and in N processes at once (``machine parallel capacity``; 2.0 on two idle
cores, less when something else is running). It prints and never asserts::

    .venv/bin/python experiments/benchmarks/sweep_scaling.py [--trials 300] [--workers 1,2] [--repeats 1] \
        [--config configs/sweeps/paper_random_targets.toml] [--json]

``--json``: the table on stderr, one JSON object on stdout: ``sweep_trials_per_s`` (the largest worker count,
median over the repeats), ``sweep_trials_per_s_<N>_workers``, ``machine_parallel_capacity``.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import statistics
import sys
import tempfile
import time
from pathlib import Path

from _report import report

from vsplan.sweep.run import run_sweep
from vsplan.sweep.sweep_config import load_sweep_config

ROOT = Path(__file__).resolve().parents[2]


def _spin(n: int) -> float:
    t = time.perf_counter()
    x = 0
    for i in range(n):
        x += i
    return time.perf_counter() - t


def parallel_capacity(procs: int, n: int = 15_000_000, repeats: int = 3) -> float:
    """How many times more work ``procs`` processes do per second than one (pure-Python loop), best of
    ``repeats`` (each time measured inside the processes, so pool start-up is not counted)."""
    ctx = mp.get_context("spawn")
    best = 0.0
    with ctx.Pool(procs) as pool:
        for _ in range(repeats):
            solo = pool.apply(_spin, (n,))
            together = max(pool.map(_spin, [n] * procs, chunksize=1))
            best = max(best, procs * solo / together)
    return best


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", type=Path, default=ROOT / "configs/sweeps/paper_random_targets.toml")
    ap.add_argument("--trials", type=int, default=300)
    ap.add_argument("--workers", default="1,2", help="comma-separated worker counts")
    ap.add_argument("--batch-size", type=int, default=None, help="trials per task (default: automatic)")
    ap.add_argument("--repeats", type=int, default=1, help="runs per worker count, interleaved")
    ap.add_argument("--json", action="store_true", help="print one JSON object of the figures (table on stderr)")
    args = ap.parse_args(argv)
    with report(args.json) as figures:
        return run(args, figures)


def run(args: argparse.Namespace, figures: dict) -> int:
    """Measure and print; the figures go into ``figures``."""
    counts = [int(x) for x in args.workers.split(",")]
    cfg = load_sweep_config(args.config, {"trials": args.trials})
    print(f"config {args.config.name}: {cfg.trials} trials x {len(cfg.methods)} methods, mode {cfg.mode}")
    capacity = parallel_capacity(max(counts))
    figures["machine_parallel_capacity"] = capacity
    print(f"machine parallel capacity ({max(counts)} processes vs 1): {capacity:.2f}x")
    rates: dict[int, list[float]] = {n: [] for n in counts}
    for rep in range(args.repeats):
        for n in counts:  # interleaved, so a slow spell of the machine hits every count alike
            with tempfile.TemporaryDirectory(prefix=f"sweep_scaling_{n}_") as tmp:
                run = run_sweep(cfg, Path(tmp) / "out", workers=n, quiet=True, batch_size=args.batch_size)
            rates[n].append(run.trials_per_s)
            startup = run.wall_time_s - run.compute_time_s
            print(f"[{rep + 1}/{args.repeats}] {n} worker(s): {run.new_trials} trials in {run.compute_time_s:.1f} s "
                  f"computing (+{startup:.1f} s cluster start, warm-up, consolidation), "
                  f"{run.trials_per_s:.2f} trials/s, batch {run.batch_size} trials/task")  # fmt: skip
    base = counts[0]
    med = {n: statistics.median(r) for n, r in rates.items()}
    figures.update({f"sweep_trials_per_s_{n}_workers": v for n, v in med.items()})
    figures["sweep_trials_per_s"] = med[max(counts)]
    figures["sweep_workers"] = max(counts)
    for n in counts[1:]:
        print(
            f"speed-up {n} vs {base} worker(s): {med[n] / med[base]:.2f}x (median rates {med[n]:.2f} vs "
            f"{med[base]:.2f} trials/s over {args.repeats} repeat(s))"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
