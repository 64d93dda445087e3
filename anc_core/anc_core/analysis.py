"""Offline analysis of a session's signals (recorded bag or offline run): NR overall and per
segment, the EMSE learning curve, switches, spectra and WAV exports. No ROS import: the bag
reader (anc_bringup.session) hands arrays to :func:`analyze`, and so does the engine.

EMSE needs the background noise eta, which is not on the wire; with the known secondary
paths it is not needed either: e - eta = d + S * u, computed here from d and the drives.
"""

from __future__ import annotations

import pathlib

import numpy as np
from scipy import signal
from scipy.io import wavfile

from . import metrics
from .jsonio import write_json
from .paths import PathSet
from .plant import StreamingFIR

SEGMENT_S = 5.0


def residual(ps: PathSet, d: np.ndarray, u: np.ndarray) -> np.ndarray:
    """e - eta = d + S * u: the error without the background noise."""
    return d + StreamingFIR(ps.secondary)(np.ascontiguousarray(u, dtype=np.float64))


def summarize(ps: PathSet, fs: int, d, e, u, switches=(), guard_trips: int = 0,
              dropped: dict | None = None, segment_s: float = SEGMENT_S) -> dict:
    d, e, u = (np.asarray(a, dtype=np.float64) for a in (d, e, u))
    n = d.shape[1]
    seg = int(round(segment_s * fs))
    segments = []
    for a in range(0, n - seg + 1, seg):
        segments.append({'start_s': a / fs, 'nr_db': [round(float(v), 4) for v in metrics.nr_db(
            d[:, a:a + seg], e[:, a:a + seg], tail=1.0)]})
    t, emse = metrics.emse_linear(residual(ps, d, u), np.zeros_like(d), fs)
    return {
        'seconds': n / fs, 'fs': fs, 'K': int(d.shape[0]),
        'nr_db_overall': [round(float(v), 4) for v in metrics.nr_db(d, e, tail=1.0)],
        'nr_db_final': [round(float(v), 4) for v in metrics.nr_db(d, e, tail=0.1)],
        'nr_db_segments': segments,
        'emse_steady_db': round(metrics.steady_state_db(emse), 4),
        'emse_db': {'t_s': [round(float(v), 4) for v in t],
                    'db': [round(float(v), 3) for v in metrics.db(emse)]},
        'algorithm_switches': [{'sample': int(s), 't_s': s / fs, 'algorithm': a, 'mu': m}
                               for s, a, m in switches],
        'guard_trips': int(guard_trips),
        'dropped_frames': dropped or {},
    }


def plots(summary: dict, fs: int, d, e, out: pathlib.Path, title: str = ''):
    from .plotting import pyplot
    plt = pyplot()

    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(summary['emse_db']['t_s'], summary['emse_db']['db'], lw=0.8, label='EMSE')
    for sw in summary['algorithm_switches']:
        ax.axvline(sw['t_s'], color='k', ls='--', lw=0.8)
        ax.annotate(sw['algorithm'], (sw['t_s'], ax.get_ylim()[1]), fontsize=8,
                    rotation=90, va='top', ha='right')
    ax.set(xlabel='time (s)', ylabel='EMSE (dB)', title=title or 'EMSE (e - eta = d + S*u)')
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / 'emse.png', dpi=120)
    plt.close(fig)

    K = d.shape[0]
    fig, axes = plt.subplots(K, 1, figsize=(8, 2.6 * K), sharex=True, squeeze=False)
    nper = min(1024, d.shape[1])
    for k in range(K):
        f, pd_ = signal.welch(d[k], fs=fs, nperseg=nper)
        _, pe = signal.welch(e[k], fs=fs, nperseg=nper)
        a = axes[k, 0]
        a.semilogy(f, pd_, label='disturbance d')
        a.semilogy(f, pe, label='residual e')
        a.set(ylabel=f'mic {k + 1} PSD (/Hz)')
        a.grid(alpha=0.3)
        a.legend(fontsize=8)
    axes[-1, 0].set(xlabel='frequency (Hz)')
    fig.tight_layout()
    fig.savefig(out / 'psd.png', dpi=120)
    plt.close(fig)


def export_wav(fs: int, d, e, out: pathlib.Path) -> list[str]:
    names = []
    for k in range(d.shape[0]):
        for name, a in (('d', d[k]), ('e', e[k])):
            f = out / f'{name}_mic{k + 1}.wav'
            wavfile.write(f, fs, np.asarray(a, dtype=np.float32))
            names.append(f.name)
    return names


def analyze(ps: PathSet, fs: int, d, e, u, out, switches=(), guard_trips: int = 0,
            dropped: dict | None = None, wav: bool = False, title: str = '',
            extra: dict | None = None) -> dict:
    """summary.json, emse.png, psd.png (and WAVs) in ``out``; returns the summary."""
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    s = summarize(ps, fs, d, e, u, switches, guard_trips, dropped)
    s.update(extra or {})
    plots(s, fs, np.asarray(d), np.asarray(e), out, title)
    if wav:
        s['wav'] = export_wav(fs, np.asarray(d), np.asarray(e), out)
    write_json(out / 'summary.json', s)
    return s
