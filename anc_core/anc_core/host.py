"""What a controller process does around its :class:`~anc_core.runtime.ControllerRuntime`:
the parameters' meaning, the session's secondary-path model, and the building of
controllers (a swap asked for by a parameter, a model measured by the self-calibration).

The controller node is a ROS adapter over this class (declare, decode, publish); the
decisions are here, without ROS. A controller whose model is ready is built at once
(milliseconds); one that must train first is trained in a process of its own
(:func:`anc_core.procs.prepare_in_subprocess`) from a worker thread, while the current one
keeps driving, and is handed to the runtime when it is ready, at a frame boundary.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import enum
import gc
import math
import time
from collections.abc import Callable

from . import controllers, identify, loudspeaker, paths, pathsets, procs, runtime
from .argtypes import did_you_mean
from .cache import holds_model
from .controllers import ControllerConfig, ControllerContext, ControllerError
from .session import BuildFailed, SessionConfig, SessionError

SESSION = {'secondary_model', 'identify_seconds', 'aux_db'}  # fixed once a session runs
REBUILD = {'algorithm', 'mu', 'L', 'normalized', 'leakage', 'tau', 'model_dir',
           'reference_rms', 'adapt_band', 'whiten', 'decnet_target', 'decnet_update'}
WARM = {'mu', 'normalized', 'leakage'}  # changes that keep the weights


@dataclasses.dataclass(frozen=True)
class HostParams:
    """What a controller process is told (the controller node's and the audio node's
    parameters of the same names; -1 or '' for a default, see README/docs/graph.md). The
    nodes turn their parameter values into one of these; the host sees nothing else."""

    algorithm: str = 'c_fxlms'
    mu: float = -1.0
    L: int = 160
    normalized: bool = False
    leakage: float = -1.0
    adapt_band: str = ''
    tau: int = -1
    decnet_target: str = ''
    decnet_update: str = ''
    whiten: int = -1
    model_dir: str = ''
    output_limit: float = 0.0
    reference_rms: float = 0.0
    guard_db: float = 30.0
    enabled: bool = True
    fade_frames: int = 8
    secondary_model: str = ''
    identify_seconds: float = 10.0
    aux_db: float = -20.0

    @classmethod
    def of(cls, values) -> HostParams:
        """From a HostParams or a mapping of its field names (others are refused)."""
        if isinstance(values, cls):
            return values
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise ControllerError(f'not a controller parameter: {", ".join(unknown)}'
                                  f'{did_you_mean(unknown[0], names)}')
        return cls(**dict(values))

    def replaced(self, values: dict) -> HostParams:
        return dataclasses.replace(self, **values)

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


def graph_algorithms() -> list[str]:
    """The algorithms a controller process runs: the registry without the offline oracles
    (``wiener`` needs the whole reference in advance)."""
    return [n for n in controllers.available()
            if not controllers.REGISTRY[n].needs_input_stats]


def check_algorithm(name: str):
    """ControllerError unless a controller process can run ``name``; the message lists
    exactly those it can."""
    valid = graph_algorithms()
    if name in valid:
        return
    if name in controllers.REGISTRY:
        raise ControllerError(f'{name} is an offline oracle (it needs the whole reference): '
                              f'use it with anc run; the graph runs {", ".join(valid)}')
    raise ControllerError(f'unknown algorithm {name!r}{did_you_mean(name, valid)}: valid '
                          f'ones are {", ".join(valid)}')


def controller_config(p: HostParams) -> ControllerConfig:
    """The parameters (-1 or '' for a default) -> ControllerConfig (ControllerError)."""
    p = HostParams.of(p)
    return ControllerConfig(L=int(p.L), mu=None if p.mu < 0 else float(p.mu),
                            normalized=bool(p.normalized),
                            leakage=None if p.leakage < 0 else float(p.leakage),
                            tau=None if p.tau < 0 else int(p.tau),
                            whiten=None if p.whiten < 0 else int(p.whiten),
                            model_dir=p.model_dir or None, adapt_band=p.adapt_band,
                            decnet_target=p.decnet_target, decnet_update=p.decnet_update)


def identify_config(p: HostParams, taps: int = 0) -> identify.IdentifyConfig:
    """Parameter values -> IdentifyConfig (raises ControllerError); ``taps``: the length of
    the identified secondary paths (0 = the default, 32 ms)."""
    try:
        return identify.IdentifyConfig(seconds=float(p.identify_seconds),
                                       aux_db=float(p.aux_db), taps=int(taps))
    except identify.IdentifyError as exc:
        raise ControllerError(str(exc)) from None


def load_secondary_model(sm: str) -> paths.PathSet | None:
    """'', paths, identify (None), or a readable path-set file or built-in name: that model
    (ControllerError otherwise)."""
    if sm in ('', 'paths', 'identify'):
        return None
    try:
        return pathsets.resolve(sm)
    except paths.PathSetError as exc:
        raise ControllerError(f"secondary_model must be '', paths, identify or a path-set "
                              f".npz: {exc}") from None


def check_model_dir(d: str):
    """A given model_dir must hold a checkpoint (checked before any session)."""
    if d and not any(holds_model(d, n) for n in ('decnet', 'deep_manc')):
        raise ControllerError(f'model_dir {d!r}: no DecNet or Deep MANC checkpoint there '
                              f'(decnet.safetensors + decnet.json, or deep_manc.*); prepare '
                              f'one with `anc train decnet --paths SET --out {d}`')


def validate(p: HostParams, oracles: bool = False):
    """Every parameter's meaning beyond its type and range (ControllerError);
    ``oracles``: the offline engine's host also runs the oracles (it has the whole
    reference)."""
    if not (oracles and p.algorithm in controllers.REGISTRY):
        check_algorithm(p.algorithm)
    controller_config(p)
    check_model_dir(p.model_dir)
    identify_config(p)
    load_secondary_model(p.secondary_model)


class _Log:
    info = warn = error = staticmethod(lambda text: None)


class ModelMode(enum.StrEnum):
    """Where the session's secondary-path model comes from."""

    NONE = ''  # no session yet
    PATHS = 'paths'  # the announced set (the paper's known-S assumption)
    FILE = 'file'  # a model file or a named set, used as it is
    IDENTIFY = 'identify'  # measured by the controller (anc_core.identify)


class Phase(enum.StrEnum):
    """What the host is doing (``ControllerHost.state`` adds the detail)."""

    WAITING = 'waiting for /anc/config'
    IDENTIFYING = 'identifying the secondary paths'
    PREPARING = 'preparing'
    RUNNING = 'running'
    FAILED = 'failed'


@dataclasses.dataclass
class Build:
    """A controller being built: its future, its algorithm, what changed, whether it takes
    the running weights (``warm``), a label, the measured model it is built on (None: the
    session's), whether it resumes the weights its kind had (``resume``) and the first
    drive it may take over at (``due``; None: as soon as it is done)."""

    future: concurrent.futures.Future
    algorithm: str
    changed: set
    warm: bool
    what: str
    model: paths.PathSet | None = None
    resume: bool = False
    due: int | None = None


@dataclasses.dataclass(frozen=True)
class HostSetup:
    """What the offline engine's host is given beyond the parameters (a controller
    process leaves every field at its default).

    ``config``: the controller's configuration (default: the parameters'); ``context(
    algorithm, config, ps, curve)`` -> ControllerContext (default: the session's reference level
    and the known curve); ``model``: a secondary-path model given as a PathSet;
    ``identify``: the self-calibration's settings and ``truth(frame) -> S`` its metrics'
    reference; ``guard``: the runtime's guard settings; ``inline``: a controller that
    must train is trained in the caller's thread and lands at the frame its measured
    training time ends in (a session offline takes the graph's decisions, in simulated
    time)."""

    config: ControllerConfig | None = None
    context: Callable | None = None
    model: paths.PathSet | None = None
    identify: identify.IdentifyConfig | None = None
    truth: Callable | None = None
    guard: runtime.GuardConfig | None = None
    inline: bool = False


FALLBACK = 'c_fxlms'  # drives on a new model while the requested controller trains


def rebuild_plan(algorithm: str, cfg, update,
                 warm_from: str | None = None) -> list[tuple]:
    """What to build on a new model (an :class:`anc_core.identify.ModelUpdate`), in
    order: [(algorithm, config, warm, slow, resume)].

    A controller that must train first (DecNet on a model it has not seen) comes second,
    marked slow; ``FALLBACK`` (c_fxlms, on the same model: milliseconds to build) drives
    until it lands, so the cabin is controlled, on the measured model, meanwhile. The
    weights carry over (warm) only across a drift, never across a change (FxLMS weights
    adapted to the old paths can be louder than no control on the new ones); a decoupled
    controller (decnet_lms, inverse_fxlms) resumes the LMS weights it had (``resume``):
    they filter the reference into the decoupled output, whatever S is. After a change
    the training waits for the refined model (``update.refined``): the re-identification
    is short, and a DecNet trained on it decouples worse (on seat 12, 17.7 dB from a 5-s
    model against 19.4 dB from a 10-s one); the fallback drives until then.
    ``warm_from``: the checkpoint of the network in use before (a DecNet's training
    starts from it where that helps). A driver whose target fails to build keeps (or
    builds) ``FALLBACK``: see :func:`fallback_for`."""
    from .controllers.decoupled import DecoupledLMS

    cls = controllers.REGISTRY[algorithm]
    decoupled = issubclass(cls, DecoupledLMS)
    warm = update.reason in ('drift', 'refine')
    resume = decoupled and update.reason != 'start-up'
    if warm_from is not None and cfg.model_dir is None:
        cfg = dataclasses.replace(cfg, warm_from=str(warm_from))
    try:
        slow = cls.needs_training(cfg, update.paths)
    except ValueError:
        slow = False
    if not slow:
        return [(algorithm, cfg, warm, False, resume)]
    fallback = (FALLBACK, fallback_for(cfg), warm, False, False)
    if update.refined:  # the training waits for the refined model; the fallback drives
        return [fallback]
    return [fallback, (algorithm, cfg, False, True, resume)]


def fallback_for(cfg):
    """The configuration of ``FALLBACK`` beside a controller configured by ``cfg``."""
    return ControllerConfig(L=cfg.L)


def resolve_model(spec, cfg: SessionConfig, announced: paths.PathSet | None = None,
                  log=None) -> tuple[ModelMode, paths.PathSet | None]:
    """The session's secondary-path model, the one place it is settled (the controller
    node, the audio node and the offline engine): ``spec`` '' or 'paths' = the announced
    set (``announced``, or ``cfg.paths`` opened here and checked against its SHA-256),
    delayed by the session's ``io_latency``; 'identify' = measured (never opened); a
    PathSet, a built-in name or a .npz = that model, used as it is (a calibration, or a
    stale one). '' falls back to identify, with a warning, when the announced set is not
    usable here."""
    log = log or _Log()
    if isinstance(spec, str) and spec == 'identify':
        return ModelMode.IDENTIFY, None
    if spec is not None and not (isinstance(spec, str) and spec in ('', 'paths')):
        try:
            m = spec if isinstance(spec, paths.PathSet) else pathsets.resolve(spec)
        except paths.PathSetError as exc:
            raise ControllerError(f'secondary model {spec!r}: {exc}') from None
        if (m.K, m.R, m.fs) != (cfg.K, cfg.R, cfg.fs):
            raise ControllerError(f'secondary model {m.name!r}: K {m.K}, R {m.R}, fs {m.fs} '
                                  f'do not fit the session (K {cfg.K}, R {cfg.R}, fs '
                                  f'{cfg.fs})')
        return ModelMode.FILE, m
    ps = announced
    if ps is None:
        try:
            ps = pathsets.resolve(cfg.paths, fs=cfg.fs)
            if ps.digest() != cfg.paths_sha256:
                raise SessionError(f'path set {cfg.paths!r} here differs from the '
                                   f'simulator\'s (sha256 {cfg.paths_sha256[:12]})')
            if (ps.K, ps.R) != (cfg.K, cfg.R):
                raise SessionError('K/R of /anc/config do not match the path set')
        except (ValueError, OSError) as exc:
            if spec == 'paths':
                raise
            log.warn(f'the announced path set is not usable here ({exc}): the '
                     f'controller identifies its secondary paths')
            return ModelMode.IDENTIFY, None
    # the loop's own latency (a realtime graph's frame) is part of the path it controls
    return ModelMode.PATHS, ps.delayed(cfg.io_latency)


class ControllerHost:
    """The parameters ``p`` (validated), and once :meth:`start` has a session: its model
    (``mode``: paths, file or identify), the runtime ``rt`` and the builds in flight.
    ``log``: an object with ``info``, ``warn`` and ``error`` (the node's logger)."""

    def __init__(self, p: HostParams | dict, log=None, hand_over: Callable | None = None,
                 setup: HostSetup | None = None):
        p = HostParams.of(p)
        self.setup = setup or HostSetup()
        validate(p, oracles=self.setup.context is not None)  # a bad start-up value stops it
        self.p = p
        self.log = log or _Log()
        self.model_file = self.setup.model or load_secondary_model(p.secondary_model)
        self.worker = concurrent.futures.ThreadPoolExecutor(1, 'anc-build')
        self.building: Build | None = None
        self.mode = ModelMode.NONE  # once the session is known
        self.curve = None  # the loudspeakers' curve the controllers know (known_curve)
        self.nets: dict[str, str] = {}  # algorithm -> the checkpoint it last ran
        self.session: SessionConfig | None = None
        self.ps: paths.PathSet | None = None
        self.rt: runtime.ControllerRuntime | None = None
        self.fatal = ''
        self.fatal_error: Exception | None = None  # the build's own error, for a caller
        self.phase, self.detail = Phase.WAITING, ''
        self.on_event: Callable = lambda ev: None  # events the host itself raises
        self._hand_over = hand_over or (lambda *a: self.rt.request_swap(*a))
        # the identified paths' length (0: 32 ms); an audio loop makes room for its latency
        self.identify_taps = 0
        # a managed node's gate (anc_core.lifecycle): drives play only while active (and
        # enabled); inactive, the runtime answers every frame with silence, weights held
        self.active = True

    @property
    def state(self) -> str:
        """What it is doing, in words (diagnostics)."""
        return self.detail or self.phase.value

    def refuse(self, reason: str):
        """A session announcement it cannot run: it waits for another one."""
        self.phase, self.detail = Phase.WAITING, reason

    def schedule_hand_over(self, hand_over: Callable):
        """Where a built controller goes: ``hand_over(ctrl, changed, warm, model,
        resume)``; by default the runtime's next drive (the audio loop queues it for its
        next cycle)."""
        self._hand_over = hand_over

    # -- parameters -------------------------------------------------------------------------
    def check(self, new: HostParams | dict):
        """Refuse (ControllerError) a set of values that cannot run, or that changes what
        is fixed for the session."""
        new = HostParams.of(new)
        for name in SESSION:
            if self.session is not None and getattr(new, name) != getattr(self.p, name):
                raise ControllerError(f'{name} is fixed for the session that runs; restart '
                                      f'the controller to change it')
        validate(new)

    def apply(self, values: dict):
        """Accepted values: the runtime's limits now; a swap (or a rebuild) when they
        change the controller."""
        names = {f.name for f in dataclasses.fields(HostParams)}
        values = {n: v for n, v in values.items() if n in names}
        changed = set(values)
        self.p = self.p.replaced(values)
        if 'secondary_model' in changed:
            self.model_file = load_secondary_model(self.p.secondary_model)
        if self.rt is None:
            return
        self.rt.output_limit = self.output_limit()
        self.rt.guard = runtime.GuardConfig(guard_db=self.p.guard_db)
        if 'enabled' in changed or 'fade_frames' in changed:
            self.rt.set_enabled(self.p.enabled and self.active, self.p.fade_frames)
        if changed & REBUILD:
            self.build(changed & REBUILD, warm=changed & REBUILD <= WARM)

    def set_active(self, on: bool, fade: bool = True):
        """The lifecycle gate: active (drives fade in, if ``enabled``) or not (they fade to
        zero over ``fade_frames``, or at once without ``fade``; the controller holds)."""
        self.active = bool(on)
        if self.rt is not None:  # (before the first drive nothing plays yet: no fade)
            self.rt.silent = not self.active  # inactive: the aux noise stops with the fade
            fade = fade and self.rt.next_drive > 0
            self.rt.set_enabled(self.p.enabled and self.active,
                                self.p.fade_frames if fade else 0)

    def reference_rms(self) -> float:
        if self.p.reference_rms > 0:
            return float(self.p.reference_rms)
        return controllers.reference_level(self.session.reference_rms or None)

    def output_limit(self) -> float:
        if self.p.output_limit > 0:
            return float(self.p.output_limit)
        if self.ps is None:  # identify, before the first model: the aux noise alone plays
            return identify.PROVISIONAL_LIMIT
        return controllers.default_output_limit(self.ps, self.reference_rms())

    # -- the session ------------------------------------------------------------------------
    def start(self, cfg: SessionConfig, announced: paths.PathSet | None = None) -> bool:
        """The session announced on /anc/config: resolve its model, make the runtime and
        build the controller. False for a repeated announcement (a different one is
        logged: the process must restart); ValueError for one that cannot run here.
        ``announced``: the session's path set where the caller has it (the offline engine:
        the plant's own), else opened by name."""
        if self.session is not None:
            if cfg != self.session:
                self.log.error('a new /anc/config: restart the controller node')
            return False
        spec = self.model_file if self.model_file is not None else self.p.secondary_model
        mode, ps = resolve_model(spec, cfg, announced=announced, log=self.log)
        self.session, self.ps, self.mode = cfg, ps, mode
        self.curve = self.known_curve(cfg, mode, announced)
        selfcal = None
        if mode == 'identify':
            if not self.identify_taps and cfg.io_latency:  # room for the loop's latency
                self.identify_taps = cfg.io_latency + identify.IdentifyConfig().secondary_taps(
                    cfg.fs)
            selfcal = identify.SelfCal(
                self.setup.identify or identify_config(self.p, self.identify_taps), cfg.fs,
                cfg.K, cfg.R, cfg.N, truth=self.setup.truth)
            self.warm_up(cfg)
        guard = self.setup.guard or runtime.GuardConfig(guard_db=self.p.guard_db)
        self.rt = runtime.ControllerRuntime(cfg, None, self.output_limit(), guard,
                                            build=self.make_from, selfcal=selfcal)
        if not (self.p.enabled and self.active):
            self.rt.set_enabled(False, 0)
        self.rt.silent = not self.active
        self.build({'algorithm'}, warm=False)
        if mode == 'identify':
            self.phase = Phase.IDENTIFYING
        self.log.info(f'session {cfg.paths_name}: K {cfg.K}, N {cfg.N}, {cfg.mode}; '
                      f'secondary-path model: {mode}' + (f' ({ps.name})' if mode == 'file'
                                                         else '')
                      + f'; {self.p.algorithm}')
        return True

    @staticmethod
    def known_curve(cfg: SessionConfig, mode: str, announced: paths.PathSet | None = None):
        """The loudspeakers' curve the controllers know: the session's own (at the u_ref it
        states) with the known-plant model ('paths'); None otherwise (a measured or stale
        model knows nothing of it) or where it is linear."""
        if mode != 'paths' or loudspeaker.parse(cfg.loudspeaker).linear:
            return None
        return loudspeaker.for_session(cfg, announced or pathsets.resolve(cfg.paths,
                                                                          fs=cfg.fs))

    def warm_up(self, cfg: SessionConfig):
        """identify: the first model arrives mid-session. Load now, before any frame, what
        building on it will need (the fallback's and a fast controller's compiled kernels,
        the estimator's BLAS): measured, the first hand-over otherwise cost a burst of 20
        realtime deadline misses."""
        identify.warm_up(identify_config(self.p, self.identify_taps), cfg.fs, cfg.K, cfg.R,
                         cfg.N)
        dummy = identify.placeholder_model(cfg.fs, cfg.K, cfg.R)
        for alg in sorted({FALLBACK, self.p.algorithm}):
            try:
                c = self.target_config()
                if not controllers.REGISTRY[alg].needs_training(c, dummy):
                    self.make_from(alg, c, dummy)
            except (ControllerError, ValueError):
                pass  # it cannot be built on pure delays: its own build reports

    def pump(self, now: float, send: Callable):
        """Between frames: collect a finished build, ``send(frame, drive)`` the runtime's
        due drives, then rebuild on a model the runtime measured."""
        if self.rt is None:
            return
        self.poll()
        if not self.active and self.rt.next_drive == 0 and self.session.mode == 'lockstep':
            return  # lockstep starts with an active controller: the first drive waits (in
            # realtime an inactive one answers with silence and the clock runs)
        for b, u in self.rt.step(now):
            send(b, u)
        upd = self.rt.take_model_update()
        if upd is not None:
            self.on_model(upd)

    def close(self) -> int:
        """Builds still queued never start; a model in training: its process ends. Returns
        how many training processes were stopped."""
        self.worker.shutdown(wait=False, cancel_futures=True)
        return procs.stop_training()

    # -- building controllers ---------------------------------------------------------------
    def target_config(self) -> ControllerConfig:
        """The configuration the requested controller is built with."""
        return self.setup.config or controller_config(self.p)

    def retarget(self, algorithm: str, cfg: ControllerConfig):
        """The offline engine's swap at a given frame: what is built from now on (its
        rebuilds on a measured model included)."""
        self.p = self.p.replaced({'algorithm': algorithm})
        self.setup = dataclasses.replace(self.setup, config=cfg)

    def make_from(self, algorithm: str, cfg: ControllerConfig,
                  ps: paths.PathSet | None = None) -> controllers.Controller:
        """``algorithm`` on the secondary-path model ``ps`` (default: the current one)."""
        ps = ps or self.ps
        if ps is None:
            raise ControllerError('no secondary-path model yet (identifying)')
        curve = self.curve if self.mode == 'paths' else None
        ctx = self.setup.context(algorithm, cfg, ps, curve) if self.setup.context else \
            ControllerContext(ps, reference_rms=self.reference_rms(), loudspeaker=curve)
        ctrl = controllers.make(algorithm, cfg, ctx)
        ctrl.warm(self.session.N)  # its compiled kernels now, not in a frame of the session
        return ctrl

    def train_and_make(self, algorithm: str, cfg: ControllerConfig,
                       ps: paths.PathSet) -> controllers.Controller:
        """The worker's job: train the model in a process of its own (torch and the
        training loop never share this interpreter with the frames), then load it."""
        procs.prepare_in_subprocess(algorithm, cfg, ps, *self.training_context(ps))
        return self.make_from(algorithm, cfg, ps)

    def training_context(self, ps: paths.PathSet | None = None) -> tuple:
        """(loudspeaker, reference_rms) as ``make_from`` puts them in the controller's
        context: what a network trains through."""
        return (self.curve if self.mode == 'paths' else None), self.reference_rms()

    def build(self, changed: set, warm: bool):
        if self.ps is None:  # identifying: the controller is built on the model it finds
            return
        self.build_one(self.p.algorithm, self.target_config(), changed, warm)

    def build_one(self, algorithm: str, cfg: ControllerConfig, changed: set, warm: bool,
                  model: paths.PathSet | None = None, resume: bool = False):
        ps = model or self.ps
        what = f'{algorithm} ({", ".join(sorted(changed))})'
        fut = concurrent.futures.Future()
        try:
            slow = controllers.REGISTRY[algorithm].needs_training(cfg, ps,
                                                                  *self.training_context(ps))
        except (ControllerError, ValueError):
            slow = False
        due = None
        if slow and not self.setup.inline:
            fut = self.worker.submit(self.train_and_make, algorithm, cfg, ps)
            self.phase = Phase.PREPARING
            self.detail = f'preparing {what} (training its model on first use)'
        else:
            tb = time.perf_counter()
            try:
                fut.set_result(self.make_from(algorithm, cfg, ps))
            except (ControllerError, ValueError, OSError) as exc:
                fut.set_exception(exc)
            if slow and self.rt.next_drive > 0:  # inline: it lands when its training ends
                due = self.rt.next_drive + math.ceil((time.perf_counter() - tb)
                                                     / self.session.period_s)
        self.building = Build(fut, algorithm, changed, warm, what, model, resume, due)
        if not slow or not self.setup.inline or due is None:
            self.collect()

    def on_model(self, upd):
        """The self-calibration measured a model: rebuild on it (a fallback on the same
        model drives while a controller that must train is trained)."""
        if self.building is not None and self.building.model is not None and \
                not self.building.future.done():
            # a model is training for a model this one replaces: drop it (queued: never
            # starts; in training: its process is ended)
            if not self.building.future.cancel():
                procs.stop_training()
        self.ps = upd.paths
        self.rt.output_limit = self.output_limit()
        alg = self.p.algorithm
        plan = rebuild_plan(alg, self.target_config(), upd, self.nets.get(alg))
        for a, c, warm, _slow, resume in plan:
            self.build_one(a, c, {'secondary_model'}, warm, upd.paths, resume)
        self.log.info(f'secondary-path model ({upd.reason}) in use: '
                      + ' then '.join(a for a, *_ in plan))

    def poll(self):
        """Between frames (or on a builder thread): hand over a finished build."""
        if self.building is not None:
            self.collect()

    def collect(self):
        bld = self.building
        if not bld.future.done() or (bld.due is not None and self.rt.next_drive < bld.due):
            return
        fut, changed, warm, what, model = bld.future, bld.changed, bld.warm, bld.what, \
            bld.model
        self.building = None
        if model is not None and model is not self.ps:
            return  # built for a model that a newer one replaced
        try:
            ctrl = fut.result()
        except Exception as exc:  # noqa: BLE001  (a failed build or training: the node goes on)
            msg = f'cannot build {what}: {exc}'
            self.log.error(msg)
            if model is not None:  # a measured model that does not admit it: the fallback
                self.on_event(BuildFailed(self.rt.next_drive, bld.algorithm, str(exc),
                                          FALLBACK))
                if self.rt.ctrl is None or self.rt.ctrl.name != FALLBACK:
                    self.build_one(FALLBACK, fallback_for(self.target_config()),
                                   changed, False, model)
                return
            if self.rt.ctrl is None:  # nothing to fall back on: stop, do not run 'off'
                self.fatal, self.fatal_error = msg, exc
            self.phase, self.detail = Phase.FAILED, msg
            return
        gc.freeze()  # what building allocated (a model) leaves the collector's work
        self._hand_over(ctrl, changed, warm, model, bld.resume)
        if getattr(ctrl, 'model_dir', None):
            self.nets[ctrl.name] = ctrl.model_dir
        self.phase, self.detail = Phase.RUNNING, ''

    # -- reporting --------------------------------------------------------------------------
    def summary(self) -> dict:
        rt, c = self.rt, self.rt.ctrl if self.rt else None
        return {'algorithm': c.name if c else self.p.algorithm,
                'mu': c.mu if c else None,
                'normalized': bool(c.normalized) if c else None,
                'output_limit': rt.output_limit if rt else None,
                'reference_rms': self.reference_rms() if self.session else None,
                'held': rt.held if rt else False,
                'next_frame': rt.next_drive if rt else 0,
                'secondary_model': str(self.mode),
                'model': f'{self.ps.name} {self.ps.digest()[:12]}' if self.ps else '',
                'peak_rss_mb': peak_rss_mb(),
                **(rt.stats if rt else {})}


def peak_rss_mb() -> float | None:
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
