"""Reference-noise generators: white, car-like, tonal, and WAV files.

Every generator returns float64 of shape (R, n) with unit variance per reference, and
takes its randomness from the ``rng`` passed in (``np.random.default_rng(seed)``).

``car``: a four-cylinder engine at a slowly drifting speed (2400 rpm +- 15 %, 0.1 Hz
drift) whose firing orders 2, 4 and 6 are tones of decreasing level (0, -6, -12 dB),
plus road noise, white noise low-passed at 150 Hz by a 2nd-order Butterworth, carrying
half of the total power. ``tonal``: tones at 100, 200 and 300 Hz with random phases.
"""

from __future__ import annotations

import pathlib

import numpy as np

KINDS = ('white', 'car', 'tonal', 'wav:PATH')


class NoiseError(ValueError):
    """An unknown noise kind or an unreadable WAV file."""


def make(kind: str, n: int, fs: int, rng: np.random.Generator, R: int = 1) -> np.ndarray:
    """``n`` samples of noise ``kind`` at ``fs`` Hz, shape (R, n), unit variance per row."""
    if n <= 0:
        raise NoiseError(f'noise length must be positive, got {n}')
    if kind == 'white':
        x = rng.standard_normal((R, n))
    elif kind == 'car':
        x = np.stack([_car(n, fs, rng) for _ in range(R)])
    elif kind == 'tonal':
        x = np.stack([_tonal(n, fs, rng) for _ in range(R)])
    elif kind.startswith('wav:'):
        x = np.stack([_wav(kind[4:], n, fs) for _ in range(R)])
    else:
        raise NoiseError(f'unknown noise {kind!r}: use one of {", ".join(KINDS)}')
    return _unit(x)


def _unit(x: np.ndarray) -> np.ndarray:
    std = x.std(axis=1, keepdims=True)
    if np.any(std == 0):
        raise NoiseError('noise signal is silent (zero variance)')
    return (x - x.mean(axis=1, keepdims=True)) / std


def _car(n: int, fs: int, rng: np.random.Generator) -> np.ndarray:
    t = np.arange(n) / fs
    rpm = 2400.0 * (1.0 + 0.15 * np.sin(2 * np.pi * 0.1 * t + rng.uniform(0, 2 * np.pi)))
    phase = 2 * np.pi * np.cumsum(rpm / 60.0) / fs  # crankshaft rotation (rad)
    engine = np.zeros(n)
    for order, level_db in ((2, 0.0), (4, -6.0), (6, -12.0)):
        if order * rpm.max() / 60.0 < fs / 2:
            engine += 10 ** (level_db / 20) * np.sin(order * phase + rng.uniform(0, 2 * np.pi))
    from scipy import signal  # here: importing scipy.signal costs a node 0.8 s at start-up

    sos = signal.butter(2, min(150.0, 0.45 * fs), fs=fs, output='sos')
    road = signal.sosfilt(sos, rng.standard_normal(n + 512))[512:]
    engine /= engine.std()
    road /= road.std()
    return np.sqrt(0.5) * engine + np.sqrt(0.5) * road


def _tonal(n: int, fs: int, rng: np.random.Generator) -> np.ndarray:
    t = np.arange(n) / fs
    return sum(np.sin(2 * np.pi * f * t + rng.uniform(0, 2 * np.pi))
               for f in (100.0, 200.0, 300.0) if f < fs / 2)


def _wav(path: str, n: int, fs: int) -> np.ndarray:
    from scipy import signal
    from scipy.io import wavfile

    p = pathlib.Path(path)
    if not p.is_file():
        raise NoiseError(f'WAV file not found: {path}')
    try:
        rate, data = wavfile.read(p)
    except (ValueError, OSError) as exc:
        raise NoiseError(f'{path}: not a readable WAV file ({exc})') from None
    data = np.asarray(data, dtype=np.float64)
    if data.ndim == 2:
        data = data.mean(axis=1)
    if data.size == 0:
        raise NoiseError(f'{path}: WAV file has no samples')
    if rate != fs:
        g = np.gcd(int(rate), int(fs))
        data = signal.resample_poly(data, fs // g, rate // g)
    if not np.all(np.isfinite(data)):
        raise NoiseError(f'{path}: WAV file contains NaN or Inf')
    reps = int(np.ceil(n / data.size))
    return np.tile(data, reps)[:n]
