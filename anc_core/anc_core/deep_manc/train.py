"""Training of Deep MANC with torch on the CPU, and the first-use cache.

The reference x of the chosen noise kind (one long training signal and a separate
validation signal, each from its own seed) goes through the known primary paths (d = P * x,
precomputed) and, through the network and the known secondary paths, gives the error
e = d + S * DeepMANC(x) inside the graph. The loss is the summed error power at the K
microphones over the summed disturbance power (so its dB value is minus the noise
reduction), on random crops that start from the network's zero state; the first ``ctx``
samples of each crop only warm the convolutions and the LSTM up. Adam, learning rate halved
on plateaus, early stop when the validation loss has not improved by 0.05 dB for
``patience`` epochs; the best weights are kept. No adaptation at run time.

Through a nonlinear loudspeaker (``curve``, the session's curve at a unit reference:
:func:`anc_core.loudspeaker.unit_curve`) the error is e = d + S * f(DeepMANC(x)), f the
curve in torch (:mod:`anc_core.decnet.speaker`): the network learns to drive the
saturating loudspeakers (at the unit reference level it is trained at and set to).
"""

from __future__ import annotations

import dataclasses
import pathlib

import numpy as np
import torch

from .. import checkpoint, fields, noise
from ..cache import cache_dir, model_key
from ..decnet import speaker
from ..fitting import fit, tensors_of
from ..paths import PathSet
from ..plant import StreamingFIR
from .model import DeepMANC, DeepMANCConfig, secondary_conv

NAME = 'deep_manc'
DEFAULT_NOISE = 'car'  # Fig. 6's noise; the paper trains Deep MANC on the noise type


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    epochs: int = 100
    steps_per_epoch: int = 10
    batch: int = 16
    T: int = 512  # samples of each crop that enter the loss
    ctx: int = 256  # warm-up samples before them (>= the receptive field)
    lr: float = 3e-3
    patience: int = 8
    seed: int = 0
    train_seconds: float = 120.0
    val_seconds: float = 20.0
    val_batch: int = 16

    def __post_init__(self):
        fields.above(self, ('epochs', 'steps_per_epoch', 'batch', 'T', 'patience',
                            'val_batch'), say='positive')
        if self.ctx < 0 or not self.lr > 0:
            raise ValueError(f'ctx must be >= 0 and lr > 0, got {self.ctx!r}, {self.lr!r}')
        if not self.train_seconds > 0 or not self.val_seconds > 0:
            raise ValueError('train_seconds and val_seconds must be > 0')


# A few seconds of training for the smoke runs of the experiments (``--quick``).
QUICK = TrainConfig(epochs=4, train_seconds=10.0, val_seconds=2.0)


def default_config(ps: PathSet, **overrides) -> DeepMANCConfig:
    u_scale = float(np.sqrt(np.mean(np.sum(ps.primary ** 2, axis=(1, 2)))))
    kw = dict(K=ps.K, R=ps.R, fs=ps.fs, u_scale=u_scale)
    kw.update({k: v for k, v in overrides.items() if v is not None})
    cfg = DeepMANCConfig(**kw)
    if (cfg.K, cfg.R, cfg.fs) != (ps.K, ps.R, ps.fs):
        raise ValueError(f'Deep MANC K/R/fs ({cfg.K}, {cfg.R}, {cfg.fs}) do not match the '
                         f'path set ({ps.K}, {ps.R}, {ps.fs})')
    return cfg


def signals(ps: PathSet, noise_kind: str, seconds: float, seed: int):
    """(x (R, n), d (K, n)) float32 for training: reference and disturbance P * x."""
    n = int(round(seconds * ps.fs))
    x = noise.make(noise_kind, n, ps.fs, np.random.default_rng(seed), R=ps.R)
    d = StreamingFIR(ps.primary)(x)
    return x.astype(np.float32), d.astype(np.float32)


def crops(x: np.ndarray, d: np.ndarray, starts: np.ndarray, length: int):
    """Batches of crops: (B, R, length), (B, K, length) tensors."""
    xb = np.stack([x[:, a:a + length] for a in starts])
    db = np.stack([d[:, a:a + length] for a in starts])
    return torch.from_numpy(xb), torch.from_numpy(db)


def loss_fn(model: DeepMANC, S: torch.Tensor, x: torch.Tensor, d: torch.Tensor,
            ctx: int, curve=None) -> torch.Tensor:
    """Summed error power over summed disturbance power, per crop, averaged; the
    loudspeakers play ``curve`` (None: u)."""
    u, _ = model(x)  # (B, K, T)
    e = (d + secondary_conv(speaker.curve(u, curve), S))[..., ctx:]  # (B, K, T - ctx)
    dp = (d[..., ctx:] ** 2).sum(dim=(1, 2)).clamp_min(1e-20)
    return ((e ** 2).sum(dim=(1, 2)) / dp).mean()


def error_signal(model: DeepMANC, ps: PathSet, x: np.ndarray, d: np.ndarray,
                 curve=None) -> np.ndarray:
    """e = d + S * f(u) of the whole signal from the zero state (numpy, float64)."""
    with torch.no_grad():
        u, _ = model(torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))[None])
    u = u[0].double().numpy()
    if curve is not None and not curve.linear:
        u = curve.apply(u)
    return d + StreamingFIR(ps.secondary)(u)


def nr_db(d: np.ndarray, e: np.ndarray, skip: int = 0) -> list[float]:
    num = np.mean(d[:, skip:].astype(np.float64) ** 2, axis=1)
    den = np.mean(e[:, skip:].astype(np.float64) ** 2, axis=1)
    return [round(float(v), 2) for v in 10 * np.log10(num / np.maximum(den, 1e-30))]


def train(ps: PathSet, cfg: DeepMANCConfig, tc: TrainConfig = TrainConfig(),
          noise_kind: str = DEFAULT_NOISE, progress: bool = True,
          curve=None) -> tuple[DeepMANC, dict]:
    """Train Deep MANC on ``ps`` for reference noise ``noise_kind``, through the
    loudspeaker ``curve`` (a unit reference's; None or linear: the linear plant, bit for
    bit as without it)."""
    curve = None if curve is None or curve.linear else curve
    torch.manual_seed(tc.seed)
    rng = np.random.default_rng(tc.seed)
    model = DeepMANC(cfg)
    S = torch.tensor(ps.secondary, dtype=torch.float32)
    length = tc.ctx + tc.T
    x_tr, d_tr = signals(ps, noise_kind, tc.train_seconds, tc.seed)
    x_va, d_va = signals(ps, noise_kind, tc.val_seconds, tc.seed + 10_000)
    if x_tr.shape[1] <= length or x_va.shape[1] <= length:
        raise ValueError(f'training signals ({tc.train_seconds} s, {tc.val_seconds} s) '
                         f'are shorter than one crop ({length} samples)')
    vstarts = np.random.default_rng(tc.seed + 20_000).integers(
        0, x_va.shape[1] - length, tc.val_batch)
    val = crops(x_va, d_va, vstarts, length)
    def step_loss():
        starts = rng.integers(0, x_tr.shape[1] - length, tc.batch)
        return loss_fn(model, S, *crops(x_tr, d_tr, starts, length), tc.ctx, curve)

    fitted = fit(model, step_loss, lambda: loss_fn(model, S, *val, tc.ctx, curve), lr=tc.lr,
                 epochs=tc.epochs, steps_per_epoch=tc.steps_per_epoch, patience=tc.patience,
                 desc='Deep MANC training', progress=progress, clip=1.0)
    model.eval()
    history, best, v0 = fitted['curve'], fitted['best_val_db'], fitted['init_val_db']
    train_s = fitted['train_seconds']
    e_va = error_signal(model, ps, x_va, d_va, curve)
    info = {'curve': history, 'best_val_db': round(float(best), 3),
            'init_val_db': round(float(v0), 3), 'epochs_run': len(history) - 1,
            'stopped_early': len(history) - 1 < tc.epochs, 'train_seconds': round(train_s, 1),
            'noise': noise_kind, 'train_config': dataclasses.asdict(tc),
            # NR of the whole validation signal, streamed from the zero state (after 0.5 s)
            'val_nr_db': nr_db(d_va, e_va, skip=ps.fs // 2),
            'parameters': n_parameters(model),
            'macs_per_sample': cfg.macs_per_sample(), 'latency_samples': 0,
            'receptive_field': cfg.receptive_field}
    if curve is not None:
        info['loudspeaker'] = {'absolute_spec': curve.absolute_spec(), **curve.summary()}
    return model, info


def n_parameters(model: torch.nn.Module) -> int:
    return int(sum(p.numel() for p in model.parameters()))


def save(model: DeepMANC, info: dict, ps: PathSet, out) -> pathlib.Path:
    meta = {'config': dataclasses.asdict(model.cfg), 'paths_name': ps.name,
            'paths_sha256': ps.digest(), 'fs': ps.fs, **info}
    return checkpoint.save(out, tensors_of(model), meta, name=NAME)


def cache_key(ps: PathSet, cfg: DeepMANCConfig, tc: TrainConfig, noise_kind: str,
              curve=None) -> str:
    """``curve``: the loudspeaker curve trained through; None or linear: the linear
    training's key, as it always was."""
    parts = [dataclasses.asdict(cfg), dataclasses.asdict(tc), noise_kind]
    if curve is not None and not curve.linear:
        parts.append({'loudspeaker': curve.absolute_spec()})
    return model_key(NAME, ps, parts, tag=noise_kind)


def ensure(ps: PathSet, cfg: DeepMANCConfig | None = None, tc: TrainConfig = TrainConfig(),
           noise_kind: str = DEFAULT_NOISE, root: pathlib.Path | None = None,
           progress: bool = True, curve=None) -> pathlib.Path:
    """The cached model for (ps, cfg, tc, noise, the loudspeaker curve trained through);
    trained deterministically on first use."""
    cfg = cfg or default_config(ps)
    root = pathlib.Path(root) if root is not None else cache_dir()

    def build(tmp):
        model, info = train(ps, cfg, tc, noise_kind, progress=progress, curve=curve)
        save(model, info, ps, tmp)

    through = '' if curve is None or curve.linear else f' through {curve.spec()}'
    return checkpoint.cached(root / cache_key(ps, cfg, tc, noise_kind, curve), NAME, build,
                             f'anc: training Deep MANC for path set {ps.name!r} on '
                             f'{noise_kind} noise{through}' if progress else '')
