"""anc_audio: the ANC control loop on a sound card, as a JACK client and a ROS 2 node.

The controller's runtime (:class:`anc_core.host.ControllerHost`, the same code as
``anc_controller``) runs beside the JACK process cycle (:class:`anc_core.audio.AudioLoop`
on the thread of a :class:`~anc_audio.jackio.Ring`, whose cycle in C only copies blocks):
capture ports ``ref_1`` .. ``ref_R`` and ``err_1`` .. ``err_K``, playback ports ``spk_1`` ..
``spk_K``, the device rate converted to the control rate ``fs``. A block captured in cycle
c is answered in cycle c + ``ahead`` (one period, or ``compute_ms`` rounded up to whole
periods). The loop's latency is the audio chain's: the frame, the converters, the periods;
never DDS.

ROS carries what is not the loop: /anc/config (transient local; no path set to read: the
controller identifies its paths), the frames as telemetry on /anc/reference, /anc/error
and /anc/drive (out of the cycle through a bounded ring, published from the executor),
/diagnostics (xruns, cycle time, CPU load, the latency budget, events). The controller's
parameters swap it at a cycle boundary; a controller is built (or trained) out of the cycle.
"""

from __future__ import annotations

import anc_bringup.loopenv  # noqa: F401  (first: the loop's BLAS and DDS settings)

# isort: split

import gc
import math
import os
import sys
import threading
import time
import uuid

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from sensor_msgs.msg import Image
from std_msgs.msg import String

from anc_bringup import codec, diag, graphparams, nodemain, qos
from anc_bringup.params import HostParameters, declare
from anc_core import audio, paths, runtime
from anc_core.controllers import ControllerError
from anc_core.host import ControllerHost, HostParams
from anc_core.session import SessionConfig

from . import jackio

AUDIO_ONLY = ('server', 'client_name', 'K', 'R', 'fs', 'frame_size', 'resampler', 'mode',
              'compute_ms', 'round_trip_ms', 'max_drive', 'capture_from', 'playback_to', 'seconds',
              'telemetry_frames')


# The ring's thread has a period to answer each block and needs the GIL: the interpreter
# hands it over every SWITCH_S instead of every 5 ms, so the executor's publishing (or a
# build) does not hold it past its deadline.
SWITCH_S = 2e-4


class AudioNode(Node):
    def __init__(self):
        super().__init__(graphparams.AUDIO_NODE)
        sys.setswitchinterval(SWITCH_S)
        spec = self.spec = graphparams.AUDIO
        p = declare(self, spec)  # names, types, ranges and choices checked
        self.a = {n: p.pop(n) for n in AUDIO_ONLY}
        a = self.a
        self.split = a['mode'] == 'split'
        self.token = f'{os.getpid()}-{uuid.uuid4().hex[:8]}'
        self.final = None  # the ring's counts once it is closed
        self.ring = c = jackio.Ring(
            a['client_name'], a['server'],
            [f'ref_{r + 1}' for r in range(a['R'])] + [f'err_{k + 1}' for k in range(a['K'])],
            [f'spk_{k + 1}' for k in range(a['K'])])
        # a block's answer plays `ahead` cycles after its capture; the time is its compute
        self.ahead = max(1, audio.compute_periods(c.samplerate, c.blocksize,
                                                  a['compute_ms'] / 1e3))
        # the loop's latency is in the paths the controller identifies: room for it
        trip_s = a['round_trip_ms'] / 1e3 if a['round_trip_ms'] >= 0 else -1.0
        first = self.first_budget = audio.planned_budget(
            a['fs'], c.samplerate, c.blocksize, a['frame_size'], a['resampler'],
            self.ahead * c.blocksize / c.samplerate, self.split, trip_s)
        self.converters = first['converters']
        latency = first['total']
        self.session = SessionConfig(fs=a['fs'], K=a['K'], R=a['R'], N=a['frame_size'],
                                     paths='', paths_name=f"jack:{a['client_name']}",
                                     paths_sha256='0' * 64, mode='realtime', noise='',
                                     seconds=a['seconds'], publish_disturbance=False,
                                     source=self.token, io_latency=int(math.ceil(latency)))
        self.pubs = {w: self.create_publisher(Image, t, qos.FRAMES) for w, t in
                     (('reference', qos.REFERENCE), ('error', qos.ERROR))}
        if self.split:  # the controller node computes the drives
            self.host = None
            self.loop = audio.SplitLoop(self.session, c.samplerate, c.blocksize,
                                        self.send_frame, a['max_drive'] or 1000.0,
                                        a['resampler'], 0.0, trip_s)
            self.create_subscription(Image, qos.DRIVE, self.on_drive, qos.FRAMES)
        else:
            self.pubs['drive'] = self.create_publisher(Image, qos.DRIVE, qos.FRAMES)
            self.host = ControllerHost(HostParams.of(p), self.get_logger())
            self.host.identify_taps = audio.identify_taps(first['total'], a['fs'])
            self.host.start(self.session)
            self.loop = audio.AudioLoop(self.host, c.samplerate, c.blocksize,
                                        a['resampler'], a['telemetry_frames'], self.token)
            self.loop.start_builder()
        self.done = threading.Event()
        self.warned: dict[str, float] = {}
        self.errors: list[str] = []
        self.frames_total = int(a['seconds'] * a['fs'] / a['frame_size']) or None
        self.pub_cfg = self.create_publisher(String, qos.CONFIG, qos.CONFIG_QOS)
        self.pub_diag = self.create_publisher(DiagnosticArray, qos.DIAGNOSTICS, qos.STATUS)
        self.pub_cfg.publish(String(data=self.session.to_json()))
        self.params = HostParameters(
            self, self.host, spec, AUDIO_ONLY, None if self.split else self.loop.host_lock,
            'split mode: the controller is anc_controller; set its parameters there')
        self.create_timer(0.02, self.publish_telemetry)
        self.create_timer(1.0, self.publish_status)
        self._ports()

    # -- JACK -----------------------------------------------------------------------------
    def _ports(self):
        loop = self.loop

        def cycle(cap):
            out = loop.cycle(cap)
            if self.frames_total is not None and loop.b >= self.frames_total:
                self.done.set()
            return out

        def failed(exc):  # the node ends with it, in silence
            self.errors.append(f'process cycle: {exc!r}')

        self.served = threading.Thread(
            target=jackio.serve, args=(self.ring, cycle, self.done, self.ahead, failed),
            name='anc-audio-ring', daemon=True)
        gc.freeze()  # start-up objects leave the collector's work: shorter pauses
        self.ring.activate()
        self.served.start()
        try:
            a = self.a
            self.ring.connect_ports(a['capture_from'], a['playback_to'], a['R'], a['K'])
        except (ValueError, jackio.JackError):
            self.finish()
            raise

    def ring_counts(self) -> dict:
        """The C cycle's counts: xruns, cycles played silent for want of a block in time
        (late drives), blocks dropped; a period change or a shutdown becomes an error."""
        st = self.final or self.ring.stats()
        if st['period_changes'] and not any('period' in e for e in self.errors):
            self.errors.append('the server changed its period')
        if st['shutdown'] and not any('shut' in e for e in self.errors):
            self.errors.append('the JACK server shut the client down')
        return st

    # -- telemetry and status -------------------------------------------------------------
    def send_frame(self, b: int, x, e):
        """Split mode, on the compute thread: frame b goes out as it completes."""
        s = self.session
        for what, f in (('reference', x), ('error', e)):
            self.pubs[what].publish(codec.to_msg(f, b * s.N, s.fs, f'{what}@{s.source}'))

    def on_drive(self, msg: Image):
        s = self.session
        try:
            b, u = codec.decode_frame(msg, s.K, s.N, s.fs, 'drive')
        except codec.CodecError as exc:
            self.loop.counts['rejected_drives'] += 1
            self.warn_once('malformed', str(exc))
            return
        why = self.loop.offer(b, u, runtime.split_frame_id(msg.header.frame_id)[1])
        if why:
            self.warn_once('rejected', f'rejected drive for frame {b}: {why}')

    def warn_once(self, key: str, text: str):
        now = time.monotonic()
        if now - self.warned.get(key, -1e9) >= 2.0:
            self.warned[key] = now
            self.get_logger().warn(text)

    def publish_telemetry(self):
        if self.host is None:
            return
        s = self.session
        frames, _ = self.loop.drain()
        for b, x, e, u in frames:
            for what, f in (('reference', x), ('error', e), ('drive', u)):
                if f is not None:
                    self.pubs[what].publish(codec.to_msg(f, b * s.N, s.fs,
                                                         f'{what}@{s.source}'))
        for ev in self.host.rt.drain()[0]:
            self.get_logger().info(str(ev))
            self.pub_diag.publish(diag.array(diag.event_status(ev, str(ev), {})))

    def summary(self) -> dict:
        out = {**(self.host.summary() if self.host else {'mode': 'split'}),
               **self.loop.report(self.ring_counts(), self.first_budget, self.ahead),
               'errors': self.errors}
        if self.final is None:  # (a closed client has none)
            out['cpu_load'] = round(self.ring.cpu_load(), 2)
        if self.host is not None and self.host.ps is not None:
            out['identified_onset'] = paths.onset(self.host.ps.secondary).tolist()
        return out

    def publish_status(self):
        s = self.summary()
        bad = s['xruns'] or s['late_drives'] or s['errors'] or s.get('missed_drives')
        vals = {k: v for k, v in s.items() if not isinstance(v, (dict, list))}
        state = self.host.state if self.host else 'split: drives from anc_controller'
        self.pub_diag.publish(diag.array(diag.status(
            graphparams.AUDIO_NODE, f"{state}; frame {self.loop.b}", vals,
            diag.WARN if bad else diag.OK)))

    # -- the process ----------------------------------------------------------------------
    def spin(self) -> int:
        ex = SingleThreadedExecutor()
        ex.add_node(self)
        fatal = (lambda: self.host.fatal) if self.host else (lambda: '')
        while rclpy.ok() and not self.done.is_set() and not self.errors and not fatal():
            ex.spin_once(timeout_sec=0.05)
        self.publish_telemetry()
        if self.errors or fatal():
            raise ValueError('; '.join(self.errors) or fatal())
        return 0

    def finish(self):
        self.loop.stop.set()
        self.done.set()
        self.served.join(5)
        if self.final is None:
            self.final = self.ring.stats()
            self.ring.close()
        if self.host is not None:
            self.host.close()
        if rclpy.ok():
            self.publish_status()


def main(args=None):
    return nodemain.run('anc_audio', AudioNode, AudioNode.spin, AudioNode.summary,
                        AudioNode.finish, (ControllerError, ValueError, OSError,
                                           jackio.JackError), args,
                        graceful=lambda n: n.done, interrupted=lambda n: n.done.set())


if __name__ == '__main__':
    raise SystemExit(main())
