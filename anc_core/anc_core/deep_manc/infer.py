"""Streaming Deep MANC inference (torch, float32, no gradients): frame by frame.

``DeepMANCInference(tensors, config)`` rebuilds the network from a checkpoint's tensors
and config; ``__call__(x (R, N)) -> u (K, N)`` keeps the convolution histories and the
LSTM states between calls, so any framing gives the samples of one whole-signal pass up to
float32 rounding.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from .model import DeepMANC, DeepMANCConfig


def config_from_dict(config: dict) -> DeepMANCConfig:
    names = {f.name for f in dataclasses.fields(DeepMANCConfig)}
    unknown = sorted(set(config) - names)
    if unknown:
        raise ValueError(f'unknown Deep MANC config fields {unknown}')
    return DeepMANCConfig(**config)


class DeepMANCInference:
    """Streaming Deep MANC: ``__call__(x (R, N)) -> u (K, N)``."""

    def __init__(self, tensors: dict[str, np.ndarray], config: dict):
        self.cfg = config_from_dict(config)
        self.model = DeepMANC(self.cfg)
        want = self.model.state_dict()
        missing = sorted(set(want) - set(tensors))
        extra = sorted(set(tensors) - set(want))
        if missing or extra:
            raise ValueError(f'tensors do not fit the config: missing {missing}, '
                             f'unexpected {extra}')
        sd = {}
        for k, ref in want.items():
            arr = np.asarray(tensors[k], dtype=np.float32)
            if tuple(arr.shape) != tuple(ref.shape):
                raise ValueError(f'tensor {k} has shape {arr.shape}, config says '
                                 f'{tuple(ref.shape)}')
            if not np.all(np.isfinite(arr)):
                raise ValueError(f'tensor {k} contains NaN or Inf')
            sd[k] = torch.from_numpy(arr.copy())
        self.model.load_state_dict(sd)
        self.model.eval()
        self.K, self.R = self.cfg.K, self.cfg.R
        self.reset()

    def set_level(self, reference_rms: float):
        """Scale the network's input and output for a reference of this RMS (it was trained
        for a unit-variance reference; the drives scale with the reference)."""
        if not np.isfinite(reference_rms) or reference_rms <= 0:
            raise ValueError(f'reference_rms must be a finite number > 0, got '
                             f'{reference_rms!r}')
        self.model.cfg = dataclasses.replace(self.cfg, x_scale=self.cfg.x_scale * reference_rms,
                                             u_scale=self.cfg.u_scale * reference_rms)

    def reset(self):
        self.st = self.model.zero_state(1)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        xt = torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))[None]  # (1, R, N)
        with torch.no_grad():
            u, self.st = self.model(xt, self.st)  # (1, K, N)
        return u[0].double().numpy()

    def state(self) -> dict[str, np.ndarray]:
        return {k: v.numpy().copy() for k, v in self.st.items()}

    def load_state(self, st: dict[str, np.ndarray]):
        ref = self.model.zero_state(1)
        for k, v in ref.items():
            if k not in st or tuple(np.shape(st[k])) != tuple(v.shape):
                raise ValueError(f'Deep MANC state {k!r} missing or of the wrong shape')
        self.st = {k: torch.from_numpy(np.asarray(st[k], dtype=np.float32).copy())
                   for k in ref}

    def macs_per_sample(self) -> int:
        return self.cfg.macs_per_sample()

    def n_parameters(self) -> int:
        return int(sum(p.numel() for p in self.model.parameters()))


def load(model_dir, ps=None, allow_mismatch: bool = False) -> DeepMANCInference:
    """Rebuild Deep MANC from ``model_dir``; refuses a checkpoint of another path set."""
    from .. import checkpoint

    tensors, meta = checkpoint.load_raw(model_dir, name='deep_manc')
    checkpoint.check_paths(meta, ps, allow_mismatch, str(model_dir))
    try:
        return DeepMANCInference(tensors, meta['config'])
    except (KeyError, TypeError, ValueError) as exc:
        raise checkpoint.CheckpointError(f'{model_dir}: inconsistent Deep MANC checkpoint '
                                         f'({exc})') from None
