"""``deep_manc``: the fixed-coefficient Deep MANC controller [31], no adaptation.

u = DeepMANC(x): a causal time-domain convolutional recurrent network (see
:mod:`anc_core.deep_manc.model`) trained offline on the known primary and secondary paths
for one noise type (car noise by default, the noise of Fig. 6). The error signal is not
used at run time, so the controller cannot follow a change of the paths. Torch is imported
only when the controller is built.
"""

from __future__ import annotations

import numpy as np

from .base import Controller, ControllerError, reference_level


class DeepMANCController(Controller):
    """Deep MANC [31]: u(n) = CRN(x(..n)), fixed weights."""

    name = 'deep_manc'
    order = 3.5  # between inverse_fxlms (3) and decnet_lms (4), the paper's order
    default_mu = 0.0  # not adaptive (Fig. 5's tuning skips it)

    @staticmethod
    def _curve(loudspeaker, reference_rms):
        """The curve the network trains through (a unit reference's; None: linear or
        unknown to the controller)."""
        from .. import loudspeaker as speakers
        return speakers.unit_curve(loudspeaker, reference_level(reference_rms))

    @classmethod
    def needs_training(cls, cfg, ps, loudspeaker=None, reference_rms=None) -> bool:
        if cfg.model_dir is not None:
            return False
        from ..cache import cache_dir, holds_model
        from ..deep_manc import train
        return not holds_model(cache_dir() / train.cache_key(
            ps, train.default_config(ps), train.TrainConfig(), train.DEFAULT_NOISE,
            cls._curve(loudspeaker, reference_rms)), 'deep_manc')

    @classmethod
    def prepare(cls, cfg, ps, loudspeaker=None, reference_rms=None) -> None:
        if cls.needs_training(cfg, ps, loudspeaker, reference_rms):
            from ..deep_manc import train
            train.ensure(ps, curve=cls._curve(loudspeaker, reference_rms))

    def __init__(self, cfg, ctx):
        from .. import checkpoint
        from ..deep_manc import infer, train

        ps = ctx.paths
        if cfg.model_dir is None:
            model_dir = train.ensure(ps, curve=self._curve(ctx.loudspeaker,
                                                           ctx.reference_rms))
        else:
            model_dir = cfg.model_dir
        try:
            self.net = infer.load(model_dir, ps, allow_mismatch=cfg.allow_model_mismatch)
        except checkpoint.CheckpointError as exc:
            raise ControllerError(str(exc)) from None
        if (self.net.K, self.net.R) != (ps.K, ps.R):
            raise ControllerError(f'Deep MANC has K = {self.net.K}, R = {self.net.R}; path '
                                  f'set has K = {ps.K}, R = {ps.R}')
        self.model_dir = str(model_dir)
        self.net.set_level(reference_level(ctx.reference_rms))
        super().__init__(cfg, ctx)
        self.mu = 0.0  # fixed coefficients whatever mu was asked for

    def reset(self):
        super().reset()
        self.net.reset()

    def _drive(self, x):
        return self.net(x)

    def _adapt(self, e):
        pass  # fixed coefficients: the error is not used

    def _skip(self, n):
        pass  # the drive already advanced the state

    def state(self) -> dict[str, np.ndarray]:
        return self.net.state()

    def load_state(self, st: dict[str, np.ndarray]):
        try:
            self.net.load_state(st)
        except ValueError as exc:
            raise ControllerError(str(exc)) from None

    def macs_per_sample(self) -> int:
        return self.net.macs_per_sample()

    # The engine's fast path: u does not depend on e, so it is one batched pass over the
    # whole reference (in blocks, with the streaming state), then the plant as in the
    # frame loop: e = (d + S * u) + eta.
    def can_fuse(self, frame: int) -> bool:
        return True

    def closed_loop(self, plant_s, x, d, eta, frame, u, e, block: int = 1 << 16):
        n = x.shape[1]
        for a in range(0, n, block):
            sl = slice(a, min(a + block, n))
            u[:, sl] = self.net(x[:, sl])
            e[:, sl] = (d[:, sl] + plant_s(u[:, sl])) + eta[:, sl]
