"""Reading rosbag2 bags (MCAP storage) with the ``mcap`` package, verifying what is read.

``BagReader`` refuses a damaged bag with one ``BagError`` naming the file, the place (chunk
and byte offset) and ``anc bag repair``: the MCAP structure, the summary's CRC, the data
section's CRC (or every chunk), each chunk as it is read (``bagmcap``), the counts against
the statistics, and ``metadata.yaml`` against the MCAP. What rosbag2 itself tolerates (no
``metadata.yaml``, start and duration off) is a ``BagWarning`` naming the field.
"""

from __future__ import annotations

import contextlib
import dataclasses
import heapq
import os
import pathlib
import warnings
from collections import Counter
from collections.abc import Iterable, Iterator

import yaml
from mcap.opcode import Opcode
from mcap.records import Chunk, DataEnd, Header, Message
from mcap.stream_reader import StreamReader

from . import checks as mc
from .checks import crc_up_to

VERSION = 9  # of rosbag2's metadata: the version written, and the newest read


class BagError(ValueError):
    """A missing, malformed, truncated, corrupt or unfinalized bag: which file, where, and
    what to do."""


class BagWarning(UserWarning):
    """Something rosbag2 itself tolerates (e.g. no metadata.yaml)."""


@dataclasses.dataclass
class Topic:
    name: str
    type: str
    qos: list[dict]
    type_hash: str = ''
    count: int = 0
    channel_id: int = -1


@dataclasses.dataclass
class BagMessage:
    topic: str
    type: str
    log_time: int
    publish_time: int
    data: bytes


def channel_qos(ch) -> list:
    """The offered QoS profiles in a channel's metadata; [] if none or they do not parse."""
    try:
        qos = yaml.safe_load(ch.metadata.get('offered_qos_profiles', '') or '[]')
    except (yaml.YAMLError, RecursionError):
        return []
    return qos if isinstance(qos, list) else []


def read_metadata(meta: pathlib.Path) -> tuple[dict, pathlib.Path]:
    """(rosbag2_bagfile_information, the storage file it names) of a metadata.yaml."""
    try:
        doc = yaml.safe_load(meta.read_text())
        info = doc['rosbag2_bagfile_information']
        files = info['relative_file_paths']
    except (yaml.YAMLError, ValueError, KeyError, TypeError, IndexError,
            RecursionError) as exc:
        raise BagError(f'{meta}: not a rosbag2 metadata file ({exc!r})') from None
    if not isinstance(info, dict):
        raise BagError(f'{meta}: not a rosbag2 metadata file (no mapping)')
    if info.get('storage_identifier') != 'mcap':
        raise BagError(f'{meta}: storage_identifier {info.get("storage_identifier")!r} is not '
                       f'mcap')
    if not isinstance(files, list) or len(files) != 1 or not isinstance(files[0], str):
        raise BagError(f'{meta}: relative_file_paths {files!r}: only single-file bags are '
                       f'supported')
    f = meta.parent / files[0]
    if not f.is_file():
        raise BagError(f'{meta}: relative_file_paths names {files[0]}, which is missing')
    return info, f


def _locate(path):
    """(mcap file, bag directory, metadata.yaml, its information, warnings) of ``path``."""
    p = pathlib.Path(path)
    if p.is_file():
        return p, None, None, None, []
    if not p.is_dir():
        raise BagError(f'{p}: no such bag (directory or .mcap file)')
    meta = p / 'metadata.yaml'
    if meta.is_file():
        info, f = read_metadata(meta)
        return f, p, meta, info, []
    mcaps = sorted(p.glob('*.mcap'))
    if len(mcaps) == 1:
        return mcaps[0], p, None, None, [
            f'{p}: no metadata.yaml; reading {mcaps[0].name} alone, as rosbag2 reads a bare '
            f'.mcap (`anc bag repair {p}` writes the metadata)']
    if mcaps:
        raise BagError(f'{p}: no metadata.yaml and {len(mcaps)} .mcap files; only '
                       f'single-file bags are supported')
    raise BagError(f'{p}: not a bag (no metadata.yaml, no .mcap)')


def _as_int(v):
    return v if isinstance(v, int) and not isinstance(v, bool) else None


def _get(d, *keys):
    for k in keys:
        if not isinstance(d, dict):
            return None
        d = d.get(k)
    return d


class BagReader:
    """A finalized bag (directory or bare .mcap), verified as it is read. ``verify``:
    ``'file'`` checks at open the data section's CRC (or, without one, every chunk);
    ``'deep'`` both, and the counts against the statistics; ``'read'`` each chunk as it is
    read, which every mode does, as it checks the summary and ``metadata.yaml`` at open."""

    def __init__(self, path, verify: str = 'file'):
        if verify not in ('read', 'file', 'deep'):
            raise ValueError(f'verify must be read, file or deep, got {verify!r}')
        self.warnings: list[str] = []
        self.file, self.dir, self.meta_path, self.metadata, pending = _locate(path)
        self.target = self.dir or self.file
        self.integrity = 'not verified'
        self._fh = open(self.file, 'rb')  # noqa: SIM115
        try:
            self._open()
            if self.metadata is not None:
                pending += self._check_metadata()
            if verify != 'read':
                self.verify(deep=verify == 'deep')
        except BaseException:
            self._fh.close()
            raise
        if not self.summary_crc:
            pending.append(f'{self.file}: written without a summary CRC: its index cannot '
                           f'be verified')
        for w in pending:
            self._warn(w)

    def _bad(self, what: str) -> BagError:
        return BagError(f'{self.file}: {what}; `anc bag repair {self.target}` recovers the '
                        f'intact chunks')

    def _warn(self, msg: str):
        self.warnings.append(msg)
        warnings.warn(msg, BagWarning, stacklevel=3)

    def _open(self):
        fh = self._fh
        self.size = size = os.fstat(fh.fileno()).st_size
        m = len(mc.MAGIC)
        if fh.read(m) != mc.MAGIC:
            raise self._bad('not an MCAP file (no MCAP magic at its start)')
        op, n, _ = mc.record_at(fh, m, size) if size >= m + 9 else (None, 0, 0)
        if op != Opcode.HEADER:
            raise self._bad('no MCAP header record after the magic')
        self.data_start = m + 9 + n
        if self.data_start > size:
            raise self._bad('the file ends inside its header record (truncated at start)')
        with self._reading('header record'):
            header = Header.read(mc.stream(fh, m + 9, self.data_start))
        if header.profile != 'ros2':
            raise BagError(f'{self.file}: MCAP profile {header.profile!r}, expected ros2')
        self.library = header.library
        if size < self.data_start + mc.DATA_END + mc.TAIL:
            raise self._bad(f'{size} bytes: the file ends before any summary (the recording '
                            f'was interrupted, or the file is truncated)')
        with self._reading():
            footer, summary = mc.read_footer(fh, size, self.data_start + mc.DATA_END)
        start = footer.summary_start
        self.data_end = start - mc.DATA_END
        op, n, de = mc.record_at(fh, self.data_end, start)
        if op != Opcode.DATA_END or n != mc.DATA_END - 9:
            raise self._bad(f'no data-end record before the summary (offset {self.data_end})')
        self.data_crc = DataEnd.read(de).data_section_crc
        with self._reading(f'summary section (offset {start})'):
            s = mc.parse_summary(summary, crc=bool(footer.summary_crc))
            mc.check_summary(s, self.data_start, self.data_end)
        self.summary_crc = self.crcs = bool(footer.summary_crc)  # crcs: False once one lacks
        self.summary = s
        self.chunk_indexes = sorted(s.chunk_indexes, key=lambda c: c.chunk_start_offset)
        self.topics: dict[str, Topic] = {}
        self.encodings: dict[str, str] = {}
        stats = s.statistics.channel_message_counts
        for cid, ch in sorted(s.channels.items()):
            sc = s.schemas.get(ch.schema_id)
            t = self.topics.get(ch.topic)
            if t is None:
                self.topics[ch.topic] = Topic(
                    ch.topic, sc.name if sc else '', channel_qos(ch),
                    ch.metadata.get('topic_type_hash', ''), int(stats.get(cid, 0)), cid)
                self.encodings[ch.topic] = ch.message_encoding
            else:  # a second channel of the topic (rosbag2 writes one): counts add up
                t.count += int(stats.get(cid, 0))
        st = s.statistics
        self.start, self.end, self.message_count = \
            st.message_start_time, st.message_end_time, st.message_count

    @contextlib.contextmanager
    def _reading(self, where: str = ''):
        """What mcap (or Corrupt) raises, as a BagError naming the file and ``where``."""
        try:
            yield
        except BagError:
            raise
        except mc.PARSE_ERRORS as exc:
            raise self._bad(f'{where}: {mc.reason(exc)}' if where else mc.reason(exc)) from None

    def _check_metadata(self) -> list[str]:
        """metadata.yaml against the MCAP: errors raised, naming each field; warnings
        returned."""
        info, errors, n = self.metadata, [], self.message_count
        v = _as_int(info.get('version'))
        if v is None or not 1 <= v <= VERSION:
            errors.append(f'version is {info.get("version")!r}, this reader knows rosbag2 '
                          f'metadata versions 1..{VERSION}')
        if info.get('compression_format') or info.get('compression_mode'):
            errors.append(f'compression_format {info.get("compression_format")!r}: rosbag2 '
                          f'file or message compression is not supported (chunk compression '
                          f'is)')
        if _as_int(info.get('message_count')) != n:
            errors.append(f'message_count is {info.get("message_count")!r}, the MCAP has {n}')
        listed = info.get('topics_with_message_count')
        if not isinstance(listed, list):
            errors.append('topics_with_message_count is missing or not a list')
            listed = []
        seen = set()
        for k, e in enumerate(listed):
            tm = _get(e, 'topic_metadata')
            name = _get(tm, 'name')
            if not isinstance(name, str):
                errors.append(f'topics_with_message_count[{k}] has no topic_metadata.name')
                continue
            if name in seen:
                errors.append(f'topics_with_message_count lists {name} twice')
                continue
            seen.add(name)
            t = self.topics.get(name)
            field = f'topics_with_message_count[{name}]'
            if t is None:
                errors.append(f'{field}: the MCAP has no such topic')
                continue
            for key, got, want in (
                    ('topic_metadata.type', tm.get('type'), t.type),
                    ('topic_metadata.serialization_format', tm.get('serialization_format'),
                     self.encodings[name]),
                    ('message_count', _get(e, 'message_count'), t.count)):
                if (_as_int(got) if isinstance(want, int) else got) != want:
                    errors.append(f'{field}.{key} is {got!r}, the MCAP has {want!r}')
        for name in sorted(set(self.topics) - seen):
            errors.append(f'topics_with_message_count lacks {name} '
                          f'({self.topics[name].count} messages in the MCAP)')
        files = info.get('files')
        if files is not None:
            f0 = files[0] if isinstance(files, list) and len(files) == 1 else None
            if not isinstance(f0, dict):
                errors.append(f'files is {files!r}, expected one entry')
            else:
                if f0.get('path') != self.file.name:
                    errors.append(f'files[0].path is {f0.get("path")!r}, the bag\'s file is '
                                  f'{self.file.name}')
                if _as_int(f0.get('message_count')) != n:
                    errors.append(f'files[0].message_count is {f0.get("message_count")!r}, '
                                  f'the MCAP has {n}')
        if errors:
            raise BagError(f'{self.meta_path} does not describe {self.file.name}: '
                           + '; '.join(errors[:8])
                           + (f'; and {len(errors) - 8} more' if len(errors) > 8 else '')
                           + f'; `anc bag repair {self.dir}` rewrites it from the MCAP')
        # Informational in rosbag2 (the player reads the messages' own times): warnings.
        return [f'{self.meta_path}: {key} is {got!r}, {what} {want}' for key, want, what in (
            ('starting_time.nanoseconds_since_epoch', self.start if n else 0,
             'the first message is logged at'),
            ('duration.nanoseconds', self.end - self.start if n else 0, 'the messages span'))
            if (got := _get(info, *key.split('.'))) != want]

    def verify(self, deep: bool = False) -> str:
        """Check the file (see the class); raises BagError naming the first damage."""
        n = len(self.chunk_indexes)
        if self.data_crc and crc_up_to(self._fh, self.data_end) != self.data_crc:
            for i in range(n):
                self._chunk(i)  # names the damaged chunk, if it is one
            raise self._bad(f'data section CRC mismatch (offset {self.data_start}..'
                            f'{self.data_end}) outside its {n} chunks, which verify')
        checked = ['data section CRC'] if self.data_crc else []
        if deep or not self.data_crc:
            msgs = (m for i in range(n) for m in self._chunk(i)) if n else self._linear(None)
            self._check_counts(Counter(m.channel_id for m in msgs), None)
            checked.append(f'{n} chunk CRCs')
        self.integrity = ('ok: ' + ', '.join(['summary CRC', *checked]) if self.crcs
                          else 'unverifiable: written without CRCs')
        return self.integrity

    def _check_counts(self, counts: Counter, cids):
        expected = self.summary.statistics.channel_message_counts
        for cid in (self.summary.channels if cids is None else cids):
            if counts[cid] != expected.get(cid, 0):
                raise self._bad(f'{counts[cid]} messages of {self.summary.channels[cid].topic} '
                                f'in the chunks, the statistics count {expected.get(cid, 0)}')

    def _chunk(self, i: int) -> list[Message]:
        """The messages of chunk ``i`` (file order), checked."""
        ci = self.chunk_indexes[i]
        off, length = ci.chunk_start_offset, ci.chunk_length
        with self._reading(f'chunk {i} of {len(self.chunk_indexes)} (offset {off}, {length} '
                           f'bytes) is corrupt'):
            op, n, s = mc.record_at(self._fh, off, off + length)
            if op != Opcode.CHUNK:
                raise mc.Corrupt(f'no chunk record there (opcode {op:#04x})')
            if n != length - 9:
                raise mc.Corrupt('its record length differs from the chunk index')
            chunk = Chunk.read(s)
            msgs = [r for r in mc.chunk_records(chunk, ci) if isinstance(r, Message)]
            listed = ci.message_index_offsets
            for m in msgs:
                if m.channel_id not in self.summary.channels:
                    raise mc.Corrupt(f'a message of channel {m.channel_id}, which the summary '
                                  f'does not have')
                if listed and m.channel_id not in listed:
                    raise mc.Corrupt(f'a message of channel {m.channel_id}, which its index '
                                  f'does not list')
        if not chunk.uncompressed_crc and self.crcs:
            self.crcs = False
            self._warn(f'{self.file}: chunk {i} (offset {off}) was written without a CRC: '
                       f'its content cannot be verified')
        return msgs

    def _linear(self, cids) -> list[Message]:
        """Messages of a file without chunk indexes, in the order of their log times."""
        out = []
        w = mc.Window(self._fh, self.data_start, self.data_end + mc.DATA_END)
        with self._reading('data section'):
            records = []
            for r in StreamReader(w, skip_magic=True, emit_chunks=True).records:
                records.append(r)
                if isinstance(r, DataEnd):
                    break
            self._fh.seek(self.data_start)
            mc.written_again(records, self._fh.read(w.end - self.data_start))
            for r in records:
                for m in mc.chunk_records(r) if isinstance(r, Chunk) else [r]:
                    if not isinstance(m, Message):
                        continue
                    if m.channel_id not in self.summary.channels:
                        raise mc.Corrupt(f'a message of unknown channel {m.channel_id}')
                    if cids is None or m.channel_id in cids:
                        out.append(m)
        return sorted(out, key=lambda m: m.log_time)

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[BagMessage]:
        """The messages (of ``topics``) in log time order, each chunk checked as it is read;
        BagError at the first damage."""
        chans, schemas = self.summary.channels, self.summary.schemas
        cids = None if topics is None else \
            {cid for cid, ch in chans.items() if ch.topic in set(topics)}
        counts = Counter()
        for m in self._in_order(cids):
            counts[m.channel_id] += 1
            sc = schemas.get(chans[m.channel_id].schema_id)
            yield BagMessage(chans[m.channel_id].topic, sc.name if sc else '', m.log_time,
                             m.publish_time, m.data)
        self._check_counts(counts, cids)

    def _in_order(self, cids) -> Iterator[Message]:
        if not self.chunk_indexes:
            yield from self._linear(cids)
            return
        # A heap as the mcap reader orders them: log time, then chunk offset, then place.
        heap = [(ci.message_start_time, ci.chunk_start_offset, -1, i)
                for i, ci in enumerate(self.chunk_indexes)
                if cids is None or not ci.message_index_offsets
                or cids & ci.message_index_offsets.keys()]
        heapq.heapify(heap)
        while heap:
            _, off, j, item = heapq.heappop(heap)
            if j >= 0:
                yield item
                continue
            for k, m in enumerate(self._chunk(item)):
                if cids is None or m.channel_id in cids:
                    heapq.heappush(heap, (m.log_time, off, k, m))

    def definitions(self) -> dict[str, str]:
        return {s.name: s.data.decode(errors='replace') for s in self.summary.schemas.values()}

    def close(self):
        self._fh.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def info_text(path, session=None) -> str:
    """``ros2 bag info``'s lines and the integrity check (``verify='deep'``); Duration is the
    span of the log times, ``session(reader)`` may add lines after it."""
    with BagReader(path, verify='deep') as r:
        dur = (r.end - r.start) / 1e9 if r.message_count else 0.0
        lines = [f'Files:             {r.file.name}',
                 f'Bag size:          {r.size / 1024:.1f} KiB',
                 'Storage id:        mcap',
                 f'Duration:          {dur:.3f} s (recording: the span of the log times)',
                 *(session(r) if session else []),
                 f'Start:             {r.start / 1e9:.9f}',
                 f'End:               {r.end / 1e9:.9f}',
                 f'Messages:          {r.message_count}',
                 f'Chunks:            {len(r.chunk_indexes)} (MCAP chunk records)',
                 f'Integrity:         {r.integrity}']
        for i, t in enumerate(sorted(r.topics.values(), key=lambda t: t.name)):
            head = 'Topic information: ' if i == 0 else ' ' * 19
            lines.append(f'{head}Topic: {t.name} | Type: {t.type} | Count: {t.count} | '
                         f'Serialization Format: {r.encodings[t.name]}')
    return '\n'.join(lines)
