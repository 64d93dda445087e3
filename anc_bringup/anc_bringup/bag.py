"""rosbag2 bags with MCAP storage, written and read with the ``mcap`` package.

A bag is a directory ``NAME/`` holding ``metadata.yaml`` (rosbag2 format version 9) and
``NAME_0.mcap``: profile ``ros2``, one schema per message type (``pkg/msg/Type``, encoding
``ros2msg``, the complete definition text as rosbag2 concatenates it), message encoding
``cdr``, channel metadata ``offered_qos_profiles`` (YAML) and ``topic_type_hash``, a
``rosbag2`` metadata record with the serialized bag information, chunked with statistics
and summary, optionally zstd-compressed chunks, a CRC on every chunk, on the summary and on
the data section.

Reading verifies what it reads, and refuses a damaged bag with one ``BagError`` that names
the file, the place (chunk index and byte offset) and ``anc bag repair``: the MCAP
structure (magic, header, footer, the summary's CRC and consistency), the data section CRC
at open (or, for a file written without one, every chunk), each chunk's CRC and its fields
against the summary's chunk index as it is read, the message counts against the statistics,
and ``metadata.yaml`` against the MCAP (counts per topic, types, version, storage). What
rosbag2 itself tolerates (a missing ``metadata.yaml``: the MCAP alone is readable; start
and duration differing from the messages) is a ``BagWarning`` naming the field.

``repair`` leaves a healthy bag untouched; it rewrites only ``metadata.yaml`` when that is
all that is wrong; otherwise it recovers every intact chunk of a damaged or interrupted
recording (no summary, truncated last record, corrupt chunks in the middle: it resyncs on
the next intact chunk) into a new file and keeps the damaged one beside it as
``*.damaged``, and reports what it recovered and what it dropped.
"""

from __future__ import annotations

import contextlib
import dataclasses
import heapq
import mmap
import os
import pathlib
import re
import shutil
import struct
import threading
import warnings
import zlib
from collections.abc import Iterable, Iterator

import yaml
from mcap.records import Channel, ChunkIndex, Message, MetadataIndex, Schema, Statistics
from mcap.summary import Summary
from mcap.writer import CompressionType, Writer

VERSION = 9
DISTRO = 'jazzy'
LIBRARY = 'anc_bringup bag writer (mcap python)'
DELIMITER = '=' * 80
_PRIMITIVES = {'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16',
               'uint16', 'int32', 'uint32', 'int64', 'uint64', 'string', 'wstring'}
_FIELD_TYPE = re.compile(r'(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+')
_BOUNDED = re.compile(r'^(w?string)<=\d+$')


class BagError(ValueError):
    """A missing, malformed, truncated, corrupt or unfinalized bag; the message says which
    file, where, and what to do."""


class BagWarning(UserWarning):
    """Something rosbag2 itself tolerates (e.g. no metadata.yaml); the message names it."""


# -- message definitions ------------------------------------------------------------------
def _share_dir(package: str) -> pathlib.Path:
    for prefix in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        if prefix and (p := pathlib.Path(prefix, 'share', package)).is_dir():
            return p
    raise BagError(f'message package {package!r} not found under AMENT_PREFIX_PATH '
                   f'({os.environ.get("AMENT_PREFIX_PATH", "unset")!r}): set it to the prefix '
                   f'whose share/ holds the ROS message packages (for the venv: its '
                   f'directory)')


def _msg_text(type_name: str) -> tuple[str, str]:
    parts = type_name.split('/')
    if len(parts) == 2:
        pkg, ns, name = parts[0], 'msg', parts[1]
    elif len(parts) == 3:
        pkg, ns, name = parts
    else:
        raise BagError(f'type name {type_name!r} is not pkg/msg/Type')
    f = _share_dir(pkg) / ns / f'{name}.msg'
    if not f.is_file():
        raise BagError(f'no .msg definition for {type_name} ({f})')
    return f.read_text(), pkg


def _dependencies(text: str, package: str) -> list[str]:
    deps = set()
    for m in _FIELD_TYPE.finditer(text):
        t = m.group(1)
        if t in _PRIMITIVES or _BOUNDED.match(t):
            continue
        deps.add(t if '/' in t else f'{package}/{t}')
    return sorted(deps)


def message_definition(type_name: str) -> str:
    """The complete ``ros2msg`` definition of ``type_name`` as rosbag2 writes it: the type's
    .msg text, then each dependency (depth first, sorted, once) after a line of 80 '=' and
    a ``MSG: pkg/Type`` line."""
    seen: set[str] = set()

    def full(t: str, depth: int) -> str:
        if depth > 50:
            raise BagError(f'definition of {type_name} nests too deep')
        text, pkg = _msg_text(t)
        out = text
        for dep in _dependencies(text, pkg):
            if dep not in seen:
                seen.add(dep)
                out += f'\n{DELIMITER}\nMSG: {dep}\n' + full(dep, depth + 1)
        return out

    return full(type_name, 0)


# -- QoS ----------------------------------------------------------------------------------
def qos_dict(profile) -> dict:
    """An rclpy QoSProfile as rosbag2 (metadata version 9) writes it."""

    def dur(d):
        ns = d.nanoseconds if hasattr(d, 'nanoseconds') else int(d)
        # rclpy reports "infinite" (unset) as 0 or as the RMW's maximum; rosbag2 writes 0.
        if ns <= 0 or ns >= 0x7FFFFFFFFFFFFFFF:
            return {'sec': 0, 'nsec': 0}
        return {'sec': ns // 1_000_000_000, 'nsec': ns % 1_000_000_000}

    def name(policy):
        return policy.name.lower()

    return {'history': name(profile.history), 'depth': int(profile.depth),
            'reliability': name(profile.reliability), 'durability': name(profile.durability),
            'deadline': dur(profile.deadline), 'lifespan': dur(profile.lifespan),
            'liveliness': name(profile.liveliness),
            'liveliness_lease_duration': dur(profile.liveliness_lease_duration),
            'avoid_ros_namespace_conventions': bool(profile.avoid_ros_namespace_conventions)}


def _yaml(obj) -> str:
    return yaml.safe_dump(obj, sort_keys=False, default_flow_style=False)


# -- writing ------------------------------------------------------------------------------
@dataclasses.dataclass
class Topic:
    name: str
    type: str
    qos: list[dict]
    type_hash: str = ''
    count: int = 0
    channel_id: int = -1


def _mcap_name(path: pathlib.Path) -> str:
    return f'{path.name}_0.mcap'


def bag_info_dict(path: pathlib.Path, topics: Iterable[Topic], start: int, end: int,
                  compression: str, file_name: str | None = None) -> dict:
    topics = list(topics)
    start = start if start is not None else 0
    duration = max(0, (end or start) - start)
    count = sum(t.count for t in topics)
    name = file_name or _mcap_name(path)
    return {
        'version': VERSION,
        'storage_identifier': 'mcap',
        'duration': {'nanoseconds': duration},
        'starting_time': {'nanoseconds_since_epoch': start},
        'message_count': count,
        'topics_with_message_count': [
            {'topic_metadata': {'name': t.name, 'type': t.type,
                                'serialization_format': 'cdr',
                                'offered_qos_profiles': _yaml(t.qos).strip(),
                                'type_description_hash': t.type_hash},
             'message_count': t.count} for t in topics],
        'compression_format': '',
        'compression_mode': '',
        'relative_file_paths': [name],
        'files': [{'path': name,
                   'starting_time': {'nanoseconds_since_epoch': start},
                   'duration': {'nanoseconds': duration}, 'message_count': count}],
        'custom_data': {'writer': LIBRARY, 'chunk_compression': compression},
        'ros_distro': DISTRO,
    }


class _Syncer:
    """fsync of a file off the writing thread: ``kick`` after a write, coalesced. What was
    written is in the OS already (a SIGKILL of the process loses none of it); the fsync
    makes it survive a crash of the machine too."""

    def __init__(self, fd: int):
        self.fd = fd
        self.wake = threading.Event()
        self.stopping = False
        self.error: OSError | None = None
        self.thread = threading.Thread(target=self._run, name='bag-fsync', daemon=True)
        self.thread.start()

    def _run(self):
        while True:
            self.wake.wait()
            self.wake.clear()
            try:
                os.fsync(self.fd)
            except OSError as exc:
                self.error = exc
            if self.stopping:
                return

    def kick(self):
        self.wake.set()

    def stop(self):
        self.stopping = True
        self.wake.set()
        self.thread.join()


# Bytes of a message record in a chunk besides its data (opcode, length, channel, sequence,
# log and publish time).
_MESSAGE_OVERHEAD = 1 + 8 + 2 + 4 + 8 + 8


class BagWriter:
    """Writes one rosbag2 bag. ``add_topic`` before the topic's first ``write``; ``close``
    writes the summary, the ``rosbag2`` metadata record and ``metadata.yaml``.

    Chunks: the open chunk is closed (compressed, written and flushed to the OS, and with
    ``fsync`` fsynced by a helper thread) when it holds ``chunk_size`` bytes or, with
    ``max_span_s``, before a message whose ``stamp`` (session time, ns) would make the
    stamps in the open chunk span ``max_span_s`` or more. A killed writer loses only its
    open chunk: less than ``max_span_s`` of stamps (at most ``max_span_s / frame + 1``
    frames of each stamped topic)."""

    def __init__(self, path, compression: str = 'zstd', chunk_size: int = 256 * 1024,
                 into_existing: bool = False, max_span_s: float | None = None,
                 fsync: bool = False, file_name: str | None = None):
        self.path = pathlib.Path(path)
        if compression not in ('none', 'zstd'):
            raise BagError(f'compression must be none or zstd, got {compression!r}')
        self.file_name = file_name or _mcap_name(self.path)
        if (self.path / self.file_name).exists() or (
                not into_existing and self.path.exists()
                and (not self.path.is_dir() or any(self.path.iterdir()))):
            raise BagError(f'{self.path} exists and is not an empty directory; choose a new '
                           f'bag name (nothing was overwritten)')
        if max_span_s is not None and not max_span_s > 0:
            raise BagError(f'max_span_s must be > 0, got {max_span_s!r}')
        self.path.mkdir(parents=True, exist_ok=True)
        self.compression = compression
        self.chunk_size = int(chunk_size)
        self.max_span_ns = None if max_span_s is None else int(round(max_span_s * 1e9))
        self.file = open(self.path / self.file_name, 'wb')  # noqa: SIM115
        # The chunks are closed here (size or span), never by the mcap writer itself.
        self.mcap = Writer(self.file, chunk_size=1 << 62,
                           compression=(CompressionType.ZSTD if compression == 'zstd'
                                        else CompressionType.NONE),
                           enable_crcs=True, enable_data_crcs=True)
        self.mcap.start(profile='ros2', library=LIBRARY)
        self.syncer = _Syncer(self.file.fileno()) if fsync else None
        self.schemas: dict[str, int] = {}
        self.topics: dict[str, Topic] = {}
        self.start: int | None = None
        self.end: int | None = None
        self.chunks = 0  # chunks written
        self._buffered = 0  # bytes in the open chunk
        self._pending = 0  # messages in the open chunk
        self._lo: int | None = None  # stamps in the open chunk
        self._hi: int | None = None
        self.closed = False

    def add_topic(self, name: str, type_name: str, qos: list[dict] | None = None,
                  type_hash: str = '', definition: str | None = None) -> Topic:
        if name in self.topics:
            return self.topics[name]
        if type_name not in self.schemas:
            text = message_definition(type_name) if definition is None else definition
            self.schemas[type_name] = self.mcap.register_schema(
                name=type_name, encoding='ros2msg', data=text.encode())
            self._buffered += 32 + len(type_name) + len(text.encode())
        t = Topic(name, type_name, list(qos or []), type_hash)
        meta = {'offered_qos_profiles': _yaml(t.qos).strip(), 'topic_type_hash': type_hash}
        t.channel_id = self.mcap.register_channel(
            topic=name, message_encoding='cdr', schema_id=self.schemas[type_name],
            metadata=meta)
        self._buffered += 32 + len(name) + sum(len(k) + len(v) + 8 for k, v in meta.items())
        self.topics[name] = t
        return t

    def write(self, topic: str, data: bytes, log_time: int, publish_time: int | None = None,
              sequence: int = 0, stamp: int | None = None):
        """Append one message; ``stamp``: its session time (ns), for ``max_span_s``."""
        t = self.topics[topic]
        if stamp is not None and self.max_span_ns is not None:
            lo, hi = self._lo, self._hi
            if lo is None:
                self._lo = self._hi = stamp
            elif stamp > hi:
                if stamp - lo >= self.max_span_ns:
                    self.close_chunk()
                    self._lo = stamp
                self._hi = stamp
            elif stamp < lo:
                if hi - stamp >= self.max_span_ns:
                    self.close_chunk()
                    self._hi = stamp
                self._lo = stamp
        log_time = int(log_time)
        self.mcap.add_message(t.channel_id, log_time, bytes(data),
                              log_time if publish_time is None else int(publish_time),
                              sequence)
        t.count += 1
        self._pending += 1
        self._buffered += _MESSAGE_OVERHEAD + len(data)
        if self.start is None:
            self.start = self.end = log_time
        elif log_time > self.end:
            self.end = log_time
        elif log_time < self.start:
            self.start = log_time
        if self._buffered >= self.chunk_size:
            self.close_chunk()

    def close_chunk(self):
        """Write the open chunk now (compressed, flushed to the OS, fsync requested)."""
        if self._pending:
            self.mcap.flush()  # finishes the chunk, writes it and flushes the stream
            self.chunks += 1
            if self.syncer is not None:
                self.syncer.kick()
        self._buffered = self._pending = 0
        self._lo = self._hi = None  # (write sets them again for the message that closed it)

    def flush(self):
        """Push what is buffered in Python to the OS (the open chunk stays open)."""
        self.file.flush()

    def info(self) -> dict:
        return bag_info_dict(self.path, self.topics.values(), self.start, self.end,
                             self.compression, self.file_name)

    def close(self) -> dict:
        if self.closed:
            return self.info()
        if self._pending:
            self.chunks += 1
        info = self.info()
        self.mcap.add_metadata('rosbag2', {'serialized_metadata': _yaml(info),
                                           'ROS_DISTRO': DISTRO})
        self.mcap.finish()
        self.file.flush()
        if self.syncer is not None:
            self.syncer.stop()
            os.fsync(self.file.fileno())
        self.file.close()
        write_metadata(self.path, info, fsync=self.syncer is not None)
        self.closed = True
        return info


def check_new_bag(path) -> pathlib.Path:
    """``path`` as a bag directory still to be made: BagError if it exists (and is not an
    empty directory) or its parent cannot be written; nothing is created."""
    p = pathlib.Path(path)
    if p.exists() and (not p.is_dir() or any(p.iterdir())):
        raise BagError(f'{p} exists and is not an empty directory; choose a new bag name '
                       f'(nothing was overwritten)')
    parent = next((q for q in p.absolute().parents if q.exists()), None)
    if parent is None or not parent.is_dir() or not os.access(parent, os.W_OK | os.X_OK):
        raise BagError(f'{p}: cannot create it ({parent} is not a writable directory)')
    return p


@contextlib.contextmanager
def staged_bag(path):
    """Write a new bag at ``path`` all or nothing: yields a BagWriter on a hidden directory
    beside it, which is renamed to ``path`` when the block ends without an exception (the
    writer closed) and removed otherwise, so that a failed command leaves no broken bag."""
    p = check_new_bag(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f'.{p.name}.partial-{os.getpid()}')
    shutil.rmtree(tmp, ignore_errors=True)
    w = None
    try:
        w = BagWriter(tmp, file_name=_mcap_name(p))
        yield w
        w.close()
        if p.is_dir():
            p.rmdir()  # the empty directory check_new_bag accepted
        tmp.rename(p)
    except BaseException:
        if w is not None and not w.closed:
            with contextlib.suppress(Exception):
                w.file.close()
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def write_metadata(path: pathlib.Path, info: dict, fsync: bool = False):
    tmp = path / 'metadata.yaml.tmp'
    with open(tmp, 'w') as f:
        f.write(_yaml({'rosbag2_bagfile_information': info}))
        if fsync:
            f.flush()
            os.fsync(f.fileno())
    tmp.replace(path / 'metadata.yaml')


# -- MCAP records, parsed strictly --------------------------------------------------------
MAGIC = b'\x89MCAP0\r\n'
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 1, 2, 3, 4, 5, 6
OP_MESSAGE_INDEX, OP_CHUNK_INDEX, OP_ATTACHMENT, OP_STATISTICS, OP_METADATA = 7, 8, 9, 11, 12
OP_METADATA_INDEX, OP_DATA_END = 13, 15
_FOOTER = 1 + 8 + 8 + 8 + 4  # opcode, length, summary start, summary offset start, crc
_TAIL = _FOOTER + len(MAGIC)
_DATA_END = 1 + 8 + 4
_MAX_CHUNK = 1 << 31  # no chunk of ours comes near; a bigger claim is a corrupt field
_COMPRESSIONS = ('', 'zstd', 'lz4')


class _Corrupt(Exception):
    """Internal: bytes that do not parse as the record they should be; the caller turns it
    into a BagError that names the file and the place."""


class _Cur:
    """A bounds-checked cursor over ``buf[start:end]``."""

    __slots__ = ('b', 'i', 'end')

    def __init__(self, buf, start: int = 0, end: int | None = None):
        self.b, self.i, self.end = buf, start, len(buf) if end is None else end

    def need(self, n: int):
        if n < 0 or n > self.end - self.i:
            raise _Corrupt(f'a field of {n} bytes runs past the end of its record '
                           f'({self.end - self.i} left)')

    def _num(self, fmt: str, n: int) -> int:
        self.need(n)
        (v,) = struct.unpack_from(fmt, self.b, self.i)
        self.i += n
        return v

    def u16(self) -> int:
        return self._num('<H', 2)

    def u32(self) -> int:
        return self._num('<I', 4)

    def u64(self) -> int:
        return self._num('<Q', 8)

    def raw(self, n: int) -> bytes:
        self.need(n)
        v = bytes(self.b[self.i:self.i + n])
        self.i += n
        return v

    def string(self) -> str:
        try:
            return self.raw(self.u32()).decode()
        except UnicodeDecodeError:
            raise _Corrupt('a string field is not UTF-8') from None

    def sub(self) -> _Cur:
        n = self.u32()
        self.need(n)
        c = _Cur(self.b, self.i, self.i + n)
        self.i += n
        return c

    def str_map(self) -> dict[str, str]:
        c, out = self.sub(), {}
        while c.i < c.end:
            k = c.string()
            out[k] = c.string()
        return out

    def int_map(self) -> dict[int, int]:
        c, out = self.sub(), {}
        while c.i < c.end:
            k = c.u16()
            out[k] = c.u64()
        return out


def _records(buf, start: int, end: int) -> Iterator[tuple[int, int, int, int]]:
    """(offset, opcode, body start, body end) of the records tiling ``buf[start:end]``."""
    i = start
    while i < end:
        if end - i < 9:
            raise _Corrupt(f'{end - i} stray bytes at offset {i}')
        op = buf[i]
        (n,) = struct.unpack_from('<Q', buf, i + 1)
        if n > end - i - 9:
            raise _Corrupt(f'the record at offset {i} (opcode {op:#04x}) claims {n} bytes, '
                           f'{end - i - 9} remain')
        yield i, op, i + 9, i + 9 + n
        i += 9 + n


def _schema(c: _Cur) -> Schema:
    sid = c.u16()
    name, encoding = c.string(), c.string()
    return Schema(id=sid, name=name, encoding=encoding, data=c.raw(c.u32()))


def _channel(c: _Cur) -> Channel:
    cid, sid = c.u16(), c.u16()
    topic, encoding = c.string(), c.string()
    return Channel(id=cid, schema_id=sid, topic=topic, message_encoding=encoding,
                   metadata=c.str_map())


def _message(c: _Cur) -> Message:
    cid, seq, log, pub = c.u16(), c.u32(), c.u64(), c.u64()
    return Message(channel_id=cid, sequence=seq, log_time=log, publish_time=pub,
                   data=c.raw(c.end - c.i))


def _chunk_index(c: _Cur) -> ChunkIndex:
    start, end, offset, length = c.u64(), c.u64(), c.u64(), c.u64()
    offsets = c.int_map()
    mi_length = c.u64()
    comp = c.string()
    return ChunkIndex(message_start_time=start, message_end_time=end, chunk_start_offset=offset,
                      chunk_length=length, message_index_offsets=offsets,
                      message_index_length=mi_length, compression=comp,
                      compressed_size=c.u64(), uncompressed_size=c.u64())


def _statistics(c: _Cur) -> Statistics:
    mc, sc, cc, ac, mdc, chc = c.u64(), c.u16(), c.u32(), c.u32(), c.u32(), c.u32()
    start, end = c.u64(), c.u64()
    return Statistics(message_count=mc, schema_count=sc, channel_count=cc,
                      attachment_count=ac, metadata_count=mdc, chunk_count=chc,
                      message_start_time=start, message_end_time=end,
                      channel_message_counts=c.int_map())


def _metadata_index(c: _Cur) -> MetadataIndex:
    offset, length = c.u64(), c.u64()
    return MetadataIndex(offset=offset, length=length, name=c.string())


def _decompress(comp: str, data: bytes, size: int) -> bytes:
    if comp == '':
        return bytes(data)
    try:
        if comp == 'zstd':
            import zstandard
            reader = zstandard.ZstdDecompressor().stream_reader(data)
            parts, got = [], 0
            while got <= size:  # bounded: a corrupt frame cannot make it allocate more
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
        raise _Corrupt(f'{comp} data does not decompress ({type(exc).__name__}: {exc})') \
            from None
    raise _Corrupt(f'unknown chunk compression {comp!r}')


@dataclasses.dataclass
class _Chunk:
    start: int
    end: int
    compression: str
    crc: int  # 0: the writer wrote none
    records: list  # Schema, Channel, Message in file order


def _decode_chunk(body, expect: ChunkIndex | None = None, exact: bool = False) -> _Chunk:
    """A chunk record's body, decompressed and checked: CRC, sizes, the messages' times
    within the chunk's, and (``expect``) every field against the summary's chunk index;
    ``exact``: its fields must fill the body."""
    c = _Cur(body)
    start, end, size, crc = c.u64(), c.u64(), c.u64(), c.u32()
    comp = c.string()
    n = c.u64()
    c.need(n)
    if exact and c.i + n != c.end:
        raise _Corrupt(f'{c.end - c.i - n} bytes more than its fields fill')
    data = body[c.i:c.i + n]
    if expect is not None:
        mine = (start, end, comp, n, size)
        theirs = (expect.message_start_time, expect.message_end_time, expect.compression,
                  expect.compressed_size, expect.uncompressed_size)
        if mine != theirs:
            names = ('start time', 'end time', 'compression', 'compressed size',
                     'uncompressed size')
            bad = [f'{k} {a!r} != {b!r}' for k, a, b in zip(names, mine, theirs, strict=True)
                   if a != b]
            raise _Corrupt(f'its header disagrees with the chunk index ({", ".join(bad)})')
    if comp not in _COMPRESSIONS:
        raise _Corrupt(f'unknown compression {comp!r}')
    if size > _MAX_CHUNK:
        raise _Corrupt(f'it claims {size} uncompressed bytes')
    raw = _decompress(comp, data, size)
    if len(raw) != size:
        raise _Corrupt(f'it decompresses to {len(raw)} bytes, its header says {size}')
    if crc and zlib.crc32(raw) != crc:
        raise _Corrupt(f'CRC mismatch (stored {crc:#010x}, computed {zlib.crc32(raw):#010x})')
    records = []
    for _, op, a, b in _records(raw, 0, len(raw)):
        rc = _Cur(raw, a, b)
        if op == OP_MESSAGE:
            m = _message(rc)
            if not start <= m.log_time <= end:
                raise _Corrupt(f'a message logged at {m.log_time} lies outside the chunk\'s '
                               f'time range {start}..{end}')
            records.append(m)
        elif op == OP_SCHEMA:
            records.append(_schema(rc))
        elif op == OP_CHANNEL:
            records.append(_channel(rc))
    return _Chunk(start, end, comp, crc, records)


def _parse_summary(buf, start: int, end: int) -> Summary:
    s = Summary()
    for _, op, a, b in _records(buf, start, end):
        c = _Cur(buf, a, b)
        if op == OP_SCHEMA:
            sc = _schema(c)
            s.schemas[sc.id] = sc
        elif op == OP_CHANNEL:
            ch = _channel(c)
            s.channels[ch.id] = ch
        elif op == OP_CHUNK_INDEX:
            s.chunk_indexes.append(_chunk_index(c))
        elif op == OP_STATISTICS:
            s.statistics = _statistics(c)
        elif op == OP_METADATA_INDEX:
            s.metadata_indexes.append(_metadata_index(c))
    return s


def _check_summary(s: Summary, data_start: int, data_end: int):
    st = s.statistics
    if st is None:
        raise _Corrupt('no statistics record')
    if st.chunk_count != len(s.chunk_indexes):
        raise _Corrupt(f'statistics count {st.chunk_count} chunks, the summary indexes '
                       f'{len(s.chunk_indexes)}')
    if sum(st.channel_message_counts.values()) != st.message_count:
        raise _Corrupt(f'statistics count {st.message_count} messages, their channels '
                       f'{sum(st.channel_message_counts.values())}')
    for ch in s.channels.values():
        if ch.schema_id and ch.schema_id not in s.schemas:
            raise _Corrupt(f'channel {ch.topic!r} names schema {ch.schema_id}, which is '
                           f'not in the summary')
    unknown = set(st.channel_message_counts) - set(s.channels)
    if unknown:
        raise _Corrupt(f'statistics count messages of unknown channels {sorted(unknown)}')
    pos = data_start
    for i, ci in enumerate(sorted(s.chunk_indexes, key=lambda c: c.chunk_start_offset)):
        if ci.chunk_start_offset < pos or ci.chunk_length < 9 or \
                ci.chunk_start_offset + ci.chunk_length > data_end:
            raise _Corrupt(f'chunk index {i} points outside the data section or overlaps '
                           f'another chunk (offset {ci.chunk_start_offset}, length '
                           f'{ci.chunk_length})')
        pos = ci.chunk_start_offset + ci.chunk_length
        unknown = set(ci.message_index_offsets) - set(s.channels)
        if unknown:
            raise _Corrupt(f'chunk index {i} names unknown channels {sorted(unknown)}')
    if s.chunk_indexes and st.message_count and (
            st.message_start_time > min(c.message_start_time for c in s.chunk_indexes)
            or st.message_end_time < max(c.message_end_time for c in s.chunk_indexes)):
        raise _Corrupt('the chunks\' time range lies outside the statistics\'')


# -- reading ------------------------------------------------------------------------------
def _hint(target) -> str:
    return f'`anc bag repair {target}` recovers the intact chunks'


def _read_metadata(meta: pathlib.Path) -> tuple[dict, pathlib.Path]:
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
    """(mcap file, bag directory or None, metadata.yaml or None, its information or None,
    warnings) for a bag directory or a bare .mcap file."""
    p = pathlib.Path(path)
    if p.is_file():
        return p, None, None, None, []
    if not p.is_dir():
        raise BagError(f'{p}: no such bag (directory or .mcap file)')
    meta = p / 'metadata.yaml'
    if meta.is_file():
        info, f = _read_metadata(meta)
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


@dataclasses.dataclass
class BagMessage:
    topic: str
    type: str
    log_time: int
    publish_time: int
    data: bytes


def _as_int(v):
    return v if isinstance(v, int) and not isinstance(v, bool) else None


def _get(d, *keys):
    for k in keys:
        if not isinstance(d, dict):
            return None
        d = d.get(k)
    return d


class BagReader:
    """Reads a finalized bag (directory or bare .mcap), verifying what it reads.

    ``verify``: ``'file'`` (default) checks at open the data section's CRC, or, in a file
    written without one, every chunk, so that a damaged bag is refused before anything is
    read from it; ``'deep'`` checks the data section CRC and every chunk, and the message
    counts against the statistics (``anc bag info``, ``repair``); ``'read'`` checks each
    chunk only when it is read. In every mode each chunk read is checked (CRC, every field
    against the summary's chunk index), the summary is CRC-checked at open, and a
    ``metadata.yaml`` is checked against the MCAP."""

    def __init__(self, path, verify: str = 'file'):
        if verify not in ('read', 'file', 'deep'):
            raise ValueError(f'verify must be read, file or deep, got {verify!r}')
        self.warnings: list[str] = []
        self.crcs = True  # False once a summary or chunk without a CRC is seen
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

    # -- structure ------------------------------------------------------------------------
    def _bad(self, what: str) -> BagError:
        return BagError(f'{self.file}: {what}; {_hint(self.target)}')

    def _warn(self, msg: str):
        self.warnings.append(msg)
        warnings.warn(msg, BagWarning, stacklevel=3)

    def _open(self):
        fh = self._fh
        self.size = size = os.fstat(fh.fileno()).st_size
        head = fh.read(len(MAGIC) + 9)
        if head[:len(MAGIC)] != MAGIC:
            raise self._bad('not an MCAP file (no MCAP magic at its start)')
        if len(head) < len(MAGIC) + 9 or head[8] != OP_HEADER:
            raise self._bad('no MCAP header record after the magic')
        (n,) = struct.unpack_from('<Q', head, 9)
        if n > size - len(head):
            raise self._bad('the file ends inside its header record (truncated at start)')
        try:
            c = _Cur(fh.read(n))
            profile, self.library = c.string(), c.string()
        except _Corrupt as exc:
            raise self._bad(f'header record: {exc}') from None
        if profile != 'ros2':
            raise BagError(f'{self.file}: MCAP profile {profile!r}, expected ros2')
        self.data_start = len(head) + n
        if size < self.data_start + _DATA_END + _TAIL:
            raise self._bad(f'{size} bytes: the file ends before any summary (the recording '
                            f'was interrupted, or the file is truncated)')
        footer = size - _TAIL
        fh.seek(footer)
        tail = fh.read(_TAIL)
        if tail[-len(MAGIC):] != MAGIC or tail[0] != OP_FOOTER or \
                struct.unpack_from('<Q', tail, 1)[0] != _FOOTER - 9:
            raise self._bad('no MCAP footer at its end: the file is truncated, or the '
                            'recording was interrupted (recorder killed)')
        start, _, crc = struct.unpack_from('<QQI', tail, 9)
        if start == 0:
            raise self._bad('no summary section (recording was interrupted)')
        if not self.data_start + _DATA_END <= start <= footer:
            raise self._bad(f'the footer puts the summary at offset {start}, outside the '
                            f'file\'s {self.data_start}..{footer}')
        fh.seek(start)
        summary = fh.read(footer - start)
        if crc:
            got = zlib.crc32(tail[:_FOOTER - 4], zlib.crc32(summary))
            if got != crc:
                raise self._bad(f'summary section (offset {start}..{footer}) CRC mismatch '
                                f'(stored {crc:#010x}, computed {got:#010x})')
        fh.seek(start - _DATA_END)
        de = fh.read(_DATA_END)
        if de[0] != OP_DATA_END or struct.unpack_from('<Q', de, 1)[0] != 4:
            raise self._bad(f'no data-end record before the summary (offset '
                            f'{start - _DATA_END})')
        self.data_end = start - _DATA_END
        (self.data_crc,) = struct.unpack_from('<I', de, 9)
        try:
            s = _parse_summary(summary, 0, len(summary))
            _check_summary(s, self.data_start, self.data_end)
        except _Corrupt as exc:
            raise self._bad(f'summary section (offset {start}): {exc}') from None
        self.summary_crc = bool(crc)
        if not crc:
            self.crcs = False
        self.summary = s
        self.chunk_indexes = sorted(s.chunk_indexes, key=lambda c: c.chunk_start_offset)
        self.topics: dict[str, Topic] = {}
        self.encodings: dict[str, str] = {}
        stats = s.statistics.channel_message_counts
        for cid, ch in sorted(s.channels.items()):
            sc = s.schemas.get(ch.schema_id)
            try:
                qos = yaml.safe_load(ch.metadata.get('offered_qos_profiles', '') or '[]')
            except (yaml.YAMLError, RecursionError):
                qos = None
            t = self.topics.get(ch.topic)
            if t is None:
                self.topics[ch.topic] = Topic(
                    ch.topic, sc.name if sc else '', qos if isinstance(qos, list) else [],
                    ch.metadata.get('topic_type_hash', ''), int(stats.get(cid, 0)), cid)
                self.encodings[ch.topic] = ch.message_encoding
            else:  # a second channel of the topic (rosbag2 writes one): counts add up
                t.count += int(stats.get(cid, 0))
        st = s.statistics
        self.start, self.end = st.message_start_time, st.message_end_time
        self.message_count = st.message_count

    def _check_metadata(self) -> list[str]:
        """Errors (raised, naming each field) and warnings (returned) of metadata.yaml
        against the MCAP's summary."""
        info, errors, warns = self.metadata, [], []
        v = _as_int(info.get('version'))
        if v is None or not 1 <= v <= VERSION:
            errors.append(f'version is {info.get("version")!r}, this reader knows rosbag2 '
                          f'metadata versions 1..{VERSION}')
        if info.get('compression_format') or info.get('compression_mode'):
            errors.append(f'compression_format {info.get("compression_format")!r}: rosbag2 '
                          f'file or message compression is not supported (chunk compression '
                          f'is)')
        total = info.get('message_count')
        if _as_int(total) != self.message_count:
            errors.append(f'message_count is {total!r}, the MCAP has {self.message_count}')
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
            if tm.get('type') != t.type:
                errors.append(f'{field}.topic_metadata.type is {tm.get("type")!r}, the MCAP '
                              f'has {t.type!r}')
            if tm.get('serialization_format') != self.encodings[name]:
                errors.append(f'{field}.topic_metadata.serialization_format is '
                              f'{tm.get("serialization_format")!r}, the MCAP has '
                              f'{self.encodings[name]!r}')
            if _as_int(_get(e, 'message_count')) != t.count:
                errors.append(f'{field}.message_count is {_get(e, "message_count")!r}, the '
                              f'MCAP has {t.count}')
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
                if _as_int(f0.get('message_count')) != self.message_count:
                    errors.append(f'files[0].message_count is {f0.get("message_count")!r}, '
                                  f'the MCAP has {self.message_count}')
        if errors:
            raise BagError(f'{self.meta_path} does not describe {self.file.name}: '
                           + '; '.join(errors[:8])
                           + (f'; and {len(errors) - 8} more' if len(errors) > 8 else '')
                           + f'; `anc bag repair {self.dir}` rewrites it from the MCAP')
        # Informational in rosbag2 (the player reads the messages' own times): warnings.
        start = self.start if self.message_count else 0
        dur = self.end - self.start if self.message_count else 0
        got = _get(info, 'starting_time', 'nanoseconds_since_epoch')
        if got != start:
            warns.append(f'{self.meta_path}: starting_time.nanoseconds_since_epoch is {got!r}, '
                         f'the first message is logged at {start}')
        got = _get(info, 'duration', 'nanoseconds')
        if got != dur:
            warns.append(f'{self.meta_path}: duration.nanoseconds is {got!r}, the messages '
                         f'span {dur}')
        return warns

    # -- verification ---------------------------------------------------------------------
    def _data_crc_ok(self) -> bool:
        crc, pos = 0, 0
        self._fh.seek(0)
        while pos < self.data_end:
            b = self._fh.read(min(1 << 20, self.data_end - pos))
            if not b:
                break
            crc = zlib.crc32(b, crc)
            pos += len(b)
        return pos == self.data_end and crc == self.data_crc

    def verify(self, deep: bool = False) -> str:
        """Check the file (see the class); raises BagError naming the first damage."""
        n = len(self.chunk_indexes)
        if self.data_crc and not self._data_crc_ok():
            for i in range(n):
                self._chunk(i)  # names the damaged chunk, if it is one
            raise self._bad(f'data section CRC mismatch (offset {self.data_start}..'
                            f'{self.data_end}) outside its {n} chunks, which verify')
        checked = []
        if self.data_crc:
            checked.append('data section CRC')
        if deep or not self.data_crc:
            counts: dict[int, int] = {}
            if n:
                for i in range(n):
                    for m in self._chunk(i):
                        counts[m.channel_id] = counts.get(m.channel_id, 0) + 1
            else:
                for m in self._linear(None):
                    counts[m.channel_id] = counts.get(m.channel_id, 0) + 1
            self._check_counts(counts, None)
            checked.append(f'{n} chunk CRCs')
        self.integrity = ('ok: ' + ', '.join(['summary CRC', *checked]) if self.crcs
                          else 'unverifiable: written without CRCs')
        return self.integrity

    def _check_counts(self, counts: dict[int, int], cids):
        expected = self.summary.statistics.channel_message_counts
        for cid in (self.summary.channels if cids is None else cids):
            if counts.get(cid, 0) != expected.get(cid, 0):
                topic = self.summary.channels[cid].topic
                raise self._bad(f'{counts.get(cid, 0)} messages of {topic} in the chunks, '
                                f'the statistics count {expected.get(cid, 0)}')

    def _chunk(self, i: int) -> list[Message]:
        """The messages of chunk ``i`` (file order), checked."""
        ci = self.chunk_indexes[i]
        off, length = ci.chunk_start_offset, ci.chunk_length
        self._fh.seek(off)
        raw = self._fh.read(length)
        try:
            if len(raw) != length:
                raise _Corrupt('the file ends inside it')
            if raw[0] != OP_CHUNK:
                raise _Corrupt(f'no chunk record there (opcode {raw[0]:#04x})')
            if struct.unpack_from('<Q', raw, 1)[0] != length - 9:
                raise _Corrupt('its record length differs from the chunk index')
            ch = _decode_chunk(memoryview(raw)[9:], ci)
            msgs = [r for r in ch.records if isinstance(r, Message)]
            listed = ci.message_index_offsets
            for m in msgs:
                if m.channel_id not in self.summary.channels:
                    raise _Corrupt(f'a message of channel {m.channel_id}, which the summary '
                                   f'does not have')
                if listed and m.channel_id not in listed:
                    raise _Corrupt(f'a message of channel {m.channel_id}, which its index '
                                   f'does not list')
        except _Corrupt as exc:
            raise self._bad(f'chunk {i} of {len(self.chunk_indexes)} (offset {off}, {length} '
                            f'bytes) is corrupt: {exc}') from None
        if not ch.crc and self.crcs:
            self.crcs = False
            self._warn(f'{self.file}: chunk {i} (offset {off}) was written without a CRC: '
                       f'its content cannot be verified')
        return msgs

    def _linear(self, cids) -> list[Message]:
        """Messages of a file without chunk indexes, in the order of their log times."""
        self._fh.seek(self.data_start)
        buf = self._fh.read(self.data_end - self.data_start)
        out = []
        try:
            for _, op, a, b in _records(buf, 0, len(buf)):
                recs = []
                if op == OP_MESSAGE:
                    recs = [_message(_Cur(buf, a, b))]
                elif op == OP_CHUNK:
                    recs = _decode_chunk(memoryview(buf)[a:b]).records
                for m in recs:
                    if not isinstance(m, Message):
                        continue
                    if m.channel_id not in self.summary.channels:
                        raise _Corrupt(f'a message of unknown channel {m.channel_id}')
                    if cids is None or m.channel_id in cids:
                        out.append(m)
        except _Corrupt as exc:
            raise self._bad(f'data section: {exc}') from None
        out.sort(key=lambda m: m.log_time)
        return out

    # -- messages -------------------------------------------------------------------------
    def messages(self, topics: Iterable[str] | None = None) -> Iterator[BagMessage]:
        """The messages (of ``topics``), in log time order, each chunk checked as it is
        read; raises BagError at the first damage."""
        chans, schemas = self.summary.channels, self.summary.schemas
        cids = None if topics is None else \
            {cid for cid, ch in chans.items() if ch.topic in set(topics)}

        def out(m: Message) -> BagMessage:
            ch = chans[m.channel_id]
            sc = schemas.get(ch.schema_id)
            return BagMessage(ch.topic, sc.name if sc else '', m.log_time, m.publish_time,
                              m.data)

        counts: dict[int, int] = {}
        if not self.chunk_indexes:
            for m in self._linear(cids):
                counts[m.channel_id] = counts.get(m.channel_id, 0) + 1
                yield out(m)
            self._check_counts(counts, cids)
            return
        # A heap as the mcap reader orders them: log time, then chunk offset, then place.
        heap = [(ci.message_start_time, ci.chunk_start_offset, -1, i)
                for i, ci in enumerate(self.chunk_indexes)
                if cids is None or not ci.message_index_offsets
                or cids & ci.message_index_offsets.keys()]
        heapq.heapify(heap)
        while heap:
            _, off, j, item = heapq.heappop(heap)
            if j < 0:
                for k, m in enumerate(self._chunk(item)):
                    if cids is None or m.channel_id in cids:
                        heapq.heappush(heap, (m.log_time, off, k, m))
            else:
                counts[item.channel_id] = counts.get(item.channel_id, 0) + 1
                yield out(item)
        self._check_counts(counts, cids)

    def definitions(self) -> dict[str, str]:
        return {s.name: s.data.decode(errors='replace') for s in self.summary.schemas.values()}

    def close(self):
        self._fh.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def info_text(path, session=None) -> str:
    """Topics, types, counts and duration, like ``ros2 bag info``, and the integrity check
    (every chunk's CRC, the summary's and the data section's). Duration is the span of the
    log times (the recording's wall clock); ``session(reader)`` may add lines after it (the
    session time, from the messages' own stamps). Chunks counts the MCAP chunk records in
    the file, as ``repair`` does."""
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


# -- repair -------------------------------------------------------------------------------
def _bag_mcap(p: pathlib.Path) -> pathlib.Path:
    """The storage file of bag directory ``p`` (the one its metadata names, else its only
    .mcap)."""
    if (p / 'metadata.yaml').is_file():
        try:
            return _read_metadata(p / 'metadata.yaml')[1]
        except BagError:
            pass  # a damaged metadata.yaml: the directory's .mcap
    mcaps = sorted(p.glob('*.mcap'))
    if len(mcaps) != 1:
        raise BagError(f'{p}: expected one .mcap file, found {len(mcaps)}')
    return mcaps[0]


def _chunk_at(buf, q: int, size: int) -> tuple[int, _Chunk] | None:
    """(end, chunk) of the chunk record at ``q`` by its own fields (not its length prefix,
    which may be the damaged field) if its content verifies, CRC required; else None."""
    if q + 9 + 40 > size:
        return None
    (clen,) = struct.unpack_from('<I', buf, q + 9 + 28)
    if clen > 4 or q + 41 + clen + 8 > size or \
            bytes(buf[q + 41:q + 41 + clen]).decode(errors='replace') not in _COMPRESSIONS:
        return None
    (rlen,) = struct.unpack_from('<Q', buf, q + 41 + clen)
    end = q + 41 + clen + 8 + rlen
    if end > size or not struct.unpack_from('<I', buf, q + 9 + 24)[0]:
        return None
    try:
        return end, _decode_chunk(buf[q + 9:end])
    except _Corrupt:
        return None


def _next_chunk(buf, start: int, stop: int, size: int) -> int | None:
    """Offset of the first intact chunk that starts in ``start..stop`` (resync after
    damage)."""
    q = start
    while True:
        q = buf.find(b'\x06', q, stop)
        if q < 0:
            return None
        if _chunk_at(buf, q, size):
            return q
        q += 1


def _summary_of(buf, size: int) -> Summary | None:
    """The summary of a finalized file, if its footer is there and its CRC verifies."""
    if size < 8 + _TAIL or bytes(buf[size - len(MAGIC):size]) != MAGIC:
        return None
    f = size - _TAIL
    if buf[f] != OP_FOOTER:
        return None
    start, _, crc = struct.unpack_from('<QQI', buf, f + 9)
    if not crc or not 8 <= start <= f:
        return None
    if zlib.crc32(bytes(buf[f:f + _FOOTER - 4]), zlib.crc32(buf[start:f])) != crc:
        return None
    try:
        return _parse_summary(buf, start, f)
    except _Corrupt:
        return None


def _data_record(op: int, buf, a: int, b: int, size: int):
    """A record outside chunks, checked: its fields must fill it exactly (a damaged length
    or opcode is found here, and the scan resyncs); Schema/Channel/Message are returned."""
    c = _Cur(buf, a, b)
    rec = True
    if op == OP_HEADER:
        c.string()
        c.string()
    elif op == OP_SCHEMA:
        rec = _schema(c)
    elif op == OP_CHANNEL:
        rec = _channel(c)
    elif op == OP_MESSAGE:
        rec = _message(c)
    elif op == OP_MESSAGE_INDEX:
        c.u16()
        sub = c.sub()
        if (sub.end - sub.i) % 16:
            raise _Corrupt('a message index whose entries are not 16 bytes each')
    elif op == OP_METADATA:
        c.string()
        c.str_map()
    elif op == OP_ATTACHMENT:
        c.u64()
        c.u64()
        c.string()
        c.string()
        c.raw(c.u64())
        c.u32()
    elif op == OP_DATA_END:
        c.u32()
    elif op == OP_FOOTER:
        if b != size - len(MAGIC):
            raise _Corrupt('a footer before the end of the file')
        c.raw(20)
    else:
        raise _Corrupt(f'a record of opcode {op:#04x}, which has no place in a data section')
    if c.i != c.end:
        raise _Corrupt(f'{c.end - c.i} bytes more than its fields')
    return rec


def _salvage(f: pathlib.Path) -> dict:
    """Scan an MCAP file record by record; keep every chunk that verifies (CRC), skip a
    corrupt one, resync on the next intact chunk after unreadable bytes."""
    size = f.stat().st_size
    with open(f, 'rb') as fh:
        buf = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ) if size else b''
    try:
        summary = _summary_of(buf, size)
        schemas: dict[int, Schema] = dict(summary.schemas) if summary else {}
        channels: dict[int, Channel] = dict(summary.channels) if summary else {}
        loose: list = []  # records outside chunks: trusted only in a file without chunks
        messages: list[Message] = []
        groups: list[int] = []  # where the messages of each intact chunk start
        good, bad, problems = 0, [], []
        dropped, data_end, stopped = 0, None, 'end of file'
        compression = ''
        if bytes(buf[:len(MAGIC)]) != MAGIC:
            problems.append('no MCAP magic at the start')
        pos = len(MAGIC)
        while pos < size:
            op = buf[pos]
            n = struct.unpack_from('<Q', buf, pos + 1)[0] if size - pos >= 9 else size
            end = pos + 9 + n
            why = None
            if end > size and op == OP_CHUNK:
                got = _chunk_at(buf, pos, size)
                end = got[0] if got else end  # intact: its length prefix is the damage
            if end > size:
                why = (f'a truncated record at offset {pos} (opcode {op:#04x}: {size - pos} of '
                       f'{9 + n} bytes)')
            elif op != OP_CHUNK:
                try:
                    rec = _data_record(op, buf, pos + 9, end, size)
                except _Corrupt as exc:
                    why = f'unreadable record at offset {pos} ({exc})'
            if why is not None:
                nxt = _next_chunk(buf, pos + 1, size, size)
                if nxt is None:
                    dropped += size - pos
                    stopped = why
                    break
                problems.append(f'{why}: skipped {nxt - pos} bytes to the intact chunk at '
                                f'offset {nxt}')
                dropped += nxt - pos
                pos = nxt
                continue
            if op == OP_CHUNK:
                try:
                    ch = _decode_chunk(buf[pos + 9:end], exact=True)
                except _Corrupt as exc:
                    got = _chunk_at(buf, pos, size)
                    if got is not None:  # intact but for its length prefix
                        problems.append(f'chunk at offset {pos}: its length field is '
                                        f'damaged ({n} bytes, its fields fill '
                                        f'{got[0] - pos - 9}); recovered by its fields')
                        end, ch = got
                    else:
                        ch = None
                        why = str(exc)
                if ch is None:
                    bad.append(pos)
                    problems.append(f'chunk at offset {pos} ({end - pos} bytes): {why}')
                    # Its length may be the damaged field: go on at the next intact chunk
                    # (what lies between, message indexes, is rebuilt anyway).
                    nxt = _next_chunk(buf, pos + 1, size, size)
                    dropped += min(end, size if nxt is None else nxt) - pos
                    if nxt is None:
                        stopped = f'no intact chunk after the corrupt chunk at offset {pos}'
                        break
                    pos = nxt
                    continue
                good += 1
                compression = compression or ch.compression
                groups.append(len(messages))
                for r in ch.records:
                    if isinstance(r, Message):
                        messages.append(r)
                    elif isinstance(r, Schema):
                        schemas[r.id] = r
                    else:
                        channels[r.id] = r
            elif op in (OP_DATA_END, OP_FOOTER):
                data_end = pos
                stopped = f'the data-end record at offset {pos}: every data record was read'
                break
            elif rec is not True:
                loose.append(rec)
            pos = end
        if data_end is not None and buf[data_end] == OP_DATA_END:
            crc = struct.unpack_from('<I', buf, data_end + 9)[0]
            data_ok = bool(crc) and zlib.crc32(buf[:data_end]) == crc
        else:
            data_ok = False
        n_loose = sum(isinstance(r, Message) for r in loose)
        if not good and not bad and (data_ok or not problems):
            groups = [0]
            for r in loose:  # an unchunked file: its records outside chunks are its data
                if isinstance(r, Message):
                    messages.append(r)
                elif isinstance(r, Schema):
                    schemas.setdefault(r.id, r)
                else:
                    channels.setdefault(r.id, r)
            n_loose = 0
    finally:
        if isinstance(buf, mmap.mmap):
            buf.close()
    return {'schemas': schemas, 'channels': channels, 'messages': messages,
            'groups': groups, 'good': good,
            'bad': bad, 'dropped': dropped, 'problems': problems, 'stopped': stopped,
            'summary': summary is not None, 'loose_dropped': n_loose,
            'compression': 'zstd' if compression in ('zstd', 'lz4') else 'none'}


def _keep_aside(f: pathlib.Path) -> pathlib.Path:
    k, dst = 0, f.with_name(f.name + '.damaged')
    while dst.exists():
        k += 1
        dst = f.with_name(f'{f.name}.damaged.{k}')
    f.replace(dst)
    return dst


def repair(path) -> dict:
    """Make bag directory ``path`` readable: a healthy bag is left untouched; a bag whose
    MCAP verifies but whose metadata.yaml is missing or wrong gets a new metadata.yaml;
    otherwise every intact chunk is recovered into a new file (the damaged one is kept as
    ``*.damaged``). Returns what was recovered and what was dropped."""
    p = pathlib.Path(path)
    if not p.is_dir():
        raise BagError(f'{p}: not a bag directory')
    f = _bag_mcap(p)
    base = {'bag': str(p), 'file': f.name}
    try:
        with warnings.catch_warnings():
            warnings.simplefilter('ignore', BagWarning)
            r = BagReader(f, verify='deep')
    except BagError as exc:
        damage = str(exc).split('; `anc bag repair')[0]
    else:
        with r:
            problem = None
            if not (p / 'metadata.yaml').is_file():
                problem = 'no metadata.yaml'
            else:
                try:
                    with warnings.catch_warnings():
                        warnings.simplefilter('ignore', BagWarning)
                        BagReader(p, verify='read').close()
                except BagError as exc:
                    problem = str(exc)
            counts = {'recovered_messages': r.message_count,
                      'recovered_chunks': len(r.chunk_indexes), 'dropped_chunks': 0,
                      'dropped_bytes': 0, 'topics': {t.name: t.count
                                                     for t in r.topics.values()}}
            if problem is None:
                return {**base, 'healthy': True, 'changed': [], **counts,
                        'verified': r.integrity,
                        'action': 'none: the bag is healthy; nothing was changed'}
            comp = {'zstd': 'zstd', 'lz4': 'lz4'}.get(
                r.chunk_indexes[0].compression if r.chunk_indexes else '', 'none')
            info = bag_info_dict(p, r.topics.values(), r.start if r.message_count else 0,
                                 r.end if r.message_count else 0, comp, f.name)
        old = p / 'metadata.yaml'
        aside = _keep_aside(old) if old.exists() else None
        write_metadata(p, info)
        BagReader(p, verify='read').close()
        return {**base, 'healthy': False, 'damage': problem, 'changed': ['metadata.yaml'],
                **counts, 'damaged_file': str(aside) if aside else None,
                'action': 'rewrote metadata.yaml from the MCAP (which verifies and is '
                          'unchanged)'}

    s = _salvage(f)
    known = {cid for cid, ch in s['channels'].items() if ch.schema_id in s['schemas']}
    keep = [m for m in s['messages'] if m.channel_id in known]
    if not keep and not known:
        raise BagError(f'{f}: nothing recoverable (no intact chunk; '
                       f'{"; ".join(s["problems"][:3]) or s["stopped"]}); the file is '
                       f'unchanged')
    damaged = _keep_aside(f)
    meta = p / 'metadata.yaml'
    if meta.exists():
        _keep_aside(meta)
    # One chunk per intact chunk recovered (never split or merged by size): the rebuilt
    # file has the chunks that were counted, as `anc bag info` counts them.
    w = BagWriter(p, compression=s['compression'], into_existing=True, file_name=f.name,
                  chunk_size=1 << 62)
    by_channel = {}
    for cid in sorted(known):
        ch = s['channels'][cid]
        sc = s['schemas'].get(ch.schema_id)
        try:
            qos = yaml.safe_load(ch.metadata.get('offered_qos_profiles', '') or '[]')
        except (yaml.YAMLError, RecursionError):
            qos = []
        by_channel[cid] = w.add_topic(
            ch.topic, sc.name, qos if isinstance(qos, list) else [],
            ch.metadata.get('topic_type_hash', ''),
            definition=sc.data.decode(errors='replace')).name
    bounds = [*s['groups'], len(s['messages'])]
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        for m in s['messages'][a:b]:
            if m.channel_id in known:
                w.write(by_channel[m.channel_id], m.data, m.log_time, m.publish_time,
                        m.sequence)
        w.close_chunk()
    w.close()
    with warnings.catch_warnings():
        warnings.simplefilter('ignore', BagWarning)
        with BagReader(p, verify='deep') as check:
            assert check.message_count == len(keep), (check.message_count, len(keep))
            chunks = len(check.chunk_indexes)
    return {**base, 'healthy': False, 'damage': damage, 'changed': [f.name, 'metadata.yaml'],
            'recovered_messages': len(keep), 'recovered_chunks': chunks,
            'intact_chunks_found': s['good'],
            'topics': {t.name: t.count for t in w.topics.values()},
            'dropped_chunks': len(s['bad']), 'dropped_chunk_offsets': s['bad'][:20],
            'dropped_bytes': s['dropped'],
            'dropped_messages': len(s['messages']) - len(keep) + s['loose_dropped'],
            'problems': s['problems'][:20], 'stopped_at': s['stopped'],
            'summary_intact': s['summary'], 'damaged_file': str(damaged),
            'action': f'rebuilt {f.name} from its intact chunks'}
