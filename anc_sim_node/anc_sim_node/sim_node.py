"""anc_sim: the acoustic plant as a ROS 2 node.

Publishes /anc/reference (R x N), /anc/error and /anc/disturbance (K x N) as 32FC1
Image frames stamped with their first sample's time, /anc/config (transient local JSON)
and /clock; subscribes /anc/drive (K x N).

lockstep: reference b, wait for drive b (timeout reported), error b, then b + 1; the
session ends after ``seconds`` and the node exits 0. realtime: a wall-clock timer at fs/N
frames per second; a drive that has not arrived when its frame must play is replaced by
silence and counted as a deadline miss on /diagnostics.
"""

from __future__ import annotations

import gc
import json
import os
import threading
import time
import uuid

os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')  # leave the other core to the controller
# Lockstep is a chain of small messages: synchronous publication cuts the latency of each
# hop (measured 7.3x vs 4.9x real time for c_fxlms). Read by rmw_fastrtps at init.
os.environ.setdefault('RMW_FASTRTPS_PUBLICATION_MODE', 'SYNCHRONOUS')

import numpy as np  # noqa: E402
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from rclpy.signals import SignalHandlerOptions
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import Image
from std_msgs.msg import String

from anc_bringup import codec, graphparams, qos
from anc_bringup.params import declare, exit_with_parent, stop_on_signals
from anc_core import paths, runtime
from anc_core.session import SessionConfig
from anc_core.simruntime import FrameClock, SimRuntime


class SimNode(Node):
    def __init__(self):
        super().__init__('anc_sim')
        # the table is graphparams.SIM; a name not in it stops the node (exit 2)
        g = declare(self, graphparams.SIM, read_only=True)
        self.cfg = g
        if g['mode'] not in graphparams.MODES:
            raise ValueError(f"mode must be 'lockstep' or 'realtime', got {g['mode']!r}")
        ps = paths.resolve(g['paths'], fs=g['fs'] or None)
        self.ps = ps
        self.rt = SimRuntime(SessionConfig.for_paths(
            ps, g['frame_size'], paths=g['paths'], scenario=g['scenario'], mode=g['mode'],
            noise=g['noise'], seed=g['seed'], seconds=g['seconds'], eta_db=g['eta_db'],
            publish_disturbance=g['publish_disturbance'], source=uuid.uuid4().hex[:12],
            secondary_change=g['secondary_change']),
            ps, max_drive=g['max_drive'], keep_signals=bool(g['save']),
            max_timeouts=g['max_drive_timeouts'])
        self.session = self.rt.session
        self.fs, self.N, self.K = ps.fs, self.rt.N, ps.K
        self.deferred = None  # (d, b): the disturbance frame still to publish

        self.pub_ref = self.create_publisher(Image, qos.REFERENCE, qos.FRAMES)
        self.pub_err = self.create_publisher(Image, qos.ERROR, qos.FRAMES)
        self.pub_dist = self.create_publisher(Image, qos.DISTURBANCE, qos.FRAMES)
        self.pub_cfg = self.create_publisher(String, qos.CONFIG, qos.CONFIG_QOS)
        self.pub_clock = self.create_publisher(Clock, qos.CLOCK, qos.STATUS)
        self.pub_diag = self.create_publisher(DiagnosticArray, qos.DIAGNOSTICS, qos.STATUS)
        self.create_subscription(Image, qos.DRIVE, self.on_drive, qos.FRAMES)

        self._warned: dict[str, float] = {}
        self.timed_from = 0  # frames before this one are not in wall_s
        self.done = threading.Event()
        self.t_start = time.perf_counter()
        self.exit_code = 0
        self.saved = False
        self.pub_cfg.publish(String(data=self.session.to_json()))
        self.get_logger().info(
            f'{g["mode"]} session: {ps.name} ({ps.digest()[:12]}), {g["noise"]}, '
            + (f'{g["seconds"]:g} s, N = {self.N}, {self.rt.nframes} frames' if g['seconds']
               else f'N = {self.N}, until stopped (SIGINT or SIGTERM)'))
        self.create_timer(1.0, self.publish_diagnostics)

    @property
    def counts(self):
        return self.rt.counts

    # -- wire --------------------------------------------------------------------------------
    def on_drive(self, msg: Image):
        try:
            b, u = codec.decode_frame(msg, self.K, self.N, self.fs, 'drive')
        except codec.CodecError as exc:
            self.rt.malformed()
            self.warn_every('malformed', str(exc))
            return
        why = self.rt.offer(b, u, runtime.split_frame_id(msg.header.frame_id)[1])
        if why:
            self.warn_every('rejected', f'rejected drive for frame {b}: {why} '
                                        f'({self.counts["rejected_drives"]} so far)')

    def warn_every(self, key: str, text: str, period: float = 1.0):
        """Log as it happens, at most once per ``period`` per kind (a cheap check: rclpy's
        own throttle inspects the caller's frame on every call, too slow for a flood)."""
        now = time.monotonic()
        if now - self._warned.get(key, -1e9) >= period:
            self._warned[key] = now
            self.get_logger().warn(text)

    def publish_frame(self, pub, frame, b, fid):
        pub.publish(codec.to_msg(frame, b * self.N, self.fs, f'{fid}@{self.session.source}'))

    def publish_clock(self, b):
        self.pub_clock.publish(Clock(clock=codec.stamp_of(b * self.N, self.fs)))

    # Order on the wire, per frame: error b, reference b + 1, then disturbance b and clock
    # b + 1. The controller needs only the first two to go on; the other two are published
    # while it computes (measured, c_fxlms, 60 s: lockstep 17.1x -> 31.8x real time).
    def start_frame(self, b: int):
        x, self._d = self.rt.start(b)
        self.publish_frame(self.pub_ref, x, b, 'reference')
        self.flush_disturbance()
        self.publish_clock(b)

    def finish_frame(self, b: int, u: np.ndarray):
        self.publish_frame(self.pub_err, self.rt.finish(b, u), b, 'error')
        self.deferred = (self._d, b)

    def flush_disturbance(self):
        if self.deferred is not None:
            d, b = self.deferred
            self.deferred = None
            if self.cfg['publish_disturbance']:
                self.publish_frame(self.pub_dist, d, b, 'disturbance')

    # -- lockstep: runs in the main thread, spinning the executor while it waits ----------
    def wait_for_controller(self, ex, timeout: float) -> bool:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end and not self.done.is_set():
            m = self.cfg['min_subscribers']
            # The simulator's own drive subscription counts: a recorder makes it 2.
            if (self.count_subscribers(qos.REFERENCE) >= m
                    and self.count_publishers(qos.DRIVE) > 0
                    and self.count_subscribers(qos.ERROR) >= m
                    and self.count_subscribers(qos.DISTURBANCE) >= m - 1
                    and self.count_subscribers(qos.DRIVE) >= m):
                settle = time.monotonic() + 0.2  # let every endpoint's discovery settle
                while time.monotonic() < settle:
                    ex.spin_once(timeout_sec=0.02)
                return True
            ex.spin_once(timeout_sec=0.05)
        return False

    def run_lockstep(self, ex):
        try:
            if not self.wait_for_controller(ex, self.cfg['startup_timeout_s']):
                if self.done.is_set():
                    return  # stopped before the session began
                self.get_logger().error('no controller on /anc/reference and /anc/drive')
                self.exit_code = 3
                return
            self.t_start = time.perf_counter()
            gc.disable()  # as in realtime: no full collections over the recording
            for b in self.rt.frames():
                if self.done.is_set():
                    break
                self.start_frame(b)
                timeout = self.cfg['startup_timeout_s'] if b == 0 else \
                    self.cfg['drive_timeout_s']
                t_end = time.monotonic() + timeout
                while not self.rt.has(b) and not self.done.is_set():
                    left = t_end - time.monotonic()
                    if left <= 0:
                        break
                    ex.spin_once(timeout_sec=min(left, 0.1))
                if self.done.is_set() and not self.rt.has(b):
                    break  # stopped (SIGINT/SIGTERM) while waiting: frame b is not played
                u, verdict = self.rt.lockstep_drive(
                    b, not self.rt.has(b) and self.count_publishers(qos.DRIVE) == 0)
                if verdict == 'vanished':
                    # No publisher matched on /anc/drive, or max_drive_timeouts frames in a
                    # row without a drive (DDS may take its 20-s lease to unmatch a killed
                    # controller): end the session.
                    self.get_logger().error(
                        f'the controller vanished at frame {b} ({self.rt.timeouts_in_a_row} '
                        f'drive timeouts in a row): ending the session')
                    self.exit_code = 4
                    break
                if verdict == 'timeout':
                    self.get_logger().error(f'no drive for frame {b} within {timeout:g} s: '
                                            f'playing silence', throttle_duration_sec=2.0)
                self.finish_frame(b, u)
                if b == 0:  # time the session from the first answered frame on (the
                    self.t_start = time.perf_counter()  # controller may train at start-up)
                    self.timed_from = 1
            self.flush_disturbance()
            gc.enable()
            self.report()
        finally:
            gc.enable()
            self.done.set()

    # -- realtime ----------------------------------------------------------------------------
    def run_realtime(self):
        """Wall-clock frames in a thread of their own; the main thread spins.

        Arming: reference 0 is published and the clock starts when drive 0 has come back
        (the controller is up); from then on nothing waits.
        """
        try:
            period = self.N / self.fs
            lat = self.cfg['io_latency_frames']
            self.start_frame(0)
            t_end = time.monotonic() + self.cfg['startup_timeout_s']
            while not self.rt.has(0) and time.monotonic() < t_end and \
                    not self.done.is_set():
                time.sleep(0.001)
            self.t_start = time.perf_counter() - period
            clock = FrameClock(period, self.t_start, self.cfg['clock_slip'])
            # No cycle collection while the clock runs: the recording holds many small
            # arrays, and a full collection stalled the clock for ~100 ms (6 missed frames).
            gc.disable()
            for b in self.rt.frames(1, extra=1):
                if self.done.is_set():
                    break
                delay = clock.due(b) - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
                if clock.woke(b, time.perf_counter()):
                    self.counts['clock_slips'] = clock.slips
                    self.warn_every('slip', f'the simulator itself woke late for frame {b}: '
                                            f'its clock slipped ({clock.slips} slips, '
                                            f'{1e3 * clock.slipped_s:.0f} ms in all)')
                j = b - 1 - lat  # play frame b - 1 with the drive computed for frame j
                u, missed = self.rt.realtime_drive(j)
                if missed:
                    self.get_logger().warn(
                        f'deadline miss: no drive for frame {j} when it had to play '
                        f'(silence played; {self.counts["deadline_misses"]} so far)',
                        throttle_duration_sec=1.0)
                self.finish_frame(b - 1, u)
                if self.rt.nframes is None or b < self.rt.nframes:
                    self.start_frame(b)
            self.flush_disturbance()
            gc.enable()
            self.report()
        except Exception as exc:
            self.get_logger().error(f'simulation failed: {exc!r}')
            self.exit_code = 1
        finally:
            gc.enable()
            self.done.set()

    # -- reporting ---------------------------------------------------------------------------
    def report(self):
        nr = self.rt.nr_db()
        if nr is not None:
            self.get_logger().info(
                'NR per mic over the last 10 %' + ('' if self.rt.tail_n else
                                                   ' of the kept window') + ': ' + ', '.join(
                    f'mic {k + 1} {v:.2f} dB' for k, v in enumerate(nr))
                + f"; frames {self.counts['frames']}, drive timeouts "
                  f"{self.counts['drive_timeouts']}, deadline misses "
                  f"{self.counts['deadline_misses']}")
            wall = time.perf_counter() - self.t_start
            timed = (self.counts['frames'] - self.timed_from) * self.N / self.fs
            print(json.dumps({'nr_db': [round(float(v), 3) for v in nr], **self.counts,
                              'wall_s': round(wall, 3), 'missed_frames': self.rt.missed,
                              'realtime_factor': round(timed / max(wall, 1e-9), 2)}),
                  flush=True)
        self.publish_diagnostics()
        if self.cfg['save']:
            self.rt.save(self.cfg['save'])
            self.saved = True

    def publish_diagnostics(self):
        st = DiagnosticStatus(name='anc_sim', hardware_id=self.ps.name)
        bad = self.counts['drive_timeouts'] + self.counts['deadline_misses']
        st.level = DiagnosticStatus.OK if not bad else DiagnosticStatus.WARN
        st.message = (f"{self.cfg['mode']}: frame {self.counts['frames']}/"
                      f"{self.rt.nframes or 'inf'}")
        st.values = [KeyValue(key=k, value=str(v)) for k, v in self.counts.items()]
        msg = DiagnosticArray(status=[st])
        msg.header.stamp = codec.stamp_of(self.counts['frames'] * self.N, self.fs)
        self.pub_diag.publish(msg)


def main(args=None):
    exit_with_parent()
    # SIGINT/SIGTERM end the session at the next frame, with its report and save file
    # (rclpy's own handler would shut the context down under a publish in progress).
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    node = None
    code = 0
    try:
        node = SimNode()
        stop_on_signals(node.done)
        gc.freeze()  # start-up objects leave the collector's work (fewer pauses)
        # lockstep spins in this thread only: the events executor is the fastest there.
        # realtime publishes from its clock thread: the standard executor is thread-safe.
        ex = EventsExecutor() if node.cfg['mode'] == 'lockstep' else SingleThreadedExecutor()
        ex.add_node(node)
        if node.cfg['mode'] == 'lockstep':
            node.run_lockstep(ex)
        else:
            if not node.wait_for_controller(ex, node.cfg['startup_timeout_s']) \
                    and not node.done.is_set():
                node.get_logger().warn('no controller yet: starting the clock anyway')
            worker = threading.Thread(target=node.run_realtime, daemon=True)
            worker.start()
            while rclpy.ok() and not node.done.is_set():
                ex.spin_once(timeout_sec=0.05)
            worker.join()
        code = node.exit_code
    except (KeyboardInterrupt, ExternalShutdownException):
        # a second signal: no report; the signals kept so far are still saved
        if node is not None:
            node.done.set()
            if node.cfg['save'] and not node.saved:
                node.rt.save(node.cfg['save'])
    except (ValueError, OSError) as exc:
        print(f'anc_sim: error: {exc}', flush=True)
        code = 2
    finally:
        if node is not None:
            node.rt.close()
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == '__main__':
    raise SystemExit(main())
