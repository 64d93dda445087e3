"""The MCAP layer of the bag readers: the ``mcap`` package's record parsers and CRC checks,
and the checks mcap does not make.

mcap parses every record here (its record classes, ``StreamReader``, ``breakup_chunk``) and
checks each chunk's CRC (``breakup_chunk(validate_crc=True)``). Ours, because mcap does not
do them: the summary's CRC (``SeekingReader`` does not check it) and consistency; each
chunk's header against the summary's chunk index and its messages' times within the
chunk's; decompression bounded by the size the chunk states (mcap's zstd and lz4 calls are
unbounded, so that a corrupt size could exhaust memory); reads bounded by the record they
are in (mcap reads short without noticing, and allocates first what a corrupt length
claims). The data section's CRC is ours too, one pass over its bytes: mcap's
``StreamReader`` checks it, but parses every record on the way (2.6 s against 0.02 s for a
bag of a million messages). ``reason`` says in a few words what an exception of mcap's, or
``Corrupt`` of ours, found; the readers turn it into a ``BagError`` naming the file and
the place.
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
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    McapRecord,
    Message,
    MetadataIndex,
    Schema,
    Statistics,
)
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk
from mcap.summary import Summary
from mcap.writer import MCAP0_MAGIC as MAGIC


def record_bytes(rec: McapRecord) -> bytes:
    """``rec`` as mcap writes it: opcode, length, fields."""
    b = RecordBuilder()
    rec.write(b)
    return b.end()


FOOTER = len(record_bytes(Footer(0, 0, 0)))  # opcode, length, two offsets, the summary CRC
TAIL = FOOTER + len(MAGIC)
DATA_END = len(record_bytes(DataEnd(0)))
MAX_CHUNK = 1 << 31  # no chunk of ours comes near; a bigger claim is a corrupt field
COMPRESSIONS = ('', 'zstd', 'lz4')


class Corrupt(Exception):
    """Bytes that are not the record they should be, found by a check of ours; the reader
    turns it into a BagError that names the file and the place."""


# What reading damaged bytes raises: ours, mcap's (EndOfFile, CRCValidationError, ...), and
# what its parsers let through (struct, UTF-8, a length no read can take).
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
    """``src`` (a file or an mmap) from ``start`` to ``end``, as the stream mcap's record
    parsers read from: a field that would run past ``end`` is Corrupt before it is read."""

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
    """(opcode, length, a stream at its fields) of the record at ``at``, which the caller
    reads with mcap's record class."""
    s = stream(src, at, end)
    return s.read1(), s.read8(), s


def written_again(records: list[McapRecord], raw: bytes):
    """Bytes that no CRC vouches for (a chunk's content or a summary written without one,
    records outside chunks read without the data section's CRC) must be their records as
    mcap writes them, byte for byte: mcap's parsers do not notice a record that ends before
    its fields do, or one they do not know."""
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
    """``data`` decompressed, ``size`` + 1 bytes at most: a corrupt frame cannot make it
    allocate more."""
    if comp == '':
        return bytes(data)
    try:
        if comp == 'zstd':
            import zstandard
            reader = zstandard.ZstdDecompressor().stream_reader(data)
            parts, got = [], 0
            while got <= size:
                b = reader.read(size + 1 - got)
                if not b:
                    break
                parts.append(b)
                got += len(b)
            return b''.join(parts)
        if comp == 'lz4':
            import lz4.frame
            return lz4.frame.LZ4FrameDecompressor().decompress(data, max_length=size + 1)
    except Exception as exc:  # noqa: BLE001  (zstd and lz4 raise their own types)
        raise Corrupt(f'{comp} data does not decompress ({type(exc).__name__}: {exc})') \
            from None
    raise Corrupt(f'unknown chunk compression {comp!r}')


def chunk_records(chunk: Chunk, expect: ChunkIndex | None = None) -> list[McapRecord]:
    """The Schema, Channel and Message records of ``chunk`` (file order) by mcap's
    ``breakup_chunk``, which checks the chunk's CRC, after our checks: its fields against
    the summary's chunk index (``expect``), its stated sizes, decompression bounded by them;
    then its messages' log times within the chunk's."""
    start, end = chunk.message_start_time, chunk.message_end_time
    comp, size = chunk.compression, chunk.uncompressed_size
    if expect is not None:
        mine = (start, end, comp, len(chunk.data), size)
        theirs = (expect.message_start_time, expect.message_end_time, expect.compression,
                  expect.compressed_size, expect.uncompressed_size)
        if mine != theirs:
            names = ('start time', 'end time', 'compression', 'compressed size',
                     'uncompressed size')
            bad = [f'{k} {a!r} != {b!r}' for k, a, b in zip(names, mine, theirs, strict=True)
                   if a != b]
            raise Corrupt(f'its header disagrees with the chunk index ({", ".join(bad)})')
    if comp not in COMPRESSIONS:
        raise Corrupt(f'unknown compression {comp!r}')
    if size > MAX_CHUNK:
        raise Corrupt(f'it claims {size} uncompressed bytes')
    raw = _decompress(comp, chunk.data, size)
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
    """The footer at the end of the file and the summary section it points to (which starts
    at ``lo`` or later), the summary's CRC checked (mcap does not check it): (footer, the
    summary's bytes up to the end of the file)."""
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
    ``crc``: whether its CRC was checked (else its bytes are checked record by record)."""
    s = Summary()
    reader = StreamReader(Window(io.BytesIO(data), 0, len(data)), skip_magic=True,
                          emit_chunks=True)
    records = list(reader.records)
    if not crc:
        written_again(records, data[:-len(MAGIC)])
    for r in records:
        if isinstance(r, Schema):
            s.schemas[r.id] = r
        elif isinstance(r, Channel):
            s.channels[r.id] = r
        elif isinstance(r, ChunkIndex):
            s.chunk_indexes.append(r)
        elif isinstance(r, Statistics):
            s.statistics = r
        elif isinstance(r, MetadataIndex):
            s.metadata_indexes.append(r)
    return s


def check_summary(s: Summary, data_start: int, data_end: int):
    """What a summary must be for the reader to trust it: statistics that agree with the
    chunk indexes and the channels, channels whose schemas it holds, chunk indexes inside
    the data section that do not overlap."""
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
    unknown = set(st.channel_message_counts) - set(s.channels)
    if unknown:
        raise Corrupt(f'statistics count messages of unknown channels {sorted(unknown)}')
    pos = data_start
    for i, ci in enumerate(sorted(s.chunk_indexes, key=lambda c: c.chunk_start_offset)):
        if ci.chunk_start_offset < pos or ci.chunk_length < 9 or \
                ci.chunk_start_offset + ci.chunk_length > data_end:
            raise Corrupt(f'chunk index {i} points outside the data section or overlaps '
                          f'another chunk (offset {ci.chunk_start_offset}, length '
                          f'{ci.chunk_length})')
        pos = ci.chunk_start_offset + ci.chunk_length
        unknown = set(ci.message_index_offsets) - set(s.channels)
        if unknown:
            raise Corrupt(f'chunk index {i} names unknown channels {sorted(unknown)}')
    if s.chunk_indexes and st.message_count and (
            st.message_start_time > min(c.message_start_time for c in s.chunk_indexes)
            or st.message_end_time < max(c.message_end_time for c in s.chunk_indexes)):
        raise Corrupt('the chunks\' time range lies outside the statistics\'')
