"""``anc_view``: a session, live in Foxglove (the Foxglove SDK's WebSocket server).

Subscribes /anc/config, /diagnostics and the simulator's /anc/monitor (blocks of e, d and u
as played, about 20 a second however fast the loop runs); only where no simulator
streams it (a real stack's audio node, a replayed bag) /anc/error, /anc/disturbance and
/anc/drive (best effort). All raw: decoded from their bytes, never built as messages.
The lockstep loop's publishers deliver synchronously, so a subscriber per frame topic is a
delivery per frame on the loop's path: it made the graph 27 % slower (c_fxlms on room,
5 alternating pairs of 30-s sessions), where the monitor stream keeps it within the
target (``make bench``). A lockstep simulator waits for the view with its ``monitors``
parameter. Serves :data:`anc_core.liveview.CHANNELS` as JSON channels with JSON schemas
(``anc_core.liveview.SCHEMAS``) on ``ws://host:port``, subprotocol ``foxglove.sdk.v1``, for
Foxglove's "Open connection" (with the layout ``share/anc_bringup/layouts/anc.json``).

The numbers are :class:`anc_core.liveview.LiveView`'s; this file decodes, forwards and
logs. Rates are limited: NR, drive levels, status and events at most ``rate_hz``, spectra
``spectrum_hz``, the configuration once a second; a channel whose values did not change is
logged again once a second, so that a client that connects after the session ended still
gets its last values. A new session (another source on /anc/config) starts the numbers
afresh; the view outlives every session and stops on SIGINT or SIGTERM (or after
``seconds``).

``republish``: the derived values also go out as ROS topics (:data:`REPUBLISHED`), at
``rate_hz`` and ``spectrum_hz`` of session time, which a recorder writes into its bag:
``/anc/view/nr_1s``, ``nr_total``, ``emse`` (dB per mic), ``drive_rms``, ``drive_peak`` (dB
re the output limit per loudspeaker), all ``std_msgs/Float32MultiArray`` of K values (NaN
where unknown), and ``/anc/view/spectrum``, a Float32MultiArray of (1 + 2K) rows of
:data:`anc_core.liveview.NPERSEG` // 2 + 1 bins: the frequencies (Hz), then per mic the
error's and the disturbance's PSD (dB).
"""

from __future__ import annotations

import json
import math
import os
import resource
import sys
import threading
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.node import Node
from sensor_msgs.msg import Image
from std_msgs.msg import Float32MultiArray, MultiArrayDimension, String

from anc_core.liveview import CHANNELS, SCHEMAS, LiveView
from anc_core.session import SessionConfig, SessionError

from . import codec, diag, graphparams, nodemain, qos
from .params import declare

# topic: the field of the live message it carries
REPUBLISHED = dict(zip(qos.VIEW_DERIVED[:5], ('nr_1s_db', 'nr_total_db', 'emse_db',
                                              'rms_db_re_limit', 'peak_db_re_limit'),
                               strict=True))
SPECTRUM_TOPIC = qos.VIEW_DERIVED[5]
REPUBLISHED_TOPICS = qos.VIEW_DERIVED
RELOG_S = 1.0  # an unchanged channel is logged again this often
FAST = ('/anc/view/nr', '/anc/view/drive', '/anc/view/status', '/anc/view/events')


def _floats(values) -> np.ndarray:
    return np.array([np.nan if v is None else v for v in values], dtype=np.float32)


def multiarray(rows: np.ndarray, labels=('value',)) -> Float32MultiArray:
    """A Float32MultiArray of a 1-D or 2-D array, its layout naming the dimensions."""
    a = np.atleast_1d(np.asarray(rows, dtype=np.float32))
    msg = Float32MultiArray(data=codec.float_array(a.ravel()))
    stride = a.size
    for n, label in zip(a.shape, labels, strict=True):
        msg.layout.dim.append(MultiArrayDimension(label=label, size=int(n), stride=stride))
        stride //= max(int(n), 1)
    return msg


class ViewNode(Node):
    def __init__(self):
        super().__init__('anc_view')
        import foxglove

        g = self.cfg = declare(self, graphparams.VIEW)
        self.view = LiveView()
        self.ctx = foxglove.Context()
        try:
            self.server = foxglove.start_server(name='anc_view', host=g['host'],
                                                port=g['port'], context=self.ctx)
        except RuntimeError as exc:
            raise ValueError(f"cannot serve on {g['host']}:{g['port']}: {exc}") from None
        self.port = self.server.port
        self.channels = {
            topic: foxglove.Channel(topic, schema=foxglove.Schema(
                name=SCHEMAS[topic][0], encoding='jsonschema',
                data=json.dumps(SCHEMAS[topic][1]).encode()), message_encoding='json',
                context=self.ctx)
            for topic in CHANNELS}
        self.logged = {t: 0 for t in CHANNELS}
        self.last_log = {t: 0.0 for t in CHANNELS}
        self.sessions = 0
        self.rejected = 0
        self.every = diag.Every(5.0)
        self.create_subscription(String, qos.CONFIG, self.on_config, qos.CONFIG_QOS)
        # reliable: about 20 blocks a second, retransmitted by DDS when lost, not in the
        # simulator's publish call
        self.create_subscription(Image, qos.MONITOR_STREAM, self.on_monitor, qos.FRAMES,
                                 raw=True)
        self.frame_subs = []  # the frame topics, when no simulator streams /anc/monitor
        self.create_timer(1.0, self.choose_source)
        self.create_subscription(DiagnosticArray, qos.DIAGNOSTICS, self.on_diagnostics,
                                 qos.STATUS)
        self.pubs = {}
        if g['republish']:
            self.pubs = {t: self.create_publisher(Float32MultiArray, t, qos.DERIVED)
                         for t in REPUBLISHED_TOPICS}
        self.create_timer(1.0 / g['rate_hz'], self.tick)
        self.create_timer(1.0 / g['spectrum_hz'], self.tick_spectrum)
        self.create_timer(RELOG_S, lambda: self.log('/anc/view/config', force=True))
        self.started = time.monotonic()
        self.stop = threading.Event()  # SIGINT or SIGTERM: the view ends between callbacks
        self.next_at = [0.0, 0.0]  # session time of the next republished values, spectrum
        self.get_logger().info(f'Foxglove live view on ws://{g["host"]}:{self.port} '
                               f'(Foxglove: Open connection, Foxglove WebSocket)')

    # -- inputs ---------------------------------------------------------------------------
    def on_config(self, msg: String):
        try:
            cfg = SessionConfig.from_json(msg.data)
        except SessionError as exc:
            self.get_logger().error(f'bad /anc/config: {exc}')
            return
        if self.view.configure(cfg):
            self.sessions += 1
            self.next_at = [0.0, 0.0]
            self.choose_source()
            self.get_logger().info(f'session {cfg.source or "?"}: {cfg.paths_name}, fs '
                                   f'{cfg.fs}, K {cfg.K}, N {cfg.N}')
            for t in CHANNELS:
                self.log(t, force=True)

    def choose_source(self):
        """The simulator's /anc/monitor blocks when it has a publisher, else the frame
        topics (a real stack's audio node, a replayed bag): subscribed only then."""
        streamed = self.count_publishers(qos.MONITOR_STREAM) > 0
        if streamed and self.frame_subs:
            for sub in self.frame_subs:
                self.destroy_subscription(sub)
            self.frame_subs = []
            self.get_logger().info('the simulator streams /anc/monitor: frames from there')
        elif not streamed and not self.frame_subs and self.view.cfg is not None:
            self.frame_subs = [
                self.create_subscription(Image, topic, self.on_frame(what), qos.MONITOR,
                                         raw=True)
                for what, topic in (('error', qos.ERROR), ('disturbance', qos.DISTURBANCE),
                                    ('drive', qos.DRIVE))]
            self.get_logger().info('no /anc/monitor: subscribed to the frame topics')

    def on_monitor(self, data: bytes):
        s = self.view.cfg
        if s is None:
            return
        got = self.decode(data, 'monitor', 3 * s.K if s.publish_disturbance else 2 * s.K,
                          frames=True)
        if got is None:
            return
        b, a = got
        K, N = s.K, s.N
        M = a.shape[1] // N
        i = 0
        while i < M:  # republish: cut at the times due, so a long block gives them all
            j = M if not self.pubs else \
                min(M, max(i + 1, math.ceil(min(self.next_at) * s.fs / N - 1e-9) - b))
            c = a[:, i * N:j * N]
            self.view.block(b + i, c[:K], c[K:2 * K] if s.publish_disturbance else None,
                            c[-K:])
            self.republish_due()
            i = j

    def decode(self, data: bytes, what: str, rows: int, frames: bool = False):
        """(frame index, array) of a raw frame or monitor block, or None: dropped, counted,
        and said at most every 5 s."""
        s = self.view.cfg
        try:
            return codec.decode_cdr(data, rows, s.N, s.fs, what, frames=frames)
        except codec.CodecError as exc:
            self.rejected += 1
            if self.every(what, time.monotonic()) is not None:
                self.get_logger().warn(f'dropped a {what} frame: {exc} ({self.rejected} so '
                                       f'far)')
            return None

    def on_frame(self, what: str):
        feed = getattr(self.view, what)

        def cb(data: bytes):
            s = self.view.cfg
            if s is None:
                return
            got = self.decode(data, what, s.K)
            if got is not None:
                feed(*got)
                self.republish_due()
        return cb

    def on_diagnostics(self, msg: DiagnosticArray):
        for st in msg.status:
            kv = {v.key: v.value for v in st.values}
            name = diag.canonical(st.name)
            if name == diag.EVENT:
                self.view.event(kv, st.message)
            elif name.endswith(': status'):
                self.view.status(name.removesuffix(': status'), kv)

    # -- outputs --------------------------------------------------------------------------
    def log(self, topic: str, force: bool = False):
        now = time.monotonic()
        if not force and topic not in self.view.changed and \
                now - self.last_log[topic] < RELOG_S:
            return None
        self.view.changed.discard(topic)
        m = self.view.message(topic)
        self.channels[topic].log(m)
        self.logged[topic] += 1
        self.last_log[topic] = now
        return m

    def tick(self):
        for topic in FAST:
            self.log(topic)
        if self.cfg['seconds'] and time.monotonic() - self.started >= self.cfg['seconds']:
            self.stop.set()

    def tick_spectrum(self):
        self.log('/anc/view/spectrum')

    def republish_due(self):
        """``republish``: the derived values at ``rate_hz`` and ``spectrum_hz`` of *session*
        time (a lockstep session runs faster than the wall clock: its bag gets as many per
        simulated second as a realtime one), after the frames that reach that time."""
        t = self.view.t_s()
        if not self.pubs or t is None:
            return
        if t >= self.next_at[0]:
            self.next_at[0] = t + 1.0 / self.cfg['rate_hz']
            m = {**self.view.nr(), **self.view.drive_levels()}
            for topic, field in REPUBLISHED.items():
                if m[field]:
                    self.pubs[topic].publish(multiarray(_floats(m[field]), ('channel',)))
        if t >= self.next_at[1]:
            m = self.view.spectrum()
            if m['freq_hz']:
                self.next_at[1] = t + 1.0 / self.cfg['spectrum_hz']
                rows = [_floats(m['freq_hz'])]
                for mic in m['mics']:
                    rows.append(_floats(mic['error_db']))
                    rows.append(_floats(mic['disturbance_db'] or [None] * len(rows[0])))
                self.pubs[SPECTRUM_TOPIC].publish(multiarray(np.array(rows), ('row', 'bin')))

    # -- the process ----------------------------------------------------------------------
    def spin(self):
        nodemain.spin(self, self.stop)

    def report(self) -> dict:
        ru = resource.getrusage(resource.RUSAGE_SELF)
        return {'port': self.port, 'sessions': self.sessions,
                'cpu_s': round(ru.ru_utime + ru.ru_stime, 3),
                'frames': self.view.frames_paired if self.view.cfg else 0,
                'rejected_frames': self.rejected, 'logged': self.logged,
                'nr_1s_db': self.view.nr()['nr_1s_db']}

    def finish(self):
        self.server.stop()


NICE = 10  # the view yields the cores to the loop's nodes


def main(args=None):
    os.nice(NICE)  # before rclpy: every thread of the process (DDS, the server) inherits it
    return nodemain.run('anc_view', ViewNode, ViewNode.spin, ViewNode.report,
                        ViewNode.finish, (ValueError,), args, graceful=lambda n: n.stop)


if __name__ == '__main__':
    sys.exit(main())
