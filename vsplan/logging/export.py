"""Export a run's MCAP logs: Parquet tables (pandas / Arrow users) or a ROS 2 bag (ROS 2 tools).

``vsplan export RUN --to ros2`` writes ``RUN/ros2/``, a rosbag2 directory of standard ROS 2 messages
(:mod:`vsplan.logging.ros2`).

``vsplan export RUN --to parquet`` writes ``RUN/parquet/<stage>/<topic>.parquet`` (topic ``/servo/state`` ->
``servo_state.parquet``), each the :func:`~vsplan.logging.reader.topic_frame` of that topic: column ``t``
(log time, s of simulated time) then the message's fields flattened (``twist[0]``, ``timestamp.sec``, ...).
Columns whose cells are nested structures Arrow cannot type uniformly (e.g. lists of annotation objects)
are stored as JSON text; ``bytes`` fields (image data) stay binary.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from vsplan.errors import LogError, LogExistsError
from vsplan.logging.reader import read_mcap, topic_frame

#: Stage logs of a run directory, in pipeline order (relative paths).
RUN_LOGS = ("calibrate.mcap", "plan.mcap", "servo.mcap", "analyze/analyze.mcap")

FORMATS = ("parquet", "ros2")
"""Formats of ``vsplan export --to``."""


def topic_file_name(topic: str) -> str:
    """``/servo/state`` -> ``servo_state.parquet``."""
    return topic.strip("/").replace("/", "_") + ".parquet"


def _jsonable(value: Any) -> Any:
    if isinstance(value, bytes):
        return value.hex()
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_jsonable(v) for v in value]
    return value


def _arrow_table(frame):
    import pyarrow as pa

    try:
        return pa.Table.from_pandas(frame, preserve_index=False)
    except (pa.ArrowInvalid, pa.ArrowTypeError, pa.ArrowNotImplementedError):
        pass
    columns = {}
    for name in frame.columns:
        col = frame[name]
        try:
            columns[name] = pa.array(col.tolist(), from_pandas=True)
        except (pa.ArrowInvalid, pa.ArrowTypeError, pa.ArrowNotImplementedError):
            columns[name] = pa.array([None if v is None else json.dumps(_jsonable(v)) for v in col], pa.string())
    return pa.table(columns)


def export_run(
    run_dir: str | Path, to: str = "parquet", out_dir: str | Path | None = None, force: bool = False
) -> list[Path]:
    """Write one Parquet table per topic of every stage log of ``run_dir``, or one ROS 2 bag of them all.

    Parameters
    ----------
    run_dir : str or Path
        A run directory (``vsplan run --out``).
    to : {"parquet", "ros2"}
    out_dir : str or Path, optional
        Default ``run_dir/parquet`` or ``run_dir/ros2`` (the bag directory).
    force : bool
        Replace tables (the bag) that exist.

    Returns
    -------
    list of Path
        The tables written, in stage then topic order; or the bag directory.

    Raises
    ------
    LogError
        No stage log in ``run_dir``, or an unreadable one.
    LogExistsError
        A table (the bag) exists and ``force`` is false (nothing is written then).
    ValueError
        An unknown format.
    """
    if to not in FORMATS:
        raise ValueError(f"--to {to!r}: supported formats are {', '.join(FORMATS)}")
    run = Path(run_dir)
    if not run.is_dir():
        raise LogError(run, "no such run directory")
    logs = [run / rel for rel in RUN_LOGS if (run / rel).exists()]
    if not logs:
        raise LogError(run, f"no stage log ({', '.join(RUN_LOGS)}) in this directory")
    dest = Path(out_dir) if out_dir is not None else run / to
    if to == "ros2":
        from vsplan.logging.ros2 import export_ros2

        return [export_ros2(logs, dest, force=force)]
    plan: list[tuple[Path, Any]] = []
    for path in logs:
        log = read_mcap(path)
        stage = log.stage or path.stem
        for topic in sorted(log.topics):
            plan.append((dest / stage / topic_file_name(topic), topic_frame(log, topic)))
    if not force:
        for target, _ in plan:
            if target.exists():
                raise LogExistsError(target)
    import pyarrow.parquet as pq

    written = []
    for target, frame in plan:
        target.parent.mkdir(parents=True, exist_ok=True)
        tmp = target.with_name(target.name + ".partial")
        pq.write_table(_arrow_table(frame), tmp)
        os.replace(tmp, target)
        written.append(target)
    return written
