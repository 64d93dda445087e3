"""rosbag2 bags with MCAP storage, written and read with the ``mcap`` package.

A bag is a directory ``NAME/`` holding ``metadata.yaml`` (rosbag2 format version 9) and
``NAME_0.mcap``: profile ``ros2``, one schema per message type (``pkg/msg/Type``, encoding
``ros2msg``, the complete definition text as rosbag2 concatenates it), message encoding
``cdr``, channel metadata ``offered_qos_profiles`` (YAML) and ``topic_type_hash``, a
``rosbag2`` metadata record with the serialized bag information, chunked with statistics
and summary, optionally zstd-compressed chunks.

``repair`` rebuilds a bag whose recorder died (no summary, truncated last chunk): every
complete chunk is recovered, the damaged file is kept beside it as ``*.damaged``.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import re
from collections.abc import Iterable, Iterator

import yaml
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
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
    """A missing, malformed, truncated or unfinalized bag; the message says which."""


# -- message definitions ------------------------------------------------------------------
def _share_dir(package: str) -> pathlib.Path:
    for prefix in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        if prefix and (p := pathlib.Path(prefix, 'share', package)).is_dir():
            return p
    raise BagError(f'message package {package!r} not found under AMENT_PREFIX_PATH')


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
                  compression: str) -> dict:
    topics = list(topics)
    start = start if start is not None else 0
    duration = max(0, (end or start) - start)
    count = sum(t.count for t in topics)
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
        'relative_file_paths': [_mcap_name(path)],
        'files': [{'path': _mcap_name(path),
                   'starting_time': {'nanoseconds_since_epoch': start},
                   'duration': {'nanoseconds': duration}, 'message_count': count}],
        'custom_data': {'writer': LIBRARY, 'chunk_compression': compression},
        'ros_distro': DISTRO,
    }


class BagWriter:
    """Writes one rosbag2 bag. ``add_topic`` before the topic's first ``write``; ``close``
    writes the summary, the ``rosbag2`` metadata record and ``metadata.yaml``."""

    def __init__(self, path, compression: str = 'zstd', chunk_size: int = 256 * 1024,
                 into_existing: bool = False):
        self.path = pathlib.Path(path)
        if compression not in ('none', 'zstd'):
            raise BagError(f'compression must be none or zstd, got {compression!r}')
        if (self.path / _mcap_name(self.path)).exists() or (
                not into_existing and self.path.exists()
                and (not self.path.is_dir() or any(self.path.iterdir()))):
            raise BagError(f'{self.path} exists and is not an empty directory; choose a new '
                           f'bag name (nothing was overwritten)')
        self.path.mkdir(parents=True, exist_ok=True)
        self.compression = compression
        self.file = open(self.path / _mcap_name(self.path), 'wb')  # noqa: SIM115
        self.mcap = Writer(self.file, chunk_size=int(chunk_size),
                           compression=(CompressionType.ZSTD if compression == 'zstd'
                                        else CompressionType.NONE))
        self.mcap.start(profile='ros2', library=LIBRARY)
        self.schemas: dict[str, int] = {}
        self.topics: dict[str, Topic] = {}
        self.start: int | None = None
        self.end: int | None = None
        self.closed = False

    def add_topic(self, name: str, type_name: str, qos: list[dict] | None = None,
                  type_hash: str = '', definition: str | None = None) -> Topic:
        if name in self.topics:
            return self.topics[name]
        if type_name not in self.schemas:
            text = message_definition(type_name) if definition is None else definition
            self.schemas[type_name] = self.mcap.register_schema(
                name=type_name, encoding='ros2msg', data=text.encode())
        t = Topic(name, type_name, list(qos or []), type_hash)
        t.channel_id = self.mcap.register_channel(
            topic=name, message_encoding='cdr', schema_id=self.schemas[type_name],
            metadata={'offered_qos_profiles': _yaml(t.qos).strip(),
                      'topic_type_hash': type_hash})
        self.topics[name] = t
        return t

    def write(self, topic: str, data: bytes, log_time: int, publish_time: int | None = None,
              sequence: int = 0):
        t = self.topics[topic]
        self.mcap.add_message(t.channel_id, int(log_time), bytes(data),
                              int(log_time if publish_time is None else publish_time),
                              sequence)
        t.count += 1
        self.start = log_time if self.start is None else min(self.start, log_time)
        self.end = log_time if self.end is None else max(self.end, log_time)

    def flush(self):
        """Push what is buffered in Python to the OS (complete chunks survive a SIGKILL)."""
        self.file.flush()

    def info(self) -> dict:
        return bag_info_dict(self.path, self.topics.values(), self.start, self.end,
                             self.compression)

    def close(self) -> dict:
        if self.closed:
            return self.info()
        info = self.info()
        self.mcap.add_metadata('rosbag2', {'serialized_metadata': _yaml(info),
                                           'ROS_DISTRO': DISTRO})
        self.mcap.finish()
        self.file.close()
        write_metadata(self.path, info)
        self.closed = True
        return info


def write_metadata(path: pathlib.Path, info: dict):
    tmp = path / 'metadata.yaml.tmp'
    tmp.write_text(_yaml({'rosbag2_bagfile_information': info}))
    tmp.replace(path / 'metadata.yaml')


# -- reading ------------------------------------------------------------------------------
def _locate(path) -> tuple[pathlib.Path, pathlib.Path | None]:
    """(mcap file, bag directory or None) for a bag directory or a bare .mcap file."""
    p = pathlib.Path(path)
    if p.is_file():
        return p, None
    if not p.is_dir():
        raise BagError(f'{p}: no such bag (directory or .mcap file)')
    meta = p / 'metadata.yaml'
    if meta.is_file():
        try:
            doc = yaml.safe_load(meta.read_text())
            info = doc['rosbag2_bagfile_information']
            files = info['relative_file_paths']
        except (yaml.YAMLError, KeyError, TypeError) as exc:
            raise BagError(f'{meta}: not a rosbag2 metadata file ({exc!r})') from None
        if info.get('storage_identifier') != 'mcap':
            raise BagError(f'{meta}: storage {info.get("storage_identifier")!r} is not mcap')
        if len(files) != 1:
            raise BagError(f'{meta}: {len(files)} storage files; only single-file bags are '
                           f'supported')
        f = p / files[0]
        if not f.is_file():
            raise BagError(f'{meta} names {files[0]}, which is missing')
        return f, p
    mcaps = sorted(p.glob('*.mcap'))
    if mcaps:
        raise BagError(f'{p}: no metadata.yaml (the recorder did not finish); run '
                       f'`anc bag repair {p}`')
    raise BagError(f'{p}: not a bag (no metadata.yaml, no .mcap)')


@dataclasses.dataclass
class BagMessage:
    topic: str
    type: str
    log_time: int
    publish_time: int
    data: bytes


class BagReader:
    """Reads a finalized bag (directory or bare .mcap)."""

    def __init__(self, path):
        self.file, self.dir = _locate(path)
        self._fh = open(self.file, 'rb')  # noqa: SIM115
        try:
            self.reader = make_reader(self._fh)
            header = self.reader.get_header()
            summary = self.reader.get_summary()
        except (McapError, EOFError, ValueError, OSError) as exc:
            self._fh.close()
            raise BagError(f'{self.file}: not a readable MCAP file ({type(exc).__name__}: '
                           f'{exc}); if the recorder was killed, run `anc bag repair`') from None
        if summary is None or summary.statistics is None:
            self._fh.close()
            raise BagError(f'{self.file}: no summary section (recording was interrupted); '
                           f'run `anc bag repair {self.dir or self.file}`')
        if header.profile != 'ros2':
            self._fh.close()
            raise BagError(f'{self.file}: MCAP profile {header.profile!r}, expected ros2')
        self.summary = summary
        self.topics: dict[str, Topic] = {}
        stats = summary.statistics.channel_message_counts
        for cid, ch in summary.channels.items():
            sc = summary.schemas.get(ch.schema_id)
            qos = yaml.safe_load(ch.metadata.get('offered_qos_profiles', '') or '[]') or []
            self.topics[ch.topic] = Topic(ch.topic, sc.name if sc else '', qos,
                                          ch.metadata.get('topic_type_hash', ''),
                                          int(stats.get(cid, 0)), cid)
        st = summary.statistics
        self.start, self.end = st.message_start_time, st.message_end_time
        self.message_count = st.message_count

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[BagMessage]:
        topics = list(topics) if topics is not None else None
        try:
            for schema, channel, msg in self.reader.iter_messages(topics=topics):
                yield BagMessage(channel.topic, schema.name if schema else '', msg.log_time,
                                 msg.publish_time, msg.data)
        except Exception as exc:  # noqa: BLE001  (zstd, struct, mcap: all mean corrupt data)
            raise BagError(f'{self.file}: corrupt data ({type(exc).__name__}: {exc})') from None

    def definitions(self) -> dict[str, str]:
        return {s.name: s.data.decode() for s in self.summary.schemas.values()}

    def close(self):
        self._fh.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def info_text(path) -> str:
    """Topics, types, counts and duration, like ``ros2 bag info``."""
    with BagReader(path) as r:
        dur = (r.end - r.start) / 1e9 if r.message_count else 0.0
        size = r.file.stat().st_size
        lines = [f'Files:             {r.file.name}',
                 f'Bag size:          {size / 1024:.1f} KiB',
                 'Storage id:        mcap',
                 f'Duration:          {dur:.3f} s',
                 f'Start:             {r.start / 1e9:.9f}',
                 f'End:               {r.end / 1e9:.9f}',
                 f'Messages:          {r.message_count}',
                 f'Chunks:            {len(r.summary.chunk_indexes)}']
        for i, t in enumerate(sorted(r.topics.values(), key=lambda t: t.name)):
            head = 'Topic information: ' if i == 0 else ' ' * 19
            lines.append(f'{head}Topic: {t.name} | Type: {t.type} | Count: {t.count} | '
                         f'Serialization Format: cdr')
    return '\n'.join(lines)


# -- repair -------------------------------------------------------------------------------
def repair(path) -> dict:
    """Recover every complete chunk of an interrupted recording and finalize the bag."""
    p = pathlib.Path(path)
    if p.is_dir():
        mcaps = sorted(f for f in p.glob('*.mcap'))
        if len(mcaps) != 1:
            raise BagError(f'{p}: expected one .mcap file, found {len(mcaps)}')
        f = mcaps[0]
    else:
        raise BagError(f'{p}: not a bag directory')
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    messages: list[Message] = []
    stopped = ''
    with open(f, 'rb') as fh:
        try:
            for rec in StreamReader(fh, validate_crcs=True).records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message):
                    messages.append(rec)
        except (McapError, EOFError, ValueError, OSError) as exc:
            stopped = f'{type(exc).__name__}: {exc}'
    if not channels:
        raise BagError(f'{f}: nothing recoverable (no complete chunk; {stopped or "empty"})')
    damaged = f.with_name(f.name + '.damaged')
    f.replace(damaged)
    meta = p / 'metadata.yaml'
    if meta.exists():
        meta.replace(p / 'metadata.yaml.damaged')
    w = BagWriter(p, compression='zstd', into_existing=True)
    by_channel = {}
    for cid, ch in channels.items():
        sc = schemas.get(ch.schema_id)
        if sc is None:
            continue
        qos = yaml.safe_load(ch.metadata.get('offered_qos_profiles', '') or '[]') or []
        by_channel[cid] = w.add_topic(ch.topic, sc.name, qos,
                                      ch.metadata.get('topic_type_hash', ''),
                                      definition=sc.data.decode()).name
    for m in messages:
        if m.channel_id in by_channel:
            w.write(by_channel[m.channel_id], m.data, m.log_time, m.publish_time, m.sequence)
    w.close()
    return {'bag': str(p), 'recovered_messages': sum(t.count for t in w.topics.values()),
            'topics': {t.name: t.count for t in w.topics.values()},
            'damaged_file': str(damaged), 'stopped_at': stopped or 'end of file'}

