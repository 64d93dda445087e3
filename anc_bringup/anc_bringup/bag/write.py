"""Writing rosbag2 bags (MCAP storage, by the ``mcap`` package's ``Writer``): a directory
``NAME/`` with ``metadata.yaml`` (rosbag2 version 9) and ``NAME_0.mcap`` (profile ``ros2``,
``ros2msg`` schemas, ``cdr`` messages, rosbag2's channel metadata, CRCs everywhere).
``BagWriter`` closes the chunks itself (by size and by the span of their stamps), so that
a killed recorder loses only its open chunk.
"""

from __future__ import annotations

import contextlib
import os
import pathlib
import re
import shutil
import threading
from collections.abc import Iterable

import yaml
from mcap.writer import CompressionType, Writer

from .read import VERSION, BagError, Topic

DISTRO = 'jazzy'
LIBRARY = 'anc_bringup bag writer (mcap python)'
DELIMITER = '=' * 80
_PRIMITIVES = {'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16',
               'uint16', 'int32', 'uint32', 'int64', 'uint64', 'string', 'wstring'}
_FIELD_TYPE = re.compile(r'(?:^|\n)\s*([a-zA-Z0-9_/]+)(?:\[[^\]]*\])?\s+')
_BOUNDED = re.compile(r'^(w?string)<=\d+$')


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
    return sorted({t if '/' in t else f'{package}/{t}' for t in _FIELD_TYPE.findall(text)
                   if t not in _PRIMITIVES and not _BOUNDED.match(t)})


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

    p = profile
    return {'history': p.history.name.lower(), 'depth': int(p.depth),
            'reliability': p.reliability.name.lower(), 'durability': p.durability.name.lower(),
            'deadline': dur(p.deadline), 'lifespan': dur(p.lifespan),
            'liveliness': p.liveliness.name.lower(),
            'liveliness_lease_duration': dur(p.liveliness_lease_duration),
            'avoid_ros_namespace_conventions': bool(p.avoid_ros_namespace_conventions)}


def _yaml(obj) -> str:
    return yaml.safe_dump(obj, sort_keys=False, default_flow_style=False)


# -- writing ------------------------------------------------------------------------------
def _mcap_name(path: pathlib.Path) -> str:
    return f'{path.name}_0.mcap'


def bag_info_dict(path: pathlib.Path, topics: Iterable[Topic], start: int, end: int,
                  compression: str, file_name: str | None = None) -> dict:
    topics = list(topics)
    start = start if start is not None else 0
    duration = max(0, (end or start) - start)
    count = sum(t.count for t in topics)
    name = file_name or _mcap_name(path)
    span = {'duration': {'nanoseconds': duration},
            'starting_time': {'nanoseconds_since_epoch': start}}
    return {'version': VERSION, 'storage_identifier': 'mcap', **span, 'message_count': count,
            'topics_with_message_count': [
                {'topic_metadata': {'name': t.name, 'type': t.type, 'serialization_format': 'cdr',
                                    'offered_qos_profiles': _yaml(t.qos).strip(),
                                    'type_description_hash': t.type_hash},
                 'message_count': t.count} for t in topics],
            'compression_format': '', 'compression_mode': '', 'relative_file_paths': [name],
            'files': [{'path': name, 'starting_time': span['starting_time'],
                       'duration': span['duration'], 'message_count': count}],
            'custom_data': {'writer': LIBRARY, 'chunk_compression': compression},
            'ros_distro': DISTRO}


class _Syncer:
    """fsync off the writing thread, ``kick``s coalesced: what was written is in the OS
    already (a SIGKILL loses none of it); the fsync makes it survive a machine crash."""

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


# opcode, length, channel, sequence, log and publish time
_MESSAGE_OVERHEAD = 1 + 8 + 2 + 4 + 8 + 8


class BagWriter:
    """Writes one rosbag2 bag: ``add_topic`` before the topic's first ``write``; ``close``
    writes the summary and ``metadata.yaml``. The open chunk is closed (written, flushed to
    the OS, with ``fsync`` fsynced by a helper thread) when it holds ``chunk_size`` bytes,
    or before a message whose ``stamp`` (ns) would make its stamps span ``max_span_s``: a
    killed writer loses less than ``max_span_s`` of stamps."""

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
        self.start = self.end = None
        self.chunks = self._buffered = self._pending = 0  # chunks written; bytes, messages open
        self._lo = self._hi = None  # stamps in the open chunk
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
        self.start = log_time if self.start is None else min(self.start, log_time)
        self.end = log_time if self.end is None else max(self.end, log_time)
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
    """``path`` as a bag directory still to be made (BagError if it exists and is not an
    empty directory, or its parent cannot be written); nothing is created."""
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
    """A new bag at ``path``, all or nothing: a BagWriter on a hidden directory beside it,
    renamed to ``path`` when the block ends without an exception, else removed."""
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
