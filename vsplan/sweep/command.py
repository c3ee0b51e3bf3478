"""``vsplan sweep``: the function the Typer CLI registers (the CLI itself lives in :mod:`vsplan.cli`)."""

from __future__ import annotations

import sys
from pathlib import Path

from vsplan.sweep.report import summary_table, write_report
from vsplan.sweep.run import read_rows, run_sweep
from vsplan.sweep.sweep_config import load_sweep_config


def sweep_main(
    config: Path,
    out: Path,
    scheduler: str | None = None,
    workers: int | None = None,
    logs: bool = False,
    quiet: bool = False,
) -> int:
    """Run (or resume) the sweep of ``config`` into ``out``, write the report, print the success table.

    Parameters
    ----------
    config : Path
        Sweep TOML file (:class:`vsplan.sweep.sweep_config.SweepConfig`).
    out : Path
        Output directory: ``trials.parquet``, ``summary.md``, figures, ``sweep.json`` (and ``logs/``).
    scheduler : str, optional
        ``tcp://HOST:PORT`` of a running Dask scheduler; default: an embedded LocalCluster.
    workers : int, optional
        Workers of the embedded cluster (default: one per core).
    logs : bool
        Write one MCAP log per trial to ``out/logs``.
    quiet : bool
        No progress bar (the final table is still printed).

    Returns
    -------
    int
        0 on success, 130 if interrupted (what was done is saved; rerun to resume).

    Raises
    ------
    vsplan.errors.ConfigError
        Bad config file, or ``out`` holds a sweep of another config (the CLI exits 2).
    """
    cfg = load_sweep_config(config)
    try:
        run = run_sweep(cfg, out, scheduler=scheduler, workers=workers, logs=logs, quiet=quiet)
    except KeyboardInterrupt:
        print(f"interrupted: the trials done are saved in {out}; rerun the same command to resume", file=sys.stderr)
        return 130
    summary = write_report(out)
    table = summary_table(read_rows(out))
    print(
        f"{cfg.name}: {run.new_trials} new trials ({run.done_before} already done) in {run.wall_time_s:.1f} s"
        + (f", {run.trials_per_s:.2f} trials/s on {run.workers} workers" if run.new_trials else "")
    )
    width = max(len(m) for m in table["method"])
    for r in table.itertuples():
        print(
            f"  {r.method:<{width}}  {100 * r.success_rate:5.1f}%  [{100 * r.ci_low:5.1f}, {100 * r.ci_high:5.1f}]"
            f"  ({r.converged}/{r.trials})"
        )
    print(f"report: {summary}")
    return 0
