"""Sweeps on Dask: a small sweep on a 2-worker LocalCluster (started here, on 127.0.0.1), the summary
table, resuming (a rerun does no new work; parts are picked up; more trials only run the new ones), the
refusal of another sweep's directory, and the CLI entry point."""

import json
import logging

import pandas as pd
import pytest
from distributed import LocalCluster

from vsplan.config import ConfigError
from vsplan.sweep.command import sweep_main
from vsplan.sweep.report import summary_table, wilson_interval
from vsplan.sweep.run import PARTS_DIR, read_rows, run_sweep
from vsplan.sweep.sweep_config import sweep_config_from_dict
from vsplan.sweep.trial import NONDETERMINISTIC_COLUMNS, run_trial, run_trials

SMALL = {
    "name": "small",
    "seed": 7,
    "trials": 6,
    "methods": ["planned_known", "ibvs_desired"],
    "target": {"side_mm": {"range": [150, 200]}, "tilt_deg": {"range": [0, 15]}},
}


@pytest.fixture(scope="module")
def scheduler():
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address="127.0.0.1:0", silence_logs=logging.ERROR) as cluster:  # fmt: skip
        yield cluster.scheduler_address


def _no_nan(name):
    raise ValueError(f"sweep.json holds {name}")


def _strip(df):
    return df.drop(columns=list(NONDETERMINISTIC_COLUMNS)).sort_values(["trial", "method"]).reset_index(drop=True)


def test_wilson_interval_known_values():
    assert wilson_interval(0, 10) == pytest.approx((0.0, 0.27753), abs=1e-5)
    assert wilson_interval(5, 10) == pytest.approx((0.23659, 0.76341), abs=1e-5)
    assert wilson_interval(10, 10) == pytest.approx((0.72247, 1.0), abs=1e-5)
    assert wilson_interval(974, 1000) == pytest.approx((0.96218, 0.98220), abs=1e-5)  # by hand: 0.97218 -+ 0.01001
    assert wilson_interval(0, 3)[1] == pytest.approx(1.959964**2 / (3 + 1.959964**2))  # k = 0: z^2 / (n + z^2)
    with pytest.raises(ValueError):
        wilson_interval(3, 2)


def test_small_sweep_summary_and_resume(scheduler, tmp_path):
    cfg = sweep_config_from_dict(SMALL)
    out = tmp_path / "sweep"
    run = run_sweep(cfg, out, scheduler=scheduler, quiet=False)
    assert (run.new_trials, run.done_before, run.workers) == (6, 0, 2)
    df = pd.read_parquet(out / "trials.parquet")
    assert len(df) == 12 and sorted(set(df["trial"])) == list(range(6))
    assert not (out / PARTS_DIR).exists()  # consolidated

    table = summary_table(df)
    assert list(table["method"]) == ["planned_known", "ibvs_desired"]
    assert list(table["trials"]) == [6, 6]
    for r in table.itertuples():
        d = df[df["method"] == r.method]
        assert r.converged == (d["outcome"] == "converged").sum()
        assert (r.ci_low, r.ci_high) == pytest.approx(wilson_interval(r.converged, 6))
        assert r.converged + r.feature_lost + r.diverged + r.joint_limit + r.timeout + r.planning_failed + r.other == 6
    # the paper's displacement on 150-200 mm targets tilted <= 15 deg: the planned method converges on every
    # trial (paper_random_targets: 1000/1000 in the README) and IBVS with L at s* on none (0/1000)
    assert table.set_index("method").loc["planned_known", "converged"] == 6
    assert table.set_index("method").loc["ibvs_desired", "converged"] == 0

    # the rows are those of a trial run in this process (determinism across workers)
    local = pd.DataFrame([row for i in range(6) for row in run_trial(cfg, i)])
    pd.testing.assert_frame_equal(_strip(df), _strip(local), check_dtype=False)

    # a rerun does no new work and leaves the results untouched
    before = (out / "trials.parquet").read_bytes()
    again = run_sweep(cfg, out, scheduler=scheduler, quiet=True)
    assert (again.new_trials, again.done_before, again.workers) == (0, 6, 0)
    assert (out / "trials.parquet").read_bytes() == before
    runs = json.loads((out / "sweep.json").read_text(), parse_constant=_no_nan)["runs"]  # strict JSON
    assert len(runs) == 2 and runs[1]["new_trials"] == 0 and runs[1]["trials_per_s"] is None

    # more trials: only the new ones run, the old rows stay
    more = run_sweep(sweep_config_from_dict({**SMALL, "trials": 8}), out, scheduler=scheduler, quiet=True)
    assert (more.new_trials, more.done_before) == (2, 6)
    df8 = read_rows(out)
    assert sorted(set(df8["trial"])) == list(range(8))
    pd.testing.assert_frame_equal(_strip(df8[df8["trial"] < 6]), _strip(df), check_dtype=False)

    # another sweep's directory is refused, naming what differs
    with pytest.raises(ConfigError, match="differs in: seed"):
        run_sweep(sweep_config_from_dict({**SMALL, "seed": 8}), out, scheduler=scheduler, quiet=True)


def test_unconsolidated_parts_are_resumed(scheduler, tmp_path):
    cfg = sweep_config_from_dict({**SMALL, "trials": 5})
    out = tmp_path / "sweep"
    (out / PARTS_DIR).mkdir(parents=True)
    # an interrupted run left trials 0-2 as a part and nothing else
    pd.DataFrame(run_trials(cfg, [0, 1, 2])).to_parquet(out / PARTS_DIR / "part-00000000.parquet", index=False)
    run = run_sweep(cfg, out, scheduler=scheduler, quiet=True, batch_size=1, logs=True)
    assert (run.new_trials, run.done_before, run.batch_size) == (2, 3, 1)
    df = pd.read_parquet(out / "trials.parquet")
    assert sorted(set(df["trial"])) == list(range(5)) and len(df) == 10
    assert sorted(p.name for p in (out / "logs").iterdir()) == ["trial-000003.mcap", "trial-000004.mcap"]


def test_sweep_main_writes_the_report_and_refuses_bad_configs(scheduler, tmp_path, capsys):
    config = tmp_path / "s.toml"
    config.write_text('name = "cli"\ntrials = 3\nmethods = ["planned_planar", "pbvs"]\n[servo]\nmax_time_s = 25.0\n')
    out = tmp_path / "out"
    assert sweep_main(config, out, scheduler, None, False, True) == 0
    printed = capsys.readouterr().out
    assert "cli: 3 new trials" in printed and "planned_planar" in printed and "pbvs" in printed
    summary = (out / "summary.md").read_text()
    # planned_planar converges on all 3 (100 % on paper_random_targets), PBVS on none (0/1000)
    assert "| planned_planar | 3 | 3 | 100.0% |" in summary and "| pbvs | 3 | 0 | 0.0% | [0.0%, 56.1%]" in summary
    assert "rejection rate" in summary
    for png in ("success_rate.png", "failure_causes.png"):
        assert (out / png).stat().st_size > 1000
    config.write_text('trials = 3\nmethods = ["planned_planar"]\n[servo]\nmax_tme_s = 25.0\n')
    with pytest.raises(ConfigError, match=r"servo\.max_tme_s: unknown key"):
        sweep_main(config, tmp_path / "out2", scheduler, None, False, True)


def _worker_settings():
    import os

    import dask

    return dask.config.get("distributed.worker.profile.enabled"), os.environ.get("OPENBLAS_NUM_THREADS")


def test_embedded_cluster_workers_run_without_the_statistical_profiler():
    """The embedded LocalCluster's workers have Dask's profiler off (WORKER_CONFIG: it took 4-9 % of a worker's
    CPU) and one BLAS thread (WORKER_ENV); this process's own configuration is left as it was."""
    import dask

    from vsplan.sweep.run import _client

    before = dask.config.get("distributed.worker.profile.enabled")
    client, cluster, n = _client(None, 1)
    try:
        assert n == 1
        assert list(client.run(_worker_settings).values()) == [(False, "1")]
    finally:
        client.close()
        cluster.close()
    assert dask.config.get("distributed.worker.profile.enabled") == before
