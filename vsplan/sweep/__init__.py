"""Monte-Carlo robustness sweeps: many random scenarios x every method, run on Dask.

* :mod:`vsplan.sweep.sweep_config` -- the TOML config (:class:`SweepConfig`, :func:`load_sweep_config`);
* :mod:`vsplan.sweep.scenarios` -- seeded, order-independent scenario drawing with rejection
  (:func:`draw_scenario`);
* :mod:`vsplan.sweep.trial` -- one trial = one scenario x all methods (:func:`run_trial`);
* :mod:`vsplan.sweep.run` -- Dask execution, resumable parquet output (:func:`run_sweep`);
* :mod:`vsplan.sweep.report` -- ``summary.md`` and figures (:func:`write_report`);
* :mod:`vsplan.sweep.command` -- :func:`sweep_main`, registered as ``vsplan sweep``.

Importing this package imports neither PyBullet, MCAP, Dask nor matplotlib (they load on use).
"""

from vsplan.errors import ScenarioDrawError
from vsplan.sweep.scenarios import Scenario, draw_scenario
from vsplan.sweep.sweep_config import ALL_METHODS, SweepConfig, load_sweep_config, sweep_config_from_dict
from vsplan.sweep.trial import run_trial, run_trials

__all__ = [
    "ALL_METHODS",
    "Scenario",
    "ScenarioDrawError",
    "SweepConfig",
    "draw_scenario",
    "load_sweep_config",
    "run_trial",
    "run_trials",
    "sweep_config_from_dict",
]
