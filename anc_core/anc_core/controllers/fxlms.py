"""Linear controllers: ``off``, ``dc_fxlms``, ``c_fxlms`` and the ``wiener`` oracle.

All share one compiled state: control filters W (K, R, L), the reference history and the
filtered-reference history, updated by :func:`anc_core.kernels.fx_drive` and
:func:`anc_core.kernels.fx_adapt`. They differ only in which filtered references enter
the update (all s_kl, or s_kk only) and whether the weights adapt at all.
"""

from __future__ import annotations

import numpy as np

from .. import kernels
from .base import Controller, ControllerError


class LinearFx(Controller):
    """u_l(n) = sum_r w_lr^T x_r(n); optional FxLMS update with S_hat."""

    adaptive = True
    decentralized = False

    def reset(self, frame: int = 1024):
        super().reset()
        L = self.cfg.L
        S_hat = np.ascontiguousarray(self.ctx.S_hat, dtype=np.float64)
        if S_hat.shape[:2] != (self.K, self.K):
            raise ControllerError(f'secondary model must be (K, K, Ls) with K = {self.K}, '
                                  f'got {S_hat.shape}')
        self.S_hat = S_hat
        self.keep_x = max(L, S_hat.shape[2])
        self.W = np.zeros((self.K, self.R, L))
        self.xb = np.zeros((self.R, kernels.buffer_size(self.keep_x, frame)))
        self.fb = np.zeros((self.K * self.K * self.R, kernels.buffer_size(L, frame)))
        self.pos = np.array([self.keep_x, L, self.keep_x], dtype=np.int64)
        self.power = np.zeros((self.K + 1, self.K, self.R))  # see kernels.fx_adapt
        self._initial_weights()

    def _initial_weights(self):
        pass

    def _ensure(self, n: int):
        """Grow the history buffers (keeping their contents) for frames of ``n`` samples."""
        if n > self.xb.shape[1] - self.keep_x or n > self.fb.shape[1] - self.cfg.L:
            st = self.state()
            self.reset(frame=n)
            self.load_state(st)

    def _drive(self, x):
        self._ensure(x.shape[1])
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
        L = self.cfg.L
        return {'W': self.W.copy(),
                'x_history': self.xb[:, self.pos[0] - self.keep_x:self.pos[0]].copy(),
                'xf_history': self.fb[:, self.pos[1] - L:self.pos[1]].copy(),
                'xf_power': self.power.copy()}

    def load_state(self, st):
        L = self.cfg.L
        if st['W'].shape != self.W.shape:
            raise ControllerError(f'state W has shape {st["W"].shape}, expected {self.W.shape}')
        self.W[...] = st['W']
        self.xb[:, :self.keep_x] = st['x_history']
        self.fb[:, :L] = st['xf_history']
        self.power[...] = st['xf_power']
        self.pos[:] = [self.keep_x, L, self.keep_x]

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
        """Run drive -> plant_s (a StreamingFIR of S) -> e -> adapt over whole signals."""
        self._ensure(frame)
        if (frame == 1 and self.K == 2 and self.R == 1 and not self.normalized
                and self.leakage == 0 and plant_s.h.shape[:2] == (2, 2)):
            kernels.fx2_sample_loop(self.W, self.xb, self.fb, self.pos, self.S_hat, self.mu,
                                    self.decentralized, self.adaptive, plant_s.h, plant_s.buf,
                                    plant_s.pos, x, d, eta, u, e)
            return
        kernels.fx_closed_loop(*self._lms_args(), plant_s.h, plant_s.buf, plant_s.pos, x, d,
                               eta, frame, u, e)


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
    default_mu = 0.12  # see DCFxLMS; a third of the Fig. 5 step (half diverges on car, frame 32)


class Wiener(LinearFx):
    """Oracle bound: the optimal causal FIR controller of length L from the true paths and
    the reference autocorrelation; fixed, no adaptation."""

    name = 'wiener'
    order = 9
    adaptive = False
    needs_input_stats = True

    def _initial_weights(self):
        from .wiener import wiener_solution

        if getattr(self, 'solution', None) is None:
            if self.ctx.rxx is None:
                raise ControllerError('wiener needs the reference autocorrelation (ctx.rxx)')
            self.solution = wiener_solution(self.ctx.paths, self.ctx.rxx, self.cfg.L)
        self.W[...] = self.solution.W
