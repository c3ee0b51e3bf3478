"""Shared fixtures."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SMALL_PLANAR = ROOT / "configs" / "small" / "planned_planar.toml"


@pytest.fixture(scope="session")
def small_planar_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One ``vsplan run --config configs/small/planned_planar.toml`` (about 10 s here), shared read-only."""
    out = tmp_path_factory.mktemp("small_planar") / "run"
    res = subprocess.run(
        [sys.executable, "-m", "vsplan", "run", "--config", str(SMALL_PLANAR), "--out", str(out), "-q"],
        capture_output=True, text=True, timeout=600, cwd=ROOT,
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    return out
