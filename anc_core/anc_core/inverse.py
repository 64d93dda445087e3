"""Linear inverses of the secondary-path matrix S (K x K FIRs): G with S * G ~ z^-tau I.

``ls_inverse``: least-squares causal FIR inverse of length D in the time domain (white
input): for each input channel j, minimise sum_k ||sum_l s_kl * g_lj - delta_kj z^-tau||^2.
``freq_inverse``: the classical crosstalk-cancellation design of inverse FxLMS [21]:
regularized frequency-domain inversion H(f) = S^H (S S^H + beta I)^-1 e^{-j 2 pi f Delta},
then the causal part of length Lh (a half-Hann fade-out on the last quarter).
"""

from __future__ import annotations

import numpy as np
from scipy import linalg


def _conv_matrix(h: np.ndarray, D: int) -> np.ndarray:
    """(len(h) + D - 1, D) matrix C with C @ g = h * g."""
    return linalg.toeplitz(np.r_[h, np.zeros(D - 1)], np.r_[h[0], np.zeros(D - 1)])


def ls_inverse(S, D: int, tau: int) -> np.ndarray:
    """G (K, K, D), G[l, j] = FIR from input j to speaker l, minimising the white-input
    error of S * G against z^-tau I. ``S`` (K, K, Ls), or a list of such sets: then the
    one G that minimises the sum of their errors."""
    sets = [np.asarray(S)] if np.ndim(S) == 3 else [np.asarray(s) for s in S]
    K = sets[0].shape[0]
    blocks, rows = [], []
    for Si in sets:
        n = Si.shape[2] + D - 1
        if tau >= n:
            raise ValueError(f'tau ({tau}) must be below Ls + D - 1 = {n}')
        blocks.append(np.vstack([np.hstack([_conv_matrix(Si[k, l], D) for l in range(K)])
                                 for k in range(K)]))
        rows.append(n)
    A = np.vstack(blocks)
    G = np.zeros((K, K, D))
    for j in range(K):
        b = np.concatenate([np.eye(1, K * n, j * n + tau)[0] for n in rows])
        g = np.linalg.lstsq(A, b, rcond=None)[0]
        G[:, j, :] = g.reshape(K, D)
    return G


def freq_inverse(S: np.ndarray, Lh: int, delay: int, beta: float = 1e-3,
                 nfft: int = 1024) -> np.ndarray:
    """H (K, K, Lh) ~ z^-delay S^-1 by regularized frequency-domain inversion.

    ``beta`` is relative to the mean of |S|^2 over frequency and channels.
    """
    K = S.shape[0]
    if not 0 <= delay < Lh:
        raise ValueError(f'modelling delay ({delay}) must be in [0, Lh = {Lh})')
    if nfft < 2 * Lh:
        nfft = 1 << int(np.ceil(np.log2(2 * Lh)))
    Sf = np.moveaxis(np.fft.fft(S, nfft, axis=-1), -1, 0)  # (F, K, K)
    reg = beta * np.mean(np.abs(Sf) ** 2) * K
    SH = np.conj(np.transpose(Sf, (0, 2, 1)))
    Hf = SH @ np.linalg.inv(Sf @ SH + reg * np.eye(K))
    f = np.arange(nfft)
    Hf = Hf * np.exp(-2j * np.pi * f * delay / nfft)[:, None, None]
    h = np.real(np.fft.ifft(np.moveaxis(Hf, 0, -1), axis=-1))[..., :Lh]
    fade = Lh // 4
    if fade:
        h[..., Lh - fade:] *= np.hanning(2 * fade)[fade:]
    return h
