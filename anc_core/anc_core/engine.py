"""The offline engine: a session of plant + controller, frame by frame.

Each frame b: u_b = drive(x_b); e_b = d_b + S * u_b + eta_b; adapt(e_b). With
``frame_size`` 1 this is the per-sample algorithm; the ROS graph runs the same calls
with frames of 32. Linear controllers run a fused compiled loop (the same kernels, so
the same numbers bit for bit as the frame loop; a test says so); others run the frame
loop in Python.

``run_guarded`` runs a session through :class:`anc_core.runtime.ControllerRuntime`, the
object the controller node runs: clip, guard, back-offs and swaps at given frames included,
so an offline run equals the lockstep graph by construction (``anc rerun`` uses it).
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from . import controllers
from .controllers import ControllerConfig, ControllerContext
from .paths import PathSet
from .plant import Plant, Signals, SpeakerPaths


@dataclasses.dataclass
class RunResult:
    x: np.ndarray  # (R, n)
    d: np.ndarray  # (K, n)
    e: np.ndarray  # (K, n)
    u: np.ndarray  # (K, n)
    eta: np.ndarray  # (K, n)
    fs: int
    algorithm: str
    mu: float
    normalized: bool
    frame_size: int
    wall_s: float
    macs_per_sample: int
    leakage: float = 0.0
    loudspeaker: object = None  # the plant's resolved curve (anc_core.loudspeaker)

    @property
    def seconds(self) -> float:
        return self.x.shape[1] / self.fs

    @property
    def realtime_factor(self) -> float:
        return self.seconds / max(self.wall_s, 1e-9)


def make_controller(algorithm: str, paths: PathSet, cfg: ControllerConfig,
                    x: np.ndarray | None = None, loudspeaker=None) -> controllers.Controller:
    """Build ``algorithm`` for ``paths``; oracles get the autocorrelation of ``x``, every
    controller the RMS level of ``x``; ``loudspeaker``: the curve it knows (None: none)."""
    return controllers.make(algorithm, cfg, context(algorithm, cfg, paths, x, loudspeaker))


def context(algorithm: str, cfg: ControllerConfig, paths: PathSet,
            x: np.ndarray | None = None, loudspeaker=None) -> ControllerContext:
    """What ``algorithm`` is built with offline (see :func:`make_controller`)."""
    rxx = None
    rms = None if x is None else np.sqrt(np.mean(np.asarray(x, dtype=np.float64) ** 2,
                                                 axis=1))
    cls = controllers.REGISTRY.get(algorithm)
    if cls is not None and cls.needs_input_stats:
        if x is None:
            raise controllers.ControllerError(f'{algorithm} needs the reference signal')
        rxx = controllers.autocorr(x, cfg.L + paths.Lp + paths.Ls)
    return ControllerContext(paths, rxx=rxx, reference_rms=rms, loudspeaker=loudspeaker)


def resolve_loudspeaker(spec, paths: PathSet, x: np.ndarray | None = None):
    """The plant's curve: ``spec`` (a text or ``Loudspeaker``; None = linear) placed at
    u_ref, the set's required drive at the RMS level of ``x`` (a unit level without x)."""
    from . import loudspeaker

    ls = loudspeaker.parse(spec)
    if ls.linear or ls.absolute is not None or ls.u_ref is not None:
        return ls
    rms = None if x is None else np.sqrt(np.mean(np.asarray(x, dtype=np.float64) ** 2,
                                                 axis=1))
    return ls.resolved(loudspeaker.reference_drive(paths, rms))


def run_guarded(paths: PathSet, algorithm: str, sig: Signals | None,
                cfg: ControllerConfig | None = None, frame_size: int = 32,
                output_limit: float = 0.0, guard=None, swaps: dict | None = None,
                publish_disturbance: bool = True, secondary_model=None,
                secondary_change: str = '', identify_cfg=None, noise: str = 'white',
                seconds: float = 0.0, seed: int = 0, eta_db: float = -40.0,
                on_frame=None, loudspeaker: str = ''):
    """The lockstep session of the graph, offline: the two runtimes of the nodes,
    ``ControllerRuntime`` and ``SimRuntime`` (on the given signals, or with ``sig`` None
    on the signals the simulator draws from noise, seconds, seed, eta_db), frame by frame.

    ``swaps`` = {frame: (algorithm, ControllerConfig, warm[, handover])} requested before
    that frame (``handover``: see ``ControllerRuntime.request_swap``).
    ``output_limit`` 0 = the default for the set and the reference level.
    ``secondary_model``: see :func:`anc_core.host.resolve_model` (the plant's own set is
    the announced one); with 'identify' the controller never
    sees ``paths``: it measures its model (:class:`anc_core.identify.SelfCal`, settings
    ``identify_cfg``), and a controller whose model must train lands after the training's
    measured wall time, as it would in the graph (a fallback drives meanwhile).
    ``secondary_change``: the plant's secondary paths change (``plant.CHANGE_FORMS``).
    ``on_frame(b, nframes)``: called after each frame (a progress bar).
    ``loudspeaker``: the plant's curve (``anc_core.loudspeaker`` spec); the controller
    knows it only with the known-plant model (``secondary_model`` 'paths').
    Returns (RunResult, runtime) (the runtime holds the events and counters)."""
    from . import host, identify, runtime
    from .session import SessionConfig
    from .simloop import SimLoop, SimLoopConfig
    from .simruntime import SimRuntime

    cfg = cfg or ControllerConfig()
    N = int(frame_size)
    source = 'offline'
    sim = SimRuntime(SessionConfig.for_paths(paths, N, publish_disturbance=publish_disturbance,
                                             source=source, secondary_change=secondary_change,
                                             noise=noise, seconds=float(seconds),
                                             seed=int(seed), eta_db=float(eta_db),
                                             loudspeaker=str(loudspeaker or '')),
                     paths, keep_signals=True, signals=sig)
    session = sim.session
    rms = np.asarray(session.reference_rms)
    x = None if sig is None else np.ascontiguousarray(sig.x, dtype=np.float64)

    def build_context(alg, c, ps, curve):
        # every controller the reference's level; an oracle its autocorrelation (the
        # offline engine has the whole reference)
        if x is None:
            return ControllerContext(ps, reference_rms=rms, loudspeaker=curve)
        return context(alg, c, ps, x, curve)

    spec = '' if secondary_model is None else secondary_model
    given = spec if isinstance(spec, PathSet) else None
    h = host.ControllerHost(
        host.HostParams(algorithm=algorithm, output_limit=float(output_limit),
                        secondary_model='' if given is not None else str(spec)),
        setup=host.HostSetup(config=cfg, context=build_context, model=given,
                             identify=identify_cfg or identify.IdentifyConfig(),
                             truth=sim.secondary_at, guard=guard or runtime.GuardConfig(),
                             inline=True))
    h.start(session, announced=paths)
    if h.fatal_error is not None:
        raise h.fatal_error
    rt = h.rt
    h.on_event = rt.events.append
    loop = SimLoop(sim, _InProcess(h, sim, swaps or {}, source, on_frame),
                   SimLoopConfig(startup_timeout_s=0.5, drive_timeout_s=0.0, settle_s=0.0,
                                 hold_gc=False, print_report=False), _Quiet())
    t0 = time.perf_counter()
    loop.run_lockstep()
    wall = time.perf_counter() - t0
    r = sim.recorded()
    ctrl = rt.ctrl
    res = RunResult(x=r['x'], d=r['d'], e=r['e'], u=r['u'], eta=r['eta'], fs=paths.fs,
                    algorithm=ctrl.name if ctrl else algorithm,
                    mu=ctrl.mu if ctrl else 0.0, normalized=ctrl.normalized if ctrl else True,
                    frame_size=N, wall_s=wall,
                    macs_per_sample=ctrl.macs_per_sample() if ctrl else 0,
                    loudspeaker=sim.loudspeaker)
    return res, rt


class _Quiet:
    info = warn = error = staticmethod(lambda text: None)


class _InProcess:
    """The wire of :class:`~anc_core.simloop.SimLoop` in one process: a frame the loop
    sends is handed to the host's runtime at once, which offers its drive back before the
    loop waits for it; what the controller node does between frames (a build that lands,
    a rebuild on a measured model) the host does here, in the loop's thread, and the
    swaps asked for at given frames are made here."""

    def __init__(self, h, sim, swaps, source, on_frame):
        self.host, self.rt, self.sim, self.swaps, self.src = h, h.rt, sim, swaps, source
        self.on_frame = on_frame

    def send(self, what: str, frame: np.ndarray, b: int):
        rt = self.rt
        if what == 'reference':
            self.before(b)
            rt.reference(b, frame, self.src)
            for bb, u in rt.step(0.0):
                self.sim.offer(bb, u, f'{self.src}/offline')
        elif what == 'error':
            rt.error(b, frame, self.src)
            rt.step(0.0)
            upd = rt.take_model_update()
            if upd is not None:
                self.host.on_model(upd)
            if self.on_frame is not None:
                self.on_frame(b, self.sim.nframes)
        else:
            rt.disturbance(b, frame, self.src)

    def before(self, b: int):
        """Swaps requested before frame b; a slow build that lands now."""
        if b in self.swaps:
            alg, c, warm, *handover = self.swaps[b]
            self.host.retarget(alg, c)
            self.rt.request_swap(self.host.make_from(alg, c), {'algorithm'}, warm,
                                 handover=bool(handover and handover[0]))
        self.host.poll()

    def clock(self, b: int):
        pass

    def spin(self, timeout_s: float):
        time.sleep(timeout_s)  # nothing can arrive: a drive comes back with its reference

    def peers_ready(self) -> bool:
        return True

    def controller_present(self) -> bool:
        return True

    def monitored(self) -> bool:
        return False

    def monitor(self, block: np.ndarray, b: int):
        pass

    def ended(self):
        pass


def run(paths: PathSet, algorithm: str, sig: Signals, cfg: ControllerConfig | None = None,
        frame_size: int = 1, fused: bool = True,
        controller: controllers.Controller | None = None,
        secondary_switch: tuple[np.ndarray, int] | None = None,
        loudspeaker=None, known_loudspeaker: bool = True) -> RunResult:
    """Run one closed-loop session over the open-loop signals ``sig``.

    ``loudspeaker``: the plant's loudspeaker curve (an ``anc_core.loudspeaker`` spec or
    ``Loudspeaker``; None = linear), its level resolved against the set's required drive at
    the reference's measured level unless it is absolute; the controller knows it where
    ``known_loudspeaker`` (the known-plant assumption), else it is told nothing of it.

    ``secondary_switch = (S2, n0)``: from sample n0 on the plant's secondary paths are S2
    (the same shape; the loudspeakers' past drives stay in the paths' history), while the
    controller keeps what it was built with: a head movement or a changed cabin."""
    cfg = cfg or ControllerConfig()
    if isinstance(frame_size, bool) or int(frame_size) != frame_size or frame_size < 1:
        raise ValueError(f'frame_size must be a positive integer, got {frame_size!r}')
    frame_size = int(frame_size)
    x = np.ascontiguousarray(sig.x, dtype=np.float64)
    d = np.ascontiguousarray(sig.d, dtype=np.float64)
    eta = np.ascontiguousarray(sig.eta, dtype=np.float64)
    if x.shape[0] != paths.R or d.shape != (paths.K, x.shape[1]) or eta.shape != d.shape:
        raise ValueError(f'signals do not fit the path set: x {x.shape}, d {d.shape}, '
                         f'eta {eta.shape} for K = {paths.K}, R = {paths.R}')
    ls = resolve_loudspeaker(loudspeaker, paths, x)
    ctrl = controller or make_controller(algorithm, paths, cfg, x,
                                         ls if known_loudspeaker and not ls.linear else None)
    n = x.shape[1]
    u = np.zeros((paths.K, n))
    e = np.zeros((paths.K, n))
    cuts = [0, n]
    if secondary_switch is not None:
        S2, n0 = np.ascontiguousarray(secondary_switch[0], dtype=np.float64), \
            int(secondary_switch[1])
        if S2.shape != paths.secondary.shape:
            raise ValueError(f'secondary switch: S2 has shape {S2.shape}, the set '
                             f'{paths.secondary.shape}')
        if not 0 < n0 < n or n0 % frame_size:
            raise ValueError(f'secondary switch at sample {n0}: must be inside the session '
                             f'(0..{n}) on a frame boundary (frame {frame_size})')
        cuts = [0, n0, n]
    t0 = time.perf_counter()
    if fused and hasattr(ctrl, 'closed_loop') and ctrl.can_fuse(frame_size):
        sec = SpeakerPaths(paths.secondary, ls)
        sec.reset(frame_size)
        for i, (a, b) in enumerate(zip(cuts[:-1], cuts[1:], strict=True)):
            if i:
                sec.h = S2
            sl = slice(a, b)
            uu, ee = np.zeros((paths.K, b - a)), np.zeros((paths.K, b - a))
            ctrl.closed_loop(sec, x[:, sl], d[:, sl], eta[:, sl], frame_size, uu, ee)
            u[:, sl], e[:, sl] = uu, ee
    else:
        plant = Plant(paths, loudspeaker=ls)
        for b0 in range(0, n, frame_size):
            if len(cuts) == 3 and b0 == cuts[1]:
                plant.secondary.h = S2
            sl = slice(b0, min(b0 + frame_size, n))
            u[:, sl] = ctrl.drive(x[:, sl])
            e[:, sl] = plant.error(u[:, sl], d[:, sl], eta[:, sl])
            ctrl.adapt(e[:, sl])
    wall = time.perf_counter() - t0
    return RunResult(x=x, d=d, e=e, u=u, eta=eta, fs=paths.fs, algorithm=algorithm,
                     loudspeaker=ls, mu=ctrl.mu, normalized=ctrl.normalized,
                     frame_size=frame_size, wall_s=wall,
                     macs_per_sample=ctrl.macs_per_sample(), leakage=ctrl.leakage)
