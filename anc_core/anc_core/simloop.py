"""The simulator's session loops, lockstep and realtime, over a :class:`SimRuntime` and a
wire: what the simulator node runs, without ROS.

The wire (the node) publishes frames, the clock and the monitor stream (blocks of e, d and
u as played, for a live view, only while it has a subscriber), spins its executor, and
counts the peers on the frame topics; the loop decides when a frame is published, how long a drive
is waited for, what plays when it is missing, and when the session ends.

lockstep: reference b, wait for drive b (timeout reported), error b, then b + 1; the
session ends after its frames (exit 0), when the controller has vanished (exit 4) or
when none came (exit 3). realtime: a wall-clock clock at fs/N frames per second; frame
b - 1 plays at the start of frame b with the drive computed for frame b - 1 - L (L =
``io_latency_frames``); a drive that has not arrived by then is replaced by silence and
counted as a deadline miss.
"""

from __future__ import annotations

import dataclasses
import gc
import json
import math
import threading
import time
from typing import Protocol

import numpy as np

from .simruntime import FrameClock, SimRuntime
from .throttle import Every


class Wire(Protocol):
    def send(self, what: str, frame: np.ndarray, b: int): ...  # reference, error, disturbance

    def clock(self, b: int): ...

    def spin(self, timeout_s: float): ...  # serve the executor for at most this long

    def peers_ready(self) -> bool: ...  # a controller (and a recorder, if asked) is there

    def controller_present(self) -> bool: ...  # a publisher on /anc/drive

    def monitored(self) -> bool: ...  # /anc/monitor has a subscriber (a live view)

    def monitor(self, block: np.ndarray, b: int): ...  # a monitor block from frame b on

    def ended(self): ...  # after the report: the last diagnostics, the save file


@dataclasses.dataclass(frozen=True)
class SimLoopConfig:
    """How the loop runs a session (the simulator node's parameters of the same names;
    whether the disturbance is published is the session's own). ``monitor_frames``: the
    most frames per monitor block (0: none). The node's settings below; the offline engine
    (one process, no discovery, a controller that builds in the loop's thread) turns all
    three off."""

    startup_timeout_s: float = 30.0
    drive_timeout_s: float = 2.0
    io_latency_frames: int = 1
    clock_slip: bool = True
    monitor_frames: int = 0
    monitor_hz: float = 20.0
    settle_s: float = 0.2  # once the peers are there, let every endpoint's discovery settle
    hold_gc: bool = True  # no cycle collection over the session
    print_report: bool = True  # the report's JSON line on stdout


class SimLoop:
    """``cfg``: a :class:`SimLoopConfig`; ``log``: an object with ``info``, ``warn`` and
    ``error``. ``done`` set (a signal) ends the session at the next frame, with its
    report."""

    def __init__(self, rt: SimRuntime, wire: Wire, cfg: SimLoopConfig, log):
        self.rt, self.wire, self.cfg, self.log = rt, wire, cfg, log
        self.N, self.fs = rt.N, rt.ps.fs
        self.done = threading.Event()
        self.exit_code = 0
        self.t_start = time.perf_counter()
        self.timed_from = 0  # frames before this one are not in wall_s
        self.deferred = None  # (d, b): the disturbance frame still to publish
        self._d = None
        # the monitor stream: e, d (when published) and u as played, while /anc/monitor
        # has a subscriber: a block at most every 1 / monitor_hz of wall time (so a view's
        # load does not grow with the loop's speed) and of at most monitor_frames frames
        self.monitor_frames = int(cfg.monitor_frames)
        self.monitor_period = 1.0 / float(cfg.monitor_hz)
        self.mon: list[np.ndarray] = []
        self.mon_first = 0
        self.mon_t0 = 0.0  # wall time of the block's first frame
        self.watched = False  # /anc/monitor's subscriber, as last asked
        self.asked = -math.inf  # when it was last asked while unwatched
        self.now = time.monotonic  # the monitor's clock (a test's own)
        self.every, self.every2 = Every(1.0), Every(2.0)

    @property
    def counts(self) -> dict:
        return self.rt.counts

    def warn_every(self, key: str, text: str):
        if self.every(key, time.monotonic()) is not None:
            self.log.warn(text)

    # Order on the wire, per frame: error b, reference b + 1, then disturbance b and clock
    # b + 1. The controller needs only the first two to go on; the other two are published
    # while it computes (measured, c_fxlms, 60 s: lockstep 17.1x -> 31.8x real time).
    def start_frame(self, b: int):
        x, self._d = self.rt.start(b)
        self.wire.send('reference', x, b)
        self.flush_disturbance()
        self.flush_monitor()
        self.wire.clock(b)

    def finish_frame(self, b: int, u: np.ndarray):
        e = self.rt.finish(b, u)
        self.wire.send('error', e, b)
        self.deferred = (self._d, b)
        if self.monitor_frames and (self.mon or self._watched()):
            if not self.mon:
                self.mon_first, self.mon_t0 = b, self.now()
            rows = (e, self._d, u) if self.rt.session.publish_disturbance else (e, u)
            self.mon.append(np.vstack(rows))

    def _watched(self) -> bool:
        """Whether /anc/monitor has a subscriber: a graph query, so asked once per block
        while it has one (at the flush) and at most once per monitor period while it has
        none, not on every frame of a session without a view."""
        if not self.watched:
            t = self.now()
            if t - self.asked >= self.monitor_period:
                self.asked = t
                self.watched = self.wire.monitored()
        return self.watched

    def flush_monitor(self, last: bool = False):
        """Publish the monitor block once it spans a monitor period of wall time or holds
        ``monitor_frames`` frames (``last``: the frames it holds), off the loop's critical
        path as the disturbance is: after the next reference. One message per block, where
        a subscriber per frame topic would cost the lockstep loop a delivery per frame."""
        if self.mon and (last or len(self.mon) >= self.monitor_frames
                         or self.now() - self.mon_t0 >= self.monitor_period):
            self.wire.monitor(np.hstack(self.mon), self.mon_first)
            self.mon = []
            self.watched = self.wire.monitored()

    def flush_disturbance(self):
        if self.deferred is not None:
            d, b = self.deferred
            self.deferred = None
            if self.rt.session.publish_disturbance:
                self.wire.send('disturbance', d, b)

    def wait_for_controller(self, timeout: float) -> bool:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end and not self.done.is_set():
            if self.wire.peers_ready():
                settle = time.monotonic() + self.cfg.settle_s
                while time.monotonic() < settle:
                    self.wire.spin(0.02)
                return True
            self.wire.spin(0.05)
        return False

    # -- lockstep: in the calling thread, spinning the wire while it waits ----------------
    def run_lockstep(self):
        try:
            if not self.wait_for_controller(self.cfg.startup_timeout_s):
                if not self.done.is_set():  # (else: stopped before the session began)
                    self.log.error('no controller on /anc/reference and /anc/drive')
                    self.exit_code = 3
                return
            self.t_start = time.perf_counter()
            if self.cfg.hold_gc:
                gc.disable()  # as in realtime: no full collections over the recording
            for b in self.rt.frames():
                if self.done.is_set() or not self._lockstep_frame(b):
                    break
            self.flush_disturbance()
            self.flush_monitor(last=True)
            if self.cfg.hold_gc:
                gc.enable()
            self.report()
        finally:
            if self.cfg.hold_gc:
                gc.enable()
            self.done.set()

    def _lockstep_frame(self, b: int) -> bool:
        self.start_frame(b)
        timeout = self.cfg.startup_timeout_s if b == 0 else self.cfg.drive_timeout_s
        t_end = time.monotonic() + timeout
        while not self.rt.has(b) and not self.done.is_set():
            left = t_end - time.monotonic()
            if left <= 0:
                break
            self.wire.spin(min(left, 0.1))
        if self.done.is_set() and not self.rt.has(b):
            return False  # stopped (SIGINT/SIGTERM) while waiting: frame b is not played
        u, verdict = self.rt.lockstep_drive(
            b, not self.rt.has(b) and not self.wire.controller_present())
        if verdict == 'vanished':
            # No publisher matched on /anc/drive, or max_drive_timeouts frames in a row
            # without a drive (DDS may take its 20-s lease to unmatch a killed
            # controller): end the session.
            self.log.error(f'the controller vanished at frame {b} '
                           f'({self.rt.timeouts_in_a_row} drive timeouts in a row): ending '
                           f'the session')
            self.exit_code = 4
            return False
        if verdict == 'timeout' and self.every2('timeout', time.monotonic()) is not None:
            self.log.error(f'no drive for frame {b} within {timeout:g} s: playing silence')
        self.finish_frame(b, u)
        if b == 0:  # time the session from the first answered frame on (the controller
            self.t_start = time.perf_counter()  # may train at start-up)
            self.timed_from = 1
        return True

    # -- realtime: in a thread of its own while the caller spins ----------------------------
    def run_realtime(self):
        """Arming: reference 0 is published and the clock starts when drive 0 has come
        back (the controller is up); from then on nothing waits."""
        try:
            period = self.N / self.fs
            lat = self.cfg.io_latency_frames
            self.start_frame(0)
            t_end = time.monotonic() + self.cfg.startup_timeout_s
            while not self.rt.has(0) and time.monotonic() < t_end and \
                    not self.done.is_set():
                time.sleep(0.001)
            self.t_start = time.perf_counter() - period
            clock = FrameClock(period, self.t_start, self.cfg.clock_slip)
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
                    self.warn_every('miss', f'deadline miss: no drive for frame {j} when it '
                                            f'had to play (silence played; '
                                            f'{self.counts["deadline_misses"]} so far)')
                self.finish_frame(b - 1, u)
                if self.rt.nframes is None or b < self.rt.nframes:
                    self.start_frame(b)
            self.flush_disturbance()
            self.flush_monitor(last=True)
            gc.enable()
            self.report()
        except Exception as exc:  # noqa: BLE001  (the session ends with a clear exit)
            self.log.error(f'simulation failed: {exc!r}')
            self.exit_code = 1
        finally:
            gc.enable()
            self.done.set()

    # -- the end ----------------------------------------------------------------------------
    def report(self) -> dict | None:
        """The session's NR per mic (logged) and one JSON line on stdout: the counts, the
        wall time and the real-time factor of the timed frames."""
        nr = self.rt.nr_db()
        if nr is None:
            self.wire.ended()
            return None
        c = self.counts
        self.log.info('NR per mic over the last 10 %' + ('' if self.rt.tail_n else
                                                        ' of the kept window') + ': '
                      + ', '.join(f'mic {k + 1} {v:.2f} dB' for k, v in enumerate(nr))
                      + f"; frames {c['frames']}, drive timeouts {c['drive_timeouts']}, "
                        f"deadline misses {c['deadline_misses']}")
        wall = time.perf_counter() - self.t_start
        timed = (c['frames'] - self.timed_from) * self.N / self.fs
        out = {'nr_db': [round(float(v), 3) for v in nr], **c, 'wall_s': round(wall, 3),
               'missed_frames': self.rt.missed,
               'realtime_factor': round(timed / max(wall, 1e-9), 2)}
        if self.cfg.print_report:
            print(json.dumps(out), flush=True)
        self.wire.ended()
        return out
