"""``anc_record``: records ANC sessions to a rosbag2 bag (MCAP), like ``ros2 bag record``.

Subscribes serialized (no decoding) to every topic in ``topics``; the frame topics with
RELIABLE, KEEP_LAST ``queue_depth``; /anc/config TRANSIENT_LOCAL (so a late start still gets
it). Each topic's channel is created at its first message, with the offered QoS profiles
and type hash of its publishers as the graph reports them. Counts what it wrote per topic,
checks the stamps of the frame topics for gaps (a lost frame), and on SIGINT/SIGTERM
writes what is still queued for it (until nothing came for 0.3 s, at most 5 s; a second
signal stops it at once), finalizes the bag and prints one JSON report line.

Loss on SIGKILL is bounded by ``max_loss_s`` seconds of *session* time: the open chunk is
closed (compressed, written, flushed to the OS, and fsynced by a helper thread) before a
frame or /clock message whose stamp would make the stamps buffered in it span
``max_loss_s`` or more, and whenever it reaches ``chunk_kib``. A SIGKILL therefore loses
only the open chunk: less than ``max_loss_s`` of stamps, i.e. at most
``max_loss_s * fs / N + 1`` frames of each frame topic (with the messages logged between
them), plus what was still in flight to the recorder; ``anc bag repair`` recovers every
complete chunk. The stamps are the session's (the frames' header stamps, /clock), not the
wall clock, so the bound holds at any lockstep speed; a session that stalls keeps its
open chunk until the next frame (or SIGINT/SIGTERM, which finalize the bag).
"""

from __future__ import annotations

import json
import struct
import sys
import threading
import time

from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from . import bag, graphparams, nodemain, qos
from .params import declare

TYPES = {qos.REFERENCE: 'sensor_msgs/msg/Image', qos.ERROR: 'sensor_msgs/msg/Image',
         qos.DRIVE: 'sensor_msgs/msg/Image', qos.DISTURBANCE: 'sensor_msgs/msg/Image',
         qos.CONFIG: 'std_msgs/msg/String', qos.METRICS: 'std_msgs/msg/Float32MultiArray',
         qos.DIAGNOSTICS: 'diagnostic_msgs/msg/DiagnosticArray',
         qos.CLOCK: 'rosgraph_msgs/msg/Clock',
         qos.TRANSITIONS: 'lifecycle_msgs/msg/TransitionEvent',
         # anc_view's derived values (republish)
         **{t: 'std_msgs/msg/Float32MultiArray' for t in qos.VIEW_DERIVED}}
DEFAULT_TOPICS = graphparams.RECORDER['topics'][0]
FRAME_TOPICS = {qos.REFERENCE, qos.ERROR, qos.DRIVE, qos.DISTURBANCE}
# Topics whose messages carry the session time first (std_msgs/Header, or /clock's Time).
STAMPED_TOPICS = FRAME_TOPICS | {qos.CLOCK}


def import_type(type_name: str):
    pkg, ns, name = type_name.split('/')
    mod = __import__(f'{pkg}.{ns}', fromlist=[name])
    return getattr(mod, name)


def frame_stamp_ns(data: bytes) -> int:
    """header.stamp of a serialized (CDR little-endian) std_msgs/Header-first message."""
    if len(data) < 12 or data[1] != 1:
        raise ValueError('not a little-endian CDR message with a header')
    sec, nsec = struct.unpack_from('<iI', data, 4)
    return sec * 1_000_000_000 + nsec


def cdr_string(data: bytes) -> str:
    """The single string field of a serialized std_msgs/String."""
    (n,) = struct.unpack_from('<I', data, 4)
    return data[8:8 + n - 1].decode()


class Recorder(Node):
    def __init__(self):
        super().__init__('anc_record')
        g = declare(self, graphparams.RECORDER)  # names, types and ranges checked
        if not g['output']:
            raise ValueError('parameter output (the bag directory) is required')
        self.max_loss_s = float(g['max_loss_s'])
        topics = list(g['topics'])
        bad = [t for t in topics if not t.startswith('/')]
        if bad:
            raise ValueError(f'topics must be absolute names, got {bad}')
        self.depth = int(g['queue_depth'])
        self.first = [t for t in g['wait_for'] if t]
        missing = sorted(set(self.first) - set(topics))
        if missing:
            raise ValueError(f'wait_for topics {missing} are not in topics')
        # the bag is created once every parameter passed its checks
        self.writer = bag.BagWriter(g['output'], compression=g['compression'],
                                    chunk_size=int(g['chunk_kib']) * 1024,
                                    max_span_s=self.max_loss_s, fsync=True)
        self.pending = [t for t in topics]
        self.subs = {}
        self.last_stamp: dict[str, int] = {}
        self.first_stamp: dict[str, int] = {}
        self.step_ns: dict[str, int] = {}
        self.frame_ns: int | None = None
        self.gaps: dict[str, list] = {}
        self.dropped = 0
        self.received = 0
        self.stop = threading.Event()  # SIGINT / SIGTERM: drain, then finalize
        self.subscribe_known()
        self.create_timer(0.2, self.subscribe_known)
        self.create_timer(float(g['flush_period_s']), self.writer.flush)
        self.get_logger().info(f'recording {", ".join(topics)} to {self.writer.path}')

    def qos_for(self, topic: str) -> QoSProfile:
        if topic == qos.CONFIG:
            return qos.CONFIG_QOS
        if topic in qos.VIEW_DERIVED:
            return qos.DERIVED
        return QoSProfile(reliability=ReliabilityPolicy.RELIABLE,
                          history=HistoryPolicy.KEEP_LAST, depth=self.depth,
                          durability=DurabilityPolicy.VOLATILE)

    def subscribe_known(self):
        if not self.pending:
            return
        graph = dict(self.get_topic_names_and_types())
        if self.first and all(t in self.subs for t in self.first):
            if all(self.subs[t].get_publisher_count() > 0 for t in self.first):
                self.first = []  # matched: now the rest
        for t in list(self.pending):
            if self.first and t not in self.first:
                continue
            type_name = TYPES.get(t) or (graph.get(t) or [None])[0]
            if type_name is None:
                continue
            cls = import_type(type_name)
            self.subs[t] = self.create_subscription(
                cls, t, lambda data, t=t, ty=type_name: self.on_message(t, ty, data),
                self.qos_for(t), raw=True)
            self.pending.remove(t)

    def endpoint_info(self, topic: str) -> tuple[list[dict], str]:
        infos = self.get_publishers_info_by_topic(topic)
        profiles = [bag.qos_dict(i.qos_profile) for i in infos]
        h = str(infos[0].topic_type_hash) if infos else ''
        return profiles, h

    def on_message(self, topic: str, type_name: str, data: bytes):
        now = time.time_ns()
        self.received += 1
        if topic not in self.writer.topics:
            profiles, h = self.endpoint_info(topic)
            self.writer.add_topic(topic, type_name, profiles, h)
        stamp = None
        if topic in STAMPED_TOPICS:
            try:
                stamp = frame_stamp_ns(data)
            except ValueError:
                pass
        self.writer.write(topic, data, now, stamp=stamp)
        if topic in FRAME_TOPICS and stamp is not None:
            self.check_gap(topic, stamp)
        elif topic == qos.CONFIG:
            try:
                cfg = json.loads(cdr_string(data))
                self.frame_ns = int(cfg['N']) * 1_000_000_000 // int(cfg['fs'])
            except (ValueError, KeyError, struct.error, ZeroDivisionError):
                pass

    def check_gap(self, topic: str, st: int):
        last = self.last_stamp.get(topic)
        self.last_stamp[topic] = st
        if last is None:
            self.first_stamp[topic] = st
            return
        step = self.frame_ns or self.step_ns.setdefault(topic, st - last)
        if step > 0 and st - last > step * 1.5:
            lost = round((st - last) / step) - 1
            self.dropped += lost
            g = self.gaps.setdefault(topic, [])
            if len(g) < 20:
                g.append({'after_ns': last, 'lost_frames': lost})

    def report(self) -> dict:
        return {'bag': str(self.writer.path),
                'topics': {t.name: t.count for t in self.writer.topics.values()},
                'messages': sum(t.count for t in self.writer.topics.values()),
                'chunks': self.writer.chunks, 'max_loss_s': self.max_loss_s,
                'stamp_gaps': self.gaps, 'lost_frames': self.dropped,
                'first_stamp_s': {t: v / 1e9 for t, v in self.first_stamp.items()},
                'never_seen': sorted(set(self.subs) - set(self.writer.topics))
                + sorted(self.pending)}

    def finish(self):
        self.writer.close()

    def spin(self):
        """Record until SIGINT or SIGTERM; then take what is still queued (until nothing
        came for ``DRAIN_IDLE_S``, at most ``DRAIN_MAX_S``) before the bag is finalized: a
        recorder that lags the session's last frames still writes them."""
        import rclpy

        ex = nodemain.spin(self, self.stop)
        t_end = time.monotonic() + DRAIN_MAX_S
        while rclpy.ok() and time.monotonic() < t_end:
            before = self.received
            ex.spin_once(timeout_sec=DRAIN_IDLE_S)
            if self.received == before:
                break


DRAIN_IDLE_S = 0.3
DRAIN_MAX_S = 5.0


def main(args=None):
    return nodemain.run('anc_record', Recorder, Recorder.spin, Recorder.report,
                        Recorder.finish, (ValueError, bag.BagError), args,
                        graceful=lambda n: n.stop)


if __name__ == '__main__':
    sys.exit(main())
