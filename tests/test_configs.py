"""Every TOML file under ``configs/`` loads and validates, whatever directory it is in.

``configs/sweeps/`` holds ``vsplan sweep`` configs; every other directory (``paper``, ``small``, ``ci``,
``robots``, ``faults``, ... and any added later) holds ``vsplan run`` experiment configs. The files are found
by a glob, so a new file or directory is checked without editing this test.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from vsplan.config import config_from_dict, config_to_dict, load_config
from vsplan.sweep.sweep_config import load_sweep_config

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
ALL = sorted(CONFIGS.rglob("*.toml"))
SWEEPS = [p for p in ALL if "sweeps" in p.relative_to(CONFIGS).parts]
EXPERIMENTS = [p for p in ALL if p not in SWEEPS]


def _id(p: Path) -> str:
    return str(p.relative_to(CONFIGS))


def test_the_glob_finds_the_shipped_configs():
    dirs = {p.parent.name for p in ALL}
    assert {"paper", "small", "ci", "sweeps"} <= dirs
    paper = {p.stem for p in ALL if p.parent.name == "paper"}
    nine = {
        "fig4c_no_repulsion",
        "fig5_known_target",
        "fig6_planar",
        "fig7_planar_20pct_error",
        "ibvs_current",
        "ibvs_desired",
        "ibvs_mean",
        "pbvs",
        "vs25d",
    }
    assert nine <= paper, nine - paper  # the paper's nine cases, plus the occluder cases of issue 13
    assert len(SWEEPS) >= 5


@pytest.mark.parametrize("path", EXPERIMENTS, ids=_id)
def test_experiment_config_validates(path):
    cfg = load_config(path)
    # the name says which file it is (configs/ci and configs/small prefix it with their directory)
    assert cfg.name.endswith(path.stem), (cfg.name, path.stem)
    # what is loaded is what a run logs: the dictionary form validates back to the same config
    assert config_from_dict(config_to_dict(cfg), str(path)) == cfg


@pytest.mark.parametrize("path", SWEEPS, ids=_id)
def test_sweep_config_validates(path):
    cfg = load_sweep_config(path)
    assert cfg.name == path.stem
    assert cfg.trials >= 1 and len(cfg.methods) >= 1
    # the usage line in the file's header runs this very file
    usage = re.findall(r"vsplan sweep --config (\S+)", path.read_text())
    assert usage and all(u == f"configs/sweeps/{path.name}" for u in usage), usage
