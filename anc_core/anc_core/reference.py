"""Straightforward per-sample numpy implementations, for tests and benchmarks only.

These are the textbook loops the compiled kernels are checked against (max abs
difference below 1e-9) and timed beside in ``make bench``.
"""

from __future__ import annotations

import numpy as np


def cfxlms_numpy(P: np.ndarray, S: np.ndarray, S_hat: np.ndarray, x: np.ndarray,
                 eta: np.ndarray, L: int, mu: float, decentralized: bool = False,
                 frame: int = 1):
    """Closed-loop (C/DC)FxLMS, one reference: returns (e, u), each (K, n).

    ``frame`` > 1 freezes the weights over each frame for the drive (the contract of
    ``Controller.drive``) while the updates still run per sample.
    """
    K, Ls = S.shape[0], S.shape[2]
    Lp = P.shape[-1]
    P = P.reshape(K, Lp)
    n = x.shape[-1]
    x = x.reshape(-1)
    W = np.zeros((K, L))
    W_drive = W.copy()
    xh = np.zeros(max(L, Lp, Ls))  # x(n), x(n-1), ...
    uh = np.zeros((K, Ls))  # u_l(n), u_l(n-1), ...
    xfh = np.zeros((K, K, L))  # xf_kl(n), xf_kl(n-1), ...
    e = np.zeros((K, n))
    u = np.zeros((K, n))
    mask = np.eye(K) if decentralized else np.ones((K, K))
    for i in range(n):
        if i % frame == 0:
            W_drive = W.copy()
        xh[1:] = xh[:-1]
        xh[0] = x[i]
        ui = W_drive @ xh[:L]
        uh[:, 1:] = uh[:, :-1]
        uh[:, 0] = ui
        d = P @ xh[:Lp]
        y = np.einsum('klj,lj->k', S, uh)
        e[:, i] = d + y + eta[:, i]
        u[:, i] = ui
        xfh[:, :, 1:] = xfh[:, :, :-1]
        xfh[:, :, 0] = S_hat @ xh[:Ls]
        W -= mu * np.einsum('k,kl,kli->li', e[:, i], mask, xfh)
    return e, u
