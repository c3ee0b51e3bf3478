"""A real ``vsplan servo`` process SIGKILLed mid-run: doctor names the truncation, recover salvages a healthy
log whose frames are contiguous from k = 0 and equal to the first frames of a complete run, and the loss is
bounded by one chunk (<= ``logging.flush_interval_s`` + one period of simulated time).

configs/ci/paper_known.toml: the paper's displacement, planned known target, 320x240; its servo stage runs
~10 s of simulated time (~260 frames, a few seconds of wall time).
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import subprocess
import sys
import time

import pytest
from _reliability import ROOT, ci_config, decoded, first_difference, run_stages
from mcap.reader import make_reader
from typer.testing import CliRunner

from vsplan.cli import app
from vsplan.config import load_config
from vsplan.logging import doctor, read_mcap

CASE = "paper_known"
runner = CliRunner()


@pytest.fixture(scope="module")
def complete_and_killed(tmp_path_factory):
    """``(complete run dir, killed run dir, /servo/state messages seen in the partial when it was killed)``."""
    base = tmp_path_factory.mktemp("kill")
    full = run_stages(ci_config(CASE), base / "full", stages=("calibrate", "plan"))
    killed = base / "killed"
    killed.mkdir()
    for name in ("calibrate.mcap", "plan.mcap"):
        shutil.copy(full / name, killed / name)
    run_stages(ci_config(CASE), full, stages=("servo",))

    partial = killed / "servo.mcap.partial"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen(
        [sys.executable, "-m", "vsplan", "servo", "--config", str(ci_config(CASE)), "--out", str(killed), "--quiet"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env,
    )  # fmt: skip
    seen = 0
    try:
        deadline = time.monotonic() + 120.0
        while time.monotonic() < deadline and proc.poll() is None:
            if partial.exists():
                rep = doctor(partial)  # counts only *complete* chunks
                if rep.chunks >= 2:  # two flushes: the file is growing chunk by chunk
                    seen = rep.messages.get("/servo/state", 0)
                    break
            time.sleep(0.05)
        still_running = proc.poll() is None
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        if proc.poll() is None:
            proc.kill()
        _, err = proc.communicate(timeout=30)
    assert still_running, f"vsplan servo ended before it could be killed (rc {proc.returncode}): {err.decode()}"
    assert proc.returncode == -signal.SIGKILL
    assert seen >= 1, "no two complete chunks of /servo/state appeared in time"
    return full, killed, seen


def test_killed_run_left_only_a_partial_that_doctor_calls_truncated(complete_and_killed):
    _, killed, _ = complete_and_killed
    partial = killed / "servo.mcap.partial"
    assert partial.exists() and not (killed / "servo.mcap").exists()
    rep = doctor(partial)
    assert rep.truncated and not rep.healthy
    r = runner.invoke(app, ["doctor", str(partial)])
    assert r.exit_code == 1, r.output
    assert f"DAMAGED (damage starts at byte {rep.damage_offset})" in r.output
    assert re.search(rf"@{rep.damage_offset}: \[truncated\]", r.output), r.output
    assert 0 < rep.damage_offset <= partial.stat().st_size
    # a later stage refuses the unfinished log, naming it
    r = runner.invoke(app, ["analyze", "--out", str(killed), "--quiet"])
    assert r.exit_code == 2 and "servo.mcap: missing input" in r.output and "did not finish" in r.output


def test_recover_gives_a_healthy_log_equal_to_the_start_of_a_complete_run(complete_and_killed):
    full, killed, seen = complete_and_killed
    out = killed / "servo.recovered.mcap"
    r = runner.invoke(app, ["recover", str(killed / "servo.mcap.partial"), str(out)])
    assert r.exit_code == 0, r.output
    r = runner.invoke(app, ["doctor", str(out)])
    assert r.exit_code == 0, r.output

    got, want = decoded(out), decoded(full / "servo.mcap")
    states = got["topics"]["/servo/state"]
    ks = [m["k"] for _, m in states]
    assert ks == list(range(len(ks))) and len(ks) >= seen >= 1, ks[:5]
    assert len(ks) < len(want["topics"]["/servo/state"])  # the kill did cut the run short
    assert "/servo/outcome" not in got["topics"]
    for topic, msgs in got["topics"].items():
        diff = first_difference(msgs, want["topics"][topic][: len(msgs)])
        assert diff is None, f"{topic}: recovered frames differ from the complete run at {diff}"
    assert got["metadata"]["vsplan.run"] == want["metadata"]["vsplan.run"]
    assert read_mcap(out).stage == "servo"


def test_loss_is_bounded_by_one_chunk_of_simulated_time(complete_and_killed):
    """Every chunk of the complete run spans <= flush_interval_s + one period: a kill loses at most the open
    chunk, i.e. at most that much simulated time."""
    full, _, _ = complete_and_killed
    cfg = load_config(ci_config(CASE))
    bound_ns = round((cfg.logging.flush_interval_s + 1.0 / cfg.servo.rate_hz) * 1e9)
    with open(full / "servo.mcap", "rb") as fh:
        chunks = make_reader(fh).get_summary().chunk_indexes
    spans = [c.message_end_time - c.message_start_time for c in chunks]
    assert len(chunks) >= 5
    assert max(spans) <= bound_ns, f"chunk spans {max(spans) * 1e-9:.3f} s > {bound_ns * 1e-9:.3f} s"
