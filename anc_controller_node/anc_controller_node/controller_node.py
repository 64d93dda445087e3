"""anc_controller: an ANC controller of the anc_core registry as a ROS 2 node.

Subscribes /anc/config, /anc/reference, /anc/error (and /anc/disturbance for NR and the
guard); publishes /anc/drive, /anc/metrics (per-channel error power dB, then NR dB) and
/diagnostics. Drive b is computed only after the controller has adapted on error b - 1
(frames are buffered by stamp), so a lockstep session is deterministic whatever order
the topics arrive in. In realtime mode a missing error frame is skipped (counted late).

Parameters are validated in an on-set callback and applied at the next frame boundary:
a new ``algorithm`` (or L, tau, model_dir) starts fresh; mu, normalized and leakage
changes keep the weights (warm). Drives are clipped to +-output_limit. The guard mutes the
next drive and resets the controller when the error power exceeds the disturbance power by
``guard_db`` or the controller produces NaN/Inf.
"""

from __future__ import annotations

import gc
import json
import os
import pathlib
import time

# Small per-frame matrix products: one BLAS thread. Idle OpenBLAS threads spin and steal
# the cores the simulator needs (measured: 1.1x instead of 5x real time for decnet_lms).
os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')
os.environ.setdefault('OMP_NUM_THREADS', '1')
# Lockstep is a chain of small messages: synchronous publication cuts the latency of each
# hop (measured 7.3x vs 4.9x real time for c_fxlms). Read by rmw_fastrtps at init.
os.environ.setdefault('RMW_FASTRTPS_PUBLICATION_MODE', 'SYNCHRONOUS')

import numpy as np  # noqa: E402
import rclpy
from anc_bringup.params import descriptor
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import (
    ParameterType,
    SetParametersResult,
)
from rclpy.executors import ExternalShutdownException
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from sensor_msgs.msg import Image
from std_msgs.msg import Float32MultiArray, String

from anc_bringup import codec, qos
from anc_core import controllers, paths
from anc_core.controllers import ControllerConfig, ControllerContext, ControllerError

TUNABLE = ('algorithm', 'mu', 'L', 'normalized', 'leakage', 'tau', 'model_dir',
           'output_limit', 'guard_db', 'reference_rms')
WARM = {'mu', 'normalized', 'leakage'}  # changes that keep the weights


_desc = descriptor


def controller_config(p: dict) -> ControllerConfig:
    """ROS parameter values -> ControllerConfig (raises ControllerError)."""
    return ControllerConfig(L=int(p['L']), mu=None if p['mu'] < 0 else float(p['mu']),
                            normalized=bool(p['normalized']), leakage=float(p['leakage']),
                            tau=None if p['tau'] < 0 else int(p['tau']),
                            model_dir=p['model_dir'] or None)


class ControllerNode(Node):
    def __init__(self):
        super().__init__('anc_controller')
        S, I, D, B = (ParameterType.PARAMETER_STRING, ParameterType.PARAMETER_INTEGER,
                      ParameterType.PARAMETER_DOUBLE, ParameterType.PARAMETER_BOOL)
        spec = {
            'algorithm': ('c_fxlms', _desc('controller: ' + ', '.join(controllers.available()),
                                           S)),
            'mu': (-1.0, _desc('step size; -1 = the algorithm\'s default normalized step; '
                               'a given mu is absolute unless normalized', D,
                               frange=(-1.0, 100.0))),
            'L': (160, _desc('control filter taps', I, irange=(1, 4096))),
            'normalized': (False, _desc('a given mu is a normalized step in [0, 2) (the '
                                        'default step always is)', B)),
            'leakage': (0.0, _desc('weight leakage in [0, 1)', D, frange=(0.0, 0.999))),
            'tau': (-1, _desc('modelling delay of decoupled controllers; -1 = default', I,
                              irange=(-1, 4096))),
            'model_dir': ('', _desc('DecNet checkpoint directory; \'\' = cached default', S)),
            'output_limit': (0.0, _desc('absolute drive clip; 0 = 50 x the RMS drive the '
                                        'path set needs at the reference level', D,
                                        frange=(0.0, 1e12))),
            'reference_rms': (0.0, _desc('RMS level of the reference; 0 = from /anc/config '
                                         '(1 if it has none)', D, frange=(0.0, 1e12))),
            'guard_db': (30.0, _desc('mute and reset when error power exceeds the disturbance '
                                     'power by this much (dB)', D, frange=(0.0, 200.0))),
        }
        for name, (default, desc) in spec.items():
            self.declare_parameter(name, default, desc)
        self.p = {name: self.get_parameter(name).value for name in spec}
        self.add_on_set_parameters_callback(self.on_set)
        self.add_post_set_parameters_callback(self.post_set)

        self.pub_drive = self.create_publisher(Image, qos.DRIVE, qos.FRAMES)
        self.pub_metrics = self.create_publisher(Float32MultiArray, qos.METRICS, qos.STATUS)
        self.pub_diag = self.create_publisher(DiagnosticArray, qos.DIAGNOSTICS, qos.STATUS)
        self.create_subscription(String, qos.CONFIG, self.on_config, qos.CONFIG_QOS)
        self.create_subscription(Image, qos.REFERENCE, self.on_reference, qos.FRAMES)
        self.create_subscription(Image, qos.ERROR, self.on_error, qos.FRAMES)
        self.create_subscription(Image, qos.DISTURBANCE, self.on_disturbance, qos.FRAMES)
        self.create_timer(1.0, self.publish_diagnostics)

        self.ctrl = None
        self.session = None
        self.refs: dict[int, np.ndarray] = {}
        self.errors: dict[int, np.ndarray] = {}
        self.dpow: dict[int, np.ndarray] = {}
        self.epow: dict[int, np.ndarray] = {}  # error power of adapted frames, for metrics
        self.next_drive = 0
        self.expect_adapt = None
        self.mute = False
        self.pending = None  # (controller, changed names), applied at the next frame
        self._validated = None
        self.last_nr = None
        self.d_level = None
        self.stats = {'frames': 0, 'guard_trips': 0, 'late_frames': 0, 'dropped_stamps': 0,
                      'out_of_order': 0, 'malformed': 0, 'swaps': 0, 'rejected_sets': 0}
        self.last_swap = ''
        self.last_event = ''
        self.state = 'waiting for /anc/config'

    # -- parameters --------------------------------------------------------------------------
    def on_set(self, params) -> SetParametersResult:
        new = dict(self.p)
        for prm in params:
            if prm.name in TUNABLE:
                new[prm.name] = prm.value
        try:
            if new['algorithm'] not in controllers.REGISTRY:
                raise ControllerError(f'unknown algorithm {new["algorithm"]!r}: valid ones are '
                                      f'{", ".join(controllers.available())}')
            controller_config(new)
            if new['model_dir']:
                net = 'deep_manc' if new['algorithm'] == 'deep_manc' else 'decnet'
                if not (pathlib.Path(new['model_dir']) / f'{net}.safetensors').is_file():
                    raise ControllerError(f'model_dir {new["model_dir"]!r} holds no '
                                          f'{net}.safetensors')
            if self.session is not None and any(
                    p.name in TUNABLE and p.name not in ('output_limit', 'guard_db')
                    for p in params):
                # Build now (may train a model on first use) and reject what cannot be
                # built; post_set hands it to the frame loop.
                self._validated = self._build(new)
        except (ControllerError, ValueError) as exc:
            self.stats['rejected_sets'] += 1
            self.last_event = f'rejected: {exc}'
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def post_set(self, params):
        changed = {p.name for p in params if p.name in TUNABLE}
        for prm in params:
            if prm.name in TUNABLE:
                self.p[prm.name] = prm.value
        ctrl, self._validated = self._validated, None
        if self.session is None or ctrl is None or not changed - {'output_limit', 'guard_db'}:
            return
        self.pending = (ctrl, changed)

    def _build(self, p) -> controllers.Controller:
        ps = self.session['paths']
        cfg = controller_config(p)
        if controllers.REGISTRY[p['algorithm']].needs_input_stats:
            raise ControllerError(f'{p["algorithm"]} is an offline oracle (needs the whole '
                                  f'reference); use it with anc run')
        ctrl = controllers.make(p['algorithm'], cfg,
                                ControllerContext(ps, reference_rms=self.reference_rms(p)))
        # Warm-up: load every compiled kernel now, not during the first frames of a
        # realtime session (each first call costs tens of ms: deadline misses).
        N = self.session['N']
        ctrl.drive(np.zeros((ps.R, N)))
        ctrl.adapt(np.zeros((ps.K, N)))
        ctrl.reset()
        # What building it allocated (a model, torch for Deep MANC) leaves the collector's
        # work too: a full collection over it had taken 63-109 ms in a realtime session.
        gc.freeze()
        return ctrl

    def reference_rms(self, p) -> float:
        """The reference level: the parameter, else /anc/config's, else 1."""
        if p['reference_rms'] > 0:
            return float(p['reference_rms'])
        return controllers.reference_level(self.session.get('reference_rms'))

    def output_limit(self) -> float:
        if self.p['output_limit'] > 0:
            return float(self.p['output_limit'])
        level = self.reference_rms(self.p)
        if self._auto_limit[0] != level:
            self._auto_limit = (level, controllers.default_output_limit(
                self.session['paths'], level))
        return self._auto_limit[1]

    def apply_pending(self, b: int):
        ctrl, changed = self.pending
        self.pending = None
        old = self.ctrl
        warm = old is not None and changed <= WARM and type(old) is type(ctrl)
        if warm:
            ctrl.load_state(old.state())
        self.ctrl = ctrl
        self.stats['swaps'] += 1
        self.last_swap = (f'frame {b} (sample {b * self.session["N"]}): '
                          f'{old.name if old else "-"} -> {ctrl.name} mu {ctrl.mu:g} '
                          f'({"warm" if warm else "fresh"}; changed {sorted(changed)})')
        self.get_logger().info('applied ' + self.last_swap)
        self.publish_diagnostics()

    # -- session -----------------------------------------------------------------------------
    def on_config(self, msg: String):
        try:
            cfg = json.loads(msg.data)
            ps = paths.resolve(cfg['paths'], fs=int(cfg['fs']))
            if ps.digest() != cfg['paths_sha256']:
                raise ValueError(f'path set {cfg["paths"]!r} here differs from the '
                                 f'simulator\'s (sha256 {cfg["paths_sha256"][:12]})')
            if ps.K != int(cfg['K']) or ps.R != int(cfg['R']):
                raise ValueError('K/R of /anc/config do not match the path set')
            controllers.reference_level(cfg.get('reference_rms'))  # validates it
        except (ValueError, KeyError, TypeError) as exc:
            self.state = f'bad /anc/config: {exc}'
            self.get_logger().error(self.state)
            return
        if self.session is not None:
            old = self.session
            if any(old[k] != cfg[k] for k in ('fs', 'K', 'R', 'N')) or \
                    old['paths_sha256'] != cfg['paths_sha256']:
                self.get_logger().error('a new /anc/config changes the structure: restart '
                                        'the controller node')
                return
        first = self.session is None
        self.session = {'paths': ps, 'fs': int(cfg['fs']), 'K': int(cfg['K']),
                        'R': int(cfg['R']), 'N': int(cfg['N']), 'mode': cfg.get('mode'),
                        'paths_sha256': cfg['paths_sha256'],
                        'reference_rms': cfg.get('reference_rms')}
        self._auto_limit = (None, None)  # (reference level, clip) of output_limit 0
        if first:
            for name in ('fs', 'K', 'R', 'N'):
                self.declare_parameter('session_' + name, self.session[name],
                                       _desc(f'{name} of the session (from /anc/config)',
                                             ParameterType.PARAMETER_INTEGER,
                                             read_only=True))
        try:
            self.ctrl = self._build(self.p)
        except (ControllerError, ValueError) as exc:
            self.state = f'cannot build {self.p["algorithm"]}: {exc}'
            self.get_logger().error(self.state)
            self.ctrl = controllers.make('off', ControllerConfig(), ps)
        self.refs.clear()
        self.errors.clear()
        self.next_drive, self.expect_adapt = 0, None
        self.period = self.session['N'] / self.session['fs']
        self.wait_since = np.inf
        self.state = 'running'
        self.get_logger().info(f'session {ps.name}: K {ps.K}, N {self.session["N"]}, '
                               f'{self.session["mode"]}; controller {self.ctrl.name} '
                               f'(mu {self.ctrl.mu:g}, {self.ctrl.macs_per_sample()} MAC/sample)')
        self.progress()

    def frame_index(self, msg: Image) -> int | None:
        idx = codec.sample_index(msg.header.stamp, self.session['fs'])
        if idx % self.session['N']:
            return None
        return idx // self.session['N']

    def decode(self, msg: Image, rows: int, what: str):
        if self.session is None:
            return None, None
        try:
            a = codec.from_msg(msg, rows, self.session['N'], what)
        except codec.CodecError as exc:
            self.stats['malformed'] += 1
            self.last_event = str(exc)
            self.get_logger().warn(str(exc), throttle_duration_sec=2.0)
            return None, None
        b = self.frame_index(msg)
        if b is None:
            self.stats['malformed'] += 1
            self.last_event = f'{what}: stamp not on a frame boundary'
            return None, None
        return a, b

    def on_reference(self, msg: Image):
        x, b = self.decode(msg, self.session['R'] if self.session else 0, 'reference')
        if x is None:
            return
        if b < self.next_drive or b in self.refs:
            self.stats['out_of_order'] += 1
            return
        self.refs[b] = x
        self.progress()

    def on_error(self, msg: Image):
        e, b = self.decode(msg, self.session['K'] if self.session else 0, 'error')
        if e is None:
            if self.session is not None and self.expect_adapt is not None and \
                    self.session['mode'] == 'lockstep':
                # A malformed error frame never becomes valid: skip its update.
                self.skip_adapt()
                self.progress()
            return
        if self.expect_adapt is None or b < self.expect_adapt:
            return  # its frame was closed without it (counted in late_frames)
        self.errors[b] = e
        self.progress()

    def on_disturbance(self, msg: Image):
        d, b = self.decode(msg, self.session['K'] if self.session else 0, 'disturbance')
        if d is not None:
            self.dpow[b] = np.mean(d ** 2, axis=1)
            for old in [k for k in self.dpow if k < b - 64]:
                del self.dpow[old]
            self.publish_metrics(b)

    # -- the frame loop ----------------------------------------------------------------------
    def progress(self):
        if self.session is None or self.ctrl is None:
            return
        while True:
            if self.expect_adapt is not None:
                b = self.expect_adapt
                if b in self.errors:
                    self.adapt(b, self.errors.pop(b))
                elif self.session['mode'] == 'realtime' and self.refs and \
                        time.monotonic() - self.wait_since > 0.3 * self.period:
                    # A newer reference has waited 30 % of a frame for this error frame:
                    # drive on without its update.
                    self.skip_adapt()
                    self.stats['late_frames'] += 1
                else:
                    if self.refs and self.wait_since == np.inf:
                        self.wait_since = time.monotonic()
                    return
            if not self.refs:
                return
            b = min(self.refs)
            if b > self.next_drive:
                self.stats['dropped_stamps'] += b - self.next_drive
                self.last_event = f'stamp gap: frames {self.next_drive}..{b - 1} missing'
                self.next_drive = b
            if b != self.next_drive:
                return
            self.drive(b, self.refs.pop(b))

    def drive(self, b: int, x: np.ndarray):
        self.wait_since = np.inf
        if self.pending is not None:
            self.apply_pending(b)
        u = self.ctrl.drive(x)
        if self.mute or not np.all(np.isfinite(u)):
            if not self.mute:
                self.trip(b, 'controller output is NaN/Inf')
            u = np.zeros_like(u)
            self.mute = False
        lim = self.output_limit()
        np.clip(u, -lim, lim, out=u)
        self.pub_drive.publish(codec.to_msg(u, b * self.session['N'], self.session['fs'],
                                            'drive'))
        self.expect_adapt = b
        self.next_drive = b + 1

    def adapt(self, b: int, e: np.ndarray):
        self.expect_adapt = None
        self.errors = {k: v for k, v in self.errors.items() if k > b}
        epow = np.mean(e ** 2, axis=1)
        ref = self.d_level
        # Metrics go out when frame b's disturbance is here too (it is published after the
        # next reference, off the lockstep critical path); older ones without it, with NaN.
        self.epow[b] = epow
        for old in [k for k in self.epow if k < b - 1]:
            self.publish_metrics(old, force=True)
        self.publish_metrics(b)
        self.stats['frames'] += 1
        if ref is not None and np.any(epow > np.maximum(ref, 1e-30) *
                                      10 ** (self.p['guard_db'] / 10)):
            self.ctrl.skip_adapt()
            self.trip(b, f'error power {10 * np.log10(epow.max() / ref.max()):.1f} dB above '
                         f'the disturbance')
            return
        self.ctrl.adapt(e)

    def publish_metrics(self, b: int, force: bool = False):
        if b not in self.epow or (b not in self.dpow and not force):
            return
        epow = self.epow.pop(b)
        dp = self.dpow.pop(b, None)
        if dp is not None:
            self.d_level = dp if self.d_level is None else 0.99 * self.d_level + 0.01 * dp
        nr = 10 * np.log10(np.maximum(dp, 1e-30) / np.maximum(epow, 1e-30)) if dp is not None \
            else np.full(len(epow), np.nan)
        self.last_nr = nr
        self.pub_metrics.publish(Float32MultiArray(data=codec.float_array(
            np.r_[10 * np.log10(np.maximum(epow, 1e-30)), nr])))

    def skip_adapt(self):
        self.ctrl.skip_adapt()
        self.expect_adapt = None

    def trip(self, b: int, why: str):
        self.stats['guard_trips'] += 1
        self.mute = True
        self.ctrl.reset()
        self.last_event = f'guard at frame {b}: {why}; drive muted, controller reset'
        self.get_logger().warn(self.last_event, throttle_duration_sec=1.0)

    def publish_diagnostics(self):
        st = DiagnosticStatus(name='anc_controller', hardware_id='anc')
        st.level = DiagnosticStatus.OK
        if self.stats['guard_trips'] or self.stats['malformed'] or self.stats['dropped_stamps']:
            st.level = DiagnosticStatus.WARN
        if self.session is None:
            st.level = DiagnosticStatus.STALE
        st.message = self.state
        nr = '' if self.last_nr is None else ','.join(f'{v:.2f}' for v in self.last_nr)
        vals = {'algorithm': self.ctrl.name if self.ctrl else self.p['algorithm'],
                'mu': f'{self.ctrl.mu:g}' if self.ctrl else '',
                'normalized': bool(self.ctrl.normalized) if self.ctrl else '',
                'output_limit': f'{self.output_limit():.4g}' if self.session else '',
                'reference_rms': f'{self.reference_rms(self.p):.4g}' if self.session else '',
                'state': self.state,
                'nr_db': nr, 'next_frame': self.next_drive, 'last_swap': self.last_swap,
                'last_event': self.last_event, **self.stats}
        st.values = [KeyValue(key=k, value=str(v)) for k, v in vals.items()]
        msg = DiagnosticArray(status=[st])
        if self.session is not None:
            msg.header.stamp = codec.stamp_of(self.next_drive * self.session['N'],
                                              self.session['fs'])
        self.pub_diag.publish(msg)


def main(args=None):
    rclpy.init(args=args)
    node = None
    try:
        node = ControllerNode()
        gc.freeze()  # start-up objects leave the collector's work
        # Young-generation collections stay short (the default 700; at 50 000 each took
        # 10-14 ms, near a frame period), and no automatic full collection runs while the
        # node serves frames (one took 63-109 ms in a realtime session); frames make no
        # cycles. Measured with gc.callbacks: every pause under 2 ms over 60 s.
        gc.set_threshold(700, 10, 1_000_000)
        ex = EventsExecutor()
        ex.add_node(node)
        while rclpy.ok():
            ex.spin_once(timeout_sec=0.1)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            # One machine-readable line for supervisors and tests.
            ctrl = node.ctrl
            print(json.dumps({'anc_controller': {
                'algorithm': ctrl.name if ctrl else None, 'last_swap': node.last_swap,
                'mu': ctrl.mu if ctrl else None,
                'normalized': bool(ctrl.normalized) if ctrl else None,
                'output_limit': node.output_limit() if node.session else None,
                **node.stats}}), flush=True)
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
