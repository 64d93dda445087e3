"""The Foxglove live view (anc_view) through a headless WebSocket client (subprotocol
foxglove.sdk.v1): what it advertises, that its running NR is the simulator's own, its
spectra's bins, its life around a graph's, what `anc launch --view --record` leaves, and
the shipped layouts."""

from __future__ import annotations

import contextlib
import json
import pathlib
import socket
import struct
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from websockets.sync.client import connect

from anc_bringup import layouts, qos
from anc_core.liveview import CHANNELS, NPERSEG, SCHEMAS

from . import graph

VIEW = 'anc_bringup.view'


def free_port() -> int:
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        return s.getsockname()[1]


class Client:
    """A Foxglove WebSocket client in a thread: the server's info, its channels, and the
    newest message of each channel it subscribed to."""

    def __init__(self, port: int, timeout: float = 60.0):
        t_end = time.monotonic() + timeout
        self.stack = contextlib.ExitStack()
        while True:
            try:
                self.ws = self.stack.enter_context(connect(
                    f'ws://127.0.0.1:{port}', subprotocols=['foxglove.sdk.v1'], open_timeout=5))
                break
            except OSError:
                if time.monotonic() > t_end:
                    raise
                time.sleep(0.2)
        self.info = json.loads(self.ws.recv(timeout=10))
        self.channels: dict[int, dict] = {}
        self.last: dict[str, dict] = {}
        self.count: dict[str, int] = {}
        self.lock = threading.Lock()
        self.advertised = threading.Event()
        self.thread = threading.Thread(target=self.run, daemon=True)
        self.thread.start()
        assert self.advertised.wait(10), 'no channels advertised'

    def run(self):
        try:
            for m in self.ws:
                if isinstance(m, str):
                    j = json.loads(m)
                    if j['op'] == 'advertise':
                        for c in j['channels']:
                            self.channels[c['id']] = c
                        self.ws.send(json.dumps({'op': 'subscribe', 'subscriptions': [
                            {'id': c['id'], 'channelId': c['id']} for c in j['channels']]}))
                        self.advertised.set()
                    continue
                assert m[0] == 1  # message data: subscription id, log time, payload
                sid, _t = struct.unpack_from('<IQ', m, 1)
                topic = self.channels[sid]['topic']
                with self.lock:
                    self.last[topic] = json.loads(m[13:])
                    self.count[topic] = self.count.get(topic, 0) + 1
        except Exception:  # noqa: BLE001  (the connection closed)
            pass

    def get(self, topic: str, until=lambda m: True, timeout: float = 10.0) -> dict:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            with self.lock:
                m = self.last.get(topic)
            if m is not None and until(m):
                return m
            time.sleep(0.05)
        raise AssertionError(f'no {topic} message as expected within {timeout} s: {m}')

    def close(self):
        self.stack.close()
        self.thread.join(5)


def test_a_view_started_before_the_graph_serves_the_simulators_nr_and_outlives_it():
    port = free_port()
    view = graph.start(VIEW, 'anc_view', {'port': port})
    try:
        c = Client(port)
        assert c.info['op'] == 'serverInfo'
        ads = {ch['topic']: ch for ch in c.channels.values()}
        assert set(ads) == set(CHANNELS)
        for topic, ch in ads.items():
            assert (ch['encoding'], ch['schemaEncoding']) == ('json', 'jsonschema')
            assert (ch['schemaName'], json.loads(ch['schema'])) == SCHEMAS[topic]
        # no graph yet: the view waits, saying so
        assert c.get('/anc/view/status')['state'] == 'waiting for /anc/config'
        # the controller first, until the view has its status (the two are matched, so
        # that its events of the session's first frame reach the view); then the
        # simulator, which waits for the view's /anc/monitor subscription
        ctrl = graph.start(graph.CTRL, 'anc_controller', {'algorithm': 'c_fxlms'})
        try:
            c.get('/anc/view/status', lambda m: m['algorithm'] == 'c_fxlms', timeout=60)
            sim = graph.start(graph.SIM, 'anc_sim', {'seconds': 10.0, 'monitors': 1})
            out, _ = sim.communicate(timeout=180)
        finally:
            graph.stop(ctrl)
        rep = graph.json_lines(out, 'nr_db')[-1]
        assert rep['frames'] == 625
        nr = c.get('/anc/view/nr', lambda m: m['t_s'] == 10.0)
        assert np.allclose(nr['nr_1s_db'], rep['nr_db'], atol=0.5), (nr, rep)
        assert min(nr['nr_1s_db']) > 10  # c_fxlms reduces the noise
        sp = c.get('/anc/view/spectrum', lambda m: m['t_s'] == 10.0)
        f = np.array(sp['freq_hz'])
        assert len(f) == NPERSEG // 2 + 1 and f[-1] == 1000.0
        assert np.allclose(np.diff(f), 2000 / NPERSEG)
        assert len(sp['mics']) == 2
        for mic in sp['mics']:
            assert len(mic['error_db']) == len(mic['disturbance_db']) == len(f)
            # the controller took power out of the band: error below disturbance overall
            assert sum(10 ** (np.array(mic['error_db']) / 10)) < \
                0.1 * sum(10 ** (np.array(mic['disturbance_db']) / 10))
        dr = c.get('/anc/view/drive', lambda m: m['output_limit'] is not None)
        assert len(dr['speakers']) == 2 and max(dr['peak_db_re_limit']) < 0
        st = c.get('/anc/view/status', lambda m: m['algorithm'] == 'c_fxlms')
        assert st['deadline_misses'] == 0 and st['guard_trips'] == 0
        ev = c.get('/anc/view/events', lambda m: m['count'] >= 1)
        assert ev['events'][0]['kind'] == 'swap' and ev['events'][0]['t_s'] == 0.0
        cfg = c.get('/anc/view/config', lambda m: m['session'] is not None)
        assert (cfg['session']['K'], cfg['session']['N']) == (2, 32)
        c.close()
        # the graph is gone; the view still serves its last values to a new client
        time.sleep(1.0)
        assert view.poll() is None
        c2 = Client(port)
        nr2 = c2.get('/anc/view/nr', timeout=5)
        assert nr2['nr_1s_db'] == nr['nr_1s_db']
        c2.close()
    finally:
        out = graph.stop(view)
    assert view.returncode == 0, out
    rep = graph.json_lines(out, 'anc_view')[-1]['anc_view']
    assert rep['sessions'] == 1 and rep['rejected_frames'] == 0


def test_a_port_in_use_is_a_clear_error():
    with socket.socket() as s:
        s.bind(('127.0.0.1', 0))
        s.listen()
        port = s.getsockname()[1]
        p = graph.start(VIEW, 'anc_view', {'port': port})
        out, _ = p.communicate(timeout=60)
    assert p.returncode == 2
    assert f'cannot serve on 127.0.0.1:{port}' in out


def test_launch_with_view_and_record_writes_the_derived_topics_and_stops_its_view(tmp_path):
    from rosbags.rosbag2 import Reader

    port = free_port()
    bag = tmp_path / 'viewbag'
    r = subprocess.run([sys.executable, '-m', 'anc_core.cli', 'launch', '--algorithm',
                        'c_fxlms', '--seconds', '6', '--view', '--view-port', str(port),
                        '--record', str(bag)], env=graph.env(), capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    with pytest.raises(OSError):  # the view it started is gone with it
        socket.create_connection(('127.0.0.1', port), timeout=2).close()
    assert 'anc_view' in graph.json_lines(r.stdout, 'anc_view')[-1]
    with Reader(bag) as reader:  # the independent reader opens it
        topics = {c.topic: c for c in reader.connections}
        for t in qos.VIEW_DERIVED:
            assert topics[t].msgtype == 'std_msgs/msg/Float32MultiArray'
            assert topics[t].msgcount > 0, t
    # the bag layout names only topics of such a bag
    assert layouts.topics(layouts.build()['bag']) <= set(topics)
    from rclpy.serialization import deserialize_message
    from std_msgs.msg import Float32MultiArray

    with Reader(bag) as reader:
        conn = [c for c in reader.connections if c.topic == '/anc/view/spectrum']
        last = None
        for _c, _t, raw in reader.messages(connections=conn):
            last = deserialize_message(raw, Float32MultiArray)
        nr = [deserialize_message(raw, Float32MultiArray) for _c, _t, raw in
              reader.messages([c for c in reader.connections if c.topic == '/anc/view/nr_1s'])]
    dims = [(d.label, d.size) for d in last.layout.dim]
    assert dims == [('row', 1 + 2 * 2), ('bin', layouts.BINS)]
    a = np.array(last.data).reshape(5, layouts.BINS)
    assert a[0, -1] == 1000.0 and np.all(np.isfinite(a))
    assert min(nr[-1].data) > 10


def test_the_shipped_layouts_are_the_built_ones_and_name_only_served_channels():
    files = layouts.shipped()
    docs = {k: json.loads(p.read_text()) for k, p in files.items()}
    assert docs == layouts.build()
    assert layouts.topics(docs['live']) <= set(CHANNELS)
    assert {'/anc/view/nr', '/anc/view/spectrum', '/anc/view/drive',
            '/anc/view/events'} <= layouts.topics(docs['live'])
    recorded = {qos.REFERENCE, qos.ERROR, qos.DRIVE, qos.DISTURBANCE, qos.CONFIG,
                qos.METRICS, qos.DIAGNOSTICS, qos.CLOCK, *qos.VIEW_DERIVED}
    assert layouts.topics(docs['bag']) <= recorded
    r = subprocess.run([sys.executable, '-m', 'anc_core.cli', 'view', '--layout'],
                       env=graph.env(), capture_output=True, text=True, timeout=60)
    assert r.returncode == 0
    assert {line.split(': ', 1)[1] for line in r.stdout.splitlines()} == \
        {str(p) for p in files.values()}


def test_the_view_of_a_replayed_bag_shows_the_bags_own_nr():
    from anc_bringup import session
    from anc_core import metrics

    sample = pathlib.Path(__file__).resolve().parents[2] / 'bags' / 'sample'
    s = session.load(sample)
    want = metrics.nr_db(s.d, s.e, tail=0.1)  # the bag's last second (10-s session)
    port = free_port()
    view = graph.start(VIEW, 'anc_view', {'port': port})
    try:
        c = Client(port)
        assert graph.wait_for_node('anc_view', 30)
        time.sleep(1.0)  # its subscriptions matched before the first frame is played
        rp = subprocess.run([sys.executable, '-m', 'anc_core.cli', 'replay', str(sample),
                             '--rate', '2'], env=graph.env(), capture_output=True, text=True,
                            timeout=120)
        assert rp.returncode == 0, rp.stderr[-2000:]
        nr = c.get('/anc/view/nr', lambda m: m['t_s'] == 10.0)
        assert np.allclose(nr['nr_1s_db'], want, atol=0.5), (nr['nr_1s_db'], want)
        c.close()
    finally:
        graph.stop(view)
