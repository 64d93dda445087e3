"""anc_sim: the acoustic plant as a ROS 2 node.

Publishes /anc/reference (R x N), /anc/error and /anc/disturbance (K x N) as 32FC1
Image frames stamped with their first sample's time, /anc/config (transient local JSON)
and /clock, and, while it has a subscriber (a live view), /anc/monitor: a block per
1 / ``monitor_hz`` of wall time (at most ``monitor_frames`` frames) of e, d (when
published) and u as played, (3K or 2K) x (frames x N); subscribes /anc/drive (K x N).

A thin adapter over :class:`anc_core.simloop.SimLoop` (the lockstep and realtime
sessions: when a frame is published, how long a drive is waited for, what plays when it
is missing, when the session ends) and its :class:`anc_core.simruntime.SimRuntime` (the
plant, the drive gate, the counts): this file declares parameters, decodes and encodes
frames, counts peers, and publishes.
"""

from __future__ import annotations

import anc_bringup.loopenv  # noqa: F401  (first: the loop's BLAS and DDS settings)

# isort: split

import gc
import threading
import time
import uuid

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import SingleThreadedExecutor
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Image
from std_msgs.msg import String

from anc_bringup import codec, diag, graphparams, nodemain, qos
from anc_bringup.params import declare
from anc_core import health, pathsets, runtime
from anc_core.session import SessionConfig, default_frame
from anc_core.simloop import SimLoop, SimLoopConfig
from anc_core.simruntime import SimRuntime


class SimNode(Node):
    def __init__(self):
        super().__init__('anc_sim')
        # the table is graphparams.SIM; a name not in it stops the node (exit 2)
        g = self.cfg = declare(self, graphparams.SIM, read_only=True)  # choices included
        ps = self.ps = pathsets.resolve(g['paths'], fs=g['fs'] or None)
        N = g['frame_size'] or default_frame(g['mode'])
        self.rt = SimRuntime(SessionConfig.for_paths(
            ps, N, paths=g['paths'], scenario=g['scenario'], mode=g['mode'],
            noise=g['noise'], seed=g['seed'], seconds=g['seconds'], eta_db=g['eta_db'],
            publish_disturbance=g['publish_disturbance'], source=uuid.uuid4().hex[:12],
            secondary_change=g['secondary_change'], loudspeaker=g['loudspeaker'],
            io_latency=g['io_latency_frames'] * N if g['mode'] == 'realtime'
            else 0),
            ps, max_drive=g['max_drive'], keep_signals=bool(g['save']),
            max_timeouts=g['max_drive_timeouts'])
        self.session = self.rt.session
        self.fs, self.N, self.K = ps.fs, self.rt.N, ps.K
        self.pubs = {what: self.create_publisher(Image, topic, qos.FRAMES) for what, topic in
                     (('reference', qos.REFERENCE), ('error', qos.ERROR),
                      ('disturbance', qos.DISTURBANCE))}
        self.pub_cfg = self.create_publisher(String, qos.CONFIG, qos.CONFIG_QOS)
        self.pub_clock = self.create_publisher(Clock, qos.CLOCK, qos.STATUS)
        self.pub_diag = self.create_publisher(DiagnosticArray, qos.DIAGNOSTICS, qos.STATUS)
        self.pub_monitor = self.create_publisher(Image, qos.MONITOR_STREAM, qos.FRAMES)
        self.create_subscription(Image, qos.DRIVE, self.on_drive, qos.FRAMES)
        self.loop = SimLoop(self.rt, self, SimLoopConfig(
            startup_timeout_s=g['startup_timeout_s'], drive_timeout_s=g['drive_timeout_s'],
            io_latency_frames=g['io_latency_frames'], clock_slip=g['clock_slip'],
            monitor_frames=g['monitor_frames'], monitor_hz=g['monitor_hz']), self.get_logger())
        self.saved = False
        self.ex = None  # the executor that spin() serves (lockstep)
        self.pub_cfg.publish(String(data=self.session.to_json()))
        self.get_logger().info(
            f'{g["mode"]} session: {ps.name} ({ps.digest()[:12]}), {g["noise"]}, '
            + (f'{g["seconds"]:g} s, N = {self.N}, {self.rt.nframes} frames' if g['seconds']
               else f'N = {self.N}, until stopped (SIGINT or SIGTERM)'))
        self.rate = health.FrameRate()
        self.create_timer(1.0, self.publish_diagnostics)

    # -- the wire of the loop ---------------------------------------------------------------
    def on_drive(self, msg: Image):
        try:
            b, u = codec.decode_frame(msg, self.K, self.N, self.fs, 'drive')
        except codec.CodecError as exc:
            self.rt.malformed()
            self.loop.warn_every('malformed', str(exc))
            return
        why = self.rt.offer(b, u, runtime.split_frame_id(msg.header.frame_id)[1])
        if why:
            self.loop.warn_every('rejected', f'rejected drive for frame {b}: {why} '
                                             f'({self.rt.counts["rejected_drives"]} so far)')

    def send(self, what: str, frame, b: int):
        self.pubs[what].publish(codec.to_msg(frame, b * self.N, self.fs,
                                             f'{what}@{self.session.source}'))

    def monitored(self) -> bool:
        return self.pub_monitor.get_subscription_count() > 0

    def monitor(self, block, b: int):
        self.pub_monitor.publish(codec.to_msg(block, b * self.N, self.fs,
                                              f'monitor@{self.session.source}'))

    def clock(self, b: int):
        self.pub_clock.publish(Clock(clock=codec.stamp_of(b * self.N, self.fs)))

    def spin(self, timeout_s: float):
        self.ex.spin_once(timeout_sec=timeout_s)

    def peers_ready(self) -> bool:
        m = self.cfg['min_subscribers']
        # The simulator's own drive subscription counts: a recorder makes it 2.
        return (self.count_subscribers(qos.REFERENCE) >= m
                and self.count_publishers(qos.DRIVE) > 0
                and self.count_subscribers(qos.ERROR) >= m
                and self.count_subscribers(qos.DISTURBANCE) >= m - 1
                and self.count_subscribers(qos.DRIVE) >= m
                and self.count_subscribers(qos.MONITOR_STREAM) >= self.cfg['monitors'])

    def controller_present(self) -> bool:
        return self.count_publishers(qos.DRIVE) > 0

    def ended(self):
        self.publish_diagnostics()
        self.save()

    def save(self):
        if self.cfg['save'] and not self.saved:
            self.rt.save(self.cfg['save'])
            self.saved = True

    def publish_diagnostics(self):
        c, now = self.rt.counts, time.monotonic()
        bad = c['drive_timeouts'] + c['deadline_misses']
        if c['frames']:  # the session runs: its frames published
            self.rate.tick(now, c['frames'] - self.rate.total)
        hz = self.fs / self.N if self.cfg['mode'] == 'realtime' else None
        self.pub_diag.publish(diag.report(
            'anc_sim', f"{self.cfg['mode']}: frame {c['frames']}/{self.rt.nframes or 'inf'}",
            {**c, 'paths': self.ps.name}, diag.WARN if bad else diag.OK, self.rate, hz,
            sample=c['frames'] * self.N, fs=self.fs))


    def run_session(self) -> int:
        """The session to its end (a signal: the next frame), in this thread. Lockstep spins
        here only: the events executor is the fastest there; realtime publishes from its
        clock thread while this one spins: the standard executor is thread-safe."""
        gc.freeze()  # start-up objects leave the collector's work (fewer pauses)
        loop, lockstep = self.loop, self.cfg['mode'] == 'lockstep'
        self.ex = EventsExecutor() if lockstep else SingleThreadedExecutor()
        self.ex.add_node(self)
        if lockstep:
            loop.run_lockstep()
            return loop.exit_code
        if not loop.wait_for_controller(self.cfg['startup_timeout_s']) \
                and not loop.done.is_set():
            self.get_logger().warn('no controller yet: starting the clock anyway')
        worker = threading.Thread(target=loop.run_realtime, daemon=True)
        worker.start()
        while rclpy.ok() and not loop.done.is_set():
            self.ex.spin_once(timeout_sec=0.05)
        worker.join()
        return loop.exit_code

    def interrupted(self):
        """A second signal: no report; the signals kept so far are still saved."""
        self.loop.done.set()
        self.save()


def main(args=None):
    return nodemain.run('anc_sim', SimNode, SimNode.run_session, None,
                        lambda n: n.rt.close(), errors=(ValueError, OSError), args=args,
                        graceful=lambda n: n.loop.done, interrupted=SimNode.interrupted)


if __name__ == '__main__':
    raise SystemExit(main())
