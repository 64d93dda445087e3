"""DecNet (Sec. III-A): K x K fully connected sub-networks nn_ij.

nn_ij takes the last D samples of the LMS output y_wj, has one hidden layer of H sigmoid
units and one output; the drive of speaker i is u_i(n) = sum_j nn_ij(y_wj(n..n-D+1)).
Inputs are divided by ``scale`` and outputs multiplied by it, so that the sigmoids see
signals of order one whatever the plant's level.

Parameter layout (shared with the numpy inference in :mod:`.infer`):
  W1 (K, K, H, D): W1[i, j, h, m] multiplies y_wj(n - m)
  b1 (K, K, H), W2 (K, K, H), b2 (K, K)
"""

from __future__ import annotations

import torch
from torch import nn

from .config import DecNetConfig  # noqa: F401  (the model's config, torch-free)


class DecNet(nn.Module):
    def __init__(self, cfg: DecNetConfig):
        super().__init__()
        self.cfg = cfg
        K, D, H = cfg.K, cfg.D, cfg.H
        g = 1.0 / D ** 0.5
        self.W1 = nn.Parameter(torch.empty(K, K, H, D).uniform_(-g, g))
        self.b1 = nn.Parameter(torch.empty(K, K, H).uniform_(-g, g))
        self.W2 = nn.Parameter(torch.empty(K, K, H).uniform_(-1 / H ** 0.5, 1 / H ** 0.5))
        self.b2 = nn.Parameter(torch.zeros(K, K))

    def forward(self, y_w: torch.Tensor) -> torch.Tensor:
        """y_w (B, K, T) -> u (B, K, T), causal, zero history before the first sample."""
        D = self.cfg.D
        y = y_w / self.cfg.scale
        win = nn.functional.pad(y, (D - 1, 0)).unfold(-1, D, 1).flip(-1)  # (B, K, T, D)
        z = torch.einsum('bjtm,ijhm->bijth', win, self.W1) + self.b1[None, :, :, None, :]
        h = torch.sigmoid(z)  # (B, K, K, T, H)
        u = torch.einsum('bijth,ijh->bit', h, self.W2) + self.b2.sum(dim=1)[None, :, None]
        return u * self.cfg.scale  # (B, K, T)


def secondary_conv(u: torch.Tensor, S: torch.Tensor) -> torch.Tensor:
    """y_k = sum_l s_kl * u_l, causal: u (B, K, T), S (K, K, Ls) -> (B, K, T)."""
    Ls = S.shape[-1]
    return nn.functional.conv1d(nn.functional.pad(u, (Ls - 1, 0)), S.flip(-1))
