"""The MCAP layer under the bag readers: mcap parses every record (its record classes,
``StreamReader``, ``breakup_chunk``, which checks each chunk's CRC); here are only the checks
mcap does not make. The summary's CRC and consistency; each chunk's header against the
chunk index and its messages' times against its own; decompression bounded by the stated
size (mcap's is not); reads bounded by the record they are in; bytes that no CRC vouches for
written again byte for byte. The data section's CRC is one pass over its bytes
(``crc_up_to``): mcap's ``StreamReader`` parses every record on the way (2.6 s against
0.02 s for a million messages). ``reason`` words what an exception of mcap's, or
``Corrupt`` of ours, found.
"""

from __future__ import annotations

import dataclasses
import io
import struct
import zlib

from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.exceptions import EndOfFile, McapError
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    Channel,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Message,
    MessageIndex,
    Metadata,
    Schema,
    Statistics,
)
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk
from mcap.summary import Summary
from mcap.writer import MCAP0_MAGIC as MAGIC


def record_bytes(rec) -> bytes:
    """``rec`` as mcap writes it: opcode, length, fields."""
    b = RecordBuilder()
    rec.write(b)
    return b.end()


FOOTER = len(record_bytes(Footer(0, 0, 0)))
TAIL = FOOTER + len(MAGIC)
DATA_END = len(record_bytes(DataEnd(0)))
MAX_CHUNK = 1 << 31  # no chunk of ours comes near; a bigger claim is a corrupt field
COMPRESSIONS = ('', 'zstd', 'lz4')


class Corrupt(Exception):
    """Bytes that are not the record they should be, found by a check of ours."""


# What reading damaged bytes raises: ours, mcap's, and what its parsers let through.
PARSE_ERRORS = (Corrupt, McapError, struct.error, ValueError, OverflowError)


def reason(exc: BaseException) -> str:
    """What ``exc`` (one of PARSE_ERRORS) found, in a few words."""
    if isinstance(exc, CRCValidationError):
        return f'CRC mismatch (stored {exc.expected:#010x}, computed {exc.actual:#010x})'
    if isinstance(exc, UnicodeDecodeError):
        return 'a string field is not UTF-8'
    if isinstance(exc, struct.error | EndOfFile):
        return 'a field runs past the end of its record'
    return str(exc) or type(exc).__name__


class Window:
    """``src`` (a file or an mmap) from ``start`` to ``end`` as the stream mcap's parsers
    read: a field that would run past ``end`` is Corrupt before it is read."""

    __slots__ = ('src', 'pos', 'end')

    def __init__(self, src, start: int, end: int):
        self.src, self.pos, self.end = src, start, end

    def read(self, n: int) -> bytes:
        if not 0 <= n <= self.end - self.pos:
            raise Corrupt(f'a field of {n} bytes runs past the end of its record '
                          f'({self.end - self.pos} left)')
        self.src.seek(self.pos)
        b = self.src.read(n)
        if len(b) != n:
            raise Corrupt('the file ends inside it')
        self.pos += n
        return b


def stream(src, start: int, end: int) -> ReadDataStream:
    return ReadDataStream(Window(src, start, end))


def record_at(src, at: int, end: int) -> tuple[int, int, ReadDataStream]:
    """(opcode, length, a stream at its fields) of the record at ``at``."""
    s = stream(src, at, end)
    return s.read1(), s.read8(), s


def written_again(records: list, raw: bytes):
    """Bytes that no CRC vouches for must be their records as mcap writes them: its parsers
    do not notice a record that ends before its fields do, or one they do not know."""
    pos = 0
    for r in records:
        b = record_bytes(r)
        if isinstance(r, Attachment):  # mcap writes the CRC it computes, not the one it read
            b = b[:-4] + raw[pos + len(b) - 4:pos + len(b)]
        if raw[pos:pos + len(b)] != b:
            raise Corrupt(f'the record at offset {pos} is not the {type(r).__name__} its '
                          f'fields make')
        pos += len(b)
    if pos != len(raw):
        raise Corrupt(f'{len(raw) - pos} bytes after its last record')


# The records a data section may hold outside chunks.
DATA_RECORDS = {Opcode.HEADER: Header, Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel,
                 Opcode.MESSAGE: Message, Opcode.MESSAGE_INDEX: MessageIndex,
                 Opcode.METADATA: Metadata, Opcode.ATTACHMENT: Attachment,
                 Opcode.DATA_END: DataEnd, Opcode.FOOTER: Footer}


def data_record(op: int, buf, pos: int, end: int, size: int):
    """The record at ``pos`` outside chunks, parsed by mcap; written again, it must be its
    bytes exactly (a damaged length or opcode is found here, and the scan resyncs)."""
    cls = DATA_RECORDS.get(op)
    if cls is None:
        raise Corrupt(f'a record of opcode {op:#04x}, which has no place in a data section')
    if cls is Footer and end != size - len(MAGIC):
        raise Corrupt('a footer before the end of the file')
    s = stream(buf, pos + 9, end)
    rec = cls.read(s, end - pos - 9) if cls is Message else cls.read(s)
    written_again([rec], buf[pos:end])
    return rec


def crc_up_to(fh, end: int) -> int:
    """The CRC of the file's bytes up to ``end``: the data section's, as DataEnd holds it."""
    crc, pos = 0, 0
    fh.seek(0)
    while pos < end:
        b = fh.read(min(1 << 20, end - pos))
        if not b:
            break
        crc = zlib.crc32(b, crc)
        pos += len(b)
    return crc if pos == end else -1


# -- chunks -------------------------------------------------------------------------------
def _decompress(comp: str, data: bytes, size: int) -> bytes:
    """``data`` decompressed, ``size`` + 1 bytes at most (a corrupt frame cannot make it
    allocate more)."""
    try:
        if comp == 'zstd':
            import zstandard
            reader = zstandard.ZstdDecompressor().stream_reader(data)
            parts, got = [], 0
            while got <= size and (b := reader.read(size + 1 - got)):
                parts.append(b)
                got += len(b)
            return b''.join(parts)
        import lz4.frame
        return lz4.frame.LZ4FrameDecompressor().decompress(data, max_length=size + 1)
    except Exception as exc:  # noqa: BLE001  (zstd and lz4 raise their own types)
        raise Corrupt(f'{comp} data does not decompress ({type(exc).__name__}: {exc})') \
            from None


def chunk_records(chunk, expect: ChunkIndex | None = None) -> list:
    """The Schema, Channel and Message records of ``chunk`` by mcap's ``breakup_chunk``
    (which checks its CRC), after ours: its fields against the chunk index ``expect``, its
    sizes, bounded decompression; then its messages' log times within its own."""
    start, end = chunk.message_start_time, chunk.message_end_time
    comp, size = chunk.compression, chunk.uncompressed_size
    if expect is not None:
        names = ('start time', 'end time', 'compression', 'compressed size',
                 'uncompressed size')
        bad = [f'{k} {a!r} != {b!r}' for k, a, b in zip(
            names, (start, end, comp, len(chunk.data), size),
            (expect.message_start_time, expect.message_end_time, expect.compression,
             expect.compressed_size, expect.uncompressed_size), strict=True) if a != b]
        if bad:
            raise Corrupt(f'its header disagrees with the chunk index ({", ".join(bad)})')
    if comp not in COMPRESSIONS:
        raise Corrupt(f'unknown compression {comp!r}')
    if size > MAX_CHUNK:
        raise Corrupt(f'it claims {size} uncompressed bytes')
    raw = _decompress(comp, chunk.data, size) if comp else bytes(chunk.data)
    if len(raw) != size:
        raise Corrupt(f'it decompresses to {len(raw)} bytes, its header says {size}')
    plain = dataclasses.replace(chunk, compression='', data=raw)
    records = breakup_chunk(plain, validate_crc=True)
    if not chunk.uncompressed_crc:
        written_again(records, raw)
    times = [m.log_time for m in records if isinstance(m, Message)]
    if times and not start <= min(times) <= max(times) <= end:
        t = next(t for t in times if not start <= t <= end)
        raise Corrupt(f'a message logged at {t} lies outside the chunk\'s time range '
                      f'{start}..{end}')
    return records


# -- footer and summary -------------------------------------------------------------------
def read_footer(fh, size: int, lo: int) -> tuple[Footer, bytes]:
    """The footer and the summary section it points to (at ``lo`` or later), the summary's
    CRC checked (mcap does not): (footer, the summary's bytes up to the end of the file)."""
    fh.seek(size - TAIL)
    tail = fh.read(TAIL)
    op, n, s = record_at(io.BytesIO(tail), 0, TAIL)
    if tail[-len(MAGIC):] != MAGIC or op != Opcode.FOOTER or n != FOOTER - 9:
        raise Corrupt('no MCAP footer at its end: the file is truncated, or the recording '
                      'was interrupted (recorder killed)')
    footer = Footer.read(s)
    start = footer.summary_start
    if start == 0:
        raise Corrupt('no summary section (recording was interrupted)')
    if not lo <= start <= size - TAIL:
        raise Corrupt(f'the footer puts the summary at offset {start}, outside the file\'s '
                      f'{lo}..{size - TAIL}')
    fh.seek(start)
    summary = fh.read(size - TAIL - start) + tail
    if footer.summary_crc:
        got = zlib.crc32(summary[:-len(MAGIC) - 4])
        if got != footer.summary_crc:
            raise Corrupt(f'summary section (offset {start}..{size - TAIL}) CRC mismatch '
                          f'(stored {footer.summary_crc:#010x}, computed {got:#010x})')
    return footer, summary


def parse_summary(data: bytes, crc: bool = True) -> Summary:
    """The summary section ``data`` (up to the end of the file) by mcap's stream reader;
    ``crc``: whether its CRC was checked (else it is written again record by record)."""
    records = list(StreamReader(Window(io.BytesIO(data), 0, len(data)), skip_magic=True,
                                emit_chunks=True).records)
    if not crc:
        written_again(records, data[:-len(MAGIC)])
    s = Summary()
    for r in records:
        if isinstance(r, Schema | Channel):
            (s.schemas if isinstance(r, Schema) else s.channels)[r.id] = r
        elif isinstance(r, ChunkIndex):
            s.chunk_indexes.append(r)
        elif isinstance(r, Statistics):
            s.statistics = r
    return s


def check_summary(s: Summary, data_start: int, data_end: int):
    """Statistics that agree with the chunk indexes and the channels, channels whose schemas
    the summary holds, chunk indexes inside the data section that do not overlap."""
    st = s.statistics
    if st is None:
        raise Corrupt('no statistics record')
    if st.chunk_count != len(s.chunk_indexes):
        raise Corrupt(f'statistics count {st.chunk_count} chunks, the summary indexes '
                      f'{len(s.chunk_indexes)}')
    if sum(st.channel_message_counts.values()) != st.message_count:
        raise Corrupt(f'statistics count {st.message_count} messages, their channels '
                      f'{sum(st.channel_message_counts.values())}')
    for ch in s.channels.values():
        if ch.schema_id and ch.schema_id not in s.schemas:
            raise Corrupt(f'channel {ch.topic!r} names schema {ch.schema_id}, which is '
                          f'not in the summary')
    if unknown := set(st.channel_message_counts) - set(s.channels):
        raise Corrupt(f'statistics count messages of unknown channels {sorted(unknown)}')
    pos = data_start
    for i, ci in enumerate(sorted(s.chunk_indexes, key=lambda c: c.chunk_start_offset)):
        if ci.chunk_start_offset < pos or ci.chunk_length < 9 or \
                ci.chunk_start_offset + ci.chunk_length > data_end:
            raise Corrupt(f'chunk index {i} points outside the data section or overlaps '
                          f'another chunk (offset {ci.chunk_start_offset}, length '
                          f'{ci.chunk_length})')
        pos = ci.chunk_start_offset + ci.chunk_length
        if unknown := set(ci.message_index_offsets) - set(s.channels):
            raise Corrupt(f'chunk index {i} names unknown channels {sorted(unknown)}')
    if s.chunk_indexes and st.message_count and (
            st.message_start_time > min(c.message_start_time for c in s.chunk_indexes)
            or st.message_end_time < max(c.message_end_time for c in s.chunk_indexes)):
        raise Corrupt('the chunks\' time range lies outside the statistics\'')
