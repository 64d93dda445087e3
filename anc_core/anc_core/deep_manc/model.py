"""Deep MANC, time-domain causal variant: the model and its config (imports torch).

Zhang & Wang's deep ANC / deep MCANC is a convolutional recurrent network (CRN) on STFT
frames at 16 kHz (20 ms window, 10 ms hop: 10-20 ms of latency), with GLU convolutional
encoder layers, a grouped LSTM and a mirrored decoder with skip connections. At fs =
2 kHz a 20 ms frame is 40 samples, several times the 9-sample primary direct-path delay
of the built-in room, so the frame latency alone would make the controller acausal.
This variant keeps the CRN's parts and runs them per sample in the time domain:

  x (R, n) / x_scale
  encoder:  ``len(dilations)`` causal dilated GLU convolutions (kernel ``kernel``,
            ``C`` channels); receptive field 1 + (kernel - 1) * sum(dilations) samples
  grouped LSTM: ``lstm_layers`` layers of ``groups`` LSTMs (``H / groups`` units each)
            on the channel groups of the encoder output, features interleaved between
            layers (the representation rearrangement of the grouped LSTM)
  decoder:  per-sample GLU layer on [LSTM output, last encoder layer] (skip), then a
            linear layer on [that, first encoder layer] (skip) -> K drives x u_scale

Every layer is causal with stride 1, so u(n) depends on x up to n only: no latency
beyond the causal structure (0 samples). ``forward`` takes and returns the streaming
state (the conv histories and the LSTM states), so frame-by-frame processing equals
whole-signal processing up to float32 rounding.
"""

from __future__ import annotations

import dataclasses

import torch
from torch import nn

from .. import fields


@dataclasses.dataclass(frozen=True)
class DeepMANCConfig:
    K: int = 2
    R: int = 1
    fs: int = 2000
    C: int = 16
    kernel: int = 3
    dilations: tuple = (1, 2, 4, 8, 16, 32)
    H: int = 32
    groups: int = 2
    lstm_layers: int = 2
    x_scale: float = 1.0
    u_scale: float = 1.0

    def __post_init__(self):
        object.__setattr__(self, 'dilations', tuple(int(d) for d in self.dilations))
        fields.positive_ints(self, ('K', 'R', 'fs', 'C', 'kernel', 'H', 'groups',
                                    'lstm_layers'), 'Deep MANC ')
        if not self.dilations or any(d <= 0 for d in self.dilations):
            raise ValueError(f'Deep MANC dilations must be positive, got {self.dilations!r}')
        if self.C % self.groups or self.H % self.groups:
            raise ValueError(f'C ({self.C}) and H ({self.H}) must be multiples of groups '
                             f'({self.groups})')
        fields.above(self, ('x_scale', 'u_scale'), what='Deep MANC ')

    @property
    def receptive_field(self) -> int:
        """Samples of x seen by the convolutions (the LSTM remembers further back)."""
        return 1 + (self.kernel - 1) * sum(self.dilations)

    def macs_per_sample(self) -> int:
        """Multiply-accumulates per output sample (weights only; gates and GLU products
        not counted)."""
        C, k, H, G, K = self.C, self.kernel, self.H, self.groups, self.K
        enc = self.R * 2 * C * k + (len(self.dilations) - 1) * C * 2 * C * k
        lstm, fin = 0, C
        for _ in range(self.lstm_layers):
            lstm += G * 4 * (H // G) * (fin // G + H // G)
            fin = H
        dec = (H + C) * 2 * C + (C + C) * K
        return enc + lstm + dec


class DeepMANC(nn.Module):
    """x (B, R, T) -> u (B, K, T), causal; ``state`` None = silence before the first
    sample."""

    def __init__(self, cfg: DeepMANCConfig):
        super().__init__()
        self.cfg = cfg
        C, k, H, G = cfg.C, cfg.kernel, cfg.H, cfg.groups
        self.convs = nn.ModuleList(
            nn.Conv1d(cfg.R if i == 0 else C, 2 * C, k, dilation=d)
            for i, d in enumerate(cfg.dilations))
        self.lstms = nn.ModuleList()
        fin = C
        for _ in range(cfg.lstm_layers):
            self.lstms.append(nn.ModuleList(nn.LSTM(fin // G, H // G, batch_first=True)
                                            for _ in range(G)))
            fin = H
        self.dec = nn.Conv1d(H + C, 2 * C, 1)
        self.out = nn.Conv1d(2 * C, cfg.K, 1)
        nn.init.zeros_(self.out.weight)  # start as no control: u = 0, loss = 0 dB
        nn.init.zeros_(self.out.bias)

    def zero_state(self, B: int = 1) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        st = {}
        for i, conv in enumerate(self.convs):
            st[f'conv{i}'] = torch.zeros(B, conv.in_channels,
                                         (cfg.kernel - 1) * cfg.dilations[i])
        h = cfg.H // cfg.groups
        for layer in range(cfg.lstm_layers):
            for g in range(cfg.groups):
                st[f'lstm{layer}_{g}_h'] = torch.zeros(1, B, h)
                st[f'lstm{layer}_{g}_c'] = torch.zeros(1, B, h)
        return st

    def forward(self, x: torch.Tensor, state: dict[str, torch.Tensor] | None = None):
        cfg = self.cfg
        B, _, T = x.shape
        if state is None:
            state = self.zero_state(B)
        new = {}
        z = x / cfg.x_scale  # (B, R, T)
        enc = []
        for i, conv in enumerate(self.convs):
            zp = torch.cat([state[f'conv{i}'], z], dim=-1)  # (B, Cin, hist + T)
            new[f'conv{i}'] = zp[..., zp.shape[-1] - state[f'conv{i}'].shape[-1]:]
            z = nn.functional.glu(conv(zp), dim=1)  # (B, C, T)
            enc.append(z)
        G = cfg.groups
        f = z.transpose(1, 2)  # (B, T, C)
        for layer, group in enumerate(self.lstms):
            parts = f.chunk(G, dim=-1)
            outs = []
            for g, lstm in enumerate(group):
                key = f'lstm{layer}_{g}'
                o, (h, c) = lstm(parts[g].contiguous(),
                                 (state[key + '_h'], state[key + '_c']))  # (B, T, H / G)
                new[key + '_h'], new[key + '_c'] = h, c
                outs.append(o)
            f = torch.stack(outs, dim=-1).flatten(-2)  # (B, T, H), groups interleaved
        hseq = f.transpose(1, 2)  # (B, H, T)
        y = nn.functional.glu(self.dec(torch.cat([hseq, enc[-1]], dim=1)), dim=1)  # (B, C, T)
        u = self.out(torch.cat([y, enc[0]], dim=1))  # (B, K, T)
        return u * cfg.u_scale, new


def secondary_conv(u: torch.Tensor, S: torch.Tensor) -> torch.Tensor:
    """y_k = sum_l s_kl * u_l, causal: u (B, K, T), S (K, K, Ls) -> (B, K, T)."""
    Ls = S.shape[-1]
    return nn.functional.conv1d(nn.functional.pad(u, (Ls - 1, 0)), S.flip(-1))


def primary_conv(x: torch.Tensor, P: torch.Tensor) -> torch.Tensor:
    """d_k = sum_r p_kr * x_r, causal: x (B, R, T), P (K, R, Lp) -> (B, K, T)."""
    return secondary_conv(x, P)
