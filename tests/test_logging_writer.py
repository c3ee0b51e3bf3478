"""McapLogWriter: round trips through mcap's own reader, temp name, crash behaviour, chunk flushing."""

from __future__ import annotations

import json
import struct
from io import BytesIO
from pathlib import Path

import numpy as np
import pytest
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import StreamReader, breakup_chunk

from vsplan.errors import LogExistsError
from vsplan.logging import foxglove as fox
from vsplan.logging import schemas as sch
from vsplan.logging.reader import read_mcap
from vsplan.logging.writer import (
    ABORT_METADATA,
    RUN_METADATA,
    McapLogWriter,
    git_commit,
    partial_path,
    run_metadata,
)

DT = 0.04  # 25 Hz
RECORD = "vsplan.TestWriterState"
sch.define_record_schema(RECORD, {"i": "integer", "e": "number[2]"})

try:
    import jsonschema
except ImportError:  # pragma: no cover
    jsonschema = None


def _rigid(z: float) -> np.ndarray:
    T = np.eye(4)
    T[2, 3] = z
    return T


def _all_messages(t: float) -> dict[str, tuple[str, dict]]:
    rgb = np.zeros((24, 32, 3), np.uint8)
    rgb[:, :, 1] = 200
    K = np.array([[100.0, 0, 16], [0, 100, 12], [0, 0, 1]])
    pts = np.array([[1.0, 2.0], [3.0, 4.0]])
    return {
        "/camera/image": (fox.COMPRESSED_IMAGE, fox.compressed_image_msg(t, "camera", rgb)),
        "/camera/calibration": (fox.CAMERA_CALIBRATION, fox.camera_calibration_msg(t, "camera", K, 32, 24)),
        "/camera/annotations": (
            fox.IMAGE_ANNOTATIONS,
            fox.image_annotations_msg(t, {"measured": pts, "planned": pts + 1, "desired": pts + 2}),
        ),
        "/tf": (fox.FRAME_TRANSFORMS, fox.frame_transforms_msg(t, [("world", "camera", _rigid(t))])),
        "/plan/poses": (fox.POSES_IN_FRAME, fox.poses_in_frame_msg(t, "world", [_rigid(0.0), _rigid(t)])),
    }


def _chunks(path: Path) -> list[Chunk]:
    with open(path, "rb") as fh:
        return [r for r in StreamReader(fh, emit_chunks=True).records if isinstance(r, Chunk)]


def test_round_trip_every_foxglove_helper_through_mcap_reader(tmp_path: Path) -> None:
    """Foxglove-typed topics carry the SDK's own schema and encoding; records carry their JSON schema."""
    path = tmp_path / "all.mcap"
    sent: dict[str, list[bytes]] = {}
    with McapLogWriter(path, stage="test") as log:
        for i in range(5):
            t = i * DT
            for topic, (schema, msg) in _all_messages(t).items():
                log.write(topic, schema, t, msg)
                sent.setdefault(topic, []).append(msg.encode())
            log.write("/state", RECORD, t, {"i": i, "e": np.array([t, -t])})
    assert path.exists() and not partial_path(path).exists()
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None
        by_topic = {ch.topic: ch for ch in summary.channels.values()}
        expected_schema = {topic: schema for topic, (schema, _) in _all_messages(0.0).items()} | {"/state": RECORD}
        assert set(by_topic) == set(expected_schema)
        for topic, ch in by_topic.items():
            schema = summary.schemas[ch.schema_id]
            assert schema.name == expected_schema[topic]
            if topic == "/state":
                assert (schema.encoding, ch.message_encoding) == ("jsonschema", "json")
                assert json.loads(schema.data) == sch.get_schema(schema.name)
            else:
                assert (schema.encoding, ch.message_encoding) == ("protobuf", "protobuf")
                assert (schema.encoding, schema.data) == fox.official_schema(schema.name)
        got: dict[str, list[tuple[int, int, bytes]]] = {}
        for schema, ch, msg in reader.iter_messages():
            got.setdefault(ch.topic, []).append((msg.log_time, msg.publish_time, msg.data))
            if jsonschema is not None and schema.encoding == "jsonschema":
                jsonschema.validate(json.loads(msg.data), json.loads(schema.data))
    for topic, msgs in sent.items():
        assert [m for _, _, m in got[topic]] == msgs  # the SDK's bytes, unchanged
        assert [lt for lt, _, _ in got[topic]] == [round(i * DT * 1e9) for i in range(5)]
        assert all(lt == pt for lt, pt, _ in got[topic])
    states = [json.loads(m) for _, _, m in got["/state"]]
    assert states[2] == {"timestamp": {"sec": 0, "nsec": 80_000_000}, "i": 2, "e": [0.08, -0.08]}
    log = read_mcap(path)
    image = log.messages("/camera/image")[0][1]
    assert image["data"][:2] == b"\xff\xd8" and image["format"] == "jpeg"  # JPEG SOI marker
    img = fox.decode_compressed_image(image)
    assert img.shape == (24, 32, 3) and abs(int(img[5, 5, 1]) - 200) < 10
    tf = log.messages("/tf")[3][1]["transforms"][0]
    assert tf["child_frame_id"] == "camera" and tf["translation"]["z"] == pytest.approx(3 * DT)
    assert tf["timestamp"] == {"sec": 0, "nsec": 120_000_000}
    ann = log.messages("/camera/annotations")[0][1]
    assert [t["text"] for t in ann["texts"]] == ["m0", "m1", "p0", "p1", "d0", "d1"]


def test_foxglove_topic_refuses_a_dict_and_a_wrong_type(tmp_path: Path) -> None:
    with McapLogWriter(tmp_path / "x.mcap") as log:
        with pytest.raises(sch.SchemaError, match="foxglove.messages objects"):
            log.write("/tf", fox.FRAME_TRANSFORMS, 0.0, {"transforms": []})
        with pytest.raises(sch.SchemaError, match="written as foxglove.PosesInFrame"):
            log.write("/tf", fox.POSES_IN_FRAME, 0.0, fox.frame_transforms_msg(0.0, []))


def test_zstd_chunks_and_crcs(tmp_path: Path) -> None:
    path = tmp_path / "z.mcap"
    with McapLogWriter(path) as log:
        for i in range(100):
            log.write("/state", RECORD, i * DT, {"i": i, "e": [0.0, 1.0]})
    chunks = _chunks(path)
    assert chunks and all(c.compression == "zstd" for c in chunks)
    assert all(c.uncompressed_crc != 0 for c in chunks)
    assert sum(len(c.data) for c in chunks) < sum(c.uncompressed_size for c in chunks)
    with open(path, "rb") as fh:  # validates chunk CRCs and the data-section CRC
        n = sum(1 for _ in make_reader(fh, validate_crcs=True).iter_messages())
    assert n == 100
    with open(path, "rb") as fh:
        assert all(ci.compression == "zstd" for ci in make_reader(fh).get_summary().chunk_indexes)


def test_metadata_round_trip_and_run_record(tmp_path: Path) -> None:
    path = tmp_path / "meta.mcap"
    cfg = {"gain": 0.5, "dims": [1, 2], "out": tmp_path}
    with McapLogWriter(path, stage="plan", config=cfg, seed=7) as log:
        log.add_metadata("extra", {"a": "1", "b": "two"})
        log.write("/state", RECORD, 0.0, {"i": 0, "e": [0.0, 0.0]})
    with open(path, "rb") as fh:
        meta = {m.name: m.metadata for m in make_reader(fh).iter_metadata()}
    assert meta["extra"] == {"a": "1", "b": "two"}
    run = meta[RUN_METADATA]
    assert run["stage"] == "plan" and run["seed"] == "7"
    assert json.loads(run["config"]) == {"gain": 0.5, "dims": [1, 2], "out": str(tmp_path)}
    assert run["vsplan_version"] and run["git_commit"] and run["python_version"]
    assert read_mcap(path).metadata == meta
    with McapLogWriter(tmp_path / "bad.mcap") as log:
        with pytest.raises(TypeError, match="str"):
            log.add_metadata("x", {"a": 1})  # type: ignore[dict-item]


def test_git_commit_is_safe_outside_a_repository(tmp_path: Path) -> None:
    assert git_commit(tmp_path) == ("unknown", "unknown")
    assert git_commit(tmp_path / "missing") == ("unknown", "unknown")
    assert run_metadata("servo", extra={"k": "v"})["k"] == "v"
    with pytest.raises(ValueError):
        run_metadata("")


def test_temp_name_while_writing_then_rename(tmp_path: Path) -> None:
    path = tmp_path / "sub" / "run.mcap"
    with McapLogWriter(path) as log:
        log.write("/state", RECORD, 0.0, {"i": 0, "e": [0.0, 0.0]})
        assert log.partial_path == tmp_path / "sub" / "run.mcap.partial"
        assert log.partial_path.exists() and not path.exists()
    assert path.exists() and not log.partial_path.exists()
    assert [m["i"] for _, m in read_mcap(path).topics["/state"]] == [0]


def test_refuses_to_overwrite_unless_asked(tmp_path: Path) -> None:
    path = tmp_path / "run.mcap"
    path.write_bytes(b"precious")
    with pytest.raises(LogExistsError, match="overwrite=True") as info:
        with McapLogWriter(path):
            pass
    assert isinstance(info.value, FileExistsError) and info.value.path == path
    assert path.read_bytes() == b"precious" and not partial_path(path).exists()
    with McapLogWriter(path, overwrite=True) as log:
        log.write("/state", RECORD, 0.0, {"i": 1, "e": [0.0, 0.0]})
    assert read_mcap(path).topics["/state"][0][1]["i"] == 1


def test_final_file_appearing_meanwhile_is_not_replaced(tmp_path: Path) -> None:
    path = tmp_path / "race.mcap"
    with pytest.raises(LogExistsError):
        with McapLogWriter(path) as log:
            log.write("/state", RECORD, 0.0, {"i": 2, "e": [0.0, 0.0]})
            path.write_bytes(b"other process")
    assert path.read_bytes() == b"other process"
    assert read_mcap(partial_path(path)).topics["/state"][0][1]["i"] == 2  # finished, kept as .partial


def test_exception_in_block_keeps_partial_name_but_file_is_finished(tmp_path: Path) -> None:
    path = tmp_path / "crash.mcap"
    with pytest.raises(RuntimeError, match="boom"):
        with McapLogWriter(path, stage="servo") as log:
            for i in range(60):
                log.write("/state", RECORD, i * DT, {"i": i, "e": [0.0, 0.0]})
            raise RuntimeError("boom")
    assert not path.exists()
    part = partial_path(path)
    assert part.exists()
    log = read_mcap(part)  # readable: summary and footer were written
    assert [m["i"] for _, m in log.topics["/state"]] == list(range(60))
    assert log.aborted == "RuntimeError: boom"
    assert log.metadata[ABORT_METADATA]["exception"] == "RuntimeError: boom"


def test_writer_outside_its_lifetime(tmp_path: Path) -> None:
    writer = McapLogWriter(tmp_path / "life.mcap")
    with pytest.raises(RuntimeError, match="not open"):
        writer.write("/state", RECORD, 0.0, {"i": 0, "e": [0.0, 0.0]})
    with writer as log:
        log.write("/state", RECORD, 0.0, {"i": 0, "e": [0.0, 0.0]})
    with pytest.raises(RuntimeError, match="closed"):
        writer.write("/state", RECORD, 0.0, {"i": 0, "e": [0.0, 0.0]})
    with pytest.raises(RuntimeError, match="only once"):
        writer.open()
    with pytest.raises(ValueError):
        McapLogWriter(tmp_path / "v.mcap", flush_interval_s=0.0)


def test_stale_partial_is_replaced(tmp_path: Path) -> None:
    path = tmp_path / "again.mcap"
    partial_path(path).write_bytes(b"left over by a crash")
    with McapLogWriter(path) as log:
        log.write("/state", RECORD, 0.0, {"i": 3, "e": [0.0, 0.0]})
    assert not partial_path(path).exists() and read_mcap(path).topics["/state"][0][1]["i"] == 3


def test_write_rejects_bad_messages(tmp_path: Path) -> None:
    with McapLogWriter(tmp_path / "bad.mcap") as log:
        with pytest.raises(sch.SchemaError, match="unknown schema"):
            log.write("/x", "vsplan.NotDeclared", 0.0, {"a": 1})
        with pytest.raises(sch.SchemaError, match="/state"):
            log.write("/state", RECORD, 0.0, {"i": 0, "e": [0.0]})
        log.write("/state", RECORD, 0.0, {"i": 0, "e": [np.nan, 1.0]})  # NaN -> null in records
        with pytest.raises(sch.SchemaError, match="already carries"):
            log.write("/state", fox.POSES_IN_FRAME, 0.0, fox.poses_in_frame_msg(0.0, "w", []))
        with pytest.raises(sch.SchemaError, match="foxglove.messages objects"):
            log.write("/tf", fox.FRAME_TRANSFORMS, 0.0, {})
        with pytest.raises(sch.SchemaError, match="must be finite"):
            fox.camera_calibration_msg(0.0, "camera", np.eye(3), 4, 3, D=[np.nan])
        with pytest.raises(sch.SchemaError):
            log.write("/state", RECORD, -1.0, {"i": 0, "e": [0.0, 0.0]})
    log = read_mcap(tmp_path / "bad.mcap")
    assert log.topics["/state"][0][1]["e"] == [None, 1.0]
    assert set(log.topics) == {"/state"}  # rejected messages registered no channel
    with open(tmp_path / "bad.mcap", "rb") as fh:
        assert [ch.topic for ch in make_reader(fh).get_summary().channels.values()] == ["/state"]


def _top_level_chunks(data: bytes) -> list[Chunk]:
    """Complete chunk records of a (possibly unfinished) file, parsed with mcap's record classes."""
    pos, out = 8, []
    while pos + 9 <= len(data):
        opcode, length = struct.unpack_from("<BQ", data, pos)
        if pos + 9 + length > len(data):
            break
        if opcode == 0x06:  # CHUNK
            out.append(Chunk.read(ReadDataStream(BytesIO(data[pos + 9 : pos + 9 + length]))))
        pos += 9 + length
    return out


def _messages_on_disk(path: Path) -> list[int]:
    """The ``i`` of every message in the complete chunks of a file that may still be being written."""
    out = []
    for chunk in _top_level_chunks(path.read_bytes()):
        out += [json.loads(r.data)["i"] for r in breakup_chunk(chunk, validate_crc=True) if isinstance(r, Message)]
    return out


def test_chunk_closed_every_flush_interval_of_simulated_time(tmp_path: Path) -> None:
    path = tmp_path / "flush.mcap"
    with McapLogWriter(path, flush_interval_s=1.0) as log:
        for i in range(101):  # 0 .. 4.0 s at 25 Hz
            log.write("/state", RECORD, i * DT, {"i": i, "e": [0.0, 0.0]})
            on_disk = _messages_on_disk(log.partial_path)
            # everything older than one flush interval (plus one period) is already in the OS file
            assert on_disk == list(range(len(on_disk)))
            assert (i - len(on_disk) + 1) * DT <= 1.0 + DT + 1e-9
        forced = log.forced_chunk_boundaries
    spans = [(c.message_end_time - c.message_start_time) * 1e-9 for c in _chunks(path)]
    assert forced >= 3 and len(spans) == forced + 1
    assert all(1.0 - 1e-9 <= s <= 1.0 + DT + 1e-9 for s in spans[:-1])  # closed by the interval
    assert spans[-1] < 1.0  # closed by finish()


def test_chunk_closed_at_chunk_size_and_flushed(tmp_path: Path) -> None:
    path = tmp_path / "size.mcap"
    payload = "x" * 1000
    name = "vsplan.TestWriterBlob"
    sch.define_record_schema(name, {"i": "integer", "blob": "string"})
    with McapLogWriter(path, chunk_size=8 * 1024, flush_interval_s=1e6) as log:
        for i in range(40):
            log.write("/blob", name, i * 1e-3, {"i": i, "blob": payload})
            assert len(_messages_on_disk(log.partial_path)) >= i + 1 - 8
        on_disk = _messages_on_disk(log.partial_path)
        assert on_disk == list(range(len(on_disk)))
        assert len(on_disk) >= 40 - 8  # at most the open chunk (< 8 kB: 7 messages of 1 kB) is missing
        assert log.forced_chunk_boundaries == 0
    assert len(_chunks(path)) >= 4


def test_explicit_flush_forces_a_chunk_boundary(tmp_path: Path) -> None:
    path = tmp_path / "explicit.mcap"
    with McapLogWriter(path, flush_interval_s=100.0, fsync=True) as log:
        log.write("/state", RECORD, 0.0, {"i": 0, "e": [0.0, 0.0]})
        assert _messages_on_disk(log.partial_path) == []
        log.flush()
        assert _messages_on_disk(log.partial_path) == [0]
        log.flush()  # nothing open: no empty chunk
        log.write("/state", RECORD, 0.1, {"i": 1, "e": [0.0, 0.0]})
    assert [len(breakup_chunk(c)) for c in _chunks(path)] == [3, 1]  # schema + channel + msg, then msg
