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


MAX_WAV_RATE = 384_000
MAX_WAV_CHANNELS = 64
MIN_WAV_SAMPLES = 32  # after resampling: one frame of the graph


def _wav(path: str, n: int, fs: int) -> np.ndarray:
    """The WAV (or FLAC) file as a reference: mixed to mono, resampled to fs, looped to n
    samples (with a warning that says how often). The header is checked before any
    allocation: a rate of 1 Hz .. 384 kHz, 1 .. 64 channels, and samples at all."""
    import soundfile

    p = pathlib.Path(path)
    if not p.is_file():
        raise NoiseError(f'WAV file not found: {path}')
    try:
        info = soundfile.info(str(p))
    except (RuntimeError, OSError, ValueError) as exc:  # soundfile's LibsndfileError
        raise NoiseError(f'{path}: not a readable WAV file ({exc})') from None
    rate, frames, ch = int(info.samplerate), int(info.frames), int(info.channels)
    if not 1 <= rate <= MAX_WAV_RATE:
        raise NoiseError(f'{path}: sample rate {rate} Hz is outside 1 .. {MAX_WAV_RATE} Hz')
    if not 1 <= ch <= MAX_WAV_CHANNELS:
        raise NoiseError(f'{path}: {ch} channels (1 .. {MAX_WAV_CHANNELS} are read)')
    if frames <= 0:
        raise NoiseError(f'{path}: WAV file has no samples')
    if frames > 1 << 31:
        raise NoiseError(f'{path}: {frames} samples is more than this reader takes (2^31)')
    try:
        data, _ = soundfile.read(str(p), dtype='float64', always_2d=True)
    except (RuntimeError, OSError, ValueError) as exc:
        raise NoiseError(f'{path}: not a readable WAV file ({exc})') from None
    data = data.mean(axis=1)
    if not np.all(np.isfinite(data)):
        raise NoiseError(f'{path}: WAV file contains NaN or Inf')
    if rate != fs:
        from scipy import signal

        g = np.gcd(rate, int(fs))
        data = signal.resample_poly(data, fs // g, rate // g)
    if data.size < MIN_WAV_SAMPLES:
        raise NoiseError(f'{path}: {data.size} samples at {fs} Hz; at least '
                         f'{MIN_WAV_SAMPLES} (one frame) are needed')
    reps = int(np.ceil(n / data.size))
    if reps > 1:
        import warnings
        warnings.warn(f'{path}: {data.size / fs:.3g} s of signal looped {reps} times to fill '
                      f'{n / fs:.3g} s', stacklevel=2)
    return np.tile(data, reps)[:n]
