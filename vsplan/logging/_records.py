"""Low-level, bounds-checked MCAP record parsing shared by the doctor and the recovery.

mcap's own readers stop at the first problem and do not say where it is; these helpers parse one
record at a time from a byte buffer, so the callers know every record's offset and can go on after
a damaged chunk.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Callable, Iterator
from io import BytesIO

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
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

from vsplan.errors import RecordError

try:  # lz4 is optional in mcap
    import lz4.frame as _lz4
except ImportError:  # pragma: no cover
    _lz4 = None

MAGIC = b"\x89MCAP0\r\n"
RECORD_PREFIX = 9  # opcode (1) + length (8)
FOOTER_BODY = 8 + 8 + 4

KNOWN_OPCODES = frozenset(int(o) for o in Opcode)

_READERS: dict[int, Callable[[ReadDataStream], McapRecord]] = {
    Opcode.HEADER: Header.read,
    Opcode.FOOTER: Footer.read,
    Opcode.SCHEMA: Schema.read,
    Opcode.CHANNEL: Channel.read,
    Opcode.CHUNK: Chunk.read,
    Opcode.MESSAGE_INDEX: MessageIndex.read,
    Opcode.CHUNK_INDEX: ChunkIndex.read,
    Opcode.ATTACHMENT: Attachment.read,
    Opcode.ATTACHMENT_INDEX: AttachmentIndex.read,
    Opcode.STATISTICS: Statistics.read,
    Opcode.METADATA: Metadata.read,
    Opcode.METADATA_INDEX: MetadataIndex.read,
    Opcode.SUMMARY_OFFSET: SummaryOffset.read,
    Opcode.DATA_END: DataEnd.read,
}

MAX_CHUNK_UNCOMPRESSED = 4 * 2**30


def opcode_name(opcode: int) -> str:
    """Readable name of an opcode (``"CHUNK"``, or ``"0x2a"`` if unknown)."""
    try:
        return Opcode(opcode).name
    except ValueError:
        return f"0x{opcode:02x}"


def read_prefix(buf: bytes | memoryview, pos: int) -> tuple[int, int]:
    """Opcode and body length of the record at ``pos`` (caller checks ``pos + 9 <= len(buf)``)."""
    opcode = buf[pos]
    (length,) = struct.unpack_from("<Q", buf, pos + 1)
    return opcode, length


class _Stream(ReadDataStream):
    """A ReadDataStream that raises on a short read instead of returning fewer bytes."""

    def read(self, length: int) -> bytes:
        data = super().read(length)
        if len(data) != length:
            raise RecordError("record", f"record body too short: wanted {length} bytes, got {len(data)}")
        return data


def parse_body(opcode: int, body: bytes | memoryview) -> McapRecord | None:
    """Parse a record body; ``None`` for an opcode mcap does not know.

    Raises
    ------
    RecordError
        The body is shorter than its fields or holds invalid strings.
    """
    reader = _READERS.get(opcode)
    if reader is None and opcode != Opcode.MESSAGE:
        return None
    stream = _Stream(BytesIO(bytes(body)))
    try:
        if opcode == Opcode.MESSAGE:
            if len(body) < 2 + 4 + 8 + 8:
                raise RecordError("record", f"MESSAGE record body too short ({len(body)} bytes)")
            return Message.read(stream, len(body))
        assert reader is not None
        return reader(stream)
    except RecordError:
        raise
    except Exception as exc:  # struct.error, UnicodeDecodeError, mcap's EndOfFile, ...
        raise RecordError("record", f"malformed {opcode_name(opcode)} record: {exc}") from exc


def attachment_crc_ok(body: bytes | memoryview) -> bool:
    """Check the CRC at the end of an Attachment record body (0 means "not computed")."""
    if len(body) < 4:
        return False
    (crc,) = struct.unpack_from("<I", body, len(body) - 4)
    return crc == 0 or crc == zlib.crc32(bytes(body[:-4]))


def chunk_data(chunk: Chunk) -> bytes:
    """Decompressed records of a chunk, checked against its size and CRC.

    Raises
    ------
    RecordError
        ``kind`` is ``"chunk_decompress"`` (unknown compression, bad stream, wrong size) or
        ``"chunk_crc"`` (uncompressed CRC mismatch).
    """
    if chunk.uncompressed_size > MAX_CHUNK_UNCOMPRESSED:
        raise RecordError("chunk_decompress", f"implausible uncompressed size {chunk.uncompressed_size}")
    try:
        if chunk.compression == "zstd":
            data = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
        elif chunk.compression == "lz4":
            if _lz4 is None:  # pragma: no cover
                raise RecordError("chunk_decompress", "lz4 chunk but the lz4 package is not installed")
            data = _lz4.decompress(chunk.data)
        elif chunk.compression == "":
            data = bytes(chunk.data)
        else:
            raise RecordError("chunk_decompress", f"unknown chunk compression {chunk.compression!r}")
    except RecordError:
        raise
    except Exception as exc:  # zstandard.ZstdError, lz4 errors, MemoryError from bad sizes
        raise RecordError("chunk_decompress", f"cannot decompress {chunk.compression} chunk: {exc}") from exc
    if len(data) != chunk.uncompressed_size:
        raise RecordError(
            "chunk_decompress",
            f"chunk decompresses to {len(data)} bytes, header says {chunk.uncompressed_size}",
        )
    if chunk.uncompressed_crc != 0:
        crc = zlib.crc32(data)
        if crc != chunk.uncompressed_crc:
            raise RecordError(
                "chunk_crc", f"chunk CRC mismatch: stored 0x{chunk.uncompressed_crc:08x}, computed 0x{crc:08x}"
            )
    return data


def iter_chunk_records(data: bytes) -> Iterator[tuple[int, int, McapRecord | None]]:
    """Records inside decompressed chunk data: ``(offset in chunk, opcode, record or None)``.

    Raises
    ------
    RecordError
        ``kind == "chunk_records"``: a record runs past the end of the chunk or is malformed.
    """
    pos = 0
    n = len(data)
    while pos < n:
        if n - pos < RECORD_PREFIX:
            raise RecordError("chunk_records", f"{n - pos} stray bytes at chunk offset {pos}")
        opcode, length = read_prefix(data, pos)
        end = pos + RECORD_PREFIX + length
        if end > n:
            raise RecordError("chunk_records", f"{opcode_name(opcode)} at chunk offset {pos} runs past the chunk end")
        try:
            rec = parse_body(opcode, memoryview(data)[pos + RECORD_PREFIX : end])
        except RecordError as exc:
            raise RecordError("chunk_records", f"at chunk offset {pos}: {exc.detail}") from exc
        yield pos, opcode, rec
        pos = end


def plausible_chunk_at(buf: bytes | memoryview, pos: int) -> Chunk | None:
    """A chunk whose record starts at ``pos``, parses, has a nonzero CRC and decodes; else None.

    Used to re-synchronize after damaged framing: the checks make a false positive in random
    bytes practically impossible (exact length arithmetic plus a CRC32 of the payload).
    """
    size = len(buf)
    if pos + RECORD_PREFIX > size or buf[pos] != Opcode.CHUNK:
        return None
    _, length = read_prefix(buf, pos)
    end = pos + RECORD_PREFIX + length
    if end > size or length < 8 + 8 + 8 + 4 + 4 + 8:
        return None
    p = pos + RECORD_PREFIX
    (clen,) = struct.unpack_from("<I", buf, p + 28)
    if clen > 8 or p + 32 + clen + 8 > end:
        return None
    (dlen,) = struct.unpack_from("<Q", buf, p + 32 + clen)
    if 32 + clen + 8 + dlen > length:
        return None
    try:
        chunk = parse_body(Opcode.CHUNK, memoryview(buf)[p:end])
        assert isinstance(chunk, Chunk)
        if chunk.uncompressed_crc == 0 or chunk.compression not in ("", "zstd", "lz4"):
            return None
        chunk_data(chunk)
    except RecordError:
        return None
    return chunk


def find_next_chunk(buf: bytes | memoryview, start: int) -> tuple[int, Chunk] | None:
    """First offset ``>= start`` where :func:`plausible_chunk_at` finds a chunk."""
    data = buf if isinstance(buf, bytes) else bytes(buf)
    pos = start
    while True:
        pos = data.find(bytes([Opcode.CHUNK]), pos)
        if pos < 0:
            return None
        chunk = plausible_chunk_at(data, pos)
        if chunk is not None:
            return pos, chunk
        pos += 1
