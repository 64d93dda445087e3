"""The plant's loudspeaker curve in torch, differentiable, for training through it (DecNet
and Deep MANC): v = c f(u / c), the curve of :class:`anc_core.loudspeaker.Loudspeaker`
(the SEF via ``torch.erf``, ``A tanh(B y)``, the clip via ``clamp``). It is
``Loudspeaker.apply`` up to float32 rounding (a test says so); linear curves play u as
it is.
"""

from __future__ import annotations

import math

import torch


def curve(u: torch.Tensor, ls) -> torch.Tensor:
    """c f(u / c) elementwise; ``ls`` a resolved Loudspeaker (None or linear: u itself)."""
    if ls is None or ls.linear:
        return u
    c = ls.scale
    y = u * (1.0 / c)
    if ls.form == 'sef':
        a = ls.eta
        return (c * a * math.sqrt(math.pi / 2)) * torch.erf(y * (1.0 / (math.sqrt(2.0) * a)))
    if ls.form == 'tanh':
        A, B = ls.params
        return (c * A) * torch.tanh(B * y)
    V = ls.params[0]
    return c * y.clamp(-V, V)
