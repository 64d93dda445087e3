"""Linear controllers: ``off``, ``dc_fxlms``, ``c_fxlms`` and the ``wiener`` oracle.

All share one compiled state: control filters W (K, R, L), the reference history and the
filtered-reference history, updated by :func:`anc_core.kernels.fx_drive` and
:func:`anc_core.kernels.fx_adapt`. They differ only in which filtered references enter
the update (all s_kl, or s_kk only) and whether the weights adapt at all.

Reference whitening (dc_fxlms, c_fxlms; ``whiten``, order 8 by default): LMS converges
slowly where the reference has little power; on car noise (0.1 % of its power above
500 Hz) FxLMS at K = 8 was still 4.0-4.4 dB above the Wiener bound after 600 s, the
excess almost all (86 %) above 500 Hz. So the controller watches the reference's first
:data:`WHITEN_S` second (adapting on it as it is), fits the prediction-error filter A of
that order to it (its autocorrelation, the zero lag raised by :data:`WHITEN_FLOOR`: at
most 20 dB of gain where the reference is weak) and, where that predicts the reference
by :data:`WHITEN_MIN_DB` or more, adapts from then on on A * x: u = W' * (A * x), the
weights taken over as W' = W * A^-1 (cut to L) and the histories refilled from the
reference seen, so the drive goes on without a step. A white reference (a gain below
3 dB) is left as it is, bit for bit; a silent one is watched again. Measured on
``cabin8`` with car noise, c_fxlms at its default step (worst seat, 20-s windows): within
3 dB of the bound from 120-140 s on, 1.8 dB at 220-240 s (without: 7.3 dB there, 4.0-4.4 dB
after 600 s).
"""

from __future__ import annotations

import numpy as np
from scipy import linalg, signal

from .. import kernels
from ..plant import StreamingFIR
from .base import Controller, ControllerError

WHITEN_ORDER = 8  # the default order of the reference's whitening
WHITEN_S = 1.0  # seconds of reference watched before the whitening is decided
WHITEN_FLOOR = 1e-2  # the zero lag's raise: the whitened spectrum's floor, 20 dB down
WHITEN_MIN_DB = 3.0  # the prediction gain below which the reference counts as white


_WARM = []


def _warm_whitening():
    """Load the whitening's kernels once per process, when a controller that whitens is
    built (off the loop), not in the frame that decides it: the first call of the
    streaming FIR took 0.2-0.8 s there."""
    if not _WARM:
        h = np.zeros((1, 1, 2))
        h[0, 0, 0] = 1.0
        StreamingFIR(h)(np.zeros((1, 1)))
        whitening_filter(np.ones((1, 8)), 2)
        signal.lfilter([1.0], [1.0, 0.5], np.ones(4))
        _WARM.append(True)


def _whitener(A: np.ndarray, history: np.ndarray) -> StreamingFIR:
    """A (R, order + 1) per reference channel as one streaming FIR (R, R, order + 1),
    with its input history (R, order + 1)."""
    R = A.shape[0]
    h = np.zeros((R, R, A.shape[1]))
    h[np.arange(R), np.arange(R)] = A
    fir = StreamingFIR(h)
    fir.load_state({'history': history})
    return fir


def whitening_filter(x: np.ndarray, order: int) -> tuple[np.ndarray, np.ndarray]:
    """(A (R, order + 1) with A[:, 0] = 1, the prediction gains in dB (R,)): per reference
    channel the forward prediction-error filter of ``order`` fitted to x (R, n) by the
    autocorrelation method, the zero lag raised by WHITEN_FLOOR; the gain is the ratio of
    x's power to A * x's. A silent channel gets A = 1 and a gain of 0."""
    R, n = x.shape
    A = np.zeros((R, order + 1))
    A[:, 0] = 1.0
    gains = np.zeros(R)
    for r in range(R):
        c = np.array([x[r, :n - k] @ x[r, k:] for k in range(order + 1)]) / max(n, 1)
        if not c[0] > 0 or order == 0:
            continue
        c_reg = c.copy()
        c_reg[0] *= 1.0 + WHITEN_FLOOR
        A[r, 1:] = -linalg.solve_toeplitz(c_reg[:order], c_reg[1:])
        lag = np.abs(np.subtract.outer(np.arange(order + 1), np.arange(order + 1)))
        err = float(A[r] @ c[lag] @ A[r])
        gains[r] = 10 * np.log10(c[0] / err) if err > 0 else 0.0
    return A, gains


class LinearFx(Controller):
    """u_l(n) = sum_r w_lr^T x_r(n); optional FxLMS update with S_hat."""

    adaptive = True
    decentralized = False
    whitens = False  # the reference's whitening applies (dc_fxlms, c_fxlms)
    # the curve whose inverse the drive passes before it plays (kernels.speaker_inverse_frame;
    # kind 0: none): the oracle_inverse bound
    pre_inverse = (0, np.ones(4))

    def reset(self, frame: int = 1024):
        super().reset()
        order = self.cfg.whiten if self.cfg.whiten is not None else WHITEN_ORDER
        self.whiten_order = int(order) if self.whitens and self.adaptive else 0
        if self.whiten_order:
            _warm_whitening()
        self.whiten_after = int(round(WHITEN_S * self.ctx.paths.fs))
        self.wh_first: list[np.ndarray] = []  # the reference until the whitening's decided
        self.wh_seen = 0
        self.wh_decided = self.whiten_order == 0
        self.wh_fir = None  # A as a streaming FIR (R, R, order + 1) once it whitens
        L = self.cfg.L
        S_hat = np.ascontiguousarray(self.ctx.S_hat, dtype=np.float64)
        if S_hat.shape[:2] != (self.K, self.K):
            raise ControllerError(f'secondary model must be (K, K, Ls) with K = {self.K}, '
                                  f'got {S_hat.shape}')
        self.S_hat = S_hat
        self.keep_x = max(L, S_hat.shape[2])
        R = self.lms_references()
        self.W = np.zeros((self.K, R, L))
        # the reference's and the filtered references' histories, both written backwards
        # (see kernels.fx_drive and kernels.fx_adapt)
        self.xb = np.zeros((R, kernels.buffer_size(self.keep_x, frame)))
        self.fb = np.zeros((self.K * self.K * R, kernels.buffer_size(L, frame)))
        self.pos = np.array([self.xb.shape[1] - self.keep_x, self.fb.shape[1] - L, self.keep_x],
                            dtype=np.int64)
        self.power = np.zeros((self.K + 1, self.K, R))  # see kernels.fx_adapt
        self._initial_weights()

    def _initial_weights(self):
        pass

    def lms_references(self) -> int:
        """How many reference channels the LMS filters: R (a functional-link controller
        filters an expansion of the reference, more channels; it does not whiten them)."""
        return self.R

    def _ensure(self, n: int):
        """Grow the history buffers (keeping their contents) for frames of ``n`` samples."""
        if n > self.xb.shape[1] - self.keep_x or n > self.fb.shape[1] - self.cfg.L:
            st = self.state()
            self.reset(frame=n)
            self.load_state(st)

    # -- the reference's whitening ---------------------------------------------------------
    def _watch(self, x: np.ndarray) -> np.ndarray:
        """The reference as the LMS sees it: x until the whitening is decided (watched),
        then A * x where it whitens. Decided at the first frame that starts once
        WHITEN_S of reference has been seen (the same frame in the fused loop)."""
        if not self.wh_decided and self.wh_seen >= self.whiten_after:
            self._decide()
        if self.wh_fir is not None:
            return self.wh_fir(x)
        if not self.wh_decided:
            self.wh_first.append(np.array(x, dtype=np.float64))
            self.wh_seen += x.shape[1]
        return x

    def _decide(self):
        raw = np.concatenate(self.wh_first, axis=1)
        if not np.any(raw):  # a silent reference says nothing of its spectrum: watch on
            self.wh_first, self.wh_seen = [], 0
            return
        self.wh_first, self.wh_decided = [], True
        A, gains = whitening_filter(raw, self.whiten_order)
        self.whiten_gain_db = gains
        if np.max(gains) < WHITEN_MIN_DB:
            return
        K, R, L, P = self.K, self.R, self.cfg.L, self.whiten_order
        self.wh_fir = _whitener(A, raw[:, -(P + 1):])
        # (FIRs: over the last samples only, the outputs used are the same to the bit)
        tail = raw[:, -(max(self.keep_x, L + self.S_hat.shape[2]) + P):]
        xw = np.stack([signal.lfilter(A[r], [1.0], tail[r]) for r in range(R)])[:, P:]
        # the weights that play the same drive on A * x, and the histories it would have
        for l in range(K):
            for r in range(R):
                self.W[l, r] = signal.lfilter([1.0], A[r], self.W[l, r])
        xf = np.stack([signal.lfilter(self.S_hat[k, l], [1.0], xw[r])[-L:]
                       for k in range(K) for l in range(K) for r in range(R)])
        self._refill(xw[:, -self.keep_x:], xf)
        if self.normalized:  # the regressors' window powers and their level, as refilled
            self.power[:K] = np.sum(xf.reshape(K, K, R, L) ** 2, axis=3)
            used = np.eye(K) if self.decentralized else np.ones((K, K))
            self.power[K, :, 0] = np.einsum('klr,kl->l', self.power[:K], used)

    def _refill(self, x_history: np.ndarray, xf_history: np.ndarray):
        """Histories as given in time order (the oldest sample first): the reference's
        (R, keep_x) and the filtered references' (K * K * R, L)."""
        L = self.cfg.L
        self.xb[:, -self.keep_x:] = x_history[:, ::-1]
        self.fb[:, -L:] = xf_history[:, ::-1]
        self.pos[:] = [self.xb.shape[1] - self.keep_x, self.fb.shape[1] - L, self.keep_x]

    def _whitening_taps(self) -> np.ndarray:
        """A (R, order + 1), or (R, 0) while the reference is not whitened."""
        if self.wh_fir is None:
            return np.zeros((self.R, 0))
        return self.wh_fir.h[np.arange(self.R), np.arange(self.R)].copy()

    def drive_weights(self) -> np.ndarray:
        """The filters from the reference as it comes to the drive, (K, R, L) or, once
        the reference is whitened, (K, R, L + order): W' * A."""
        if self.wh_fir is None:
            return self.W.copy()
        A = self._whitening_taps()
        return np.stack([np.stack([np.convolve(self.W[l, r], A[r]) for r in range(self.R)])
                         for l in range(self.K)])

    def _drive(self, x):
        self._ensure(x.shape[1])
        if not self.wh_decided or self.wh_fir is not None:
            x = np.ascontiguousarray(self._watch(x))
        u = np.empty((self.K, x.shape[1]))
        kernels.fx_drive(self.W, self.xb, self.pos, x, u, 0, x.shape[1])
        return u

    def _adapt(self, e):
        if self.adaptive:
            kernels.fx_adapt(self.W, self.xb, self.fb, self.pos, self.S_hat, e, 0, e.shape[1],
                             self.mu,
                             self.leakage, self.cfg.eps, self.normalized,
                             self.decentralized, self.power)

    def _skip(self, n):
        if self.adaptive:  # mu = 0: the histories advance, the weights stay exactly
            kernels.fx_adapt(self.W, self.xb, self.fb, self.pos, self.S_hat, np.zeros(
                (self.K, n)), 0, n, 0.0, 0.0, self.cfg.eps, self.normalized,
                self.decentralized, self.power)

    def state(self):
        L, R = self.cfg.L, self.R
        wh = self.wh_fir
        return {'W': self.W.copy(),
                'x_history': self.xb[:, self.pos[0]:self.pos[0] + self.keep_x][:, ::-1].copy(),
                'xf_history': self.fb[:, self.pos[1]:self.pos[1] + L][:, ::-1].copy(),
                'xf_power': self.power.copy(),
                # the whitening: decided (1) or still watching (0), the reference watched,
                # A (empty: none) and its input history
                'whiten_decided': np.array([float(self.wh_decided)]),
                'whiten_watched': (np.concatenate(self.wh_first, axis=1) if self.wh_first
                                   else np.zeros((R, 0))),
                'whiten_filter': self._whitening_taps(),
                'whiten_history': (np.zeros((R, 0)) if wh is None else
                                   wh.state()['history'])}

    def load_state(self, st):
        if st['W'].shape != self.W.shape:
            raise ControllerError(f'state W has shape {st["W"].shape}, expected {self.W.shape}')
        self.W[...] = st['W']
        self._refill(st['x_history'], st['xf_history'])
        self.power[...] = st['xf_power']
        if 'whiten_decided' not in st:  # a state without a whitening: none
            self.wh_first, self.wh_seen, self.wh_decided, self.wh_fir = [], 0, True, None
            return
        A = st['whiten_filter']
        if A.shape[1] and A.shape[1] != self.whiten_order + 1:
            raise ControllerError(f'state has a whitening of order {A.shape[1] - 1}, this '
                                  f'controller whitens at order {self.whiten_order}')
        self.wh_decided = bool(st['whiten_decided'][0]) or self.whiten_order == 0
        watched = st['whiten_watched']
        self.wh_first = [watched.copy()] if watched.shape[1] and not self.wh_decided else []
        self.wh_seen = watched.shape[1] if not self.wh_decided else 0
        self.wh_fir = _whitener(A, st['whiten_history']) if A.shape[1] else None

    def macs_per_sample(self) -> int:
        K, R, L, Ls = self.K, self.R, self.cfg.L, self.S_hat.shape[2]
        drive = K * R * L
        if not self.adaptive:
            return drive
        pairs = K if self.decentralized else K * K
        return drive + pairs * R * (Ls + L)

    # The engine's fused closed loop: the same kernels as drive/adapt, so the same numbers.
    def can_fuse(self, frame: int) -> bool:
        return True

    def _lms_args(self):
        return (self.W, self.xb, self.fb, self.pos, self.S_hat, self.mu, self.leakage,
                self.cfg.eps, self.normalized, self.decentralized, self.power,
                self.adaptive)

    def closed_loop(self, plant_s, x, d, eta, frame, u, e):
        """Run drive -> plant_s (a StreamingFIR of S) -> e -> adapt over whole signals; the
        whitening decided at the frame where :meth:`_drive` decides it."""
        self._ensure(frame)
        n = x.shape[1]
        a = 0
        while not self.wh_decided:  # watched as it is up to the frame that decides
            left = max(self.whiten_after - self.wh_seen, 0)
            b = min(a + -(-left // frame) * frame, n)
            if b > a:
                self._closed_loop_part(plant_s, x, d, eta, frame, u, e, a, b)
                self.wh_first.append(np.array(x[:, a:b], dtype=np.float64))
                self.wh_seen += b - a
            a = b
            if a == n:
                return
            self._decide()  # (a silent reference: watched again from here)
        if self.wh_fir is not None:
            x = np.concatenate([x[:, :a], self.wh_fir(x[:, a:])], axis=1)
        self._closed_loop_part(plant_s, x, d, eta, frame, u, e, a, n)

    def _closed_loop_part(self, plant_s, x, d, eta, frame, u, e, a, b):
        if a == 0 and b == x.shape[1]:
            self._closed_loop(plant_s, x, d, eta, frame, u, e)
            return
        c = np.ascontiguousarray
        up, ep = np.empty((u.shape[0], b - a)), np.empty((e.shape[0], b - a))
        self._closed_loop(plant_s, c(x[:, a:b]), c(d[:, a:b]), c(eta[:, a:b]), frame, up, ep)
        u[:, a:b], e[:, a:b] = up, ep

    def _closed_loop(self, plant_s, x, d, eta, frame, u, e):
        if (frame == 1 and self.K == 2 and self.R == 1 and not self.normalized
                and self.leakage == 0 and plant_s.h.shape[:2] == (2, 2)
                and plant_s.speaker[0] == 0 and self.pre_inverse[0] == 0):
            kernels.fx2_sample_loop(self.W, self.xb, self.fb, self.pos, self.S_hat, self.mu,
                                    self.decentralized, self.adaptive, plant_s.hr, plant_s.buf,
                                    plant_s.pos, x, d, eta, u, e)
            return
        kernels.fx_closed_loop(*self._lms_args(), plant_s.hr, plant_s.buf, plant_s.pos,
                               *plant_s.speaker, *self.pre_inverse, x, d, eta, frame, u, e)


class Off(LinearFx):
    """No control: every drive is zero."""

    name = 'off'
    order = 0
    adaptive = False

    def _drive(self, x):
        return np.zeros((self.K, x.shape[1]))

    def macs_per_sample(self) -> int:
        return 0


class DCFxLMS(LinearFx):
    """Decentralized FxLMS: speaker k adapts on e_k with x filtered by s_kk only."""

    name = 'dc_fxlms'
    order = 1
    decentralized = True
    whitens = True
    delay_scaled = True
    # Default normalized steps: at most half the step of the Fig. 5 tuning rule on `room`
    # with white noise, so that every adaptive controller also converges on car noise at
    # frames of 1 and 32 (the full step diverges there for c_fxlms). 0.16 is 1e-3 x room's
    # regressor power (L x |s_kk|^2 = 160 for a unit reference).
    default_mu = 0.16


class CFxLMS(LinearFx):
    """Centralized multichannel FxLMS: every w_l adapts on all e_k through s_kl."""

    name = 'c_fxlms'
    order = 2
    delay_scaled = True
    whitens = True
    default_mu = 0.12  # see DCFxLMS; a third of the Fig. 5 step (half diverges on car, frame 32)


class Wiener(LinearFx):
    """Oracle bound: the optimal causal FIR controller of length L from the true paths and
    the reference autocorrelation; fixed, no adaptation."""

    name = 'wiener'
    order = 9
    adaptive = False
    needs_input_stats = True

    def _initial_weights(self):
        from ..wiener import wiener_solution

        if getattr(self, 'solution', None) is None:
            if self.ctx.rxx is None:
                raise ControllerError('wiener needs the reference autocorrelation (ctx.rxx)')
            self.solution = wiener_solution(self.ctx.paths, self.ctx.rxx, self.cfg.L)
        self.W[...] = self.solution.W


class OracleInverse(CFxLMS):
    """Bound: c_fxlms whose drive passes the exact inverse of the loudspeakers' curve
    (clipped to the curve's range) before it plays, the curve known exactly: where the drive
    fits the loudspeaker's range the plant is linear again for the LMS; beyond it nothing
    plays more. The gap between c_fxlms and this bound is what a memoryless nonlinear
    controller can win. Needs the curve (the known-plant assumption)."""

    name = 'oracle_inverse'
    order = 8

    def reset(self, frame: int = 1024):
        curve = self.ctx.loudspeaker
        if curve is None:
            raise ControllerError('oracle_inverse needs the loudspeakers\' curve known (a '
                                  'nonlinear loudspeaker with the secondary model paths)')
        self.pre_inverse = curve.kernel_args()
        super().reset(frame)

    def _drive(self, x):
        u = super()._drive(x)
        kernels.speaker_inverse_frame(*self.pre_inverse, u, u, 0, u.shape[1])
        return u
