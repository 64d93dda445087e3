"""Controller contract, configuration and registry.

Contract (the ROS controller node calls exactly this):
  ``drive(x_frame) -> u_frame``  (R, N) -> (K, N), with the weights as they stand at the
                                 start of the frame;
  ``adapt(e_frame)``             (K, N): the per-sample updates of that frame, in order.
With N = 1 this is the per-sample algorithm of the paper.
"""

from __future__ import annotations

import dataclasses
import math
from typing import ClassVar

import numpy as np

from ..errors import ControllerError
from ..levels import reference_level, required_drive_rms  # noqa: F401  (re-exported)
from ..paths import PathSet
from ..plant import FrameError, check_frame

DECOUPLER_TARGETS = ('delay', 'crosstalk', 'allpass', 'equalize', 'auto')
DECOUPLED_UPDATES = ('delay', 'decoupled', 'diagonal')


@dataclasses.dataclass(frozen=True)
class ControllerConfig:
    """Tunables shared by every controller (the same fields feed ROS parameters and the CLI).

    ``mu``: step size. None (the default) = the algorithm's default *normalized* step:
    the update divides by the squared norm of the (filtered-)reference regressors, so the
    default works whatever the gains of the paths and the level of the reference. A given
    ``mu`` is an absolute step unless ``normalized`` is set, which makes it a normalized
    step in [0, 2). ``eps`` regularizes the normalization, relative to the regressors'
    average power. ``leakage``: w <- (1 - mu * leakage) w - ... per sample (with a
    normalized step, relative to the regressors' power, so the same at any level); 0 =
    none, None = the algorithm's default (with a normalized step; 0 with an absolute
    one). ``L``: control filter taps. ``adapt_band`` (decoupled controllers): '' = the
    algorithm's default, 'auto' = the band where the measured decoupled plant has a
    stability margin (see :mod:`anc_core.decoupling`), 'off', or 'LO-HI' in Hz.
    """

    L: int = 160
    mu: float | None = None
    normalized: bool = False
    leakage: float | None = None
    eps: float = 1e-3
    # dc_fxlms, c_fxlms: the order of the reference's whitening (learned from its first
    # second, see fxlms.LinearFx); None = the default (8), 0 = none
    whiten: int | None = None
    # Decoupled controllers (decnet_lms, inverse_fxlms):
    tau: int | None = None  # modelling delay; None = from the model / the path set
    model_dir: str | None = None  # DecNet checkpoint; None = cached default (trained once)
    allow_model_mismatch: bool = False  # accept a checkpoint of another path set
    inverse_length: int = 64  # taps of each inverse filter (inverse_fxlms)
    # regularization of the inversion, relative to mean |S|^2; None = the one of
    # inverse.BETAS that decouples the model best (inverse.auto_beta)
    inverse_beta: float | None = None
    adapt_band: str = ''  # '', 'auto', 'off' or 'LO-HI' Hz (decoupled controllers)
    # decnet_lms on a model it has no network for: its training starts from this
    # checkpoint (the network in use before the paths changed) where that helps
    warm_from: str | None = None
    # Nonlinear baselines (controllers.nonlinear): flann_fxlms's trigonometric expansion
    # order P and vfxlms's quadratic memory M; None = their defaults (2 and 10)
    flann_order: int | None = None
    volterra_memory: int | None = None
    # Decoupled controllers with a known nonlinear loudspeaker: the decoupler's output
    # passes the curve's exact inverse before it plays (the decoupler then inverts S and
    # the loudspeaker's range; DecNet trains through that range); False: the decoupler
    # alone, DecNet trained through the curve itself
    speaker_inverse: bool = True
    # Decoupled controllers: what S * decoupler is designed to equal ('' = the default,
    # 'delay' z^-tau I as the paper has it, 'crosstalk' z^-tau diag(s_kk), 'allpass'
    # z^-tau diag(a_kk) (a_kk the all-pass part of s_kk: fast convergence), 'equalize'
    # z^-tau diag(q_kk) (s_kk's magnitude flattened down to a floor: fast, near the bound;
    # decnet_lms's default), 'auto' the one whose structure bound is highest on the model,
    # see anc_core.structure), and the LMS
    # update ('' = the default: 'delay' for the delay target, else 'decoupled'; 'delay'
    # Eq. (18) on x(n - tau), 'decoupled' filtered through the measured decoupled plant G,
    # every G_mk, 'diagonal' through G_kk only)
    decnet_target: str = ''
    decnet_update: str = ''

    def __post_init__(self):
        if isinstance(self.L, bool) or not isinstance(self.L, (int, np.integer)) or self.L <= 0:
            raise ControllerError(f'L must be a positive integer, got {self.L!r}')
        if self.mu is not None:
            if not math.isfinite(self.mu) or self.mu < 0:
                raise ControllerError(f'mu must be a finite number >= 0, got {self.mu!r}')
            if self.normalized and self.mu >= 2:
                raise ControllerError(f'normalized mu must be in [0, 2), got {self.mu!r}')
        if self.leakage is not None and (not math.isfinite(self.leakage)
                                         or not 0 <= self.leakage < 1):
            raise ControllerError(f'leakage must be in [0, 1), got {self.leakage!r}')
        if not isinstance(self.adapt_band, str):
            raise ControllerError(f'adapt_band must be a string, got {self.adapt_band!r}')
        if not math.isfinite(self.eps) or self.eps <= 0:
            raise ControllerError(f'eps must be > 0, got {self.eps!r}')
        if self.tau is not None and (isinstance(self.tau, bool) or int(self.tau) != self.tau
                                     or self.tau < 0):
            raise ControllerError(f'tau must be an integer >= 0, got {self.tau!r}')
        if self.whiten is not None and (isinstance(self.whiten, bool) or int(self.whiten)
                                        != self.whiten or not 0 <= self.whiten <= 64):
            raise ControllerError(f'whiten must be an integer in 0 .. 64 (None = the '
                                  f'default), got {self.whiten!r}')
        if int(self.inverse_length) != self.inverse_length or self.inverse_length <= 0:
            raise ControllerError(f'inverse_length must be a positive integer, got '
                                  f'{self.inverse_length!r}')
        if self.inverse_beta is not None and (
                not math.isfinite(self.inverse_beta) or self.inverse_beta <= 0):
            raise ControllerError(f'inverse_beta must be > 0, got {self.inverse_beta!r}')
        for name, valid in (('decnet_target', DECOUPLER_TARGETS),
                            ('decnet_update', DECOUPLED_UPDATES)):
            if getattr(self, name) not in ('', *valid):
                raise ControllerError(f'{name} must be one of {", ".join(valid)} (or \'\' '
                                      f'for the default), got {getattr(self, name)!r}')
        if self.decnet_target in ('crosstalk', 'allpass', 'equalize') and \
                self.decnet_update == 'delay':
            raise ControllerError(f'decnet_update delay (Eq. (18)) needs S * decoupler = '
                                  f'z^-tau I: decnet_target {self.decnet_target} keeps each '
                                  f'direct path and needs decnet_update decoupled or '
                                  f'diagonal')
        if not isinstance(self.speaker_inverse, (bool, np.bool_)):
            raise ControllerError(f'speaker_inverse must be true or false, got '
                                  f'{self.speaker_inverse!r}')
        for name, top in (('flann_order', 8), ('volterra_memory', 64)):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, np.integer))
                                  or not 1 <= v <= top):
                raise ControllerError(f'{name} must be an integer in 1 .. {top} (None = the '
                                      f'default), got {v!r}')


@dataclasses.dataclass(frozen=True)
class ControllerContext:
    """What a controller may know of the plant: the secondary-path model and, for oracles,
    the true paths and the reference correlations ``rxx`` (R, R, lags >= 0).
    ``reference_rms`` is the level of each reference signal where the session knows it
    (the offline engine measures it; the graph takes it from its configuration): it sets
    the input level of a network decoupler and the default output limit."""

    paths: PathSet
    secondary_model: np.ndarray | None = None  # S_hat (K, K, Ls); None = the true S
    rxx: np.ndarray | None = None

    reference_rms: np.ndarray | None = None  # (R,) level of the reference; None = unknown
    # the loudspeakers' curve as the controller knows it (a resolved
    # anc_core.loudspeaker.Loudspeaker): the plant's own with the known-plant assumption
    # (secondary model 'paths'), None where it is not known (identify, a model file)
    loudspeaker: object = None

    @property
    def curve(self):
        """The known loudspeaker curve, or the linear one when none is known."""
        from ..loudspeaker import LINEAR

        return self.loudspeaker if self.loudspeaker is not None else LINEAR

    @property
    def S_hat(self) -> np.ndarray:
        return self.paths.secondary if self.secondary_model is None else self.secondary_model


REGISTRY: dict[str, type[Controller]] = {}

# The default steps hold on secondary paths that start within DELAY_REF samples (the
# built-in sets start within 2; with 4 more samples c_fxlms stays within 1.1 dB of the
# Wiener bound on room, white or car noise, at frames of 32). A gradient that comes D
# samples late bounds the step of delayed LMS by sin(pi / (2 (2 D + 1))) (Long, Ling and
# Proakis 1989): a model whose paths start later (a device's latency, a frame of the loop)
# gets its default step scaled by the same ratio.
DELAY_REF = 8


def delay_scale(S: np.ndarray) -> float:
    """The default step's factor for secondary paths S (K, K, Ls): 1 up to DELAY_REF
    samples of bulk delay (the latest onset of a path), less beyond."""
    from ..paths import onset

    D = int(np.max(onset(np.asarray(S)))) if np.size(S) else 0
    if D <= DELAY_REF:
        return 1.0
    return math.sin(math.pi / (2 * (2 * D + 1))) / math.sin(math.pi / (2 * (2 * DELAY_REF + 1)))


# The default steps were set at K = 2. With one coherent reference the K speakers' updates
# add up in the joint weight space: the normalized step of each speaker (normalized by its
# own regressors) then acts about K / 2 times as strongly on the whole loop. Measured on the
# car cabin, car noise, frame 32: at K = 4 the K = 2 default diverges and half of it
# converges; at K = 8 a third converges and a half diverges (c_fxlms), while the cabin's
# front two seats alone converge at the K = 2 default. The default step of an FxLMS
# controller is therefore scaled by CHANNELS_REF / K beyond K = CHANNELS_REF.
CHANNELS_REF = 2


def channel_scale(K: int) -> float:
    """The default step's factor for K loudspeakers: 1 up to CHANNELS_REF, then
    CHANNELS_REF / K."""
    return min(1.0, CHANNELS_REF / max(int(K), 1))


class Controller:
    """Base class: owns frame validation and the drive/adapt bookkeeping."""

    name: ClassVar[str] = ''
    order: ClassVar[float] = 5  # position in tables: off first, the oracle bound last
    needs_input_stats: ClassVar[bool] = False
    default_mu: ClassVar[float] = 0.0  # the default normalized step (0: not adaptive)
    # the default step shrinks with the secondary model's bulk delay (see delay_scale) and
    # with the number of channels (channel_scale); a decoupled controller's LMS sees a delay
    # tau bounded by the primary paths' and K independent channels instead
    delay_scaled: ClassVar[bool] = False
    # with delay_scaled, also the channel count's factor (not where the model is decoupled:
    # the speakers' updates then do not add up)
    channel_scaled: ClassVar[bool] = True
    default_leakage: ClassVar[float] = 0.0

    def __init_subclass__(cls, **kw):
        super().__init_subclass__(**kw)
        if cls.name:
            REGISTRY[cls.name] = cls

    @classmethod
    def needs_training(cls, cfg: ControllerConfig, ps: PathSet, loudspeaker=None,
                       reference_rms=None) -> bool:
        """Whether building this controller would first train a model (slow).
        ``loudspeaker`` and ``reference_rms``: what the context will hold
        (``ControllerContext.loudspeaker``, ``.reference_rms``): a network trains through
        the known curve at the session's level."""
        return False

    @classmethod
    def prepare(cls, cfg: ControllerConfig, ps: PathSet, loudspeaker=None,
                reference_rms=None) -> None:
        """Train and cache the model that building needs (slow; see ``needs_training``),
        so that building afterwards only loads it. Nothing to do by default."""

    def __init__(self, cfg: ControllerConfig, ctx: ControllerContext):
        self.cfg = cfg
        self.ctx = ctx
        self.K, self.R = ctx.paths.K, ctx.paths.R
        # The default step is normalized; a given mu is absolute unless cfg.normalized.
        self.normalized = bool(cfg.normalized or cfg.mu is None)
        self.mu = float(cfg.mu if cfg.mu is not None else self.default_mu * (
            delay_scale(ctx.S_hat) * (channel_scale(self.K) if self.channel_scaled else 1.0)
            if self.delay_scaled else 1.0))
        # The default leakage is relative to the regressors' power: it needs the normalized
        # step (an absolute step gets none unless one is given).
        self.leakage = float(cfg.leakage if cfg.leakage is not None else
                             self.default_leakage if self.normalized else 0.0)
        self._pending = None
        self.reset()

    # -- contract -------------------------------------------------------------------------
    def reset(self):
        """Back to the initial state (zero weights, empty histories)."""
        self._pending = None

    def drive(self, x: np.ndarray) -> np.ndarray:
        x = np.ascontiguousarray(check_frame(x, self.R, 'reference'))
        if self._pending is not None:
            raise ControllerError('drive() called twice without adapt() in between')
        u = self._drive(x)
        self._pending = x.shape[1]
        return u

    def adapt(self, e: np.ndarray):
        if self._pending is None:
            raise ControllerError('adapt() called without a preceding drive()')
        e = np.ascontiguousarray(check_frame(e, self.K, 'error', n=self._pending))
        self._pending = None
        self._adapt(e)

    def skip_adapt(self):
        """Close the frame of the last drive() without updating the weights (its error
        frame was lost); the histories stay consistent."""
        if self._pending is None:
            return
        n, self._pending = self._pending, None
        self._skip(n)

    def warm(self, N: int):
        """Load the process's compiled kernels for this controller (a drive, an update and
        a skipped update on frames of N samples of silence), then start over; a realtime
        node warms a controller it will swap in, so its first frame costs no compile."""
        x = np.zeros((self.R, N))
        self.drive(x)
        self.adapt(np.zeros((self.K, N)))
        self.drive(x)
        self.skip_adapt()
        self.reset()

    def state(self) -> dict[str, np.ndarray]:
        return {}

    def load_state(self, st: dict[str, np.ndarray]):
        pass

    def macs_per_sample(self) -> int:
        return 0

    # -- for subclasses -------------------------------------------------------------------
    def _drive(self, x: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def _adapt(self, e: np.ndarray):
        raise NotImplementedError

    def _skip(self, n: int):
        pass


# The default drive clip: this factor (34 dB) above the RMS drive that the set needs.
OUTPUT_HEADROOM = 50.0


def default_output_limit(ps: PathSet, reference_rms=None) -> float:
    """The default absolute clip of every drive sample: OUTPUT_HEADROOM x the RMS drive the
    set needs (10.0 on the built-in `room` with a unit-variance reference). It scales with
    the gains of the paths and the reference level."""
    return OUTPUT_HEADROOM * required_drive_rms(ps, reference_rms)


def available() -> list[str]:
    """Registered names, in table order (off, baselines, proposed, the wiener bound)."""
    return sorted(REGISTRY, key=lambda n: (REGISTRY[n].order, n))


def make(name: str, cfg: ControllerConfig | None = None,
         ctx: ControllerContext | PathSet | None = None) -> Controller:
    """Instantiate the registered controller ``name``."""
    if name not in REGISTRY:
        raise ControllerError(f'unknown algorithm {name!r}: valid ones are '
                              f'{", ".join(available())}')
    if ctx is None:
        raise ControllerError('a ControllerContext (or PathSet) is required')
    if isinstance(ctx, PathSet):
        ctx = ControllerContext(ctx)
    return REGISTRY[name](cfg or ControllerConfig(), ctx)


__all__ = ['Controller', 'ControllerConfig', 'ControllerContext', 'ControllerError',
           'FrameError', 'OUTPUT_HEADROOM', 'REGISTRY', 'available', 'default_output_limit',
           'make', 'reference_level', 'required_drive_rms']
