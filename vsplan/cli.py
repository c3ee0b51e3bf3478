"""The ``vsplan`` command line: thin Typer wrappers over :mod:`vsplan.stages` (no logic here).

Output: results (one line per stage, tables, reports) on stdout; progress bars and notes on stderr, which
``-q`` silences; errors on stderr, one line each. ``-h`` / ``--help`` on every command, ``vsplan --version``.

Exit codes (:data:`EXIT_CODES`): 0 done (a stage ran, whatever the servo outcome, which is recorded; a
healthy log; a recovery that kept messages), 1 an internal failure, a damaged log (``doctor``) or nothing
recoverable (``recover``), 2 bad usage, config or input (the message names the file, field or flag).
"""

from __future__ import annotations

import json
import tomllib
from contextlib import contextmanager
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console

from vsplan import __version__

EXIT_CODES = {
    0: "done (a stage ran, whatever the servo outcome; doctor: healthy; recover: messages kept)",
    1: "internal failure; doctor: the log is damaged; recover: nothing could be recovered",
    2: "bad usage, config or input (the message names the file, field or flag); doctor: not an MCAP file",
}

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    context_settings={"help_option_names": ["-h", "--help"]},
    help="Image-space path planning for robust visual servoing (Mezouar & Chaumette, ICRA 2000).\n\n"
    "Results go to stdout, progress to stderr (-q silences it). Exit codes: "
    + "; ".join(f"{k} {v}" for k, v in EXIT_CODES.items())
    + ".",
)
err = Console(stderr=True)


def _print_version(value: bool) -> None:
    if value:
        typer.echo(f"vsplan {__version__}")
        raise typer.Exit(0)


@app.callback()
def _main_options(
    version: Annotated[
        bool,
        typer.Option(
            "--version",
            callback=_print_version,
            is_eager=True,
            help="Print the vsplan version and exit.",
        ),
    ] = False,  # fmt: skip
) -> None:
    """Image-space path planning for robust visual servoing (Mezouar & Chaumette, ICRA 2000)."""


ConfigOpt = Annotated[Path, typer.Option("--config", "-c", help="Experiment config (TOML), see configs/.")]
OutOpt = Annotated[Path, typer.Option("--out", "-o", help="Run directory (created if missing).")]
ForceOpt = Annotated[bool, typer.Option("--force", help="Overwrite this stage's existing output.")]
QuietOpt = Annotated[bool, typer.Option("--quiet", "-q", help="No progress output on stderr.")]
SetOpt = Annotated[
    list[str] | None,
    typer.Option("--set", help="Override a config value, e.g. --set servo.gain=0.3 (repeatable)."),
]
SeedOpt = Annotated[int | None, typer.Option("--seed", help="Override the config's seed.")]
LiveOpt = Annotated[bool, typer.Option(
    "--live", help="Also stream the logged messages to Foxglove (WebSocket server; connect to ws://localhost:PORT "
    "at any time: each channel's messages nobody received yet, or else its latest one, arrive on subscribing).",
)]  # fmt: skip
PortOpt = Annotated[int, typer.Option("--port", help="Port of the --live WebSocket server.")]
LingerOpt = Annotated[float | None, typer.Option(
    "--linger", help="Seconds the --live server stays up after the run at most (default 5), so that viewers "
    "receive the last messages or connect late; it stops once every viewer that subscribed has left; Ctrl-C stops it.",
)]  # fmt: skip


@contextmanager
def _live(enabled: bool, port: int, quiet: bool, linger: float | None = None):
    """A Foxglove WebSocket server for the block if ``enabled`` (the writers inside feed it)."""
    if not enabled:
        yield
        return
    from vsplan.logging import live_view

    with live_view(port, linger_s=linger) as server:
        _note(quiet, f"live: Foxglove WebSocket server on ws://localhost:{server.port}")
        yield
        _note(quiet, "live: the run is done; serving it until the viewers leave (--linger, Ctrl-C)")


def _parse_overrides(items: list[str] | None, seed: int | None) -> dict[str, Any]:
    from vsplan.config import ConfigError

    out: dict[str, Any] = {}
    for item in items or []:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected KEY=VALUE")
        key, raw = item.split("=", 1)
        try:
            value = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw
        out[key.strip()] = value
    if seed is not None:
        out["seed"] = seed
    return out


def _input_errors() -> tuple[type[BaseException], ...]:
    from vsplan.config import ConfigError
    from vsplan.errors import InvalidInputError, NotRigidError
    from vsplan.logging import LiveViewError, LogError, LogExistsError

    return (ConfigError, InvalidInputError, NotRigidError, LogError, LogExistsError, FileNotFoundError, LiveViewError)


def _one_line(text: str) -> str:
    """Messages are one line on stderr, whatever the exception's text."""
    return " | ".join(part.strip() for part in str(text).splitlines() if part.strip())


@contextmanager
def _exit_codes(config: Path | None = None):
    """Map exceptions to the documented exit codes with a one-line message on stderr.

    A :class:`~vsplan.errors.SceneConfigError` (it names the scene's fields) is prefixed with the
    ``config`` file it comes from.
    """
    try:
        yield
    except typer.Exit:
        raise
    except _input_errors() as exc:
        from vsplan.errors import SceneConfigError

        where = f"{config}: " if config is not None and isinstance(exc, SceneConfigError) else ""
        typer.echo(f"error: {where}{_one_line(str(exc))}", err=True)  # one line, never wrapped
        raise typer.Exit(2) from None
    except Exception as exc:  # noqa: BLE001 - an internal failure: report, exit 1
        typer.echo(f"internal error: {type(exc).__name__}: {_one_line(str(exc))}", err=True)
        raise typer.Exit(1) from None


def _load(config: Path, overrides: list[str] | None, seed: int | None):
    from vsplan.config import load_config

    return load_config(config, _parse_overrides(overrides, seed))


class _Progress:
    """A rich progress bar on stderr (nothing with --quiet).

    The bar appears at the first ``progress(done, total)`` call of the stage (so it starts at ``0/N`` with
    the stage's own total), and only once the stage has run ``delay_s`` seconds: quick stages show none.
    """

    def __init__(self, quiet: bool, label: str, delay_s: float = 0.0) -> None:
        import time

        self.quiet = quiet
        self.label = label
        self.delay_s = delay_s
        self._t0 = time.monotonic()
        self._bar = None
        self._task = None

    def __enter__(self):
        return self

    def __call__(self, done: int, total: int | None) -> None:
        import time

        if self.quiet:
            return
        if self._bar is None:
            if time.monotonic() - self._t0 < self.delay_s:
                return
            from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

            self._bar = Progress(
                TextColumn("{task.description}"),
                BarColumn(),
                TextColumn("{task.completed}/{task.total}"),
                TimeElapsedColumn(),
                console=err,
                transient=True,
            )
            self._bar.__enter__()
            self._task = self._bar.add_task(self.label, total=total, completed=done)
        self._bar.update(self._task, completed=done, total=total)

    def __exit__(self, *exc):
        if self._bar is not None:
            self._bar.__exit__(*exc)


def _note(quiet: bool, text: str) -> None:
    """A progress note on stderr (silenced by -q)."""
    if not quiet:
        typer.echo(text, err=True)


def _result(text: str) -> None:
    """A result line on stdout (never silenced)."""
    typer.echo(text)


def _num(value: float | None, fmt: str = ".3g") -> str:
    """A rounded number for a message (``"n/a"`` for None)."""
    return "n/a" if value is None else format(float(value), fmt)


@app.command()
def calibrate(
    config: ConfigOpt,
    out: OutOpt,
    force: ForceOpt = False,
    quiet: QuietOpt = False,
    set_: SetOpt = None,
    seed: SeedOpt = None,
) -> None:
    """Calibrate the simulated camera: render a chessboard from >= 15 robot poses, estimate the intrinsics
    (cv2.calibrateCamera) and the hand-eye transform (cv2.calibrateHandEye), inject the config's errors.

    Reads the config. Writes OUT/calibrate.mcap.
    """
    with _exit_codes(config):
        from vsplan.stages.calibrate import run_calibrate

        cfg = _load(config, set_, seed)
        with _Progress(quiet, "calibrate: views") as prog:
            r = run_calibrate(cfg, out, force=force, progress=prog)
        _result(
            f"calibrate: {r['n_detected']}/{r['n_views']} views, RMS {_num(r['rms_reprojection_px'])} px, "
            f"hand-eye error {_num(r['hand_eye_error_mm'])} mm -> {out / 'calibrate.mcap'}"
        )


ImagesOpt = Annotated[tuple[Path, Path] | None, typer.Option(
    "--images", help="Plan from two image files INIT GOAL (PNG, JPEG) instead of the simulator's views.",
)]  # fmt: skip


@app.command()
def plan(
    out: OutOpt,
    config: Annotated[
        Path | None,
        typer.Option(
            "--config",
            "-c",
            help="Experiment config (TOML), see configs/; with --images optional (its plan and target sections).",
        ),
    ] = None,
    force: ForceOpt = False,
    quiet: QuietOpt = False,
    set_: SetOpt = None,
    seed: SeedOpt = None,
    images: ImagesOpt = None,
    intrinsics: Annotated[
        Path | None,
        typer.Option(
            "--intrinsics",
            help="With --images: OpenCV calibration file (cv2.FileStorage YAML/XML with camera_matrix, "
            "distortion_coefficients) or ROS camera_info YAML.",
        ),
    ] = None,
    model: Annotated[
        Path | None,
        typer.Option(
            "--model",
            help="With --images: the target's points (CSV or text rows x, y[, z] in m, in the desired "
            "image's order): the known-target planner (sec. 2); without, the planar one (sec. 3).",
        ),
    ] = None,
    target: Annotated[
        str | None,
        typer.Option(
            "--target", help="With --images: target.kind, 'disks' or 'aruco' (default: the config's, else disks)."
        ),
    ] = None,
    d_star: Annotated[
        float | None,
        typer.Option(
            "--d-star",
            help="With --images: distance (m) of the target plane to the desired camera; scales a planar "
            "plan's camera path (default 1: in units of d*).",
        ),
    ] = None,
) -> None:
    """Capture the initial and desired images in the simulator, extract the features and plan the image
    trajectories (known target, sec. 2; planar target, sec. 3; or none for the classical baselines).

    Reads the config and OUT/calibrate.mcap. Writes OUT/plan.mcap. With --images INIT GOAL --intrinsics FILE:
    plans from the two image files instead (a marker's corners or white disks) and writes OUT/plan.mcap,
    OUT/plan_features.csv / .parquet (the planned image trajectories) and OUT/plan_camera.csv / .parquet (the
    planned camera path in the desired camera's frame).
    """
    if images is not None:
        _plan_images(out, config, images, intrinsics, model, target, d_star, force, set_, seed)
        return
    if config is None:
        typer.echo("error: give --config (or --images INIT GOAL --intrinsics FILE)", err=True)
        raise typer.Exit(2)
    with _exit_codes(config):
        from vsplan.stages.plan import run_plan

        cfg = _load(config, set_, seed)
        with _Progress(quiet, "plan: writing the path", delay_s=1.0) as prog:  # shown if plan takes > 1 s
            p = run_plan(cfg, out, force=force, progress=prog)
        status = "no plan (baseline)" if p.plan is None else f"{p.plan.status}, {p.plan.steps} steps"
        _result(f"plan: {p.method}: {status} -> {out / 'plan.mcap'}")


def _plan_images(
    out: Path,
    config: Path | None,
    images: tuple[Path, Path],
    intrinsics: Path | None,
    model: Path | None,
    target: str | None,
    d_star: float | None,
    force: bool,
    set_: list[str] | None,
    seed: int | None,
) -> None:
    """``vsplan plan --images``: :func:`vsplan.stages.plan_images.plan_from_images`."""
    with _exit_codes(config):
        from vsplan.config import ConfigError, TargetConfig, validate_model
        from vsplan.stages.plan_images import plan_from_images

        if intrinsics is None:
            raise ConfigError("--images needs --intrinsics FILE (the camera's calibration)")
        cfg = _load(config, set_, seed) if config is not None else None
        tc = cfg.target if cfg is not None else TargetConfig()
        if target is not None:
            tc = validate_model(TargetConfig, {**tc.model_dump(), "kind": target}, "--target")
        p = plan_from_images(images[0], images[1], intrinsics, out, target=tc, model=model, d_star_m=d_star,
                             planner=cfg.plan if cfg is not None else None, force=force)  # fmt: skip
        assert p.plan is not None
        tables = " + plan_features.csv, plan_camera.csv (and .parquet)" if p.plan.converged else ""
        _result(
            f"plan: {p.method} from {images[0].name}, {images[1].name}: {p.plan.status}, {p.plan.steps} steps "
            f"-> {out / 'plan.mcap'}{tables}"
        )


@app.command()
def servo(
    config: ConfigOpt,
    out: OutOpt,
    force: ForceOpt = False,
    quiet: QuietOpt = False,
    set_: SetOpt = None,
    seed: SeedOpt = None,
    live: LiveOpt = False,
    port: PortOpt = 8765,
    linger: LingerOpt = None,
) -> None:
    """Run the closed loop (trajectory-tracking IBVS, eq. 14-16, or a classical baseline) on the PyBullet
    eye-in-hand robot, rendering and measuring every frame. The outcome is recorded, not an exit code.

    Reads the config, OUT/calibrate.mcap and OUT/plan.mcap. Writes OUT/servo.mcap.
    """
    with _exit_codes(config):
        from vsplan.stages.servo import run_servo_stage

        cfg = _load(config, set_, seed)
        with _live(live, port, quiet, linger), _Progress(quiet, "servo: frames") as prog:
            r = run_servo_stage(cfg, out, force=force, progress=prog)
        _result(f"servo: {r.outcome} ({r.message}) -> {out / 'servo.mcap'}")


@app.command()
def analyze(out: OutOpt, force: ForceOpt = False, quiet: QuietOpt = False) -> None:
    """Read a run's MCAP logs into DataFrames and write metrics and the paper's four-panel figure.

    Reads OUT/plan.mcap, OUT/servo.mcap (and OUT/calibrate.mcap). Writes OUT/analyze/metrics.json,
    metrics.csv, figure.png, planned_trajectories.png and analyze.mcap.
    """
    with _exit_codes():
        from vsplan.stages.analyze import run_analyze

        m = run_analyze(out, force=force)
        _result(
            f"analyze: {m['method']}: {m['outcome']}, final error {_num(m['final_feature_error_px'], '.3f')} px "
            f"-> {out / 'analyze'}"
        )


@app.command()
def run(
    config: ConfigOpt,
    out: OutOpt,
    force: ForceOpt = False,
    quiet: QuietOpt = False,
    set_: SetOpt = None,
    seed: SeedOpt = None,
    live: LiveOpt = False,
    port: PortOpt = 8765,
    linger: LingerOpt = None,
) -> None:
    """Run calibrate, plan, servo and analyze in order.

    Reads the config. Writes OUT/calibrate.mcap, plan.mcap, servo.mcap and OUT/analyze/. With --live every
    stage also streams its messages to Foxglove while it writes them; a viewer connecting at any time gets
    every channel (the messages no viewer received yet, else each channel's latest, e.g. the calibration,
    plan and outcome), and the server lingers after the run until the viewers leave (--linger).
    """
    with _exit_codes(config), _live(live, port, quiet, linger):
        calibrate(config, out, force, quiet, set_, seed)
        plan(out, config, force=force, quiet=quiet, set_=set_, seed=seed)
        servo(config, out, force, quiet, set_, seed)
        analyze(out, force, quiet)


@app.command()
def sweep(
    config: Annotated[Path, typer.Option("--config", "-c", help="Sweep config (TOML), see configs/sweeps/.")],
    out: Annotated[Path, typer.Option("--out", "-o", help="Sweep directory (created; a rerun resumes).")],
    scheduler: Annotated[
        str | None, typer.Option("--scheduler", help="tcp://HOST:PORT of a running Dask scheduler.")
    ] = None,
    workers: Annotated[
        int | None, typer.Option("--workers", help="Workers of the embedded LocalCluster (default: one per core).")
    ] = None,
    logs: Annotated[bool, typer.Option("--logs", help="Write one MCAP log per trial to OUT/logs.")] = False,
    quiet: QuietOpt = False,
) -> None:
    """Monte-Carlo sweep: draw scenarios (displacement, target, calibration errors, noise), run every method on
    each on Dask (an embedded LocalCluster or --scheduler), stream one row per trial and method; a rerun skips
    the trials already done.

    Reads the sweep config (and OUT/ when resuming). Writes OUT/trials.parquet, OUT/summary.md (success rates
    with Wilson 95% intervals, failure causes), OUT/<figure>.png, OUT/sweep.json (and OUT/logs/).
    """
    with _exit_codes(config):
        from vsplan.sweep.command import sweep_main

        code = sweep_main(config, out, scheduler=scheduler, workers=workers, logs=logs, quiet=quiet)
        if code:
            raise typer.Exit(code)


@app.command()
def inspect(
    file: Annotated[Path, typer.Argument(help="An MCAP file.")],
    as_json: Annotated[bool, typer.Option("--json", help="Print JSON.")] = False,
) -> None:
    """Summarize an MCAP log: topics, schema names, message counts, time span and metadata.

    Reads FILE. Writes nothing.
    """
    with _exit_codes():
        from vsplan.logging import read_mcap

        log = read_mcap(file)
        topics = {
            t: {
                "schema": log.schemas.get(t),
                "messages": len(m),
                "t_start_s": m[0][0] if m else None,
                "t_end_s": m[-1][0] if m else None,
            }
            for t, m in sorted(log.topics.items())
        }
        info = {"file": str(file), "stage": log.stage, "topics": topics, "metadata": log.metadata}
        if as_json:
            typer.echo(json.dumps(info, indent=2, default=str))
            return
        typer.echo(f"{file}  stage={log.stage}")
        for t, d in topics.items():
            span = "" if d["t_start_s"] is None else f"{d['t_start_s']:.3f}..{d['t_end_s']:.3f} s"
            typer.echo(f"  {t:<26} {d['schema']:<28} {d['messages']:>6} msgs  {span}")
        for name, rec in log.metadata.items():
            keys = ", ".join(f"{k}={v if len(v) < 40 else v[:37] + '...'}" for k, v in rec.items())
            typer.echo(f"  metadata {name}: {keys}")


@app.command()
def doctor(file: Annotated[Path, typer.Argument(help="An MCAP file (or its .partial).")]) -> None:
    """Check an MCAP log: magic, record framing, chunk and data/summary CRCs, the summary against a full
    scan; report truncation or corruption with the byte offset where the damage starts.

    Reads FILE. Writes nothing. Prints the report. Exit code 0 healthy, 1 damaged, 2 not readable at all
    (missing, or not an MCAP file).
    """
    with _exit_codes():
        from vsplan.logging import doctor as run_doctor

        if not file.exists():
            raise FileNotFoundError(f"{file}: no such file")
        report = run_doctor(file)
        _result(report.format())
        if "magic" in report.kinds():
            typer.echo(f"error: {file}: not an MCAP file (it does not start with the MCAP magic)", err=True)
            raise typer.Exit(2)
        if not report.healthy:
            raise typer.Exit(1)


@app.command()
def recover(
    src: Annotated[Path, typer.Argument(help="A damaged MCAP file (e.g. servo.mcap.partial of a killed run).")],
    dst: Annotated[Path, typer.Argument(help="Where to write the recovered log (must not exist).")],
    force: ForceOpt = False,
) -> None:
    """Write a valid MCAP file holding every complete chunk (schemas, channels, messages, metadata) of a
    damaged or truncated one.

    Reads SRC. Writes DST. Exit code 1 if no message could be recovered (DST then holds none).
    """
    with _exit_codes():
        from vsplan.logging import recover as run_recover

        if not src.exists():
            raise FileNotFoundError(f"{src}: no such file")
        res = run_recover(src, dst, overwrite=force)
        _result(
            f"{dst}: recovered {res.messages} messages from {res.chunks_recovered} chunks "
            f"({res.chunks_dropped} damaged chunks dropped, {res.orphaned_messages} orphaned messages)"
        )
        if res.messages == 0:
            where = "" if res.damage_offset is None else f"; the damage starts at byte {res.damage_offset}"
            typer.echo(
                f"error: {src}: nothing recovered: no complete chunk holds a message{where} "
                f"(a log cut inside its first chunk keeps nothing); {dst} holds no message",
                err=True,
            )
            raise typer.Exit(1)


@app.command()
def export(
    run_dir: Annotated[Path, typer.Argument(help="A run directory (vsplan run --out).")],
    to: Annotated[str, typer.Option("--to", help="parquet (a table per topic) or ros2 (a ROS 2 bag).")] = "parquet",
    out: Annotated[
        Path | None, typer.Option("--out", "-o", help="Where to write (default RUN_DIR/parquet or RUN_DIR/ros2).")
    ] = None,
    force: ForceOpt = False,
) -> None:
    """Export every stage log of a run: tables for pandas, or a ROS 2 bag for ROS 2 tools.

    --to parquet: OUT/<stage>/<topic>.parquet, column t (s) then the message fields flattened.
    --to ros2: OUT/ is a rosbag2 directory (metadata.yaml + ros2.mcap, ROS 2 Jazzy message definitions,
    CDR) with every topic of the run under its name and message count, as standard ROS 2 messages:
    images sensor_msgs/CompressedImage, calibrations sensor_msgs/CameraInfo, the planned path
    geometry_msgs/PoseArray, transforms tf2_msgs/TFMessage (remap /servo/tf:=/tf to play them), joints
    sensor_msgs/JointState, the 3D scene visualization_msgs/MarkerArray, feature overlays
    visualization_msgs/ImageMarker, vsplan's records diagnostic_msgs/DiagnosticArray (each field as JSON),
    plus /servo/command, the commanded twist as geometry_msgs/TwistStamped. Topics with one message
    (calibrations, path, scene, results, outcome) are offered latched (transient local). Play it with
    `ros2 bag play OUT`, read it with rosbags.

    Reads the stage logs RUN_DIR/<stage>.mcap. Writes OUT/. Prints what it wrote. An existing OUT is kept
    unless --force.
    """
    with _exit_codes():
        from vsplan.logging.export import FORMATS, export_run

        if to not in FORMATS:
            from vsplan.config import ConfigError

            raise ConfigError(f"--to {to!r}: supported formats are {', '.join(FORMATS)}")
        for path in export_run(run_dir, to, out, force=force):
            _result(str(path))


@app.command()
def version() -> None:
    """Print the vsplan version."""
    typer.echo(__version__)


def main() -> None:
    """Console-script entry point (``vsplan``); click maps usage errors to exit code 2."""
    app()
