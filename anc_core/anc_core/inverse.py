"""Linear inverses of the secondary-path matrix S (K x K FIRs): G with S * G ~ z^-tau I.

``ls_inverse``: least-squares causal FIR inverse of length D in the time domain (white
input): for each input channel j, minimise sum_k ||sum_l s_kl * g_lj - delta_kj z^-tau||^2.
``freq_inverse``: the classical crosstalk-cancellation design of inverse FxLMS [21]:
regularized frequency-domain inversion H(f) = S^H (S S^H + beta I)^-1 e^{-j 2 pi f Delta},
then the causal part of length Lh (a half-Hann fade-out on the last quarter).
``auto_beta``: the regularization that decouples a given S best (the least worst-case
crosstalk of S * H), from :data:`BETAS`.
"""

from __future__ import annotations

import math

import numpy as np
from scipy import linalg


def _conv_matrix(h: np.ndarray, D: int) -> np.ndarray:
    """(len(h) + D - 1, D) matrix C with C @ g = h * g."""
    return linalg.toeplitz(np.r_[h, np.zeros(D - 1)], np.r_[h[0], np.zeros(D - 1)])


TARGETS = ('delay', 'crosstalk', 'allpass', 'equalize')
ALLPASS_NFFT = 4096
# the equalizing target flattens each direct path's magnitude down to this far below its
# RMS magnitude; deeper notches are kept (raised by as much): see equalized_part
EQUALIZE_FLOOR_DB = -10.0


def _minimum_phase(logm: np.ndarray) -> np.ndarray:
    """The minimum-phase spectrum (ALLPASS_NFFT points) of log-magnitude ``logm``, by the
    folded real cepstrum."""
    N = logm.size
    c = np.fft.ifft(logm).real
    fold = np.zeros(N)
    fold[0], fold[N // 2] = c[0], c[N // 2]
    fold[1:N // 2] = 2.0 * c[1:N // 2]
    return np.exp(np.fft.fft(fold))


def allpass_part(h: np.ndarray, n: int | None = None) -> np.ndarray:
    """The all-pass part a of an FIR h = m * a (m its minimum-phase part, by the folded real
    cepstrum on ALLPASS_NFFT points), the first ``n`` taps (default len(h)): what is left of
    h when its minimum-phase part, which a causal stable inverse can undo, is removed; a pure
    delay where h is minimum phase."""
    h = np.asarray(h, dtype=np.float64)
    n = len(h) if n is None else int(n)
    Hf = np.fft.fft(h, ALLPASS_NFFT)
    mag = np.abs(Hf)
    M = _minimum_phase(np.log(np.maximum(mag, 1e-8 * mag.max())))
    return np.fft.ifft(Hf / M).real[:n]


def equalized_part(h: np.ndarray, n: int | None = None,
                   floor_db: float = EQUALIZE_FLOOR_DB) -> np.ndarray:
    """h with its magnitude flattened where it is within ``floor_db`` of its RMS: h * q, q
    minimum phase with |Q| = 1 / max(|H|, 10^(floor_db / 20) RMS|H|), scaled to h's energy;
    the first ``n`` taps (default len(h)). Its phase is h's own plus a minimum phase (so a
    causal decoupler can reach it); its magnitude is flat (a fast LMS: every frequency
    adapts alike) except in h's notches deeper than the floor, which stay, less deep by the
    floor (inverting them would take long, loud filters: the all-pass target's floor).
    floor_db -inf is the all-pass part, +inf h itself."""
    h = np.asarray(h, dtype=np.float64)
    n = len(h) if n is None else int(n)
    if not (math.isfinite(floor_db) or floor_db == math.inf):
        return allpass_part(h, n) * (np.linalg.norm(h) / max(
            np.linalg.norm(allpass_part(h, n)), 1e-300))
    if floor_db == math.inf:
        return h[:n].copy()
    Hf = np.fft.fft(h, ALLPASS_NFFT)
    mag = np.abs(Hf)
    rms = float(np.sqrt(np.mean(mag ** 2)))
    if rms == 0.0:
        return np.zeros(n)
    Q = _minimum_phase(-np.log(np.maximum(mag, rms * 10 ** (floor_db / 20))))
    t = np.fft.ifft(Hf * Q).real[:n]
    return t * (np.linalg.norm(h) / max(np.linalg.norm(t), 1e-300))


def direct_target(h: np.ndarray, target: str) -> np.ndarray:
    """What a decoupler of ``target`` leaves of the direct path ``h`` (before its delay
    tau): h itself ('crosstalk'), its all-pass part ('allpass'), its equalized part
    ('equalize'); the unit impulse for 'delay'."""
    if target == 'crosstalk':
        return np.asarray(h, dtype=np.float64)
    if target == 'allpass':
        return allpass_part(h)
    if target == 'equalize':
        return equalized_part(h)
    if target == 'delay':
        return np.eye(1, len(h))[0]
    raise ValueError(f'decoupler target must be one of {", ".join(TARGETS)}, got {target!r}')


def ls_inverse(S, D: int, tau: int, target: str = 'delay') -> np.ndarray:
    """G (K, K, D), G[l, j] = FIR from input j to speaker l, minimising the white-input
    error of S * G against ``target``: 'delay', z^-tau I (the paper's decoupler: S inverted
    to a pure delay), 'crosstalk', z^-tau diag(s_kk) (only the crosstalk removed, every
    channel keeps its own direct path), 'allpass', z^-tau diag(a_kk) (the crosstalk and
    the minimum-phase part of each direct path removed: a_kk = :func:`allpass_part`) or
    'equalize', z^-tau diag(q_kk) (the crosstalk removed, each direct path's magnitude
    flattened down to a floor: q_kk = :func:`equalized_part`).
    ``S`` (K, K, Ls), or a list of such sets: then the one G that minimises the sum of
    their errors."""
    if target not in TARGETS:
        raise ValueError(f'decoupler target must be one of {", ".join(TARGETS)}, got '
                         f'{target!r}')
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
        if target == 'delay':
            b = np.concatenate([np.eye(1, K * n, j * n + tau)[0] for n in rows])
        else:
            parts = []
            for Si, n in zip(sets, rows, strict=True):
                v = np.zeros(K * n)
                direct = direct_target(Si[j, j], target)
                seg = direct[:max(n - tau, 0)]
                v[j * n + tau:j * n + tau + seg.size] = seg
                parts.append(v)
            b = np.concatenate(parts)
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


# The regularizations auto_beta chooses from (relative to mean |S|^2), half decades. Not
# below 1e-3: a lighter one amplifies the model's errors where S is nearly singular (and
# the controller's model may be a measured one).
BETAS = (1e-3, 3e-3, 1e-2, 3e-2, 1e-1)


def crosstalk_db(S: np.ndarray, H: np.ndarray, nfft: int = 256) -> float:
    """The worst crosstalk of the decoupled plant S * H (K, K, F): max over k != l and
    over the rfft bins 0 .. fs / 2 of |(S * H)_kl| in dB (the direct paths are ~1: S * H ~
    z^-delay I). -inf for K = 1."""
    K = S.shape[0]
    if K == 1:
        return -np.inf
    n = max(nfft, 1 << int(np.ceil(np.log2(S.shape[2] + H.shape[2]))))
    G = np.einsum('klf,ljf->kjf', np.fft.rfft(S, n, axis=-1), np.fft.rfft(H, n, axis=-1))
    off = ~np.eye(K, dtype=bool)
    return float(20 * np.log10(max(np.abs(G[off]).max(), 1e-12)))


def auto_beta(S: np.ndarray, Lh: int, delay: int, betas=BETAS) -> tuple[float, np.ndarray,
                                                                        dict]:
    """(beta, H, the worst crosstalk in dB per beta): the beta of ``betas`` whose inverse
    leaves the least worst-case crosstalk, the lightest on a tie. On the cabins the
    lightest one inverts the nearly singular low-frequency S too hard: at 1e-3 cabin8's
    worst crosstalk is -6.7 dB and the inverse FxLMS diverges on car noise, at 1e-1 it is
    -13.8 dB."""
    best, got = None, {}
    for beta in betas:
        H = freq_inverse(S, Lh, delay, beta=beta)
        got[beta] = c = crosstalk_db(S, H)
        if best is None or c < best[2] - 1e-9:
            best = (beta, H, c)
    return best[0], best[1], got
