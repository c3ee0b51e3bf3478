"""read_mcap / topic_frame / stage_of / require_stage and the LogError messages."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from vsplan.errors import LogError
from vsplan.logging import foxglove as fox
from vsplan.logging import schemas as sch
from vsplan.logging.reader import (
    flatten_messages,
    read_mcap,
    read_metadata,
    require_stage,
    stage_of,
    topic_frame,
)
from vsplan.logging.writer import McapLogWriter, partial_path

DT = 0.04
RECORD = "vsplan.TestReaderState"
sch.define_record_schema(RECORD, {"i": "integer", "s": "number", "q": "number[6]", "pts": "number[][2]"})


@pytest.fixture
def plan_log(tmp_path: Path) -> Path:
    path = tmp_path / "plan.mcap"
    K = np.array([[100.0, 0, 16], [0, 100, 12], [0, 0, 1]])
    with McapLogWriter(path, stage="plan", seed=1) as log:
        for i in range(30):
            t = i * DT
            q = np.arange(6.0) + i
            pts = np.ones((1 + i % 3, 2)) * i  # variable number of points
            s = np.nan if i == 4 else t
            log.write("/plan/state", RECORD, t, {"i": i, "s": s, "q": q, "pts": pts})
            if i % 10 == 0:
                log.write(
                    "/camera/calibration", fox.CAMERA_CALIBRATION, t, fox.camera_calibration_msg(t, "cam", K, 32, 24)
                )
                T = np.eye(4)
                T[0, 3] = t
                log.write("/tf", fox.FRAME_TRANSFORMS, t, fox.frame_transforms_msg(t, [("world", "cam", T)]))
    return path


def test_read_mcap_topics_times_and_metadata(plan_log: Path) -> None:
    log = read_mcap(plan_log)
    assert log.path == plan_log and log.stage == "plan" and log.aborted is None
    assert set(log.topics) == {"/plan/state", "/camera/calibration", "/tf"}
    assert log.schemas["/plan/state"] == RECORD and log.encodings["/tf"] == ("protobuf", "protobuf")
    states = log.messages("/plan/state")
    assert [round(t, 9) for t, _ in states] == [round(i * DT, 9) for i in range(30)]
    assert states[4][1]["s"] is None and states[3][1]["q"] == [3.0, 4, 5, 6, 7, 8]
    assert log.metadata["vsplan.run"]["seed"] == "1"
    assert read_metadata(plan_log) == log.metadata
    only = read_mcap(plan_log, topics=["/tf"])
    assert set(only.topics) == {"/tf"} and only.metadata == log.metadata
    with pytest.raises(LogError, match="no topic '/nope'.*/plan/state"):
        log.messages("/nope")


def test_topic_frame_columns(plan_log: Path) -> None:
    df = topic_frame(plan_log, "/plan/state")
    assert isinstance(df, pd.DataFrame) and len(df) == 30
    assert list(df.columns) == [
        "t",
        "timestamp.sec",
        "timestamp.nsec",
        "i",
        "s",
        *[f"q[{k}]" for k in range(6)],
        "pts",
    ]
    assert np.allclose(df["t"], np.arange(30) * DT)
    assert df["i"].dtype == np.int64 and df["s"].dtype == np.float64
    assert np.isnan(df["s"][4]) and df["s"][5] == pytest.approx(5 * DT)
    assert df["q[2]"].tolist() == [2.0 + i for i in range(30)]
    assert df["pts"].dtype == object and df["pts"][2] == [2.0] * 6  # variable length: kept as (flat) lists
    cal = topic_frame(plan_log, "/camera/calibration")
    assert [f"K[{k}]" for k in range(9)] == [c for c in cal.columns if c.startswith("K[")]
    assert len([c for c in cal.columns if c.startswith("P[")]) == 12
    assert cal["width"].tolist() == [32, 32, 32] and cal["frame_id"].tolist() == ["cam"] * 3
    tf = topic_frame(read_mcap(plan_log), "/tf")  # also accepts an McapLog
    assert tf.columns.tolist() == ["t", "transforms"]  # arrays of objects stay as lists
    assert tf["transforms"][1][0]["translation"]["x"] == pytest.approx(0.4)


def test_array_restores_record_shapes(plan_log: Path) -> None:
    log = read_mcap(plan_log)
    q = log.array("/plan/state", "q")
    assert q.shape == (30, 6) and q[3].tolist() == [3.0, 4, 5, 6, 7, 8]
    s = log.array("/plan/state", "s")
    assert s.shape == (30,) and np.isnan(s[4]) and s[5] == pytest.approx(5 * DT)
    pts = log.arrays("/plan/state", "pts")
    assert [p.shape for p in pts[:4]] == [(1, 2), (2, 2), (3, 2), (1, 2)]
    assert np.all(pts[2] == 2.0)
    with pytest.raises(LogError, match="varying shapes"):
        log.array("/plan/state", "pts")
    with pytest.raises(LogError, match="no field 'nope'"):
        log.array("/plan/state", "nope")
    K = log.array("/camera/calibration", "K")  # not a record: plain numpy conversion
    assert K.shape == (3, 9)


def test_flatten_messages_rules() -> None:
    msgs = [
        (0.0, {"a": {"b": 1, "c": [1.0, 2.0]}, "t": 5, "M": [[1, 2], [3, 4]], "big": list(range(100))}),
        (1.0, {"a": {"b": 2, "c": [3.0, None]}, "t": 6, "M": [[5, 6], [7, 8]], "big": list(range(100))}),
    ]
    df = flatten_messages(msgs)
    assert df.columns.tolist() == [
        "t",
        "a.b",
        "a.c[0]",
        "a.c[1]",
        "msg.t",
        "M[0][0]",
        "M[0][1]",
        "M[1][0]",
        "M[1][1]",
        "big",
    ]
    assert df["t"].tolist() == [0.0, 1.0] and df["msg.t"].tolist() == [5, 6]
    assert np.isnan(df["a.c[1]"][1]) and df["M[1][0]"].tolist() == [3, 7]
    assert len(df["big"][0]) == 100  # more than max_expand values: one list column
    assert flatten_messages(msgs, max_expand=200).shape[1] == 9 + 100
    assert flatten_messages([]).columns.tolist() == ["t"]


def test_stage_of_and_require_stage(plan_log: Path) -> None:
    assert stage_of(plan_log) == "plan"
    assert require_stage(plan_log, "plan") == "plan"
    with pytest.raises(LogError, match="wrong stage.*'plan' log, expected a 'servo' log") as info:
        require_stage(plan_log, "servo")
    assert str(info.value).startswith(str(plan_log))


def test_stage_missing(tmp_path: Path) -> None:
    path = tmp_path / "nostage.mcap"
    with McapLogWriter(path) as log:
        log.write("/plan/state", RECORD, 0.0, {"i": 0, "s": 0.0, "q": [0.0] * 6, "pts": []})
    with pytest.raises(LogError, match="no 'vsplan.run' metadata") as info:
        stage_of(path)
    assert info.value.path == path


def test_log_error_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "missing.mcap"
    for fn in (read_mcap, stage_of, read_metadata, lambda p: topic_frame(p, "/x")):
        with pytest.raises(LogError, match="does not exist") as info:
            fn(path)
        assert str(info.value).startswith(f"{path}: ")


def test_log_error_not_mcap(tmp_path: Path) -> None:
    path = tmp_path / "notes.mcap"
    path.write_text("just some text, not an mcap file at all")
    with pytest.raises(LogError, match="not an MCAP file") as info:
        read_mcap(path)
    assert str(path) in str(info.value)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(LogError, match="empty"):
        stage_of(empty)


def test_log_error_truncated(plan_log: Path) -> None:
    data = plan_log.read_bytes()
    cut = plan_log.with_name("cut.mcap")
    cut.write_bytes(data[: len(data) // 2])
    for fn in (read_mcap, stage_of):
        with pytest.raises(LogError, match="truncated") as info:
            fn(cut)
        assert str(info.value).startswith(str(cut)) and "recover" in str(info.value)


def test_log_error_unfinished_partial(tmp_path: Path) -> None:
    path = tmp_path / "live.mcap"
    with McapLogWriter(path) as log:
        log.write("/plan/state", RECORD, 0.0, {"i": 0, "s": 0.0, "q": [0.0] * 6, "pts": []})
        log.flush()
        with pytest.raises(LogError, match="interrupted run") as info:
            read_mcap(partial_path(path))
        assert str(info.value).startswith(str(partial_path(path)))


def _first_chunk_offset(data: bytes) -> int:
    pos = 8
    while pos + 9 <= len(data):
        opcode, length = struct.unpack_from("<BQ", data, pos)
        if opcode == 0x06:
            return pos
        pos += 9 + length
    raise AssertionError("no chunk")


def test_log_error_corrupt(plan_log: Path) -> None:
    data = bytearray(plan_log.read_bytes())
    payload = _first_chunk_offset(bytes(data)) + 9 + 44 + 20  # inside the zstd payload of the first chunk
    for k in range(payload, payload + 4):
        data[k] ^= 0x5A
    bad = plan_log.with_name("bad.mcap")
    bad.write_bytes(bytes(data))
    with pytest.raises(LogError, match="corrupt") as info:
        read_mcap(bad)
    assert str(info.value).startswith(str(bad))
