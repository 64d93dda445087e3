"""Training of DecNet (Fig. 3, Eq. (15)) with torch on the CPU, and the first-use cache.

Random inputs y_w (white and band-limited, random levels over -20..+10 dB of the plant's
disturbance level, sometimes one channel only so that crosstalk is learnt) go through
DecNet and then through the known secondary paths S (a fixed convolution inside the
graph); the loss is the mean squared difference between the microphone signals and the
inputs delayed by tau, normalized per sequence by the target power (so every level
counts). Adam, learning rate halved on plateaus, early stop when the validation loss has
not improved by 0.05 dB for ``patience`` epochs; the best weights are kept.

Through a nonlinear loudspeaker (``curve``, the session's curve at a unit reference:
:func:`.config.unit_curve`) the microphones hear S * f(DecNet(y_w)), f the curve in torch
(:mod:`.speaker`), and the inputs lie within :data:`.config.CURVE_LEVEL_DB` of the
network's level (the session's, where the drive is the curve's u_ref to first order), so
that the sigmoid layer learns the inverse of the saturation at the levels it will play.
"""

from __future__ import annotations

import dataclasses
import pathlib

import numpy as np
import torch
from scipy import signal

from .. import checkpoint
from ..cache import cache_dir
from ..fitting import fit, tensors_of
from ..paths import PathSet
from . import speaker
from .config import (  # noqa: F401  (re-exported: the torch-free part)
    CURVE_LEVEL_DB,
    TrainConfig,
    cache_key,
    cached_model_dir,
    check_tau,
    config_dict,
    default_config,
    default_tau,
    primary_delay,
    unit_curve,
)
from .infer import DecNetInference
from .model import DecNet, DecNetConfig, secondary_conv


def random_inputs(rng: np.random.Generator, B: int, K: int, T: int, fs: int, scale: float,
                  level_db=(-20.0, 10.0)) -> np.ndarray:
    """(B, K, T) training inputs: white or band-limited, random level, sometimes 1 channel."""
    pad = 256
    x = rng.standard_normal((B, K, T + pad))
    for b in range(B):
        for k in range(K):
            if rng.random() < 0.5:
                lo = rng.uniform(20.0, 0.2 * fs)
                hi = min(lo * rng.uniform(1.5, 8.0), 0.45 * fs)
                sos = signal.butter(4, [lo, hi], btype='bandpass', fs=fs, output='sos')
                x[b, k] = signal.sosfilt(sos, x[b, k])
    x = x[..., pad:]
    x /= x.std(axis=-1, keepdims=True)
    x *= scale * 10 ** (rng.uniform(*level_db, size=(B, K, 1)) / 20)
    solo = rng.random(B) < 1 / 3
    for b in np.nonzero(solo)[0]:
        keep = rng.integers(K)
        x[b, np.arange(K) != keep] = 0.0
    return x.astype(np.float32)


def _loss(model: DecNet, S: torch.Tensor, y_w: torch.Tensor, warm: int,
          u: torch.Tensor | None = None, curve=None) -> torch.Tensor:
    """The loss of Eq. (15) on one secondary-path set; ``u``: ``model(y_w)`` when it is
    already computed (one forward pass serves every set of a robust training); ``curve``:
    the loudspeakers play f(u) (None: u)."""
    tau = model.cfg.tau
    u = model(y_w) if u is None else u
    y = secondary_conv(u if curve is None else speaker.curve(u, curve), S)
    if model.cfg.target == 'crosstalk':  # z^-tau diag(s_kk) * y_w: each its own direct path
        y_w = secondary_conv(y_w, S * torch.eye(S.shape[0], dtype=S.dtype)[:, :, None])
    elif model.cfg.target in ('allpass', 'equalize'):  # diag(a_kk) / diag(q_kk): see inverse
        y_w = secondary_conv(y_w, _direct_diag(S, model.cfg.target))
    target = torch.nn.functional.pad(y_w, (tau, 0))[..., :y_w.shape[-1]]
    err = (y - target)[..., warm:]
    tp = (target[..., warm:] ** 2).mean(dim=(1, 2)).clamp_min(1e-20)
    return ((err ** 2).mean(dim=(1, 2)) / tp).mean()


_DIRECT: dict = {}


def _direct_diag(S: torch.Tensor, target: str) -> torch.Tensor:
    """diag(t_kk) (K, K, Ls): what the target leaves of S's direct paths
    (:func:`anc_core.inverse.direct_target`: the all-pass or the equalized parts), per set
    (cached)."""
    key = (S.data_ptr(), tuple(S.shape), target)
    if key not in _DIRECT:
        from ..inverse import direct_target
        Sn = S.detach().cpu().numpy().astype(np.float64)
        A = np.zeros_like(Sn)
        for k in range(Sn.shape[0]):
            A[k, k] = direct_target(Sn[k, k], target)
        _DIRECT[key] = torch.tensor(A, dtype=S.dtype)
    return _DIRECT[key]


def linearized_init(model: DecNet, S: np.ndarray, eps: float = 0.05, seed: int = 0):
    """Start DecNet in its near-linear regime at the least-squares linear inverse.

    With W1_ij = eps V_ij (unit-norm random rows), b1 = 0, the sigmoids work around 0.5
    with slope 1/4, so u_i ~ sum_j (1/4) (W2_ij^T W1_ij) y_wj; W2_ij is the minimum-norm
    solution making that linear part equal the D-tap least-squares inverse G_ij of S, and
    b2 cancels the 0.5 offsets. Training then proceeds as the paper describes.
    """
    from ..inverse import ls_inverse

    cfg = model.cfg
    K, D, H = cfg.K, cfg.D, cfg.H
    G = ls_inverse(S, D, cfg.tau, cfg.target)  # (K, K, D): G[i, j, m] multiplies y_wj(n - m)
    rng = np.random.default_rng(seed)
    V = rng.standard_normal((K, K, H, D))
    V /= np.linalg.norm(V, axis=-1, keepdims=True)
    W2 = np.zeros((K, K, H))
    for i in range(K):
        for j in range(K):
            W2[i, j] = np.linalg.lstsq((eps / 4) * V[i, j].T, G[i, j], rcond=None)[0]
    with torch.no_grad():
        model.W1.copy_(torch.from_numpy(eps * V))
        model.b1.zero_()
        model.W2.copy_(torch.from_numpy(W2))
        model.b2.copy_(torch.from_numpy(-0.5 * W2.sum(axis=-1)))


def check_sets(ps: PathSet, also) -> list[PathSet]:
    """The training sets of a robust DecNet: the same fs, K and secondary length."""
    sets = [ps, *also]
    for o in sets[1:]:
        if (o.fs, o.K, o.Ls) != (ps.fs, ps.K, ps.Ls):
            raise ValueError(f'path set {o.name!r} (fs {o.fs}, K {o.K}, Ls {o.Ls}) cannot '
                             f'be trained with {ps.name!r} (fs {ps.fs}, K {ps.K}, Ls {ps.Ls})')
    return sets


def train(ps: PathSet, cfg: DecNetConfig, tc: TrainConfig = TrainConfig(),  # noqa: B008
          progress: bool = True, init: str = 'linear',
          also: tuple = (), warm_from: str | None = None,
          curve=None) -> tuple[DecNet, dict]:
    """Train DecNet on ``ps``; ``init`` 'linear' (see :func:`linearized_init`) or 'random'.

    ``also``: more secondary-path sets (robust training, e.g. head positions): every step's
    loss is the mean over all sets of the same loss, with the same target.
    ``warm_from``: a checkpoint directory of the same config (the network in use before
    the paths changed): training starts from its weights when they decouple ``ps`` better
    than the linear initialization does (both measured on the validation batch), else
    from the linear one; ``info['init']`` says which.
    ``curve``: train through this loudspeaker curve (a :func:`.config.unit_curve`; None or
    linear: the linear training, bit for bit as without it), at the levels of
    :data:`.config.CURVE_LEVEL_DB`."""
    curve = None if curve is None or curve.linear else curve
    level_db = tc.level_db if curve is None else CURVE_LEVEL_DB
    sets = check_sets(ps, also)
    for o in sets:
        check_tau(o, cfg.tau, cfg.target)
    torch.manual_seed(tc.seed)
    rng = np.random.default_rng(tc.seed)
    model = DecNet(cfg)
    if init == 'linear':
        linearized_init(model, [o.secondary for o in sets] if also else ps.secondary,
                        seed=tc.seed)
    elif init != 'random':
        raise ValueError(f"init must be 'linear' or 'random', got {init!r}")
    Ss = [torch.tensor(o.secondary, dtype=torch.float32) for o in sets]
    warm = cfg.D + ps.Ls + cfg.tau
    val = torch.from_numpy(random_inputs(np.random.default_rng(tc.seed + 10_000), 32, cfg.K,
                                         tc.T, cfg.fs, cfg.scale, level_db))

    def loss_over_sets(batch):
        u = model(batch)
        return sum(_loss(model, S, batch, warm, u, curve) for S in Ss) / len(Ss)

    if warm_from is not None:
        init = _warm_start(model, warm_from, lambda: float(loss_over_sets(val)), init)

    def step_loss():
        return loss_over_sets(torch.from_numpy(random_inputs(
            rng, tc.batch, cfg.K, tc.T, cfg.fs, cfg.scale, level_db)))

    fitted = fit(model, step_loss, lambda: loss_over_sets(val), lr=tc.lr,
                 epochs=tc.epochs, steps_per_epoch=tc.steps_per_epoch, patience=tc.patience,
                 desc='DecNet training' + (f' over {len(sets)} sets' if also else ''),
                 progress=progress)
    model.release_memory()  # the hidden units kept between steps
    info = {**fitted, 'init': init, 'train_config': dataclasses.asdict(tc)}
    if curve is not None:
        info['loudspeaker'] = {'absolute_spec': curve.absolute_spec(), **curve.summary(),
                               'level_db': list(level_db)}
    return model, info


def _warm_start(model: DecNet, model_dir: str, val_loss, init: str) -> str:
    """Load the weights of ``model_dir`` into ``model`` if they give a lower validation
    loss than its current (initialized) weights; returns the init used."""
    tensors, meta = checkpoint.load_raw(model_dir)
    if meta.get('config') != config_dict(model.cfg):
        return init  # another architecture or tau: nothing to start from
    with torch.no_grad():
        before = {k: t.detach().clone() for k, t in model.state_dict().items()}
        loss_init = val_loss()
        model.load_state_dict({k: torch.from_numpy(np.asarray(v)) for k, v in
                               tensors.items()})
        if val_loss() < loss_init:
            return f'warm ({pathlib.Path(model_dir).name})'
        model.load_state_dict(before)
    return init


def trained_curve(meta: dict):
    """The loudspeaker curve a checkpoint's network was trained through (its
    ``loudspeaker`` record, a :func:`.config.unit_curve`); None: the linear plant."""
    from .. import loudspeaker as speakers

    rec = meta.get('loudspeaker')
    return speakers.parse(rec['absolute_spec']) if rec else None


def save(model: DecNet, info: dict, ps: PathSet, out, also: tuple = ()) -> pathlib.Path:
    """The checkpoint, with the decoupling measured on the plant trained for: through the
    loudspeaker curve of ``info['loudspeaker']`` (a training through one) at the network's
    level (the session's), then also without it and at the ends of the training levels."""
    from .. import decoupling
    from .report import decoupling_report

    curve = trained_curve(info)
    net = DecNetInference(tensors_of(model), config_dict(model.cfg))
    plant = decoupling.decoupled_plant(net, ps, curve=curve)
    summ = decoupling.summary(plant)
    meta = {'config': config_dict(model.cfg), 'paths_name': ps.name,
            'paths_sha256': ps.digest(), 'fs': ps.fs, **info,
            'decoupling_db': decoupling_report(net, ps, curve=curve),
            'decoupled_plant': {**summ, **decoupling.curves(plant)}}
    # the decoupled plant as an FIR, G = S * (DecNet's linear response): what an update
    # through G adapts on (controllers.decoupled), measured here at every (re)training
    from .. import structure
    meta['decoupled_fir'] = structure.decoupled_fir(
        ps.secondary, structure.decoupler_fir(net, ps.K)).tolist()
    if curve is not None:
        meta['decoupling_db_without_curve'] = decoupling_report(net, ps)
        meta['decoupling_db_by_level'] = {
            f'{db:+g} dB': decoupling_report(net, ps, level=net.scale * 10 ** (db / 20),
                                             curve=curve)
            for db in CURVE_LEVEL_DB}
    if also:  # robust training: every set's hash (each loads without an override)
        meta['trained_on'] = [{'name': o.name, 'sha256': o.digest(),
                               'decoupling_db': decoupling_report(net, o, curve=curve)}
                              for o in (ps, *also)]
    out = checkpoint.save(out, tensors_of(model), meta)
    through = '' if curve is None else f' through {curve.spec()}'
    decoupling.plot(plant, out / 'decoupling.png', summ['band_hz'],
                    f'S * DecNet on {ps.name!r}{through} against z^-{model.cfg.tau}')
    return out


def ensure(ps: PathSet, cfg: DecNetConfig | None = None,
           tc: TrainConfig = TrainConfig(),  # noqa: B008  (frozen)
           root: pathlib.Path | None = None, progress: bool = True,
           warm_from: str | None = None, curve=None) -> pathlib.Path:
    """The cached model for (ps, cfg, tc) (and the warm start, and the loudspeaker curve
    trained through, a :func:`.config.unit_curve`, when given); trained deterministically
    on first use."""
    cfg = cfg or default_config(ps)
    root = pathlib.Path(root) if root is not None else cache_dir()

    def build(tmp):
        model, info = train(ps, cfg, tc, progress=progress, warm_from=warm_from, curve=curve)
        save(model, info, ps, tmp)

    key = cache_key(ps, cfg, tc, warm_from, curve)
    through = '' if curve is None or curve.linear else f' through {curve.spec()}'
    return checkpoint.cached(root / key, 'decnet', build,
                             f'anc: training DecNet for path set {ps.name!r}{through}'
                             if progress else '')
