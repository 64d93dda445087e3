"""Bags: a recorded graph session read back by the independent rosbags library, analysis
equal to the offline run, rerun on identical noise, replay round trip, corrupt and
truncated bags, repair, and killing the recorder."""

from __future__ import annotations

import json
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import time
import warnings

import numpy as np
import pytest
import yaml
from mcap.reader import make_reader

from anc_bringup import bag, codec, launcher, qos, session
from anc_bringup.recorder import TYPES
from anc_core import analysis, engine, pathsets, plant
from anc_core.controllers import ControllerConfig

from . import graph

SECONDS, N, FS = 4.0, 32, 2000
NFRAMES = int(SECONDS * FS) // N
FRAME_TOPICS = (qos.REFERENCE, qos.ERROR, qos.DRIVE, qos.DISTURBANCE)


@pytest.fixture(scope='module')
def recorded(tmp_path_factory):
    out = tmp_path_factory.mktemp('bags') / 'session'
    code = launcher.launch({'seconds': SECONDS, 'mode': 'lockstep', 'seed': 3},
                           {'algorithm': 'c_fxlms'}, record=str(out), quiet=True,
                           record_params={'chunk_kib': 16})
    assert code == 0
    return out


def _stamps(reader, topic):
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import Image
    return [deserialize_message(m.data, Image).header.stamp for m in reader.messages([topic])]


def test_bag_layout_metadata_and_schemas_as_rosbag2_writes_them(recorded):
    meta = yaml.safe_load((recorded / 'metadata.yaml').read_text())
    info = meta['rosbag2_bagfile_information']
    assert info['version'] == 9 and info['storage_identifier'] == 'mcap'
    assert info['relative_file_paths'] == ['session_0.mcap']
    counts = {t['topic_metadata']['name']: t['message_count']
              for t in info['topics_with_message_count']}
    for t in FRAME_TOPICS:
        assert counts[t] == NFRAMES, (t, counts[t])  # lockstep: no frame lost
    assert counts[qos.CONFIG] == 1 and counts[qos.CLOCK] == NFRAMES
    assert info['message_count'] == sum(counts.values())
    with open(recorded / 'session_0.mcap', 'rb') as f:
        r = make_reader(f)
        assert r.get_header().profile == 'ros2'
        s = r.get_summary()
        assert s.statistics.message_count == info['message_count']
        assert len(s.chunk_indexes) > 3  # chunked (16 KiB chunks in this test)
        for ch in s.channels.values():
            sc = s.schemas[ch.schema_id]
            assert ch.message_encoding == 'cdr' and sc.encoding == 'ros2msg'
            assert sc.data.decode() == bag.message_definition(sc.name)
            assert ch.metadata['topic_type_hash'].startswith('RIHS01_')
            prof = yaml.safe_load(ch.metadata['offered_qos_profiles'])
            assert prof[0]['reliability'] == 'reliable'
            assert prof[0]['durability'] == ('transient_local' if ch.topic == qos.CONFIG
                                             else 'volatile')
        image = [sc for sc in s.schemas.values() if sc.name == 'sensor_msgs/msg/Image'][0]
        text = image.data.decode()
        share = pathlib.Path(sys.prefix, 'share')
        assert text.startswith((share / 'sensor_msgs/msg/Image.msg').read_text())
        assert f'\n{"=" * 80}\nMSG: std_msgs/Header\n' in text
        assert f'\n{"=" * 80}\nMSG: builtin_interfaces/Time\n' in text
        md = {m.name: m.metadata for m in r.iter_metadata()}
        assert yaml.safe_load(md['rosbag2']['serialized_metadata']) == info


def test_the_bag_records_the_controllers_lifecycle_transitions(recorded):
    """The launcher's manager brought the controller up (configure, activate) before the
    first frame and took it down (deactivate) after the last: the bag holds those
    transitions, in order, as rcl published them."""
    from lifecycle_msgs.msg import TransitionEvent
    from rclpy.serialization import deserialize_message

    with bag.BagReader(recorded) as r:
        events = [deserialize_message(m.data, TransitionEvent)
                  for m in r.messages([qos.TRANSITIONS])]
    path = [(e.start_state.label, e.goal_state.label) for e in events]
    # rcl's transition states in between: configuring, activating, deactivating
    primary = [g for _, g in path if g in ('unconfigured', 'inactive', 'active')]
    assert primary == ['inactive', 'active', 'inactive'], path


def test_rosbags_reads_the_directory_and_the_bare_mcap(recorded):
    from rosbags.highlevel import AnyReader

    with bag.BagReader(recorded) as ours:
        mine = {}
        for m in ours.messages():
            mine.setdefault(m.topic, []).append(m.data)
        stamps = _stamps(ours, qos.ERROR)
    assert [round((s.sec + s.nanosec * 1e-9) * FS) for s in stamps] == \
        [b * N for b in range(NFRAMES)]
    for path in (recorded, recorded / 'session_0.mcap'):
        with AnyReader([path]) as r:
            theirs = {}
            for conn, _, raw in r.messages():
                theirs.setdefault(conn.topic, []).append(bytes(raw))
            types = {c.topic: c.msgtype for c in r.connections}
            img = [c for c in r.connections if c.topic == qos.ERROR][0]
            first = r.deserialize(next(r.messages(connections=[img]))[2], img.msgtype)
        assert theirs == mine
        assert types[qos.REFERENCE] == 'sensor_msgs/msg/Image'
        assert types[qos.DIAGNOSTICS] == 'diagnostic_msgs/msg/DiagnosticArray'
        assert first.encoding == '32FC1' and first.width == N and first.height == 2


def _offline(algorithm='c_fxlms'):
    ps = pathsets.builtin('room')
    sig = plant.make_signals(ps, 'white', NFRAMES * N, 3, -40.0)
    return ps, engine.run(ps, algorithm, sig, ControllerConfig(), frame_size=N)


def test_analysis_of_the_bag_equals_the_offline_run(recorded, tmp_path):
    ps, res = _offline()
    s = session.load(recorded)
    assert not any(s.missing.values())
    assert s.algorithms[0][1] == 'c_fxlms'
    a = analysis.analyze(ps, FS, s.d, s.e, s.u, tmp_path / 'bag', s.algorithms)
    b = analysis.summarize(ps, FS, res.d, res.e, res.u)
    np.testing.assert_allclose(a['nr_db_overall'], b['nr_db_overall'], atol=1e-3)
    np.testing.assert_allclose(a['nr_db_final'], b['nr_db_final'], atol=1e-3)
    assert a['nr_db_segments'] == b['nr_db_segments'] or np.allclose(
        [x['nr_db'] for x in a['nr_db_segments']], [x['nr_db'] for x in b['nr_db_segments']],
        atol=1e-3)
    np.testing.assert_allclose(a['emse_db']['db'], b['emse_db']['db'], atol=0.02)
    # and the offline EMSE with the true eta is the same curve
    from anc_core import metrics
    _, v = metrics.emse_db(res.e, res.eta, FS)
    np.testing.assert_allclose(a['emse_db']['db'], np.round(v, 3), atol=0.02)
    assert (tmp_path / 'bag' / 'emse.png').stat().st_size > 0
    assert (tmp_path / 'bag' / 'psd.png').stat().st_size > 0


def test_rerun_with_another_controller_uses_the_identical_noise(recorded, tmp_path):
    from anc_bringup import rerun

    same = rerun.rerun(recorded, 'c_fxlms', tmp_path / 'same')
    other = rerun.rerun(recorded, 'dc_fxlms', tmp_path / 'dc')
    a, b, c = session.load(recorded), session.load(tmp_path / 'same'), \
        session.load(tmp_path / 'dc')
    np.testing.assert_array_equal(a.x, c.x)
    np.testing.assert_array_equal(a.d, c.d)
    # The same controller on the recovered noise reproduces the recorded session.
    np.testing.assert_allclose(b.e, a.e, atol=1e-5)
    assert same['nr_db'] == pytest.approx(same['recorded_nr_db'], abs=0.01)
    assert not np.allclose(c.e, a.e, atol=1e-3)  # another controller, another error
    _, off = _offline('dc_fxlms')
    np.testing.assert_allclose(c.e, off.e, atol=1e-5)
    assert other['algorithm'] == 'dc_fxlms' and c.algorithms[0][1] == 'dc_fxlms'


def test_corrupt_and_truncated_bags_give_clear_errors_and_repair_recovers(recorded,
                                                                          tmp_path):
    with pytest.raises(bag.BagError, match='no such bag'):
        bag.BagReader(tmp_path / 'nope')
    junk = tmp_path / 'junk'
    junk.mkdir()
    (junk / 'junk_0.mcap').write_bytes(b'not an mcap file at all' * 10)
    with pytest.raises(bag.BagError, match='repair'):
        bag.BagReader(junk)  # no metadata.yaml
    (junk / 'metadata.yaml').write_text(': : not yaml [')
    with pytest.raises(bag.BagError, match='metadata'):
        bag.BagReader(junk)

    cut = tmp_path / 'cut'
    shutil.copytree(recorded, cut)
    f = cut / 'session_0.mcap'
    with open(f, 'rb') as fh:
        s = make_reader(fh).get_summary()
    with bag.BagReader(recorded) as r:
        log_times = [m.log_time for m in r.messages()]
    size = f.stat().st_size
    limit = int(size * 0.6)
    complete = [c for c in s.chunk_indexes if c.chunk_start_offset + c.chunk_length <= limit]
    assert 0 < len(complete) < len(s.chunk_indexes)
    expected = sum(1 for t in log_times if t <= max(c.message_end_time for c in complete))
    with open(f, 'r+b') as fh:
        fh.truncate(limit)
    with pytest.raises(bag.BagError, match='repair'):
        bag.BagReader(cut)
    rep = bag.repair(cut)
    assert rep['recovered_messages'] == expected
    assert (cut / 'session_0.mcap.damaged').exists()
    from rosbags.highlevel import AnyReader
    with AnyReader([cut]) as r:
        assert sum(c.msgcount for c in r.connections) == expected

    bad = tmp_path / 'bad'
    shutil.copytree(recorded, bad)
    c = s.chunk_indexes[len(s.chunk_indexes) // 2]
    with open(bad / 'session_0.mcap', 'r+b') as fh:
        fh.seek(c.chunk_start_offset + 60)
        fh.write(b'\xff' * 200)
    with pytest.raises(bag.BagError, match='corrupt'), bag.BagReader(bad) as r:
        for _ in r.messages():
            pass


def _recorder(out, extra=None):
    params = {'output': str(out), 'chunk_kib': 16, 'flush_period_s': 0.1, **(extra or {})}
    return graph.start('anc_bringup.recorder', 'anc_record', params)


@pytest.mark.parametrize('sig', [signal.SIGTERM], ids=['SIGTERM'])  # SIGKILL: see below
def test_killing_the_recorder_mid_session(tmp_path, sig):
    out = tmp_path / 'killed'
    rec = _recorder(out, {'wait_for': [qos.DRIVE]})
    try:
        with graph.graph({'seconds': 120.0, 'mode': 'lockstep', 'min_subscribers': 2},
                         {'algorithm': 'c_fxlms'}) as (ctrl, sim):
            t_end = time.monotonic() + 60
            while time.monotonic() < t_end:
                f = out / 'killed_0.mcap'
                if f.exists() and f.stat().st_size > 100_000:
                    break
                time.sleep(0.2)
            rec.send_signal(sig)
            rec.wait(20)
            graph.stop(sim)
            graph.stop(ctrl)
    finally:
        text = graph.stop(rec)
    if sig == signal.SIGTERM:  # finalized: summary, metadata.yaml, every CRC
        report = graph.json_lines(text, 'anc_record')[-1]['anc_record']
        with bag.BagReader(out, verify='deep') as r:
            counts = {t.name: t.count for t in r.topics.values()}
            assert r.integrity.startswith('ok: summary CRC, data section CRC')
            assert len(r.chunk_indexes) == report['chunks']
        assert counts == report['topics'] and report['lost_frames'] == 0
        assert bag.repair(out)['healthy']  # and repair leaves it as it is
    else:
        with pytest.raises(bag.BagError, match='repair'):
            bag.BagReader(out)
        rep = bag.repair(out)
        assert rep['recovered_messages'] > 0
    s = session.load(out)
    for t in FRAME_TOPICS:  # a gap-free prefix of the session
        assert s.frames[t] > 10
        assert not s.missing[t] or min(s.missing[t]) >= s.frames[t] - 2


MAX_LOSS_S = 1.0


def _watcher(topics):
    """An independent subscriber in this process: the last frame index seen per topic."""
    import rclpy
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image

    rclpy.init()
    node = rclpy.create_node('frame_watch')
    last = dict.fromkeys(topics, -1)
    prof = QoSProfile(reliability=ReliabilityPolicy.RELIABLE, history=HistoryPolicy.KEEP_LAST,
                      depth=1000)

    def on(topic):
        def cb(msg):
            last[topic] = max(last[topic], codec.sample_index(msg.header.stamp, FS) // N)
        return cb

    for t in topics:
        node.create_subscription(Image, t, on(t), prof)
    return rclpy, node, last


def _spin(rclpy, node, until, timeout: float):
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end and not until():
        rclpy.spin_once(node, timeout_sec=0.05)


def test_sigkill_loses_at_most_max_loss_s_and_the_simulator_survives(tmp_path):
    """The recorder is SIGKILLed mid-session (the simulator paused first, so that the
    frames it has published are known and all of them have reached the recorder): repair
    recovers a gap-free prefix, and the frames lost are the open chunk only, at most
    max_loss_s of session (+ one frame). The simulator, resumed, ends its session cleanly
    without the recorder."""
    out = tmp_path / 'killed'
    seconds = 40.0
    rec = _recorder(out, {'wait_for': [qos.DRIVE], 'max_loss_s': MAX_LOSS_S,
                          'chunk_kib': 4096})
    rclpy, node, seen = _watcher(FRAME_TOPICS)
    sim_rc = None
    try:
        # min_subscribers 3: the controller (or the simulator itself), the recorder and
        # this watcher.
        with graph.graph({'seconds': seconds, 'mode': 'lockstep', 'min_subscribers': 3,
                          'drive_timeout_s': 60.0}, {'algorithm': 'c_fxlms'}) as (ctrl, sim):
            # 12 s of session seen on every topic (on a loaded machine the watcher may
            # discover one publisher seconds after another)
            _spin(rclpy, node, lambda: min(seen.values()) * N >= 12 * FS, 180)
            assert min(seen.values()) * N >= 12 * FS, seen
            os.kill(sim.pid, signal.SIGSTOP)
            try:  # let every published frame reach the watcher and the recorder (3 s
                # without a new one: under a full suite's load this process can be starved
                # for a second, and 1 s of quiet once ended the wait 337 frames early)
                quiet, t_end = [time.monotonic(), dict(seen)], time.monotonic() + 30

                def settled():
                    if seen != quiet[1]:
                        quiet[:] = [time.monotonic(), dict(seen)]
                    return time.monotonic() - quiet[0] > 3.0

                _spin(rclpy, node, settled, t_end - time.monotonic())
                published = dict(seen)
                t_kill = time.monotonic()
                rec.send_signal(signal.SIGKILL)
                rec.wait(20)
            finally:
                os.kill(sim.pid, signal.SIGCONT)
            sim_rc = sim.wait(180)
            sim_out = sim.stdout.read()
            resumed_s = time.monotonic() - t_kill
            graph.stop(ctrl)
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
        graph.stop(rec)
    # The simulator survived the recorder's death: the whole session, no drive timeout.
    assert sim_rc == 0, sim_out[-3000:]
    sim_rep = graph.json_lines(sim_out, 'nr_db')[-1]
    assert sim_rep['frames'] == int(seconds * FS) // N and sim_rep['drive_timeouts'] == 0
    with pytest.raises(bag.BagError, match='anc bag repair'):
        bag.BagReader(out)
    rep = bag.repair(out)
    assert rep['recovered_chunks'] > 5 and rep['dropped_chunks'] == 0
    s = session.load(out)
    bound = MAX_LOSS_S * FS / N  # 62.5 frames of 16 ms
    lost = {}
    for t in FRAME_TOPICS:
        # a gap-free prefix (frames past it, e.g. the deferred disturbance of the last
        # frame, count as missing in the session reader)
        assert all(b >= s.frames[t] for b in s.missing[t]), (t, s.missing[t][:5])
        lost[t] = published[t] + 1 - s.frames[t]
        assert 0 <= lost[t] <= bound + 1, (t, lost[t], bound)
    worst = max(lost.values())
    print(json.dumps({'sigkill_loss_frames': lost, 'worst_s': worst * N / FS,
                      'bound_s': MAX_LOSS_S, 'published_frames': published,
                      'recovered': {t: s.frames[t] for t in FRAME_TOPICS},
                      'repair': {k: rep[k] for k in ('recovered_messages', 'recovered_chunks',
                                                     'dropped_bytes', 'stopped_at')},
                      'sim_after_kill_s': round(resumed_s, 2),
                      'sim_warnings': [ln for ln in sim_out.splitlines()
                                       if '[WARN]' in ln or '[ERROR]' in ln][:5]}))


def test_the_writer_loses_at_most_max_loss_s_wherever_it_is_killed(tmp_path):
    """The SIGKILL bound, deterministic and at its worst: a session written frame by frame
    (/clock and the four frame topics, 62.5 frames/s) with max_loss_s = 1; just before each
    chunk is closed (the most a kill can lose), the file as the OS has it is repaired: the
    frames lost per topic are those of the open chunk, 63 at most (stamps spanning 0.992 s,
    1.008 s of samples: the bound + one frame), and no fewer are written per chunk."""
    from rclpy.serialization import serialize_message
    from rosgraph_msgs.msg import Clock

    out = tmp_path / 'w'
    w = bag.BagWriter(out, max_span_s=MAX_LOSS_S, chunk_size=1 << 30, fsync=True)
    topics = (qos.CLOCK, *FRAME_TOPICS)
    for t in topics:
        w.add_topic(t, TYPES[t])
    f = out / 'w_0.mcap'
    frame = np.zeros((2, N), dtype=np.float32)
    counts, snap, closes, worst = dict.fromkeys(topics, 0), b'', 0, dict.fromkeys(topics, 0)
    for b in range(int(10 * FS) // N):
        stamp = b * N * 1_000_000_000 // FS
        for t in topics:
            msg = Clock(clock=codec.stamp_of(b * N, FS)) if t == qos.CLOCK else \
                codec.to_msg(frame, b * N, FS, t)
            before = dict(counts)
            w.write(t, serialize_message(msg), 1_000 + stamp, stamp=stamp)
            counts[t] += 1
            if w.chunks == closes:
                continue
            # A chunk was closed by this write: killed just before it, the bag was `snap`.
            closes = w.chunks
            d = tmp_path / f'kill{closes}'
            d.mkdir()
            (d / 'kill_0.mcap').write_bytes(snap)
            try:
                bag.repair(d)
                with bag.BagReader(d) as r:
                    got = {t: r.topics[t].count if t in r.topics else 0 for t in topics}
            except bag.BagError:
                got = dict.fromkeys(topics, 0)  # nothing on disk yet
            for t in topics:
                worst[t] = max(worst[t], before[t] - got[t])
            snap = f.read_bytes()
    w.close()
    assert closes >= 9
    for t in topics:
        assert worst[t] <= MAX_LOSS_S * FS / N + 1
        assert worst[t] == 63, worst  # the bound is what it says, and no tighter


def _flip_chunk(src: pathlib.Path, dst: pathlib.Path, k: int | None = None, n: int = 50):
    """A copy of bag ``src`` with ``n`` bytes flipped inside the compressed data of chunk
    ``k`` (the middle one by default); returns (chunk index, its offset, chunk count)."""
    shutil.copytree(src, dst)
    f = dst / f'{src.name}_0.mcap'
    with open(f, 'rb') as fh:
        s = make_reader(fh).get_summary()
    chunks = sorted(s.chunk_indexes, key=lambda c: c.chunk_start_offset)
    k = len(chunks) // 2 if k is None else k
    c = chunks[k]
    start = c.chunk_start_offset + c.chunk_length - c.compressed_size  # the zstd frame
    data = bytearray(f.read_bytes())
    for i in range(n):
        data[start + 20 + i * 3] ^= 0x5A
    f.write_bytes(bytes(data))
    return k, c.chunk_start_offset, len(chunks)


def test_a_corrupt_chunk_is_refused_by_every_command(recorded, tmp_path, capfd):
    """50 flipped bytes inside a compressed chunk (before: read without complaint, `anc
    analyze` reported NR 748 dB): every reader refuses with one line naming the file, the
    chunk and `anc bag repair`; exit 2, no traceback, no output written."""
    from anc_core import cli

    bad = tmp_path / 'session'
    k, off, n = _flip_chunk(recorded, bad)
    where = f'chunk {k} of {n} (offset {off},'
    for verify in ('file', 'read', 'deep'):
        with pytest.raises(bag.BagError) as exc:
            with bag.BagReader(bad, verify=verify) as r:
                list(r.messages())
        assert where in str(exc.value) and f'anc bag repair {bad}' in str(exc.value)
    capfd.readouterr()
    for argv in (['bag', 'info', str(bad)],
                 ['analyze', str(bad), '--out', str(tmp_path / 'an')],
                 ['rerun', str(bad), '--algorithm', 'dc_fxlms', '--out', str(tmp_path / 'rr')],
                 ['replay', str(bad), '--rate', '0']):
        code = cli.main(argv)
        o = capfd.readouterr()
        text = o.out + o.err
        assert code == 2, (argv, text)
        assert where in text and 'anc bag repair' in text and 'Traceback' not in text, text
        assert 'NR overall' not in text
    assert not (tmp_path / 'an').exists() and not (tmp_path / 'rr').exists()


def test_repair_recovers_exactly_the_intact_chunks_around_a_corrupt_one(recorded, tmp_path):
    from mcap.data_stream import ReadDataStream
    from mcap.records import Chunk, Message
    from mcap.stream_reader import breakup_chunk

    bad = tmp_path / 'session'
    k, off, n = _flip_chunk(recorded, bad)
    with open(recorded / 'session_0.mcap', 'rb') as fh:  # the mcap library's own reading
        summary = make_reader(fh).get_summary()
        c = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)[k]
        fh.seek(c.chunk_start_offset + 9)
        in_chunk = [(summary.channels[m.channel_id].topic, m.log_time, m.data)
                    for m in breakup_chunk(Chunk.read(ReadDataStream(fh)))
                    if isinstance(m, Message)]
    with bag.BagReader(recorded) as r:
        want = [(m.topic, m.log_time, m.data) for m in r.messages()]
    want = [m for m in want if m not in in_chunk]
    rep = bag.repair(bad)
    assert rep['dropped_chunks'] == 1 and rep['dropped_chunk_offsets'] == [off]
    assert rep['recovered_chunks'] == n - 1 and rep['dropped_bytes'] == c.chunk_length
    assert rep['recovered_messages'] == len(want) and in_chunk
    with bag.BagReader(bad, verify='deep') as r:
        assert [(m.topic, m.log_time, m.data) for m in r.messages()] == want
    assert (bad / 'session_0.mcap.damaged').exists()


def test_repair_leaves_a_healthy_bag_untouched(recorded, tmp_path, capfd):
    from anc_core import cli

    b = tmp_path / 'session'
    shutil.copytree(recorded, b)
    before = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in b.iterdir()}
    assert cli.main(['bag', 'repair', str(b)]) == 0
    o = capfd.readouterr()
    assert 'healthy' in o.err and json.loads(o.out)['changed'] == []
    after = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in b.iterdir()}
    assert after == before  # no rename to *.damaged, no rewrite


@pytest.mark.parametrize('cut', [10, 29, 37, 60])
def test_repair_of_a_file_whose_last_record_is_truncated(recorded, tmp_path, capfd, cut):
    """The last 10..60 bytes missing (the footer, part of the summary): every chunk is
    recovered (before: a struct.error traceback)."""
    from anc_core import cli

    b = tmp_path / 'session'
    shutil.copytree(recorded, b)
    f = b / 'session_0.mcap'
    f.write_bytes(f.read_bytes()[:-cut])
    with bag.BagReader(recorded) as r:
        want = [(m.topic, m.log_time, m.data) for m in r.messages()]
        nchunks = len(r.chunk_indexes)
    with pytest.raises(bag.BagError, match='no MCAP footer'):
        bag.BagReader(b)
    assert cli.main(['bag', 'repair', str(b)]) == 0
    rep = json.loads(capfd.readouterr().out)
    assert rep['recovered_messages'] == len(want) and rep['recovered_chunks'] == nchunks
    assert rep['dropped_chunks'] == 0 and rep['dropped_bytes'] == 0
    with bag.BagReader(b, verify='deep') as r:
        assert [(m.topic, m.log_time, m.data) for m in r.messages()] == want


def _edit_metadata(b: pathlib.Path, edit):
    doc = yaml.safe_load((b / 'metadata.yaml').read_text())
    edit(doc['rosbag2_bagfile_information'])
    (b / 'metadata.yaml').write_text(yaml.safe_dump(doc, sort_keys=False))


def _topic(info, name):
    return [t for t in info['topics_with_message_count']
            if t['topic_metadata']['name'] == name][0]


@pytest.mark.parametrize('edit, field', [
    (lambda i: _topic(i, qos.ERROR).update(message_count=_topic(i, qos.ERROR)
                                           ['message_count'] + 1),
     f'topics_with_message_count[{qos.ERROR}].message_count'),
    (lambda i: _topic(i, qos.DRIVE)['topic_metadata'].update(type='std_msgs/msg/String'),
     f'topics_with_message_count[{qos.DRIVE}].topic_metadata.type'),
    (lambda i: i.update(topics_with_message_count=i['topics_with_message_count'][1:]),
     'topics_with_message_count lacks'),
    (lambda i: i.update(message_count=i['message_count'] - 1), 'message_count is'),
    (lambda i: i.update(version=10), 'version is 10'),
    (lambda i: i.update(storage_identifier='sqlite3'), 'storage_identifier'),
])
def test_metadata_yaml_is_checked_against_the_mcap(recorded, tmp_path, edit, field):
    b = tmp_path / 'session'
    shutil.copytree(recorded, b)
    _edit_metadata(b, edit)
    with pytest.raises(bag.BagError) as exc:
        bag.BagReader(b)
    assert field in str(exc.value) and 'metadata.yaml' in str(exc.value), str(exc.value)
    mcap = (b / 'session_0.mcap').read_bytes()
    rep = bag.repair(b)  # the MCAP verifies: only metadata.yaml is rewritten
    assert rep['changed'] == ['metadata.yaml'] and (b / 'metadata.yaml.damaged').exists()
    assert (b / 'session_0.mcap').read_bytes() == mcap
    assert (b / 'metadata.yaml').read_text() == (recorded / 'metadata.yaml').read_text()


def test_what_rosbag2_tolerates_is_a_named_warning(recorded, tmp_path, capfd):
    from anc_core import cli

    b = tmp_path / 'session'
    shutil.copytree(recorded, b)
    _edit_metadata(b, lambda i: i['starting_time'].update(nanoseconds_since_epoch=5))
    with pytest.warns(bag.BagWarning, match='starting_time'):
        bag.BagReader(b).close()
    (b / 'metadata.yaml').unlink()  # the MCAP alone is readable, as rosbag2 reads it
    with pytest.warns(bag.BagWarning, match='no metadata.yaml'), bag.BagReader(b) as r:
        assert r.message_count == sum(t.count for t in r.topics.values())
    with warnings.catch_warnings():
        warnings.simplefilter('error')
        assert cli.main(['bag', 'info', str(b)]) == 0
    assert 'anc: warning: ' in capfd.readouterr().err
    assert bag.repair(b)['changed'] == ['metadata.yaml']
    with warnings.catch_warnings():
        warnings.simplefilter('error')
        bag.BagReader(b).close()


def test_replay_round_trip(recorded, tmp_path):
    out = tmp_path / 'replayed'
    with bag.BagReader(recorded) as r:
        topics = sorted(r.topics)
        want = {}
        for m in r.messages():
            want.setdefault(m.topic, []).append(m.data)
    rec = _recorder(out, {'topics': topics})
    try:
        rp = subprocess.run(
            [sys.executable, '-m', 'anc_bringup.replay', '--ros-args', '-p',
             f'bag:={recorded}', '-p', 'rate:=4.0', '-p', 'wait_for_subscribers:=1'],
            env=graph.env(), capture_output=True, text=True, timeout=120)
        assert rp.returncode == 0, rp.stderr
        published = graph.json_lines(rp.stdout, 'anc_replay')[-1]['anc_replay']['published']
    finally:
        text = graph.stop(rec)
    report = graph.json_lines(text, 'anc_record')[-1]['anc_record']
    assert published == {t: len(v) for t, v in want.items()}
    assert report['topics'] == published and report['lost_frames'] == 0
    got = {}
    with bag.BagReader(out) as r:
        for m in r.messages():
            got.setdefault(m.topic, []).append(m.data)
    assert got == want


def test_recorder_refuses_an_existing_bag(recorded):
    p = _recorder(recorded)
    p.wait(60)
    text = graph.stop(p)
    assert p.returncode == 2 and 'not an empty directory' in text


def test_a_lost_frame_is_reported_by_the_recorder_and_the_analysis(tmp_path):
    """A session with frame 5 missing on /anc/error: the recorder (fed by a replay) reports
    the stamp gap, and the session reader lists the frame as dropped."""
    import json as _json

    from rclpy.serialization import serialize_message
    from std_msgs.msg import String

    from anc_bringup import rerun

    _, res = _offline()
    src = tmp_path / 'gappy'
    w = bag.BagWriter(src)
    for t in (qos.CONFIG, qos.CLOCK, *FRAME_TOPICS):
        w.add_topic(t, TYPES[t])
    from anc_core import pathsets
    cfg = {'fs': FS, 'K': 2, 'R': 1, 'N': N, 'paths': 'room', 'paths_name': 'room',
           'paths_sha256': pathsets.builtin('room').digest()}
    w.write(qos.CONFIG, serialize_message(String(data=_json.dumps(cfg))), 1)
    rerun.write_frames(w, res, N, FS, 10)
    w.close()
    # drop frame 5 of /anc/error by rewriting the bag without it
    dst = tmp_path / 'gap'
    w2 = bag.BagWriter(dst)
    with bag.BagReader(src) as r:
        for t in r.topics.values():
            w2.add_topic(t.name, t.type)
        for m in r.messages():
            if m.topic == qos.ERROR and _frame_sample(m.data) == 5 * N:
                continue
            w2.write(m.topic, m.data, m.log_time)
    w2.close()
    out = tmp_path / 'rec'
    rec = _recorder(out, {'topics': sorted(w2.topics)})
    try:
        rp = subprocess.run(
            [sys.executable, '-m', 'anc_bringup.replay', '--ros-args', '-p', f'bag:={dst}',
             '-p', 'rate:=5.0', '-p', 'wait_for_subscribers:=1'],
            env=graph.env(), capture_output=True, text=True, timeout=120)
        assert rp.returncode == 0, rp.stderr
    finally:
        text = graph.stop(rec)
    report = graph.json_lines(text, 'anc_record')[-1]['anc_record']
    assert report['lost_frames'] == 1
    assert report['stamp_gaps'][qos.ERROR][0]['lost_frames'] == 1
    assert qos.REFERENCE not in report['stamp_gaps']
    s = session.load(out)
    assert s.missing[qos.ERROR] == [5] and not s.missing[qos.REFERENCE]


def _frame_sample(data: bytes) -> int:
    from anc_bringup.recorder import frame_stamp_ns
    return round(frame_stamp_ns(data) * FS / 1e9)
