"""The decoupled plant of a decoupler, per frequency, and the band where Eq. (18) holds.

A decoupled controller's LMS (Eq. (18)) assumes that the plant from its outputs y_w to the
microphones, G = S * decoupler, is the pure delay z^-tau I. :func:`decoupled_plant`
measures G(w) with white inputs at the decoupler's level, one channel at a time
(cross-spectra, Welch segments of ``nperseg``), and compares it with the target:
``M(w) = e^{j w tau} G(w)`` is I where the decoupling is exact. The LMS on x(n - tau) is
stable at frequency w when every eigenvalue of M(w) has a positive real part, and it
converges there at a rate proportional to that real part; where it is negative the update
pushes the weights the wrong way (slowly: a drift that shows after tens of seconds), and
where it is near zero the weights are not held.

Through a nonlinear loudspeaker (``curve``: the plant plays f(u), then S), G is the best
linear approximation of S * f * decoupler at the measurement's level (the decoupler's
nominal one, the session's): the part of the plant that the LMS sees there; what f adds
beyond it is residual (:func:`anc_core.decnet.report.decoupling_report` counts it).

:func:`adaptation_band` takes the band where ``min Re eig M(w)`` is at least
min(``threshold``, half the best margin), from the first such frequency scanning up from DC
to the last scanning down from Nyquist (an edge only where the margin beyond it falls below
half that: a filter costs the disturbance it removes); :class:`BandFilter` is the fixed 2nd-order
Butterworth band-pass that the decoupled controllers put on their reference, so that the
LMS adapts, and drives, only where the decoupling holds. Band-limiting x band-limits y_w
and the regressor x(n - tau) alike: the update is still Eq. (18), with no per-path
prefiltering and no crosstalk model.
"""

from __future__ import annotations

import numpy as np

from . import kernels
from .paths import PathSet
from .plant import StreamingFIR

THRESHOLD = 0.7  # min Re eig M(w) that the adaptation band keeps
BLOCK = 1024  # samples per decoupler call in the measurement
ORDER = 2  # of each edge of the band-pass
# The version of the rule of :func:`adaptation_band`, stored with the band in a checkpoint:
# a band stored under another rule is measured afresh.
BAND_RULE = 2


def decoupled_plant(decoupler, ps: PathSet, n: int = 16384, seed: int = 12345,
                    level: float | None = None, nperseg: int = 256, curve=None) -> dict:
    """G(w) = (S * decoupler)(w) measured with white inputs; see the module docstring.
    ``curve``: the loudspeakers' curve (a resolved Loudspeaker in the decoupler's units;
    None or linear: none) between the decoupler and S.

    Returns f (Hz), G (K, K, F) complex, M = e^{j w tau} G, margin (F,) = min Re eig M,
    the direct magnitude (dB) and phase error (degrees) of every G_kk against z^-tau, and
    the crosstalk magnitude (dB) of every G_kl, k != l."""
    from scipy import signal

    K, tau, fs = ps.K, int(decoupler.tau), ps.fs
    level = float(level if level is not None else getattr(decoupler, 'scale', 1.0))
    rng = np.random.default_rng(seed)
    G = None
    for j in range(K):
        y_w = np.zeros((K, n))
        y_w[j] = level * rng.standard_normal(n)
        decoupler.reset()
        # in blocks: one call over all n samples would hold DecNet's hidden layer for all
        # of them at once (K x n x K*H float32: 134 MB at n = 16384 on `room`)
        u = np.concatenate([decoupler(y_w[:, a:a + BLOCK]) for a in range(0, n, BLOCK)],
                           axis=1)
        decoupler.reset()
        if curve is not None and not curve.linear:
            u = curve.apply(u)
        y = StreamingFIR(ps.secondary)(u)
        f, pxx = signal.welch(y_w[j], fs=fs, nperseg=nperseg)
        if G is None:
            G = np.zeros((K, K, len(f)), dtype=complex)
        _, pxy = signal.csd(y_w[j][None, :], y, fs=fs, nperseg=nperseg, axis=-1)
        G[:, j] = pxy / pxx
    M = G * np.exp(2j * np.pi * f * tau / fs)
    margin = np.array([np.linalg.eigvals(M[:, :, i]).real.min() for i in range(len(f))])
    diag = M[np.arange(K), np.arange(K)]
    off = [(k, l) for k in range(K) for l in range(K) if k != l]
    return {'f': f, 'G': G, 'M': M, 'margin': margin, 'tau': tau, 'fs': fs,
            'direct_db': 20 * np.log10(np.maximum(np.abs(diag), 1e-12)),
            'direct_phase_deg': np.degrees(np.angle(diag)),
            'crosstalk_db': np.array([20 * np.log10(np.maximum(np.abs(M[k, l]), 1e-12))
                                      for k, l in off]).reshape(len(off), len(f))}


def adaptation_band(f: np.ndarray, margin: np.ndarray, fs: int,
                    threshold: float = THRESHOLD) -> tuple[float, float]:
    """(lo, hi) Hz: lo = the first frequency whose margin reaches t = min(``threshold``,
    half the best margin) scanning up, hi = the last one scanning down. An edge filter is
    placed only where the margin beyond it falls below t / 2: lo is 0 (no high-pass) and hi
    fs / 2 (no low-pass) when it stays above that out there (stable, only slower to
    converge), since a filter costs the disturbance it removes from control: a low-pass at
    992 Hz (fs 2 kHz) took 4.5 dB of NR from white noise, one at 950 Hz 10 dB. Raises
    ValueError when the margin is nowhere positive. (On ``room`` the best margin is 1.09:
    the band starts where the margin reaches 0.55, at 54.7 Hz, below which it falls to
    -0.03; 600-s runs hold within 0.6 dB.)"""
    margin = np.asarray(margin, dtype=float)
    best = float(np.max(margin))
    if not best > 0:
        raise ValueError(f'the decoupled plant has no frequency with a positive stability '
                         f'margin (best {best:.2f}): the LMS of Eq. (18) cannot adapt on it')
    t = min(threshold, 0.5 * best)
    ok = margin >= t
    i, j = int(np.argmax(ok)), len(ok) - 1 - int(np.argmax(ok[::-1]))
    lo = 0.0 if i == 0 or margin[:i].min() >= 0.5 * t else float(f[i])
    hi = fs / 2 if j == len(ok) - 1 or margin[j + 1:].min() >= 0.5 * t else float(f[j])
    return lo, hi


def summary(rep: dict, band: tuple[float, float] | None = None) -> dict:
    """JSON-able summary: the band, the margin over it and over the whole axis, the worst
    direct magnitude / phase error and crosstalk in the band, and a verdict in words."""
    f, margin = rep['f'], rep['margin']
    if band is None:
        try:
            band = adaptation_band(f, margin, rep['fs'])
        except ValueError:
            band = None
    inb = np.ones_like(f, dtype=bool) if band is None else (f >= band[0]) & (f <= band[1])
    neg = f[margin <= 0]
    words = ('stable: the LMS of Eq. (18) on x(n - tau) has a positive margin at every '
             'frequency' if not len(neg) else
             f'unstable without band-limiting: min Re eig(e^(j w tau) G(w)) is '
             f'{float(margin.min()):.2f} (<= 0 at {_ranges(neg, f[1] - f[0])} Hz)')
    if band is not None and len(neg):
        words += (f'; decnet_lms adapts in {band[0]:.0f}-{band[1]:.0f} Hz (adapt_band '
                  f'auto), where the margin is at least {float(margin[inb].min()):.2f}')
    return {'band_hz': None if band is None else [float(band[0]), float(band[1])],
            'band_rule': BAND_RULE,
            'margin_min': round(float(margin.min()), 3),
            'margin_min_in_band': round(float(margin[inb].min()), 3),
            'direct_db_range_in_band': [round(float(rep['direct_db'][:, inb].min()), 2),
                                        round(float(rep['direct_db'][:, inb].max()), 2)],
            'direct_phase_error_deg_max_in_band': round(
                float(np.abs(rep['direct_phase_deg'][:, inb]).max()), 1),
            'crosstalk_db_max_in_band': round(float(rep['crosstalk_db'][:, inb].max()), 2)
            if rep['crosstalk_db'].size else None,
            'stability': words}


def curves(rep: dict) -> dict:
    """The per-frequency curves of ``rep`` as JSON-able lists (rounded)."""
    return {'f_hz': np.round(rep['f'], 3).tolist(),
            'margin': np.round(rep['margin'], 4).tolist(),
            'direct_db': np.round(rep['direct_db'], 2).tolist(),
            'direct_phase_error_deg': np.round(rep['direct_phase_deg'], 1).tolist(),
            'crosstalk_db': np.round(rep['crosstalk_db'], 2).tolist()}


def _ranges(freqs: np.ndarray, df: float) -> str:
    out, start, prev = [], freqs[0], freqs[0]
    for v in freqs[1:]:
        if v - prev > 1.5 * df:
            out.append((start, prev))
            start = v
        prev = v
    out.append((start, prev))
    return ', '.join(f'{a:.0f}' if a == b else f'{a:.0f}-{b:.0f}' for a, b in out)


def plot(rep: dict, path, band: tuple[float, float] | None = None, title: str = ''):
    """decoupling.png: |G_kk| and |G_kl| against z^-tau, the phase error, and the margin."""
    from .plotting import pyplot
    plt = pyplot()

    f = rep['f']
    fig, ax = plt.subplots(3, 1, figsize=(7, 8), sharex=True)
    for k, v in enumerate(rep['direct_db']):
        ax[0].plot(f, v, label=f'direct G{k + 1}{k + 1}')
    for i, v in enumerate(rep['crosstalk_db']):
        ax[0].plot(f, v, '--', label='crosstalk' if i == 0 else None, color='0.5')
    ax[0].set_ylabel('dB re z^-tau')
    ax[0].set_ylim(-50, 10)
    ax[0].legend(fontsize=8)
    for v in rep['direct_phase_deg']:
        ax[1].plot(f, v)
    ax[1].set_ylabel('phase error (deg)')
    ax[1].set_ylim(-180, 180)
    ax[2].plot(f, rep['margin'], color='k')
    ax[2].axhline(0, color='r', lw=0.8)
    ax[2].axhline(THRESHOLD, color='0.6', lw=0.8, ls=':')
    ax[2].set_ylabel('min Re eig(e^{jw tau} G)')
    ax[2].set_xlabel('frequency (Hz)')
    if band is not None:
        for a in ax:
            a.axvspan(band[0], band[1], color='g', alpha=0.06)
    fig.suptitle(title or f'decoupled plant (tau {rep["tau"]})')
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def butter2(kind: str, fc: float, fs: float) -> np.ndarray:
    """A 2nd-order Butterworth high- or low-pass biquad (1, 6), the bilinear transform with
    the cutoff prewarped: the filter of scipy.signal.butter(2, fc, kind, fs=fs) (a test
    says so), without importing scipy at a controller's start."""
    k = np.tan(np.pi * fc / fs)
    norm = 1.0 / (1.0 + np.sqrt(2.0) * k + k * k)
    a1 = 2.0 * (k * k - 1.0) * norm
    a2 = (1.0 - np.sqrt(2.0) * k + k * k) * norm
    if kind == 'highpass':
        b = np.array([1.0, -2.0, 1.0]) * norm
    elif kind == 'lowpass':
        b = np.array([1.0, 2.0, 1.0]) * k * k * norm
    else:
        raise ValueError(f'kind must be highpass or lowpass, got {kind!r}')
    return np.array([[b[0], b[1], b[2], 1.0, a1, a2]])


class BandFilter:
    """The fixed band-pass on the reference of a decoupled controller (streaming, with
    state). ``band`` (lo, hi) Hz: lo 0 = no high-pass, hi >= fs / 2 = no low-pass."""

    def __init__(self, band: tuple[float, float], fs: int, R: int):
        lo, hi = float(band[0]), float(band[1])
        if not 0 <= lo < hi:
            raise ValueError(f'adaptation band {lo:g}-{hi:g} Hz: need 0 <= lo < hi')
        sos = []
        if lo > 0:
            sos.append(butter2('highpass', lo, fs))
        if hi < 0.5 * fs:
            sos.append(butter2('lowpass', hi, fs))
        self.band, self.fs = (lo, hi), fs
        self.sos = np.ascontiguousarray(np.vstack(sos)) if sos else None
        self.R = R
        self.reset()

    def reset(self):
        self.zi = None if self.sos is None else np.zeros((self.sos.shape[0], self.R, 2))

    def __call__(self, x: np.ndarray) -> np.ndarray:
        if self.sos is None:
            return x
        x = np.ascontiguousarray(x, dtype=np.float64)
        y = np.empty_like(x)
        kernels.sos_filter(self.sos, self.zi, x, y)
        return y

    def state(self) -> dict:
        return {} if self.sos is None else {'band_state': self.zi.copy()}

    def load_state(self, st: dict):
        if self.sos is not None and 'band_state' in st:
            self.zi = np.array(st['band_state'])


def parse_band(text: str, fs: int) -> tuple[float, float] | str:
    """'' / 'auto' / 'off' or 'LO-HI' (Hz) -> the mode or (lo, hi)."""
    t = (text or '').strip().lower()
    if t in ('', 'auto', 'off'):
        return t
    lo, sep, hi = t.partition('-')
    try:
        band = (float(lo), float(hi))
    except ValueError:
        band = None
    if not sep or band is None or not 0 <= band[0] < band[1] <= fs / 2:
        raise ValueError(f"adapt_band {text!r}: expected 'auto', 'off' or 'LO-HI' in Hz with "
                         f"0 <= LO < HI <= {fs / 2:g}")
    return band
