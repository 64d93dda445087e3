"""Decoupled controllers: per-channel LMS on the delayed reference, then a decoupler G.

    y_wk(n) = w_k^T x_L(n)                      (12)
    u(n)    = G[Y_w(n)]                         (13)  G = DecNet or linear inverse filters
    w_k(n+1) = w_k(n) - mu e_k(n) x_L(n - tau)  (18)  no prefiltering

``decnet_lms`` uses the trained DecNet (S * DecNet ~ z^-tau I); ``inverse_fxlms`` uses
crosstalk-cancelling FIR inverse filters H ~ z^-Delta S^-1 designed offline by
regularized frequency-domain inversion [21]. The LMS part runs the shared compiled
kernels (the update is the decentralized one with a pure delay as "filtered reference").

Adaptation band (``adapt_band``; decnet_lms: 'auto' by default): the reference x passes a
fixed band-pass F before the LMS, the band where the measured decoupled plant
e^{j w tau} (S * G)(w) has a stability margin (:mod:`anc_core.decoupling`). Then y_w, the
drive and the regressor x(n - tau) of Eq. (18) are all band-limited alike: outside the band,
where the decoupling does not hold, the LMS neither adapts nor drives.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .. import decoupling, kernels
from ..decoupling import BandFilter
from ..plant import StreamingFIR
from .base import ControllerError, reference_level
from .fxlms import LinearFx

NO_INVERSE = (0, np.ones(4))  # kernels.speaker_inverse_frame's kind 0: no inverse
# the paper's decoupled structure: S * H = z^-tau I and Eq. (18) (Figs. 5-6 keep it)
PAPER_FORM = {'decnet_target': 'delay', 'decnet_update': 'delay'}


def played_curve(cfg, loudspeaker):
    """What the decoupler's output meets before S where the loudspeakers' curve is known:
    with ``speaker_inverse`` (the default) the curve's exact inverse then the curve, the
    loudspeaker's range (``Loudspeaker.range_clip``: the identity up to its largest
    output); without it the curve itself; None where it is linear or unknown."""
    if loudspeaker is None or loudspeaker.linear:
        return None
    return loudspeaker.range_clip() if cfg.speaker_inverse else loudspeaker


def _delay_matrix(K: int, tau: int) -> np.ndarray:
    S = np.zeros((K, K, tau + 1))
    S[np.arange(K), np.arange(K), tau] = 1.0
    return S


class FIRDecoupler:
    """Linear decoupler: u_l = sum_j h_lj * y_wj (streaming)."""

    def __init__(self, h: np.ndarray, tau: int):
        self.h = h
        self.tau = tau
        self.fir = StreamingFIR(h)

    def reset(self):
        self.fir.reset()

    def __call__(self, y_w):
        return self.fir(y_w)

    def macs_per_sample(self) -> int:
        return int(np.prod(self.h.shape))

    def closed_loop(self, lms_args, plant_s, x, d, eta, frame, u, e, inverse=NO_INVERSE):
        self.fir._capacity(frame)
        kernels.fir_decoupled_closed_loop(*lms_args, self.fir.hr, self.fir.buf,
                                          self.fir.pos, plant_s.hr, plant_s.buf, plant_s.pos,
                                          *plant_s.speaker, *inverse, x, d, eta, frame, u, e)

    def state(self):
        return {'decoupler_history': self.fir.state()['history']}

    def load_state(self, st):
        self.fir.load_state({'history': st['decoupler_history']})


class DecoupledLMS(LinearFx):
    decentralized = True
    default_band = 'off'

    def __init__(self, cfg, ctx):
        # A known nonlinear loudspeaker (and speaker_inverse): the decoupler's output passes
        # the curve's exact inverse before it plays, so the plant the decoupler inverts is
        # S and the loudspeaker's range (see played_curve)
        curve = ctx.loudspeaker if cfg.speaker_inverse else None
        self.out_inverse = (curve.kernel_args() if curve is not None and not curve.linear
                            else NO_INVERSE)
        self.target, target_tau = self.resolve_target(cfg, ctx.paths)
        self.decoupler = self._make_decoupler(cfg, ctx, self.target, target_tau)
        self.tau = int(self.decoupler.tau)
        self.target = getattr(self.decoupler, 'target', self.target)
        self.update = cfg.decnet_update or ('delay' if self.target == 'delay' else 'decoupled')
        if self.update == 'delay' and self.target != 'delay':
            raise ControllerError(f'{self.name}: decnet_update delay (Eq. (18)) needs a '
                                  f'decoupler to a delay; this one removes the crosstalk '
                                  f'only (target {self.target}): use decoupled or diagonal')
        dl = ctx.paths.direct_delays()
        pd = int(dl['primary'].min())
        if self.tau >= pd:
            raise ControllerError(f'tau ({self.tau}) must be less than the primary '
                                  f'direct-path delay ({pd} samples) of {ctx.paths.name!r}')
        sd = int(np.max(np.diagonal(dl['secondary'])))
        # to a delay, the inverse needs the direct path to start before tau: at tau = the
        # onset (a frame of latency on `room`) the decoupler leaves the paper's update no
        # stable fixed point (structure.delay_update_fixed_point) and it diverged
        if self.target == 'delay' and sd >= self.tau:
            raise ControllerError(
                f'{self.name} cannot decouple {ctx.paths.name!r} causally: its secondary '
                f'paths s_kk take up to {sd} samples, not less than tau ({self.tau}), which '
                f'the primary delay ({pd} samples) bounds; a controller that learns the '
                f'delay (c_fxlms, dc_fxlms, decnet_lms at its default) still can')
        if self.update == 'delay':
            # The LMS sees the decoupled plant as a pure delay of tau: its "filtered
            # reference" is x(n - tau), so the compiled decentralized update is exactly
            # Eq. (18).
            model = _delay_matrix(ctx.paths.K, self.tau)
        else:
            # Through the measured decoupled plant G = S * H (H the decoupler's linear
            # response): FxLMS on G, every G_mk ('decoupled', as c_fxlms on S) or G_kk only
            # ('diagonal'); the default step and leakage of the FxLMS pair, no band limit
            from .. import structure
            from .fxlms import CFxLMS, DCFxLMS
            self.G = self._stored_g(ctx.paths)
            if self.G is None:
                self.G = structure.decoupled_fir(
                    ctx.paths.secondary, structure.decoupler_fir(self.decoupler, ctx.paths.K))
            model = self.G
            self.decentralized = self.update == 'diagonal'
            base = DCFxLMS if self.decentralized else CFxLMS
            self.default_mu, self.delay_scaled = base.default_mu * self.g_step, True
            self.channel_scaled = False  # G is (nearly) diagonal: the channels do not add up
            self.default_leakage, self.default_band = 0.0, 'off'
            self.whitens = True  # as the FxLMS pair: the reference's whitening (car noise)
        self.band_filter = BandFilter(self._band(cfg, ctx), ctx.paths.fs, ctx.paths.R)
        super().__init__(cfg, dataclasses.replace(ctx, secondary_model=model))

    def _stored_g(self, ps) -> np.ndarray | None:
        """G as the decoupler's checkpoint stored it for this very set (measured at its
        training), else None."""
        meta = getattr(self.decoupler, 'meta', None) or {}
        G = meta.get('decoupled_fir')
        if G is None or meta.get('paths_sha256') != ps.digest():
            return None
        G = np.asarray(G, dtype=np.float64)
        return G if G.ndim == 3 and G.shape[:2] == (ps.K, ps.K) and np.all(np.isfinite(G)) \
            else None

    @classmethod
    def resolve_target(cls, cfg, ps) -> tuple[str, int | None]:
        """The decoupler's target and its delay (None: the decoupler's own default) on the
        model ``ps``: ``decnet_target``, 'auto' the one of highest structure bound
        (:func:`anc_core.structure.choose_target`; with a given tau, that tau)."""
        target = cfg.decnet_target or cls.default_target
        if target == 'auto':
            from .. import structure
            c = structure.choose_target(ps, cfg.L, delay_tau=cfg.tau)
            return c['target'], (c['tau'] if cfg.tau is None else int(cfg.tau))
        if target in ('crosstalk', 'allpass', 'equalize') and cfg.tau is None:  # its bound's
            from .. import structure
            return target, structure.target_tau(ps, target, cfg.L)['tau']
        return target, None if cfg.tau is None else int(cfg.tau)

    default_target = 'delay'
    g_step = 1.0  # the G forms' default step over the FxLMS pair's (see __init__)

    def _make_decoupler(self, cfg, ctx, target, tau):
        raise NotImplementedError

    def _band(self, cfg, ctx) -> tuple[float, float]:
        ps = ctx.paths
        try:
            mode = decoupling.parse_band(cfg.adapt_band, ps.fs)
        except ValueError as exc:
            raise ControllerError(str(exc)) from None
        mode = mode or self.default_band
        if mode == 'off':
            return (0.0, ps.fs / 2)
        if mode == 'auto':
            # The band stored at training for this very set (the same measurement, through
            # the curve it was trained through) by this rule, else measured now (about
            # 0.3 s for DecNet), through the loudspeakers' curve where it is known.
            meta = getattr(self.decoupler, 'meta', None) or {}
            plant = meta.get('decoupled_plant') or {}
            stored = plant.get('band_hz')
            if stored and meta.get('paths_sha256') == ps.digest() and \
                    plant.get('band_rule') == decoupling.BAND_RULE:
                return float(stored[0]), float(stored[1])
            rep = decoupling.decoupled_plant(self.decoupler, ps,
                                             curve=played_curve(cfg, ctx.loudspeaker))
            try:
                band = decoupling.adaptation_band(rep['f'], rep['margin'], ps.fs)
            except ValueError as exc:
                raise ControllerError(f'{self.name} on {ps.name!r}: {exc}') from None
            if meta and meta.get('paths_sha256') == ps.digest() and \
                    getattr(self, 'model_dir', None):
                from ..decnet import checkpoint
                checkpoint.adopt_plant(self.model_dir, {**decoupling.summary(rep, band),
                                                        **decoupling.curves(rep)})
            return band
        return mode

    @property
    def band(self) -> tuple[float, float]:
        return self.band_filter.band

    def reset(self, frame: int = 1024):
        super().reset(frame)
        self.decoupler.reset()
        self.band_filter.reset()

    def _drive(self, x):
        y_w = super()._drive(self.band_filter(x))
        u = self.decoupler(y_w)
        if self.out_inverse[0] != 0:
            kernels.speaker_inverse_frame(*self.out_inverse, u, u, 0, u.shape[1])
        return u

    def can_fuse(self, frame: int) -> bool:
        return frame < getattr(self.decoupler, 'batch_min', np.inf)

    def closed_loop(self, plant_s, x, d, eta, frame, u, e):
        x = np.ascontiguousarray(self.band_filter(x))  # causal and fixed: all at once
        super().closed_loop(plant_s, x, d, eta, frame, u, e)  # (the whitening, if any)

    def _closed_loop(self, plant_s, x, d, eta, frame, u, e):
        self.decoupler.closed_loop(self._lms_args(), plant_s, x, d, eta, frame, u, e,
                                   self.out_inverse)

    def load_weights(self, st) -> bool:
        """Take the LMS weights of an earlier controller of this kind (their meaning, the
        decoupled output's filter of the reference, does not depend on S); True if they
        fit."""
        if st['W'].shape != self.W.shape:
            return False
        self.W[...] = st['W']
        return True

    def adopt_drive(self, old) -> bool:
        """Start from the weights with which this controller plays what ``old`` (a linear
        Fx controller, e.g. the fallback that drove while DecNet trained) adds at the
        microphones; True if they were taken.

        ``old`` adds c_k = sum_l s_kl * w_l * x at mic k through its model S_hat; this
        controller adds y_wk delayed by tau (S * G ~ z^-tau I), so w_k = c_k's filter
        advanced by tau and cut to L. The band filter commutes with it: in the adaptation
        band y_w then plays old's contribution, and a hand-over is not a cold start."""
        # the filters from the reference itself (W' * A where old whitens it)
        W = old.drive_weights() if hasattr(old, 'drive_weights') else getattr(old, 'W', None)
        S = getattr(old, 'S_hat', None)
        if isinstance(old, DecoupledLMS) or W is None or \
                S is None or \
                W.shape[:2] != (self.K, self.R) or S.shape[:2] != (self.K, self.K) or \
                not np.any(W) or not np.all(np.isfinite(W)):
            return False
        if self.update != 'delay':
            self.W[...] = self._through_g(W, S)
            return True
        L, tau = self.W.shape[2], self.tau
        new = np.zeros_like(self.W)
        for k in range(self.K):
            for r in range(self.R):
                c = sum(np.convolve(S[k, l], W[l, r]) for l in range(self.K))[tau:tau + L]
                new[k, r, :c.size] = c
        self.W[...] = new
        return True

    def _through_g(self, W: np.ndarray, S: np.ndarray) -> np.ndarray:
        """The filters (K, R, L) whose contribution through G at every mic is closest (least
        squares) to what filters ``W`` (K, R, Lw) add through ``S``: c_k = sum_l s_kl * w_l
        against sum_j G_kj * w'_j (the forms updated through G)."""
        from ..inverse import _conv_matrix

        K, R, L = self.W.shape
        G = self.G
        new = np.zeros_like(self.W)
        for r in range(R):
            c = [sum(np.convolve(S[k, l], W[l, r]) for l in range(K)) for k in range(K)]
            n = max(max(len(v) for v in c), G.shape[2] + L - 1)
            A = np.zeros((K * n, K * L))
            b = np.zeros(K * n)
            for k in range(K):
                b[k * n:k * n + len(c[k])] = c[k]
                for j in range(K):
                    C = _conv_matrix(G[k, j], L)
                    A[k * n:k * n + C.shape[0], j * L:(j + 1) * L] = C
            new[:, r, :] = np.linalg.lstsq(A, b, rcond=None)[0].reshape(K, L)
        return new

    def state(self):
        st = super().state()
        st.update(self.decoupler.state())
        st.update(self.band_filter.state())
        return st

    def load_state(self, st):
        super().load_state(st)
        self.decoupler.load_state(st)
        self.band_filter.load_state(st)

    def macs_per_sample(self) -> int:
        K, R, L = self.K, self.R, self.cfg.L  # drive and update; x(n - tau) is a copy
        if self.update != 'delay':  # the FxLMS on G, and the decoupler
            return super().macs_per_sample() + self.decoupler.macs_per_sample()
        return 2 * K * R * L + self.decoupler.macs_per_sample()


def _default_tau(ctx) -> int:
    return max(int(ctx.paths.direct_delays()['primary'].min()) - 1, 0)


class InverseFxLMS(DecoupledLMS):
    """Inverse FxLMS: LMS on x(n - Delta) + regularized FIR inverse of S [21]."""

    name = 'inverse_fxlms'
    order = 3
    default_mu = 0.02  # normalized, half the Fig. 5 rule's step on `room` (see DCFxLMS)

    def _make_decoupler(self, cfg, ctx, target, tau):
        delay = _default_tau(ctx) if tau is None else int(tau)
        from .. import inverse  # scipy.linalg: imported when an inverse is designed

        S, Lh = ctx.paths.secondary, int(cfg.inverse_length)
        if target in ('crosstalk', 'allpass', 'equalize'):  # least squares: z^-delay diag(..)
            self.inverse_beta = None
            return FIRDecoupler(inverse.ls_inverse(S, Lh, delay, target), delay)
        if cfg.inverse_beta is None:
            self.inverse_beta, h, _ = inverse.auto_beta(S, Lh, delay)
        else:
            self.inverse_beta = float(cfg.inverse_beta)
            h = inverse.freq_inverse(S, Lh, delay, beta=self.inverse_beta)
        return FIRDecoupler(h, delay)


class DecNetLMS(DecoupledLMS):
    """DecNet-LMS (the paper's method): LMS on x(n - tau) + the trained DecNet."""

    name = 'decnet_lms'
    order = 4
    # the equalizing decoupler (crosstalk removed, each direct path's magnitude flattened
    # down to a floor) at the delay of its highest structure bound, updated through G: near
    # the bound of the crosstalk-only one ('auto' on the built-in sets), which keeps every
    # notch of s_kk in the loop and converges slowly (docs/cabin.md)
    default_target = 'equalize'
    default_mu = 0.16  # normalized, half the Fig. 5 rule's step on `room` and `room-far`
    default_band = 'auto'
    default_leakage = 1e-4  # relative: about (1 - mu 1e-4) per sample

    @classmethod
    def _decnet_config(cls, cfg, ps):
        """The DecNet config of the first-use cache for this controller config."""
        from ..decnet import config
        target, tau = cls.resolve_target(cfg, ps)
        return config.default_config(ps, target=target, tau=tau)

    @staticmethod
    def _curve(cfg, loudspeaker, reference_rms):
        """The curve the network trains through (:func:`played_curve`) at a unit reference
        (None: linear, or unknown to the controller)."""
        from .. import loudspeaker as speakers
        return speakers.unit_curve(played_curve(cfg, loudspeaker),
                                   reference_level(reference_rms))

    @classmethod
    def needs_training(cls, cfg, ps, loudspeaker=None, reference_rms=None) -> bool:
        if cfg.model_dir is not None:
            return False
        from ..decnet import config
        try:
            return config.cached_model_dir(ps, cls._decnet_config(cfg, ps),
                                           config.train_config(cfg.warm_from),
                                           warm_from=cfg.warm_from,
                                           curve=cls._curve(cfg, loudspeaker,
                                                            reference_rms)) is None
        except ValueError:
            return False  # a bad tau: the build reports it

    @classmethod
    def prepare(cls, cfg, ps, loudspeaker=None, reference_rms=None) -> None:
        if cls.needs_training(cfg, ps, loudspeaker, reference_rms):
            from ..decnet import config, train
            train.ensure(ps, cls._decnet_config(cfg, ps), config.train_config(cfg.warm_from),
                         warm_from=cfg.warm_from,
                         curve=cls._curve(cfg, loudspeaker, reference_rms))

    def _make_decoupler(self, cfg, ctx, target, tau):
        from ..decnet import checkpoint

        ps = ctx.paths
        if cfg.model_dir is None:
            from ..decnet import config
            dcfg = self._decnet_config(cfg, ps)
            tc = config.train_config(cfg.warm_from)
            curve = self._curve(cfg, ctx.loudspeaker, ctx.reference_rms)
            model_dir = config.cached_model_dir(ps, dcfg, tc, warm_from=cfg.warm_from,
                                                curve=curve)
            if model_dir is None:  # train on first use (this is where torch comes in)
                from ..decnet import train
                model_dir = train.ensure(ps, dcfg, tc, warm_from=cfg.warm_from, curve=curve)
        else:
            model_dir = cfg.model_dir
        try:
            net = checkpoint.load(model_dir, ps, allow_mismatch=cfg.allow_model_mismatch)
        except checkpoint.CheckpointError as exc:
            raise ControllerError(str(exc)) from None
        if cfg.tau is not None and int(cfg.tau) != net.tau:
            raise ControllerError(f'tau {cfg.tau} differs from the DecNet\'s ({net.tau}) in '
                                  f'{model_dir}')
        if cfg.decnet_target in ('delay', 'crosstalk', 'allpass', 'equalize') and \
                cfg.decnet_target != net.target:
            raise ControllerError(f'decnet_target {cfg.decnet_target} differs from the '
                                  f'DecNet\'s ({net.target}) in {model_dir}')
        if net.K != ps.K:
            raise ControllerError(f'DecNet has K = {net.K}, path set has K = {ps.K}')
        self.model_dir = str(model_dir)
        # The network was trained for a unit-variance reference: its input level follows
        # the session's reference level (its input y_w scales with x).
        net.set_level(reference_level(ctx.reference_rms))
        return net
