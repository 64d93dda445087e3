"""Straightforward per-sample numpy implementations, for tests and benchmarks only.

These are the textbook loops the compiled kernels are checked against (CFxLMS: max abs
difference below 1e-9; the float32 DecNet: to float32 rounding) and timed beside in
``make bench``.
"""

from __future__ import annotations

import numpy as np


def cfxlms_numpy(P: np.ndarray, S: np.ndarray, S_hat: np.ndarray, x: np.ndarray,
                 eta: np.ndarray, L: int, mu: float, decentralized: bool = False,
                 frame: int = 1, leakage: float = 0.0):
    """Closed-loop (C/DC)FxLMS, one reference: returns (e, u), each (K, n).

    ``leakage`` (absolute step only): w <- (1 - mu leakage) w - mu e xf, per sample.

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
        W = (1.0 - mu * leakage) * W - mu * np.einsum('k,kl,kli->li', e[:, i], mask, xfh)
    return e, u


def decnet_numpy(A: np.ndarray, c: np.ndarray, B: np.ndarray, b_out: np.ndarray,
                 scale: float, y_w: np.ndarray) -> np.ndarray:
    """DecNet sample by sample in plain numpy: returns u (K, n) for y_w (K, n), from zero
    history.

    The matrices are a :class:`anc_core.decnet.infer.DecNetInference`'s (``net.A, net.c,
    net.B, net.b_out, net.scale``), the sigmoid written as 0.5 tanh(z / 2) + 0.5 with the
    halvings folded into them. For every sample n and input channel j: the last D samples
    of y_j / scale (oldest first) times A[j] (D, K*H) plus c[j], tanh, times B[j]
    (K*H, K); summed over j, plus b_out, times scale. No batching over time: one
    (D,) x (D, K*H) and one (K*H,) x (K*H, K) float32 product per channel and sample (the
    room DecNet, K=2 D=32 H=512: 65 536 MAC and 2048 tanh per sample).
    """
    K, D, _ = A.shape
    y_w = np.asarray(y_w, dtype=np.float64)
    n = y_w.shape[1]
    hist = np.zeros((K, D - 1 + n), dtype=np.float32)
    hist[:, D - 1:] = (y_w * (1.0 / scale)).astype(np.float32)
    u = np.empty((K, n))
    for i in range(n):
        acc = b_out.copy()
        for j in range(K):
            z = hist[j, i:i + D] @ A[j]
            z += c[j]
            np.tanh(z, out=z)
            acc += z @ B[j]
        u[:, i] = acc
    u *= scale
    return u
