"""The audio node's frames on DDS: out as telemetry (local mode) or to the controller node
(split mode), and the drives that come back (split mode), decoded, offered to the loop,
refused with a reason at most every 2 s per kind; the host's events as diagnostics. A
mixin of :class:`AudioNode` (it has ``session``, ``pubs``, ``loop``, ``host``, ``every``,
``pub_diag`` and ``hardware_id``)."""

from __future__ import annotations

import time

from sensor_msgs.msg import Image

from anc_bringup import codec, diag
from anc_core import runtime


class FrameWire:
    def send_frame(self, b: int, x, e, u=None):
        """Frame b out (split mode: from the compute thread as it completes)."""
        s = self.session
        for what, f in (('reference', x), ('error', e), ('drive', u)):
            if f is not None:
                self.pubs[what].publish(codec.to_msg(f, b * s.N, s.fs, f'{what}@{s.source}'))

    def on_drive(self, msg: Image):
        s = self.session
        try:
            b, u = codec.decode_frame(msg, s.K, s.N, s.fs, 'drive')
            why = self.loop.offer(b, u, runtime.split_frame_id(msg.header.frame_id)[1])
        except codec.CodecError as exc:
            self.loop.counts['rejected_drives'] += 1
            b, why = 'malformed', str(exc)
        n = self.every(str(why)[:24], time.monotonic()) if why else None
        if n is not None:  # the first, then at most one per 2 s per kind, with the count
            self.get_logger().warn(f'rejected drive {b}: {why} ({n} since the last report)')

    def publish_telemetry(self):
        if self.host is None or self.loop is None:
            return
        for frame in self.loop.drain()[0]:
            self.send_frame(*frame)
        for ev in self.host.rt.drain()[0]:
            self.get_logger().info(str(ev))
            self.pub_diag.publish(diag.array(diag.event_status(ev, hardware_id=self.hardware_id)))
