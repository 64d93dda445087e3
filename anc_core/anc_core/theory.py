"""Theory of Sec. II: the prefiltering modeling error of the Fx Wiener solution, Eq. (10).

For one channel with primary path p (Lp taps), secondary path s (Ls taps), controller
length L and reference autocorrelation rxx:

    eps = p^T R_P p - p^T R_Pk R_kk^-1 R_Pk^T p                        (10)

with R_P = E[x_P x_P^T], R_Pk = E[x_P x_kk^T], R_kk = E[x_kk x_kk^T], x_kk = s * x.
:func:`simulated_modeling_error` measures the same quantity by running the Wiener-solution
Fx controller in the offline engine, without background noise.
"""

from __future__ import annotations

import numpy as np

from . import engine, plant
from .controllers import ControllerConfig
from .paths import PathSet
from .wiener import xcorr


def eq10_modeling_error(p: np.ndarray, s: np.ndarray, L: int,
                        rxx: np.ndarray | None = None) -> tuple[float, float]:
    """Eq. (10): returns (eps, p^T R_P p). White unit-variance reference by default."""
    p = np.asarray(p, dtype=np.float64).ravel()
    s = np.asarray(s, dtype=np.float64).ravel()
    if L <= 0:
        raise ValueError(f'L must be positive, got {L}')
    Lp = len(p)
    if rxx is None:
        rxx = np.zeros(L + Lp + len(s) + 1)
        rxx[0] = 1.0
    delta = np.array([1.0])
    i_p = np.arange(Lp)
    i_l = np.arange(L)
    lag_pp = np.arange(-(Lp - 1), Lp)
    g = xcorr(delta, delta, rxx, lag_pp)
    R_P = g[i_p[None, :] - i_p[:, None] + Lp - 1]  # E[x(n-i) x(n-j)]
    lag_pk = np.arange(-(Lp - 1), L)
    g = xcorr(delta, s, rxx, lag_pk)
    R_Pk = g[i_l[None, :] - i_p[:, None] + Lp - 1]  # E[x(n-i) x'(n-j)], (Lp, L)
    lag_kk = np.arange(-(L - 1), L)
    g = xcorr(s, s, rxx, lag_kk)
    R_kk = g[i_l[None, :] - i_l[:, None] + L - 1]  # (L, L)
    d_pow = float(p @ R_P @ p)
    v = R_Pk.T @ p
    sol = np.linalg.lstsq(R_kk, v, rcond=None)[0]
    eps = d_pow - float(v @ sol)
    return max(eps, 0.0), d_pow


def simulated_modeling_error(ps: PathSet, L: int, n: int, seed: int) -> float:
    """Normalized modeling error mean(e^2)/mean(d^2) of the Wiener Fx controller in the
    closed-loop engine (white reference, no background noise), after the start-up."""
    sig = plant.make_signals(ps, 'white', n, seed, eta_db=-np.inf)
    res = engine.run(ps, 'wiener', sig, ControllerConfig(L=L))
    skip = L + ps.Lp + ps.Ls
    return float(np.mean(res.e[:, skip:] ** 2) / np.mean(res.d[:, skip:] ** 2))
