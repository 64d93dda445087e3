"""anc_controller: an ANC controller of the anc_core registry as a ROS 2 node.

A thin adapter over :class:`anc_core.runtime.ControllerRuntime`, which decides everything
(frame order, acceptance of frames, swaps, fades, clip, guard): this file only declares
parameters, decodes and encodes frames, and publishes.

Subscribes /anc/config (a :class:`anc_core.session.SessionConfig`), /anc/reference,
/anc/error and, when the session has it, /anc/disturbance (only for NR metrics and the
guard's pre-control level); publishes /anc/drive, /anc/metrics (per-channel error power
dB, then NR dB, NaN without the disturbance) and /diagnostics (a status at 1 Hz, and one
``anc_controller/event`` status per event: swaps, guard trips, back-offs, holds, gaps,
rejections, skipped updates, fades, each with its frame index).

Controllers are built in a worker thread, never in a parameter callback or on the
executor: a swap is validated at once (unknown names, ranges, a checkpoint that does not
exist) and applied at the frame boundary after its controller is ready (training a model on
first use included: in a process of its own, :func:`anc_core.procs.prepare_in_subprocess`);
until then the current controller keeps driving, and /diagnostics says ``preparing``.
"""

from __future__ import annotations

import collections
import concurrent.futures
import gc
import json
import os
import time
import uuid

# Small per-frame matrix products: one BLAS thread. Idle OpenBLAS threads spin and steal
# the cores the simulator needs (measured: 1.1x instead of 5x real time for decnet_lms).
os.environ.setdefault('OPENBLAS_NUM_THREADS', '1')
os.environ.setdefault('OMP_NUM_THREADS', '1')
# Lockstep is a chain of small messages: synchronous publication cuts the latency of each
# hop (measured 7.3x vs 4.9x real time for c_fxlms). Read by rmw_fastrtps at init.
os.environ.setdefault('RMW_FASTRTPS_PUBLICATION_MODE', 'SYNCHRONOUS')

import numpy as np  # noqa: E402
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterType, SetParametersResult
from rclpy.executors import ExternalShutdownException
from rclpy.experimental import EventsExecutor
from rclpy.node import Node
from sensor_msgs.msg import Image
from std_msgs.msg import Float32MultiArray, String

from anc_bringup import codec, graphparams, qos
from anc_bringup.params import coerce, declare, descriptor, exit_with_parent
from anc_core import controllers, identify, paths, procs, runtime
from anc_core.cache import holds_model
from anc_core.controllers import ControllerConfig, ControllerContext, ControllerError
from anc_core.session import BuildFailed, SessionConfig, SessionError

SPEC = graphparams.CONTROLLER  # name: (default, type, description, range)
SESSION = {'secondary_model', 'identify_seconds', 'aux_db'}  # fixed once a session runs
REBUILD = {'algorithm', 'mu', 'L', 'normalized', 'leakage', 'tau', 'model_dir',
           'reference_rms', 'adapt_band'}
WARM = {'mu', 'normalized', 'leakage'}  # changes that keep the weights


def controller_config(p: dict) -> ControllerConfig:
    """ROS parameter values -> ControllerConfig (raises ControllerError)."""
    return ControllerConfig(L=int(p['L']), mu=None if p['mu'] < 0 else float(p['mu']),
                            normalized=bool(p['normalized']),
                            leakage=None if p['leakage'] < 0 else float(p['leakage']),
                            tau=None if p['tau'] < 0 else int(p['tau']),
                            model_dir=p['model_dir'] or None, adapt_band=p['adapt_band'])


def identify_config(p: dict) -> identify.IdentifyConfig:
    """ROS parameter values -> IdentifyConfig (raises ControllerError)."""
    try:
        return identify.IdentifyConfig(seconds=float(p['identify_seconds']),
                                       aux_db=float(p['aux_db']))
    except identify.IdentifyError as exc:
        raise ControllerError(str(exc)) from None


def check_secondary_model(sm: str):
    """'', paths, identify, or a readable path-set file."""
    if sm in ('', 'paths', 'identify'):
        return
    try:
        paths.load(sm)
    except paths.PathSetError as exc:
        raise ControllerError(f"secondary_model must be '', paths, identify or a path-set "
                              f".npz: {exc}") from None


def check_model_dir(d: str):
    """A given model_dir must hold a checkpoint (checked before any session)."""
    if not d:
        return
    if not any(holds_model(d, n) for n in ('decnet', 'deep_manc')):
        raise ControllerError(f'model_dir {d!r}: no DecNet or Deep MANC checkpoint there '
                              f'(decnet.safetensors + decnet.json, or deep_manc.*); prepare '
                              f'one with `anc train decnet --paths SET --out {d}`')


class ControllerNode(Node):
    def __init__(self):
        super().__init__('anc_controller')
        # a name not in the table (or a session_* one, set from /anc/config) stops the node
        self.p = declare(self, SPEC, reserved=graphparams.CONTROLLER_SESSION)
        self.validate(self.p)  # raises: a bad start-up value stops the node
        self.add_on_set_parameters_callback(self.on_set)
        self.add_post_set_parameters_callback(self.post_set)
        self.token = f'{os.getpid()}-{uuid.uuid4().hex[:8]}'
        self.pub_drive = self.create_publisher(Image, qos.DRIVE, qos.FRAMES)
        self.pub_metrics = self.create_publisher(Float32MultiArray, qos.METRICS, qos.STATUS)
        self.pub_diag = self.create_publisher(DiagnosticArray, qos.DIAGNOSTICS, qos.STATUS)
        self.create_subscription(String, qos.CONFIG, self.on_config, qos.CONFIG_QOS)
        self.create_subscription(Image, qos.REFERENCE, self.on_frame('reference'), qos.FRAMES)
        self.create_subscription(Image, qos.ERROR, self.on_frame('error'), qos.FRAMES)
        self.create_subscription(Image, qos.DISTURBANCE, self.on_frame('disturbance'),
                                 qos.FRAMES)
        self.create_timer(1.0, self.publish_status)
        self.create_timer(0.05, self.pump)
        self.worker = concurrent.futures.ThreadPoolExecutor(1, 'anc-build')
        self.building = None  # (future, changed names, warm, what, model)
        self.mode = ''  # paths | file | identify, once the session is known
        self.nets: dict[str, str] = {}  # algorithm -> the checkpoint it last ran
        self.session: SessionConfig | None = None
        self.ps = None
        self.rt: runtime.ControllerRuntime | None = None
        self.fatal = ''
        self.early = collections.deque(maxlen=256)  # (callback, frame) before /anc/config
        self.state = 'waiting for /anc/config'
        self.last_event = ''
        self.last_swap = ''
        self.rejected_params = 0
        self.rejected_at, self.rejected_since = -1e9, 0  # rate limit of rejection reports
        self.last_nr = None

    # -- parameters ---------------------------------------------------------------------
    def validate(self, p: dict):
        graphparams.check_algorithm(p['algorithm'])  # the list says what the graph runs
        controller_config(p)
        check_model_dir(p['model_dir'])
        identify_config(p)
        check_secondary_model(p['secondary_model'])

    def on_set(self, params) -> SetParametersResult:
        new = dict(self.p)
        try:
            for prm in params:
                if prm.name in SPEC:
                    new[prm.name] = coerce(prm.name, prm.value, SPEC[prm.name])
                    if prm.name in SESSION and self.session is not None and \
                            new[prm.name] != self.p[prm.name]:
                        raise ControllerError(f'{prm.name} is fixed for the session that '
                                              f'runs; restart the controller to change it')
            self.validate(new)
        except (ControllerError, ValueError) as exc:
            self.last_event = f'rejected parameters: {exc}'
            self.rejected_params += 1
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def post_set(self, params):
        changed = {prm.name for prm in params if prm.name in SPEC}
        for n in changed:
            self.p[n] = coerce(n, self.get_parameter(n).value, SPEC[n])
        if self.rt is None:
            return
        self.rt.output_limit = self.output_limit()
        self.rt.guard = runtime.GuardConfig(guard_db=self.p['guard_db'])
        if 'enabled' in changed or 'fade_frames' in changed:
            self.rt.set_enabled(self.p['enabled'], self.p['fade_frames'])
        if changed & REBUILD:
            self.build(changed & REBUILD, warm=changed & REBUILD <= WARM)

    def reference_rms(self) -> float:
        if self.p['reference_rms'] > 0:
            return float(self.p['reference_rms'])
        return controllers.reference_level(self.session.reference_rms or None)

    def output_limit(self) -> float:
        if self.p['output_limit'] > 0:
            return float(self.p['output_limit'])
        if self.ps is None:  # identify, before the first model: the aux noise alone plays
            return identify.PROVISIONAL_LIMIT
        return controllers.default_output_limit(self.ps, self.reference_rms())

    # -- building controllers (worker thread) ------------------------------------------
    def make(self, p: dict) -> controllers.Controller:
        return self.make_from(p['algorithm'], controller_config(p))

    def train_and_make(self, algorithm: str, cfg: ControllerConfig,
                       ps: paths.PathSet) -> controllers.Controller:
        """The worker's job: train the model in a process of its own (torch and the
        training loop never share this interpreter with the frames), then load it."""
        procs.prepare_in_subprocess(algorithm, cfg, ps)
        return self.make_from(algorithm, cfg, ps)

    def make_from(self, algorithm: str, cfg: ControllerConfig,
                  ps: paths.PathSet | None = None) -> controllers.Controller:
        """``algorithm`` on the secondary-path model ``ps`` (default: the current one)."""
        ps = ps or self.ps
        if ps is None:
            raise ControllerError('no secondary-path model yet (identifying)')
        ctrl = controllers.make(algorithm, cfg,
                                ControllerContext(ps, reference_rms=self.reference_rms()))
        ctrl.warm(self.session.N)  # its compiled kernels now, not in a frame of the session
        return ctrl

    def build(self, changed: set, warm: bool):
        """A controller whose model is ready is built at once (milliseconds); one that
        must train first is built in the worker while the current one keeps driving."""
        if self.ps is None:  # identifying: the controller is built on the model it finds
            return
        p = dict(self.p)
        cfg = controller_config(p)
        self.build_one(p['algorithm'], cfg, changed, warm)

    def build_one(self, algorithm: str, cfg: ControllerConfig, changed: set, warm: bool,
                  model: paths.PathSet | None = None, resume: bool = False):
        ps = model or self.ps
        what = f'{algorithm} ({", ".join(sorted(changed))})'
        fut = concurrent.futures.Future()
        try:
            slow = controllers.REGISTRY[algorithm].needs_training(cfg, ps)
        except (ControllerError, ValueError):
            slow = False
        if slow:
            fut = self.worker.submit(self.train_and_make, algorithm, cfg, ps)
            self.state = f'preparing {what} (training its model on first use)'
        else:
            try:
                fut.set_result(self.make_from(algorithm, cfg, ps))
            except (ControllerError, ValueError, OSError) as exc:
                fut.set_exception(exc)
        self.building = (fut, changed, warm, what, model, resume)
        if not slow:
            self.collect()

    def on_model(self, upd):
        """The self-calibration measured a model: rebuild on it (a fallback on the same
        model drives while a controller that must train is trained)."""
        if self.building is not None and self.building[4] is not None and \
                not self.building[0].done():
            # a model is training for a model this one replaces: drop it (queued: never
            # starts; in training: its process is ended)
            if not self.building[0].cancel():
                procs.stop_training()
        self.ps = upd.paths
        self.rt.output_limit = self.output_limit()
        alg = self.p['algorithm']
        plan = identify.rebuild_plan(alg, controller_config(self.p), upd, self.nets.get(alg))
        for a, c, warm, _slow, resume in plan:
            self.build_one(a, c, {'secondary_model'}, warm, upd.paths, resume)
        self.get_logger().info(f'secondary-path model ({upd.reason}) in use: '
                               + ' then '.join(a for a, *_ in plan))

    def collect(self):
        fut, changed, warm, what, model, resume = self.building
        if not fut.done():
            return
        self.building = None
        if model is not None and model is not self.ps:
            return  # built for a model that a newer one replaced
        try:
            ctrl = fut.result()
        except Exception as exc:  # noqa: BLE001  (a failed build or training: the node goes on)
            msg = f'cannot build {what}: {exc}'
            self.get_logger().error(msg)
            if model is not None:  # a measured model that does not admit it: the fallback
                self.publish_event(BuildFailed(self.rt.next_drive, what, str(exc),
                                               identify.FALLBACK))
                if self.rt.ctrl is None or self.rt.ctrl.name != identify.FALLBACK:
                    self.build_one(identify.FALLBACK, identify.fallback_for(
                        controller_config(self.p)), changed, False, model)
                return
            if self.rt.ctrl is None:  # nothing to fall back on: stop, do not run 'off'
                self.fatal = msg
            self.state = msg
            return
        gc.freeze()  # what building allocated (a model) leaves the collector's work
        self.rt.request_swap(ctrl, changed, warm, model, resume)
        if getattr(ctrl, 'model_dir', None):
            self.nets[ctrl.name] = ctrl.model_dir
        self.state = 'running'

    # -- session ------------------------------------------------------------------------
    def on_config(self, msg: String):
        try:
            cfg = SessionConfig.from_json(msg.data)
            mode, ps = self.resolve_model(cfg)
        except (ValueError, KeyError, TypeError) as exc:
            self.state = f'bad /anc/config: {exc}'
            self.get_logger().error(self.state)
            return
        if self.session is not None:
            if cfg != self.session:
                self.get_logger().error('a new /anc/config: restart the controller node')
            return
        self.session, self.ps, self.mode = cfg, ps, mode
        for name in ('fs', 'K', 'R', 'N'):
            self.declare_parameter('session_' + name, getattr(cfg, name), descriptor(
                f'{name} of the session (from /anc/config)', ParameterType.PARAMETER_INTEGER,
                read_only=True))
        selfcal = None
        if mode == 'identify':
            selfcal = identify.SelfCal(identify_config(self.p), cfg.fs, cfg.K, cfg.R, cfg.N)
            self.warm_up(cfg)
        self.rt = runtime.ControllerRuntime(cfg, None, self.output_limit(),
                                            runtime.GuardConfig(guard_db=self.p['guard_db']),
                                            build=self.make_from, selfcal=selfcal)
        if not self.p['enabled']:
            self.rt.set_enabled(False, 0)
        self.build({'algorithm'}, warm=False)
        if mode == 'identify':
            self.state = 'identifying the secondary paths'
        early, self.early = list(self.early), collections.deque(maxlen=256)
        for cb, m in early:  # frames that came before the configuration
            cb(m)
        self.get_logger().info(f'session {cfg.paths_name}: K {cfg.K}, N {cfg.N}, {cfg.mode}; '
                               f'secondary-path model: {mode}'
                               + (f' ({ps.name})' if mode == 'file' else '')
                               + f'; {self.p["algorithm"]}')

    def warm_up(self, cfg: SessionConfig):
        """identify: the first model arrives mid-session. Load now, before any frame, what
        building on it will need (the fallback's and a fast controller's compiled kernels,
        the estimator's BLAS): measured, the first hand-over otherwise cost a burst of 20
        realtime deadline misses."""
        identify.warm_up(identify_config(self.p), cfg.fs, cfg.K, cfg.R, cfg.N)
        dummy = identify.placeholder_model(cfg.fs, cfg.K, cfg.R)
        algs = {identify.FALLBACK, self.p['algorithm']}
        for alg in sorted(algs):
            try:
                c = controller_config(self.p)
                if not controllers.REGISTRY[alg].needs_training(c, dummy):
                    self.make_from(alg, c, dummy)
            except (ControllerError, ValueError):
                pass  # it cannot be built on pure delays: its own build reports

    def resolve_model(self, cfg: SessionConfig) -> tuple[str, paths.PathSet | None]:
        """The secondary-path model of the session: ('paths', the announced set),
        ('file', a model file) or ('identify', None). Under identify the announced set is
        never opened."""
        sm = self.p['secondary_model']
        if sm == 'identify':
            return 'identify', None
        if sm not in ('', 'paths'):
            m = paths.load(sm)
            if (m.K, m.R, m.fs) != (cfg.K, cfg.R, cfg.fs):
                raise SessionError(f'secondary_model {sm}: K {m.K}, R {m.R}, fs {m.fs} do '
                                   f'not fit the session (K {cfg.K}, R {cfg.R}, fs {cfg.fs})')
            return 'file', m
        try:
            ps = paths.resolve(cfg.paths, fs=cfg.fs)
            if ps.digest() != cfg.paths_sha256:
                raise SessionError(f'path set {cfg.paths!r} here differs from the '
                                   f'simulator\'s (sha256 {cfg.paths_sha256[:12]})')
            if (ps.K, ps.R) != (cfg.K, cfg.R):
                raise SessionError('K/R of /anc/config do not match the path set')
        except (ValueError, OSError) as exc:
            if sm == 'paths':
                raise
            self.get_logger().warn(f'the announced path set is not usable here ({exc}): '
                                   f'the controller identifies its secondary paths')
            return 'identify', None
        return 'paths', ps

    def on_frame(self, what: str):
        rows = 'R' if what == 'reference' else 'K'

        def cb(msg: Image):
            if self.rt is None:  # before /anc/config: the newest are kept and fed in
                self.early.append((cb, msg))
                return
            try:
                b, a = codec.decode_frame(msg, getattr(self.session, rows), self.session.N,
                                          self.session.fs, what)
            except codec.CodecError as exc:
                self.rt.malformed(what, str(exc))
            else:
                token = runtime.split_frame_id(msg.header.frame_id)[1]
                getattr(self.rt, what)(b, a, token)
            self.pump()
        return cb

    def pump(self):
        if self.rt is None:
            return
        if self.building is not None:
            self.collect()
        for b, u in self.rt.step(time.monotonic()):
            self.pub_drive.publish(codec.to_msg(u, b * self.session.N, self.session.fs,
                                                f'drive@{self.session.source}/{self.token}'))
        upd = self.rt.take_model_update()
        if upd is not None:
            self.on_model(upd)
        events, mets = self.rt.drain()
        for ev in events:
            self.publish_event(ev)
        for m in mets:
            nr = m.nr_db if m.nr_db is not None else np.full(len(m.error_db), np.nan)
            self.last_nr = nr
            self.pub_metrics.publish(Float32MultiArray(data=codec.float_array(
                np.r_[m.error_db, nr])))

    # -- diagnostics ----------------------------------------------------------------------
    def publish_event(self, ev):
        extra = {}
        if ev.kind == 'rejected':
            # A flood of foreign frames must not become a flood of diagnostics: the first
            # rejection, then at most one per second, with the count since the last one.
            self.rejected_since += 1
            now = time.monotonic()
            if now - self.rejected_at < 1.0:
                return
            extra = {'count': str(self.rejected_since)}
            self.rejected_at, self.rejected_since = now, 0
        self.last_event = str(ev)
        if ev.kind == 'swap':
            self.last_swap = str(ev)
        text = str(ev) + (f' ({extra["count"]} rejected since the last report)' if extra
                          else '')
        if ev.kind in ('swap', 'fade', 'identified'):
            self.get_logger().info(text)
        else:
            self.get_logger().warn(text)
        st = DiagnosticStatus(name='anc_controller/event', hardware_id='anc',
                              message=text, level=DiagnosticStatus.OK if ev.kind in
                              ('swap', 'fade', 'identified') else DiagnosticStatus.WARN)
        st.values = [KeyValue(key=k, value=v) for k, v in {**ev.as_dict(), **extra}.items()]
        self.pub_diag.publish(self.diag_array(st, ev.frame))

    def diag_array(self, st, frame):
        msg = DiagnosticArray(status=[st])
        if self.session is not None and frame >= 0:
            msg.header.stamp = codec.stamp_of(frame * self.session.N, self.session.fs)
        return msg

    def summary(self) -> dict:
        rt, c = self.rt, self.rt.ctrl if self.rt else None
        return {'algorithm': c.name if c else self.p['algorithm'],
                'mu': c.mu if c else None,
                'normalized': bool(c.normalized) if c else None,
                'output_limit': rt.output_limit if rt else None,
                'reference_rms': self.reference_rms() if self.session else None,
                'held': rt.held if rt else False,
                'next_frame': rt.next_drive if rt else 0,
                'last_swap': self.last_swap, 'rejected_parameters': self.rejected_params,
                'secondary_model': self.mode,
                'model': f'{self.ps.name} {self.ps.digest()[:12]}' if self.ps else '',
                'peak_rss_mb': _peak_rss_mb(),
                **(rt.stats if rt else {})}

    def publish_status(self):
        st = DiagnosticStatus(name='anc_controller', hardware_id='anc', message=self.state)
        st.level = DiagnosticStatus.STALE if self.rt is None else DiagnosticStatus.OK
        if self.rt is not None and (self.rt.stats['guard_trips'] or self.rt.held):
            st.level = DiagnosticStatus.WARN
        vals = {**self.summary(), 'state': self.state, 'last_event': self.last_event,
                'nr_db': '' if self.last_nr is None else
                ','.join(f'{v:.2f}' for v in self.last_nr),
                'nr_source': 'disturbance' if self.session is not None and
                self.session.publish_disturbance else 'none (no /anc/disturbance)'}
        st.values = [KeyValue(key=k, value=str(v)) for k, v in vals.items()]
        self.pub_diag.publish(self.diag_array(st, self.rt.next_drive if self.rt else -1))


def _peak_rss_mb() -> float | None:
    """This process's peak resident memory (VmHWM: of its own address space; getrusage's
    maxrss can carry the forking parent's over exec)."""
    try:
        with open('/proc/self/status') as f:
            for line in f:
                if line.startswith('VmHWM:'):
                    return round(int(line.split()[1]) / 1024, 1)
    except OSError:
        pass
    return None


def main(args=None):
    exit_with_parent()
    rclpy.init(args=args)
    node, code = None, 0
    try:
        node = ControllerNode()
        ex = EventsExecutor()
        ex.add_node(node)
        while rclpy.ok() and not node.fatal:
            ex.spin_once(timeout_sec=0.1)
        if node.fatal:
            print(f'anc_controller: {node.fatal}', flush=True)
            code = 2
    except (ControllerError, ValueError) as exc:
        print(f'anc_controller: {exc}', flush=True)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            if rclpy.ok():
                node.publish_status()
            # builds still queued never start; a model in training: its process ends with
            # the node (and its progress bar, on the same stream, is left without a newline)
            node.worker.shutdown(wait=False, cancel_futures=True)
            stopped = procs.stop_training()
            # One machine-readable line for supervisors and tests.
            print(('\n' if stopped else '') + json.dumps({'anc_controller': node.summary()}),
                  flush=True)
            node.worker.shutdown(wait=False, cancel_futures=True)
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == '__main__':
    raise SystemExit(main())
