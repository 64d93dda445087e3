"""Performance metrics: noise reduction, EMSE learning curves, convergence time.

EMSE(n) = E[(e(n) - eta(n))^2]: the error power the controller leaves above the
background noise, here windowed (10 ms by default), averaged over the microphones and,
for learning curves, over Monte Carlo runs (in linear units, before the dB).
NR = 10 log10(mean d^2 / mean e^2) per microphone.
"""

from __future__ import annotations

import numpy as np

DB_FLOOR = 1e-15  # float64 floor for dB values: -150 dB


def db(v) -> np.ndarray:
    return 10.0 * np.log10(np.maximum(np.asarray(v, dtype=np.float64), DB_FLOOR))


def nr_db(d: np.ndarray, e: np.ndarray, tail: float = 0.1) -> np.ndarray:
    """Per-mic NR (dB) over the last ``tail`` fraction of the signals (K, n)."""
    n = d.shape[-1]
    start = int(round(n * (1.0 - tail)))
    dd = np.mean(d[..., start:] ** 2, axis=-1)
    ee = np.mean(e[..., start:] ** 2, axis=-1)
    return db(dd) - db(ee)


def emse_linear(e: np.ndarray, eta: np.ndarray, fs: int, step_s: float = 0.01):
    """Windowed EMSE (linear), mean over mics: returns (t_centres_s, emse)."""
    win = max(int(round(step_s * fs)), 1)
    r = np.asarray(e, dtype=np.float64) - np.asarray(eta, dtype=np.float64)
    nwin = r.shape[-1] // win
    sq = (r[..., :nwin * win] ** 2).reshape(*r.shape[:-1], nwin, win).mean(axis=-1)
    emse = sq.reshape(-1, nwin).mean(axis=0)
    t = (np.arange(nwin) + 0.5) * win / fs
    return t, emse


def emse_db(e: np.ndarray, eta: np.ndarray, fs: int, step_s: float = 0.01):
    t, v = emse_linear(e, eta, fs, step_s)
    return t, db(v)


def steady_state_db(curve_lin: np.ndarray, tail: float = 0.1) -> float:
    n = len(curve_lin)
    return float(db(np.mean(curve_lin[int(round(n * (1 - tail))):])))


def convergence_time(t: np.ndarray, curve_lin: np.ndarray, tol_db: float = 3.0,
                     smooth: int = 25, tail: float = 0.1) -> float:
    """First time the (moving-average smoothed) EMSE is within ``tol_db`` of its steady
    state (mean of the last ``tail``); NaN if it never gets there."""
    steady = steady_state_db(curve_lin, tail)
    k = max(min(smooth, len(curve_lin)), 1)
    sm = np.convolve(curve_lin, np.ones(k) / k, mode='valid')
    hit = np.nonzero(db(sm) <= steady + tol_db)[0]
    if hit.size == 0:
        return float('nan')
    return float(t[hit[0] + k - 1])


CHANGE_STEP_S = 0.01  # the EMSE window of a curve around a change (Fig. 6)
CHANGE_SMOOTH = 25  # windows (0.25 s) of moving average for its recovery time


def _window_db(t, v, a: float, b: float) -> float:
    sel = (t >= a) & (t < b)
    return float(db(np.mean(v[sel])))


def change_summary(t, v, switch_s: float, seconds: float, tail_s: float) -> dict:
    """An EMSE curve (t, v linear, windows of CHANGE_STEP_S) around a change at
    ``switch_s``: the EMSE before it (last ``tail_s`` before), just after (first second),
    after (last ``tail_s`` of the run: the post-change steady state), and the time after the
    change until the smoothed EMSE is within 3 dB of that steady state."""
    post = t >= switch_s
    tp, vp = t[post] - switch_s, v[post]
    tail = tail_s / max(seconds - switch_s, 1e-9)
    return {'emse_before_db': round(_window_db(t, v, switch_s - tail_s, switch_s), 2),
            'emse_first_second_after_db': round(_window_db(t, v, switch_s,
                                                           switch_s + min(1.0, tail_s)), 2),
            'emse_after_db': round(_window_db(t, v, seconds - tail_s, seconds + 1), 2),
            'recovery_to_3db_s': round(convergence_time(tp, vp, tol_db=3.0,
                                                        smooth=CHANGE_SMOOTH, tail=tail), 2)}


def autocorr(x: np.ndarray, maxlag: int) -> np.ndarray:
    """Biased correlations rxx[a, b, m] = mean_n x_a(n) x_b(n - m), m = 0..maxlag, of the
    references x (R, n) (or one reference (n,)): an (R, R, maxlag + 1) array."""
    x = np.atleast_2d(np.asarray(x, dtype=np.float64))
    R, n = x.shape
    nfft = 1 << int(np.ceil(np.log2(2 * n)))
    X = np.fft.rfft(x, nfft)
    # irfft(X_a conj(X_b))[m] = sum_n x_a(n + m) x_b(n) = sum_n x_a(n) x_b(n - m)
    r = np.fft.irfft(X[:, None, :] * np.conj(X[None, :, :]), nfft)[..., :maxlag + 1] / n
    return r
