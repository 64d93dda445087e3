"""The optimal causal FIR controller (Wiener solution) of a multichannel ANC plant.

With filtered references x'_kl = s_kl * x and z_k(n) = [x'_k1(n..n-L+1); ...;
x'_kK(n..n-L+1)], the error is e_k = d_k + w^T z_k, and minimising sum_k E[e_k^2] gives
w_o = -R^-1 r with R = sum_k E[z_k z_k^T] and r = sum_k E[z_k d_k]. All second-order
statistics follow from the impulse responses and the reference autocorrelation rxx(m),
so the bound holds for the process, not just one realization.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy import linalg

from ..paths import PathSet
from .base import ControllerError


def autocorr(x: np.ndarray, maxlag: int) -> np.ndarray:
    """Biased autocorrelation rxx(m) = mean_n x(n) x(n - m), m = 0..maxlag, of (R, n) or (n,)."""
    x = np.atleast_2d(np.asarray(x, dtype=np.float64))
    if x.shape[0] != 1:
        raise ControllerError('the Wiener bound is implemented for one reference (R = 1)')
    x = x[0]
    n = x.size
    nfft = 1 << int(np.ceil(np.log2(2 * n)))
    X = np.fft.rfft(x, nfft)
    r = np.fft.irfft(np.abs(X) ** 2, nfft)[:maxlag + 1] / n
    return r


def xcorr(ha: np.ndarray, hb: np.ndarray, rxx: np.ndarray, lags: np.ndarray) -> np.ndarray:
    """g(tau) = E[a(n) b(n - tau)] for a = ha * x, b = hb * x, at the given lags."""
    # c(delta) = sum_q ha[q + delta] hb[q], delta = -(Lb-1) .. La-1
    c = np.correlate(ha, hb, mode='full')
    delta0 = len(hb) - 1
    M = len(rxx) - 1
    r_full = np.concatenate([rxx[:0:-1], rxx])  # lags -M..M
    g_full = np.convolve(c, r_full)  # index i <-> tau = i - delta0 - M
    idx = lags + delta0 + M
    out = np.zeros(len(lags))
    ok = (idx >= 0) & (idx < len(g_full))
    out[ok] = g_full[idx[ok]]
    return out


@dataclasses.dataclass(frozen=True)
class WienerSolution:
    W: np.ndarray  # (K, 1, L)
    J_min: float  # sum_k E[e_k^2] at the optimum (no background noise)
    d_power: np.ndarray  # E[d_k^2], (K,)
    e_power: np.ndarray  # E[e_k^2] at the optimum, (K,)

    @property
    def nr_db(self) -> np.ndarray:
        return 10 * np.log10(self.d_power / np.maximum(self.e_power, 1e-300))


def wiener_solution(paths: PathSet, rxx: np.ndarray, L: int) -> WienerSolution:
    """Optimal length-L causal controller for reference autocorrelation ``rxx``."""
    if paths.R != 1:
        raise ControllerError('the Wiener bound is implemented for one reference (R = 1)')
    K = paths.K
    rxx = np.asarray(rxx, dtype=np.float64).ravel()
    P = paths.primary[:, 0, :]
    S = paths.secondary
    lags = np.arange(-(L - 1), L)
    Rm = np.zeros((K * L, K * L))
    rv = np.zeros(K * L)
    i = np.arange(L)
    toe_idx = i[None, :] - i[:, None] + (L - 1)  # (i, j) -> lag j - i
    d_pow = np.array([xcorr(P[k], P[k], rxx, np.array([0]))[0] for k in range(K)])
    for k in range(K):
        for l in range(K):
            rv[l * L:(l + 1) * L] += xcorr(P[k], S[k, l], rxx, i)
            for m in range(K):
                g = xcorr(S[k, l], S[k, m], rxx, lags)
                Rm[l * L:(l + 1) * L, m * L:(m + 1) * L] += g[toe_idx]
    ridge = 1e-12 * np.trace(Rm) / len(Rm)
    w = -linalg.solve(Rm + ridge * np.eye(len(Rm)), rv, assume_a='pos')
    # Per-mic error power at the optimum: E[e_k^2] = E[d_k^2] + 2 w^T r_k + w^T R_k w.
    e_pow = np.zeros(K)
    for k in range(K):
        rk = np.zeros(K * L)
        Rk = np.zeros((K * L, K * L))
        for l in range(K):
            rk[l * L:(l + 1) * L] = xcorr(P[k], S[k, l], rxx, i)
            for m in range(K):
                Rk[l * L:(l + 1) * L, m * L:(m + 1) * L] = xcorr(S[k, l], S[k, m], rxx,
                                                                  lags)[toe_idx]
        e_pow[k] = d_pow[k] + 2 * w @ rk + w @ Rk @ w
    return WienerSolution(W=w.reshape(K, 1, L), J_min=float(e_pow.sum()), d_power=d_pow,
                          e_power=np.maximum(e_pow, 0.0))
