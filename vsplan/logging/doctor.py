"""Check MCAP logs for damage and recover what is intact.

:func:`doctor` scans a file record by record and reports every problem with the byte offset where
it starts: bad magic, truncation (including the ``.partial`` left by a killed process), record
framing errors, chunk CRC and decompression errors, MessageIndex records that disagree with their
chunk, a data-section CRC mismatch, a summary CRC mismatch, and a summary (statistics, chunk and
metadata indexes, channels) inconsistent with the full scan.

:func:`recover` writes a new, valid MCAP with every intact chunk, message, schema, channel,
metadata and attachment record of a damaged file. It does not rely on the summary (a truncated
file has none); it skips chunks whose CRC fails and re-synchronizes on the next intact chunk after
damaged framing.

The scan is split by record type as mcap's own ``mcap.stream_reader.StreamReader`` is (one handler
per opcode, :class:`_Scan`), and each record's body is parsed by mcap's record classes
(``vsplan.logging._records.parse_body``). The framing itself is read here, because
``StreamReader`` (mcap 1.6) cannot serve a doctor: it yields records without their byte offsets (the
report gives each issue's offset, and the summary's indexes are checked against the offsets of the
chunks and metadata); it reads a body without bounding it by the declared length, so a corrupt length
or a file cut inside a record raises from inside its generator, which is then finished, with no way to
re-synchronize on the next intact chunk; a CRC mismatch (``validate_crcs``) likewise ends the
iteration; it skips an unknown opcode by its length instead of reporting lost framing; and it checks
no attachment CRC.

Command line: ``python -m vsplan.logging.doctor LOG.mcap [--recover OUT.mcap]``.
"""

from __future__ import annotations

import argparse
import json
import sys
import zlib
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.writer import CompressionType, IndexType, Writer

from vsplan.errors import LogError, LogExistsError, RecordError
from vsplan.logging import foxglove as fox
from vsplan.logging._records import (
    FOOTER_BODY,
    KNOWN_OPCODES,
    MAGIC,
    RECORD_PREFIX,
    attachment_crc_ok,
    chunk_data,
    find_next_chunk,
    iter_chunk_records,
    opcode_name,
    parse_body,
    read_prefix,
)
from vsplan.logging.writer import partial_path, publish, vsplan_version

RECOVER_METADATA = "vsplan.recovered"
"""Metadata record added by :func:`recover` (source file, counts, where the damage started)."""


@dataclass(frozen=True)
class Issue:
    """One problem found by :func:`doctor`.

    Attributes
    ----------
    offset : int
        Byte offset in the file where the damage starts.
    kind : str
        ``magic``, ``truncated``, ``framing``, ``record``, ``chunk_crc``, ``chunk_decompress``,
        ``chunk_records``, ``attachment_crc``, ``message_index``, ``data_crc``, ``summary_crc``,
        ``summary_missing``, ``summary_mismatch``, ``footer``, ``trailing`` or ``message_decode``
        (a message that does not decode with its channel's schema: JSON for vsplan records, the
        protobuf descriptor stored in the file for ``foxglove.*`` types, strictly: no unknown field).
    detail : str
        Human-readable explanation.
    """

    offset: int
    kind: str
    detail: str

    def __str__(self) -> str:
        return f"@{self.offset}: [{self.kind}] {self.detail}"


@dataclass
class DoctorReport:
    """Result of :func:`doctor`.

    Attributes
    ----------
    path : Path
    size : int
        File size in bytes.
    issues : list of Issue
        Empty for a healthy file.
    truncated : bool
        The file ends before its footer and closing magic.
    has_summary : bool
        A summary section was found (after a complete data section).
    chunks : int
        Chunk records whose framing was intact.
    bad_chunks : int
        Of those, chunks that failed decompression, CRC or record parsing.
    messages : dict of str to int
        Messages per topic in intact chunks (full scan).
    decoded : dict of str to int
        Of those, messages per topic that decode with their schema (JSON, or protobuf with the
        descriptor stored in the file).
    summary_messages : dict of str to int or None
        Messages per topic according to the summary's Statistics record.
    metadata : list of str
        Names of the metadata records found.
    data_crc_checked, summary_crc_checked : bool
        Whether a nonzero data-section / summary CRC was present and compared.
    """

    path: Path
    size: int
    issues: list[Issue] = field(default_factory=list)
    truncated: bool = False
    has_summary: bool = False
    chunks: int = 0
    bad_chunks: int = 0
    messages: dict[str, int] = field(default_factory=dict)
    decoded: dict[str, int] = field(default_factory=dict)
    summary_messages: dict[str, int] | None = None
    metadata: list[str] = field(default_factory=list)
    data_crc_checked: bool = False
    summary_crc_checked: bool = False

    @property
    def healthy(self) -> bool:
        """True if no issue was found."""
        return not self.issues

    @property
    def damage_offset(self) -> int | None:
        """Smallest offset of any issue (where the damage starts), None if healthy."""
        return min((i.offset for i in self.issues), default=None)

    def kinds(self) -> set[str]:
        """The set of issue kinds found."""
        return {i.kind for i in self.issues}

    def format(self) -> str:
        """Multi-line human-readable report."""
        state = "healthy" if self.healthy else f"DAMAGED (damage starts at byte {self.damage_offset})"
        lines = [
            f"{self.path}: {state}",
            f"  size {self.size} bytes, {self.chunks} chunks ({self.bad_chunks} bad), "
            f"summary {'present' if self.has_summary else 'absent'}, truncated: {self.truncated}",
            f"  data-section CRC checked: {self.data_crc_checked}, summary CRC checked: {self.summary_crc_checked}",
            f"  metadata: {', '.join(self.metadata) or '-'}",
        ]
        topics = sorted(set(self.messages) | set(self.summary_messages or {}))
        for topic in topics:
            summ = "-" if self.summary_messages is None else self.summary_messages.get(topic, 0)
            lines.append(
                f"  {topic}: {self.messages.get(topic, 0)} messages scanned ({self.decoded.get(topic, 0)} decoded), "
                f"{summ} in summary"
            )
        lines.extend(f"  {issue}" for issue in self.issues)
        return "\n".join(lines)

    def __str__(self) -> str:
        return self.format()


@dataclass
class _ChunkInfo:
    offset: int
    length: int
    chunk: Chunk
    ok: bool
    index: dict[int, list[tuple[int, int]]] = field(default_factory=dict)  # channel -> (time, offset)


def _read(path: str | Path) -> tuple[Path, bytes]:
    p = Path(path)
    if not p.exists():
        raise LogError(p, "file does not exist")
    if not p.is_file():
        raise LogError(p, "not a regular file")
    return p, p.read_bytes()


def doctor(path: str | Path) -> DoctorReport:
    """Check an MCAP file thoroughly; never raises for damaged content.

    Parameters
    ----------
    path : str or Path

    Returns
    -------
    DoctorReport
        ``report.healthy``, ``report.damage_offset``, ``report.issues``, per-topic counts, ...

    Raises
    ------
    LogError
        Only if the file does not exist or is not a regular file.
    """
    p, buf = _read(path)
    rep = DoctorReport(path=p, size=len(buf))
    if len(buf) < len(MAGIC) or buf[: len(MAGIC)] != MAGIC:
        rep.issues.append(Issue(0, "magic", "does not start with the MCAP magic: not an MCAP file or damaged header"))
        return rep
    scan = _Scan(buf, rep)
    scan.scan()
    scan.count()
    if scan.footer is not None and scan.check_footer():
        _check_summary(
            rep,
            scan.summary_records,
            scan.schemas,
            scan.channels,
            scan.counts,
            scan.chunks,
            scan.metadata_at,
            scan.issue,
        )
    return rep


class _Scan:
    """One :func:`doctor` pass over a file's records: the state, and one handler per record type.

    :meth:`scan` frames the records from after the magic to the footer (re-synchronizing on the next
    intact chunk after damaged framing in the data section), :meth:`on_record` dispatches each parsed
    record; :meth:`count` fills the report's counts and :meth:`check_footer` checks the footer and the
    closing magic. Every problem goes to the report through :meth:`issue`, in file order.
    """

    def __init__(self, buf: bytes, rep: DoctorReport) -> None:
        self.buf, self.size, self.rep = buf, len(buf), rep
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.counts: Counter[int] = Counter()
        self.decoded: Counter[int] = Counter()
        self.undecodable: Counter[int] = Counter()
        self.chunks: list[_ChunkInfo] = []
        self.metadata_at: dict[int, str] = {}
        self.last_chunk: _ChunkInfo | None = None
        self.data_end: tuple[int, DataEnd] | None = None
        self.summary_start: int | None = None  # where the first record after DATA_END starts
        self.summary_records: list[tuple[int, McapRecord]] = []
        self.footer: tuple[int, Footer] | None = None
        self.first_data_issue: int | None = None
        self.handlers: dict[type, Callable[[int, int, memoryview, McapRecord], None]] = {
            Chunk: self.on_chunk, Schema: self.on_schema, Channel: self.on_channel, Message: self.on_message,
            Metadata: self.on_metadata, Attachment: self.on_attachment, DataEnd: self.on_data_end,
        }  # fmt: skip

    def issue(self, offset: int, kind: str, detail: str) -> None:
        self.rep.issues.append(Issue(offset, kind, detail))

    def mark_data_issue(self, pos: int) -> None:
        """Remember the first damaged offset of the data section (the data CRC's issue points there)."""
        if self.first_data_issue is None:
            self.first_data_issue = pos

    # --- framing --------------------------------------------------------------------------------------

    def scan(self) -> None:
        """Frame and parse every record from after the magic until the footer or where framing ends."""
        pos: int | None = len(MAGIC)
        first = True
        while pos is not None and self.footer is None and not self._at_end(pos):
            opcode, length = read_prefix(self.buf, pos)
            end = pos + RECORD_PREFIX + length
            if opcode not in KNOWN_OPCODES or end > self.size:
                pos = self._framing_lost(pos, opcode, length)
                continue
            body = memoryview(self.buf)[pos + RECORD_PREFIX : end]
            try:
                rec = parse_body(opcode, body)
            except RecordError as exc:
                self.issue(pos, "record", exc.detail)
                if self.data_end is None:
                    self.mark_data_issue(pos)
                pos, self.last_chunk = end, None
                continue
            if first:
                first = False
                if not isinstance(rec, Header):
                    self.issue(pos, "record", f"first record is {opcode_name(opcode)}, not HEADER")
            self.on_record(pos, end, body, rec)
            pos = end

    def _at_end(self, pos: int) -> bool:
        """True (and the truncation reported) if the file ends at ``pos`` or inside the record prefix there."""
        if pos == self.size:
            self.rep.truncated = True
            where = "summary" if self.data_end is not None else "data section"
            self.issue(pos, "truncated", f"file ends at a record boundary in the {where}, before the footer")
            return True
        if self.size - pos < RECORD_PREFIX:
            self.rep.truncated = True
            self.issue(pos, "truncated", f"file ends inside a record prefix ({self.size - pos} bytes left)")
            return True
        return False

    def _framing_lost(self, pos: int, opcode: int, length: int) -> int | None:
        """A corrupt opcode or length, or a file cut inside this record: where to go on, or None to stop."""
        found = find_next_chunk(self.buf, pos + 1) if self.data_end is None else None
        if found is not None:
            self.issue(
                pos,
                "framing",
                f"{opcode_name(opcode)} record with length {length} breaks the record "
                f"framing; skipping {found[0] - pos} bytes to the next intact chunk @{found[0]}",
            )
            self.mark_data_issue(pos)
            self.last_chunk = None
            return found[0]
        if opcode not in KNOWN_OPCODES:
            self.issue(pos, "framing", f"unknown opcode {opcode_name(opcode)}: record framing is lost from here")
            return None
        self.rep.truncated = True
        self.issue(
            pos,
            "truncated",
            f"{opcode_name(opcode)} record declares {length} bytes but only "
            f"{self.size - pos - RECORD_PREFIX} remain: the file is cut inside this record",
        )
        return None

    # --- records --------------------------------------------------------------------------------------

    def on_record(self, pos: int, end: int, body: memoryview, rec: McapRecord) -> None:
        """Dispatch one parsed record: the footer, a summary record, or a data-section record's handler."""
        if isinstance(rec, Footer):
            self.footer = (pos, rec)
            return
        if self.data_end is not None:
            self.summary_records.append((pos, rec))
            return
        if isinstance(rec, MessageIndex):
            self.on_message_index(pos, rec)
            return
        self.last_chunk = None
        handler = self.handlers.get(type(rec))
        if handler is not None:
            handler(pos, end, body, rec)

    def on_message_index(self, pos: int, rec: MessageIndex) -> None:
        """A MESSAGE_INDEX must follow its chunk and list exactly that chunk's messages of its channel."""
        if self.last_chunk is None:
            self.issue(pos, "message_index", "MESSAGE_INDEX record not directly after a chunk")
        elif self.last_chunk.ok:
            if sorted(rec.records) != sorted(self.last_chunk.index.get(rec.channel_id, [])):
                self.issue(
                    pos,
                    "message_index",
                    f"message index of channel {rec.channel_id} disagrees with chunk @{self.last_chunk.offset}",
                )
                self.mark_data_issue(pos)

    def on_chunk(self, pos: int, end: int, body: memoryview, rec: Chunk) -> None:
        """Decompress and CRC-check a chunk, then handle its records as the data section's own."""
        info = _ChunkInfo(pos, end - pos, rec, ok=True)
        self.chunks.append(info)
        self.last_chunk = info
        try:
            inner = list(iter_chunk_records(chunk_data(rec)))
        except RecordError as exc:
            info.ok = False
            self.issue(pos, exc.kind, f"chunk @{pos}: {exc.detail}")
            self.mark_data_issue(pos)
            return
        for ioff, _iop, irec in inner:
            if isinstance(irec, Schema):
                self.schemas.setdefault(irec.id, irec)
            elif isinstance(irec, Channel):
                self.note_channel(pos, irec)
            elif isinstance(irec, Message):
                self.counts[irec.channel_id] += 1
                self.check_message(pos, irec)
                info.index.setdefault(irec.channel_id, []).append((irec.log_time, ioff))
        times = [t for recs in info.index.values() for t, _ in recs]
        if times and (min(times) != rec.message_start_time or max(times) != rec.message_end_time):
            self.issue(pos, "record", f"chunk @{pos}: message time range in header disagrees with content")

    def on_schema(self, pos: int, end: int, body: memoryview, rec: Schema) -> None:
        self.schemas.setdefault(rec.id, rec)

    def on_channel(self, pos: int, end: int, body: memoryview, rec: Channel) -> None:
        self.note_channel(pos, rec)

    def on_message(self, pos: int, end: int, body: memoryview, rec: Message) -> None:
        self.counts[rec.channel_id] += 1
        self.check_message(pos, rec)

    def on_metadata(self, pos: int, end: int, body: memoryview, rec: Metadata) -> None:
        self.metadata_at[pos] = rec.name
        self.rep.metadata.append(rec.name)

    def on_attachment(self, pos: int, end: int, body: memoryview, rec: Attachment) -> None:
        if not attachment_crc_ok(body):
            self.issue(pos, "attachment_crc", f"attachment {rec.name!r}: CRC mismatch")

    def on_data_end(self, pos: int, end: int, body: memoryview, rec: DataEnd) -> None:
        """The end of the data section: the summary starts after it; compare the data section's CRC."""
        self.data_end = (pos, rec)
        self.summary_start = end
        if rec.data_section_crc == 0:
            return
        self.rep.data_crc_checked = True
        crc = zlib.crc32(memoryview(self.buf)[:pos])
        if crc != rec.data_section_crc:
            where = self.first_data_issue if self.first_data_issue is not None else len(MAGIC)
            self.issue(
                where,
                "data_crc",
                f"data section CRC mismatch (stored 0x{rec.data_section_crc:08x}, "
                f"computed 0x{crc:08x}): damage somewhere in bytes {where}..{pos}",
            )

    def check_message(self, off: int, msg: Message) -> None:
        """Count a message that decodes with its channel's schema; report the first that does not."""
        ch = self.channels.get(msg.channel_id)
        detail = _decode_problem(ch, self.schemas.get(ch.schema_id) if ch is not None else None, msg.data)
        if detail is None:
            self.decoded[msg.channel_id] += 1
            return
        self.undecodable[msg.channel_id] += 1
        if self.undecodable[msg.channel_id] == 1:  # one issue per channel, the count in the summary line
            self.issue(off, "message_decode", detail)

    def note_channel(self, off: int, ch: Channel) -> None:
        """Keep a channel's first definition; report a redefinition that differs."""
        old = self.channels.get(ch.id)
        if old is not None and (old.topic, old.schema_id, old.message_encoding) != (
            ch.topic, ch.schema_id, ch.message_encoding,
        ):  # fmt: skip
            self.issue(off, "record", f"channel {ch.id} redefined: {old.topic!r} vs {ch.topic!r}")
        self.channels.setdefault(ch.id, ch)

    # --- after the scan -------------------------------------------------------------------------------

    def count(self) -> None:
        """The report's chunk and per-topic counts; one issue per channel with several undecodable messages."""
        rep = self.rep
        rep.chunks = len(self.chunks)
        rep.bad_chunks = sum(not c.ok for c in self.chunks)
        topic_of = {cid: ch.topic for cid, ch in self.channels.items()}
        rep.messages = _by_topic(self.counts, topic_of)
        rep.decoded = _by_topic(self.decoded, topic_of)
        for cid, n in self.undecodable.items():
            if n > 1:
                self.issue(self.size, "message_decode", f"{topic_of.get(cid, cid)}: {n} messages in all do not decode")

    def check_footer(self) -> bool:
        """Check the closing magic, DATA_END and the summary CRC; True if there is a summary to check."""
        rep, buf, size = self.rep, self.buf, self.size
        foff, frec = self.footer
        tail = foff + RECORD_PREFIX + FOOTER_BODY
        if buf[tail : tail + len(MAGIC)] != MAGIC:
            if size < tail + len(MAGIC):
                rep.truncated = True
                self.issue(tail, "truncated", "file ends before the closing magic")
            else:
                self.issue(tail, "footer", "closing magic is wrong")
        elif size != tail + len(MAGIC):
            self.issue(tail + len(MAGIC), "trailing", f"{size - tail - len(MAGIC)} bytes after the closing magic")
        if self.data_end is None:
            self.issue(foff, "footer", "footer without a DATA_END record before it")
        if frec.summary_crc != 0:
            rep.summary_crc_checked = True
            start = frec.summary_start if frec.summary_start else foff
            if start > foff:
                self.issue(foff, "footer", f"footer points its summary at {start}, after the footer")
            else:
                crc = zlib.crc32(memoryview(buf)[start : foff + RECORD_PREFIX + 8 + 8])
                if crc != frec.summary_crc:
                    self.issue(
                        start, "summary_crc", f"summary CRC mismatch (stored 0x{frec.summary_crc:08x}, 0x{crc:08x})"
                    )
        if frec.summary_start == 0:
            self.issue(foff, "summary_missing", "the file has no summary section (no indexes or statistics)")
            return False
        rep.has_summary = True
        if self.summary_start is not None and frec.summary_start != self.summary_start:
            self.issue(
                foff,
                "footer",
                f"footer says the summary starts at {frec.summary_start}, it starts at {self.summary_start}",
            )
        return True


def _decode_problem(ch: Channel | None, schema: Schema | None, data: bytes) -> str | None:
    """Why a message does not decode with its channel's schema, or None if it does."""
    if ch is None:
        return "message on an undefined channel"
    where = f"topic {ch.topic!r}"
    try:
        if ch.message_encoding == "json":
            json.loads(data)
        elif ch.message_encoding == "protobuf" and schema is not None and schema.encoding == "protobuf":
            fox.check_message(schema.name, schema.data, data)  # with the file's own schema (any SDK version)
        else:
            enc = schema.encoding if schema is not None else "none"
            return f"{where}: no decoder for message encoding {ch.message_encoding!r} / schema encoding {enc!r}"
    except (ValueError, UnicodeDecodeError) as exc:  # json errors and SchemaError are ValueErrors
        return f"{where}: {exc}"
    return None


def _by_topic(counts: Counter[int] | dict[int, int], topic_of: dict[int, str]) -> dict[str, int]:
    out: Counter[str] = Counter()
    for cid, n in counts.items():
        out[topic_of.get(cid, f"<channel {cid}>")] += n
    return dict(out)


def _check_summary(
    rep: DoctorReport,
    records: list[tuple[int, McapRecord]],
    schemas: dict[int, Schema],
    channels: dict[int, Channel],
    counts: Counter[int],
    chunks: list[_ChunkInfo],
    metadata_at: dict[int, str],
    add: Callable[[int, str, str], None],
) -> None:
    stats = [(o, r) for o, r in records if isinstance(r, Statistics)]
    s_channels = {r.id: (o, r) for o, r in records if isinstance(r, Channel)}
    s_schemas = {r.id: (o, r) for o, r in records if isinstance(r, Schema)}
    chunk_indexes = [(o, r) for o, r in records if isinstance(r, ChunkIndex)]
    meta_indexes = [(o, r) for o, r in records if isinstance(r, MetadataIndex)]
    offsets = [(o, r) for o, r in records if isinstance(r, SummaryOffset)]
    first = records[0][0] if records else None

    for cid, (o, ch) in s_channels.items():
        d = channels.get(cid)
        if d is None or (d.topic, d.schema_id, d.message_encoding) != (ch.topic, ch.schema_id, ch.message_encoding):
            add(o, "summary_mismatch", f"summary channel {cid} ({ch.topic!r}) differs from the data section")
    for sid, (o, sc) in s_schemas.items():
        d = schemas.get(sid)
        if d is None or (d.name, d.encoding, d.data) != (sc.name, sc.encoding, sc.data):
            add(o, "summary_mismatch", f"summary schema {sid} ({sc.name!r}) differs from the data section")
    topic_of = {cid: ch.topic for cid, ch in channels.items()}
    topic_of.update({cid: ch.topic for cid, (_, ch) in s_channels.items()})

    if not stats:
        add(first if first is not None else rep.size, "summary_mismatch", "summary has no STATISTICS record")
    for o, st in stats:
        rep.summary_messages = _by_topic(dict(st.channel_message_counts), topic_of)
        if st.message_count != sum(counts.values()):
            add(
                o,
                "summary_mismatch",
                f"statistics count {st.message_count} messages, the scan found {sum(counts.values())}",
            )
        for cid in sorted(set(st.channel_message_counts) | set(counts)):
            if st.channel_message_counts.get(cid, 0) != counts.get(cid, 0):
                add(
                    o,
                    "summary_mismatch",
                    f"channel {cid} ({topic_of.get(cid, '?')!r}): statistics {st.channel_message_counts.get(cid, 0)}"
                    f" messages, scan {counts.get(cid, 0)}",
                )
        if st.chunk_count != len(chunks):
            add(o, "summary_mismatch", f"statistics count {st.chunk_count} chunks, the scan found {len(chunks)}")
        if st.metadata_count != len(metadata_at):
            add(o, "summary_mismatch", f"statistics count {st.metadata_count} metadata, found {len(metadata_at)}")

    by_offset = {c.offset: c for c in chunks}
    seen: set[int] = set()
    for o, ci in chunk_indexes:
        c = by_offset.get(ci.chunk_start_offset)
        seen.add(ci.chunk_start_offset)
        if c is None:
            add(o, "summary_mismatch", f"chunk index points at {ci.chunk_start_offset}, where no chunk starts")
            continue
        ch = c.chunk
        if (
            ci.chunk_length != c.length
            or ci.message_start_time != ch.message_start_time
            or ci.message_end_time != ch.message_end_time
            or ci.compression != ch.compression
            or ci.compressed_size != len(ch.data)
            or ci.uncompressed_size != ch.uncompressed_size
        ):
            add(c.offset, "summary_mismatch", f"chunk @{c.offset} differs from its chunk index")
    if chunk_indexes:
        for c in chunks:
            if c.offset not in seen:
                add(c.offset, "summary_mismatch", f"chunk @{c.offset} has no chunk index in the summary")

    for o, mi in meta_indexes:
        name = metadata_at.get(mi.offset)
        if name != mi.name:
            add(o, "summary_mismatch", f"metadata index {mi.name!r} points at {mi.offset}: {name!r} found there")

    opcodes_at = {off: type(r) for off, r in records}
    for o, so in offsets:
        if so.group_length and so.group_start not in opcodes_at:
            add(o, "summary_mismatch", f"summary offset for {opcode_name(so.group_opcode)} points nowhere")
        elif so.group_length:
            want = _RECORD_TYPES.get(so.group_opcode)
            if want is not None and opcodes_at[so.group_start] is not want:
                add(o, "summary_mismatch", f"summary offset for {opcode_name(so.group_opcode)} points elsewhere")


_RECORD_TYPES: dict[int, type] = {
    Opcode.SCHEMA: Schema,
    Opcode.CHANNEL: Channel,
    Opcode.STATISTICS: Statistics,
    Opcode.CHUNK_INDEX: ChunkIndex,
    Opcode.METADATA_INDEX: MetadataIndex,
}


# --------------------------------------------------------------------------------------------------
# recovery


@dataclass
class RecoverResult:
    """Result of :func:`recover`.

    Attributes
    ----------
    source, output : Path
    messages : int
        Messages written to ``output``.
    messages_per_topic : dict of str to int
    chunks_recovered, chunks_dropped : int
        Intact chunks copied / damaged chunks skipped.
    schemas, channels, metadata, attachments : int
        Records written to ``output`` (``metadata`` excludes the added ``vsplan.recovered``).
    orphaned_messages : int
        Intact messages dropped because their channel record was lost.
    damage_offset : int or None
        Where the damage of the source starts (None if :func:`recover` saw none).
    resyncs : int
        Times the scan skipped damaged bytes and re-synchronized on the next intact chunk.
    """

    source: Path
    output: Path
    messages: int = 0
    messages_per_topic: dict[str, int] = field(default_factory=dict)
    chunks_recovered: int = 0
    chunks_dropped: int = 0
    schemas: int = 0
    channels: int = 0
    metadata: int = 0
    attachments: int = 0
    orphaned_messages: int = 0
    damage_offset: int | None = None
    resyncs: int = 0


@dataclass
class _Salvage:
    header: Header | None = None
    damage: list[int] = field(default_factory=list)
    chunks_ok: int = 0
    chunks_bad: int = 0
    resyncs: int = 0


def _salvage(buf: bytes, state: _Salvage) -> Iterator[tuple[bool, McapRecord]]:
    """Yield ``(in_summary, record)`` for every intact record, chunk contents expanded."""
    size = len(buf)
    if buf[: len(MAGIC)] == MAGIC:
        pos = len(MAGIC)
    else:
        state.damage.append(0)
        pos = 0
    in_summary = False

    def resync(start: int) -> int | None:
        found = find_next_chunk(buf, start)
        if found is None:
            return None
        state.resyncs += 1
        return found[0]

    if pos == 0:
        nxt = resync(0)
        if nxt is None:
            return
        pos = nxt
    while pos < size:
        if size - pos < RECORD_PREFIX:
            state.damage.append(pos)
            return
        opcode, length = read_prefix(buf, pos)
        end = pos + RECORD_PREFIX + length
        rec: McapRecord | None = None
        if opcode in KNOWN_OPCODES and end <= size:
            try:
                rec = parse_body(opcode, memoryview(buf)[pos + RECORD_PREFIX : end])
            except RecordError:
                rec = None
        if rec is None:
            state.damage.append(pos)
            nxt = resync(pos + 1)
            if nxt is None:
                return
            pos = nxt
            continue
        if isinstance(rec, Chunk):
            try:
                inner = list(iter_chunk_records(chunk_data(rec)))
            except RecordError:
                state.damage.append(pos)
                state.chunks_bad += 1
            else:
                state.chunks_ok += 1
                for _, _, irec in inner:
                    if irec is not None:
                        yield in_summary, irec
        elif isinstance(rec, Header):
            state.header = state.header or rec
        elif isinstance(rec, DataEnd):
            in_summary = True
        elif isinstance(rec, Footer):
            if buf[end : end + len(MAGIC)] != MAGIC:
                state.damage.append(end)
            return
        elif isinstance(rec, Attachment):
            if attachment_crc_ok(memoryview(buf)[pos + RECORD_PREFIX : end]):
                yield in_summary, rec
            else:
                state.damage.append(pos)
        else:
            yield in_summary, rec
        pos = end
    state.damage.append(size)  # ended without a footer: truncated


def recover(in_path: str | Path, out_path: str | Path, *, overwrite: bool = False) -> RecoverResult:
    """Write every intact record of a (possibly damaged) MCAP file to a new, valid MCAP file.

    Schemas, channels (with their metadata), messages (log/publish time and sequence kept),
    metadata and attachments are copied in file order; the output gets a fresh summary and
    indexes, zstd chunks, and a ``vsplan.recovered`` metadata record. Channels or schemas whose
    records were lost are taken from the source's summary when it survived.

    Parameters
    ----------
    in_path : str or Path
        Damaged (or healthy) file, e.g. a ``.partial`` left by a killed process.
    out_path : str or Path
        Where to write; written as ``<out_path>.partial`` and renamed when complete.
    overwrite : bool, optional
        Replace an existing ``out_path``.

    Returns
    -------
    RecoverResult

    Raises
    ------
    LogError
        Missing input, or output equal to input.
    LogExistsError
        ``out_path`` exists and ``overwrite`` is False.
    """
    src, buf = _read(in_path)
    out = Path(out_path)
    if out.resolve() == src.resolve():
        raise LogError(out, "recover() cannot write over its input")
    if out.exists() and not overwrite:
        raise LogExistsError(out)
    state = _Salvage()
    schemas, channels = _definitions(buf, state)
    res = RecoverResult(source=src, output=out)
    res.chunks_recovered, res.chunks_dropped, res.resyncs = state.chunks_ok, state.chunks_bad, state.resyncs
    res.damage_offset = min(state.damage, default=None)
    tmp = partial_path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(tmp, "wb") as fh:
        _write_recovered(fh, buf, state.header, schemas, channels, res)
        fh.flush()
    publish(tmp, out, overwrite)
    return res


def _definitions(buf: bytes, state: _Salvage) -> tuple[dict[int, Schema], dict[int, Channel]]:
    """Recovery's first pass: every intact schema and channel, the data section's first, the summary's as a
    fallback for those whose data-section record was lost."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    s_schemas: dict[int, Schema] = {}
    s_channels: dict[int, Channel] = {}
    for in_summary, rec in _salvage(buf, state):
        if isinstance(rec, Schema):
            (s_schemas if in_summary else schemas).setdefault(rec.id, rec)
        elif isinstance(rec, Channel):
            (s_channels if in_summary else channels).setdefault(rec.id, rec)
    for sid, sc in s_schemas.items():
        schemas.setdefault(sid, sc)
    for cid, ch in s_channels.items():
        channels.setdefault(cid, ch)
    return schemas, channels


def _write_recovered(
    fh: BinaryIO,
    buf: bytes,
    header: Header | None,
    schemas: dict[int, Schema],
    channels: dict[int, Channel],
    res: RecoverResult,
) -> None:
    """Recovery's second pass: copy the data section's intact messages, metadata and attachments to ``fh``
    (a new MCAP, zstd chunks, every index), registering each channel and its schema on first use."""
    w = Writer(fh, compression=CompressionType.ZSTD, index_types=IndexType.ALL, enable_data_crcs=True)
    library = f"vsplan/{vsplan_version()} recover" + (f" of {header.library}" if header else "")
    w.start(profile=header.profile if header else "", library=library)
    schema_map: dict[int, int] = {0: 0}
    channel_map: dict[int, int] = {}
    per_topic: Counter[str] = Counter()

    def ensure_channel(cid: int) -> int | None:
        if cid in channel_map:
            return channel_map[cid]
        ch = channels.get(cid)
        if ch is None:
            return None
        if ch.schema_id not in schema_map:
            sc = schemas.get(ch.schema_id)
            if sc is None:
                return None
            schema_map[ch.schema_id] = w.register_schema(sc.name, sc.encoding, sc.data)
            res.schemas += 1
        channel_map[cid] = w.register_channel(
            ch.topic, ch.message_encoding, schema_map[ch.schema_id], dict(ch.metadata)
        )
        res.channels += 1
        return channel_map[cid]

    for in_summary, rec in _salvage(buf, _Salvage()):
        if in_summary:
            continue
        if isinstance(rec, Message):
            new_id = ensure_channel(rec.channel_id)
            if new_id is None:
                res.orphaned_messages += 1
                continue
            w.add_message(new_id, rec.log_time, rec.data, rec.publish_time, rec.sequence)
            res.messages += 1
            per_topic[channels[rec.channel_id].topic] += 1
        elif isinstance(rec, Metadata):
            w.add_metadata(rec.name, dict(rec.metadata))
            res.metadata += 1
        elif isinstance(rec, Attachment):
            w.add_attachment(rec.create_time, rec.log_time, rec.name, rec.media_type, rec.data)
            res.attachments += 1
    w.add_metadata(RECOVER_METADATA, {
        "source": str(res.source), "messages": str(res.messages), "chunks_recovered": str(res.chunks_recovered),
        "chunks_dropped": str(res.chunks_dropped), "orphaned_messages": str(res.orphaned_messages),
        "damage_offset": "" if res.damage_offset is None else str(res.damage_offset),
    })  # fmt: skip
    w.finish()
    res.messages_per_topic = dict(per_topic)


def main(argv: list[str] | None = None) -> int:
    """``python -m vsplan.logging.doctor LOG [--recover OUT]``: exit 0 if healthy, 1 if damaged."""
    ap = argparse.ArgumentParser(prog="python -m vsplan.logging.doctor", description=__doc__.splitlines()[0])
    ap.add_argument("log", type=Path)
    ap.add_argument("--recover", type=Path, metavar="OUT", help="write the intact content to OUT")
    ap.add_argument("--overwrite", action="store_true", help="allow replacing OUT")
    args = ap.parse_args(argv)
    try:
        rep = doctor(args.log)
    except LogError as exc:
        print(exc, file=sys.stderr)
        return 2
    print(rep.format())
    if args.recover is not None:
        res = recover(args.log, args.recover, overwrite=args.overwrite)
        print(
            f"recovered {res.messages} messages ({res.chunks_recovered} chunks, {res.chunks_dropped} dropped, "
            f"{res.orphaned_messages} orphaned) to {res.output}"
        )
    return 0 if rep.healthy else 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())


__all__ = ["DoctorReport", "Issue", "RecoverResult", "doctor", "main", "recover", "RECOVER_METADATA"]
