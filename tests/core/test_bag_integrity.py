"""The bag reader's integrity checks, each alone: damage that only that check can see.

A chunk whose content is intact but whose stored CRC is wrong decompresses and parses
(nothing else fails), so only the chunk CRC check refuses it; a wrong data-section CRC in
the DataEnd record leaves every chunk readable, so only the check at open refuses it.
The field offsets come from the MCAP specification and the mcap library's summary."""

from __future__ import annotations

import struct

import pytest
from mcap.reader import make_reader

from anc_bringup import bag

TOPIC = ('/a', 'std_msgs/msg/String', 'string data')
FOOTER = 1 + 8 + 8 + 8 + 4  # opcode, length, summary start, summary offset start, CRC
MAGIC = 8


def _write(root, compression: str):
    d = root / f'b_{compression}'
    w = bag.BagWriter(d, compression=compression, chunk_size=600)
    w.add_topic(TOPIC[0], TOPIC[1], [{'reliability': 'reliable', 'depth': 10}],
                'RIHS01_' + '0' * 64, definition=TOPIC[2])
    msgs = []
    for i in range(40):
        data = bytes((i * 7 + j) % 5 for j in range(50))
        log = 1_700_000_000_000_000_000 + i * 16_000_000
        w.write(TOPIC[0], data, log, log, sequence=i)
        msgs.append((log, data))
    w.close()
    return d, d / f'{d.name}_0.mcap', msgs


def _read(d, verify):
    with bag.BagReader(d, verify=verify) as r:
        return [(m.log_time, m.data) for m in r.messages()]


@pytest.mark.parametrize('compression', ['none', 'zstd'])
def test_a_chunk_whose_stored_crc_is_wrong_is_refused_when_read(tmp_path, compression):
    d, f, msgs = _write(tmp_path, compression)
    assert _read(d, 'read') == msgs  # the intact bag reads back exactly
    with open(f, 'rb') as fh:
        chunks = sorted(make_reader(fh).get_summary().chunk_indexes,
                        key=lambda c: c.chunk_start_offset)
    assert len(chunks) >= 3
    k = len(chunks) // 2
    # Chunk record: opcode (1), length (8), start time (8), end time (8),
    # uncompressed size (8), then the uncompressed CRC (4)
    at = chunks[k].chunk_start_offset + 1 + 8 + 8 + 8 + 8
    data = bytearray(f.read_bytes())
    (stored,) = struct.unpack_from('<I', data, at)
    assert stored != 0  # the writer wrote one
    struct.pack_into('<I', data, at, stored ^ 0x00010000)
    f.write_bytes(bytes(data))
    with pytest.raises(bag.BagError, match='CRC mismatch') as exc:
        _read(d, 'read')  # checks each chunk as it is read, not the data section
    assert f'chunk {k} of {len(chunks)}' in str(exc.value), str(exc.value)


@pytest.mark.parametrize('compression', ['none', 'zstd'])
def test_a_wrong_data_section_crc_is_refused_at_open(tmp_path, compression):
    d, f, msgs = _write(tmp_path, compression)
    data = bytearray(f.read_bytes())
    foot = len(data) - MAGIC - FOOTER
    (summary_start,) = struct.unpack_from('<Q', data, foot + 9)
    de = summary_start - (1 + 8 + 4)  # DataEnd: opcode 0x0F, length 8, data section CRC
    assert data[de] == 0x0F and struct.unpack_from('<Q', data, de + 1)[0] == 4
    (stored,) = struct.unpack_from('<I', data, de + 9)
    assert stored != 0
    struct.pack_into('<I', data, de + 9, stored ^ 0x1)
    f.write_bytes(bytes(data))
    assert _read(d, 'read') == msgs  # every chunk is intact: only the data CRC is wrong
    with pytest.raises(bag.BagError, match='data section CRC mismatch'):
        with bag.BagReader(d, verify='file'):
            pass


def test_qos_durations_are_written_as_rosbag2_writes_them():
    """A finite duration is whole seconds and the nanoseconds left over (below 1e9);
    unset (0) and infinite are written 0 / 0, as rosbag2 writes them."""
    from rclpy.duration import Duration
    from rclpy.qos import QoSProfile

    q = bag.qos_dict(QoSProfile(depth=5, deadline=Duration(seconds=1, nanoseconds=500_000_000),
                                lifespan=Duration(seconds=3, nanoseconds=999_999_999)))
    assert q['depth'] == 5
    assert q['deadline'] == {'sec': 1, 'nsec': 500_000_000}
    assert q['lifespan'] == {'sec': 3, 'nsec': 999_999_999}
    assert q['liveliness_lease_duration'] == {'sec': 0, 'nsec': 0}


def test_bag_info_aligns_the_topic_lines_as_ros2_bag_info_does(tmp_path):
    """Every topic line's fields start in the column of the first one's."""
    d = tmp_path / 'two'
    w = bag.BagWriter(d)
    for name in ('/a', '/b', '/c'):
        w.add_topic(name, TOPIC[1], [], '', definition=TOPIC[2])
        w.write(name, b'\x00' * 8, 1_000, 1_000)
    w.close()
    lines = [ln for ln in bag.info_text(d).splitlines() if 'Topic: ' in ln]
    assert len(lines) == 3 and lines[0].startswith('Topic information: Topic: /a |')
    assert {ln.index('Topic: ') for ln in lines} == {len('Topic information: ')}


def test_repair_reports_the_bytes_it_dropped_as_the_corrupt_chunk_took(tmp_path):
    """A corrupt chunk in the middle: repair keeps every other chunk and reports as
    dropped exactly the bytes of the chunk record it skipped (its message indexes are
    rebuilt, not lost)."""
    d, f, msgs = _write(tmp_path, 'none')
    with open(f, 'rb') as fh:
        chunks = sorted(make_reader(fh).get_summary().chunk_indexes,
                        key=lambda c: c.chunk_start_offset)
    k = len(chunks) // 2
    data = bytearray(f.read_bytes())
    at = chunks[k].chunk_start_offset + 1 + 8 + 8 + 8 + 8  # its CRC
    data[at] ^= 0xFF
    f.write_bytes(bytes(data))
    rep = bag.repair(d)
    assert rep['dropped_chunks'] == 1
    assert rep['dropped_bytes'] == chunks[k].chunk_length
    assert rep['recovered_messages'] < len(msgs)


def test_repair_skips_unreadable_bytes_to_the_next_intact_chunk_and_counts_them(tmp_path):
    """Bytes that frame no record, between two chunks: repair resyncs on the next intact
    chunk, keeps every message, and reports as dropped exactly the bytes it skipped."""
    d, f, msgs = _write(tmp_path, 'none')
    with open(f, 'rb') as fh:
        chunks = sorted(make_reader(fh).get_summary().chunk_indexes,
                        key=lambda c: c.chunk_start_offset)
    at = chunks[1].chunk_start_offset
    junk = bytes([0x06]) + b'\xff' * 99  # a chunk opcode whose length runs past the file
    data = f.read_bytes()
    f.write_bytes(data[:at] + junk + data[at:])
    rep = bag.repair(d)
    assert rep['dropped_bytes'] == len(junk), rep
    said = f'a truncated record at offset {at} (opcode 0x06: {len(data) + len(junk) - at} ' \
        f'of {9 + 2 ** 64 - 1} bytes): skipped {len(junk)} bytes to the intact chunk at ' \
        f'offset {at + len(junk)}'
    assert said in rep['problems'], rep['problems']
    assert _read(d, 'file') == msgs


def test_repair_recovers_a_chunk_whose_length_field_runs_past_the_file(tmp_path):
    """Only a chunk's record length is damaged (it claims more than the file holds): its
    own fields still frame it, so repair recovers every message and drops no byte."""
    d, f, msgs = _write(tmp_path, 'none')
    with open(f, 'rb') as fh:
        chunks = sorted(make_reader(fh).get_summary().chunk_indexes,
                        key=lambda c: c.chunk_start_offset)
    data = bytearray(f.read_bytes())
    struct.pack_into('<Q', data, chunks[1].chunk_start_offset + 1, 2 ** 40)
    f.write_bytes(bytes(data))
    rep = bag.repair(d)
    assert rep['recovered_messages'] == len(msgs) and rep['dropped_bytes'] == 0, rep
    assert _read(d, 'file') == msgs


def test_a_message_definition_carries_every_dependency_as_rosbag2_concatenates_them():
    """The schema of a type holds its .msg text, then each type it uses (depth first, once)
    after a line of 80 '=' and 'MSG: pkg/Type'."""
    text = bag.message_definition('diagnostic_msgs/msg/DiagnosticArray')
    deps = [ln[5:] for ln in text.splitlines() if ln.startswith('MSG: ')]
    assert set(deps) == {'std_msgs/Header', 'builtin_interfaces/Time',
                         'diagnostic_msgs/DiagnosticStatus', 'diagnostic_msgs/KeyValue'}
    assert len(deps) == len(set(deps))
    assert text.count('\n' + '=' * 80 + '\nMSG: ') == len(deps)


@pytest.mark.parametrize('size', [6, 50])
def test_a_chunk_is_closed_at_the_first_message_that_fills_chunk_size(tmp_path, size):
    """Chunks after the first hold message records only; each is closed by the message
    that brings it to chunk_size bytes: its uncompressed size is at least chunk_size and
    less than chunk_size plus one record (31 bytes of header and the data)."""
    d = tmp_path / f'c{size}'
    w = bag.BagWriter(d, compression='none', chunk_size=600)
    w.add_topic(TOPIC[0], TOPIC[1], [], '', definition=TOPIC[2])
    for i in range(200):
        w.write(TOPIC[0], bytes(size), 1_000 + i, 1_000 + i)
    w.close()
    with open(d / f'{d.name}_0.mcap', 'rb') as fh:
        chunks = sorted(make_reader(fh).get_summary().chunk_indexes,
                        key=lambda c: c.chunk_start_offset)
    assert len(chunks) >= 4
    for c in chunks[1:-1]:
        assert 600 <= c.uncompressed_size < 600 + 31 + size, (size, c.uncompressed_size)


def test_repair_of_an_unfinalized_bag_reads_its_message_indexes_as_valid(tmp_path):
    """A recording cut off before its summary (the recorder killed after its last chunk):
    every record up to the cut is valid (chunks and their 16-byte message-index entries),
    so repair recovers every message and reports nothing unreadable and nothing dropped."""
    d, f, msgs = _write(tmp_path, 'none')
    with open(f, 'rb') as fh:
        r = make_reader(fh)
        chunks = sorted(r.get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    last = chunks[-1]
    cut = last.chunk_start_offset + last.chunk_length + last.message_index_length
    f.write_bytes(f.read_bytes()[:cut])
    (d / 'metadata.yaml').unlink()
    rep = bag.repair(d)
    assert rep['recovered_messages'] == len(msgs)
    assert rep['dropped_bytes'] == 0 and rep['dropped_chunks'] == 0
    assert not any('unreadable' in p for p in rep['problems']), rep['problems']
    assert _read(d, 'deep') == msgs


def test_a_bag_whose_metadata_names_a_missing_file_is_refused_naming_it(tmp_path):
    d, f, _ = _write(tmp_path, 'none')
    f.unlink()
    with pytest.raises(bag.BagError, match=f'relative_file_paths names {f.name}, which is '
                                           f'missing'):
        _read(d, 'read')


def test_a_parse_error_without_text_is_named_by_its_kind():
    from anc_bringup.bag import checks as bagmcap

    assert bagmcap.reason(ValueError('a bad length')) == 'a bad length'
    assert bagmcap.reason(ValueError()) == 'ValueError'


def test_repair_lists_at_most_20_problems_and_counts_them_all(tmp_path):
    """A recording damaged in 24 places: every skipped byte is counted, the report lists
    the first 20 problems."""
    d = tmp_path / 'many'
    w = bag.BagWriter(d, compression='none', chunk_size=300)
    w.add_topic(TOPIC[0], TOPIC[1], [{'reliability': 'reliable', 'depth': 10}],
                'RIHS01_' + '0' * 64, definition=TOPIC[2])
    msgs = []
    for i in range(200):
        log = 1_700_000_000_000_000_000 + i * 16_000_000
        w.write(TOPIC[0], bytes([i % 251]) * 50, log, log, sequence=i)
        msgs.append(log)
    w.close()
    f = d / 'many_0.mcap'
    with open(f, 'rb') as fh:
        starts = sorted(c.chunk_start_offset for c in make_reader(fh).get_summary().chunk_indexes)
    assert len(starts) > 24
    junk = bytes([0x06]) + b'\xff' * 19
    data = f.read_bytes()
    for at in sorted(starts[1:25], reverse=True):
        data = data[:at] + junk + data[at:]
    f.write_bytes(data)
    rep = bag.repair(d)
    assert rep['dropped_bytes'] == 24 * len(junk) and len(rep['problems']) == 20, rep
    assert [t for t, _ in _read(d, 'file')] == msgs


def test_a_warning_points_at_the_callers_line(tmp_path):
    """A bag without metadata.yaml reads with a BagWarning attributed to the line that
    opened it (not to the bag module)."""
    import inspect
    import warnings

    d, _, _ = _write(tmp_path, 'none')
    (d / 'metadata.yaml').unlink()
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter('always')
        r = bag.BagReader(d)  # the line the warning names
        line = inspect.currentframe().f_lineno - 1
        r.close()
    got = [w for w in rec if issubclass(w.category, bag.BagWarning)]
    assert got and (got[0].filename, got[0].lineno) == (__file__, line)


def test_a_metadata_file_wrong_in_many_places_lists_8_and_counts_the_rest(tmp_path):
    import yaml

    d, _, _ = _write(tmp_path, 'none')
    meta = d / 'metadata.yaml'
    doc = yaml.safe_load(meta.read_text())
    info = doc['rosbag2_bagfile_information']
    info['topics_with_message_count'] += [
        {'topic_metadata': {'name': f'/ghost{i}', 'type': TOPIC[1]}, 'message_count': 1}
        for i in range(11)]
    meta.write_text(yaml.safe_dump(doc))
    with pytest.raises(bag.BagError, match=r'no such topic; and 3 more; `anc bag repair'):
        _read(d, 'read')


def test_repair_recovers_an_interrupted_recording_written_without_chunks(tmp_path):
    """An MCAP written without chunks (mcap's own writer, an attachment among its records)
    and cut after its last message (no summary, no footer): repair recovers every message
    from the records outside chunks."""
    from mcap.writer import Writer

    d = tmp_path / 'flat'
    d.mkdir()
    f = d / 'flat_0.mcap'
    with open(f, 'wb') as fh:
        w = Writer(fh, use_chunking=False, enable_crcs=True)
        w.start(profile='ros2', library='test')
        sid = w.register_schema(TOPIC[1], 'ros2msg', TOPIC[2].encode())
        cid = w.register_channel(TOPIC[0], 'cdr', sid, {
            'offered_qos_profiles': '', 'topic_type_hash': 'RIHS01_' + '0' * 64})
        w.add_attachment(1, 1, 'calibration.txt', 'text/plain', b'gain 1.0')
        msgs = []
        for i in range(12):
            log = 1_700_000_000_000_000_000 + i * 16_000_000
            data = bytes([0, 1, 0, 0, 4, 0, 0, 0]) + bytes([65 + i, 66, 67, 0])
            w.add_message(cid, log, data, log, sequence=i)
            msgs.append((log, data))
        cut = fh.tell()
        w.finish()
    f.write_bytes(f.read_bytes()[:cut])
    rep = bag.repair(d)
    assert rep['recovered_messages'] == len(msgs), rep
    assert _read(d, 'file') == msgs


def test_repair_of_a_bag_whose_every_chunk_is_corrupt_keeps_its_topics(tmp_path):
    """Every chunk corrupt, the summary intact: nothing to recover but the topics, so
    repair writes a bag of those topics without messages (and keeps the damaged file)."""
    d, f, msgs = _write(tmp_path, 'none')
    with open(f, 'rb') as fh:
        chunks = make_reader(fh).get_summary().chunk_indexes
    data = bytearray(f.read_bytes())
    for c in chunks:
        data[c.chunk_start_offset + 1 + 8 + 8 + 8 + 8] ^= 0xFF  # its CRC
    f.write_bytes(bytes(data))
    rep = bag.repair(d)
    assert rep['recovered_messages'] == 0 and rep['dropped_bytes'] > 0, rep
    with bag.BagReader(d, verify='file') as r:
        assert r.message_count == 0 and list(r.topics) == [TOPIC[0]]


def test_a_bag_without_messages_gets_metadata_of_zero_duration(tmp_path):
    import yaml

    d = tmp_path / 'empty'
    w = bag.BagWriter(d, compression='none')
    w.add_topic(TOPIC[0], TOPIC[1], [{'reliability': 'reliable', 'depth': 10}],
                'RIHS01_' + '0' * 64, definition=TOPIC[2])
    w.close()
    (d / 'metadata.yaml').unlink()
    rep = bag.repair(d)
    assert rep['changed'] == ['metadata.yaml'], rep
    info = yaml.safe_load((d / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert info['duration']['nanoseconds'] == 0 and info['message_count'] == 0


def test_a_chunk_without_crc_whose_record_mcap_would_skip_is_refused(tmp_path):
    """No CRC vouches for a chunk written without one: a message record whose opcode was
    damaged into one mcap does not know (and would skip) is refused, not silently lost."""
    d, f, msgs = _write(tmp_path, 'none')
    with open(f, 'rb') as fh:
        c = sorted(make_reader(fh).get_summary().chunk_indexes,
                   key=lambda c: c.chunk_start_offset)[1]
    data = bytearray(f.read_bytes())
    at = c.chunk_start_offset + 1 + 8 + 8 + 8 + 8
    struct.pack_into('<I', data, at, 0)  # "written without a CRC"
    comp_len = struct.unpack_from('<I', data, at + 4)[0]
    body = at + 4 + 4 + comp_len + 8  # the chunk's records
    assert data[body] in (0x03, 0x04, 0x05)
    while data[body] != 0x05:  # to its first message record
        body += 9 + struct.unpack_from('<Q', data, body + 1)[0]
    data[body] = 0x7E
    f.write_bytes(bytes(data))
    with pytest.raises(bag.BagError, match='chunk 1 of'):
        _read(d, 'read')
