"""anc_audio: the ANC control loop on a sound card, as a JACK client and a ROS 2 node.

The controller (:class:`anc_core.host.ControllerHost`, as in ``anc_controller``) runs beside
the JACK cycle (:class:`anc_core.audio.AudioLoop` on a :class:`~anc_audio.jackio.Ring` thread;
the C cycle only copies blocks); split mode: drives from ``anc_controller`` over DDS
(:class:`anc_core.audio.SplitLoop`). ROS carries the rest: /anc/config, telemetry frames,
/diagnostics, parameters. Ports, latency budget, parameters: docs/audio.md.
"""

from __future__ import annotations

import anc_bringup.loopenv  # noqa: F401  (first: the loop's BLAS and DDS settings)

# isort: split

import os
import sys
import threading
import time
import uuid

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import SingleThreadedExecutor
from rclpy.lifecycle import LifecycleNode
from sensor_msgs.msg import Image
from std_msgs.msg import String

from anc_bringup import diag, graphparams, lifecycle, nodemain, qos
from anc_bringup.params import HostParameters, declare
from anc_core import audio, health, paths
from anc_core.controllers import ControllerError
from anc_core.host import ControllerHost, HostParams
from anc_core.throttle import Every

from . import jackio, wire

# The ring's thread needs the GIL within a period: the interpreter hands it over every
# SWITCH_S (not 5 ms), so the executor's publishing or a build does not hold it too long.
SWITCH_S = 2e-4


class AudioNode(wire.FrameWire, lifecycle.ManagedHost, LifecycleNode):
    def __init__(self):
        super().__init__(graphparams.AUDIO_NODE)
        sys.setswitchinterval(SWITCH_S)
        spec = self.spec = graphparams.AUDIO
        p = declare(self, {**spec, **graphparams.MANAGED})  # names, types, ranges, choices
        own = [n for n in spec if n not in graphparams.CONTROLLER]  # the rest: the host's
        a = self.a = {n: p.pop(n) for n in own}
        self.split, self.autostart = a['mode'] == 'split', p.pop('autostart')
        self.token = f'{os.getpid()}-{uuid.uuid4().hex[:8]}'
        self.final = self.served = None  # the ring's counts once it is closed; its thread
        self.ring = c = jackio.Ring(a['client_name'], a['server'], *jackio.ports(a['R'], a['K']))
        plan = audio.AudioPlan.of(a['fs'], a['K'], a['R'], a['frame_size'], c.samplerate,
                                  c.blocksize, a['resampler'], a['compute_ms'],
                                  a['round_trip_ms'], self.split, a['seconds'],
                                  a['client_name'], self.token)
        self.ahead, self.first_budget, self.session = plan.ahead, plan.budget, plan.session
        self.pubs = {w: self.create_publisher(Image, t, qos.FRAMES) for w, t in
                     (('reference', qos.REFERENCE), ('error', qos.ERROR))}
        self.loop, self.muted, self.host = None, True, None  # silence until configured
        if self.split:  # the controller node computes the drives
            self.loop = audio.SplitLoop(self.session, c.samplerate, c.blocksize,
                                        self.send_frame, a['max_drive'] or 1000.0,
                                        a['resampler'], 0.0, plan.trip_s)
            self.create_subscription(Image, qos.DRIVE, self.on_drive, qos.FRAMES)
        else:
            self.pubs['drive'] = self.create_publisher(Image, qos.DRIVE, qos.FRAMES)
            self.fresh_host(HostParams.of(p))
        self.done, self.errors = threading.Event(), []
        self.every, self.rate = Every(2.0), health.FrameRate()
        self.hardware_id = f"jack:{a['server'] or 'default'}:{a['client_name']}"
        self.frames_total = int(a['seconds'] * a['fs'] / a['frame_size']) or None
        self.pub_cfg = self.create_publisher(String, qos.CONFIG, qos.CONFIG_QOS)
        self.pub_diag = self.create_publisher(DiagnosticArray, qos.DIAGNOSTICS, qos.STATUS)
        self.pub_cfg.publish(String(data=self.session.to_json()))
        self.params = HostParameters(
            self, self.host, spec, [*own, *graphparams.MANAGED], None,
            'split mode: the controller is anc_controller; set its parameters there')
        lifecycle.guard(self)
        if self.autostart and self.bring_up_self():  # before the first cycle
            raise ValueError(self.failed)
        self.create_timer(0.02, self.publish_telemetry)
        self.create_timer(1.0, self.publish_status)
        self._ports()

    # -- the life cycle (local: the host's; split: this node's gate) ----------------------
    def make_host(self, p) -> ControllerHost | None:
        if self.split:
            return None
        if self.loop is not None:  # a cleanup: the loop ends with its host
            self.loop.stop.set()
        self.loop, h = None, ControllerHost(p, self.get_logger())
        h.identify_taps = audio.identify_taps(self.first_budget['total'], self.a['fs'])
        return h

    def start_session(self) -> str:
        if self.split:
            return ''
        try:
            self.host.start(self.session)
        except ValueError as exc:
            return str(exc)
        self.loop = audio.AudioLoop(self.host, self.ring.samplerate, self.ring.blocksize,
                                    self.a['resampler'], self.a['telemetry_frames'], self.token)
        self.loop.start_builder()
        self.params.lock = self.loop.host_lock
        return self.host.fatal

    def gate(self, on: bool, fade: bool = True):
        self.muted = not on  # (split: at once; local: the host's runtime fades and holds)
        if not self.split:
            super().gate(on, fade)

    # -- JACK -----------------------------------------------------------------------------
    def _ports(self):
        def cycle(cap):
            loop = self.loop
            if loop is None:  # unconfigured: silence
                return np.zeros((self.a['K'], cap.shape[1]))
            out = loop.cycle(cap)  # (split: its frames go out even while muted)
            if self.frames_total is not None and loop.b >= self.frames_total:
                self.done.set()
            return out * 0.0 if self.split and self.muted else out

        try:
            self.served = jackio.serve_node(self.ring, cycle, self.done, self.ahead,
                                            self.errors, self.a, 'anc-audio-ring')
        except (ValueError, jackio.JackError):
            self.finish()
            raise

    # -- telemetry and status -------------------------------------------------------------
    def summary(self) -> dict:
        ring = self.final or self.ring.stats()  # the C cycle's counts; its faults: errors
        self.errors += [f for f in jackio.faults(ring) if f not in self.errors]
        out = {**(self.host.summary() if self.host else {'mode': 'split'}),
               **(self.loop.report(ring, self.first_budget, self.ahead) if self.loop else
                  {'xruns': ring['xruns'], 'late_drives': 0}),
               'lifecycle': lifecycle.state_of(self), 'errors': self.errors}
        if self.final is None:  # (a closed client has none)
            out['cpu_load'] = round(self.ring.cpu_load(), 2)
        if self.host is not None and self.host.ps is not None:
            out['identified_onset'] = paths.onset(self.host.ps.secondary).tolist()
        return out

    def publish_status(self):
        s, a = self.summary(), self.a
        bad = s['xruns'] or s['late_drives'] or s.get('missed_drives')
        state = self.host.state if self.host else 'split: drives from anc_controller'
        b = self.loop.b if self.loop else 0
        self.rate.tick(time.monotonic(), b - self.rate.total)
        self.pub_diag.publish(diag.report(
            graphparams.AUDIO_NODE, f"{lifecycle.state_of(self)}: {state}; frame {b}", s,
            diag.ERROR if s['errors'] else diag.WARN if bad else diag.OK, self.rate,
            a['fs'] / a['frame_size'], self.hardware_id))

    # -- the process ----------------------------------------------------------------------
    def spin(self):
        ex = SingleThreadedExecutor()
        ex.add_node(self)
        fatal = (lambda: self.host.fatal) if self.host else (lambda: '')
        while rclpy.ok() and not self.done.is_set() and not self.errors and not fatal():
            ex.spin_once(timeout_sec=0.05)
        self.publish_telemetry()
        if self.errors or fatal():  # exit 2
            raise ValueError('; '.join(self.errors) or fatal())

    def finish(self):
        self.mute()  # silence from the next cycle until the ring stops
        if self.loop is not None:
            self.loop.stop.set()
        self.done.set()
        if self.served is not None:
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
