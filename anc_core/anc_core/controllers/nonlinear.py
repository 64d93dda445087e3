"""The standard nonlinear-ANC baselines, centralized like ``c_fxlms``: ``thf_fxlms``,
``flann_fxlms`` and ``vfxlms``.

Each follows the drive/adapt contract of :mod:`.base` (the weights frozen over a frame for
the drive, the per-sample updates in order in adapt; frame 1 is the per-sample algorithm),
runs the compiled kernels of :mod:`anc_core.nlkernels` (and :mod:`anc_core.kernels`), has a
fused closed loop that equals the frame loop bit for bit, and a plain numpy per-sample loop
in :mod:`anc_core.reference` that it is tested against. The default steps are normalized
by the power of all the regressors that enter a speaker's update (as c_fxlms's), scaled
with the secondary model's delay and the channel count, so they hold at any reference
level and path gain; the reference-level-dependent parts (the FLANN expansion, the Volterra
products) are scaled by the reference's RMS ``ctx.reference_rms`` (1 where it is unknown).

- ``thf_fxlms`` (tangential hyperbolic FxLMS, Ghasemi, Kamil and Mosavi 2016): c_fxlms
  whose update of speaker l is multiplied by g_l(n) = f'(u_l(n)) / f'(0), the slope of
  the loudspeaker model f(u) = alpha tanh(beta u) at the drive.
- ``flann_fxlms`` (functional-link filtered-s LMS, Das and Panda 2004): c_fxlms over the
  trigonometric expansion of the reference, R (2P + 1) channels.
- ``vfxlms`` (second-order Volterra FxLMS, Tan and Jiang 2001): a linear FIR of L taps plus
  a quadratic Volterra kernel of memory M.

None of them whitens its reference (c_fxlms does; THF, c_fxlms with a gain, does too).
"""

from __future__ import annotations

import math

import numpy as np
from scipy import optimize

from .. import kernels, nlkernels
from .base import Controller, ControllerError, reference_level
from .fxlms import CFxLMS, LinearFx

FIT_SPAN = 3.0  # THF: the tanh model is fitted to the curve over |u| up to this many knees
FLANN_ORDER = 2  # flann_fxlms's default expansion order P
FLANN_SPREAD = 3.0  # the expansion's argument is pi x / (FLANN_SPREAD s): +-3 RMS = +-pi
VOLTERRA_MEMORY = 10  # vfxlms's default quadratic memory M
_NO_INVERSE = (0, np.ones(4))


def tanh_model(curve) -> tuple[float, float]:
    """(alpha, beta) of the loudspeaker model alpha tanh(beta u) for a known curve
    (a resolved :class:`anc_core.loudspeaker.Loudspeaker`): exact for a tanh curve
    (c A tanh(B u / c): alpha = c A, beta = B / c), else the least-squares fit to
    c f(u / c) over |u| up to FIT_SPAN knees. None or a linear curve: the linear model,
    (inf, 0) (the limit alpha beta = 1, beta -> 0: a slope of 1 everywhere)."""
    if curve is None or curve.linear:
        return math.inf, 0.0
    c = curve.scale
    if curve.form == 'tanh':
        A, B = curve.params
        return c * A, B / c
    top = FIT_SPAN * curve.knee
    u = np.linspace(0.0, top, 601)
    v = curve.apply(u)

    def alpha_for(beta):
        t = np.tanh(beta * u)
        return float(t @ v) / float(t @ t), t

    def residual(log_b):
        a, t = alpha_for(math.exp(log_b) / curve.knee)
        return float(np.sum((a * t - v) ** 2))

    fit = optimize.minimize_scalar(residual, bounds=(math.log(0.02), math.log(50.0)),
                                   method='bounded', options={'xatol': 1e-10})
    beta = math.exp(fit.x) / curve.knee
    return alpha_for(beta)[0], beta


class THFxLMS(CFxLMS):
    """Tangential hyperbolic FxLMS: the controller's output is c_fxlms's linear FIR
    u_l = sum_r w_lr^T x_r; the loudspeaker is modelled as alpha tanh(beta u) in front of
    the secondary-path model S_hat, so the gradient of speaker l is c_fxlms's times the
    model's slope at the current drive over its slope at 0,
    g_l(n) = 1 - tanh(beta u_l(n))^2 (1 at small drives, less as the drive saturates):
    W[l] <- W[l] - mu_l g_l(n) sum_k e_k(n) xf_kl(n), mu_l c_fxlms's normalized step
    (normalized by the filtered references' power without the gain; the leakage without
    it too).

    alpha and beta come from the loudspeakers' curve where the controller knows it
    (``ctx.loudspeaker``: exactly for a tanh curve, fitted for the others, see
    :func:`tanh_model`). Where the curve is unknown (``ctx.loudspeaker`` None: an
    identified or a stale model, or a linear plant) THF uses the linear model, g = 1, and
    is c_fxlms bit for bit. Like c_fxlms it whitens its reference."""

    name = 'thf_fxlms'
    order = 2.2

    def reset(self, frame: int = 1024):
        if not hasattr(self, 'beta'):
            self.alpha, self.beta = tanh_model(self.ctx.loudspeaker)
        super().reset(frame)
        self._u = np.zeros((self.K, 0))  # the last drive frame (the gain's argument)

    def _drive(self, x):
        u = super()._drive(x)
        self._u = u.copy()  # the caller may clip the frame it gets in place
        return u

    def _adapt(self, e):
        nlkernels.thf_adapt(self.W, self.xb, self.fb, self.pos, self.S_hat, e, self._u,
                            self.beta, 0, e.shape[1], self.mu, self.leakage, self.cfg.eps,
                            self.normalized, self.power)

    def _closed_loop(self, plant_s, x, d, eta, frame, u, e):
        nlkernels.thf_closed_loop(self.W, self.xb, self.fb, self.pos, self.S_hat, self.mu,
                                  self.leakage, self.cfg.eps, self.normalized, self.power,
                                  self.beta, plant_s.hr, plant_s.buf, plant_s.pos,
                                  *plant_s.speaker, x, d, eta, frame, u, e)

    def macs_per_sample(self) -> int:
        # c_fxlms's plus the gain of each speaker: 1 - t^2 and its product with the step
        # (one tanh per speaker and sample besides)
        return super().macs_per_sample() + 2 * self.K


class FLANNFxLMS(LinearFx):
    """Functional-link filtered-s LMS with the trigonometric expansion of order P
    (``cfg.flann_order``, default FLANN_ORDER): each reference sample x_r(n) becomes
    the R (2P + 1) channels [x_r, s sin(pi p x_r / (a s)), s cos(pi p x_r / (a s)) for
    p = 1 .. P] (s the reference's RMS, a = FLANN_SPREAD, so the channels keep the
    reference's level: scale-free), each with its own FIR of L taps per speaker; the update
    filters every channel through S_hat (all k, l pairs). That is exactly c_fxlms over the
    expanded reference (not whitened: the cosine channels have a mean), with c_fxlms's
    kernels; the expansion is memoryless, so the fused loop expands the whole reference
    first."""

    name = 'flann_fxlms'
    order = 2.4
    delay_scaled = True
    default_mu = CFxLMS.default_mu  # normalized by the power of all the expanded channels

    def reset(self, frame: int = 1024):
        self.P = int(self.cfg.flann_order or FLANN_ORDER)
        self.s = reference_level(self.ctx.reference_rms)
        self.w = math.pi / (FLANN_SPREAD * self.s)
        super().reset(frame)

    def lms_references(self) -> int:
        return self.R * (2 * self.P + 1)

    def expand(self, x: np.ndarray) -> np.ndarray:
        """The expanded reference (R (2P + 1), n) of x (R, n)."""
        x = np.ascontiguousarray(x, dtype=np.float64)
        out = np.empty((self.lms_references(), x.shape[1]))
        nlkernels.flann_expand(x, self.P, self.s, self.w, out, 0, x.shape[1])
        return out

    def _drive(self, x):
        self._ensure(x.shape[1])
        u = np.empty((self.K, x.shape[1]))
        kernels.fx_drive(self.W, self.xb, self.pos, self.expand(x), u, 0, x.shape[1])
        return u

    def _closed_loop(self, plant_s, x, d, eta, frame, u, e):
        kernels.fx_closed_loop(*self._lms_args(), plant_s.hr, plant_s.buf, plant_s.pos,
                               *plant_s.speaker, *_NO_INVERSE, self.expand(x), d, eta, frame,
                               u, e)

    def macs_per_sample(self) -> int:
        K, C, L, Ls = self.K, self.lms_references(), self.cfg.L, self.S_hat.shape[2]
        # the expansion: per trigonometric channel its argument and its level (2 R P sin
        # and cos evaluations besides), then c_fxlms over C channels
        return 2 * 2 * self.R * self.P + K * C * L + K * K * C * (Ls + L)


class VFxLMS(Controller):
    """Second-order Volterra FxLMS: u_l(n) = sum_r w_lr^T x_r(n .. n-L+1)
    + sum_r sum_{m < M} sum_{i < M} h_lrm(i) x_r(n-i) x_r(n-i-m) / s, with memory M
    (``cfg.volterra_memory``, default VOLTERRA_MEMORY) and s the reference's RMS (so the
    quadratic terms have the reference's level: scale-free).

    The quadratic part is M extra reference channels per reference, q_rm(n) =
    x_r(n) x_r(n - m) / s (m = 0 .. M-1), each with its own FIR of M taps: it holds the
    kernel terms h(i, j) x(n-i) x(n-j) for every pair 0 <= i < M, i <= j <= i + M - 1,
    M^2 coefficients: the truncated symmetric kernel of memory M (i <= j < M, M (M + 1) / 2
    terms) and the band of products up to M - 1 samples apart beyond it (j up to 2M - 2).
    No cross-products between different references. The update is filtered-reference LMS
    through S_hat for every term (linear and quadratic), one normalized step per speaker
    from the power of all its filtered regressors (c_fxlms's normalization over the joint
    regressor). No whitening."""

    name = 'vfxlms'
    order = 2.6
    delay_scaled = True
    default_mu = CFxLMS.default_mu

    def reset(self, frame: int = 1024):
        super().reset()
        K, R, L = self.K, self.R, self.cfg.L
        self.M = M = int(self.cfg.volterra_memory or VOLTERRA_MEMORY)
        self.inv_s = 1.0 / reference_level(self.ctx.reference_rms)
        S_hat = np.ascontiguousarray(self.ctx.S_hat, dtype=np.float64)
        if S_hat.shape[:2] != (K, K):
            raise ControllerError(f'secondary model must be (K, K, Ls) with K = {K}, '
                                  f'got {S_hat.shape}')
        self.S_hat = S_hat
        Ls = S_hat.shape[2]
        self.keep_x = max(L, Ls, M)
        self.keep_q = max(M, Ls)
        self.W = np.zeros((K, R, L))
        self.Wq = np.zeros((K, R * M, M))  # Wq[l, r M + m, i] = h_lrm(i)
        # histories written backwards (see nlkernels.volterra_drive/volterra_adapt)
        bs = kernels.buffer_size
        self.xb = np.zeros((R, bs(self.keep_x, frame)))
        self.qb = np.zeros((R * M, bs(self.keep_q, frame)))
        self.fb = np.zeros((K * K * R, bs(L, frame)))
        self.fq = np.zeros((K * K * R * M, bs(M, frame)))
        self.pos = np.zeros(6, dtype=np.int64)
        self._rewind()
        self.power = np.zeros((K + 1, K, R + R * M))

    def _rewind(self):
        L, M = self.cfg.L, self.M
        self.pos[:] = [self.xb.shape[1] - self.keep_x, self.fb.shape[1] - L, self.keep_x,
                       self.qb.shape[1] - self.keep_q, self.fq.shape[1] - M, self.keep_q]

    def _ensure(self, n: int):
        """Grow the histories (keeping their contents) for frames of ``n`` samples."""
        if (n > self.xb.shape[1] - self.keep_x or n > self.fb.shape[1] - self.cfg.L
                or n > self.qb.shape[1] - self.keep_q or n > self.fq.shape[1] - self.M):
            st = self.state()
            self.reset(frame=n)
            self.load_state(st)

    def _drive(self, x):
        self._ensure(x.shape[1])
        u = np.empty((self.K, x.shape[1]))
        nlkernels.volterra_drive(self.W, self.Wq, self.xb, self.qb, self.pos, x, u, 0,
                                 x.shape[1], self.inv_s)
        return u

    def _adapt(self, e):
        nlkernels.volterra_adapt(self.W, self.Wq, self.xb, self.qb, self.fb, self.fq,
                                 self.pos, self.S_hat, e, 0, e.shape[1], self.mu,
                                 self.leakage, self.cfg.eps, self.normalized, self.power)

    def _skip(self, n):  # mu = 0: the histories advance, the weights stay exactly
        nlkernels.volterra_adapt(self.W, self.Wq, self.xb, self.qb, self.fb, self.fq,
                                 self.pos, self.S_hat, np.zeros((self.K, n)), 0, n, 0.0, 0.0,
                                 self.cfg.eps, self.normalized, self.power)

    def state(self):
        L, M = self.cfg.L, self.M
        p = self.pos
        return {'W': self.W.copy(), 'W_quadratic': self.Wq.copy(),
                'x_history': self.xb[:, p[0]:p[0] + self.keep_x][:, ::-1].copy(),
                'q_history': self.qb[:, p[3]:p[3] + self.keep_q][:, ::-1].copy(),
                'xf_history': self.fb[:, p[1]:p[1] + L][:, ::-1].copy(),
                'qf_history': self.fq[:, p[4]:p[4] + M][:, ::-1].copy(),
                'xf_power': self.power.copy()}

    def load_state(self, st):
        for key, have in (('W', self.W), ('W_quadratic', self.Wq)):
            if key not in st or st[key].shape != have.shape:
                got = st[key].shape if key in st else 'none'
                raise ControllerError(f'state {key} has shape {got}, expected {have.shape} '
                                      f'(L {self.cfg.L}, memory M {self.M})')
        self.W[...] = st['W']
        self.Wq[...] = st['W_quadratic']
        self._rewind()
        L, M = self.cfg.L, self.M
        self.xb[:, -self.keep_x:] = st['x_history'][:, ::-1]
        self.qb[:, -self.keep_q:] = st['q_history'][:, ::-1]
        self.fb[:, -L:] = st['xf_history'][:, ::-1]
        self.fq[:, -M:] = st['qf_history'][:, ::-1]
        self.power[...] = st['xf_power']

    def macs_per_sample(self) -> int:
        K, R, L, M, Ls = self.K, self.R, self.cfg.L, self.M, self.S_hat.shape[2]
        products = 2 * R * M  # q_rm = (x_r(n) x_r(n - m)) / s
        drive = K * R * (L + M * M)
        filtered = K * K * R * (1 + M) * Ls  # S_hat * x_r and S_hat * q_rm
        update = K * K * R * (L + M * M)
        return products + drive + filtered + update

    # The engine's fused closed loop: the same kernels as drive/adapt, the same numbers.
    def can_fuse(self, frame: int) -> bool:
        return True

    def closed_loop(self, plant_s, x, d, eta, frame, u, e):
        self._ensure(frame)
        nlkernels.volterra_closed_loop(self.W, self.Wq, self.xb, self.qb, self.fb, self.fq,
                                       self.pos, self.S_hat, self.mu, self.leakage,
                                       self.cfg.eps, self.normalized, self.power, self.inv_s,
                                       plant_s.hr, plant_s.buf, plant_s.pos, *plant_s.speaker,
                                       x, d, eta, frame, u, e)
