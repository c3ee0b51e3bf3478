"""The shipped pixel-noise studies (configs/sweeps/*noise*.toml) and the report's success-vs-noise section."""

from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from vsplan.sweep.report import NOISE_BIN_PX, noise_success, wilson_interval
from vsplan.sweep.scenarios import draw_scenario
from vsplan.sweep.sweep_config import load_sweep_config

SWEEPS = Path(__file__).resolve().parents[1] / "configs" / "sweeps"
#: study -> the sweep whose scenes it shares
STUDIES = {
    "broad_targets_noise.toml": "broad_targets.toml",
    "broad_targets_noise_20pct.toml": "broad_targets_20pct.toml",
}


def test_every_noise_study_is_listed():
    assert {p.name for p in SWEEPS.glob("*noise*.toml") if "rendered" not in p.name} == set(STUDIES)


@pytest.mark.parametrize("study", STUDIES)
def test_a_noise_study_has_its_base_scenes_and_draws_the_noise_per_trial(study):
    cfg, base = load_sweep_config(SWEEPS / study), load_sweep_config(SWEEPS / STUDIES[study])
    assert cfg.trials == 1000 and cfg.faults.pixel_noise_px.bounds() == (0.0, 0.5)
    assert cfg.methods == base.methods and cfg.calibrate == base.calibrate
    noise = []
    for trial in range(12):
        a, b = draw_scenario(cfg, trial), draw_scenario(base, trial)
        np.testing.assert_array_equal(a.gMo, b.gMo)
        np.testing.assert_array_equal(a.model_points, b.model_points)
        np.testing.assert_array_equal(a.K_hat, b.K_hat)
        assert b.noise_px == 0.0
        noise.append(a.noise_px)
    assert 0.0 <= min(noise) < max(noise) <= 0.5 and len(set(noise)) == len(noise)


def _rows(noise, outcomes, method="m"):
    cat = {"converged": "converged", "timeout": "timeout", "diverged": "diverged"}
    return pd.DataFrame({"method": method, "noise_px": noise, "outcome": outcomes,
                         "category": [cat[o] for o in outcomes]})  # fmt: skip


def test_noise_success_bins_of_a_drawn_noise_and_their_intervals():
    noise = [0.01, 0.05, 0.099, 0.1, 0.15, 0.31, 0.42, 0.5, 0.47, 0.2]
    outcomes = ["converged", "converged", "timeout", "converged", "diverged", "converged", "converged",
                "converged", "timeout", "converged"]  # fmt: skip
    b = noise_success(_rows(noise, outcomes)).set_index("bin")
    assert NOISE_BIN_PX == 0.1 and list(b.index) == ["0-0.1", "0.1-0.2", "0.2-0.3", "0.3-0.4", "0.4-0.5"]
    assert b["trials"].tolist() == [3, 2, 1, 1, 3]  # 0.1 opens the second bin, 0.5 closes the last one
    assert b["converged"].tolist() == [2, 1, 1, 1, 2]
    assert b.loc["0-0.1", "timeout"] == 1 and b.loc["0.1-0.2", "diverged"] == 1 and b.loc["0.4-0.5", "timeout"] == 1
    assert (b.loc["0-0.1", "ci_low"], b.loc["0-0.1", "ci_high"]) == wilson_interval(2, 3)


def test_noise_success_uses_the_levels_of_a_levels_draw_and_none_when_constant():
    b = noise_success(_rows([0.0, 0.1, 0.3, 0.3], ["converged", "converged", "diverged", "converged"]))
    assert b["bin"].tolist() == ["0", "0.1", "0.3"] and b["trials"].tolist() == [1, 1, 2]
    assert noise_success(_rows([0.2, 0.2], ["converged", "timeout"])) is None
