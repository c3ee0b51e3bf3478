"""doctor() and recover() on real logs: truncation, flipped bytes, broken framing, a SIGKILLed writer."""

from __future__ import annotations

import signal
import struct
import subprocess
import sys
import textwrap
from io import BytesIO
from pathlib import Path

import numpy as np
import pytest
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Message
from mcap.stream_reader import breakup_chunk

from vsplan.errors import LogError, LogExistsError
from vsplan.logging import foxglove as fox
from vsplan.logging import schemas as sch
from vsplan.logging.doctor import RECOVER_METADATA, RecoverResult, doctor, main, recover
from vsplan.logging.reader import read_mcap, stage_of
from vsplan.logging.writer import McapLogWriter, partial_path

DT = 0.04
RECORD = "vsplan.TestDoctorState"
sch.define_record_schema(RECORD, {"i": "integer", "e": "number[2]"})

Msg = tuple[str, int, bytes]  # topic, log_time, data


def _write_sample(path: Path, seconds: float = 5.0, compression: str = "zstd") -> None:
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (24, 32, 3), dtype=np.uint8)
    with McapLogWriter(path, stage="servo", seed=3, compression=compression) as log:
        for i in range(round(seconds / DT)):
            t = i * DT
            log.write("/servo/state", RECORD, t, {"i": i, "e": [t, 2 * t]})
            if i % 5 == 0:
                log.write("/camera/image", fox.COMPRESSED_IMAGE, t, fox.compressed_image_msg(t, "camera", img))


@pytest.fixture(scope="module")
def sample(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("doctor") / "sample.mcap"
    _write_sample(path)
    return path


@pytest.fixture(scope="module")
def raw_sample(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Like ``sample`` but with uncompressed chunks: flipped payload bytes are caught by the CRC only."""
    path = tmp_path_factory.mktemp("doctor_raw") / "sample.mcap"
    _write_sample(path, seconds=3.0, compression="none")
    return path


def _layout(data: bytes) -> list[tuple[int, int, int]]:
    """Top-level records ``(offset, opcode, end)`` of an intact file (independent of vsplan's parser)."""
    pos, out = 8, []
    while pos + 9 <= len(data) - 8:
        opcode, length = struct.unpack_from("<BQ", data, pos)
        out.append((pos, opcode, pos + 9 + length))
        pos += 9 + length
    return out


def _chunk_messages(data: bytes) -> list[tuple[int, int, list[Msg]]]:
    """``(offset, end, messages)`` per chunk, decoded with mcap's own chunk parser."""
    topics: dict[int, str] = {}
    out = []
    for off, opcode, end in _layout(data):
        if opcode != 0x06:
            continue
        chunk = Chunk.read(ReadDataStream(BytesIO(data[off + 9 : end])))
        msgs: list[Msg] = []
        for rec in breakup_chunk(chunk, validate_crc=True):
            if isinstance(rec, Channel):
                topics[rec.id] = rec.topic
            elif isinstance(rec, Message):
                msgs.append((topics[rec.channel_id], rec.log_time, rec.data))
        out.append((off, end, msgs))
    return out


def _messages(path: Path) -> list[Msg]:
    with open(path, "rb") as fh:
        return [(c.topic, m.log_time, m.data) for _, c, m in make_reader(fh).iter_messages(log_time_order=False)]


def _check_recovered(res: RecoverResult, original: Path, expected: list[Msg]) -> None:
    """The recovered file is healthy, holds exactly ``expected`` and keeps schemas and metadata."""
    rep = doctor(res.output)
    assert rep.healthy, rep.format()
    assert _messages(res.output) == expected
    log = read_mcap(res.output)
    assert log.metadata["vsplan.run"] == read_mcap(original).metadata["vsplan.run"]
    assert log.metadata[RECOVER_METADATA]["source"] == str(res.source)
    assert log.metadata[RECOVER_METADATA]["messages"] == str(len(expected))
    schemas = read_mcap(original).schemas
    for topic in log.schemas:
        assert log.schemas[topic] == schemas[topic]
        assert log.encodings[topic] == read_mcap(original).encodings[topic]  # protobuf or json, kept


def test_healthy_file(sample: Path) -> None:
    rep = doctor(sample)
    assert rep.healthy and rep.damage_offset is None, rep.format()
    assert rep.has_summary and not rep.truncated and rep.data_crc_checked and rep.summary_crc_checked
    assert rep.messages == {"/servo/state": 125, "/camera/image": 25} == rep.summary_messages
    assert rep.chunks == len(_chunk_messages(sample.read_bytes())) >= 5 and rep.bad_chunks == 0
    assert rep.metadata == ["vsplan.run"]
    assert "healthy" in str(rep)


def _cut_points(data: bytes) -> dict[str, tuple[int, int]]:
    """name -> (cut length, offset where the damage starts)."""
    layout = _layout(data)
    chunks = [(off, end) for off, op, end in layout if op == 0x06]
    data_end = next(off for off, op, _ in layout if op == 0x0F)
    first_summary = data_end + 9 + 4
    return {
        "in_header": (20, 8),
        "mid_chunk": ((chunks[2][0] + chunks[2][1]) // 2, chunks[2][0]),
        "after_chunk": (chunks[3][0], chunks[3][0]),  # chunk 2 and its message indexes are complete
        "chunk_prefix": (chunks[3][0] + 5, chunks[3][0]),
        "in_summary": (first_summary + 11, first_summary),
        "in_closing_magic": (len(data) - 4, len(data) - 8),
    }


@pytest.mark.parametrize(
    "case", ["in_header", "mid_chunk", "after_chunk", "chunk_prefix", "in_summary", "in_closing_magic"]
)
def test_truncated_file(sample: Path, tmp_path: Path, case: str) -> None:
    data = sample.read_bytes()
    cut, damage = _cut_points(data)[case]
    bad = tmp_path / "sample.mcap.partial"
    bad.write_bytes(data[:cut])
    rep = doctor(bad)
    assert not rep.healthy and rep.truncated
    assert rep.damage_offset == damage, rep.format()
    assert "truncated" in rep.kinds()
    expected = [m for off, end, msgs in _chunk_messages(data) if end <= cut for m in msgs]
    res = recover(bad, tmp_path / "recovered.mcap")
    assert res.messages == len(expected) and res.chunks_dropped == 0 and res.orphaned_messages == 0
    assert res.damage_offset is not None and res.damage_offset >= min(damage, cut)
    if case == "in_header":
        assert _messages(res.output) == [] and doctor(res.output).healthy
        return
    _check_recovered(res, sample, expected)
    if case in ("in_summary", "in_closing_magic"):
        assert len(expected) == 150  # the whole data section survived


@pytest.mark.parametrize("k", [0, 2])
def test_flipped_bytes_inside_a_chunk(sample: Path, tmp_path: Path, k: int) -> None:
    data = bytearray(sample.read_bytes())
    chunks = _chunk_messages(bytes(data))
    off, end, _ = chunks[k]
    for i in range(off + 9 + 44 + 30, off + 9 + 44 + 34):  # inside the zstd payload
        data[i] ^= 0xFF
    bad = tmp_path / "flipped.mcap"
    bad.write_bytes(bytes(data))
    rep = doctor(bad)
    assert not rep.healthy and not rep.truncated
    assert rep.damage_offset == off, rep.format()
    assert rep.kinds() & {"chunk_crc", "chunk_decompress"}
    assert "data_crc" in rep.kinds() and "summary_mismatch" in rep.kinds()
    assert rep.bad_chunks == 1
    assert "DAMAGED" in rep.format() and f"byte {off}" in rep.format()
    res = recover(bad, tmp_path / "recovered.mcap")
    assert res.chunks_dropped == 1 and res.damage_offset == off
    # chunk 0 also held the schema and channel records: they come from the intact summary then
    expected = [m for j, (_, _, msgs) in enumerate(chunks) if j != k for m in msgs]
    _check_recovered(res, sample, expected)


def test_chunk_crc_mismatch_in_uncompressed_chunk(raw_sample: Path, tmp_path: Path) -> None:
    data = bytearray(raw_sample.read_bytes())
    chunks = _chunk_messages(bytes(data))
    off, end, _ = chunks[1]
    i = data.index(b'"e":[', off)  # a digit inside a message's JSON, records stay parseable
    data[i + 5] = ord("7") if data[i + 5] != ord("7") else ord("8")
    bad = tmp_path / "crc.mcap"
    bad.write_bytes(bytes(data))
    rep = doctor(bad)
    assert rep.damage_offset == off and "chunk_crc" in rep.kinds() and "chunk_decompress" not in rep.kinds()
    res = recover(bad, tmp_path / "recovered.mcap")
    assert res.chunks_dropped == 1
    _check_recovered(res, raw_sample, [m for j, (_, _, msgs) in enumerate(chunks) if j != 1 for m in msgs])


def test_corrupt_chunk_length_breaks_framing_and_recover_resyncs(sample: Path, tmp_path: Path) -> None:
    data = bytearray(sample.read_bytes())
    chunks = _chunk_messages(bytes(data))
    off = chunks[1][0]
    data[off + 1 : off + 9] = struct.pack("<Q", 2**40)  # length far past the end of the file
    bad = tmp_path / "framing.mcap"
    bad.write_bytes(bytes(data))
    rep = doctor(bad)
    assert rep.damage_offset == off and "framing" in rep.kinds() and not rep.truncated, rep.format()
    res = recover(bad, tmp_path / "recovered.mcap")
    assert res.resyncs >= 1
    expected = [m for j, (_, _, msgs) in enumerate(chunks) if j != 1 for m in msgs]
    _check_recovered(res, sample, expected)


def test_flipped_byte_in_summary(sample: Path, tmp_path: Path) -> None:
    data = bytearray(sample.read_bytes())
    layout = _layout(bytes(data))
    stats = next(off for off, op, _ in layout if op == 0x0B)
    data[stats + 9] ^= 0x01  # message_count of the Statistics record
    bad = tmp_path / "summary.mcap"
    bad.write_bytes(bytes(data))
    rep = doctor(bad)
    first_summary = next(off for off, op, _ in layout if op == 0x0F) + 13
    assert {"summary_crc", "summary_mismatch"} <= rep.kinds()
    assert rep.damage_offset == first_summary, rep.format()
    res = recover(bad, tmp_path / "recovered.mcap")
    _check_recovered(res, sample, [m for _, _, msgs in _chunk_messages(bytes(data)) for m in msgs])


def test_not_mcap_and_missing(tmp_path: Path) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"GIF89a" + bytes(100))
    rep = doctor(junk)
    assert not rep.healthy and rep.damage_offset == 0 and rep.kinds() == {"magic"}
    with pytest.raises(LogError, match="does not exist") as info:
        doctor(tmp_path / "nope.mcap")
    assert str(tmp_path / "nope.mcap") in str(info.value)


def test_recover_refuses_to_overwrite(sample: Path, tmp_path: Path) -> None:
    out = tmp_path / "out.mcap"
    out.write_bytes(b"keep")
    with pytest.raises(LogExistsError):
        recover(sample, out)
    assert out.read_bytes() == b"keep"
    res = recover(sample, out, overwrite=True)
    assert res.messages == 150 and res.damage_offset is None and not partial_path(out).exists()
    with pytest.raises(LogError, match="over its input"):
        recover(out, out, overwrite=True)


def test_command_line(sample: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main([str(sample)]) == 0
    data = sample.read_bytes()
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(data[: len(data) // 2])
    assert main([str(bad), "--recover", str(tmp_path / "fixed.mcap")]) == 1
    out = capsys.readouterr().out
    assert "DAMAGED" in out and "recovered" in out
    assert doctor(tmp_path / "fixed.mcap").healthy
    assert main([str(tmp_path / "missing.mcap")]) == 2


_CHILD = textwrap.dedent(
    """
    import sys, time
    from vsplan.logging import McapLogWriter, define_record_schema
    define_record_schema("vsplan.TestKilled", {"i": "integer"})
    with McapLogWriter(sys.argv[1], stage="servo", flush_interval_s=1.0) as log:
        for i in range(1_000_000):
            log.write("/servo/state", "vsplan.TestKilled", i * 0.04, {"i": i})  # 25 Hz of simulated time
            print(i, flush=True)
            time.sleep(0.002)
    """
)


def test_sigkilled_writer_loses_at_most_the_open_chunk(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-c", _CHILD, str(path)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    last = -1
    try:
        assert proc.stdout is not None
        for line in proc.stdout:
            last = int(line)
            if last >= 130:  # 5.2 s of simulated time
                break
    finally:
        proc.send_signal(signal.SIGKILL)
        rest, err = proc.communicate(timeout=30)
    assert last >= 130, f"child stopped early: {err}"
    assert proc.returncode == -signal.SIGKILL
    last = max([last, *(int(x) for x in rest.split())])  # lines printed before it died

    assert not path.exists()  # a killed writer never leaves a file that looks finished
    part = partial_path(path)
    with pytest.raises(LogError, match="truncated or unfinished"):
        read_mcap(part)
    rep = doctor(part)
    assert not rep.healthy and rep.truncated
    res = recover(part, tmp_path / "recovered.mcap")
    got = [m["i"] for _, m in read_mcap(res.output).topics["/servo/state"]]
    assert got == list(range(len(got)))  # a gap-free prefix
    # the child may have written one message more than it printed; the open chunk spans < 1 s
    assert got[-1] * DT >= last * DT - 1.0 - DT - 1e-9, (got[-1], last)
    assert got[-1] <= last + 1
    assert stage_of(res.output) == "servo" and res.metadata >= 1


def test_doctor_decodes_every_message_with_its_schema(tmp_path: Path) -> None:
    """JSON records and Foxglove protobuf messages are decoded (with the schema in the file); a bad one is named."""
    from mcap.writer import Writer

    good = fox.frame_transforms_msg(0.0, [("world", "camera", np.eye(4))])
    name, enc, data = fox.schema_of(good)
    path = tmp_path / "mixed.mcap"
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema(name, enc, data)
        tf = w.register_channel("/tf", "protobuf", sid)
        jid = w.register_schema("vsplan.X", "jsonschema", b'{"type": "object"}')
        js = w.register_channel("/x", "json", jid)
        w.add_message(tf, 0, good.encode(), 0)
        w.add_message(tf, 1, good.encode() + b"\xa0\x06\x01", 1)  # a field FrameTransforms does not define
        w.add_message(js, 2, b'{"a": 1}', 2)
        w.add_message(js, 3, b"{not json", 3)
        w.finish()
    rep = doctor(path)
    assert rep.messages == {"/tf": 2, "/x": 2} and rep.decoded == {"/tf": 1, "/x": 1}
    assert [i.kind for i in rep.issues] == ["message_decode", "message_decode"]
    assert "not in the stored schema" in rep.format() and "topic '/x'" in rep.format()
