"""Bags: a recorded graph session read back by the independent rosbags library, analysis
equal to the offline run, rerun on identical noise, replay round trip, corrupt and
truncated bags, repair, and killing the recorder."""

from __future__ import annotations

import pathlib
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml
from anc_bringup.recorder import TYPES
from mcap.reader import make_reader

from anc_bringup import bag, launcher, qos, session
from anc_core import analysis, engine, paths, plant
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
    ps = paths.builtin('room')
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


@pytest.mark.parametrize('sig', [signal.SIGTERM, signal.SIGKILL])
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
    if sig == signal.SIGTERM:
        report = graph.json_lines(text, 'anc_record')[-1]['anc_record']
        with bag.BagReader(out) as r:
            counts = {t.name: t.count for t in r.topics.values()}
        assert counts == report['topics'] and report['lost_frames'] == 0
    else:
        with pytest.raises(bag.BagError, match='repair'):
            bag.BagReader(out)
        rep = bag.repair(out)
        assert rep['recovered_messages'] > 0
    s = session.load(out)
    for t in FRAME_TOPICS:  # a gap-free prefix of the session
        assert s.frames[t] > 10
        assert not s.missing[t] or min(s.missing[t]) >= s.frames[t] - 2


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
    from anc_core import paths as _paths
    cfg = {'fs': FS, 'K': 2, 'R': 1, 'N': N, 'paths': 'room', 'paths_name': 'room',
           'paths_sha256': _paths.builtin('room').digest()}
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
