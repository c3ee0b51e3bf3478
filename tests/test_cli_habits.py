"""CLI habits: --version, -h everywhere, results on stdout and progress on stderr, the documented exit codes
(a test per code), messages that name the CLI's flags, rounded numbers, recover that recovers nothing."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from vsplan import __version__
from vsplan.cli import EXIT_CODES, app
from vsplan.logging import foxglove as fox
from vsplan.logging.writer import McapLogWriter

ROOT = Path(__file__).resolve().parents[1]


def _vsplan(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "vsplan", *args], capture_output=True, text=True, timeout=600, cwd=cwd)


def _commands() -> list[str]:
    return sorted(c.name or c.callback.__name__ for c in app.registered_commands)


def test_version_flag_and_command() -> None:
    res = _vsplan("--version")
    assert res.returncode == 0 and res.stdout.strip() == f"vsplan {__version__}" and res.stderr == ""
    assert _vsplan("version").stdout.strip() == __version__


def test_version_is_the_project_version_0_2_0() -> None:
    """The version has one source, pyproject.toml's, read back from the installed package's metadata."""
    import tomllib

    declared = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]
    assert declared == "0.2.0"
    assert __version__ == declared, "stale install: re-run `make venv` (pip install -e .) after a version change"
    assert _vsplan("--version").stdout.strip() == "vsplan 0.2.0"
    cff = (ROOT / "CITATION.cff").read_text()
    assert re.search(r"^version: (\S+)$", cff, re.M).group(1) == declared


@pytest.mark.parametrize("short", ["-h", "--help"])
def test_help_on_every_command(short: str) -> None:
    runner = CliRunner()
    top = runner.invoke(app, [short])
    assert top.exit_code == 0 and "Exit codes" in top.output
    for name in _commands():
        res = runner.invoke(app, [name, short], prog_name="vsplan")
        assert res.exit_code == 0, f"{name} {short}: {res.output}"
        assert f"vsplan {name}" in res.output, name


def test_exit_codes_are_documented_in_the_help() -> None:
    out = CliRunner().invoke(app, ["--help"]).output
    assert set(EXIT_CODES) == {0, 1, 2}
    for code in EXIT_CODES:
        assert f"{code} " in out


def test_exit_0_results_on_stdout_progress_on_stderr_and_quiet_silences_progress_only(
    small_planar_run: Path, tmp_path: Path
) -> None:
    run = tmp_path / "run"
    shutil.copytree(small_planar_run, run)
    loud = _vsplan("analyze", "--out", str(run), "--force")
    quiet = _vsplan("analyze", "--out", str(run), "--force", "-q")
    assert loud.returncode == quiet.returncode == 0
    assert loud.stdout == quiet.stdout and loud.stdout.startswith("analyze: planned_planar_target: converged")
    assert quiet.stderr == ""
    # rounded: "final error 0.208 px", not 0.20755997323925293 (measured on this case)
    final = re.search(r"final error (\S+) px", loud.stdout).group(1)
    assert len(final.replace("0.", "").replace(".", "")) <= 3, loud.stdout
    servo = _vsplan("servo", "--config", str(ROOT / "configs/small/planned_planar.toml"), "--out", str(run), "--force")
    assert servo.returncode == 0 and servo.stdout.startswith("servo: converged")
    quiet_servo = _vsplan(
        "servo", "--config", str(ROOT / "configs/small/planned_planar.toml"), "--out", str(run), "--force", "-q"
    )
    assert quiet_servo.stdout == servo.stdout and quiet_servo.stderr == ""
    inspect = _vsplan("inspect", str(run / "servo.mcap"))
    assert inspect.returncode == 0 and "/servo/state" in inspect.stdout and inspect.stderr == ""


def test_exit_2_bad_usage_config_and_input(tmp_path: Path) -> None:
    assert _vsplan("plan", "--config", str(tmp_path / "missing.toml"), "--out", str(tmp_path)).returncode == 2
    assert _vsplan("servo", "--no-such-flag").returncode == 2  # click's usage error
    res = _vsplan("analyze", "--out", str(tmp_path / "empty"))
    assert res.returncode == 2 and res.stdout == "" and res.stderr.startswith("error: ")


def test_doctor_exit_codes_healthy_damaged_not_mcap(small_planar_run: Path, tmp_path: Path) -> None:
    good = small_planar_run / "servo.mcap"
    assert _vsplan("doctor", str(good)).returncode == 0
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(good.read_bytes()[: good.stat().st_size - 50])
    damaged = _vsplan("doctor", str(cut))
    assert damaged.returncode == 1 and "DAMAGED" in damaged.stdout
    text = tmp_path / "notes.txt"
    text.write_text("not a log\n")
    res = _vsplan("doctor", str(text))
    assert res.returncode == 2 and "not an MCAP file" in res.stderr  # as its help says: 2 = not readable at all
    assert _vsplan("doctor", str(tmp_path / "nothing.mcap")).returncode == 2


def _one_chunk_log(path: Path) -> None:
    rng = np.random.default_rng(0)
    with McapLogWriter(path, stage="test", flush_interval_s=100.0) as log:
        for i in range(10):
            img = rng.integers(0, 255, (24, 32, 3), dtype=np.uint8)
            log.write(
                "/servo/camera/image", fox.COMPRESSED_IMAGE, i * 0.04, fox.compressed_image_msg(i * 0.04, "c", img)
            )


def test_recover_that_recovers_nothing_says_so_and_exits_1(tmp_path: Path) -> None:
    src = tmp_path / "one_chunk.mcap"
    _one_chunk_log(src)
    data = src.read_bytes()
    cut = tmp_path / "cut.mcap.partial"
    cut.write_bytes(data[: int(0.6 * len(data))])  # cut at 60 %: inside the only chunk
    res = _vsplan("recover", str(cut), str(tmp_path / "out.mcap"))
    assert res.returncode == 1
    assert "recovered 0 messages" in res.stdout and "nothing recovered" in res.stderr


def test_recover_into_an_existing_file_names_the_force_flag(tmp_path: Path) -> None:
    src = tmp_path / "log.mcap"
    _one_chunk_log(src)
    dst = tmp_path / "dst.mcap"
    dst.write_bytes(b"keep me")
    res = _vsplan("recover", str(src), str(dst))
    assert res.returncode == 2 and "use --force" in res.stderr and "pass overwrite=True" not in res.stderr
    assert dst.read_bytes() == b"keep me"  # nothing already written is lost
    ok = _vsplan("recover", str(src), str(dst), "--force")
    assert ok.returncode == 0 and "recovered 10 messages" in ok.stdout


def test_exit_1_internal_failure(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    import vsplan.stages.analyze as analyze

    def boom(*_a, **_k):
        raise RuntimeError("simulated bug")

    monkeypatch.setattr(analyze, "run_analyze", boom)
    res = CliRunner().invoke(app, ["analyze", "--out", str(tmp_path)])
    assert res.exit_code == 1 and "internal error: RuntimeError: simulated bug" in res.output


def test_enum_values_survive_toml_and_old_names_are_refused_naming_the_new(tmp_path: Path) -> None:
    from vsplan.cli import _parse_overrides
    from vsplan.config import ConfigError, load_config

    cfg_path = ROOT / "configs/small/planned_planar.toml"
    assert _parse_overrides(["servo.ibvs_depth=true_depth"], None) == {"servo.ibvs_depth": "true_depth"}
    assert load_config(cfg_path, {"servo.ibvs_depth": "true_depth"}).servo.ibvs_depth == "true_depth"
    assert load_config(cfg_path, {"calibrate.source": "ground_truth"}).calibrate.source == "ground_truth"
    for key, old, new in (
        ("servo.ibvs_depth", "true", "true_depth"),
        ("servo.ibvs_depth", "desired", "estimated"),
        ("calibrate.source", "true", "ground_truth"),
    ):
        with pytest.raises(ConfigError, match=f"was renamed '{new}'"):
            load_config(cfg_path, _parse_overrides([f"{key}={old}"], None))  # `true` arrives as a TOML boolean
    res = _vsplan("plan", "--config", str(cfg_path), "--out", str(tmp_path), "--set", "servo.ibvs_depth=true")
    assert res.returncode == 2 and "'true_depth'" in res.stderr


def test_progress_bar_starts_at_0_of_n_and_waits_its_delay(monkeypatch: pytest.MonkeyPatch) -> None:
    import vsplan.cli as cli

    clock = [100.0]
    monkeypatch.setattr("time.monotonic", lambda: clock[0])
    bar = cli._Progress(quiet=False, label="plan: writing the path", delay_s=1.0)
    with bar:
        bar(0, 186)
        assert bar._bar is None  # a stage quicker than 1 s shows no bar
        clock[0] += 1.5
        bar(0, 186)
        task = bar._bar.tasks[0]
        assert (task.completed, task.total) == (0, 186)  # "0/186", not "0/None"
        bar(50, 186)
        assert bar._bar.tasks[0].completed == 50
    quiet = cli._Progress(quiet=True, label="x")
    with quiet:
        quiet(0, 5)
    assert quiet._bar is None


def test_plan_reports_progress_from_0_to_its_steps(small_planar_run: Path, tmp_path: Path) -> None:
    from vsplan.config import load_config
    from vsplan.stages.plan import run_plan

    run = tmp_path / "run"
    shutil.copytree(small_planar_run, run)
    calls: list[tuple[int, int]] = []
    p = run_plan(
        load_config(ROOT / "configs/small/planned_planar.toml"),
        run,
        force=True,
        progress=lambda k, n: calls.append((k, n)),
    )
    assert calls[0] == (0, p.plan.steps) and calls[-1] == (p.plan.steps, p.plan.steps)
    assert [k for k, _ in calls] == sorted(k for k, _ in calls)
