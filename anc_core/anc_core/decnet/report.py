"""Decoupling quality of a decoupler G (DecNet or inverse filters) on a path set.

For each input channel j alone (white, at the decoupler's nominal level), the microphone
signals S * G(y_w) are compared with the target y_wj(n - tau) at mic j (direct residual)
and with silence at the other mics (crosstalk). Values in dB relative to the input power.
"""

from __future__ import annotations

import numpy as np

from ..paths import PathSet
from ..plant import StreamingFIR


def decoupling_report(decoupler, ps: PathSet, n: int = 8192, seed: int = 12345,
                      level: float | None = None) -> dict:
    """``decoupler``: streaming callable (K, N) -> (K, N) with ``tau``, ``reset()``."""
    K, tau = ps.K, int(decoupler.tau)
    level = float(level if level is not None else getattr(decoupler, 'scale', 1.0))
    rng = np.random.default_rng(seed)
    warm = 256
    res = np.zeros((K, K))
    for j in range(K):
        y_w = np.zeros((K, n + warm))
        y_w[j] = level * rng.standard_normal(n + warm)
        decoupler.reset()
        u = decoupler(y_w)
        decoupler.reset()
        y = StreamingFIR(ps.secondary)(u)
        target = np.zeros_like(y_w)
        target[j, tau:] = y_w[j, :-tau] if tau else y_w[j]
        p_in = np.mean(y_w[j, warm:] ** 2)
        for k in range(K):
            err = (y[k] - target[k])[warm:]
            res[k, j] = 10 * np.log10(max(np.mean(err ** 2), 1e-30) / p_in)
    direct = [round(float(res[k, k]), 2) for k in range(K)]
    cross = [round(float(res[k, j]), 2) for k in range(K) for j in range(K) if k != j]
    return {'direct_residual_db': direct, 'crosstalk_db': cross,
            'matrix_db': np.round(res, 2).tolist(), 'tau': tau, 'level': level}
