"""anc_controller: an ANC controller of the anc_core registry as a managed ROS 2 node.

A thin adapter over :class:`anc_core.host.ControllerHost` (the parameters' meaning, the
session's model, builds and swaps, training in a process of its own; its runtime decides
frame order, acceptance, fades, clip and guard) and :class:`anc_bringup.lifecycle.ManagedHost`
(the transitions): this file declares parameters, decodes, encodes and publishes. Topics,
parameters, states and diagnostics: docs/graph.md.
"""

from __future__ import annotations

import anc_bringup.loopenv  # noqa: F401  (first: the loop's BLAS and DDS settings)

# isort: split

import collections
import os
import time
import uuid

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import ParameterType
from rclpy.experimental import EventsExecutor
from rclpy.lifecycle import LifecycleNode
from sensor_msgs.msg import Image
from std_msgs.msg import Float32MultiArray, String

from anc_bringup import codec, diag, graphparams, lifecycle, nodemain, qos
from anc_bringup.params import HostParameters, declare, descriptor
from anc_core import health, runtime
from anc_core.controllers import ControllerError
from anc_core.host import ControllerHost, HostParams

SPEC = graphparams.CONTROLLER  # name: (default, type, description, range)
INTEGER = ParameterType.PARAMETER_INTEGER


class ControllerNode(lifecycle.ManagedHost, LifecycleNode):
    def __init__(self):
        super().__init__('anc_controller')
        # a name not in the table (or a session_* one, set from /anc/config) stops the node
        p = declare(self, {**SPEC, **graphparams.MANAGED},
                    reserved=graphparams.CONTROLLER_SESSION)
        self.autostart = p.pop('autostart')
        self.host = None
        self.fresh_host(HostParams.of(p))  # typed once, here: a bad value stops the node
        self.params = HostParameters(self, self.host, SPEC, fixed=graphparams.MANAGED,
                                     on_refused=self.refused)
        lifecycle.guard(self)
        self.token = f'{os.getpid()}-{uuid.uuid4().hex[:8]}'
        self.pub_drive = self.create_publisher(Image, qos.DRIVE, qos.FRAMES)
        self.pub_metrics = self.create_publisher(Float32MultiArray, qos.METRICS, qos.STATUS)
        self.pub_diag = self.create_publisher(DiagnosticArray, qos.DIAGNOSTICS, qos.STATUS)
        self.create_subscription(String, qos.CONFIG, self.on_config, qos.CONFIG_QOS)
        for what, topic in (('reference', qos.REFERENCE), ('error', qos.ERROR),
                            ('disturbance', qos.DISTURBANCE)):
            self.create_subscription(Image, topic, self.on_frame(what), qos.FRAMES)
        self.rate = health.FrameRate()
        self.create_timer(1.0, self.publish_status)
        self.create_timer(0.05, self.pump)
        self.early = collections.deque(maxlen=256)  # (callback, frame) before /anc/config
        self.last_event = self.last_swap = ''
        self.every = diag.Every(1.0)
        self.last_nr = None

    rt = property(lambda self: self.host.rt)  # the runtime, once configured

    def refused(self, text: str):
        self.last_event = text

    def make_host(self, p: HostParams) -> ControllerHost:
        h = ControllerHost(p, self.get_logger())
        h.on_event = self.publish_event
        return h

    def start_session(self) -> str:
        """The announced session started on the host: '' or why it cannot run."""
        why = super().start_session()
        if why or self.host.session is None:
            return why
        for n in ('fs', 'K', 'R', 'N'):  # read-only, once
            if not self.has_parameter(f'session_{n}'):
                self.declare_parameter(f'session_{n}', getattr(self.host.session, n),
                                       descriptor('from /anc/config', INTEGER, read_only=True))
        early, self.early = list(self.early), collections.deque(maxlen=256)
        for cb, m in early:  # frames that came before the configuration
            cb(m)
        return ''

    # -- frames ---------------------------------------------------------------------------

    def on_frame(self, what: str):
        rows = 'R' if what == 'reference' else 'K'

        def cb(msg: Image):
            if self.rt is None:  # unconfigured: the newest are kept and fed in
                self.early.append((cb, msg))
                return
            s = self.host.session
            try:
                b, a = codec.decode_frame(msg, getattr(s, rows), s.N, s.fs, what)
            except codec.CodecError as exc:
                self.rt.malformed(what, str(exc))
            else:
                getattr(self.rt, what)(b, a, runtime.split_frame_id(msg.header.frame_id)[1])
            self.pump()
        return cb

    def pump(self):
        if self.rt is None:
            return
        s = self.host.session
        self.host.pump(time.monotonic(), lambda b, u: self.pub_drive.publish(
            codec.to_msg(u, b * s.N, s.fs, f'drive@{s.source}/{self.token}')))
        events, mets = self.rt.drain()
        for ev in events:
            self.publish_event(ev)
        for m in mets:
            self.last_nr = m.nr_db if m.nr_db is not None else np.full(len(m.error_db), np.nan)
            self.pub_metrics.publish(Float32MultiArray(data=codec.float_array(
                np.r_[m.error_db, self.last_nr])))

    # -- diagnostics ----------------------------------------------------------------------
    def publish_event(self, ev):
        extra = {}
        if ev.kind == 'rejected':  # the first, then at most one per second, with the count
            n = self.every('rejected', time.monotonic())
            if n is None:
                return
            extra = {'count': str(n)}
        self.last_event = str(ev)
        self.last_swap = str(ev) if ev.kind == 'swap' else self.last_swap
        text = str(ev) + (f' ({n} rejected since the last report)' if extra else '')
        if ev.kind in diag.QUIET:  # (rclpy: one severity per call site)
            self.get_logger().info(text)
        else:
            self.get_logger().warn(text)
        self.pub_diag.publish(self.stamped(diag.event_status(ev, text, extra), ev.frame))
        if ev.kind == 'swap':  # what drives now (its step, its clip), not a second later
            self.publish_status()

    def stamped(self, st, frame: int) -> DiagnosticArray:
        return diag.array(st, **self.stamp(frame))

    def stamp(self, frame: int) -> dict:
        s = self.host.session
        return {'sample': frame * s.N, 'fs': s.fs} if s and frame >= 0 else {}

    # -- the process ----------------------------------------------------------------------
    def spin(self):
        """Until shutdown, or until the controller cannot go on (ControllerError: exit 2)."""
        ex = EventsExecutor()
        ex.add_node(self)
        while rclpy.ok() and not self.host.fatal and not self.failed:
            ex.spin_once(timeout_sec=0.1)
        if self.host.fatal or self.failed:
            raise ControllerError(self.host.fatal or self.failed)

    def finish(self):
        self.mute()
        if rclpy.ok():
            self.publish_status()
        if self.host.close():  # a model in training: its process ends with the node
            print(flush=True)  # (its progress bar, on this stream, ends without a newline)

    def summary(self) -> dict:
        return {**self.host.summary(), 'lifecycle': lifecycle.state_of(self),
                'muted': not self.host.active, 'last_swap': self.last_swap,
                'rejected_parameters': self.params.refused}

    def publish_status(self):
        rt, host, now = self.rt, self.host, time.monotonic()
        level = diag.LEVEL[health.controller_level(rt is not None and rt.held, rt.stats[
            'guard_trips'] if rt else 0, host.phase == 'failed')]
        nr = '' if self.last_nr is None else ','.join(f'{v:.2f}' for v in self.last_nr)
        s = host.session
        src = 'disturbance' if s is not None and s.publish_disturbance else \
            'none (no /anc/disturbance)'
        life = lifecycle.state_of(self)
        vals = {**self.summary(), 'state': host.state, 'last_event': self.last_event,
                'nr_db': nr, 'nr_source': src}
        if rt is not None:  # a session: the frames it answered
            self.rate.tick(now, rt.stats['frames'] - self.rate.total)
        hz = s.fs / s.N if s is not None and s.mode == 'realtime' else None
        self.pub_diag.publish(diag.report('anc_controller', f'{life}: {host.state}', vals,
                                          level, self.rate, hz, extra={'lifecycle': life},
                                          **self.stamp(rt.next_drive if rt else -1)))


def main(args=None):
    return nodemain.run('anc_controller', ControllerNode, ControllerNode.spin,
                        ControllerNode.summary, ControllerNode.finish,
                        (ControllerError, ValueError), args)


if __name__ == '__main__':
    raise SystemExit(main())
