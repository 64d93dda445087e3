"""``anc_replay``: republishes a bag, like ``ros2 bag play``.

Every recorded topic (or those in ``topics``) gets a publisher of its recorded type with the
reliability and durability its publishers offered; messages go out serialized, unchanged,
paced by the session time divided by ``rate`` (0 = as fast as possible), /clock included,
so a controller or any ROS tool consumes them as if live: ``pace`` session (the default)
follows the stamps of the frames and /clock, so that a 60-s session plays in 60 s / rate
whatever the recording took (a lockstep session is recorded faster than real time);
``pace`` log follows the recorded log times (the recording's own wall clock). ``loop`` repeats the
bag; ``wait_for_subscribers`` holds the start until every topic has that many.
"""

from __future__ import annotations

import sys
import time

import rclpy
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from . import bag, graphparams, nodemain, qos
from .params import declare
from .recorder import STAMPED_TOPICS, frame_stamp_ns, import_type


def _qos(profiles: list[dict], topic: str = '') -> QoSProfile:
    """The recorded publishers' reliability and durability; without a record, the graph's
    own (/anc/config transient local, so that the recorder and the controller match it)."""
    p = profiles[0] if profiles else (
        {'durability': 'transient_local'} if topic == qos.CONFIG else {})
    rel = (ReliabilityPolicy.BEST_EFFORT if p.get('reliability') == 'best_effort'
           else ReliabilityPolicy.RELIABLE)
    dur = (DurabilityPolicy.TRANSIENT_LOCAL if p.get('durability') == 'transient_local'
           else DurabilityPolicy.VOLATILE)
    return QoSProfile(reliability=rel, durability=dur, history=HistoryPolicy.KEEP_LAST,
                      depth=1000)


class Replay(Node):
    def __init__(self):
        super().__init__('anc_replay')
        g = declare(self, graphparams.REPLAY)  # names, types and ranges checked
        if not g['bag']:
            raise ValueError('parameter bag is required')
        self.g = g
        self.reader = bag.BagReader(g['bag'])
        wanted = [t for t in g['topics'] if t]
        unknown = sorted(set(wanted) - set(self.reader.topics))
        if unknown:
            raise ValueError(f'topics not in the bag: {unknown}; it has '
                             f'{sorted(self.reader.topics)}')
        self.topics = wanted or sorted(self.reader.topics)
        self.pubs = {}
        for t in self.topics:
            info = self.reader.topics[t]
            self.pubs[t] = self.create_publisher(import_type(info.type), t, _qos(info.qos, t))
        self.counts = dict.fromkeys(self.topics, 0)
        self.loops = 0
        self.play_s = 0.0
        self.first_ns = self.last_ns = None
        if float(g['rate']) == 0:
            self.paced_by = 'unpaced'
        elif g['pace'] == 'session' and STAMPED_TOPICS & set(self.reader.topics):
            self.paced_by = (f'session time (stamps of '
                             f'{", ".join(sorted(STAMPED_TOPICS & set(self.reader.topics)))})')
        else:
            self.paced_by = 'log time (as recorded)'
            if g['pace'] == 'session':
                self.get_logger().warn('no stamped topic (frames, /clock) in the bag: paced '
                                       'by log time')
        self.get_logger().info(f'replaying {g["bag"]} ' + (
            'unpaced (rate 0: as fast as possible)' if not g['rate'] else
            f'at rate {float(g["rate"]):g}, paced by {self.paced_by}'))

    def wait(self):
        n = int(self.g['wait_for_subscribers'])
        t_end = time.monotonic() + float(self.g['wait_timeout_s'])
        while n > 0 and time.monotonic() < t_end:
            if all(p.get_subscription_count() >= n for p in self.pubs.values()):
                time.sleep(0.3)  # let discovery settle on both sides
                return
            time.sleep(0.05)
        if n > 0:
            raise TimeoutError(f'fewer than {n} subscribers on some topic after '
                               f'{self.g["wait_timeout_s"]} s')

    def play(self):
        """Publish the messages in their recorded order, paced by session time (``pace``
        session: the stamps of the frames and /clock, each other message going out with the
        latest stamp before it) or by log time, divided by ``rate``."""
        rate = float(self.g['rate'])
        by_session = self.g['pace'] == 'session'
        stamped = STAMPED_TOPICS & set(self.reader.topics) if by_session else set()
        read = sorted(set(self.topics) | stamped)
        t_start = time.monotonic()
        while rclpy.ok():
            t_wall0 = time.monotonic()
            t0 = now = None
            for m in self.reader.messages(read):
                if not by_session:
                    now = m.log_time
                elif m.topic in stamped:
                    try:
                        st = frame_stamp_ns(m.data)
                    except ValueError:
                        st = None
                    if st is not None:
                        now = st if now is None else max(now, st)
                        self.first_ns = st if self.first_ns is None else min(self.first_ns,
                                                                              st)
                        self.last_ns = now
                if rate > 0 and now is not None:
                    t0 = now if t0 is None else t0
                    delay = t_wall0 + (now - t0) / 1e9 / rate - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                if m.topic in self.pubs:
                    self.pubs[m.topic].publish(m.data)
                    self.counts[m.topic] += 1
            self.loops += 1
            self.play_s = time.monotonic() - t_start
            if not self.g['loop']:
                return

    def report(self) -> dict:
        out = {'published': self.counts, 'loops': self.loops, 'play_s': round(self.play_s, 4),
               'paced_by': self.paced_by, 'rate': float(self.g['rate'])}
        if self.first_ns is not None:  # the span of the session's stamps (the last frame's
            out['session_stamps_s'] = [self.first_ns / 1e9, self.last_ns / 1e9]  # start)
        return out


def _play(node: Replay):
    node.wait()
    node.play()
    time.sleep(0.5)  # reliable delivery of the last messages


def main(args=None):
    return nodemain.run('anc_replay', Replay, _play, Replay.report, lambda n: n.reader.close(),
                        (ValueError, TimeoutError, bag.BagError), args)


if __name__ == '__main__':
    sys.exit(main())
