"""Fuzzing the bag reader and ``anc bag repair`` (hypothesis) on small bags (BagWriter, zstd
and uncompressed chunks): byte flips anywhere, bursts, truncation at every record boundary
and at random offsets, garbage records inserted at record boundaries or replacing a record,
damaged metadata.yaml.

Properties: reading either returns exactly the messages that were written (topic, type,
times, bytes, order) or raises ``bag.BagError`` whose message names the bag; never another
exception, never silently wrong data, never a hang (a hard alarm per example besides
hypothesis' deadline). Repair either raises ``BagError`` (leaving the file as it was) or
writes a bag that verifies and holds only messages that were written, in order, including
every message of every chunk the damage did not touch; after a truncation, exactly the
messages of the complete chunks.

About 200 examples in all by default (shared among the tests, a few seconds);
``ANC_FUZZ_EXAMPLES=N`` gives every test N examples, as in the other fuzz tests (``make
fuzz``: 2000 each, a few minutes here).
"""

from __future__ import annotations

import contextlib
import io
import os
import pathlib
import random
import signal
import struct
import tempfile
import warnings
from datetime import timedelta

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.data_stream import ReadDataStream
from mcap.records import Chunk, Message
from mcap.stream_reader import breakup_chunk

from anc_bringup import bag

PER_TEST = os.environ.get('ANC_FUZZ_EXAMPLES')  # a campaign: this many per test
TOTAL = 200  # the normal run: this many in all, shared as _settings says
HANG_S = 30.0  # a hard limit per example: a hang fails, it does not block the run
COMPRESSIONS = ('zstd', 'none')
TOPICS = (('/a', 'std_msgs/msg/String', 'string data'),
          ('/b', 'sensor_msgs/msg/Image', 'uint32 height\nuint32 width\nuint8[] data'),
          ('/c', 'std_msgs/msg/Empty', ''))


def _settings(share: float):
    n = int(PER_TEST) if PER_TEST else max(5, round(TOTAL * share))
    return settings(max_examples=n, deadline=timedelta(seconds=10),
                    database=None, suppress_health_check=[HealthCheck.too_slow,
                                                          HealthCheck.data_too_large])


class Hang(BaseException):  # noqa: N818  (BaseException: no `except Exception` swallows it)
    pass


@contextlib.contextmanager
def no_hang(seconds: float = HANG_S):
    def alarm(signum, frame):
        raise Hang(f'no result after {seconds} s')

    old = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, old)


class Sample:
    """A small bag and what is known about it: the messages written, its records, its
    chunks (byte ranges) and the messages in each."""

    def __init__(self, root: pathlib.Path, compression: str):
        self.dir = root / f'fz_{compression}'
        rng = random.Random(7)
        w = bag.BagWriter(self.dir, compression=compression, chunk_size=1200)
        for name, type_name, definition in TOPICS:
            w.add_topic(name, type_name, [{'reliability': 'reliable', 'depth': 10}],
                        'RIHS01_' + '0' * 64, definition=definition)
        self.expected = []
        for i in range(90):
            name, type_name, _ = TOPICS[i % 3 if i % 5 else 1]
            n = rng.choice((0, 1, 7, 40, 120, 300))
            data = bytes(rng.randrange(4) for _ in range(n))  # compressible, not constant
            log = 1_700_000_000_000_000_000 + i * 16_000_000
            w.write(name, data, log, log + 5, sequence=i)
            self.expected.append((name, type_name, log, log + 5, data))
        w.close()
        self.file = self.dir / f'{self.dir.name}_0.mcap'
        self.bytes = self.file.read_bytes()
        self.meta = (self.dir / 'metadata.yaml').read_bytes()
        size = len(self.bytes)
        # Top-level records, framed by the mcap library's own data stream (and the chunks'
        # content by its own parser).
        self.records = []
        s = ReadDataStream(io.BytesIO(self.bytes[8:size - 8]))
        while s.count < size - 16:
            off = 8 + s.count
            op, n = s.read1(), s.read8()
            s.read(n)
            self.records.append((off, op, off + 9 + n))
        self.chunks, self.chunk_msgs = [], []
        index = {e[2]: k for k, e in enumerate(self.expected)}
        for off, op, end in self.records:
            if op == 6:
                ch = Chunk.read(ReadDataStream(io.BytesIO(self.bytes[off + 9:end])))
                self.chunks.append((off, end))
                self.chunk_msgs.append([index[r.log_time] for r in breakup_chunk(ch)
                                        if isinstance(r, Message)])
        (self.summary_start,) = struct.unpack_from('<Q', self.bytes, size - 37 + 9)
        assert len(self.chunks) >= 5 and sum(map(len, self.chunk_msgs)) == 90

    def damaged(self, tmp: pathlib.Path, data: bytes, meta: bytes | None = None) -> pathlib.Path:
        d = tmp / self.dir.name
        d.mkdir(parents=True)
        (d / self.file.name).write_bytes(data)
        (d / 'metadata.yaml').write_bytes(self.meta if meta is None else meta)
        return d

    def touched(self, spans: list[tuple[int, int]]) -> set[int]:
        """Chunks whose bytes overlap any damaged span [a, b)."""
        return {k for k, (s, e) in enumerate(self.chunks)
                for a, b in spans if a < e and b > s}


@pytest.fixture(scope='module')
def samples(tmp_path_factory):
    root = tmp_path_factory.mktemp('fuzz')
    return {c: Sample(root, c) for c in COMPRESSIONS}


def _read(d: pathlib.Path, verify: str, topics=None):
    with warnings.catch_warnings():
        warnings.simplefilter('ignore', bag.BagWarning)
        with bag.BagReader(d, verify=verify) as r:
            return [(m.topic, m.type, m.log_time, m.publish_time, m.data)
                    for m in r.messages(topics)]


def check_read(d: pathlib.Path, s: Sample) -> bool:
    """Correct messages or a BagError naming the bag, in every verification mode, for all
    topics and for one. True when every read succeeded."""
    ok = True
    with no_hang():
        for verify in ('file', 'read'):
            for topics in (None, ['/b']):
                try:
                    got = _read(d, verify, topics)
                except bag.BagError as exc:
                    assert str(d) in str(exc), str(exc)
                    ok = False
                    continue
                want = [m for m in s.expected if topics is None or m[0] in topics]
                assert got == want, f'silently wrong data ({verify}, {topics})'
    return ok


def _subsequence(got: list, want: list) -> bool:
    it = iter(want)
    return all(any(g == w for w in it) for g in got)


def check_repair(d: pathlib.Path, s: Sample, touched: set[int] | None,
                 summary_touched: bool = True) -> list | None:
    """Repair: a BagError (the file unchanged) or a verifying bag holding only written
    messages, in order, with every message of every untouched chunk. Returns them."""
    before = sorted(p.name for p in d.iterdir())
    data = (d / s.file.name).read_bytes()
    with no_hang():
        try:
            rep = bag.repair(d)
        except bag.BagError as exc:
            assert str(d) in str(exc), str(exc)
            assert sorted(p.name for p in d.iterdir()) == before
            assert (d / s.file.name).read_bytes() == data
            return None
        got = _read(d, 'deep')
    assert _subsequence(got, s.expected), 'repair recovered data that was never written'
    assert rep['recovered_messages'] == len(got)
    if rep['healthy']:
        assert got == s.expected and (d / s.file.name).read_bytes() == data
    # The channel definitions are in the first chunk, and in the summary.
    if touched is not None and (0 not in touched or not summary_touched):
        need = [s.expected[i] for k, msgs in enumerate(s.chunk_msgs) if k not in touched
                for i in msgs]
        assert _subsequence(need, got), (f'untouched chunks lost: {rep}', touched)
    return got


# -- byte flips ---------------------------------------------------------------------------
@st.composite
def flips(draw, size: int):
    k = draw(st.integers(1, 50))
    return draw(st.lists(st.tuples(st.integers(0, size - 1), st.integers(1, 255)),
                         min_size=1, max_size=k))


def _flip(data: bytes, changes) -> bytes:
    b = bytearray(data)
    for pos, mask in changes:
        b[pos] ^= mask
    return bytes(b)


@_settings(0.25)
@given(comp=st.sampled_from(COMPRESSIONS), data=st.data())
def test_byte_flips_anywhere_are_detected_or_harmless(samples, comp, data):
    s = samples[comp]
    changes = data.draw(flips(len(s.bytes)))
    with tempfile.TemporaryDirectory() as tmp:
        d = s.damaged(pathlib.Path(tmp), _flip(s.bytes, changes))
        check_read(d, s)


@_settings(0.15)
@given(comp=st.sampled_from(COMPRESSIONS), data=st.data())
def test_a_burst_in_one_chunk_is_refused_naming_the_chunk_and_repaired(samples, comp, data):
    s = samples[comp]
    k = data.draw(st.integers(0, len(s.chunks) - 1))
    a, e = s.chunks[k]
    start = data.draw(st.integers(a, e - 1))
    n = data.draw(st.integers(1, min(50, e - start)))
    noise = data.draw(st.binary(min_size=n, max_size=n))
    raw = s.bytes[:start] + bytes(x ^ y for x, y in zip(s.bytes[start:start + n], noise,
                                                         strict=True)) + s.bytes[start + n:]
    if raw == s.bytes:
        return
    with tempfile.TemporaryDirectory() as tmp:
        d = s.damaged(pathlib.Path(tmp), raw)
        with pytest.raises(bag.BagError) as exc, no_hang():
            _read(d, 'file')
        text = str(exc.value)
        assert f'chunk {k} of {len(s.chunks)} (offset {a},' in text and 'anc bag repair' in \
            text, text
        got = check_repair(d, s, {k}, summary_touched=False)
        assert got is not None
        # exactly the other chunks (the damaged one may survive if only its unchecked
        # header times were hit, which do not change a message)
        others = [s.expected[i] for j, m in enumerate(s.chunk_msgs) if j != k for i in m]
        assert got in (others, s.expected)


@_settings(0.15)
@given(comp=st.sampled_from(COMPRESSIONS), data=st.data())
def test_repair_after_byte_flips_recovers_every_untouched_chunk(samples, comp, data):
    s = samples[comp]
    changes = data.draw(flips(len(s.bytes)))
    raw = _flip(s.bytes, changes)
    touched = s.touched([(p, p + 1) for p, _ in changes])
    in_summary = any(p >= s.summary_start - 13 for p, _ in changes)
    with tempfile.TemporaryDirectory() as tmp:
        d = s.damaged(pathlib.Path(tmp), raw)
        check_repair(d, s, touched, in_summary)


# -- truncation ---------------------------------------------------------------------------
def _complete(s: Sample, cut: int) -> list:
    return [s.expected[i] for (a, e), m in zip(s.chunks, s.chunk_msgs, strict=True)
            if e <= cut for i in m]


@pytest.mark.parametrize('comp', COMPRESSIONS)
def test_truncation_at_every_record_boundary(samples, comp, tmp_path):
    """Every boundary between records, and one byte either side: refused (no footer), and
    repair recovers exactly the messages of the complete chunks."""
    s = samples[comp]
    cuts = sorted({c + dx for off, _, end in s.records for c in (off, end) for dx in (-1, 0, 1)
                   if 0 < c + dx < len(s.bytes)} | {len(s.bytes) - k for k in range(1, 61)})
    for cut in cuts:
        d = s.damaged(tmp_path / str(cut), s.bytes[:cut])
        with pytest.raises(bag.BagError, match='anc bag repair'), no_hang():
            _read(d, 'read')
        want = _complete(s, cut)
        got = check_repair(d, s, None)
        if got is None:
            assert not want, cut
        else:
            assert got == want, cut


@_settings(0.1)
@given(comp=st.sampled_from(COMPRESSIONS), data=st.data())
def test_truncation_at_random_offsets(samples, comp, data):
    s = samples[comp]
    cut = data.draw(st.integers(0, len(s.bytes) - 1))
    with tempfile.TemporaryDirectory() as tmp:
        d = s.damaged(pathlib.Path(tmp), s.bytes[:cut])
        assert not check_read(d, s)
        got = check_repair(d, s, None)
        assert (got or []) == _complete(s, cut)


# -- garbage records ----------------------------------------------------------------------
@st.composite
def garbage_record(draw):
    op = draw(st.integers(0, 255))
    body = draw(st.binary(max_size=80))
    length = draw(st.one_of(st.just(len(body)), st.integers(0, 2 ** 64 - 1)))
    return bytes([op]) + struct.pack('<Q', length) + body, length == len(body)


@_settings(0.15)
@given(comp=st.sampled_from(COMPRESSIONS), data=st.data())
def test_garbage_records_inserted_at_a_record_boundary(samples, comp, data):
    s = samples[comp]
    at = data.draw(st.sampled_from([off for off, _, _ in s.records] + [s.records[-1][2]]))
    rec, framed = data.draw(garbage_record())
    raw = s.bytes[:at] + rec + s.bytes[at:]
    with tempfile.TemporaryDirectory() as tmp:
        d = s.damaged(pathlib.Path(tmp), raw)
        check_read(d, s)
        got = check_repair(d, s, set() if framed else None)
        if framed and at < s.summary_start:
            assert got == s.expected  # a well-framed stray record costs nothing


@_settings(0.1)
@given(comp=st.sampled_from(COMPRESSIONS), data=st.data())
def test_a_record_replaced_by_garbage(samples, comp, data):
    s = samples[comp]
    off, _, end = data.draw(st.sampled_from(s.records))
    keep_prefix = data.draw(st.booleans())  # keep opcode and length, garbage body
    start = off + 9 if keep_prefix else off
    noise = data.draw(st.binary(min_size=end - start, max_size=end - start))
    raw = s.bytes[:start] + noise + s.bytes[end:]
    with tempfile.TemporaryDirectory() as tmp:
        d = s.damaged(pathlib.Path(tmp), raw)
        check_read(d, s)
        check_repair(d, s, s.touched([(start, end)]), start >= s.summary_start - 13)


# -- metadata.yaml ------------------------------------------------------------------------
@_settings(0.1)
@given(comp=st.sampled_from(COMPRESSIONS), data=st.data())
def test_damaged_metadata_yaml(samples, comp, data):
    s = samples[comp]
    how = data.draw(st.sampled_from(('flip', 'truncate', 'missing')))
    if how == 'flip':
        meta = _flip(s.meta, data.draw(flips(len(s.meta))))
    elif how == 'truncate':
        meta = s.meta[:data.draw(st.integers(0, len(s.meta) - 1))]
    with tempfile.TemporaryDirectory() as tmp:
        d = s.damaged(pathlib.Path(tmp), s.bytes, b'' if how == 'missing' else meta)
        if how == 'missing':
            (d / 'metadata.yaml').unlink()
        check_read(d, s)
        got = check_repair(d, s, set())
        assert got == s.expected  # the MCAP is intact: nothing is lost
        assert (d / s.file.name).read_bytes() == s.bytes  # and it was not rewritten


def test_the_fuzzed_bags_are_what_the_properties_assume(samples, tmp_path):
    for s in samples.values():
        assert _read(s.dir, 'deep') == s.expected
        ops = {op for _, op, _ in s.records}
        assert {1, 6, 7, 12, 15} <= ops  # header, chunks, message indexes, metadata, end
        d = s.damaged(tmp_path / s.dir.name, s.bytes)
        rep = bag.repair(d)
        assert rep['healthy'] and rep['changed'] == []
        assert sorted(p.name for p in d.iterdir()) == sorted(['metadata.yaml', s.file.name])
