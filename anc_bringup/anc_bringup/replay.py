"""``anc_replay``: republishes a bag, like ``ros2 bag play``.

Every recorded topic (or those in ``topics``) gets a publisher of its recorded type with the
reliability and durability its publishers offered; messages go out serialized, unchanged,
paced by their recorded log times divided by ``rate`` (0 = as fast as possible), /clock
included, so a controller or any ROS tool consumes them as if live. ``loop`` repeats the
bag; ``wait_for_subscribers`` holds the start until every topic has that many.
"""

from __future__ import annotations

import sys
import time

import rclpy
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from . import bag, nodemain, qos
from .recorder import _import_type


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
        d = ParameterDescriptor
        self.declare_parameter('bag', '', d(description='bag directory or .mcap file'))
        self.declare_parameter('rate', 1.0, d(description='speed factor, 0 = unpaced, '
                                                          '0..1000'))
        self.declare_parameter('topics', [''], d(description='topics to play ([""] = all)'))
        self.declare_parameter('loop', False, d(description='repeat the bag'))
        self.declare_parameter('wait_for_subscribers', 0,
                               d(description='subscribers each topic needs before playing'))
        self.declare_parameter('wait_timeout_s', 30.0, d(description='max wait for them'))
        g = {n: self.get_parameter(n).value for n in ('bag', 'rate', 'topics', 'loop',
                                                      'wait_for_subscribers',
                                                      'wait_timeout_s')}
        if not g['bag']:
            raise ValueError('parameter bag is required')
        if not 0 <= float(g['rate']) <= 1000:
            raise ValueError(f'rate must be in 0..1000, got {g["rate"]}')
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
            self.pubs[t] = self.create_publisher(_import_type(info.type), t, _qos(info.qos, t))
        self.counts = dict.fromkeys(self.topics, 0)
        self.loops = 0
        self.play_s = 0.0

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
        rate = float(self.g['rate'])
        t_start = time.monotonic()
        while rclpy.ok():
            t_wall0 = time.monotonic()
            t_bag0 = None
            for m in self.reader.messages(self.topics):
                if t_bag0 is None:
                    t_bag0 = m.log_time
                if rate > 0:
                    due = t_wall0 + (m.log_time - t_bag0) / 1e9 / rate
                    delay = due - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                self.pubs[m.topic].publish(m.data)
                self.counts[m.topic] += 1
            self.loops += 1
            self.play_s = time.monotonic() - t_start
            if not self.g['loop']:
                return


def _play(node: Replay):
    node.wait()
    node.play()
    time.sleep(0.5)  # reliable delivery of the last messages


def main(args=None):
    return nodemain.run(
        'anc_replay', Replay, _play,
        lambda n: {'published': n.counts, 'loops': n.loops, 'play_s': round(n.play_s, 4)},
        lambda n: n.reader.close(), (ValueError, TimeoutError, bag.BagError), args)


if __name__ == '__main__':
    sys.exit(main())
