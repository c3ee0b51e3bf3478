"""The logs of a real run, as Foxglove reads them: every Foxglove-typed message against the official definition.

One ``vsplan run --config configs/small/planned_planar.toml`` (conftest's ``small_planar_run``) is shared.
"""

from __future__ import annotations

import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest
from mcap.reader import make_reader

from vsplan.logging import foxglove as fox

ROOT = Path(__file__).resolve().parents[1]
STAGES = ("calibrate", "plan", "servo")


@pytest.fixture
def run_dir(small_planar_run: Path) -> Path:
    return small_planar_run


def _logs(run_dir: Path) -> list[Path]:
    return [run_dir / f"{s}.mcap" for s in STAGES] + [run_dir / "analyze" / "analyze.mcap"]


def test_every_foxglove_message_of_a_run_validates_against_the_official_definition(run_dir: Path) -> None:
    checked: Counter[str] = Counter()
    total_foxglove = 0
    for path in _logs(run_dir):
        with open(path, "rb") as fh:
            for schema, channel, message in make_reader(fh).iter_messages():
                assert schema is not None, f"{path}: {channel.topic} has no schema"
                if not schema.name.startswith("foxglove."):
                    assert (schema.encoding, channel.message_encoding) == ("jsonschema", "json"), channel.topic
                    assert schema.name.startswith("vsplan."), channel.topic
                    continue
                total_foxglove += 1
                assert channel.message_encoding == "protobuf", channel.topic
                decoded = fox.check_official(schema.name, schema.encoding, schema.data, message.data)
                checked[schema.name] += 1
                if schema.name == fox.IMAGE_ANNOTATIONS:
                    assert len(decoded["texts"]) == len(decoded["circles"]) > 0  # every point is labelled
    assert sum(checked.values()) == total_foxglove > 0  # 100 % of the Foxglove-typed messages
    for name in (fox.COMPRESSED_IMAGE, fox.CAMERA_CALIBRATION, fox.IMAGE_ANNOTATIONS, fox.FRAME_TRANSFORMS,
                 fox.POSES_IN_FRAME):
        assert checked[name] > 0, f"no {name} message in the run"


def test_export_parquet_writes_one_table_per_topic(run_dir: Path, tmp_path: Path) -> None:
    import pandas as pd

    from vsplan.logging import read_mcap, topic_frame

    dest = tmp_path / "pq"
    res = subprocess.run([sys.executable, "-m", "vsplan", "export", str(run_dir), "--to", "parquet", "--out", str(dest)],
                         capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert res.returncode == 0, res.stderr
    written = [Path(line) for line in res.stdout.splitlines()]
    expected = []
    for path in _logs(run_dir):
        log = read_mcap(path)
        expected += [dest / log.stage / (t.strip("/").replace("/", "_") + ".parquet")
                     for t in sorted(log.topics)]
    assert written == expected and all(p.exists() for p in written)
    servo = read_mcap(run_dir / "servo.mcap")
    table = pd.read_parquet(dest / "servo" / "servo_state.parquet")
    pd.testing.assert_frame_equal(table, topic_frame(servo, "/servo/state"), check_dtype=False)
    again = subprocess.run([sys.executable, "-m", "vsplan", "export", str(run_dir), "-o", str(dest)],
                           capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert again.returncode == 2 and "--force" in again.stderr and again.stdout == ""  # nothing replaced
    bad = subprocess.run([sys.executable, "-m", "vsplan", "export", str(run_dir), "--to", "csv", "-o", str(dest)],
                         capture_output=True, text=True, timeout=300, cwd=ROOT)
    assert bad.returncode == 2 and "--to 'csv'" in bad.stderr
