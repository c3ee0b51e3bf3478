"""Running a sweep on Dask distributed, with resumable, streamed results.

:func:`run_sweep` splits the trials still to do into batches (one Dask task = ``batch_size`` trials of
:func:`vsplan.sweep.trial.run_trials`, coarse enough that scheduling costs little), keeps about two tasks
per worker in flight, and writes each finished task's rows at once to ``DIR/parts/part-<first>.parquet``
(atomically: written under a temporary name, then renamed). At the end -- or when interrupted -- the parts
are consolidated into ``DIR/trials.parquet``. A rerun in the same directory skips every trial already in
``trials.parquet`` or in a part, so an interrupted sweep resumes where it stopped and a sweep can be
extended to more trials (trial ``i``'s scenario does not depend on the number of trials).

Output directory::

    DIR/sweep.json        the config (its fingerprint must match on a rerun) + one entry per run
    DIR/trials.parquet    one row per (trial, method)
    DIR/parts/            rows of tasks finished but not yet consolidated
    DIR/logs/             per-trial MCAP logs (logs=True)

Cluster: by default an embedded ``LocalCluster(n_workers=<cores>, threads_per_worker=1, processes=True)``
whose workers run with ``OMP/OPENBLAS/MKL_NUM_THREADS=1`` and without Dask's statistical profiler
(:data:`WORKER_CONFIG`); ``scheduler="tcp://HOST:PORT"`` uses an existing
cluster instead (its workers must import the same vsplan, and with ``logs=True`` see ``DIR``).
"""

from __future__ import annotations

import json
import math
import os
import time
from collections import Counter
from collections.abc import Iterable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import pandas as pd

from vsplan.config import ConfigError
from vsplan.sweep.scenarios import draw_scenario, trial_count
from vsplan.sweep.sweep_config import SweepConfig
from vsplan.sweep.trial import run_trials, warm_up

TRIALS_FILE = "trials.parquet"
SWEEP_FILE = "sweep.json"
PARTS_DIR = "parts"
LOGS_DIR = "logs"

#: Environment of the embedded cluster's workers: one BLAS/OpenMP thread per single-threaded worker.
WORKER_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "NUMBA_NUM_THREADS": "1"}
#: Dask configuration of the embedded cluster's workers: no statistical profiler (a thread sampling the task's
#: stack every 10 ms for the dashboard; it took 4-9 % of a worker's CPU and slowed its task thread by taking
#: the GIL: paper_random_targets, 1 worker, 30-40 trials, process CPU per trial 106 -> 93 ms at load 6).
WORKER_CONFIG = {"distributed.worker.profile.enabled": False}


@dataclass
class SweepRun:
    """What one call of :func:`run_sweep` did.

    Attributes
    ----------
    out : Path
    trials : int
        Trials of the sweep (``cfg.trials``, or the scenario file's rows).
    done_before : int
        Trials found already done in ``out`` (skipped).
    new_trials : int
        Trials run by this call.
    workers : int
        Dask workers used (0 if nothing had to run).
    batch_size : int
        Trials per task.
    wall_time_s : float
        From the call to the consolidated ``trials.parquet`` (cluster start included).
    compute_time_s : float
        From the first submitted task to the last result (cluster start and the workers' warm-up excluded:
        their imports and the planner's compiled kernel, :func:`vsplan.sweep.trial.warm_up`).
    trials_per_s : float
        ``new_trials / compute_time_s`` (NaN if nothing ran).
    interrupted : bool
        The run was stopped (Ctrl-C) before every trial was done; what was done is saved.
    """

    out: Path
    trials: int
    done_before: int
    new_trials: int
    workers: int
    batch_size: int
    wall_time_s: float
    compute_time_s: float
    trials_per_s: float
    interrupted: bool = False

    def as_dict(self) -> dict[str, Any]:
        """JSON-able form (for ``sweep.json``)."""
        d = asdict(self)
        d["out"] = str(self.out)
        return {k: None if isinstance(v, float) and not math.isfinite(v) else v for k, v in d.items()}


def default_workers() -> int:
    """The number of cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not on Linux
        return os.cpu_count() or 1


def default_batch_size(pending: int, workers: int) -> int:
    """Trials per task: about 20 tasks per worker, at most 10 trials per task (so the tail stays short)."""
    return max(1, min(10, math.ceil(pending / (20 * max(1, workers)))))


def read_rows(out: Path) -> pd.DataFrame:
    """Every row in ``out`` (``trials.parquet`` and the unconsolidated parts), one per (trial, method).

    Duplicates (a part already consolidated when a run stopped between the two steps) are dropped.
    """
    frames = []
    main = out / TRIALS_FILE
    if main.is_file():
        frames.append(pd.read_parquet(main))
    parts = sorted((out / PARTS_DIR).glob("part-*.parquet")) if (out / PARTS_DIR).is_dir() else []
    frames.extend(pd.read_parquet(p) for p in parts)
    frames = [f for f in frames if len(f)]
    if not frames:
        return pd.DataFrame()
    df = pd.concat(frames, ignore_index=True)
    df = df.drop_duplicates(subset=["trial", "method"], keep="first")
    return df.sort_values(["trial", "method"], kind="stable").reset_index(drop=True)


def done_trials(out: Path, methods: Iterable[str]) -> set[int]:
    """Trials of ``out`` that have a row for every method in ``methods``."""
    df = read_rows(out)
    if df.empty:
        return set()
    want = set(methods)
    got = df.groupby("trial")["method"].agg(set)
    return {int(t) for t, m in got.items() if want <= m}


def _atomic_parquet(df: pd.DataFrame, path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    df.to_parquet(tmp, index=False)
    os.replace(tmp, path)


def consolidate(out: Path) -> pd.DataFrame:
    """Merge the parts into ``trials.parquet`` (atomically), then delete them; returns all rows."""
    df = read_rows(out)
    parts = sorted((out / PARTS_DIR).glob("part-*.parquet")) if (out / PARTS_DIR).is_dir() else []
    if parts or not (out / TRIALS_FILE).exists():
        if not df.empty:
            _atomic_parquet(df, out / TRIALS_FILE)
        for p in parts:
            p.unlink()
    if (out / PARTS_DIR).is_dir() and not any((out / PARTS_DIR).iterdir()):
        (out / PARTS_DIR).rmdir()
    return df


def _check_sweep_file(cfg: SweepConfig, out: Path) -> dict[str, Any]:
    """Load ``sweep.json`` (or start one); refuse an output directory of another sweep."""
    path = out / SWEEP_FILE
    fp = cfg.fingerprint()
    if path.is_file():
        try:
            meta = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError) as exc:
            raise ConfigError(f"{path}: unreadable sweep record ({exc}); use another --out") from None
        old = meta.get("fingerprint", {})
        if old != fp:
            diff = sorted(k for k in set(old) | set(fp) if old.get(k) != fp.get(k))
            raise ConfigError(
                f"{out} holds a sweep with a different config (differs in: {', '.join(diff)}); "
                "only `trials` and `batch_size` may change on a rerun -- use another output directory"
            )
        meta["config"] = cfg.model_dump(mode="json")
        return meta
    return {"name": cfg.name, "fingerprint": fp, "config": cfg.model_dump(mode="json"), "runs": []}


def _write_json(path: Path, data: dict[str, Any]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=True))
    os.replace(tmp, path)


class _Progress:
    """A rich progress bar on stderr: trials done / total, and the running success rate per method."""

    def __init__(self, total: int, done: int, methods: list[str], quiet: bool) -> None:
        self.methods = methods
        self.ok: Counter[str] = Counter()
        self.n: Counter[str] = Counter()
        self._bar = None
        if quiet:
            return
        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        self._bar = Progress(
            TextColumn("[bold]sweep"), BarColumn(), MofNCompleteColumn(), TextColumn("trials"),
            TimeElapsedColumn(), TextColumn("{task.fields[rates]}"),
            console=Console(stderr=True), transient=False, refresh_per_second=4,
        )  # fmt: skip
        self._task = self._bar.add_task("sweep", total=total, completed=done, rates="")
        self._bar.start()

    def update(self, rows: list[dict[str, Any]], trials: int) -> None:
        for r in rows:
            self.n[r["method"]] += 1
            self.ok[r["method"]] += r["outcome"] == "converged"
        if self._bar is not None:
            rates = "  ".join(f"{m} {100.0 * self.ok[m] / self.n[m]:.0f}%" for m in self.methods if self.n[m])
            self._bar.update(self._task, advance=trials, rates=rates)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()


def _client(scheduler: str | None, workers: int) -> tuple[Any, Any, int]:
    """A Dask client: to ``scheduler`` or to a new embedded LocalCluster. Returns (client, cluster, workers)."""
    import logging

    from distributed import Client, LocalCluster

    if scheduler is not None:
        client = Client(scheduler, timeout="30s")
        n = len(client.scheduler_info(n_workers=-1).get("workers", {})) or 1
        return client, None, n
    import dask

    with dask.config.set(WORKER_CONFIG):  # read by the nannies as they start the workers
        cluster = LocalCluster(
            n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
            dashboard_address="127.0.0.1:0", silence_logs=logging.ERROR, env=dict(WORKER_ENV),
        )  # fmt: skip
    return Client(cluster), cluster, workers


def run_sweep(
    cfg: SweepConfig,
    out: str | Path,
    *,
    scheduler: str | None = None,
    workers: int | None = None,
    logs: bool = False,
    quiet: bool = False,
    batch_size: int | None = None,
) -> SweepRun:
    """Run (or resume) a sweep into ``out``.

    Parameters
    ----------
    cfg : SweepConfig
    out : str or Path
        Output directory (created). A directory of another sweep (different fingerprint) is refused.
    scheduler : str, optional
        ``"tcp://HOST:PORT"`` of a running Dask scheduler; default: an embedded LocalCluster.
    workers : int, optional
        Workers of the embedded cluster (default: the cores of this machine). Ignored with ``scheduler``.
    logs : bool
        Write per-trial MCAP logs to ``out/logs`` (trials already done are not rerun to log them).
    quiet : bool
        No progress bar.
    batch_size : int, optional
        Trials per task; default ``cfg.batch_size`` or :func:`default_batch_size`.

    Returns
    -------
    SweepRun

    Raises
    ------
    ConfigError
        ``out`` holds another sweep, or the scenario distributions never keep the target in view
        (:class:`~vsplan.errors.ScenarioDrawError`, checked on trial 0 before any cluster starts).
    """
    t_start = time.perf_counter()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    meta = _check_sweep_file(cfg, out)
    _write_json(out / SWEEP_FILE, meta)
    n_trials = trial_count(cfg)  # a bad scenario file fails here (ScenarioFileError is a ConfigError)
    draw_scenario(cfg, 0)  # fail fast on impossible distributions (ScenarioDrawError is a ConfigError)
    done = done_trials(out, cfg.methods)
    pending = [i for i in range(n_trials) if i not in done]
    n_done_before = n_trials - len(pending)
    n_workers = 0
    bs = batch_size or cfg.batch_size or default_batch_size(len(pending), workers or default_workers())
    new = 0
    interrupted = False
    t_compute = 0.0
    if pending:
        (out / PARTS_DIR).mkdir(exist_ok=True)
        log_dir = None
        if logs:
            (out / LOGS_DIR).mkdir(exist_ok=True)
            log_dir = str((out / LOGS_DIR).resolve())
        client, cluster, n_workers = _client(scheduler, workers or default_workers())
        if batch_size is None and cfg.batch_size is None:
            bs = default_batch_size(len(pending), n_workers)
        batches = [pending[i : i + bs] for i in range(0, len(pending), bs)]
        progress = _Progress(n_trials, n_done_before, list(cfg.methods), quiet)
        try:
            new, t_compute = _execute(client, cfg, batches, n_workers, log_dir, out, progress)
        except KeyboardInterrupt:
            interrupted = True
        finally:
            progress.close()
            client.close()
            if cluster is not None:
                cluster.close()
            consolidate(out)  # also when a task failed: the finished trials stay done
            if interrupted:
                new = len(done_trials(out, cfg.methods)) - n_done_before
    else:
        consolidate(out)
    wall = time.perf_counter() - t_start
    run = SweepRun(out, n_trials, n_done_before, new, n_workers, bs, wall, t_compute,
                   new / t_compute if new and t_compute > 0 else math.nan, interrupted)  # fmt: skip
    meta["runs"].append(run.as_dict() | {"scheduler": scheduler or "local", "logs": bool(logs)})
    _write_json(out / SWEEP_FILE, meta)
    if interrupted:
        raise KeyboardInterrupt
    return run


def _execute(
    client: Any,
    cfg: SweepConfig,
    batches: list[list[int]],
    n_workers: int,
    log_dir: str | None,
    out: Path,
    progress: _Progress,
) -> tuple[int, float]:
    """Submit the batches (about two per worker in flight), write each result as a part. (trials, seconds)."""
    from distributed import as_completed

    [cfg_future] = client.scatter([cfg], broadcast=True)
    client.run(warm_up)  # every worker's imports and compiled kernel, before the clock (like the cluster start)
    queue = list(reversed(batches))
    in_flight = max(2, 2 * n_workers)
    t0 = time.perf_counter()
    first = [client.submit(run_trials, cfg_future, queue.pop(), log_dir, pure=False)
             for _ in range(min(in_flight, len(queue)))]  # fmt: skip
    seq = as_completed(first, with_results=True)
    n = 0
    for _future, rows in seq:
        trials = sorted({r["trial"] for r in rows})
        _atomic_parquet(pd.DataFrame(rows), out / PARTS_DIR / f"part-{trials[0]:08d}.parquet")
        n += len(trials)
        progress.update(rows, len(trials))
        if queue:
            seq.add(client.submit(run_trials, cfg_future, queue.pop(), log_dir, pure=False))
    return n, time.perf_counter() - t0
