"""``anc bag repair``: a bag made readable again, with what was recovered and dropped.

A healthy bag is left untouched; a wrong or missing ``metadata.yaml`` alone is rewritten;
otherwise every intact chunk is recovered into a new file and the damaged one kept as
``*.damaged``. The scan is ours (mcap stops at the first damage): it resyncs on the next
intact chunk; each record it finds is parsed by mcap and checked as the reader checks it.
"""

from __future__ import annotations

import mmap
import pathlib
import struct
import warnings

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, DataEnd, Footer, Message, Schema
from mcap.summary import Summary

from . import checks as mc
from .checks import crc_up_to
from .read import BagError, BagReader, BagWarning, channel_qos, read_metadata
from .write import BagWriter, bag_info_dict, write_metadata


def _bag_mcap(p: pathlib.Path) -> pathlib.Path:
    """The file bag directory ``p``'s metadata names, else its only .mcap."""
    if (p / 'metadata.yaml').is_file():
        try:
            return read_metadata(p / 'metadata.yaml')[1]
        except BagError:
            pass  # a damaged metadata.yaml: the directory's .mcap
    mcaps = sorted(p.glob('*.mcap'))
    if len(mcaps) != 1:
        raise BagError(f'{p}: expected one .mcap file, found {len(mcaps)}')
    return mcaps[0]


def _chunk(buf, start: int, end: int) -> tuple[str, list]:
    """(compression, records) of the chunk whose fields fill ``buf[start:end]``, checked."""
    w = mc.Window(buf, start, end)
    chunk = Chunk.read(ReadDataStream(w))
    if w.pos != end:
        raise mc.Corrupt(f'{end - w.pos} bytes more than its fields fill')
    return chunk.compression, mc.chunk_records(chunk)


def _chunk_at(buf, q: int, size: int) -> tuple[int, str, list] | None:
    """(end, compression, records) of the chunk record at ``q`` framed by its own fields
    (its length prefix may be the damage) if it verifies with a CRC, else None. A look at
    the compression's name, the data's length and the CRC refuses most candidates first."""
    if q + 9 + 40 > size:
        return None
    (clen,) = struct.unpack_from('<I', buf, q + 9 + 28)
    if clen > 4 or q + 41 + clen + 8 > size or \
            bytes(buf[q + 41:q + 41 + clen]).decode(errors='replace') not in mc.COMPRESSIONS:
        return None
    (rlen,) = struct.unpack_from('<Q', buf, q + 41 + clen)
    end = q + 41 + clen + 8 + rlen
    if end > size or not struct.unpack_from('<I', buf, q + 9 + 24)[0]:
        return None
    try:
        return end, *_chunk(buf, q + 9, end)
    except mc.PARSE_ERRORS:
        return None


def _next_chunk(buf, start: int, stop: int, size: int) -> int | None:
    """Offset of the first intact chunk that starts in ``start..stop`` (the resync)."""
    q = buf.find(b'\x06', start, stop)
    while q >= 0 and not _chunk_at(buf, q, size):
        q = buf.find(b'\x06', q + 1, stop)
    return None if q < 0 else q


def _summary_of(buf, size: int) -> Summary | None:
    """The summary of a finalized file, if its footer is there and its CRC verifies."""
    if size < len(mc.MAGIC) + mc.TAIL:
        return None
    try:
        footer, summary = mc.read_footer(buf, size, len(mc.MAGIC))
        return mc.parse_summary(summary) if footer.summary_crc else None
    except mc.PARSE_ERRORS:
        return None


def _salvage(f: pathlib.Path) -> dict:
    """Scan an MCAP file record by record: keep every chunk that verifies, skip a corrupt
    one, resync on the next intact chunk after unreadable bytes."""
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
        if bytes(buf[:len(mc.MAGIC)]) != mc.MAGIC:
            problems.append('no MCAP magic at the start')
        pos = len(mc.MAGIC)
        while pos < size:
            op, n, _ = mc.record_at(buf, pos, size) if size - pos >= 9 else (buf[pos], size, None)
            end = pos + 9 + n
            why = None
            if end > size and op == Opcode.CHUNK:
                got = _chunk_at(buf, pos, size)
                end = got[0] if got else end  # intact: its length prefix is the damage
            if end > size:
                why = (f'a truncated record at offset {pos} (opcode {op:#04x}: {size - pos} of '
                       f'{9 + n} bytes)')
            elif op != Opcode.CHUNK:
                try:
                    rec = mc.data_record(op, buf, pos, end, size)
                except mc.PARSE_ERRORS as exc:
                    why = f'unreadable record at offset {pos} ({mc.reason(exc)})'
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
            if op == Opcode.CHUNK:
                try:
                    comp, records = _chunk(buf, pos + 9, end)
                except mc.PARSE_ERRORS as exc:
                    got = _chunk_at(buf, pos, size)
                    if got is not None:  # intact but for its length prefix
                        problems.append(f'chunk at offset {pos}: its length field is '
                                        f'damaged ({n} bytes, its fields fill '
                                        f'{got[0] - pos - 9}); recovered by its fields')
                        end, comp, records = got
                    else:
                        records = None
                        why = mc.reason(exc)
                if records is None:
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
                compression = compression or comp
                groups.append(len(messages))
                for r in records:
                    if isinstance(r, Message):
                        messages.append(r)
                    else:
                        (schemas if isinstance(r, Schema) else channels)[r.id] = r
            elif isinstance(rec, DataEnd | Footer):
                data_end = pos
                stopped = f'the data-end record at offset {pos}: every data record was read'
                break
            elif isinstance(rec, Schema | Channel | Message):
                loose.append(rec)
            pos = end
        data_ok = data_end is not None and isinstance(rec, DataEnd) and \
            bool(rec.data_section_crc) and crc_up_to(buf, data_end) == rec.data_section_crc
        n_loose = sum(isinstance(r, Message) for r in loose)
        if not good and not bad and (data_ok or not problems):
            groups = [0]
            for r in loose:  # an unchunked file: its records outside chunks are its data
                if isinstance(r, Message):
                    messages.append(r)
                else:
                    (schemas if isinstance(r, Schema) else channels).setdefault(r.id, r)
            n_loose = 0
    finally:
        if isinstance(buf, mmap.mmap):
            buf.close()
    return {'schemas': schemas, 'channels': channels, 'messages': messages, 'groups': groups,
            'good': good, 'bad': bad, 'dropped': dropped, 'problems': problems,
            'stopped': stopped, 'summary': summary is not None, 'loose_dropped': n_loose,
            'compression': 'zstd' if compression in ('zstd', 'lz4') else 'none'}


def _keep_aside(f: pathlib.Path) -> pathlib.Path:
    k, dst = 0, f.with_name(f.name + '.damaged')
    while dst.exists():
        k += 1
        dst = f.with_name(f'{f.name}.damaged.{k}')
    f.replace(dst)
    return dst


def _quiet(path, verify: str) -> BagReader:
    with warnings.catch_warnings():
        warnings.simplefilter('ignore', BagWarning)
        return BagReader(path, verify=verify)


def repair(path) -> dict:
    """Make bag directory ``path`` readable (see the module); returns what was recovered and
    what was dropped."""
    p = pathlib.Path(path)
    if not p.is_dir():
        raise BagError(f'{p}: not a bag directory')
    f = _bag_mcap(p)
    base = {'bag': str(p), 'file': f.name}
    try:
        r = _quiet(f, 'deep')
    except BagError as exc:
        damage = str(exc).split('; `anc bag repair')[0]
    else:
        with r:
            problem = None
            if not (p / 'metadata.yaml').is_file():
                problem = 'no metadata.yaml'
            else:
                try:
                    _quiet(p, 'read').close()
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
        by_channel[cid] = w.add_topic(
            ch.topic, sc.name, channel_qos(ch), ch.metadata.get('topic_type_hash', ''),
            definition=sc.data.decode(errors='replace')).name
    bounds = [*s['groups'], len(s['messages'])]
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        for m in s['messages'][a:b]:
            if m.channel_id in known:
                w.write(by_channel[m.channel_id], m.data, m.log_time, m.publish_time,
                        m.sequence)
        w.close_chunk()
    w.close()
    with _quiet(p, 'deep') as check:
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
