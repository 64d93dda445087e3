"""DecNet's configuration, its training configuration and the first-use cache key, without
torch: a controller whose DecNet is cached loads it (numpy) without importing torch."""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib

import numpy as np

from .. import fields
from ..cache import cache_dir, holds_model, model_key
from ..paths import PathSet

TARGETS = ('delay', 'crosstalk', 'allpass', 'equalize')


def config_dict(cfg) -> dict:
    """A DecNet config as its checkpoints and cache keys hold it: the paper's target
    ('delay') is left out, so that the models trained before targets existed keep their
    keys and their warm starts."""
    d = dataclasses.asdict(cfg)
    if d.get('target') == 'delay':
        del d['target']
    return d


@dataclasses.dataclass(frozen=True)
class DecNetConfig:
    K: int = 2
    D: int = 32
    H: int = 512
    tau: int = 8
    fs: int = 2000
    scale: float = 1.0
    # what S * DecNet is trained to equal: 'delay', z^-tau I (the paper's), or 'crosstalk',
    # z^-tau diag(s_kk) (only the crosstalk removed; see anc_core.structure), 'allpass',
    # z^-tau diag(a_kk) (a_kk the all-pass part of s_kk: anc_core.inverse.allpass_part), or
    # 'equalize', z^-tau diag(q_kk) (q_kk s_kk's magnitude flattened down to a floor:
    # anc_core.inverse.equalized_part)
    target: str = 'delay'

    def __post_init__(self):
        fields.one_of(self, 'target', TARGETS, 'DecNet ')
        fields.positive_ints(self, ('K', 'D', 'H', 'fs'), 'DecNet ')
        fields.int_at_least(self, 'tau', 0, 'DecNet ')
        fields.above(self, ('scale',), what='DecNet ')

    def macs_per_sample(self) -> int:
        """Multiply-accumulates per output sample (hidden layer, sigmoid, output layer)."""
        K, D, H = self.K, self.D, self.H
        return K * K * (D * H + H + H)


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    epochs: int = 30
    steps_per_epoch: int = 20
    batch: int = 16
    T: int = 256
    lr: float = 3e-5
    patience: int = 4
    seed: int = 0
    level_db: tuple = (-20.0, 10.0)

    def __post_init__(self):
        fields.at_least(self, ('epochs',), 0)  # 0: the initialization, validated, untrained
        fields.above(self, ('steps_per_epoch', 'batch', 'T', 'patience'), say='positive')


# A retraining in service (a warm start from the network in use, after the paths changed)
# stops after 2 epochs without improvement, not 4: on every set here training moves the
# validation loss by less than 0.1 dB from its start (see docs/models.md), so the patience
# epochs are what a retraining costs, and the cabin waits for it.
RETRAIN_PATIENCE = 2


# The most epochs of a first-use training or a retraining (default: the training's own
# 30). 0 keeps the initialization (the linear one, or a warm start that decouples better)
# untrained. The test suite sets 0: its DecNets are the linear initialization that
# training does not improve on here (see RETRAIN_PATIENCE), at a fraction of the cost.
# The cap is part of the cache key.
EPOCHS_ENV = 'ANC_DECNET_EPOCHS'


def train_config(warm_from: str | None = None) -> TrainConfig:
    """The training configuration of a first-use training (``warm_from`` None) or of a
    retraining in service (at most ``$ANC_DECNET_EPOCHS`` epochs, when it is set)."""
    tc = TrainConfig() if warm_from is None else TrainConfig(patience=RETRAIN_PATIENCE)
    cap = os.environ.get(EPOCHS_ENV, '').strip()
    if cap:
        n = int(cap) if cap.isdigit() else -1
        if n < 0:
            raise ValueError(f'{EPOCHS_ENV} must be a whole number of epochs >= 0, got '
                             f'{cap!r}')
        tc = dataclasses.replace(tc, epochs=min(tc.epochs, n))
    return tc


def primary_delay(ps: PathSet) -> int:
    """The earliest primary direct-path delay (samples) of the set."""
    return int(ps.direct_delays()['primary'].min())


def default_tau(ps: PathSet) -> int:
    return max(primary_delay(ps) - 1, 0)


def check_tau(ps: PathSet, tau: int, target: str = 'delay'):
    """tau below the primary delay; with the delay target, at least the direct secondary
    paths' delay (a causal inverse to z^-tau needs it; the crosstalk target keeps s_kk)."""
    pd = primary_delay(ps)
    if tau >= pd:
        raise ValueError(f'tau ({tau}) must be less than the primary direct-path delay '
                         f'({pd} samples) of path set {ps.name!r}, or the controller is '
                         f'not causal')
    sd = int(np.max(np.diagonal(ps.direct_delays()['secondary'])))
    if target == 'delay' and sd > tau:
        raise ValueError(f'DecNet cannot decouple {ps.name!r} to a delay of tau ({tau}): its '
                         f'secondary paths s_kk take up to {sd} samples (tau is bounded by '
                         f'the primary delay, {pd} samples)')


def default_config(ps: PathSet, **overrides) -> DecNetConfig:
    scale = float(np.sqrt(np.mean(np.sum(ps.primary ** 2, axis=(1, 2)))))
    kw = dict(K=ps.K, D=32, H=512, tau=default_tau(ps), fs=ps.fs, scale=scale)
    kw.update({k: v for k, v in overrides.items() if v is not None})
    cfg = DecNetConfig(**kw)
    if cfg.K != ps.K or cfg.fs != ps.fs:
        raise ValueError(f'DecNet K/fs ({cfg.K}, {cfg.fs}) do not match the path set '
                         f'({ps.K}, {ps.fs})')
    check_tau(ps, cfg.tau, cfg.target)
    return cfg


# Training through a nonlinear loudspeaker: the input levels, dB about the network's
# nominal level ``scale`` (a unit reference's disturbance level, where the drive is the
# u_ref of the curve to first order; on ``room`` white inputs there drive at 1.2 dB above
# it). Around the session's level, not over the linear training's -20..+10 dB: the inverse
# of a saturation differs with the level, and a network trained 20 dB below the knee has
# nothing to learn there.
CURVE_LEVEL_DB = (-10.0, 6.0)


def unit_curve(ls, reference_level: float = 1.0):
    """The curve as a network trained for a unit reference sees it: see
    :func:`anc_core.loudspeaker.unit_curve`."""
    from .. import loudspeaker

    return loudspeaker.unit_curve(ls, reference_level)


def curve_key(curve) -> dict | None:
    """What a model trained through ``curve`` (a :func:`unit_curve`) adds to its key."""
    if curve is None or curve.linear:
        return None
    return {'loudspeaker': curve.absolute_spec(), 'level_db': list(CURVE_LEVEL_DB)}


def cache_key(ps: PathSet, cfg: DecNetConfig, tc: TrainConfig,
              warm_from: str | None = None, curve=None) -> str:
    """``curve``: the loudspeaker curve trained through (:func:`unit_curve`); None or
    linear: the linear training, whose key is what it always was."""
    parts = [config_dict(cfg), dataclasses.asdict(tc)]
    if warm_from is not None:  # a warm start: the starting weights are part of the model
        parts.append(_weights_id(warm_from))
    if curve_key(curve) is not None:
        parts.append(curve_key(curve))
    return model_key('decnet', ps, parts)


def _weights_id(model_dir: str) -> str:
    """The identity of a checkpoint's weights (its recorded SHA-256, else its path)."""
    try:
        meta = json.loads((pathlib.Path(model_dir) / 'decnet.json').read_text())
        return str(meta.get('tensors_sha256') or pathlib.Path(model_dir).resolve())
    except (OSError, ValueError):
        return str(pathlib.Path(model_dir).resolve())


def cached_model_dir(ps: PathSet, cfg: DecNetConfig | None = None,
                     tc: TrainConfig | None = None,
                     root: pathlib.Path | None = None,
                     warm_from: str | None = None, curve=None) -> pathlib.Path | None:
    """The first-use cache's model directory for (ps, cfg, tc) (trained through ``curve``,
    a :func:`unit_curve`, when given) if it holds a model (``tc`` None: the first-use
    training's, :func:`train_config`)."""
    cfg = cfg or default_config(ps)
    tc = tc or train_config(warm_from)
    d = (pathlib.Path(root) if root is not None else cache_dir()) / cache_key(ps, cfg, tc,
                                                                              warm_from, curve)
    return d if holds_model(d, 'decnet') else None
