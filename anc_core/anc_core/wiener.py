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

from .errors import ControllerError
from .metrics import autocorr  # noqa: F401  (re-exported)
from .paths import PathSet


def _as_correlations(rxx: np.ndarray, R: int) -> np.ndarray:
    """(R, R, M + 1) correlations from an array of that shape or, for R = 1, (M + 1,)."""
    rxx = np.asarray(rxx, dtype=np.float64)
    if rxx.ndim == 1 and R == 1:
        rxx = rxx[None, None, :]
    if rxx.ndim != 3 or rxx.shape[:2] != (R, R):
        raise ControllerError(f'the reference correlations must be (R, R, lags) with R = {R}, '
                              f'got shape {rxx.shape}')
    return rxx


def two_sided(rxx: np.ndarray, a: int, b: int) -> np.ndarray:
    """r_ab(m) = E[x_a(n) x_b(n - m)] at m = -M..M, from one-sided (R, R, M + 1)
    correlations (r_ab(-m) = r_ba(m))."""
    return np.concatenate([rxx[b, a, :0:-1], rxx[a, b]])


def xcorr(ha: np.ndarray, hb: np.ndarray, rxx: np.ndarray, lags: np.ndarray,
          r_full: np.ndarray | None = None) -> np.ndarray:
    """g(tau) = E[a(n) b(n - tau)] for a = ha * x, b = hb * x, at the given lags, with
    rxx the one-sided autocorrelation of x; or, given ``r_full`` (the two-sided
    correlation r_ab(m), m = -M..M, see :func:`two_sided`), for a = ha * x_a and
    b = hb * x_b of two references."""
    # c(delta) = sum_q ha[q + delta] hb[q], delta = -(Lb-1) .. La-1
    c = np.correlate(ha, hb, mode='full')
    delta0 = len(hb) - 1
    if r_full is None:
        r_full = np.concatenate([rxx[:0:-1], rxx])  # lags -M..M
    M = (len(r_full) - 1) // 2
    g_full = np.convolve(c, r_full)  # index i <-> tau = i - delta0 - M
    idx = lags + delta0 + M
    out = np.zeros(len(lags))
    ok = (idx >= 0) & (idx < len(g_full))
    out[ok] = g_full[idx[ok]]
    return out


@dataclasses.dataclass(frozen=True)
class WienerSolution:
    W: np.ndarray  # (K, R, L)
    J_min: float  # sum_k E[e_k^2] at the optimum (no background noise)
    d_power: np.ndarray  # E[d_k^2], (K,)
    e_power: np.ndarray  # E[e_k^2] at the optimum, (K,)

    @property
    def nr_db(self) -> np.ndarray:
        return 10 * np.log10(self.d_power / np.maximum(self.e_power, 1e-300))


def wiener_solution(paths: PathSet, rxx: np.ndarray, L: int) -> WienerSolution:
    """Optimal length-L causal controller for the reference correlations ``rxx``
    ((R, R, lags), see :func:`autocorr`; for R = 1 also the autocorrelation (lags,)).

    The weights of speaker l and reference r are block (l, r) of w; the filtered
    reference of mic k for that block is x'_klr = s_kl * x_r, so that
    R[(l, r), (m, q)] = sum_k E[x'_klr x'_kmq^T] (Toeplitz blocks of the correlations of
    x_r and x_q through s_kl and s_km) and r[(l, r)] = sum_k sum_q E[d_kq x'_klr]."""
    K, Rn = paths.K, paths.R
    rxx = _as_correlations(rxx, Rn)
    full = {(a, b): two_sided(rxx, a, b) for a in range(Rn) for b in range(Rn)}
    P, S = paths.primary, paths.secondary
    lags = np.arange(-(L - 1), L)
    i = np.arange(L)
    toe_idx = i[None, :] - i[:, None] + (L - 1)  # (i, j) -> lag j - i
    n = K * Rn * L

    def blk(l, r):
        return slice((l * Rn + r) * L, (l * Rn + r + 1) * L)

    d_pow = np.array([sum(xcorr(P[k, q], P[k, q2], None, np.array([0]), full[q, q2])[0]
                          for q in range(Rn) for q2 in range(Rn)) for k in range(K)])
    rk = np.zeros((K, n))  # E[d_k z_k]
    g = {}  # (k, l, r, m, q) -> E[x'_klr(n) x'_kmq(n - tau)], tau = -(L-1)..L-1
    for k in range(K):
        for l in range(K):
            for r in range(Rn):
                rk[k, blk(l, r)] = sum(xcorr(P[k, q], S[k, l], None, i, full[q, r])
                                       for q in range(Rn))
                for m in range(K):
                    for q in range(Rn):
                        g[k, l, r, m, q] = xcorr(S[k, l], S[k, m], None, lags, full[r, q])
    Rm = np.zeros((n, n))
    for (_, l, r, m, q), v in g.items():
        Rm[blk(l, r), blk(m, q)] += v[toe_idx]
    rv = rk.sum(axis=0)
    ridge = 1e-12 * np.trace(Rm) / len(Rm)
    w = -linalg.solve(Rm + ridge * np.eye(len(Rm)), rv, assume_a='pos')
    # Per-mic error power at the optimum: E[e_k^2] = E[d_k^2] + 2 w^T r_k + w^T R_k w.
    quad = np.zeros(K)
    for (k, l, r, m, q), v in g.items():
        quad[k] += w[blk(l, r)] @ v[toe_idx] @ w[blk(m, q)]
    e_pow = d_pow + 2 * rk @ w + quad
    return WienerSolution(W=w.reshape(K, Rn, L), J_min=float(e_pow.sum()), d_power=d_pow,
                          e_power=np.maximum(e_pow, 0.0))
